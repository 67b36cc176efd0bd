import numpy as np
import pytest

from prepare.rules import segments
from prepare.rules.segments import FrameRange


def test_runs():
    assert segments.runs(np.array([1, 1, 0, 1, 0, 0, 1], bool)) == [(0, 2), (3, 4), (6, 7)]
    assert segments.runs(np.zeros(3, bool)) == []


def test_the_float_trap_4_20_s_at_30_fps():
    assert segments.action_frames(0.0, 4.20, 30.0, 1000) == (0, 126)  # frame 126 is at exactly 4.2 s: excluded
    assert segments.action_frames(4.20, 5.0, 30.0, 1000) == (126, 150)  # ... and is the next action's first


def test_float_products_that_overshoot():
    # 2.2 * 25 is 55.00000000000001 in floats: a float ceil would start the action one frame late.
    assert segments.action_frames(2.2, 2.24, 25.0, 1000) == (55, 56)
    assert segments.action_frames(0.0, 2.2, 25.0, 1000) == (0, 55)  # ... and end it one frame late


def test_29_97_fps():
    fps = 30000 / 1001
    assert segments.exact_fps(fps) == segments.Fraction(30000, 1001)
    # 1.001 s is frame 30 exactly: it starts there and ends before it.
    assert segments.action_frames(1.001, 2.002, fps, 1000) == (30, 60)
    assert segments.action_frames(0.0, 10.0, fps, 1000) == (0, 300)  # 299.7 -> frames 0..299


def test_clipping_and_start_after_end():
    assert segments.action_frames(5.0, 40.0, 24.0, 240) == (120, 240)  # end past the video
    assert segments.action_frames(-1.0, 1.0, 24.0, 240) == (0, 24)
    assert segments.action_frames(18.0, 10.0, 24.0, 240) is None
    assert segments.action_frames(20.0, 25.0, 24.0, 240) == (240, 240)  # starts after the end: empty


def test_remap_onto_a_segment():
    actions = [FrameRange("c002", 50, 80), FrameRange("c001", 0, 30), FrameRange("c003", 100, 120),
               FrameRange("c000", 10, 60)]
    kept = segments.remap(actions, 20, 100)
    assert kept == [FrameRange("c000", 0, 40), FrameRange("c001", 0, 10), FrameRange("c002", 30, 60)]
    assert segments.format_actions(kept) == "c000 0 40;c001 0 10;c002 30 60"
    assert segments.parse_actions(segments.format_actions(kept)) == kept


@pytest.mark.parametrize("value", [0.1, 4.2, 11.9, 18.9308559245, 33.8333333333])
def test_exact_decimals(value):
    assert float(segments.exact(value)) == value


def test_annotated_actions_keep_the_good_and_say_why_the_others_go():
    times = segments.format_times([("c001", 0.0, 4.2), ("c999", 1.0, 2.0), ("c002", 5.0, 3.0), ("c003", 20.0, 25.0),
                                   ("c004", 9.5, 40.0)])
    assert segments.parse_times(times)[0] == ("c001", 0.0, 4.2) and "c001 0.0 4.2;" in times
    kept, dropped = segments.annotated_actions(times, 30.0, 300, {"c001", "c002", "c003", "c004"})
    assert kept == [FrameRange("c001", 0, 126, (0.0, 4.2)), FrameRange("c004", 285, 300, (9.5, 40.0))]
    assert [d[0] for d in dropped] == ["c999", "c002", "c003"]
    assert [d[3] for d in dropped] == ["unknown_label", "start_after_end", "outside_video"]
    assert segments.annotated_actions("", 30.0, 300, {"c001"}) == ([], [])


def test_actions_resampled_from_their_seconds_by_the_remaps_rule():
    from fractions import Fraction
    # a segment starting at source frame 30 of a 30 fps video (1 s), resampled to 20 fps, 40 frames long
    found = segments.resampled_actions([("c001", 0.5, 1.52), ("c002", 1.52, 2.5), ("c003", 3.1, 4.0)],
                                       Fraction(1), Fraction(20), 40)
    # frame k is at 1 + k / 20 s: c001 covers k with 1 + k/20 < 1.52 (k <= 10); c002 from k = 11 to 29
    assert found == [FrameRange("c001", 0, 11, (0.5, 1.52)), FrameRange("c002", 11, 30, (1.52, 2.5))]
