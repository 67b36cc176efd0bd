import cv2
import pytest

from prepare.core.errors import PrepareError
from prepare.formats import video


def test_probe_and_grab_sample_videos(charades_raw):
    info = video.probe(charades_raw / "Charades_v1_480" / "S0002.mp4")
    assert info.fps == pytest.approx(29.97, abs=1e-3) and info.frames == 300 and (info.width, info.height) == (320, 240)
    assert video.grab(charades_raw / "Charades_v1_480" / "S0002.mp4", 299).shape == (240, 320, 3)


def test_missing_empty_and_truncated(tmp_path, charades_raw):
    with pytest.raises(PrepareError, match="video not found"):
        video.probe(tmp_path / "none.mp4")
    (tmp_path / "empty.mp4").touch()
    with pytest.raises(PrepareError, match="empty.mp4: video file is empty"):
        video.probe(tmp_path / "empty.mp4")
    with pytest.raises(PrepareError, match="S0005.mp4: OpenCV cannot open"):
        video.probe(charades_raw / "Charades_v1_480" / "S0005.mp4")  # the sample's truncated video


def test_a_video_with_a_damaged_tail_is_probed_from_its_container_and_its_lost_frames_say_so(tmp_path):
    import cv2
    import numpy as np

    made = tmp_path / "whole.avi"  # AVI lists its frame count up front, as a fast-start MP4 does
    writer = cv2.VideoWriter(str(made), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    for _ in range(30):
        writer.write(np.random.default_rng(0).integers(0, 255, (48, 64, 3), np.uint8))
    writer.release()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(made.read_bytes()[: int(made.stat().st_size * 0.6)])
    assert video.probe(cut) == video.VideoInfo(30.0, 30, 64, 48)  # keypoints and fits of all 30 stay usable
    assert video.grab(cut, 0).shape == (48, 64, 3)
    with pytest.raises(PrepareError, match="cut.avi: frame 29 does not decode"):
        video.grab(cut, 29)


@pytest.mark.parametrize("claims", [{cv2.CAP_PROP_FRAME_COUNT: 2**40}, {cv2.CAP_PROP_FPS: 1e300},
                                    {cv2.CAP_PROP_FRAME_WIDTH: 100_000}])
def test_a_container_that_claims_what_no_video_holds_is_a_problem_of_that_video(monkeypatch, claims):
    """A crafted header could ask the report for a 100,000-pixel frame or the accounting for 2^40 frames."""
    values = {cv2.CAP_PROP_FPS: 30.0, cv2.CAP_PROP_FRAME_COUNT: 300, cv2.CAP_PROP_FRAME_WIDTH: 320,
              cv2.CAP_PROP_FRAME_HEIGHT: 240, **claims}

    class Claims:
        def get(self, prop):
            return values[prop]

        def release(self):
            pass

    monkeypatch.setattr(video, "_open", lambda path: Claims())
    with pytest.raises(PrepareError, match="beyond what this tool reads"):
        video.probe("crafted.mp4")


def test_frames_counted_from_keypoint_names_are_not_taken_from_a_stray_name():
    from prepare.pipeline import index
    names = [f"v_{f:012d}_keypoints.json" for f in range(5, 100)]  # the first five files are missing
    assert index._frames_named(names) == 100
    assert index._frames_named(names + ["v_999999999999_keypoints.json"]) == 96  # as many as there are files
    assert index._frames_named(["odd_keypoints.json"]) == 1
