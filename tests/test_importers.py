import json
import os
import pickle
from collections import defaultdict

import joblib
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from prepare.geometry import camera
from prepare.core.errors import PrepareError
from prepare.formats import amass, fits, pare, phalp, pickles, prox, wham
from prepare.formats.record import MotionRecord, axis_angle_to_matrix, from_vibe, matrix_to_axis_angle, subject
from prepare.sample import importers

FIELDS = ("body_model", "fps", "frame", "gender", "track_id")
ARRAYS = ("pose", "betas", "trans", "joints", "cam")


def assert_same(got: MotionRecord, want: MotionRecord):
    for name in FIELDS:
        assert getattr(got, name) == getattr(want, name), name
    assert np.array_equal(got.frame_ids, want.frame_ids) and got.frame_ids.dtype == np.int64
    for name in ARRAYS:
        a, b = getattr(got, name), getattr(want, name)
        assert (a is None) == (b is None), name
        if a is not None:
            assert a.dtype == np.float32 and a.shape == b.shape, name
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=2e-6, err_msg=name)
    assert sorted(got.extra) == sorted(want.extra)
    for name in want.extra:
        np.testing.assert_allclose(got.extra[name], want.extra[name], rtol=1e-6, err_msg=name)


class RunsACommand:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


# --- the record and its conversions ----------------------------------------------------------------

def test_rotation_conversions_agree_with_scipy():
    rotvecs = Rotation.random(200, random_state=1).as_rotvec().reshape(10, 20, 3)  # angles in [0, pi]
    matrices = Rotation.from_rotvec(rotvecs.reshape(-1, 3)).as_matrix().reshape(10, 20, 3, 3)
    np.testing.assert_allclose(matrix_to_axis_angle(matrices), rotvecs, atol=1e-5)
    np.testing.assert_allclose(axis_angle_to_matrix(rotvecs), matrices, atol=1e-6)
    quarter = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # 90 degrees about z
    np.testing.assert_allclose(matrix_to_axis_angle(quarter), [0, 0, np.pi / 2], atol=1e-6)
    assert matrix_to_axis_angle(np.tile(np.eye(3), (4, 24, 1, 1))).shape == (4, 24, 3)


def test_record_checks_its_shapes():
    n = 3
    with pytest.raises(ValueError, match=r"pose has shape \(3, 66\), expected \(3, 72\)"):
        MotionRecord("smpl", np.zeros((n, 66)), np.zeros((n, 10)), np.arange(n), 30.0, "camera")
    with pytest.raises(ValueError, match="frame 'world'"):
        MotionRecord("smplh", np.zeros((n, 156)), np.zeros((n, 16)), np.arange(n), 30.0, "world")


def test_vibe_track_becomes_a_record(tmp_path):
    def track(n, start):
        rng = np.random.default_rng(n)
        return {"pose": rng.normal(size=(n, 72)), "betas": rng.normal(size=(n, 10)),
                "joints3d": rng.normal(size=(n, 49, 3)), "orig_cam": rng.uniform(0.5, 1, (n, 4)),
                "frame_ids": np.arange(start, start + n)}
    joblib.dump({2: track(5, 0), 6: track(9, 3)}, tmp_path / "vibe_output.pkl")
    tracks = fits.read_vibe(tmp_path / "vibe_output.pkl")
    records = [from_vibe(t, 25.0) for t in tracks]
    chosen = subject(records)
    vibe = next(t for t in tracks if t.track_id == 6)  # covers the most frames
    assert chosen.track_id == 6
    assert chosen.body_model == "smpl" and chosen.frame == "camera" and chosen.trans is None and chosen.fps == 25.0
    for got, want in ((chosen.pose, vibe.pose), (chosen.joints, vibe.joints), (chosen.cam, vibe.cam),
                      (chosen.frame_ids, vibe.frame_ids)):
        assert np.array_equal(got, want)


# --- round trips: record -> official file -> reader -> record ----------------------------------------

def test_phalp_round_trip_skips_ghosts_and_agrees_with_phalps_camera(tmp_path):
    records = importers.example("phalp")
    path = importers.write_phalp(tmp_path / "results" / "demo_video.pkl", records)
    raw = joblib.load(path)
    assert len(raw) == 12 and raw["outputs/_DEMO/video/img/000006.jpg"]["tracked_time"] == [1, 0]  # track 1 a ghost
    width, height = importers.SIZE
    for frame in raw.values():  # as PHALP's deep_sort Detection leaves it: the box's longer side / max(W, H)
        assert all(isinstance(s, float) and 0 < s < 1 for s in frame["scale"])
        for scale, box in zip(frame["scale"], frame["bbox"]):
            assert scale == pytest.approx(max(box[2:]) / max(width, height), rel=1e-6)
    back = phalp.read(path, fps=importers.FPS)
    assert [r.track_id for r in back] == [1, 4]
    for got, want in zip(back, records):
        assert_same(got, want)
    # The weak-perspective camera made of camera_bbox projects as PHALP's own pinhole made of `camera`.
    for got in back:
        weak = camera.weak_perspective(got.joints, got.cam, width, height)
        pinhole = importers.phalp_pixels(got.joints.astype(np.float64), got.trans.astype(np.float64), width, height)
        assert np.abs(weak - pinhole).max() < 0.5  # pixels


@pytest.mark.parametrize("rotations", [True, False])
def test_pare_round_trip(tmp_path, rotations):
    records = importers.example("pare")
    path = importers.write_pare(tmp_path / "pare_output.pkl", records, rotations=rotations)
    assert joblib.load(path)[1]["pose"].shape == ((10, 24, 3, 3) if rotations else (10, 72))
    back = pare.read(path, fps=importers.FPS)
    for got, want in zip(back, records, strict=True):
        assert_same(got, want)


@pytest.mark.parametrize("container", [
    pytest.param(defaultdict, marks=pytest.mark.xfail(
        ("collections", "defaultdict") not in pickles.ALLOWED, strict=True, raises=PrepareError,
        reason="WHAM dumps a collections.defaultdict, which the restricted unpickler does not admit")),
    dict])
def test_wham_round_trip(tmp_path, container):
    records = importers.example("wham")
    path = importers.write_wham(tmp_path / "wham_output.pkl", records, container=container)
    back = wham.read(path, fps=importers.FPS)
    for got, want in zip(back, records, strict=True):
        assert_same(got, want)
    assert back[0].frame == "camera" and back[0].cam is None and back[0].joints is None
    np.testing.assert_allclose(wham.intrinsics(640, 480), [[800, 0, 320], [0, 800, 240], [0, 0, 1]])


@pytest.mark.parametrize("source", ["amass-smplh", "amass-smplx"])
def test_amass_round_trip(tmp_path, source):
    (want,) = importers.example(source)
    path = importers.write_amass(tmp_path / "seq_poses.npz", want)
    got = amass.read_amass(path)
    assert_same(got, want)
    assert got.frame == "world-z-up" and got.fps == 120.0 and got.gender == "male"


@pytest.mark.parametrize("timed", [True, False])
def test_babel_round_trip_and_its_amass_file(tmp_path, timed):
    (motion,) = importers.example("amass-smplh")
    importers.write_amass(tmp_path / "amass" / "CMU" / "141" / "141_05_poses.npz", motion)  # extracted in place
    actions = [("stand", "stand", 0, 1), ("hop left", "hop", 1, 2), ("hop right", "hop", 2, 3),
               ("stand", "stand", 3, 3.834)]
    if not timed:
        actions = [("jump", "jump", 0.0, 3.83)]
    seq = importers.babel_sequence(7692, "CMU/CMU/141/141_05_poses.npz", 3.83, actions)
    path = importers.write_babel(tmp_path / "train.json", [seq], timed=timed)
    (back,) = amass.read_babel(path)
    assert back == seq
    record, ordered = amass.read_labelled(tmp_path / "amass", back)
    assert_same(record, motion)
    assert [(a.label, a.start, a.end) for a in ordered] == [(label, s, e) for label, _, s, e in actions]


def test_babel_labels_without_text_are_skipped_and_segments_ordered(tmp_path):
    seq = importers.babel_sequence(1, "KIT/KIT/3/walk_poses.npz", 4.0, [("walk", "walk", 2.0, 4.0),
                                                                        ("turn", "turn", 0.0, 2.0)])
    path = importers.write_babel(tmp_path / "test.json", [seq])
    data = json.loads(path.read_text())
    data["1"]["frame_ann"]["labels"].append({"act_cat": None, "proc_label": None, "raw_label": None,
                                             "seg_id": "x", "start_t": 1.0, "end_t": 3.0})
    path.write_text(json.dumps(data))
    (back,) = amass.read_babel(path)
    assert [a.label for a in back.actions] == ["turn", "walk"]


# --- damaged files: one line naming the file and the problem ------------------------------------------

def _phalp_damage(change):
    def write(path):
        importers.write_phalp(path, importers.example("phalp"))
        data = joblib.load(path)
        change(data["outputs/_DEMO/video/img/000003.jpg"])
        joblib.dump(data, path, compress=3)
    return write


def _track_damage(writer, source, change):
    def write(path):
        writer(path, importers.example(source))
        data = dict(joblib.load(path))
        change(data[1])
        joblib.dump(data, path)
    return write


def _amass_damage(change):
    def write(path):
        importers.write_amass(path, importers.example("amass-smplh")[0])
        arrays = dict(np.load(path))
        change(arrays)
        np.savez(path, **arrays)
    return write




DAMAGE = [
    ("phalp", _phalp_damage(lambda f: f.pop("camera_bbox")), "frame '.*000003.jpg': lacks camera_bbox"),
    ("phalp", _phalp_damage(lambda f: f["smpl"][0].update(body_pose=np.zeros((21, 3, 3)))),
     r"track 1: smpl body_pose has shape \(21, 3, 3\), expected \(23, 3, 3\)"),
    ("phalp", _phalp_damage(lambda f: f.update(time=np.nan)), "frame '.*000003.jpg': time holds 1 non-finite"),
    ("phalp", _phalp_damage(lambda f: f["smpl"][0].update(global_orient=2 * np.eye(3)[None])),
     "smpl global_orient holds matrices that are not rotations"),
    ("phalp", _phalp_damage(lambda f: f["center"].pop()), "must be lists of 2 entries, one per tid"),
    ("phalp", _phalp_damage(lambda f: f.update(scale=[np.array([150.0, 200.0]) for _ in f["scale"]])),
     r"track 1: scale has shape \(2,\), expected \(\)"),  # a box in pixels: PHALP never saves one
    ("pare", _track_damage(importers.write_pare, "pare", lambda t: t.pop("orig_cam")), "track 1: lacks orig_cam"),
    ("pare", _track_damage(importers.write_pare, "pare", lambda t: t.update(pose=np.zeros((10, 69)))),
     r"track 1: pose has shape \(10, 69\), expected \(10, 72\) or \(10, 24, 3, 3\)"),
    ("pare", _track_damage(importers.write_pare, "pare", lambda t: t.update(frame_ids=np.r_[np.nan, t["frame_ids"][1:]])),
     "track 1: frame_ids holds 1 non-finite"),
    ("wham", _track_damage(lambda p, r: importers.write_wham(p, r, container=dict), "wham",
                           lambda t: t.pop("trans")), "track 1: lacks trans"),
    ("wham", _track_damage(lambda p, r: importers.write_wham(p, r, container=dict), "wham",
                           lambda t: t.update(betas=np.zeros((10, 11)))), r"betas has shape \(10, 11\)"),
    ("wham", _track_damage(lambda p, r: importers.write_wham(p, r, container=dict), "wham",
                           lambda t: t.update(frame_ids=np.r_[np.nan, t["frame_ids"][1:]])),
     "track 1: frame_ids holds 1 non-finite"),
    ("amass", _amass_damage(lambda a: a.pop("mocap_framerate")), "lacks mocap_framerate or mocap_frame_rate"),
    ("amass", _amass_damage(lambda a: a.update(poses=a["poses"][:, :72])), r"poses has shape \(40, 72\)"),
    ("amass", _amass_damage(lambda a: a.update(mocap_framerate=np.array(np.nan))), "mocap_framerate holds 1 non-finite"),
    ("amass", _amass_damage(lambda a: a.update(gender=np.array("robot"))), "gender 'robot' is not one of"),
]
READERS = {"phalp": lambda p: phalp.read(p, 30.0), "pare": lambda p: pare.read(p, 30.0),
           "wham": lambda p: wham.read(p, 30.0), "amass": amass.read_amass}


@pytest.mark.parametrize("source, damage, problem", DAMAGE, ids=[f"{s}-{p[:24]}" for s, _, p in DAMAGE])
def test_damaged_files_give_one_line(tmp_path, source, damage, problem):
    path = tmp_path / ("seq_poses.npz" if source == "amass" else f"{source}_output.pkl")
    damage(path)
    with pytest.raises(PrepareError, match=problem) as info:
        READERS[source](path)
    assert str(info.value).startswith(str(path)) and "\n" not in str(info.value)


def test_damaged_babel_files(tmp_path):
    seq = importers.babel_sequence(5, "CMU/CMU/1/1_01_poses.npz", 2.0, [("walk", "walk", 0, 2)])
    path = importers.write_babel(tmp_path / "val.json", [seq])
    data = json.loads(path.read_text())
    del data["5"]["frame_ann"]["labels"][0]["end_t"]
    path.write_text(json.dumps(data))
    with pytest.raises(PrepareError, match="val.json: sequence 5: label 0: lacks end_t"):
        amass.read_babel(path)
    path.write_text("{not json")
    with pytest.raises(PrepareError, match="val.json: not readable JSON"):
        amass.read_babel(path)
    path.write_text('{"5": ' * 100_000 + "1" + "}" * 100_000)
    with pytest.raises(PrepareError, match="val.json: not readable JSON: nested too deeply"):
        amass.read_babel(path)
    path.write_text('{"f": [[[' * 50_000 + "]]]" * 50_000 + "}")
    with pytest.raises(PrepareError, match="Color.json: not readable JSON: nested too deeply"):
        prox.read_calibration(path.rename(tmp_path / "Color.json"))
    with pytest.raises(PrepareError, match="no such AMASS file"):
        amass.amass_path(tmp_path, "CMU/CMU/1/1_01_poses.npz")
    with pytest.raises(PrepareError, match="inside the AMASS root"):
        amass.amass_path(tmp_path, "../elsewhere/1_01_poses.npz")


# --- crafted files run no code ------------------------------------------------------------------------

@pytest.mark.parametrize("source", ["phalp", "pare", "wham"])
def test_a_crafted_pickle_runs_no_code(tmp_path, source):
    marker = tmp_path / "ran"
    path = tmp_path / f"{source}.pkl"
    writer = {"phalp": importers.write_phalp, "pare": importers.write_pare,
              "wham": lambda p, r: importers.write_wham(p, r, container=dict)}[source]
    writer(path, importers.example(source))
    data = joblib.load(path)
    first = next(iter(data.values()))
    target = first["smpl"][0] if source == "phalp" else first
    target["betas"] = RunsACommand(marker)
    joblib.dump(data, path, compress=3 if source == "phalp" else 0)
    with pytest.raises(PrepareError, match="refused to load (posix|os|nt).system"):
        READERS[source](path)
    assert not marker.exists()


def test_a_crafted_amass_file_runs_no_code(tmp_path):
    marker = tmp_path / "ran"
    (record,) = importers.example("amass-smplx")
    path = importers.write_amass(tmp_path / "seq_stageii.npz", record)
    arrays = dict(np.load(path, allow_pickle=True))
    arrays["markers_latent_vids"] = np.array(RunsACommand(marker), dtype=object)  # an array never read
    np.savez(path, **arrays)
    assert amass.read_amass(path).body_model == "smplx" and not marker.exists()
    arrays["gender"] = np.array(RunsACommand(marker), dtype=object)  # an array that is read
    np.savez(path, **arrays)
    with pytest.raises(PrepareError, match="seq_stageii.npz: not a readable npz .*allow_pickle"):
        amass.read_amass(path)
    assert not marker.exists()
    with open(path, "wb") as f:
        pickle.dump(RunsACommand(marker), f)  # a bare pickle named .npz
    with pytest.raises(PrepareError, match="not a readable npz"):
        amass.read_amass(path)
    assert not marker.exists()


def test_an_amass_archive_is_sized_before_it_is_read(tmp_path):
    """A small npz cannot fill memory: what its arrays would take is checked from the zip directory and the
    array headers before any is read, against extract.max_fit_mb."""
    import io
    import zipfile
    (motion,) = importers.example("amass-smplh")
    path = importers.write_amass(tmp_path / "seq_poses.npz", motion)
    arrays = dict(np.load(path))
    bomb = tmp_path / "bomb_poses.npz"
    np.savez_compressed(bomb, **{**arrays, "poses": np.zeros((20_000, 156)), "trans": np.zeros((20_000, 3))})  # 25 MB
    assert bomb.stat().st_size < 1 << 20
    with pytest.raises(PrepareError, match=r"bomb_poses.npz: holds 24 MB of arrays, more than the limit of 16 MB"):
        amass.read_amass(bomb, max_bytes=16 << 20)
    assert len(amass.read_amass(bomb, max_bytes=32 << 20)) == 20_000
    liar = tmp_path / "liar_poses.npz"  # a header that claims 8 TB beside 80 bytes of data
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (10**12,)})
    with zipfile.ZipFile(liar, "w") as archive:
        for key, value in arrays.items():
            buffer = io.BytesIO()
            np.save(buffer, value)
            archive.writestr(f"{key}.npy", header.getvalue() + b"\0" * 80 if key == "poses" else buffer.getvalue())
    with pytest.raises(PrepareError, match=r"liar_poses.npz: poses.npy: its header claims 8,000,000,000,000 bytes"):
        amass.read_amass(liar)
    bare = tmp_path / "bare_poses.npz"  # a bare .npy under an npz name, claiming 8 TB
    bare.write_bytes(header.getvalue() + b"\0" * 80)
    with pytest.raises(PrepareError, match=r"bare_poses.npz: not a readable npz \(not a zip archive"):
        amass.read_amass(bare)
