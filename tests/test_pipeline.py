"""The stages end to end on the sample datasets: the planted problems land where they should."""

import csv
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import joblib
import numpy as np
import pytest
from hypothesis import example, given, settings, strategies as st

from prepare.core import manifest
from prepare.rules import quality
from prepare.outputs import shards
from prepare.core.errors import PrepareError
from prepare.pipeline import extract, extract_file, run, run_all, selection, shard
from prepare.outputs.shards import ShardReader

from conftest import make_context, official_csv


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def dropped(work):
    """Every dropped frame with its run's frames.csv row: {(video, frame): row}."""
    return {(r["video"], f): r for r in rows(work / "filter" / "frames.csv") for f in range(int(r["start"]), int(r["end"]))}


def reasons(work, video):
    return {frame: r["reason"] for (v, frame), r in dropped(work).items() if v == video}


def test_index_lists_every_video_and_rejects_the_unreadable(charades_work):
    videos = {r["id"]: r for r in rows(charades_work / "index" / "videos.csv")}
    assert len(videos) == 7
    assert videos["S0005"]["status"] == "video_rejected" and "S0005.mp4" in videos["S0005"]["message"]
    assert videos["S0006"]["has_fits"] == "False" and videos["S0006"]["status"] == "ok"
    assert videos["S0004"]["split"] == "test" and int(videos["S0001"]["frames"]) == 250


def test_accounting_is_exact_on_the_sample(charades_work):
    total_in = 0
    for row in rows(charades_work / "filter" / "videos.csv"):
        dropped = sum(int(row[r]) for r in quality.REASONS)
        assert int(row["kept"]) + dropped == int(row["frames"]), row["video"]
        runs_ = [r for r in rows(charades_work / "filter" / "frames.csv") if r["video"] == row["video"]]
        frames = [f for r in runs_ for f in range(int(r["start"]), int(r["end"]))]
        assert len(frames) == dropped and len(set(frames)) == dropped and all(int(r["frames"]) > 0 for r in runs_)
        kept = sum(int(s["length"]) for s in rows(charades_work / "filter" / "selection.csv") if s["video"] == row["video"])
        assert kept == int(row["kept"])
        total_in += int(row["frames"])
    totals = manifest.read_json(charades_work / "shards" / "manifest.json")["totals"]
    assert totals["frames_in"] == total_in == 1690
    assert totals["frames_kept"] + sum(totals["frames_dropped"].values()) == totals["frames_in"]
    with_shards = sum(ShardReader(p).lengths.sum() for p in (charades_work / "shards").glob("*.h5"))
    assert with_shards == totals["frames_kept"]


def test_short_run_of_29_dropped_and_30_kept(charades_work):
    found = reasons(charades_work, "S0002")
    assert all(found[f] == "short_segment" for f in range(90, 119)) and 89 in found and 119 in found
    assert not any(f in found for f in range(129, 159)) and not any(f in found for f in range(50, 80))
    segments = [(int(r["start"]), int(r["end"])) for r in rows(charades_work / "filter" / "selection.csv")
                if r["video"] == "S0002"]
    assert (50, 80) in segments and (129, 159) in segments


def test_keypoint_file_problems_are_no_keypoints(charades_work):
    found = reasons(charades_work, "S0002")
    assert all(found[f] == "no_keypoints" for f in range(40, 50))  # missing, empty, corrupt, 74 values
    with h5py.File(charades_work / "extract" / "S0002.h5") as f:
        problems = json.loads(f.attrs["problems"])
    assert any("S0002_000000000048_keypoints.json: not valid JSON" in p for p in problems)
    assert any("S0002_000000000049_keypoints.json: pose_keypoints_2d has 74 values" in p for p in problems)


def test_missing_and_nan_fits(charades_work):
    found = reasons(charades_work, "S0003")
    assert [found.get(f) for f in range(48, 62)] == [None] * 2 + ["no_fit"] * 10 + [None] * 2
    assert [found.get(f) for f in range(149, 156)] == [None] + ["bad_fit"] * 5 + [None]
    assert set(reasons(charades_work, "S0006").values()) == {"no_fit"}  # no fit file at all


def test_every_dropped_frame_says_why_in_words(charades_work):
    found = {(video, r["frame"]): r for video in ("S0001", "S0002", "S0003", "S0006")
             for r in selection.judged_frames(charades_work, video)}
    found["S0005", 0] = dropped(charades_work)["S0005", 0]  # rejected before the filter: its run alone
    for run_ in rows(charades_work / "filter" / "frames.csv"):  # each run's detail is its shown frame's
        if (run_["video"], int(run_["shown"])) in found:
            assert found[run_["video"], int(run_["shown"])]["detail"] == run_["detail"]
    assert found["S0002", 48]["detail"].startswith("openpose/S0002/S0002_000000000048_keypoints.json: not valid JSON")
    assert found["S0002", 49]["detail"] == ("openpose/S0002/S0002_000000000049_keypoints.json: pose_keypoints_2d has "
                                            "74 values, expected 75 (BODY_25) or 54 (COCO-18)")
    assert found["S0003", 150]["detail"] == "bad fit: joints not finite"
    assert found["S0003", 50]["detail"] == "the fit's subject track misses this frame"
    assert found["S0006", 0]["detail"] == "no fit file vibe/S0006/vibe_output.pkl"
    assert found["S0005", 0]["detail"] == "Charades_v1_480/S0005.mp4: OpenCV cannot open the video (unreadable or truncated)"
    assert found["S0002", 90]["detail"] == "a good run of 29 frames, shorter than min_length 30"
    drift = [r for (video, _), r in found.items() if video == "S0001" and r["reason"] == "deviation"]
    assert {r["rule"] for r in drift} == {"deviation", "confidence"}  # the drift, then joints not confident
    assert all(r["rule"] == "" for r in found.values() if r["reason"] != "deviation")
    far = next(r for r in drift if r["rule"] == "deviation")
    assert f"{far['bad_joints']} of 22 joints bad (more than 10): {far['bad_joints']} beyond tau 1" in far["detail"]
    videos = {r["video"]: r for r in rows(charades_work / "filter" / "videos.csv")}
    assert videos["S0006"]["status"] == "empty" and videos["S0000"]["status"] == "ok"  # read, but nothing kept


def test_a_container_that_contradicts_the_annotation_rejects_its_video(charades_raw, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(charades_raw, raw)
    test = raw / "Charades_v1_test.csv"
    test.write_text(test.read_text().replace(",8.00\n", ",20.00\n"))  # S0004 lasts 8 s
    shutil.rmtree(raw / "openpose" / "S0005")  # unreadable video, no keypoints: its annotated 6 s at 30 fps
    (raw / "Charades_v1_480" / "S0001.mp4").write_bytes(b"not a video")  # its keypoints say 250 frames
    for frame in range(10):
        (raw / "openpose" / "S0001" / f"S0001_{frame:012d}_keypoints.json").unlink()
    work = tmp_path / "work"
    run_all(make_context(work), "charades", raw)
    videos = {r["id"]: r for r in rows(work / "index" / "videos.csv")}
    assert videos["S0004"]["status"] == "video_rejected"
    assert videos["S0004"]["message"] == "Charades_v1_480/S0004.mp4: lasts 8.00 s (240 frames at 30 fps) but is " \
                                         "annotated as 20 s"
    assert (videos["S0004"]["frames"], videos["S0004"]["frames_from"]) == ("240", "container")
    assert (videos["S0005"]["frames"], videos["S0005"]["frames_from"]) == ("180", "annotation")
    assert (videos["S0001"]["frames"], videos["S0001"]["frames_from"]) == ("250", "keypoints")
    filtered = {r["video"]: r for r in rows(work / "filter" / "videos.csv")}
    assert [int(filtered[v]["video_rejected"]) for v in ("S0001", "S0004", "S0005")] == [250, 240, 180]


def test_drift_is_caught_as_deviation(charades_work):
    found = reasons(charades_work, "S0001")
    assert sum(found.get(f) == "deviation" for f in range(120, 165)) >= 40
    assert not any(f in found for f in range(0, 120))


def test_subject_chosen_over_a_second_person_listed_first(charades_work, charades_raw):
    with h5py.File(charades_work / "extract" / "S0000.h5") as f:
        person, keypoints = f["person"][:], f["keypoints"][:]
    assert (person == 1).all()
    first = json.loads((charades_raw / "openpose" / "S0000" / "S0000_000000000010_keypoints.json").read_text())
    assert len(first["people"]) == 2
    assert np.allclose(keypoints[10].ravel(), first["people"][1]["pose_keypoints_2d"], atol=1e-3)
    assert not reasons(charades_work, "S0000")


def test_actions_remapped_and_dropped(charades_work):
    dropped = rows(charades_work / "filter" / "actions_dropped.csv")
    assert [(r["video"], r["reason"]) for r in dropped] == [("S0003", "start_after_end")]
    last = [r for r in rows(charades_work / "filter" / "selection.csv") if r["video"] == "S0003"][-1]
    assert int(last["end"]) == 240  # the action past the end is clipped to the video
    assert all(0 <= int(a) < int(b) <= int(last["length"])
               for _, a, b in (p.split() for p in last["actions"].split(";")))


def test_prox_sample(prox_work):
    videos = {r["video"]: r for r in rows(prox_work / "filter" / "videos.csv")}
    office = videos["N3Office_00150_01"]
    assert (int(office["no_fit"]), int(office["bad_fit"]), int(office["no_keypoints"])) == (5, 1, 3)
    assert int(office["deviation"]) >= 30  # the translation drift, frames 100-139
    clean = videos["N3OpenArea_00152_01"]
    assert clean["split"] == "test" and int(clean["kept"]) == int(clean["frames"])
    with ShardReader(prox_work / "shards" / "test-00000.h5") as reader:
        assert reader.attrs["body_model"] == "smplx" and reader[0].pose.shape[1] == 66


def test_rerun_does_no_work_and_force_gives_the_same_bytes(charades_raw, tmp_path):
    work = tmp_path / "work"
    run_all(make_context(work), "charades", charades_raw)
    before = {p.name: p.read_bytes() for p in (work / "shards").iterdir()}
    results = run_all(make_context(work), "charades", charades_raw)
    assert all(r.skipped for r in results)
    (work / "reports" / "_manifest.json").unlink()
    results = run_all(make_context(work), "charades", charades_raw)
    assert [r.skipped for r in results] == [True] * 4 + [False]  # an interrupted stage is redone, alone
    run_all(make_context(work, force=True, jobs=2), "charades", charades_raw)
    after = {p.name: p.read_bytes() for p in (work / "shards").iterdir()}
    assert after == before


def test_retuning_tau_reruns_filter_not_extract_and_says_why(charades_work, tmp_path, caplog):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work)
    stamp = (work / "extract" / "S0001.h5").stat().st_mtime_ns
    ctx = make_context(work, ["filter.tau=3.5"])
    assert run(ctx, "index", "charades", manifest.read_manifest(work / "index")["raw"]).skipped
    assert run(ctx, "extract").skipped
    with caplog.at_level("INFO", logger="prepare"):
        assert not run(ctx, "filter").skipped and not run(ctx, "shard").skipped
    assert caplog.messages == ["filter: parameters changed: tau 1.0 -> 3.5", "shard: its inputs changed"]
    assert (work / "extract" / "S0001.h5").stat().st_mtime_ns == stamp
    assert manifest.read_manifest(work / "filter")["parameters"]["tau"] == 3.5
    drift = sum(r == "deviation" for r in reasons(work, "S0001").values())
    assert drift < sum(r == "deviation" for r in reasons(charades_work, "S0001").values())


@pytest.mark.parametrize("thresholds", [[], ["filter.max_jerk=p99"]])
def test_prepare_run_judges_each_video_as_it_is_extracted_and_writes_what_the_stages_alone_write(
        thresholds, charades_raw, tmp_path, monkeypatch):
    """The fused path: in a whole run the filter reads no extract file again (unless a threshold is a dataset
    percentile, which needs every video first), and every table is the one the filter alone writes."""
    alone = tmp_path / "alone"
    run(make_context(alone, thresholds), "index", "charades", charades_raw)
    for stage in ("extract", "filter", "shard"):
        run(make_context(alone, thresholds), stage)
    opened = []
    reading = selection.filter_video
    monkeypatch.setattr(selection, "filter_video", lambda *args: opened.append(args[-1]["id"]) or reading(*args))
    fused = tmp_path / "fused"
    run_all(make_context(fused, thresholds), "charades", charades_raw, "shard")
    assert len(opened) == (0 if not thresholds else len(selection.accounts(fused)) - 1)  # one video is rejected
    for name in ("selection", "frames", "videos", "actions_dropped"):
        assert selection.table(fused, name).read_bytes() == selection.table(alone, name).read_bytes(), name
    assert {p.name: p.read_bytes() for p in (fused / "shards").glob("*.h5")} == \
        {p.name: p.read_bytes() for p in (alone / "shards").glob("*.h5")}


def test_rows_judged_otherwise_or_from_another_extract_file_are_not_taken(charades_raw, tmp_path, monkeypatch):
    """The filter takes the rows extract handed it only where it would judge the same way, for the extract file
    that extract's manifest names; it judges the others again, from their files."""
    opened = []
    reading = selection.filter_video
    monkeypatch.setattr(selection, "filter_video", lambda *args: opened.append(args[-1]["id"]) or reading(*args))
    ctx = dataclasses.replace(make_context(tmp_path / "work"), handoff={})
    run(ctx, "index", "charades", charades_raw)
    run(ctx, "extract")
    handed = ctx.handoff[selection.HANDOFF]["videos"]
    handed["S0001"] = ("0" * 64, handed["S0001"][1])  # judged from another file than the one recorded
    run(ctx, "filter")
    assert opened == ["S0001"] and selection.HANDOFF not in ctx.handoff
    ctx = dataclasses.replace(make_context(tmp_path / "work", ["filter.tau=2"], force=True), handoff={})
    run(ctx, "extract")
    ctx.params = {**ctx.params, "filter": {**ctx.params["filter"], "tau": 3.0}}  # the filter judges otherwise
    opened.clear()
    run(ctx, "filter")
    assert len(opened) == len(handed)


def test_an_extract_file_is_written_byte_for_byte_as_h5py_writes_it(tmp_path):
    """extract_file.write's low-level calls make the bytes that h5py's create_dataset and attrs make."""
    rng = np.random.default_rng(3)
    data = {"keypoints": rng.normal(size=(40, 25, 3)).astype(np.float32), "status": rng.integers(0, 4, 40, np.uint8),
            "person": rng.integers(-1, 3, 40).astype(np.int16), "why_start": np.array([0, 7, 30]),
            "why": np.array(["", "openpose/S0001/S0001_000000000007_keypoints.json: not valid JSON (é)", "bad fit"],
                            dtype=object), "empty": np.zeros((0, 10), np.float32)}
    attrs = {"video": "S0001", "fps": 29.97002997002997, "frames": 40, "problems": json.dumps(["x ü"]), "note": ""}
    with manifest.HDF5File(tmp_path / "h5py.h5", track_order=False) as f:
        for key, value in data.items():
            f.create_dataset(key, data=value, dtype=h5py.string_dtype() if value.dtype == object else None,
                             track_times=False)
        f.attrs.update(attrs)
    extract_file.write(tmp_path / "ours.h5", data, attrs)
    assert (tmp_path / "ours.h5").read_bytes() == (tmp_path / "h5py.h5").read_bytes()
    with h5py.File(tmp_path / "ours.h5") as f:
        assert f["why"].asstr()[:].tolist() == data["why"].tolist() and dict(f.attrs) == attrs


class RunsACommand:
    def __reduce__(self):
        return (os.system, ("echo ran > /dev/null",))


def test_failing_videos_are_rejected_and_the_run_goes_on(charades_raw, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(charades_raw, raw)
    (raw / "vibe" / "S0001" / "vibe_output.pkl").write_bytes(b"\x80\x04not a pickle")
    joblib.dump({1: {"pose": RunsACommand()}}, raw / "vibe" / "S0003" / "vibe_output.pkl")
    work = tmp_path / "work"
    run_all(make_context(work), "charades", raw)
    videos = {r["video"]: r for r in rows(work / "filter" / "videos.csv")}
    assert videos["S0001"]["status"] == "video_rejected" and "vibe_output.pkl" in videos["S0001"]["message"]
    assert int(videos["S0001"]["video_rejected"]) == 250 and videos["S0002"]["status"] == "ok"
    assert videos["S0003"]["status"] == "video_rejected" and "refused to load posix.system" in videos["S0003"]["message"]
    totals = manifest.read_json(work / "shards" / "manifest.json")["totals"]
    assert totals["frames_kept"] + sum(totals["frames_dropped"].values()) == totals["frames_in"] == 1690


def test_unknown_action_codes_are_dropped_with_a_reason(charades_raw, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(charades_raw, raw)
    train = raw / "Charades_v1_train.csv"
    train.write_text(train.read_text().replace("c153 ", "c999 ", 1))
    work = tmp_path / "work"
    run_all(make_context(work), "charades", raw)
    dropped = [r for r in rows(work / "filter" / "actions_dropped.csv") if r["reason"] == "unknown_label"]
    assert [r["label"] for r in dropped] == ["c999"]
    assert all("c999" not in r["actions"] for r in rows(work / "filter" / "selection.csv"))


def test_missing_upstream_stage_is_a_clear_error(tmp_path):
    with pytest.raises(PrepareError, match="the filter stage has not completed"):
        run(make_context(tmp_path), "shard")


def test_shards_laid_out_and_filled_a_video_at_a_time_hold_what_one_writer_per_shard_writes(charades_work, tmp_path,
                                                                                            monkeypatch):
    """Uncompressed shards are laid out, then filled by the workers a video at a time; compressed ones are written
    by one worker each. Small shards, so that a video's segments fall in two shards: the same sequences either way."""
    monkeypatch.setattr(shard, "_frame_bytes", lambda pose_size: 6000)  # the sample's 1 MB as about 6 shards
    made = {}
    for compression in ("none", "gzip"):
        work = tmp_path / compression
        shutil.copytree(charades_work, work, symlinks=True)
        run(make_context(work, ["shard.shard_size_mb=1", f"shard.compression={compression}"], jobs=2), "shard")
        found = shard.contents(work)
        sequences = shard.sequences(work)
        readers = {s["file"]: ShardReader(work / "shards" / s["file"]) for s in found["shards"]}
        made[compression] = found, sequences, {r["name"]: readers[r["shard"]][r["name"]] for r in sequences}
    (laid, rows, read), (written, rows_written, read_written) = made["none"], made["gzip"]
    assert len(laid["shards"]) > 2 and any(a["video"] == b["video"] and a["shard"] != b["shard"]
                                           for a, b in zip(rows, rows[1:]))
    assert rows == rows_written and laid["totals"] == written["totals"] and laid["scores"] == written["scores"]
    assert [(s["file"], s["frames"], s["sequences"]) for s in laid["shards"]] == \
        [(s["file"], s["frames"], s["sequences"]) for s in written["shards"]]
    for name, sequence in read.items():
        other = read_written[name]
        assert sequence.actions == other.actions and np.array_equal(sequence.betas, other.betas)
        for field in ("pose", "transl", "joints", "keypoints", "source_frame"):
            assert np.array_equal(getattr(sequence, field), getattr(other, field), equal_nan=True), (name, field)


def test_verify_passes_and_catches_a_flipped_byte(charades_work, tmp_path):
    folder = tmp_path / "shards"
    shutil.copytree(charades_work / "shards", folder)
    assert shard.verify(folder) == []
    path = folder / "train-00000.h5"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    problems = shard.verify(folder)
    assert len(problems) == 1 and "train-00000.h5: sha256 differs" in problems[0]
    shutil.copyfile(charades_work / "shards" / "train-00000.h5", path)
    shutil.copyfile(path, folder / "train-00001.h5")  # a stray shard of another run
    assert shard.verify(folder) == [f"{folder / 'train-00001.h5'}: a shard the manifest does not list"]


def test_interrupted_shard_stage_then_rerun_gives_the_same_shards(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work)
    expected = {p.name: p.read_bytes() for p in (work / "shards").iterdir()}
    shutil.rmtree(work / "shards")
    # A child process writes the shards and is killed after its first sequence, before the stage completes.
    code = ("from prepare.outputs import shards\n"
            "real = shards.Slot.fill\n"
            "def slow(self, sequence):\n"
            "    real(self, sequence); import time; time.sleep(30)\n"
            "shards.Slot.fill = slow\n"
            "from prepare.pipeline import run; from conftest import make_context\n"
            f"run(make_context({str(work)!r}), 'shard')\n")
    child = subprocess.Popen([sys.executable, "-c", code], cwd=Path(__file__).parent)
    partial = work / ".shards.partial"
    for _ in range(200):
        if partial.exists() and any(partial.glob("*.h5")):
            break
        time.sleep(0.05)
    child.kill()
    child.wait()
    assert not (work / "shards" / "manifest.json").exists()
    assert not run(make_context(work), "shard").skipped
    assert {p.name: p.read_bytes() for p in (work / "shards").iterdir()} == expected
    assert not partial.exists()


def test_an_interrupted_extract_resumes_with_the_videos_left(charades_raw, tmp_path):
    work = tmp_path / "work"
    ctx = make_context(work)
    run(ctx, "index", "charades", charades_raw)
    run(ctx, "extract")
    done = work / "extract" / "S0001.h5"
    stamp = done.stat().st_mtime_ns
    # As if the run had stopped after some videos: no stage manifest, some outputs missing.
    (work / "extract" / "_manifest.json").unlink()
    (work / "extract" / "S0003.h5").unlink()
    damaged = work / "extract" / "S0002.h5"  # a flipped value in a file the stopped run had finished
    expected = damaged.read_bytes()
    with h5py.File(damaged, "r+") as f:
        f["keypoints"][45, 3, 0] += 1
    result = run(ctx, "extract")
    assert not result.skipped and (work / "extract" / "S0003.h5").exists()
    assert done.stat().st_mtime_ns == stamp  # finished videos are not redone
    assert damaged.read_bytes() == expected  # a damaged one is
    assert result.manifest["counts"]["frames"] == 1510


def test_shard_plan_splits_evenly_and_in_order():
    kept = [selection.Segment(f"V{i:03d}", 0, split, 0, 1000, 1000, 30.0, "", "")
            for i, split in enumerate(["train"] * 10 + ["test"] * 3)]
    plan = shard.plan_shards(kept, shard_size_mb=0.9, pose_size=72)  # 1000 frames are 0.93 MB
    assert [name for name, _ in plan] == ["test-00000.h5", "test-00001.h5", "test-00002.h5"] + \
        [f"train-{n:05d}.h5" for n in range(10)]
    plan = shard.plan_shards(kept, shard_size_mb=4, pose_size=72)  # 9.3 MB of train in 3 shards of 3-4 videos
    assert [len(rows) for _, rows in plan] == [3, 4, 3, 3]
    assert [r.video for _, rows in plan for r in rows] == sorted(r.video for r in kept if r.split == "test") \
        + [f"V{i:03d}" for i in range(10)]


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_bug_in_a_stage_stops_it_and_is_never_cached_as_a_rejection(jobs, charades_raw, tmp_path, monkeypatch):
    from prepare.core.errors import WorkError
    from prepare.formats import kinds

    work = tmp_path / "work"
    ctx = make_context(work, jobs=jobs)
    run(ctx, "index", "charades", charades_raw)
    real = kinds.charades

    def broken(raw, row, *args):
        if row["id"] == "S0003":
            raise AttributeError("'NoneType' object has no attribute 'frame_ids'")
        return real(raw, row, *args)

    monkeypatch.setitem(kinds.ADAPTERS, "charades", broken)
    with pytest.raises(WorkError, match=r"extract stopped at S0003: AttributeError: 'NoneType' object"):
        run(ctx, "extract")
    assert manifest.read_manifest(work / "extract") is None  # nothing recorded as complete
    monkeypatch.setitem(kinds.ADAPTERS, "charades", real)
    result = run(ctx, "extract")
    assert not result.skipped and result.manifest["videos"]["S0003"]["status"] == "ok"
    assert result.manifest["counts"]["videos_rejected"] == 0


def test_hostile_and_malformed_rows_reject_their_video_and_the_rest_runs(charades_raw, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(charades_raw, raw)
    train = raw / "Charades_v1_train.csv"
    lines = train.read_text().splitlines()
    s0000 = lines[1]
    long_id = "S" + "0" * 198  # 199 characters: <id>.h5 would not be a plain file name
    lines += [s0000.replace("S0000,", "../X/S0000,", 1), s0000.replace("S0000,", "/abs/evil,", 1),
              s0000.replace("S0000,", f"{long_id},", 1),
              s0000.replace("S0000,", "S0100,", 1).replace("c097 0.49 3.89", "c001 abc 2.0"),
              "S0101,P000,Kitchen,5"]
    lines[2] = lines[2].replace("c097 0.19 3.22", "c097 -1.5 3.22")  # S0001
    train.write_text("\ufeff" + "\r\n".join(lines) + "\r\n")  # as a spreadsheet writes it: a BOM, CRLF
    test = raw / "Charades_v1_test.csv"
    test.write_text(test.read_text() + s0000 + "\n")  # S0000 in train and in test
    work = tmp_path / "work"
    run_all(make_context(work), "charades", raw)
    videos = {r["video"]: r for r in rows(work / "filter" / "videos.csv")}
    for hostile in ("../X/S0000", "/abs/evil", long_id):
        assert videos[hostile]["status"] == "video_rejected" and "is not a plain name" in videos[hostile]["message"]
    assert "at most 128 characters" in videos[long_id]["message"]
    assert "line 10: malformed action segment 'c001 abc 2.0'" in videos["S0100"]["message"]
    assert "line 11: has another number of fields" in videos["S0101"]["message"]
    assert videos["S0000"]["status"] == "video_rejected" and "listed more than once (train and test)" in \
        videos["S0000"]["message"] and len([r for r in rows(work / "index" / "videos.csv") if r["id"] == "S0000"]) == 1
    assert videos["S0001"]["status"] == "ok" and int(videos["S0001"]["kept"]) > 0  # the others are unharmed
    first = next(a for a in rows(work / "filter" / "selection.csv") if a["video"] == "S0001")
    assert first["start"] == "0" and first["actions"].startswith("c097 0 ")  # a negative start is clipped
    escaped = [p for p in tmp_path.rglob("*") if "evil" in p.name or p.name == "X"]
    assert escaped == [] and not (tmp_path / "X").exists()
    assert not any("evil" in p.name for p in (work / "reports").rglob("*"))


def test_a_stray_file_among_the_prox_recordings_is_skipped(prox_raw, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(prox_raw, raw)
    (raw / "recordings" / ".DS_Store").write_bytes(b"\0\0\0\1Bud1")
    (raw / "recordings" / "backup").mkdir()  # a folder that is not a recording: rejected, not the dataset
    work = tmp_path / "work"
    run(make_context(work), "index", "prox", raw)
    found = {r["id"]: r for r in rows(work / "index" / "videos.csv")}
    assert sorted(found) == sorted([*(p.name for p in (prox_raw / "recordings").iterdir()), "backup"])
    assert found["backup"]["status"] == "video_rejected" and found["backup"]["message"]
    assert all(r["status"] == "ok" for name, r in found.items() if name != "backup")


def test_one_command_at_a_time_in_a_work_folder(charades_work, tmp_path):
    from prepare.pipeline import locked

    work = tmp_path / "work"
    shutil.copytree(charades_work, work)
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; sys.path.insert(0, 'tests');"
                               "from prepare.pipeline import locked\n"
                               f"with locked({str(work)!r}):\n print('held', flush=True); time.sleep(30)"],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(PrepareError, match="another prepare command is working in this folder"):
            run(make_context(work, ["filter.tau=2.0"]), "filter")
        assert manifest.read_manifest(work / "filter")["parameters"]["tau"] == 1.0  # untouched
    finally:
        holder.kill()
        holder.wait()
    with locked(work), locked(work):  # re-entrant within a process
        assert not run(make_context(work, ["filter.tau=2.0"]), "filter").skipped


def test_leftovers_of_a_killed_run_are_swept_and_a_failed_stage_leaves_none(charades_work, tmp_path, monkeypatch):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work)
    (work / ".shards.k1l2m3.partial").mkdir()
    (work / ".shards.k1l2m3.partial" / "train-00000.h5").write_bytes(b"half a shard")
    (work / "filter" / ".frames.csv.x1y2.partial").write_text("half a table")
    assert not run(make_context(work, ["filter.tau=2.0"]), "filter").skipped
    assert not list((work / "filter").glob(".*.partial"))

    def full_disk(*args):
        raise OSError(28, "No space left on device")

    from prepare.core.errors import WorkError

    # The disk fills as a shard is laid out or as a video's frames are written into it (each in a worker).
    for owner, name in ((shards, "_write_at"), (shards.Slot, "fill")):
        with monkeypatch.context() as patched:
            patched.setattr(owner, name, full_disk)
            with pytest.raises(WorkError, match="No space left on device"):
                run(make_context(work, ["filter.tau=2.0"], jobs=1), "shard")
        assert not list(work.glob(".*.partial"))  # neither the old leftover nor this run's scratch folder
    assert manifest.read_manifest(work / "shards") is None


def _pid(_item) -> int:
    time.sleep(0.01)  # long enough that both workers take items
    return os.getpid()


def test_one_pool_serves_every_call_of_a_backend_block_and_each_call_outside_starts_its_own():
    from prepare.core import executor

    with executor.backend(None, 2) as pool:
        inside = set().union(*(executor.run(_pid, range(8), 2, "t", on=pool) for _ in range(4)))
    outside = set().union(*(executor.run(_pid, range(8), 2, "t") for _ in range(4)))
    assert 1 <= len(inside) <= 2 and os.getpid() not in inside  # the same two workers throughout
    assert len(outside) >= 4 and not inside & outside  # at least one new worker for each call


def test_stages_run_one_by_one_on_a_kept_pool_each_take_the_work_folder_again(charades_raw, tmp_path):
    from prepare.core import executor

    with executor.backend(None, 2) as pool:  # the workers forked while index held WORK do not keep it locked
        ctx = dataclasses.replace(make_context(tmp_path / "work", jobs=2), backend=pool)
        for stage in ("index", "extract", "filter"):
            assert not (run(ctx, stage, "charades", charades_raw) if stage == "index" else run(ctx, stage)).skipped


def _bug_or_mark(job):
    folder, item = job
    if item == 0:
        raise ValueError("a bug")
    time.sleep(0.02)
    (folder / str(item)).touch()
    return item


def test_a_stage_stopped_on_a_kept_pool_leaves_no_item_running_and_starts_no_more(tmp_path):
    from prepare.core import executor
    from prepare.core.errors import WorkError

    with executor.backend(None, 2) as pool:
        with pytest.raises(WorkError, match="a bug"):
            executor.run(_bug_or_mark, [(tmp_path, i) for i in range(40)], 2, "extract", on=pool)
        done = len(list(tmp_path.iterdir()))
        time.sleep(0.3)
        assert len(list(tmp_path.iterdir())) == done < 39  # the rest was cancelled; the started ones had ended
        assert executor.run(abs, [-4, -5], 2, "filter", on=pool) == [4, 5]


def _every_seventh_rejected(n: int) -> int:
    if n % 7 == 3:
        raise PrepareError(f"video-{n}.mp4", "unreadable")
    return n


def test_the_pool_gives_every_result_in_order_whatever_the_chunks():
    from prepare.core import executor

    with executor.backend(None, 2) as pool:
        found = executor.run(_every_seventh_rejected, range(300), 2, "t", on=pool)
    assert [r.message if isinstance(r, executor.Failure) else r for r in found] == \
        [f"video-{n}.mp4: unreadable" if n % 7 == 3 else n for n in range(300)]


def test_a_kept_pool_sums_its_workers_seconds_on_items_over_its_passes():
    from prepare.core import executor

    with executor.backend(None, 2) as pool:
        executor.run(time.sleep, [0.05] * 6, 2, "t", on=pool)
        after_one = pool.busy_s
        executor.run(time.sleep, [0.05] * 4, 2, "t", on=pool)
    assert 0.3 <= after_one < 0.3 + 1.0 and 0.5 <= pool.busy_s < 0.5 + 1.0  # sleeps at least; not the waits between


def _first_waits_for_the_last(job: tuple[Path, int, int]) -> bool:
    """Item 0 waits (up to 20 s) for the last item's mark; the others mark that they ran."""
    folder, n, last = job
    if n == 0:
        deadline = time.time() + 20
        while not (folder / str(last)).exists() and time.time() < deadline:
            time.sleep(0.01)
        return (folder / str(last)).exists()
    (folder / str(n)).touch()
    return True


def test_a_slow_first_item_does_not_hold_back_the_items_after_it(tmp_path):
    from prepare.core import executor

    items = [(tmp_path, n, 30) for n in range(31)]  # as the report's plots go first, beside the video pages
    with executor.backend(None, 2) as pool:
        assert executor.run(_first_waits_for_the_last, items, 2, "t", on=pool) == [True] * 31


def test_a_pass_draws_its_bar_on_a_terminal_and_without_one_does_not_even_import_tqdm():
    script = ("import sys\nfrom prepare.core import executor\n"
              "for jobs in (1, 2):\n    assert executor.run(abs, range(-6, 0), jobs, 't') == [6, 5, 4, 3, 2, 1]\n"
              "print('tqdm' in sys.modules)\n")
    hidden = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert hidden.stdout.strip() == "False" and "t:" not in hidden.stderr  # stderr is a pipe: no bar
    shown = subprocess.run([sys.executable, "-c", "from prepare.core import executor\n"
                            "executor.shown = lambda show=None: True\n" + script],  # as on a terminal
                           capture_output=True, text=True, check=True)
    assert shown.stdout.strip() == "True" and shown.stderr.count("t:   0%|          | 0/6") == 2  # a bar a pass


def test_a_bug_ends_its_chunk_and_the_items_after_it_do_not_run(tmp_path):
    from prepare.core import executor

    results, _ = executor._chunk(_bug_or_mark, [(tmp_path, 1), (tmp_path, 0), (tmp_path, 2)])
    assert results[0] == 1 and isinstance(results[1], executor._Broken) and len(results) == 2
    assert not (tmp_path / "2").exists()


@pytest.mark.parametrize("start, count, jobs, seconds", [(0, 0, 2, 0.001), (0, 1, 2, 0.001), (4, 7, 2, 0.001),
                                                         (4, 126, 2, 0.0005), (32, 9848, 16, 0.002), (0, 5, 8, 0.1),
                                                         (4, 126, 2, 0.02), (4, 126, 2, 3.0)])
def test_items_go_to_the_workers_in_chunks_sized_by_their_cost_that_shrink_to_single_items(start, count, jobs, seconds):
    from prepare.core import executor

    chunks = executor.chunks(start, count, jobs, seconds)
    sizes = [b - a for a, b in chunks]
    assert [i for a, b in chunks for i in range(a, b)] == list(range(start, count))  # every item once, in order
    assert all(1 <= n <= executor.CHUNK_ITEMS for n in sizes) and sizes == sorted(sizes, reverse=True)
    assert sizes[-jobs:] == [1] * min(jobs, len(sizes))  # no worker waits on another's big last chunk
    assert max(sizes, default=1) * seconds <= max(seconds, executor.CHUNK_SECONDS)  # a stop waits for little
    if count - start >= 100 and seconds * 4 <= executor.CHUNK_SECONDS:
        assert len(chunks) < (count - start) / 3  # cheap items cost few round trips


def test_pool_workers_end_when_their_parent_is_killed(tmp_path):
    script = ("import os, time\nfrom prepare.core import executor\n"
              f"def work(i):\n    open({str(tmp_path)!r} + f'/{{os.getpid()}}', 'w').close(); time.sleep(60)\n"
              "list(executor.imap(work, range(2), jobs=2))\n")
    parent = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.time() + 20
    while len(list(tmp_path.iterdir())) < 2 and time.time() < deadline:
        time.sleep(0.1)
    workers = [int(p.name) for p in tmp_path.iterdir()]
    assert len(workers) == 2
    parent.kill()
    parent.wait()
    deadline = time.time() + 10
    while any(os.path.exists(f"/proc/{pid}") and "Z" not in open(f"/proc/{pid}/stat").read().split()[2]
              for pid in workers) and time.time() < deadline:
        time.sleep(0.1)
    assert not any(os.path.exists(f"/proc/{pid}") and "Z" not in open(f"/proc/{pid}/stat").read().split()[2]
                   for pid in workers)


def test_non_finite_betas_make_the_frame_a_bad_fit(charades_raw, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(charades_raw, raw)
    path = raw / "vibe" / "S0001" / "vibe_output.pkl"
    tracks = joblib.load(path)
    track = max(tracks.values(), key=lambda t: len(t["frame_ids"]))
    track["betas"][10:15] = np.inf
    joblib.dump(tracks, path)
    work = tmp_path / "work"
    ctx = make_context(work)
    run(ctx, "index", "charades", raw)
    run(ctx, "extract")
    with h5py.File(work / "extract" / "S0001.h5") as f:
        status = f["status"][:]
    bad = {int(track["frame_ids"][i]) for i in range(10, 15)}
    assert {int(f) for f in np.flatnonzero(status == quality.BAD_FIT)} == bad


def test_a_worker_killed_by_the_system_stops_the_stage_with_one_line():
    from prepare.core import executor
    from prepare.core.errors import WorkError

    with pytest.raises(WorkError, match=r"^extract stopped: a worker process died") as error:
        list(executor.imap(_die, range(4), jobs=2, label="extract"))
    assert "\n" not in str(error.value)
    with executor.backend(None, 2) as pool:  # a pool kept for a block: the same, and the next call gets fresh workers
        with pytest.raises(WorkError, match=r"^filter stopped: a worker process died"):
            executor.run(_die, range(4), 2, "filter", on=pool)
        assert executor.run(abs, [-1, -2, -3], 2, "shard", on=pool) == [1, 2, 3]


def _die(item):
    if item == 2:
        os.kill(os.getpid(), 9)  # as the out-of-memory killer would
    return item


def test_an_extract_file_recorded_without_its_stamp_is_checked_by_its_checksum(tmp_path):
    from prepare.core.errors import WorkError
    from prepare.pipeline import extract_file

    (tmp_path / "S0001.h5").write_bytes(b"not what was written")
    older = {"sha256": "0" * 64}  # a manifest from before stamps were recorded
    for video, problem in (("S0001", "changed since extract wrote it"), ("S0002", "missing")):
        with pytest.raises(WorkError, match=f"{video}.h5: {problem}; it is removed"):
            extract_file.read(tmp_path, video, older)
    assert not (tmp_path / "S0001.h5").exists()


def test_a_damaged_extract_file_is_never_used_and_the_next_run_makes_it_again(charades_work, charades_raw, tmp_path,
                                                                              monkeypatch):
    from prepare.core.errors import WorkError

    work = tmp_path / "work"
    shutil.copytree(charades_work, work)  # sizes and mtimes kept: the files are taken as written, not re-hashed
    shards_before = {p.name: p.read_bytes() for p in (work / "shards").glob("*.h5")}
    with monkeypatch.context() as patched:
        patched.setattr(manifest, "sha256_file", lambda path: pytest.fail(f"{path} was hashed"))
        assert not run(make_context(work, ["filter.tau=2.2"]), "filter").skipped
    path = work / "extract" / "S0001.h5"
    touched = work / "extract" / "S0003.h5"  # a new mtime, but the bytes extract wrote: hashed, and still good
    os.utime(touched, ns=(touched.stat().st_atime_ns, touched.stat().st_mtime_ns + 10**9))
    assert not run(make_context(work, ["filter.tau=2.5"]), "filter").skipped and touched.exists()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside the arrays: h5py reads it without complaint
    path.write_bytes(bytes(data))
    with pytest.raises(WorkError, match=r"S0001.h5: changed since extract wrote it; it is removed"):
        run(make_context(work, ["filter.tau=2.0"]), "filter")
    assert not path.exists() and manifest.read_manifest(work / "extract") is None
    stamp = (work / "extract" / "S0002.h5").stat().st_mtime_ns
    run_all(make_context(work), "charades", charades_raw)
    assert path.exists() and (work / "extract" / "S0002.h5").stat().st_mtime_ns == stamp  # only S0001 redone
    assert {p.name: p.read_bytes() for p in (work / "shards").glob("*.h5")} == shards_before


def test_a_stage_whose_outputs_are_gone_or_changed_is_redone_in_the_same_run(charades_work, charades_raw, tmp_path,
                                                                            caplog):
    """As DVC does with its outputs: a deleted extract file or an edited table makes its stage stale, `prepare run`
    redoes just that work and says why; what follows is up to date when the redone outputs are the same."""
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    frames_csv = (work / "filter" / "frames.csv").read_bytes()
    kept = (work / "extract" / "S0002.h5").stat().st_mtime_ns
    (work / "extract" / "S0004.h5").unlink()
    with open(work / "filter" / "frames.csv", "a", encoding="utf-8") as f:
        f.write("edited by hand\n")
    (work / "extract" / "notes.txt").write_text("a user's file beside the outputs is not one of them")
    with caplog.at_level("INFO", logger="prepare"):
        results = run_all(make_context(work), "charades", charades_raw)
    assert [r.skipped for r in results] == [True, False, False, True, True]
    assert [m for m in caplog.messages if "changed" in m] == [
                               "extract: its outputs changed since it wrote them: S0004.h5 missing",
                               "filter: its outputs changed since it wrote them: frames.csv changed"]
    assert (work / "extract" / "S0004.h5").exists() and (work / "filter" / "frames.csv").read_bytes() == frames_csv
    assert (work / "extract" / "S0002.h5").stat().st_mtime_ns == kept  # only the missing file was made again
    assert all(r.skipped for r in run_all(make_context(work), "charades", charades_raw))


def test_force_reads_an_input_again_that_changed_under_the_same_size_and_mtime(charades_raw, tmp_path):
    """`cp -p` or `rsync -a` of a corrected keypoint file keeps its size and mtime: the stamp cannot see it (a
    rerun keeps the extract file), and --force reads every input again."""
    from prepare.pipeline import extract_file

    raw, work = tmp_path / "raw", tmp_path / "work"
    shutil.copytree(charades_raw, raw)
    run_all(make_context(work), "charades", raw)
    path = raw / "openpose" / "S0001" / "S0001_000000000010_keypoints.json"
    before, stamp = path.read_text(), path.stat()
    x = json.loads(before)["people"][0]["pose_keypoints_2d"][0]
    path.write_text(before.replace(f'"pose_keypoints_2d":[{x},', f'"pose_keypoints_2d":[{x + 1:.3f},', 1))
    assert path.stat().st_size == stamp.st_size
    os.utime(path, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))

    def nose_x():
        with extract_file.read(work / "extract", "S0001", None) as f:
            return float(f["keypoints"][10][0][0])

    assert all(r.skipped for r in run_all(make_context(work), "charades", raw)) and nose_x() == pytest.approx(x)
    run_all(make_context(work, force=True), "charades", raw)
    assert nose_x() == pytest.approx(x + 1)


def test_annotated_videos_absent_from_raw_are_one_row_each_in_frames_csv(charades_raw, tmp_path):
    """The full Charades CSVs beside a RAW that holds a few of their videos: each absent video is rejected,
    its annotated frames accounted for, in one row."""
    raw, work = tmp_path / "raw", tmp_path / "work"
    shutil.copytree(charades_raw, raw)
    absent = 2000
    with open(raw / "Charades_v1_train.csv", "a", encoding="utf-8") as f:
        f.writelines(f"X{n:04d},S1,Kitchen,6,7,Yes,A person cooks.,stove,,c092 1.0 20.0,30.0\n" for n in range(absent))
    ctx = make_context(work)
    run(ctx, "index", "charades", raw)
    for stage in ("extract", "filter"):
        run(ctx, stage)
    runs_ = rows(work / "filter" / "frames.csv")
    away = [r for r in runs_ if r["video"].startswith("X")]
    assert len(away) == absent and {(r["start"], r["reason"]) for r in away} == {("0", "video_rejected")}
    assert all(int(r["end"]) == int(r["frames"]) == 900 for r in away)  # 30 s at the sample's 30 fps
    videos = {r["video"]: r for r in rows(work / "filter" / "videos.csv")}
    assert sum(int(v["frames"]) - int(v["kept"]) for v in videos.values()) == sum(int(r["frames"]) for r in runs_)
    assert (work / "filter" / "frames.csv").stat().st_size < 200 * (len(runs_) + 1)  # bytes grow with the runs


def test_the_official_charades_files_beside_the_sample_stay_small_and_open(charades_raw, tmp_path):
    """The whole official annotation files (9,848 videos) beside the sample's seven: every absent video is one
    rejected run, every frame is accounted for, WORK stays under 50 MB, the report's index opens in headless
    Chromium, and inspect --frames gives an absent video's reason."""
    raw, work = tmp_path / "raw", tmp_path / "work"
    shutil.copytree(charades_raw, raw)
    sample = {r["id"] for split in ("train", "test") for r in rows(raw / f"Charades_v1_{split}.csv")}
    for split in ("train", "test"):
        with open(raw / f"Charades_v1_{split}.csv", "a", encoding="utf-8") as f:
            f.write(official_csv(split).split("\n", 1)[1])
    run_all(make_context(work, jobs=2), "charades", raw)
    videos = {r["video"]: r for r in rows(work / "filter" / "videos.csv")}
    assert len(videos) == 7 + 9848
    runs_ = rows(work / "filter" / "frames.csv")
    assert sum(int(v["frames"]) - int(v["kept"]) for v in videos.values()) == sum(int(r["frames"]) for r in runs_)
    absent = [r for r in runs_ if r["video"] not in sample]
    assert len(absent) == 9848 and {r["reason"] for r in absent} == {"video_rejected"}
    size = sum(p.stat().st_size for p in work.rglob("*") if p.is_file())
    assert size < 50e6, f"WORK holds {size / 1e6:.1f} MB"
    if shutil.which("chromium"):
        done = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                               "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}", "--enable-logging=stderr",
                               "--dump-dom", (work / "reports" / "index.html").as_uri()],
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0 and "Uncaught" not in done.stderr, done.stderr[-2000:]
        assert "of 9855 videos shown" in done.stdout  # the index's script ran over every row
    from click.testing import CliRunner
    from prepare import cli
    output = CliRunner().invoke(cli.main, ["inspect", "--work", str(work), "46GP8", "--frames"],
                                catch_exceptions=False).output
    assert "video_rejected" in output and "46GP8.mp4" in output, output


def _sequences(shard_folder: Path) -> dict:
    out = {}
    for path in sorted(shard_folder.glob("*.h5")):
        with ShardReader(path) as reader:
            out.update({s.name: s for s in (reader[i] for i in range(len(reader)))})
    return out


def test_weak_perspective_fits_are_placed_where_their_cameras_see_them(charades_work, tmp_path):
    """The sample's cameras (VIBE fits) see the body from about 2 f / (sx W) = 2 x 400 / (0.6 x 320) = 4.17 m:
    the shards carry that depth, a body that sits goes down, the joints move with the translation; with
    shard.translation=none it stays at the camera."""
    placed = _sequences(charades_work / "shards")
    depths = np.concatenate([s.transl[:, 2] for s in placed.values()])
    assert 3.4 < depths.min() and depths.max() < 5.0 and abs(np.median(depths) - 4.17) < 0.1
    sitting = [s for s in placed.values() if any(code == "c151" and end - start > 30 for code, start, end in s.actions)]
    assert sitting and max(np.ptp(s.transl[:, 1]) for s in sitting) > 0.25  # y is down: the pelvis goes 0.35 m down
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    run(make_context(work, ["shard.translation=none"]), "shard")
    still = _sequences(work / "shards")
    assert still.keys() == placed.keys()
    for name, s in still.items():
        assert not s.transl.any()
        assert np.allclose(placed[name].joints - placed[name].transl[:, None], s.joints, atol=1e-5)


def test_messages_about_raw_files_name_them_relative_to_raw(charades_raw, tmp_path, caplog):
    """A rejected video's message (filter/videos.csv), a file's problem (the extract file's problems) and its
    warning name the file as the layout does, relative to RAW, whichever way RAW was given."""
    raw = tmp_path / "raw"
    shutil.copytree(charades_raw, raw)
    (raw / "vibe" / "S0000" / "vibe_output.pkl").write_bytes(b"\x80\x02cos\nsystem\n.")  # a refused global
    keypoints = sorted((raw / "openpose" / "S0001").iterdir())[5]
    keypoints.write_text("{not json")
    ctx = make_context(tmp_path / "work")
    with caplog.at_level("WARNING", logger="prepare"):
        for stage in ("index", "extract", "filter"):
            run(ctx, stage, *(("charades", raw) if stage == "index" else ()))
    assert f"openpose/S0001/{keypoints.name}: not valid JSON" in caplog.messages[0] and str(tmp_path) not in caplog.text
    rows = {r["video"]: r for r in csv.DictReader(open(tmp_path / "work" / "filter" / "videos.csv"))}
    assert rows["S0000"]["status"] == "video_rejected"
    assert rows["S0000"]["message"].startswith("vibe/S0000/vibe_output.pkl: ")
    with h5py.File(tmp_path / "work" / "extract" / "S0001.h5") as f:
        problems = json.loads(f.attrs["problems"])
    assert problems and all(p.startswith(f"openpose/S0001/{keypoints.name}") for p in problems), problems
    assert str(tmp_path) not in (tmp_path / "work" / "filter" / "videos.csv").read_text() + str(problems)


def test_another_joblib_stops_extract_and_rejects_no_video(charades_raw, tmp_path, monkeypatch):
    """The fit reader builds on one joblib's internals: with another installed, extract stops naming the
    fix and records nothing, so that once it is fixed the same run rejects no video for it."""
    import joblib
    from prepare.core.errors import WorkError
    ctx = make_context(tmp_path / "work")
    run(ctx, "index", "charades", charades_raw)
    monkeypatch.setattr(joblib, "__version__", "1.4.2")
    with pytest.raises(WorkError, match=r"joblib 1.4.2 is installed.*pip install joblib==1.6.0"):
        run(ctx, "extract")
    assert not (tmp_path / "work" / "extract" / "_manifest.json").exists()
    monkeypatch.undo()
    run(ctx, "extract")
    videos = json.loads((tmp_path / "work" / "extract" / "_manifest.json").read_text())["videos"]
    assert not [v for v in videos.values() if "joblib" in v.get("message", "")]


def test_a_degenerate_weak_camera_is_a_bad_fit_and_the_shards_stay_finite(charades_raw, tmp_path):
    """A VIBE camera with a subnormal or tiny scale on some frames, those frames' keypoints at the image centre
    (where such a camera projects every joint, so the 2D check agrees): the frames are bad fits, and the shards
    hold only finite values at plausible depths (the 1 s smoothing once spread inf and NaN from them)."""
    import joblib

    raw = tmp_path / "raw"
    shutil.copytree(charades_raw, raw)
    fit = raw / "vibe" / "S0001" / "vibe_output.pkl"
    tracks = joblib.load(fit)  # our own sample's file
    track = tracks[min(tracks)]
    frames = track["frame_ids"]
    hit = (frames >= 40) & (frames < 70)
    track["orig_cam"][hit, :2] = np.where(frames[hit, None] % 2 == 0, 1.4e-45, 1e-12)
    joblib.dump(tracks, fit)
    width, height = 320, 240
    for frame in frames[hit]:
        path = raw / "openpose" / "S0001" / f"S0001_{int(frame):012d}_keypoints.json"
        data = json.loads(path.read_text())
        data["people"] = [{**data["people"][0], "pose_keypoints_2d": [width / 2, height / 2, 0.9] * 25}]
        path.write_text(json.dumps(data))
    work = tmp_path / "work"
    run_all(make_context(work), "charades", raw)
    why = reasons(work, "S0001")
    assert all(why.get(int(f)) == "bad_fit" for f in frames[hit]), why
    runs = [r for r in rows(work / "filter" / "frames.csv") if r["video"] == "S0001" and r["reason"] == "bad_fit"]
    assert any("camera places the body outside 0.3-50 m" in r["detail"] for r in runs), runs
    placed = _sequences(work / "shards")
    for s in placed.values():
        assert all(np.isfinite(getattr(s, k)).all() for k in ("pose", "transl", "joints", "betas")), s.name
        assert 0.3 <= s.transl[:, 2].min() and s.transl[:, 2].max() <= 50, s.name
    assert shard.verify(work / "shards") == []


class _Extract:
    """The part of an extract file that placing a segment reads: its weak cameras and the image size."""

    def __init__(self, cam, width=320, height=240):
        self.attrs = {"projection": json.dumps({"kind": "weak"}), "width": width, "height": height}
        self._cam = cam

    def __getitem__(self, name):
        assert name == "camera"
        return self._cam


SCALES = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32), st.sampled_from([1.4e-45, 1e-12, -1e-12]),
                   st.floats(min_value=0.046875, max_value=8.0, width=32))  # 53 m to 0.31 m: either side of a bound


@settings(max_examples=80, deadline=None)
@example(pieces=[(8.0, 10), (0.05, 21)], shift=0.0)  # 0.31 m, then 50 m: the smoothing alone goes to -15 m
@given(pieces=st.lists(st.tuples(SCALES, st.integers(1, 40)), min_size=1, max_size=6), shift=st.floats(-10, 10, width=32))
def test_any_weak_camera_is_placed_finite_and_plausible_or_is_a_bad_fit(pieces, shift):
    """Whatever the cameras' scales (subnormal to huge, any sign, NaN) with keypoints that agree with them: each
    run of frames that extract does not call a bad fit is placed by the shard stage at finite, plausible depths."""
    from types import SimpleNamespace

    from prepare.formats import kinds
    from prepare.rules import segments

    scales = [scale for scale, frames in pieces for _ in range(frames)]  # runs of one scale: jumps between them
    cam = np.array([[s, s, shift, 0.1] for s in scales], np.float32)  # as the extract file stores them
    depth = (0.3, 50.0)
    ok = kinds.placeable(cam, 320, 240, depth)
    for a, b in segments.runs(ok):
        n = b - a
        data = {"transl": np.zeros((n, 3), np.float32), "joints": np.zeros((n, 25, 3), np.float32)}
        out = shard.placed(_Extract(cam), SimpleNamespace(start=int(a), fps=30.0), data, depth)
        assert np.isfinite(out["transl"]).all() and np.isfinite(out["joints"]).all()
        assert depth[0] <= out["transl"][:, 2].min() and out["transl"][:, 2].max() <= depth[1]
