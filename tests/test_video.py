import pytest

from prepare.errors import PrepareError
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
