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


def test_repeat_gives_the_mean_and_the_95_percent_interval():
    values = iter(range(1, 21))
    seen = []

    def fn(rng):
        seen.append(rng.integers(1 << 30))
        return next(values)

    mean, interval = metrics.repeat(fn, times=20, seed=0)
    assert mean == 10.5
    assert interval == pytest.approx(1.96 * np.std(np.arange(1, 21)) / np.sqrt(20))
    assert len(set(seen)) == 20  # a different generator each time
    assert metrics.repeat(lambda rng: rng.normal(), 5, seed=1) == metrics.repeat(lambda rng: rng.normal(), 5, seed=1)


def test_hungarian_matching_recovers_a_planted_permutation():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(40, 12))
    order = rng.permutation(40)
    cost, pairs = metrics.matching_cost(a[order], a)
    assert cost == pytest.approx(0.0, abs=1e-9)
    assert np.array_equal(pairs[:, 1], order[pairs[:, 0]])
    # rectangular: the 25 frames of a subset each find their own frame among the 40
    subset = rng.choice(40, 25, replace=False)
    cost, pairs = metrics.matching_cost(a[subset] + 1e-3, a)
    assert len(pairs) == 25 and np.array_equal(pairs[:, 1], subset[pairs[:, 0]])
    assert cost == pytest.approx(1e-3 * np.sqrt(12), rel=1e-6)  # normalised by the matched pairs


def _references(rng, count=12):
    lengths = rng.integers(20, 40, count)
    return [rng.normal(size=(n, 9)) + rng.normal(size=9) for n in lengths]


def test_nearest_references_are_exact():
    rng = np.random.default_rng(1)
    reference = _references(rng)
    generated = [rng.normal(size=(int(n), 9)) for n in rng.integers(10, 50, 8)]
    nearest, costs = metrics.nearest_references(generated, reference)
    for g, sequence in enumerate(generated):
        brute = [metrics.matching_cost(sequence, r)[0] for r in reference]
        assert nearest[g] == int(np.argmin(brute)) and costs[g] == pytest.approx(min(brute))


def test_semantic_consistency():
    rng = np.random.default_rng(2)
    reference = _references(rng)
    labels = [[i, i + 20, i % 3 + 40] for i in range(len(reference))]  # no list reads the same reversed
    copies = [r[rng.permutation(len(r))] + rng.normal(scale=0.05, size=r.shape) for r in reference]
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


def test_semantic_consistency_is_fast_on_a_few_hundred_references():
    import time
    rng = np.random.default_rng(3)
    reference = [rng.normal(size=(100, 75)) + rng.normal(size=75) for _ in range(300)]
    labels = [[i % 7] for i in range(300)]
    generated = [reference[i][rng.permutation(100)] + rng.normal(scale=0.1, size=(100, 75)) for i in range(0, 300, 30)]
    started = time.perf_counter()
    assert metrics.semantic_consistency(generated, labels[::30], reference, labels) == 1.0
    assert time.perf_counter() - started < 5.0
