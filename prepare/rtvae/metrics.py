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
    A metric computed ``times`` times, the i-th with ``np.random.default_rng([seed, i])``:
    (mean, 1.96 σ / √times) with σ = np.std (ddof 0), the 95 % interval the papers report.
semantic_consistency(generated, generated_labels, reference, reference_labels, match="ordered")
    RTVAE-Multi, section 4: "the proportion of sequences whose conditioning labels match the labels of
    the closest sequence in the GT training set", where sequences are compared by Hungarian matching of
    pose-to-pose distances. The paper leaves open, and this module settles:
      * a pose is the flattened per-frame vector given (the project passes its features: the 6D rotation of
        every joint and the root translation from the first frame); the pose distance is Euclidean
        ("cross-product distances" read as: every generated pose against every reference pose);
      * sequences of different lengths are matched by a rectangular assignment (each frame of the shorter
        sequence to a distinct frame of the longer one), and the distance is the assignment's total cost
        divided by the number of matched pairs (the shorter length), so lengths are comparable;
      * the nearest reference is exact (a branch-and-bound over the references: the mean of the shorter
        side's row minima is a lower bound of the matching cost, so most assignments are never solved);
        ties go to the lowest reference index;
      * "match": ``ordered`` — the ordered label lists are equal; ``set`` — the sets of labels are equal
        (order and repeats ignored).
"""

from __future__ import annotations

import warnings
from typing import Callable, Sequence

import numpy as np
from scipy import linalg
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

Z_95 = 1.96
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
    """(mean, 1.96 σ / √n) of repeated measurements."""
    values = np.asarray(values, dtype=np.float64)
    return float(values.mean()), float(Z_95 * values.std() / np.sqrt(len(values)))


def repeat(fn: Callable[[np.random.Generator], float], times: int = 20, seed: int = 0) -> tuple[float, float]:
    """A metric ``fn(rng)`` computed ``times`` times with the generators default_rng([seed, i])."""
    return summarise([fn(np.random.default_rng([seed, i])) for i in range(times)])


def pose_distances(a, b) -> np.ndarray:
    """Euclidean distances (T1, T2) between the rows of a (T1, D) and b (T2, D), through one matrix product
    (much faster than cdist for long reference sets; accurate to ~1e-7 of the poses' scale)."""
    a, b = _matrix(a), _matrix(b)
    squared = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2 * (a @ b.T)
    return np.sqrt(np.maximum(squared, 0.0))


def matching_cost(a, b) -> tuple[float, np.ndarray]:
    """Hungarian matching of the frames of two sequences (T1, D) and (T2, D).

    Returns the mean distance over the min(T1, T2) matched pairs and the pairs (m, 2) of frame indices
    (row i of ``a`` matched to frame j of ``b``).
    """
    distances = cdist(_matrix(a), _matrix(b))
    rows, cols = linear_sum_assignment(distances)
    return float(distances[rows, cols].mean()), np.stack([rows, cols], 1)


def nearest_references(generated: Sequence, reference: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """For each generated sequence, the index of the nearest reference sequence and its matching cost.

    Exact: references are visited in increasing order of a lower bound of the matching cost (the mean of
    the shorter side's minimum distances), and the search stops once the bound exceeds the best cost.
    """
    reference = [_matrix(r) for r in reference]
    lengths = np.array([len(r) for r in reference])
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    frames = np.concatenate(reference)
    nearest, costs = np.empty(len(generated), dtype=np.int64), np.empty(len(generated))
    for g, sequence in enumerate(generated):
        sequence = _matrix(sequence)
        distances = pose_distances(sequence, frames)  # (T, every reference frame)
        row_bound = np.minimum.reduceat(distances, offsets[:-1], axis=1).mean(0)  # this sequence is shorter
        col_bound = np.add.reduceat(distances.min(0), offsets[:-1]) / lengths  # the reference is shorter
        bounds = np.where(len(sequence) <= lengths, row_bound, col_bound)
        blocks = [distances[:, offsets[r]:offsets[r + 1]] for r in range(len(reference))]
        best, best_cost = -1, np.inf
        for r in np.argsort(bounds, kind="stable"):
            if bounds[r] > best_cost:
                break
            rows, cols = linear_sum_assignment(blocks[r])
            cost = blocks[r][rows, cols].mean()
            if cost < best_cost or (cost == best_cost and r < best):
                best, best_cost = int(r), float(cost)
        nearest[g], costs[g] = best, best_cost
    return nearest, costs


def labels_match(a: Sequence[int], b: Sequence[int], match: str = "ordered") -> bool:
    if match not in MATCHES:
        raise ValueError(f"match must be one of {', '.join(MATCHES)}, got {match!r}")
    return list(a) == list(b) if match == "ordered" else set(a) == set(b)


def semantic_consistency(generated: Sequence, generated_labels: Sequence[Sequence[int]], reference: Sequence,
                         reference_labels: Sequence[Sequence[int]], match: str = "ordered") -> float:
    """The share of generated sequences whose conditioning labels equal those of the nearest reference."""
    if len(generated) != len(generated_labels) or len(reference) != len(reference_labels):
        raise ValueError("each sequence needs its label list")
    if not len(generated) or not len(reference):
        raise ValueError("semantic consistency needs generated and reference sequences")
    labels_match([], [], match)  # validate ``match`` before the work
    nearest, _ = nearest_references(generated, reference)
    return float(np.mean([labels_match([int(x) for x in generated_labels[g]],
                                       [int(x) for x in reference_labels[r]], match)
                          for g, r in enumerate(nearest)]))
