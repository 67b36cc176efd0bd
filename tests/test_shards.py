import multiprocessing
import pickle

import h5py
import numpy as np
import pytest

from prepare.outputs import shards
from prepare.core.errors import PrepareError


def sequences(rng, lengths):
    return [shards.Sequence(name=f"V{i}_0", video=f"V{i}", fps=30.0, betas=rng.normal(size=10).astype(np.float32),
                            pose=rng.normal(size=(n, 72)).astype(np.float32), transl=rng.normal(size=(n, 3)),
                            joints=rng.normal(size=(n, 25, 3)), keypoints=rng.normal(size=(n, 25, 3)),
                            source_frame=np.arange(10, 10 + n), actions=[("c001", 0, n // 2), ("c000", 1, n)])
            for i, n in enumerate(lengths)]


@pytest.mark.parametrize("compression", shards.COMPRESSION)
def test_write_and_random_access(tmp_path, compression):
    rng = np.random.default_rng(0)
    written = sequences(rng, [40, 7, 100])
    path = tmp_path / "train-00000.h5"
    shards.write(path, written, [("c000", "zero"), ("c001", "one")], dataset="sample", split="train",
                 body_model="smpl", compression=compression)
    with shards.ShardReader(path) as reader:
        assert len(reader) == 3 and reader.names == ["V0_0", "V1_0", "V2_0"]
        seq = reader["V2_0"]
        assert np.array_equal(seq.pose, written[2].pose) and np.array_equal(seq.source_frame, np.arange(10, 110))
        assert seq.actions == [("c001", 0, 50), ("c000", 1, 100)]
        assert np.array_equal(reader[1].joints, written[1].joints.astype(np.float32))
        assert reader[-1].name == "V2_0"
        with pytest.raises(IndexError):
            reader[3]


def test_rows_written_a_few_at_a_time_land_where_they_belong_in_the_same_bytes(tmp_path, monkeypatch):
    written = sequences(np.random.default_rng(3), [40, 7, 100, 3])
    for name, rows in (("once.h5", shards.GATHER_ROWS), ("parts.h5", 8)):
        monkeypatch.setattr(shards, "GATHER_ROWS", rows)
        written[1].scores = {"jerk": np.arange(7.0)}  # the other scores: NaN
        shards.write(tmp_path / name, written, [("c000", "zero"), ("c001", "one")], dataset="d", split="train",
                     body_model="smpl")
    assert (tmp_path / "once.h5").read_bytes() == (tmp_path / "parts.h5").read_bytes()
    with shards.ShardReader(tmp_path / "parts.h5") as reader:
        for i, sequence in enumerate(written):
            assert np.array_equal(reader[i].pose, sequence.pose) and np.array_equal(reader[i].transl,
                                                                                   sequence.transl.astype(np.float32))
        assert np.array_equal(reader[1].scores["jerk"], np.arange(7.0)) and np.isnan(reader[2].scores["jerk"]).all()


def _fill_in_a_child(slot, sequence):
    slot.fill(sequence)


@pytest.mark.parametrize("lengths", [[40, 7, 100, 3], [], [5]])
def test_a_laid_out_shard_filled_in_any_order_by_any_process_has_the_writers_bytes(tmp_path, lengths):
    written = sequences(np.random.default_rng(5), lengths)
    for i, sequence in enumerate(written):  # what the tables hold varies as in the pipeline
        sequence.rate, sequence.source_rate = ("30000/1001", "25") if i % 2 else ("", "")
        sequence.action_seconds = [(0.5, 1.25), (np.nan, 2.0)] if i % 3 == 0 else []
        sequence.scores = {"jerk": np.linspace(0, 1, len(sequence))} if i == 1 else {}
        sequence.betas = sequence.betas.astype(np.float64)
    classes = [("c000", "zero"), ("c001", "one")]
    shards.write(tmp_path / "written.h5", written, classes, dataset="d", split="train", body_model="smpl")
    slots = shards.lay_out(tmp_path / "laid.h5", [shards.entry(s) for s in written], 72, classes, dataset="d",
                           split="train", body_model="smpl")
    assert [s.row for s in slots] == np.cumsum([0] + lengths)[:-1].tolist()
    context = multiprocessing.get_context("fork")
    for slot, sequence in reversed(list(zip(slots, written))):
        child = context.Process(target=_fill_in_a_child, args=(slot, sequence)) if slot.index == 0 else None
        if child:
            child.start()
            child.join()
            assert child.exitcode == 0
        else:
            slot.fill(sequence)
    assert (tmp_path / "laid.h5").read_bytes() == (tmp_path / "written.h5").read_bytes()
    if len(slots) > 1:
        with pytest.raises(ValueError, match="sequence V1_0 .* is not the one laid out at row 0 \\(V0_0"):
            slots[0].fill(written[1])


def test_a_sequence_whose_fields_differ_in_length_is_refused_by_name(tmp_path):
    uneven = sequences(np.random.default_rng(4), [6])[0]
    uneven.scores = {"jerk": np.zeros(5)}
    with pytest.raises(ValueError, match="sequence V0_0 has 6 frames but frames/scores/jerk has 5"):
        shards.write(tmp_path / "u.h5", [uneven], [("c000", "zero"), ("c001", "one")], dataset="d", split="train",
                     body_model="smpl")


def test_plain_h5py_reads_the_schema(tmp_path):
    path = tmp_path / "s.h5"
    shards.write(path, sequences(np.random.default_rng(1), [5, 6]), [("c000", "zero"), ("c001", "one")],
                 dataset="sample", split="test", body_model="smpl")
    with h5py.File(path) as f:
        assert f.attrs["schema"] == "prepare.motion-shard" and f.attrs["schema_version"] == 2
        assert f.attrs["coordinates"] == "camera: x right, y down, z forward"
        assert f.attrs["units"].startswith("metres") and f.attrs["joint_order"] == "BODY_25"
        assert f.attrs["joint_names"].split(", ")[:2] == ["Nose", "Neck"]
        assert f.attrs["action_ranges"].startswith("half-open")
        assert f["frames/pose"].shape == (11, 72) and f["frames/pose"].chunks is None  # contiguous
        assert f["sequences/start"][:].tolist() == [0, 5]
        assert list(f["classes/code"].asstr()[:]) == ["c000", "c001"]


def test_equal_content_gives_equal_bytes(tmp_path):
    for name in ("a.h5", "b.h5"):
        shards.write(tmp_path / name, sequences(np.random.default_rng(2), [9]), [("c000", "z"), ("c001", "o")],
                     dataset="d", split="train", body_model="smpl", compression="blosc-lz4")
    assert (tmp_path / "a.h5").read_bytes() == (tmp_path / "b.h5").read_bytes()


def test_not_a_shard(tmp_path):
    with h5py.File(tmp_path / "x.h5", "w") as f:
        f["a"] = 1
    with pytest.raises(PrepareError, match="x.h5: not a prepare.motion-shard shard"):
        shards.ShardReader(tmp_path / "x.h5")
    shards.write(tmp_path / "z.h5", [], [], dataset="d", split="train", body_model="smpl")
    with h5py.File(tmp_path / "z.h5", "r+") as f:
        f.attrs["schema_version"] = 3
    newer = "z.h5: prepare.motion-shard schema version 3; this reader reads versions 1, 2$"
    with pytest.raises(PrepareError, match=newer):
        shards.ShardReader(tmp_path / "z.h5")
    (tmp_path / "y.h5").write_text("nope")
    with pytest.raises(PrepareError, match="y.h5: not a readable HDF5"):
        shards.ShardReader(tmp_path / "y.h5")


def test_version_1_shards_still_read(tmp_path):
    """A shard as version 1 wrote it (no convention attributes) reads, with the conventions it kept."""
    written = sequences(np.random.default_rng(3), [12, 8])
    path = tmp_path / "v1.h5"
    shards.write(path, written, [("c000", "zero"), ("c001", "one")], dataset="d", split="train", body_model="smpl")
    with h5py.File(path, "r+") as f:
        for name in shards.CONVENTIONS:
            del f.attrs[name]
        f.attrs["schema_version"] = 1
    with shards.ShardReader(path) as reader:
        assert reader.schema_version == 1 and reader.attrs["joint_order"] == "BODY_25"
        assert reader.attrs["coordinates"] == shards.CONVENTIONS["coordinates"]
        assert np.array_equal(reader[1].pose, written[1].pose) and reader[1].actions == [("c001", 0, 4), ("c000", 1, 8)]


def test_a_window_reads_its_frames_and_cuts_its_actions(tmp_path):
    written = sequences(np.random.default_rng(4), [30, 20])
    path = tmp_path / "s.h5"
    shards.write(path, written, [("c000", "zero"), ("c001", "one")], dataset="d", split="train", body_model="smpl")
    with shards.ShardReader(path) as reader:
        window = reader.window("V1_0", 10, 25)  # runs past the end: cut at frame 20
        assert np.array_equal(window.joints, written[1].joints[10:20].astype(np.float32))
        assert np.array_equal(window.source_frame, np.arange(20, 30))
        assert window.actions == [("c000", 0, 10)]  # c001 covers [0, 10): it ends where the window starts
        assert reader.window(0, 5, 20).actions == [("c001", 0, 10), ("c000", 0, 15)]
        with pytest.raises(IndexError):
            reader.window(0, 31)


def test_clip_actions_uses_half_open_ranges():
    actions = [("a", 0, 10), ("b", 10, 20), ("c", 5, 25)]
    assert shards.clip_actions(actions, 10, 20) == [("b", 0, 10), ("c", 0, 10)]
    assert shards.clip_actions(actions, 0, 10) == [("a", 0, 10), ("c", 5, 10)]
    assert shards.clip_actions(actions, 25, 30) == []


def test_a_reader_pickles_without_its_file_and_reopens_it(tmp_path):
    written = sequences(np.random.default_rng(5), [6, 9])
    path = tmp_path / "s.h5"
    shards.write(path, written, [("c000", "zero"), ("c001", "one")], dataset="d", split="train", body_model="smpl")
    reader = shards.ShardReader(path)
    assert np.array_equal(reader[0].pose, written[0].pose)  # the file is open now
    copy = pickle.loads(pickle.dumps(reader))
    assert copy.names == reader.names and np.array_equal(copy[1].pose, written[1].pose)
    reader.close()
    assert np.array_equal(reader[1].transl, written[1].transl.astype(np.float32))  # reopened after close
    copy.close()
    reader.close()


def test_reprs_are_short(tmp_path):
    written = sequences(np.random.default_rng(6), [250, 4])
    assert repr(written[0]) == "Sequence(name='V0_0', video='V0', frames=250, fps=30, actions=2)"
    path = tmp_path / "s.h5"
    shards.write(path, written, [("c000", "zero"), ("c001", "one")], dataset="d", split="test", body_model="smpl")
    with shards.ShardReader(path) as reader:
        assert repr(reader) == f"ShardReader({str(path)!r}, split='test', sequences=2, frames=254)"
        assert repr(reader[1]) == "Sequence(name='V1_0', video='V1', frames=4, fps=30, actions=2)"


def _one_shard_manifest(folder, path) -> None:
    """A manifest.json for ``folder`` naming the one shard ``path`` (3 sequences, 18 frames) with its sha256."""
    import json
    from prepare.core import manifest
    entry = {"file": path.name, "split": "train", "sha256": manifest.sha256_file(path), "sequences": 3, "frames": 18}
    contents = {"schema": shards.SCHEMA, "schema_version": shards.SCHEMA_VERSION, "shards": [entry], "classes": [],
                "totals": {"frames_in": 18, "frames_kept": 18, "frames_dropped": {}, "sequences": 3}}
    (folder / "manifest.json").write_text(json.dumps(contents))


def _tamper(path, how, secret):
    """Add to a written shard what a crafted one could hold: a link or a dataset reading another file."""
    with h5py.File(path, "a") as f:
        if how == "external link":
            f["frames/extra"] = h5py.ExternalLink(str(secret), "/data")
        elif how == "soft link":
            f["sequences/alias"] = h5py.SoftLink("/sequences/name")
        elif how == "external storage":
            del f["sequences/name"]
            f.create_dataset("sequences/name", shape=(3,), dtype="S8", external=[(str(secret), 0, 24)])
        else:  # a virtual dataset over another file's data
            layout = h5py.VirtualLayout(shape=(4,), dtype="f8")
            layout[:] = h5py.VirtualSource(str(secret), "/data", shape=(4,))
            f.create_virtual_dataset("frames/extra", layout)


@pytest.mark.parametrize("how", ["external link", "soft link", "external storage", "virtual dataset"])
def test_a_shard_that_would_read_outside_itself_is_refused_by_every_reader_and_verify(tmp_path, how):
    from prepare.outputs.dataset import ShardFolder
    from prepare.pipeline.shard import verify

    secret = tmp_path / "elsewhere.h5"
    with h5py.File(secret, "w") as f:
        f["data"] = np.arange(4.0)
    (tmp_path / "secret.txt").write_bytes(b"root:x:0:0:root:/root:/bin/bash\n")
    if how == "external storage":
        secret = tmp_path / "secret.txt"
    folder = tmp_path / "shards"
    folder.mkdir()
    path = folder / "train-00000.h5"
    shards.write(path, sequences(np.random.default_rng(0), [5, 6, 7]), [("c000", "zero"), ("c001", "one")],
                 dataset="d", split="train", body_model="smpl")
    _tamper(path, how, secret)
    with pytest.raises(PrepareError, match="refused: .* which would read outside the shard") as info:
        shards.ShardReader(path)
    assert "root:" not in str(info.value)
    _one_shard_manifest(folder, path)
    problems = verify(folder)  # the sha256 matches: only the structure can tell
    assert len(problems) == 1 and "would read outside the shard" in problems[0], problems
    with pytest.raises(PrepareError, match="would read outside"):
        ShardFolder(folder).readers("train")


@pytest.mark.parametrize("how, problem", [
    ("symbolic link", "refused: a symbolic link"),
    ("loop", "frames/loop links back to a group reached before"),
    ("classes a table", "classes is not a group of tables")])
def test_a_shard_that_is_a_link_loops_or_has_tables_out_of_place_is_refused(tmp_path, how, problem):
    """A shard file that links elsewhere, a hard link that makes a loop (a walk of it would never end), or a
    group that is a table: each refused in one line by every reader and by verify, never a traceback or a hang."""
    from prepare.outputs.dataset import ShardFolder
    from prepare.pipeline.shard import verify

    folder = tmp_path / "shards"
    folder.mkdir()
    path = folder / "train-00000.h5"
    written = tmp_path / "elsewhere.h5" if how == "symbolic link" else path
    shards.write(written, sequences(np.random.default_rng(0), [5, 6, 7]), [("c000", "zero"), ("c001", "one")],
                 dataset="d", split="train", body_model="smpl")
    if how == "symbolic link":
        path.symlink_to(written)
    else:
        with h5py.File(path, "a") as f:
            if how == "loop":
                f["frames/loop"] = f["frames"]
            else:
                del f["classes"]
                f["classes"] = np.zeros(2)
    with pytest.raises(PrepareError, match=problem):
        shards.ShardReader(path)
    _one_shard_manifest(folder, path)
    problems = verify(folder)
    assert len(problems) == 1 and problem.split(": ")[-1] in problems[0], problems
    with pytest.raises(PrepareError, match=problem):
        ShardFolder(folder).readers("train")


@pytest.mark.parametrize("group, name, shape, problem", [
    ("sequences", "betas", (2**33, 10), r"sequences/betas declares shape \(8589934592, 10\) \(320 GiB\), more than a shard"),
    ("actions", "label", (2**40,), r"actions/label declares shape \(1099511627776,\)"),
    ("sequences", "fps", (4,), r"the tables of sequences/ have different numbers of rows \(3, 4\)")])
def test_a_shard_declaring_tables_it_cannot_hold_is_refused_before_reading_them(tmp_path, group, name, shape, problem):
    from prepare.pipeline.shard import verify

    folder = tmp_path / "shards"
    folder.mkdir()
    path = folder / "train-00000.h5"
    shards.write(path, sequences(np.random.default_rng(0), [5, 6, 7]), [("c000", "zero"), ("c001", "one")],
                 dataset="d", split="train", body_model="smpl")
    with h5py.File(path, "a") as f:  # chunked: the file stays small, whatever the declared shape
        dtype = f[f"{group}/{name}"].dtype
        del f[f"{group}/{name}"]
        f.create_dataset(f"{group}/{name}", shape=shape, dtype=dtype, chunks=(1024, *shape[1:]) if shape[0] > 1024 else None)
    with pytest.raises(PrepareError, match=problem):
        shards.ShardReader(path)
    _one_shard_manifest(folder, path)
    problems = verify(folder)
    assert len(problems) == 1 and "refused: " in problems[0], problems


@pytest.mark.parametrize("name", ["/etc/passwd", "../elsewhere/train-00000.h5", "sub/train-00000.h5", ".h5"])
def test_a_manifest_naming_a_shard_outside_its_folder_is_refused(tmp_path, name):
    import json
    from prepare.outputs.dataset import ShardFolder
    from prepare.pipeline.shard import verify

    contents = {"schema": shards.SCHEMA, "schema_version": shards.SCHEMA_VERSION, "classes": [],
                "shards": [{"file": name, "split": "train", "sha256": "0", "sequences": 0, "frames": 0}],
                "totals": {"frames_in": 0, "frames_kept": 0, "frames_dropped": {}, "sequences": 0}}
    (tmp_path / "manifest.json").write_text(json.dumps(contents))
    assert any("not a plain file name in its folder" in p for p in verify(tmp_path))
    with pytest.raises(PrepareError, match="not a plain file name"):
        ShardFolder(tmp_path)


@pytest.mark.parametrize("field, value", [("transl", np.nan), ("joints", np.inf), ("pose", -np.inf), ("betas", np.nan),
                                          ("keypoints", np.inf)])
def test_the_writer_refuses_motion_that_is_not_finite(tmp_path, field, value):
    broken = sequences(np.random.default_rng(5), [6])[0]
    getattr(broken, field).flat[3] = value  # a bug upstream: every kept frame was judged and placed
    with pytest.raises(ValueError, match=f"sequence V0_0: (frames/)?{field} holds values that are not finite"):
        shards.write(tmp_path / "b.h5", [broken], [("c000", "zero"), ("c001", "one")], dataset="d", split="train",
                     body_model="smpl")
    unknown = sequences(np.random.default_rng(5), [6])[0]
    unknown.keypoints[2] = np.nan  # no keypoints (mocap): NaN is "unknown", and is written
    shards.write(tmp_path / "k.h5", [unknown], [("c000", "zero"), ("c001", "one")], dataset="d", split="train",
                 body_model="smpl")


def test_verify_finds_values_that_are_not_finite(tmp_path):
    from prepare.pipeline.shard import verify

    folder = tmp_path / "shards"
    folder.mkdir()
    path = folder / "train-00000.h5"
    shards.write(path, sequences(np.random.default_rng(0), [5, 6, 7]), [("c000", "zero"), ("c001", "one")],
                 dataset="d", split="train", body_model="smpl")
    with h5py.File(path, "r+") as f:  # damaged after writing, its sha256 then recorded
        f["frames/transl"][4] = [np.nan, 0, 0]
        f["frames/joints"][7, 3] = [np.inf, 0, 0]
        f["frames/keypoints"][1] = np.nan  # unknown: allowed
    _one_shard_manifest(folder, path)
    assert verify(folder) == [f"{path}: frames/transl has 1 rows that are not finite",
                              f"{path}: frames/joints has 1 rows that are not finite"]
