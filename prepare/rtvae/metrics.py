"""The evaluation metrics of Action2Motion (Guo et al. 2020), ACTOR (Petrovich et al. 2021) and RTVAE-Multi.

Pure functions on numpy arrays. ``features`` are the recogniser's feature vectors (N, D), one per
motion (segment); ``labels`` (N,) their class indices.

fid(a, b)
    Fréchet distance between Gaussians fitted to two feature sets: ‖μa − μb‖² + Tr(Σa + Σb − 2 (Σa Σb)^½),
    with the sample covariance (ddof 1) and the real part of scipy's matrix square root. When the square
    root is not finite (a singular product), a small multiple of the identity is added to both covariances.
accuracy(predicted, labels)
    The share of predictions equal to the labels; ``predicted`` may be class indices (N,) or logits (N, C).
diversity(features, rng, pairs=200)
    ACTOR / Action2Motion: two index sets of ``pairs`` indices, each drawn uniformly *with* replacement
    from all N motions; the mean Euclidean distance between the paired features (a pair may coincide).
multimodality(features, labels, rng, pairs=20)
    ACTOR: for each class present in ``labels``, ``pairs`` pairs drawn with replacement from that class's
    motions, their mean distance; the mean of that over the classes. A class with one motion contributes
    0, as in ACTOR (whose pairs may coincide). Classes are visited in increasing order, so the result is a
    function of the rng's state.
repeat(fn, times=20, seed=0) and summarise(values)
    A metric computed ``times`` times, the i-th with ``np.random.default_rng([seed, i])``: (mean, the
    half-width of its Student-t 95 % interval, t(0.975, n - 1) s / √n with s at ddof 1; nan for one value).
    The papers' normal-quantile interval with σ at ddof 0 is narrower by a factor that grows as n falls
    (9.2 at n = 2).
semantic_consistency(generated, generated_labels, reference, reference_labels, match="ordered", exclude=None)
    RTVAE-Multi, section 4: "the proportion of sequences whose conditioning labels match the labels of
    the closest sequence in the GT training set", from "cross-product distances between each 3D pose in
    generated sequence and each 3D pose in GT sequence". The paper finds the sequence-to-sequence
    matching with the Hungarian algorithm; this module uses dynamic time warping instead, because a
    one-to-one matching of frames ignores their order: a sequence and its time reversal match equally
    well, so [A, B] would find a [B, A] reference as close as an [A, B] one, and the ordered label
    match would be decided by chance. What the paper leaves open, and this module settles:
      * a pose is the flattened per-frame vector given (the project passes its features: the 6D rotation of
        every joint and the root translation from the first frame); the pose distance d is Euclidean
        ("cross-product distances" read as: every generated pose against every reference pose);
      * ``dtw_costs``: the symmetric step pattern D(i, j) = min(D(i-1, j-1) + 2 d(i, j), D(i-1, j) + d(i, j),
        D(i, j-1) + d(i, j)) from D(-1, -1) = 0, whose weights along any path from (0, 0) to (T1-1, T2-1) sum
        to T1 + T2; the cost is D(T1-1, T2-1) / (T1 + T2), a weighted mean of pose distances that compares
        sequences of different lengths;
      * the nearest reference is exact: a path enters every row and every column exactly once with weight
        1 (a diagonal step enters one of each), so its cost is at least (Σ_i min_j d(i, j) + Σ_j min_i d(i, j))
        / (T1 + T2). References are visited in increasing order of that bound, a batch at a time, and the
        search stops once the next bound exceeds the best cost; ties go to the lowest reference index;
      * "match": ``ordered`` — the ordered label lists are equal; ``set`` — the sets of labels are equal
        (order and repeats ignored);
      * ``exclude``: for each generated sequence, the reference left out of its search (-1: none), so that
        a real window scored against references that include it is scored leave-one-out and a copy of it
        cannot match itself.
    ``semantic_chance``: the same share were the nearest reference drawn uniformly from the references
    (without the excluded one): the floor against which a figure is read.
boundary_error(ends, annotated) and duration_distance(ends, annotated)
    How the durations a generator gives compare with real ones, over windows of at least 2 actions, from
    cumulative end frames (K,) per window: the mean absolute error (frames) of the K - 1 boundaries
    against the annotated ones, per window, then over the windows; and the 1-Wasserstein distance
    (frames) between the per-action durations and the annotated ones, per action count K, then weighted
    by the windows of each K. None where no window has 2 actions.
least_frames(frames, actions, min_segment), align(log_probs, labels, min_frames)
    The untimed segmentation of a sequence into its K asked actions: the monotone alignment of its frames
    to the ordered actions (contiguous segments in order that cover every frame, each of at least
    L = max(1, min(min_segment, T // K)) frames) that maximises the summed per-frame log-probability of
    each frame's own action; a dynamic programme in O(K T) with prefix sums and a running maximum.
frame_share(predicted, labels, ends)
    How much of each asked action is visible: per action, the frames of its segment whose predicted class
    is the action's, over an even share T / K; the mean over the actions (0: none of an action is seen;
    about 1: an even, recognised share).
in_order(log_probs, labels, min_run)
    Whether every asked action is found in order: the per-frame argmax over the asked classes alone, with
    runs under ``min_run`` frames dropped and equal neighbours merged, equals the asked list with
    consecutive repeats merged.
"""

from __future__ import annotations

import warnings
from typing import Callable, Sequence

import numpy as np
from scipy import linalg, stats

MATCHES = ("ordered", "set")


def _matrix(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"expected a (N, D) array, got shape {x.shape}")
    return x


def fid(a, b, eps: float = 1e-6) -> float:
    """Fréchet distance between Gaussian fits of two feature sets (N, D) and (M, D)."""
    a, b = _matrix(a), _matrix(b)
    if len(a) < 2 or len(b) < 2:
        raise ValueError("fid needs at least two feature vectors on each side")
    mu_a, mu_b = a.mean(0), b.mean(0)
    cov_a, cov_b = np.atleast_2d(np.cov(a, rowvar=False)), np.atleast_2d(np.cov(b, rowvar=False))
    with warnings.catch_warnings():  # fewer samples than dimensions give a singular product: expected
        warnings.simplefilter("ignore", linalg.LinAlgWarning)
        root = linalg.sqrtm(cov_a @ cov_b)
        if not np.isfinite(root).all():
            offset = eps * np.eye(len(cov_a))
            root = linalg.sqrtm((cov_a + offset) @ (cov_b + offset))
    root = np.real(root)
    diff = mu_a - mu_b
    return float(diff @ diff + np.trace(cov_a) + np.trace(cov_b) - 2 * np.trace(root))


def accuracy(predicted, labels) -> float:
    """Share of correct predictions: class indices (N,) or logits (N, C) against labels (N,)."""
    predicted, labels = np.asarray(predicted), np.asarray(labels)
    if predicted.ndim == 2:
        predicted = predicted.argmax(1)
    if predicted.shape != labels.shape or not len(labels):
        raise ValueError(f"predictions {predicted.shape} and labels {labels.shape} differ or are empty")
    return float(np.mean(predicted == labels))


def diversity(features, rng: np.random.Generator, pairs: int = 200) -> float:
    """Mean distance between ``pairs`` random pairs of motions (indices drawn with replacement)."""
    features = _matrix(features)
    first = rng.integers(0, len(features), pairs)
    second = rng.integers(0, len(features), pairs)
    return float(np.linalg.norm(features[first] - features[second], axis=1).mean())


def multimodality(features, labels, rng: np.random.Generator, pairs: int = 20) -> float:
    """Per class, the mean distance between ``pairs`` random pairs within it; averaged over the classes."""
    features, labels = _matrix(features), np.asarray(labels)
    per_class = []
    for label in np.unique(labels):
        members = np.flatnonzero(labels == label)
        first, second = rng.choice(members, pairs), rng.choice(members, pairs)
        per_class.append(np.linalg.norm(features[first] - features[second], axis=1).mean())
    return float(np.mean(per_class))


def summarise(values: Sequence[float]) -> tuple[float, float]:
    """(mean, half-width of the Student-t 95 % interval) of repeated measurements; nan for one value."""
    values = np.asarray(values, dtype=np.float64)
    if len(values) < 2:
        return float(values.mean()), float("nan")
    return float(values.mean()), float(stats.t.ppf(0.975, len(values) - 1) * values.std(ddof=1) / np.sqrt(len(values)))


def repeat(fn: Callable[[np.random.Generator], float], times: int = 20, seed: int = 0) -> tuple[float, float]:
    """A metric ``fn(rng)`` computed ``times`` times with the generators default_rng([seed, i])."""
    return summarise([fn(np.random.default_rng([seed, i])) for i in range(times)])


def pose_distances(a, b) -> np.ndarray:
    """Euclidean distances (T1, T2) between the rows of a (T1, D) and b (T2, D), through one matrix product
    (much faster than cdist for long reference sets; accurate to ~1e-7 of the poses' scale)."""
    a, b = _matrix(a), _matrix(b)
    squared = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2 * (a @ b.T)
    return np.sqrt(np.maximum(squared, 0.0))


def dtw_costs(distances, lengths: Sequence[int] | None = None) -> np.ndarray:
    """Normalised DTW costs (R,) of R distance matrices (R, T1, T2), the r-th using its first lengths[r] columns.

    Row by row over i, vectorised over the references and the columns: with A(j) = min(D(i-1, j-1) + 2 d(i, j),
    D(i-1, j) + d(i, j)) and C the running sum of the row's distances, D(i, j) = min(A(j), D(i, j-1) + d(i, j))
    unrolls to C(j) + min_{k <= j} (A(k) - C(k)).
    """
    d = np.asarray(distances, dtype=np.float64)
    if d.ndim != 3 or not d.shape[1] or not d.shape[2]:
        raise ValueError(f"expected (R, T1, T2) distances, got shape {d.shape}")
    count, rows, columns = d.shape
    lengths = np.full(count, columns) if lengths is None else np.asarray(lengths, dtype=np.int64)
    if lengths.shape != (count,) or lengths.min(initial=1) < 1 or lengths.max(initial=1) > columns:
        raise ValueError(f"lengths must be {count} column counts in 1..{columns}")
    previous = np.full((count, columns + 1), np.inf)  # D(i-1, j-1) for j = 0..T2
    previous[:, 0] = 0.0
    for i in range(rows):
        row = d[:, i]
        entered = np.minimum(previous[:, :-1] + 2 * row, previous[:, 1:] + row)
        total = np.cumsum(row, axis=1)
        previous[:, 1:] = total + np.minimum.accumulate(entered - total, axis=1)
        previous[:, 0] = np.inf
    return previous[np.arange(count), lengths] / (rows + lengths)


def nearest_references(generated: Sequence, reference: Sequence, batch: int = 32,
                       exclude: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """For each generated sequence, the index of the nearest reference sequence and its DTW cost; the
    reference ``exclude[g]`` (-1: none) is left out of the g-th search.

    Exact: references are visited ``batch`` at a time in increasing order of a lower bound of the cost
    (every row's and every column's smallest distance), until the next bound exceeds the best cost.
    The squared distances to every reference frame come from one matrix product of the poses extended by
    their squared norm and a one, [a, |a|², 1] · [-2 b, 1, |b|²] = |a - b|², as in ``pose_distances``.
    """
    reference = [_matrix(r) for r in reference]
    lengths = np.array([len(r) for r in reference])
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    frames = np.concatenate(reference)
    extended = np.ascontiguousarray(np.concatenate([-2 * frames, np.ones((len(frames), 1)),
                                                    (frames * frames).sum(1, keepdims=True)], 1).T)
    columns = offsets[:-1, None] + np.minimum(np.arange(lengths.max()), lengths[:, None] - 1)  # (R, longest)
    nearest, costs = np.empty(len(generated), dtype=np.int64), np.empty(len(generated))
    for g, sequence in enumerate(generated):
        sequence = _matrix(sequence)
        squared = np.concatenate([sequence, (sequence * sequence).sum(1, keepdims=True),
                                  np.ones((len(sequence), 1))], 1) @ extended  # (T, every reference frame)
        rows = np.sqrt(np.maximum(np.minimum.reduceat(squared, offsets[:-1], axis=1), 0)).sum(0)
        cols = np.add.reduceat(np.sqrt(np.maximum(squared.min(0), 0)), offsets[:-1])
        bounds = (rows + cols) / (len(sequence) + lengths)
        order = np.argsort(bounds, kind="stable")
        if exclude is not None:
            order = order[order != exclude[g]]
        best, best_cost = -1, np.inf
        for start in range(0, len(order), batch):
            visit = order[start:start + batch]
            visit = visit[bounds[visit] <= best_cost]
            if not len(visit):
                break
            distances = np.sqrt(np.maximum(squared[:, columns[visit]], 0)).transpose(1, 0, 2)
            for r, cost in zip(visit.tolist(), dtw_costs(distances, lengths[visit]).tolist()):
                if cost < best_cost or (cost == best_cost and r < best):
                    best, best_cost = r, cost
        nearest[g], costs[g] = best, best_cost
    return nearest, costs


def labels_match(a: Sequence[int], b: Sequence[int], match: str = "ordered") -> bool:
    if match not in MATCHES:
        raise ValueError(f"match must be one of {', '.join(MATCHES)}, got {match!r}")
    return list(a) == list(b) if match == "ordered" else set(a) == set(b)


def semantic_consistency(generated: Sequence, generated_labels: Sequence[Sequence[int]], reference: Sequence,
                         reference_labels: Sequence[Sequence[int]], match: str = "ordered",
                         exclude: Sequence[int] | None = None) -> float:
    """The share of generated sequences whose conditioning labels equal those of the nearest reference
    (the g-th searching all references but ``exclude[g]``)."""
    if len(generated) != len(generated_labels) or len(reference) != len(reference_labels):
        raise ValueError("each sequence needs its label list")
    if not len(generated) or len(reference) < 2 - (exclude is None):
        raise ValueError("semantic consistency needs generated and reference sequences")
    labels_match([], [], match)  # validate ``match`` before the work
    nearest, _ = nearest_references(generated, reference, exclude=exclude)
    return float(np.mean([labels_match([int(x) for x in generated_labels[g]],
                                       [int(x) for x in reference_labels[r]], match)
                          for g, r in enumerate(nearest)]))


def semantic_chance(generated_labels: Sequence[Sequence[int]], reference_labels: Sequence[Sequence[int]],
                    match: str = "ordered", exclude: Sequence[int] | None = None) -> float:
    """Semantic consistency were each nearest reference drawn uniformly (leaving out ``exclude[g]``)."""
    shares = []
    for g, labels in enumerate(generated_labels):
        others = [r for n, r in enumerate(reference_labels) if exclude is None or n != exclude[g]]
        shares.append(np.mean([labels_match([int(x) for x in labels], [int(x) for x in r], match) for r in others]))
    return float(np.mean(shares))


def _multi(ends, annotated):
    pairs = [(np.asarray(e), np.asarray(a)) for e, a in zip(ends, annotated)]
    if any(len(e) != len(a) or (len(e) and e[-1] != a[-1]) for e, a in pairs):
        raise ValueError("each window needs as many ends as annotated ones, to the same last frame")
    return [(e, a) for e, a in pairs if len(a) >= 2]


def boundary_error(ends: Sequence[Sequence[int]], annotated: Sequence[Sequence[int]]) -> float | None:
    """The mean absolute error (frames) of the inner boundaries ``ends`` against ``annotated``: per window
    of at least 2 actions, then over those windows (None if none)."""
    pairs = _multi(ends, annotated)
    return float(np.mean([np.abs(e[:-1] - a[:-1]).mean() for e, a in pairs])) if pairs else None


def duration_distance(ends: Sequence[Sequence[int]], annotated: Sequence[Sequence[int]]) -> float | None:
    """The 1-Wasserstein distance (frames) between the per-action durations of ``ends`` and of
    ``annotated``, per action count K >= 2, weighted by the windows of each K (None if none)."""
    groups: dict[int, tuple[list, list]] = {}
    for e, a in _multi(ends, annotated):
        mine, theirs = groups.setdefault(len(a), ([], []))
        mine.extend(np.diff(e, prepend=0))
        theirs.extend(np.diff(a, prepend=0))
    if not groups:
        return None
    weights = [len(mine) / k for k, (mine, _) in groups.items()]
    distances = [stats.wasserstein_distance(mine, theirs) for mine, theirs in groups.values()]
    return float(np.average(distances, weights=weights))


def least_frames(frames: int, actions: int, min_segment: int) -> int:
    """The fewest frames the alignment gives each of ``actions`` actions in ``frames`` frames."""
    return max(1, min(min_segment, frames // max(actions, 1)))


def align(log_probs, labels: Sequence[int], min_frames: int = 1) -> list[int]:
    """Cumulative ends (K,) of the best monotone alignment of the frames of ``log_probs`` (T, C) to the
    ordered actions ``labels``: K contiguous segments in order, covering all T frames, each of at least
    ``min_frames``, maximising the sum over the frames of their own action's log-probability."""
    scores = _matrix(log_probs)
    labels = [int(label) for label in labels]
    frames, count = len(scores), len(labels)
    if min_frames < 1 or not 0 < count * min_frames <= frames:
        raise ValueError(f"cannot give {count} actions {min_frames} frames each in {frames} frames")
    own = scores[:, labels]
    if not np.isfinite(own).all():
        raise ValueError("the log-probabilities of the asked classes must be finite")
    prefix = np.concatenate([np.zeros((1, count)), np.cumsum(own, axis=0)])  # (T + 1, K)
    best = np.full(frames + 1, -np.inf)  # best[t]: the first k actions over frames [0, t)
    best[0] = 0.0
    starts = []
    for k in range(count):
        start = best - prefix[:, k]  # the value of action k starting at frame s
        starts.append(start)
        best = np.full(frames + 1, -np.inf)
        best[min_frames:] = prefix[min_frames:, k] + np.maximum.accumulate(start)[:frames + 1 - min_frames]
    ends, end = [], frames
    for k in reversed(range(count)):
        ends.append(end)
        end = int(np.argmax(starts[k][:end - min_frames + 1]))
    return ends[::-1]


def frame_share(predicted, labels: Sequence[int], ends: Sequence[int]) -> float:
    """Mean over the actions of the frames of each action's segment whose predicted class (T,) is the
    action's, divided by an even share T / K."""
    predicted = np.asarray(predicted)
    if len(labels) != len(ends) or not len(labels) or ends[-1] != len(predicted):
        raise ValueError(f"{len(labels)} labels need as many ends, the last {len(predicted)}")
    hits = [np.count_nonzero(predicted[a:b] == label) for label, a, b in zip(labels, [0, *ends[:-1]], ends)]
    return float(np.mean(hits) * len(labels) / len(predicted))


def _merged(values) -> list[int]:
    return [int(v) for i, v in enumerate(values) if i == 0 or v != values[i - 1]]


def in_order(log_probs, labels: Sequence[int], min_run: int = 1) -> bool:
    """Whether the per-frame argmax of ``log_probs`` (T, C) over the asked classes, with runs under
    ``min_run`` frames dropped and equal neighbours merged, reads the asked actions in order."""
    scores = _matrix(log_probs)
    asked = np.unique(np.asarray(labels, dtype=np.int64))
    frame = asked[scores[:, asked].argmax(1)]
    starts = np.flatnonzero(np.diff(frame, prepend=-1))
    runs = np.diff(np.append(starts, len(frame)))
    return _merged(frame[starts][runs >= min_run]) == _merged(list(labels))
