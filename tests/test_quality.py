import warnings

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from prepare.rules import quality
from prepare.geometry import vectors
from prepare.geometry.joints import BODY_25

PARAMS = quality.FilterParams()  # tau 1, min_confidence 0.1, max_bad_joints 10, head 0.2 m


def frame_with(offsets_px, confidence=0.9):
    """One frame: projected joints at 0, keypoints shifted by offsets_px (per joint) along x."""
    projected = np.zeros((1, 25, 2))
    keypoints = np.zeros((1, 25, 3))
    keypoints[0, :, 0] = offsets_px
    keypoints[0, :, 2] = confidence
    return projected, keypoints


def test_scale_and_deviation_by_hand():
    # 100 px per metre at the head -> one head size is 20 px; a 30 px miss is 1.5 head sizes.
    projected, keypoints = frame_with(np.full(25, 30.0))
    assert quality.deviation(projected, keypoints, np.array([100.0]), 0.2)[0, 0] == pytest.approx(1.5)


def test_a_frame_is_bad_with_more_than_ten_bad_joints():
    compared = PARAMS.compared()
    assert len(compared) == 22 and BODY_25.index("Neck") not in compared
    offsets = np.zeros(25)
    offsets[compared[:10]] = 25.0  # 10 joints at 1.25 head sizes: not more than 10 -> good
    verdict = quality.judge(*frame_with(offsets), np.array([100.0]), PARAMS)
    assert verdict.bad_joints.tolist() == [10] and not verdict.bad[0]
    offsets[compared[10]] = 25.0  # 11 -> bad
    assert quality.judge(*frame_with(offsets), np.array([100.0]), PARAMS).bad[0]


def test_excluded_joints_do_not_count():
    offsets = np.zeros(25)
    offsets[PARAMS.compared()[:10]] = 25.0
    offsets[[BODY_25.index(n) for n in ("Neck", "RHip", "LHip")]] = 500.0
    assert not quality.judge(*frame_with(offsets), np.array([100.0]), PARAMS).bad[0]


def test_exactly_tau_is_not_bad_and_low_confidence_is():
    projected, keypoints = frame_with(np.full(25, 20.0))  # exactly 1.0 head size everywhere
    assert quality.judge(projected, keypoints, np.array([100.0]), PARAMS).bad_joints.tolist() == [0]
    projected, keypoints = frame_with(np.zeros(25), confidence=0.09)
    verdict = quality.judge(projected, keypoints, np.array([100.0]), PARAMS)
    assert verdict.bad_joints.tolist() == [22] and verdict.bad[0] and np.isnan(verdict.median_deviation[0])


def test_which_part_of_the_rule_dropped_a_frame():
    compared = PARAMS.compared()
    frames = []
    for far, unsure in [(11, 0), (0, 11), (6, 6), (11, 11), (3, 3)]:  # deviation, confidence, both, both, kept
        projected, keypoints = frame_with(np.zeros(25))
        keypoints[0, compared[:far], 0] = 25.0  # 1.25 head sizes: beyond tau
        keypoints[0, compared[far:far + unsure], 2] = 0.05  # below min_confidence
        frames.append((projected, keypoints))
    projected, keypoints = (np.concatenate(a) for a in zip(*frames))
    verdict = quality.judge(projected, keypoints, np.full(5, 100.0), PARAMS)
    assert verdict.unsure.tolist() == [0, 11, 6, 11, 3] and verdict.bad_joints.tolist() == [11, 11, 12, 22, 6]
    assert [quality.PARTS[p] for p in verdict.part()] == ["deviation", "confidence", "both", "both", ""]


def test_median_deviation_of_confident_joints():
    offsets = np.arange(25, dtype=float) * 2  # deviation j / 10 head sizes
    verdict = quality.judge(*frame_with(offsets), np.array([100.0]), PARAMS)
    assert verdict.median_deviation[0] == pytest.approx(np.median(PARAMS.compared() / 10))


def test_best_person_prefers_the_match_over_the_first_listed():
    projected = np.zeros((2, 25, 2))
    people = np.zeros((2, 2, 25, 3))
    people[:, 0, :, 0] = 80.0  # a bystander, listed first
    people[:, 1, :, 0] = 2.0  # the subject
    people[..., 2] = 0.9
    chosen = quality.best_person(projected, people, np.array([2, 1]), np.array([100.0, 100.0]), 0.1)
    assert chosen.tolist() == [1, 0]  # frame 1 lists one person only


def test_decide_gives_one_reason_per_dropped_frame():
    status = np.zeros(100, np.uint8)
    status[5:8] = quality.NO_KEYPOINTS
    status[50:52] = quality.NO_FIT
    status[51] = quality.BAD_FIT
    bad = np.zeros(100, bool)
    bad[7:12] = True  # frame 7 has no keypoints too: the status comes first
    verdict = quality.FrameVerdict(np.zeros(100, int), np.zeros(100, int), np.zeros(100), bad, 10)
    reason = quality.decide(status, verdict, min_length=30)
    names = [quality.REASONS[r] if r >= 0 else "kept" for r in reason]
    assert names[:5] == ["short_segment"] * 5  # a good run of 5 frames
    assert names[5:8] == ["no_keypoints"] * 3 and names[8:12] == ["deviation"] * 4
    assert names[12:50] == ["kept"] * 38 and names[50:52] == ["no_fit", "bad_fit"]
    assert names[52:] == ["kept"] * 48
    assert (quality.decide(status, verdict, min_length=39)[12:50] == quality.REASONS.index("short_segment")).all()


def test_the_rule_from_the_stage_parameters():
    rule = quality.FilterParams.from_params({"version": 1, "tau": 2.0, "min_confidence": 0.2, "max_bad_joints": 3,
                                             "min_length": 5, "head_size_m": 0.25, "excluded_joints": ["Neck"]})
    assert rule == quality.FilterParams(2.0, 0.2, 3, 5, 0.25, ("Neck",))
    assert BODY_25.index("Neck") not in rule.compared() and len(rule.compared()) == 24


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 40), st.integers(0, 25), st.sampled_from([np.float32, np.float64]), st.integers(0, 2**32 - 1))
def test_the_median_of_each_row_is_numpys_nanmedian_to_the_bit(frames, joints, dtype, seed):
    rng = np.random.default_rng(seed)
    values = (rng.gamma(1.0, 2.0, (frames, joints)) * 10 ** rng.uniform(-3, 3)).astype(dtype)
    values[rng.random(values.shape) < rng.uniform(0, 1)] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows
        expected = np.nanmedian(values, axis=1) if values.size else np.full(frames, np.nan, dtype)
    found = quality.median_of_rows(values)
    assert found.dtype == expected.dtype and np.array_equal(found, expected, equal_nan=True)


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 30), st.sampled_from([2, 3]), st.sampled_from([np.float32, np.float64]),
       st.integers(0, 2**32 - 1))
def test_vector_lengths_are_numpys_norm_to_the_bit(rows, size, dtype, seed):
    rng = np.random.default_rng(seed)
    v = (rng.normal(size=(rows, 25, size)) * 10 ** rng.uniform(-4, 4, (rows, 25, 1))).astype(dtype)
    v[rng.random(v.shape) < 0.05] = np.nan
    found = vectors.lengths(v)
    assert found.dtype == dtype and np.array_equal(found, np.linalg.norm(v, axis=-1), equal_nan=True)
