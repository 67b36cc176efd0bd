import errno
import logging
import os

import numpy as np
import pytest

from prepare.errors import PrepareError
from prepare.formats import openpose
from prepare.joints import BODY_25

from conftest import DATA


def test_real_v13_video_frames_two_people():
    people = openpose.read_file(DATA / "kabeposter" / "kabeposter_000000000000_keypoints.json")
    assert people.shape == (2, 25, 3)
    assert people[0, 0].tolist() == pytest.approx([1042.44, 341.911, 0.920342])
    # 0,0,0 marks a missing joint: RKnee of the first person.
    assert people[0, BODY_25.index("RKnee")].tolist() == [0, 0, 0]


def test_real_v12_single_person_with_face_and_hands():
    people = openpose.read_file(DATA / "openpose_body25_v1.2_spin_im1010_keypoints.json")
    assert people.shape == (1, 25, 3)
    assert people[0, 0, :2].tolist() == pytest.approx([66.4171, 47.0342])


def test_read_video_folder_of_real_files():
    kp = openpose.read_video(DATA / "kabeposter", 6)
    assert kp.people.shape[:3] == (6, 2, 25)
    assert kp.present.tolist() == [True] * 5 + [False]  # frame 5 has no file
    assert kp.count.tolist() == [2, 2, 2, 2, 2, 0]


def test_frame_index_from_file_name():
    assert openpose.frame_index("46GP8_000000000017_keypoints.json") == 17
    assert openpose.frame_index("my_video_000000001234_keypoints.json") == 1234
    assert openpose.frame_index("46GP8_17_keypoints.json") is None
    assert openpose.frame_index("notes.txt") is None


def test_coco_18_is_mapped_into_body_25():
    coco = np.arange(54, dtype=float).reshape(18, 3) + 1
    text = '{"version":1.0,"people":[{"pose_keypoints":[%s]}]}' % ",".join(map(str, coco.ravel()))
    people = openpose.parse(text.encode(), "coco.json")
    assert people.shape == (1, 25, 3)
    assert people[0, BODY_25.index("MidHip")].tolist() == [0, 0, 0]
    assert people[0, BODY_25.index("LAnkle")].tolist() == coco[13].tolist()
    assert people[0, BODY_25.index("LEar")].tolist() == coco[17].tolist()


def test_no_people_and_empty_body():
    assert openpose.parse(b'{"version":1.3,"people":[]}', "x").shape == (0, 25, 3)
    assert openpose.parse(b'{"version":1.3,"people":[{"pose_keypoints_2d":[]}]}', "x").shape == (0, 25, 3)


@pytest.mark.parametrize("text, problem", [
    (b'{"version":1.3,"people":[{"pose_', "not valid JSON"),
    (b'{"version":1.3,"people":[{"pose_keypoints_2d":[1,2,3]}]}', "has 3 values, expected 75"),
    (b'{"version":1.3}', 'no "people"'),
    (b'{"people":[{"pose_keypoints_2d":["a"' + b",1" * 74 + b"]}]}", "not numbers"),
])
def test_bad_files_name_the_file_and_problem(text, problem):
    with pytest.raises(PrepareError, match=problem) as info:
        openpose.parse(text, "openpose/46GP8/46GP8_000000000017_keypoints.json")
    assert str(info.value).startswith("openpose/46GP8/46GP8_000000000017_keypoints.json: ")


def test_corrupt_file_drops_its_frame_with_a_warning(tmp_path, caplog):
    good = openpose.format_file(np.ones((1, 25, 3)))
    for f in range(3):
        (tmp_path / f"v_{f:012d}_keypoints.json").write_text(good if f != 1 else good[:40])
    with caplog.at_level(logging.WARNING):
        kp = openpose.read_video(tmp_path, 3)
    assert kp.present.tolist() == [True, False, True]
    assert "v_000000000001_keypoints.json" in kp.problems[1]
    assert "v_000000000001_keypoints.json" in caplog.text


def test_format_matches_openpose_and_round_trips():
    people = np.array([[[1042.44, 341.911, 0.920342]] * 25])
    text = openpose.format_file(people)
    assert text.startswith('{"version":1.3,"people":[{"person_id":[-1],"pose_keypoints_2d":[1042.44,341.911,0.920342,')
    assert np.allclose(openpose.parse(text.encode(), "x"), people)


def test_a_fifo_a_symlink_or_a_huge_file_drops_its_frame_and_the_rest_is_read(tmp_path, monkeypatch):
    good = openpose.format_file(np.ones((1, 25, 3)))
    for frame in range(5):
        (tmp_path / f"v_{frame:012d}_keypoints.json").write_text(good)
    (tmp_path / "v_000000000001_keypoints.json").unlink()
    os.mkfifo(tmp_path / "v_000000000001_keypoints.json")  # reading it would wait for a writer forever
    (tmp_path / "v_000000000002_keypoints.json").unlink()
    (tmp_path / "v_000000000002_keypoints.json").symlink_to("/etc/hostname")
    (tmp_path / "v_000000000003_keypoints.json").write_text(good + " ")
    kp = openpose.read_video(tmp_path, 5, max_file_bytes=len(good))
    assert kp.present.tolist() == [True, False, False, False, True]
    assert "000000000001_keypoints.json: not a regular file" in kp.problems[1]
    assert "000000000002_keypoints.json: is a symbolic link" in kp.problems[2]
    assert f"000000000003_keypoints.json: {len(good) + 1:,} bytes, more than the {len(good):,}" in kp.problems[3]


def test_an_io_error_is_the_machines_and_is_raised_not_taken_as_a_bad_frame(tmp_path, monkeypatch):
    good = openpose.format_file(np.ones((1, 25, 3)))
    for frame in range(2):
        (tmp_path / f"v_{frame:012d}_keypoints.json").write_text(good)
    real = openpose._read

    def failing(name, *args):
        if name.endswith("1_keypoints.json"):
            raise OSError(errno.EACCES, "Permission denied")  # what a user without root gets
        return real(name, *args)

    monkeypatch.setattr(openpose, "_read", failing)
    kp = openpose.read_video(tmp_path, 2)
    assert kp.present.tolist() == [True, False] and "cannot read (Permission denied)" in kp.problems[1]
    monkeypatch.setattr(openpose, "_read", lambda *a: (_ for _ in ()).throw(OSError(errno.EIO, "Input/output error")))
    with pytest.raises(OSError, match="Input/output error"):
        openpose.read_video(tmp_path, 2)
