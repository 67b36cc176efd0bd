"""The evaluation metrics: FID, accuracy, diversity, multimodality, repetitions, semantic consistency."""

import numpy as np
import pytest

from prepare.rtvae import metrics


def test_fid_is_zero_for_identical_sets_and_grows_with_a_mean_shift():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(400, 6)) @ rng.normal(size=(6, 6))
    assert abs(metrics.fid(a, a)) < 1e-6
    shifts = [0.5, 1.0, 2.0, 4.0]
    values = [metrics.fid(a, a + s) for s in shifts]
    assert all(x < y for x, y in zip(values, values[1:]))
    for s, value in zip(shifts, values):  # equal covariances: the distance is the squared mean difference
        assert value == pytest.approx(6 * s * s, rel=1e-6)


def test_fid_counts_a_covariance_difference():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(5000, 3))
    # N(0, I) against N(0, 4 I): Tr(I + 4I - 2 * 2I) = 3
    assert metrics.fid(a, 2 * rng.normal(size=(5000, 3))) == pytest.approx(3.0, abs=0.3)


def test_accuracy_takes_indices_or_logits():
    assert metrics.accuracy([1, 2, 3, 3], [1, 2, 0, 3]) == 0.75
    assert metrics.accuracy(np.eye(4)[[1, 2, 3, 3]], [1, 2, 0, 3]) == 0.75


def test_diversity_and_multimodality_follow_actor():
    # the vertices of a regular simplex: every two distinct points are sqrt(2) apart, and a pair drawn
    # with replacement coincides with probability 1/n
    n = 8
    points = np.eye(n)
    rng = np.random.default_rng(0)
    assert metrics.diversity(points, rng, pairs=40000) == pytest.approx(np.sqrt(2) * (1 - 1 / n), rel=0.02)
    # the definition, draw for draw
    rng = np.random.default_rng(3)
    first, second = rng.integers(0, n, 200), rng.integers(0, n, 200)
    expected = np.linalg.norm(points[first] - points[second], axis=1).mean()
    assert metrics.diversity(points, np.random.default_rng(3)) == pytest.approx(expected)
    # two classes: class 0 a simplex scaled by 1, class 1 by 3 (4 points each); a class's pairs stay inside it
    features = np.concatenate([np.eye(4), 3 * np.eye(4) + 10])
    labels = np.array([0] * 4 + [1] * 4)
    want = np.mean([np.sqrt(2) * (1 - 1 / 4), 3 * np.sqrt(2) * (1 - 1 / 4)])
    assert metrics.multimodality(features, labels, np.random.default_rng(0), pairs=40000) == pytest.approx(want,
                                                                                                             rel=0.02)
    # every class a single repeated point: no spread within classes, plenty between them
    same = np.repeat(np.eye(3) * 5, 4, axis=0)
    same_labels = np.repeat(np.arange(3), 4)
    assert metrics.multimodality(same, same_labels, np.random.default_rng(0)) == 0.0
    assert metrics.diversity(same, np.random.default_rng(0)) > 2.0


def test_the_interval_is_student_t_over_the_values():
    # Two known seeds: mean 2, s = sqrt(2) (ddof 1), t(0.975, 1) = 12.7062: the half-width is 12.7062.
    mean, interval = metrics.summarise([1.0, 3.0])
    assert mean == 2.0 and interval == pytest.approx(12.7062, abs=1e-4)
    assert metrics.summarise([4.0, 5.0, 9.0])[1] == pytest.approx(4.3027 * np.std([4, 5, 9], ddof=1) / np.sqrt(3),
                                                                  rel=1e-4)
    assert np.isnan(metrics.summarise([7.0])[1]) and metrics.summarise([7.0])[0] == 7.0  # one value: no interval


def test_boundaries_and_durations_against_the_annotated_partition():
    annotated = [[30, 60], [20, 40, 60], [60]]  # the 1-action window does not count
    assert metrics.boundary_error(annotated, annotated) == 0 and metrics.duration_distance(annotated, annotated) == 0
    moved = [[40, 60], [20, 30, 60], [60]]  # 10 frames off, and (0 + 10) / 2 = 5 frames off
    assert metrics.boundary_error(moved, annotated) == pytest.approx((10 + 5) / 2)
    # K = 2: durations {40, 20} against {30, 30}: W1 = 10; K = 3: {20, 10, 30} against {20, 20, 20}: 20 / 3
    assert metrics.duration_distance(moved, annotated) == pytest.approx((10 + 20 / 3) / 2)
    # the same durations in another order: a distance of 0, an error of 20 frames
    assert metrics.duration_distance([[40, 60]], [[20, 60]]) == 0 and metrics.boundary_error([[40, 60]], [[20, 60]]) == 20
    assert metrics.boundary_error([[60]], [[60]]) is None and metrics.duration_distance([[60]], [[60]]) is None
    with pytest.raises(ValueError):
        metrics.boundary_error([[30, 50]], [[30, 60]])


def test_repeat_gives_the_mean_and_the_95_percent_interval():
    values = iter(range(1, 21))
    seen = []

    def fn(rng):
        seen.append(rng.integers(1 << 30))
        return next(values)

    mean, interval = metrics.repeat(fn, times=20, seed=0)
    assert mean == 10.5
    assert interval == pytest.approx(2.0930 * np.std(np.arange(1, 21), ddof=1) / np.sqrt(20), rel=1e-4)
    assert len(set(seen)) == 20  # a different generator each time
    assert metrics.repeat(lambda rng: rng.normal(), 5, seed=1) == metrics.repeat(lambda rng: rng.normal(), 5, seed=1)


def naive_dtw(d: np.ndarray) -> float:
    """The symmetric step pattern, cell by cell, from D(-1, -1) = 0, normalised by T1 + T2."""
    t1, t2 = d.shape
    cost = np.full((t1 + 1, t2 + 1), np.inf)
    cost[0, 0] = 0.0
    for i in range(1, t1 + 1):
        for j in range(1, t2 + 1):
            here = d[i - 1, j - 1]
            cost[i, j] = min(cost[i - 1, j - 1] + 2 * here, cost[i - 1, j] + here, cost[i, j - 1] + here)
    return cost[t1, t2] / (t1 + t2)


def test_dtw_equals_a_naive_double_loop():
    rng = np.random.default_rng(0)
    for _ in range(60):
        t1, t2 = rng.integers(1, 14, 2)
        d = rng.random((t1, t2)) * rng.integers(1, 5, (t1, t2))
        assert metrics.dtw_costs(d[None])[0] == pytest.approx(naive_dtw(d), rel=1e-12)
    d = rng.random((6, 9, 11))  # references padded to a common length: each uses its own columns
    lengths = [11, 1, 4, 7, 11, 2]
    d[1, :, 1:] = -1e9  # what lies past a reference's end is never read
    assert np.allclose(metrics.dtw_costs(d, lengths), [naive_dtw(d[r, :, :n]) for r, n in enumerate(lengths)])
    assert metrics.dtw_costs(np.zeros((1, 5, 3)))[0] == 0.0
    # one step kind at a time: a single row is entered once and crosses every column with weight 1
    assert metrics.dtw_costs(np.array([[[1.0, 2.0, 3.0]]]))[0] == pytest.approx((2 * 1 + 2 + 3) / 4)
    with pytest.raises(ValueError):
        metrics.dtw_costs(d, [12] * 6)


def test_dtw_keeps_the_order_that_hungarian_matching_ignores():
    from scipy.optimize import linear_sum_assignment

    rng = np.random.default_rng(1)
    walk = np.cumsum(rng.normal(size=(40, 12)), axis=0)  # a motion: each pose near the one before
    sequence = walk + rng.normal(scale=0.05, size=walk.shape)
    reversal = walk[::-1]
    hungarian = [metrics.pose_distances(sequence, r)[linear_sum_assignment(metrics.pose_distances(sequence, r))].sum()
                 for r in (reversal, walk)]
    assert hungarian[0] == pytest.approx(hungarian[1], rel=1e-12)  # a permutation of frames: no difference
    nearest, costs = metrics.nearest_references([sequence], [reversal, walk])  # the reversal first: ties go to it
    assert nearest[0] == 1 and costs[0] < 0.1 * metrics.dtw_costs(metrics.pose_distances(sequence, reversal)[None])[0]
    halves = [walk[:20], walk[20:]]  # [A, B] finds [A, B], not [B, A]
    labels = [[1, 0], [0, 1]]
    ab, ba = np.concatenate(halves), np.concatenate(halves[::-1])
    assert metrics.semantic_consistency([ab + 0.01], [[0, 1]], [ba, ab], labels) == 1.0


def _references(rng, count=12):
    lengths = rng.integers(20, 40, count)
    return [np.cumsum(rng.normal(size=(n, 9)), axis=0) + rng.normal(size=9) for n in lengths]


def _warped(rng, sequence, noise=0.05):
    """The sequence at another pace (frames dropped and repeated), with noise."""
    frames = np.sort(rng.choice(len(sequence), int(len(sequence) * rng.uniform(0.7, 1.3))))
    return sequence[frames] + rng.normal(scale=noise, size=(len(frames), sequence.shape[1]))


def test_nearest_references_are_exact():
    rng = np.random.default_rng(1)
    reference = _references(rng, 40)
    generated = [rng.normal(size=(int(n), 9)) for n in rng.integers(10, 50, 6)]
    generated += [_warped(rng, reference[i], noise=2.0) for i in (3, 17, 30)]
    for batch in (1, 7, 64):
        nearest, costs = metrics.nearest_references(generated, reference, batch=batch)
        for g, sequence in enumerate(generated):
            brute = [naive_dtw(metrics.pose_distances(sequence, r)) for r in reference]
            assert nearest[g] == int(np.argmin(brute)) and costs[g] == pytest.approx(min(brute), rel=1e-9)
    twice = reference[:5] + reference[:5]  # equal costs: the lowest index
    assert metrics.nearest_references([reference[2] + 0.1], twice)[0][0] == 2


def test_semantic_consistency():
    rng = np.random.default_rng(2)
    reference = _references(rng)
    labels = [[i, i + 20, i % 3 + 40] for i in range(len(reference))]  # no list reads the same reversed
    copies = [_warped(rng, r) for r in reference]
    assert metrics.semantic_consistency(copies, labels, reference, labels) == 1.0
    swapped = labels[1:] + labels[:1]  # every copy conditioned on another sequence's labels
    assert metrics.semantic_consistency(copies, swapped, reference, labels) == 0.0
    # a reversed label list matches as a set, not in order
    reversed_labels = [list(reversed(x)) for x in labels]
    assert metrics.semantic_consistency(copies, reversed_labels, reference, labels, match="set") == 1.0
    assert metrics.semantic_consistency(copies, reversed_labels, reference, labels, match="ordered") == 0.0
    half = reversed_labels[:6] + labels[6:]
    assert metrics.semantic_consistency(copies, half, reference, labels) == 0.5
    with pytest.raises(ValueError):
        metrics.semantic_consistency(copies, labels, reference, labels, match="bag")


def test_semantic_consistency_leaves_the_source_out():
    rng = np.random.default_rng(3)
    reference = _references(rng)
    labels = [[i % 4, 9] for i in range(len(reference))]  # every list shared by a quarter of the references
    itself = list(range(len(reference)))
    # The references themselves: each finds itself unless it is left out.
    assert metrics.semantic_consistency(reference, labels, reference, labels) == 1.0
    left_out = metrics.semantic_consistency(reference, labels, reference, labels, exclude=itself)
    assert left_out < 1.0
    nearest, _ = metrics.nearest_references(reference, reference, exclude=itself)
    assert all(n != i for i, n in enumerate(nearest))
    # chance: the share of the other references with the same list
    n = len(reference)
    shares = [(sum(1 for r in range(n) if r % 4 == g % 4) - 1) / (n - 1) for g in range(n)]
    assert metrics.semantic_chance(labels, labels, exclude=itself) == pytest.approx(np.mean(shares))
    assert metrics.semantic_chance(labels, labels) == pytest.approx(np.mean([sum(r % 4 == g % 4 for r in range(n)) / n
                                                                           for g in range(n)]))


def test_semantic_consistency_is_fast_on_a_few_hundred_references():
    import time
    rng = np.random.default_rng(3)
    reference = [np.cumsum(rng.normal(size=(100, 75)), axis=0) * 0.1 + rng.normal(size=75) for _ in range(300)]
    labels = [[i % 7] for i in range(300)]
    generated = [_warped(rng, reference[i], noise=0.1) for i in range(0, 300, 30)]
    started = time.perf_counter()
    assert metrics.semantic_consistency(generated, labels[::30], reference, labels) == 1.0
    assert time.perf_counter() - started < 5.0


def _log_probs(rng, owners, classes=6, sharp=3.0):
    """(T, C) log-probabilities with each frame's class (``owners``) the likeliest, plus noise."""
    logits = rng.normal(size=(len(owners), classes))
    logits[np.arange(len(owners)), owners] += sharp
    return logits - np.log(np.exp(logits).sum(1, keepdims=True))


def test_the_alignment_recovers_planted_boundaries():
    rng = np.random.default_rng(4)
    owners = np.repeat([3, 1, 4, 1], [20, 25, 10, 15])  # a repeated class, not next to itself
    log_probs = _log_probs(rng, owners)
    assert metrics.align(log_probs, [3, 1, 4, 1], 5) == [20, 45, 55, 70]
    ends = metrics.align(log_probs, [3, 1, 4, 1], 12)  # the 10-frame action gets its 12, around its own frames
    assert ends[0] == 20 and ends[2] - ends[1] == 12 and ends[1] <= 45 and ends[2] >= 55 and ends[3] == 70
    ends = metrics.align(log_probs, [3, 5, 1, 4, 1], 6)  # an asked action the frames never show: still 6 frames
    assert ends[1] - ends[0] == 6 and 14 <= ends[1] <= 26 and ends[2:] == [45, 55, 70]
    ends = metrics.align(log_probs, [4, 3], 7)  # asked in the other order: monotone all the same
    assert ends[-1] == 70 and 7 <= ends[0] <= 63
    assert metrics.align(log_probs, [2], 1) == [70]
    assert metrics.least_frames(70, 4, 15) == 15 and metrics.least_frames(40, 4, 15) == 10
    assert metrics.least_frames(3, 4, 15) == 1
    with pytest.raises(ValueError):
        metrics.align(log_probs, [1, 2, 3], 24)  # 72 frames asked of 70


def test_the_alignment_is_the_best_segmentation():
    import itertools

    rng = np.random.default_rng(5)
    for _ in range(150):
        frames = int(rng.integers(1, 12))
        count = int(rng.integers(1, min(frames, 4) + 1))
        least = int(rng.integers(1, frames // count + 1))
        log_probs = np.log(rng.dirichlet(np.ones(5), frames))
        labels = rng.integers(0, 5, count).tolist()

        def score(ends):
            return sum(log_probs[a:b, label].sum() for label, a, b in zip(labels, [0, *ends[:-1]], ends))

        every = [[*cuts, frames] for cuts in itertools.combinations(range(1, frames), count - 1)
                 if all(b - a >= least for a, b in zip([0, *cuts], [*cuts, frames]))]
        ends = metrics.align(log_probs, labels, least)
        assert ends in every and score(ends) == pytest.approx(max(score(e) for e in every), abs=1e-9)


def test_frame_share_and_order():
    predicted = np.array([3] * 10 + [7] * 5 + [3] * 5 + [9] * 10)  # 30 frames, asked [3, 7, 9] with ends
    assert metrics.frame_share(predicted, [3, 7, 9], [10, 20, 30]) == pytest.approx(np.mean([10, 5, 10]) / 10)
    assert metrics.frame_share(predicted, [3, 8, 9], [10, 20, 30]) == pytest.approx(np.mean([10, 0, 10]) / 10)
    assert metrics.frame_share(np.full(30, 3), [3], [30]) == 1.0
    assert metrics.frame_share(np.full(30, 3), [3, 7], [25, 30]) == pytest.approx((25 + 0) / 2 / 15)  # of T / K
    scores = np.full((30, 12), -5.0)
    scores[np.arange(30), predicted] = 0.0
    assert metrics.in_order(scores, [3, 7, 3, 9], 3)
    assert not metrics.in_order(scores, [3, 7, 9], 3)  # 3 comes back after 7
    assert metrics.in_order(scores, [3, 9], 6) and not metrics.in_order(scores, [3, 7, 9], 6)  # 7 and 3 dropped
    blip = np.full((30, 12), -5.0)
    blip[np.arange(30), [3] * 10 + [9] * 2 + [7] * 8 + [9] * 10] = 0.0
    assert metrics.in_order(blip, [3, 7, 9], 3) and not metrics.in_order(blip, [3, 7, 9], 1)  # a 2-frame blip
    assert not metrics.in_order(scores, [7, 3, 9], 1)
    scores[:, 11] = 1.0  # an unasked class is not a frame's argmax
    assert metrics.in_order(scores, [3, 3, 7, 3, 9], 1)  # consecutive repeats asked merge
