"""The other body-fit sources end to end: PHALP, PARE and WHAM fits on the Charades sample's videos, and
AMASS motion labelled by BABEL, each written by ``prepare sample`` in its official format, prepared by
``prepare run`` into shards that verify, with every frame accounted for."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from prepare import cli
from prepare.core import layout
from prepare.rules import segments
from prepare.geometry.body import load_model
from prepare.formats import amass
from prepare.pipeline import shard
from prepare.rules.quality import REASONS
from prepare.outputs.shards import ShardReader

SOURCES = ("phalp", "pare", "wham", "amass")


def _rows(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """{source: (RAW, WORK)}: each sample written and prepared through the command line, report included."""
    runner, found = CliRunner(), {}
    for source in SOURCES:
        raw, work = tmp_path_factory.mktemp(f"{source}-raw"), tmp_path_factory.mktemp(f"{source}-work")
        for args in (["sample", "--dataset", source, "--out", str(raw)],
                     ["run", "--dataset", source, "--raw", str(raw), "--work", str(work), "--jobs", "1"]):
            result = runner.invoke(cli.main, args, catch_exceptions=False)
            assert result.exit_code == 0, result.output
        found[source] = raw, work
    return found


@pytest.mark.parametrize("source", SOURCES)
def test_a_source_runs_into_shards_that_verify_with_every_frame_accounted_for(prepared, source):
    _, work = prepared[source]
    result = CliRunner().invoke(cli.main, ["verify", "--shards", str(work / "shards")], catch_exceptions=False)
    assert result.exit_code == 0 and shard.verify(work / "shards") == []
    totals = json.loads((work / "shards" / "manifest.json").read_text())["totals"]
    assert totals["frames_kept"] > 0 and totals["sequences"] > 0
    assert totals["frames_kept"] + sum(totals["frames_dropped"].values()) == totals["frames_in"]
    videos = _rows(work / "filter" / "videos.csv")
    index = {r["id"]: int(r["frames"]) for r in _rows(work / "index" / "videos.csv")}
    assert {v["video"]: int(v["frames"]) for v in videos} == index  # every listed video, with all its frames
    for video in videos:
        assert int(video["kept"]) + sum(int(video[r]) for r in REASONS) == int(video["frames"])
    dropped = _rows(work / "filter" / "frames.csv")
    assert sum(int(r["frames"]) for r in dropped) == sum(sum(int(v[r]) for r in REASONS) for v in videos)
    assert (work / "reports" / "index.html").exists()


@pytest.mark.parametrize("source", ["phalp", "pare"])
def test_weak_perspective_fits_filter_as_the_same_fits_from_vibe(prepared, charades_work, source):
    """The sample's PHALP and PARE files hold the VIBE sample's fits: every video keeps and drops the same
    frames for the same reasons, the planted non-finite frames included (bad_fit, not a rejected file)."""
    _, work = prepared[source]
    want = _rows(charades_work / "filter" / "videos.csv")
    assert _rows(work / "filter" / "videos.csv") == want
    assert sum(int(v["bad_fit"]) for v in want) > 0 and sum(int(v["deviation"]) for v in want) > 0


def test_wham_projects_its_camera_frame_motion_through_the_smpl_model(prepared, charades_work):
    _, work = prepared["wham"]
    videos = {v["video"]: v for v in _rows(work / "filter" / "videos.csv")}
    vibe = {v["video"]: v for v in _rows(charades_work / "filter" / "videos.csv")}
    assert {v: row["bad_fit"] for v, row in videos.items()} == {v: row["bad_fit"] for v, row in vibe.items()}
    assert int(videos["S0001"]["deviation"]) > 0  # the planted drift is seen through the pinhole camera too
    with h5py.File(work / "extract" / "S0000.h5") as f, h5py.File(charades_work / "extract" / "S0000.h5") as g:
        assert json.loads(f.attrs["projection"])["kind"] == "pinhole"
        projected, weak = f["projected"][:], g["projected"][:]
        joints, transl = f["joints"][:], f["transl"][:]
    gap = np.linalg.norm(projected - weak, axis=-1)  # pixels: the weak camera ignores the body's depth
    assert np.nanmedian(gap) < 3 and np.nanmax(gap) < 0.2 * 96  # within a head size (96 pixels per metre)
    assert np.nanmedian(transl[:, 2]) > 3  # metres in front of the camera
    np.testing.assert_allclose(joints[:, 8], transl, atol=1e-4)  # the synthetic model's pelvis is its origin


def _babel(raw: Path) -> dict[str, dict]:
    lay = layout.load("amass")
    return {sid: ann for name in lay.annotations.values() for sid, ann in json.loads((raw / name).read_text()).items()}


def test_amass_action_frames_follow_babel_seconds_by_the_half_open_rule(prepared):
    raw, work = prepared["amass"]
    codes = {name: code for code, name in amass.read_categories(raw / "action_label_2_idx.json").items()}
    babel = _babel(raw)
    checked = 0
    for path in sorted((work / "shards").glob("*.h5")):
        with ShardReader(path) as reader:
            for i in range(len(reader)):
                seq = reader[i]
                ann, fps = babel[seq.video], float(seq.rate)
                start, frames = int(seq.source_frame[0]), len(seq)
                want = []
                for label in ann["frame_ann"]["labels"]:
                    if label["act_cat"][0] not in codes:
                        continue  # "transition": not one of BABEL's classes
                    a, b = segments.action_frames(label["start_t"], label["end_t"], fps, 10 ** 9)
                    a, b = max(a, start) - start, min(b, start + frames) - start
                    if a < b:
                        want.append((codes[label["act_cat"][0]], a, b))
                assert sorted(seq.actions) == sorted(want), seq.name
                checked += len(want)
    assert checked >= 10


def test_amass_accounting_names_each_problem(prepared):
    raw, work = prepared["amass"]
    videos = {v["video"]: v for v in _rows(work / "filter" / "videos.csv")}
    babel = _babel(raw)
    assert len(babel) == 5 and sorted(videos) == ["1000", "1001", "1002", "1004"]  # 1003's file is not there
    assert videos["1001"]["bad_fit"] == "10" and videos["1001"]["kept"] == "710"  # its non-finite frames only
    assert videos["1004"]["status"] == "video_rejected" and "01_poses.npz: not a readable npz" in videos["1004"]["message"]
    assert all(v["no_keypoints"] == "0" and v["deviation"] == "0" for v in videos.values())  # no 2D check
    index = json.loads((work / "index" / "_manifest.json").read_text())
    assert index["counts"]["sequences_without_motion"] == 1
    assert [r["label"] for r in _rows(work / "filter" / "actions_dropped.csv")] == ["transition"]


def test_amass_shards_are_smpl_in_the_camera_frame(prepared):
    raw, work = prepared["amass"]
    model = load_model(raw / "body_models", "smpl")
    with ShardReader(min((work / "shards").glob("train-*.h5"))) as reader:
        assert reader.attrs["body_model"] == "smpl"
        for i in range(len(reader)):
            seq = reader[i]
            params = {"global_orient": seq.pose[:, :3], "body_pose": seq.pose[:, 3:], "transl": seq.transl,
                      "betas": np.repeat(seq.betas[None], len(seq), 0)}
            np.testing.assert_allclose(model.joints(params), seq.joints, atol=2e-3)  # the README's recipe
            assert (seq.joints[:, 0, 1] < seq.joints[:, 11, 1] - 1).all()  # nose above the ankle: y down
            assert not seq.pose[:, 66:].any()  # SMPL's hand joints at rest


def test_a_wham_frame_with_non_finite_values_is_read_and_judged_per_frame(tmp_path):
    from prepare.formats import wham
    from prepare.sample import importers
    records = importers.example("wham")
    records[0].trans[3] = np.nan
    records[0].pose[4, 7] = np.inf
    back = wham.read(importers.write_wham(tmp_path / "wham_output.pkl", records), 30.0)
    assert np.isnan(back[0].trans[3]).all() and np.isinf(back[0].pose[4, 7])
    assert np.isfinite(back[0].trans[[0, 1, 2, 5]]).all()



def _lazy_archive(path, frames: int, fps: float = 120.0) -> None:
    """An AMASS-style .npz whose poses member holds ``frames`` frames of zeros, streamed in: a few hundred
    kB on disk however many frames it declares."""
    import io
    import zipfile

    import numpy as np

    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        with archive.open("poses.npy", "w", force_zip64=True) as member:
            np.lib.format.write_array_header_1_0(member, {"descr": "<f8", "fortran_order": False,
                                                          "shape": (frames, 156)})
            row = bytes(156 * 8 * 1000)
            for _ in range(frames // 1000):
                member.write(row)
        for name, value in (("trans", np.zeros((frames, 3))), ("betas", np.zeros(16)),
                            ("gender", np.array("neutral")), ("mocap_framerate", np.array(fps))):
            buffer = io.BytesIO()
            np.save(buffer, value, allow_pickle=False)
            archive.writestr(f"{name}.npy", buffer.getvalue())


def test_probing_an_amass_archive_reads_no_frames(tmp_path):
    """The index counts a motion file's frames from its array headers: an archive of a few hundred kB that
    decompresses to 250 MB of frames costs no memory to count (it used to be read whole, 4 GB at 2 M frames)."""
    import tracemalloc

    from prepare.formats import amass

    path = tmp_path / "long_poses.npz"
    _lazy_archive(path, 200_000)
    assert path.stat().st_size < 2 * 2**20
    tracemalloc.start()
    info = amass.probe(path)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert (info.fps, info.frames) == (120.0, 200_000) and peak < 8 * 2**20, peak


@pytest.mark.parametrize("name, problem", [
    ("babel_v1.0_release/train.json", "babel_v1.0_release/train.json: not readable JSON: nested too deeply"),
    ("action_label_2_idx.json", "action_label_2_idx.json: not readable JSON: nested too deeply")])
def test_a_dataset_files_problem_names_it_relative_to_raw(prepared, tmp_path, name, problem):
    import shutil

    from click.testing import CliRunner

    from prepare import cli

    raw = tmp_path / "raw"
    shutil.copytree(prepared["amass"][0], raw, symlinks=True)
    (raw / name).write_text("[" * 100_000 + "]" * 100_000)
    result = CliRunner().invoke(cli.main, ["index", "--dataset", "amass", "--raw", str(raw), "--work",
                                           str(tmp_path / "w")], catch_exceptions=False)
    assert result.exit_code == 1 and result.output == f"Error: {problem}\n", result.output
