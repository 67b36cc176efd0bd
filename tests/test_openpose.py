import csv
import errno
import json
import os
import shutil
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from prepare import sample
from prepare.core.errors import PrepareError
from prepare.formats import openpose, video
from prepare.geometry.joints import BODY_25
from prepare.pipeline import run_all

from conftest import DATA, make_context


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
    # Only ASCII digits: Arabic-Indic digits once became frame 1, and a superscript two stopped the stage
    assert openpose.frame_index("46GP8_00000000000\u0661_keypoints.json") is None
    assert openpose.frame_index("46GP8_00000000001\u00b2_keypoints.json") is None
    assert openpose.frame_index("46GP8_" + "\u0660" * 11 + "\u0661_keypoints.json") is None


def test_a_keypoint_file_whose_name_gives_no_frame_is_a_problem_of_that_file(tmp_path):
    person = '{"version":1.3,"people":[{"pose_keypoints_2d":[%s]}]}' % ",".join(["10,20,0.9"] * 25)
    for f in range(2):
        (tmp_path / f"v_{f:012d}_keypoints.json").write_text(person)
    odd = "v_00000000000\u0661_keypoints.json"  # Arabic-Indic one: not frame 1
    (tmp_path / odd).write_text('{"version":1.3,"people":[]}')
    kp = openpose.read_video(tmp_path, 2)
    assert kp.count.tolist() == [1, 1] and kp.present.all()  # frame 1 keeps its own file
    assert kp.unread == (f"{tmp_path / odd}: not named <stem>_<frame: 12 ASCII digits>_keypoints.json; not read",)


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


def test_a_corrupt_file_drops_its_frame_and_a_file_past_the_end_is_not_read(tmp_path):
    good = openpose.format_file(np.ones((1, 25, 3)))
    for f in (0, 1, 2, 5):
        (tmp_path / f"v_{f:012d}_keypoints.json").write_text(good if f != 1 else good[:40])
    kp = openpose.read_video(tmp_path, 3)
    assert kp.present.tolist() == [True, False, True]
    assert kp.problems[1].startswith(f"{tmp_path / 'v_000000000001_keypoints.json'}: not valid JSON")
    assert kp.unread == (f"{tmp_path / 'v_000000000005_keypoints.json'}: frame 5 is past the video's 3 frames; not read",)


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


# --- --keypoint_scale 3 and 4: normalised coordinates ------------------------------------------------------------

SCALE3 = DATA / "openpose_scale3"  # a real OpenPose 1.3 BODY_25 --video run with --keypoint_scale 3, and its render


def _real_scale3():
    info = video.probe(SCALE3 / "sitting_0.mp4")
    return openpose.read_video(SCALE3, info.frames), info.width, info.height


def _one_video(people: np.ndarray) -> openpose.VideoKeypoints:
    """(frames, people, 25, 3) keypoints, every row a person found."""
    frames, count = len(people), people.shape[1]
    return openpose.VideoKeypoints(np.asarray(people, np.float32), np.full(frames, count, np.int32),
                                   np.ones(frames, bool), {})


def _as_openpose_scales(pixels: np.ndarray, scale: int, width: int, height: int) -> np.ndarray:
    """Pixel keypoints as OpenPose writes them at ``--keypoint_scale`` 3 or 4 (keypointScaler.cpp: every joint
    is moved, the missing ones too)."""
    out = np.array(pixels, np.float64)
    out[..., :2] /= [width - 1, height - 1]
    if scale == 4:
        out[..., :2] = out[..., :2] * 2 - 1
    return out


def _rendered_joints(people: np.ndarray, count: np.ndarray, frames: list[int]) -> float:
    """The share of confident keypoints that land on a joint OpenPose drew in its rendered video (saturated colour)."""
    images = video.grab_frames(SCALE3 / "sitting_0.mp4", frames)
    on = []
    for f in frames:
        saturation = cv2.cvtColor(images[f], cv2.COLOR_BGR2HSV)[..., 1]
        height, width = saturation.shape
        for x, y, c in people[f, :count[f]].reshape(-1, 3):
            if c > 0.1:
                col, row = int(round(x)), int(round(y))
                inside = 0 <= col < width and 0 <= row < height
                on.append(inside and saturation[max(row - 1, 0):row + 2, max(col - 1, 0):col + 2].max() > 150)
    return float(np.mean(on))


def test_real_scale3_run_is_detected_and_rescaled_onto_openposes_own_render():
    kp, width, height = _real_scale3()
    assert (width, height, kp.present.sum()) == (480, 360, 300)
    assert openpose.keypoint_scale(kp, width, height, 0.1) == 3
    rescaled = openpose.to_pixels(kp, width, height, 0.1)
    assert rescaled.note == "keypoints normalised by OpenPose --keypoint_scale 3: rescaled to 480×360 pixels"
    confident = rescaled.people[..., 2] > 0.1
    xy = rescaled.people[..., :2][confident]
    assert xy.min() >= 0 and (xy.max(axis=0) <= [width - 1, height - 1]).all()
    assert (np.ptp(xy, axis=0) > [200, 150]).all()  # spread over the image, not squeezed into a pixel
    missing = rescaled.people[..., 2] == 0
    assert missing.any() and not rescaled.people[missing].any()  # missing joints stay 0,0,0
    frames = list(range(0, 300, 30))
    assert _rendered_joints(rescaled.people, kp.count, frames) > 0.95
    assert _rendered_joints(openpose.rescale(kp.people, 4, width, height), kp.count, frames) < 0.1  # not scale 4


@pytest.mark.parametrize("kp", [
    openpose.read_video(DATA / "kabeposter", 6),
    _one_video(openpose.read_file(DATA / "openpose_body25_v1.2_spin_im1010_keypoints.json")[None]),
], ids=["kabeposter", "spin_im1010"])
def test_pixel_files_are_not_taken_as_normalised(kp):
    assert openpose.keypoint_scale(kp, 1920, 1080, 0.1) == openpose.PIXELS
    assert openpose.to_pixels(kp, 1920, 1080, 0.1) is kp


def test_videos_without_a_detection_or_too_small_are_left_as_read():
    unit = np.full((3, 1, 25, 3), 0.5)
    nothing = openpose.VideoKeypoints.empty(5)
    unconfident = _one_video(np.concatenate([unit[..., :2], np.zeros((3, 1, 25, 1))], axis=-1))
    padding = openpose.VideoKeypoints(np.zeros((2, 3, 25, 3), np.float32), np.array([0, 0]), np.ones(2, bool), {})
    for kp in (nothing, unconfident, padding):
        assert openpose.keypoint_scale(kp, 480, 360, 0.1) == openpose.PIXELS
    assert openpose.keypoint_scale(_one_video(unit), 48, 480) == openpose.PIXELS  # under 64 px: not checked
    assert openpose.keypoint_scale(_one_video(unit), 0, 0) == openpose.PIXELS  # mocap: no image


def test_synthetic_scale4_video_is_rescaled_to_its_pixels():
    kp, width, height = _real_scale3()
    pixels = openpose.rescale(kp.people, 3, width, height)  # the real run in pixels, missing joints 0,0,0
    scale4 = openpose.VideoKeypoints(_as_openpose_scales(pixels, 4, width, height).astype(np.float32), kp.count,
                                     kp.present, {})
    listed = np.arange(pixels.shape[1])[None] < kp.count[:, None]
    assert (scale4.people[listed][..., :2][scale4.people[listed][..., 2] == 0] == -1).all()  # missing: -1,-1,0
    assert openpose.keypoint_scale(scale4, width, height, 0.1) == 4
    back = openpose.to_pixels(scale4, width, height, 0.1)
    assert back.note == "keypoints normalised by OpenPose --keypoint_scale 4: rescaled to 480×360 pixels"
    assert np.allclose(back.people[listed], pixels[listed], atol=1e-3)


def test_scale4_people_in_the_lower_right_quadrant_are_told_by_their_missing_joints():
    """All in [0, 1]: scale 3, or scale 4 with every person right of and below the centre. OpenPose writes a
    missing joint 0,0,0 at scale 3 and -1,-1,0 at scale 4, which tells them apart."""
    kp, width, height = _real_scale3()
    pixels = openpose.rescale(kp.people, 3, width, height)
    quadrant = pixels.copy()
    quadrant[..., :2] = np.where(quadrant[..., 2:] > 0, quadrant[..., :2] / 2 + [width / 2, height / 2], 0)
    scale4 = replace(kp, people=_as_openpose_scales(quadrant, 4, width, height).astype(np.float32))
    confident = scale4.people[..., 2] > 0.1
    assert scale4.people[..., :2][confident].min() >= 0  # the box alone says [0, 1]
    assert openpose.keypoint_scale(scale4, width, height, 0.1) == 4
    listed = np.arange(pixels.shape[1])[None] < kp.count[:, None]
    assert np.allclose(openpose.to_pixels(scale4, width, height, 0.1).people[listed], quadrant[listed], atol=1e-3)


def test_ambiguous_or_unknown_normalised_keypoints_reject_the_video_naming_keypoint_scale():
    rng = np.random.default_rng(0)
    whole = np.concatenate([rng.uniform(0.2, 0.9, (10, 1, 25, 2)), np.full((10, 1, 25, 1), 0.8)], axis=-1)
    with pytest.raises(PrepareError, match=r"--keypoint_scale 3, or --keypoint_scale 4 .* no joint is missing") as info:
        openpose.keypoint_scale(_one_video(whole), 480, 360, 0.1, "openpose/V1")
    assert str(info.value).startswith("openpose/V1: every keypoint lies within [0, 1]")
    assert "rerun OpenPose with --keypoint_scale 0" in str(info.value)
    mixed = whole.copy()
    mixed[0, 0, 11], mixed[1, 0, 11] = [0, 0, 0], [-1, -1, 0]
    with pytest.raises(PrepareError, match="written both 0,0,0 .* and -1,-1,0"):
        openpose.to_pixels(_one_video(mixed), 480, 360, 0.1)
    beyond = whole.copy()
    beyond[..., :2] *= 1.6  # up to 1.44: no OpenPose scale, and no person in pixels
    with pytest.raises(PrepareError, match=r"span .* neither pixels of the 480×360 video nor OpenPose --keypoint_sc"):
        openpose.to_pixels(_one_video(beyond), 480, 360, 0.1)


def _rewrite_as_openpose(folder: Path, width: int, height: int, scale: int, drop_outside: bool = True) -> int:
    """Rewrite a sample video's keypoint files as an OpenPose run with ``--keypoint_scale`` ``scale`` writes
    them: joints outside the image not found (0,0,0; unless ``drop_outside`` is False: kept, clipped to it),
    then scaled. The sample's planted unreadable files stay. Returns the number of missing joints."""
    missing = 0
    for path in sorted(folder.glob(f"*{openpose.SUFFIX}")):
        try:
            people = openpose.read_file(path).copy()
        except PrepareError:
            continue
        xy = people[..., :2]
        outside = ((xy < 0) | (xy > [width - 1, height - 1])).any(axis=-1)
        if drop_outside:
            people[outside] = 0
        else:
            xy[:] = np.clip(xy, 0, [width - 1, height - 1])
        missing += int((people[..., 2] == 0).sum())
        if scale:
            people = _as_openpose_scales(people, scale, width, height)
        path.write_text(openpose.format_file(people))
    return missing


def test_a_normalised_video_keeps_its_frames_through_the_pipeline(tmp_path):
    """The Charades sample written as OpenPose writes at --keypoint_scale 3 (S0000), 4 (S0001), and 3 without a
    missing joint (S0002, ambiguous): the first two keep and drop exactly the frames their pixel files do, and
    say they were rescaled; the third is rejected naming --keypoint_scale, never dropped as deviation."""
    raw = sample.write("charades", tmp_path / "raw", videos=3)
    width, height = sample.CHARADES_SIZE
    for name in ("S0000", "S0001"):
        _rewrite_as_openpose(raw / "openpose" / name, width, height, 0)
    shutil.copytree(raw, tmp_path / "raw-pixels")
    assert _rewrite_as_openpose(raw / "openpose" / "S0000", width, height, 3) > 0
    _rewrite_as_openpose(raw / "openpose" / "S0001", width, height, 4)
    assert _rewrite_as_openpose(raw / "openpose" / "S0002", width, height, 3, drop_outside=False) == 0
    rows = {}
    for name in ("raw", "raw-pixels"):
        run_all(make_context(tmp_path / f"work-{name}"), "charades", tmp_path / name)
        with open(tmp_path / f"work-{name}" / "filter" / "videos.csv", newline="", encoding="utf-8") as f:
            rows[name] = {r["video"]: r for r in csv.DictReader(f)}
    normalised, pixels = rows["raw"], rows["raw-pixels"]
    for name, scale in (("S0000", 3), ("S0001", 4)):
        assert normalised[name]["message"] == (f"keypoints normalised by OpenPose --keypoint_scale {scale}: "
                                               f"rescaled to {width}×{height} pixels")
        assert int(normalised[name]["kept"]) > 0.5 * int(normalised[name]["frames"])
        assert {k: v for k, v in normalised[name].items() if k != "message"} == \
               {k: v for k, v in pixels[name].items() if k != "message"}
        assert pixels[name]["message"] == ""
    assert normalised["S0002"]["status"] == "video_rejected" and normalised["S0002"]["deviation"] == "0"
    assert "every keypoint lies within [0, 1]: OpenPose --keypoint_scale 3" in normalised["S0002"]["message"]
    assert pixels["S0002"]["status"] == "ok"
    manifest = json.loads((tmp_path / "work-raw" / "extract" / "_manifest.json").read_text())
    assert manifest["videos"]["S0000"]["message"].endswith("rescaled to 320×240 pixels")
