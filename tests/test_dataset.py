"""Reading a shard folder: windows, 6D rotations, masks, worker processes of any start method, generations."""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from prepare.outputs.dataset import ShardDataset, ShardFolder, membership, pose_6d, window_starts
from prepare.core.errors import PrepareError
from prepare.geometry import rotation
from prepare.rtvae.data import MotionDataset, collate, features
from prepare.outputs.shards import ShardReader


def test_window_starts():
    assert window_starts(100, 40) == [0, 40]
    assert window_starts(100, 40, pad=True) == [0, 40, 80]
    assert window_starts(100, 40, 30) == [0, 30, 60]
    assert window_starts(100, 40, 30, pad=True) == [0, 30, 60]  # the last full window ends at 100
    assert window_starts(101, 40, 30, pad=True) == [0, 30, 60, 90]
    assert window_starts(20, 40) == [] and window_starts(20, 40, pad=True) == [0]
    assert window_starts(100, 10, 50, pad=True) == [0, 50]  # frames 60-100 fall between windows, not after
    assert window_starts(100) == [0]


def test_membership_is_half_open():
    inside = membership([(0, 2), (2, 5), (4, 4)], 6)
    assert inside.tolist() == [[True, False, False], [True, False, False], [False, True, False],
                               [False, True, False], [False, True, False], [False, False, False]]
    assert membership([], 3).shape == (3, 0)


def test_windows_match_the_shards(shards):
    data = ShardDataset(shards, "train", window=40, stride=25, pad=True)
    readers = [ShardReader(shards / s["file"]) for s in json.loads((shards / "manifest.json").read_text())["shards"]
               if s["split"] == "train"]
    lengths = [int(n) for reader in readers for n in reader.lengths]
    assert len(data) == sum(len(window_starts(n, 40, 25, pad=True)) for n in lengths) > len(lengths)
    padded = 0
    for i in range(len(data)):
        item = data[i]
        seq = next(reader[item["name"]] for reader in readers if item["name"] in reader.names)
        a, n = item["start"], min(40, len(seq) - item["start"])
        assert item["pose"].shape == (40, 72) and item["joints"].shape == (40, 25, 3)
        assert item["mask"].tolist() == [True] * n + [False] * (40 - n)
        assert np.array_equal(item["pose"][:n].numpy(), seq.pose[a:a + n]) and not item["pose"][n:].any()
        assert np.array_equal(item["joints"][:n].numpy(), seq.joints[a:a + n])
        expected = torch.zeros(40, len(data.classes), dtype=torch.bool)
        for code, start, end in seq.actions:
            expected[max(start - a, 0):max(min(end - a, n), 0), data.classes.index(code)] = True
        assert torch.equal(item["actions"], expected)
        present = {data.classes[c] for c in expected.any(0).nonzero().flatten()}
        assert {c for c, _, _ in data.window_actions(i)} == present
        padded += n < 40
    assert padded > 0


def test_whole_sequences_and_6d(shards):
    data = ShardDataset(shards, "test", rotation="6d")
    with ShardReader(data.readers[0].path) as reader:
        seq = reader[0]
    item = data[0]
    assert item["pose"].shape == (len(seq), 24 * 6) and item["mask"].all()
    matrices = rotation.six_d_to_matrix(item["pose"].reshape(len(seq), 24, 6).double())
    expected = rotation.axis_angle_to_matrix(torch.as_tensor(seq.pose, dtype=torch.float64).reshape(len(seq), 24, 3))
    assert torch.allclose(matrices, expected, atol=1e-5)
    assert torch.equal(pose_6d(seq.pose), item["pose"])


def _same(one, two):
    assert one.keys() == two.keys()
    for key in one:
        if isinstance(one[key], torch.Tensor):
            assert torch.equal(one[key], two[key]), key
        else:
            assert one[key] == two[key], key


@pytest.mark.parametrize("which", ["ShardDataset", "MotionDataset"])
def test_spawned_workers_give_the_same_items(shards, which):
    if which == "ShardDataset":
        data, options = ShardDataset(shards, "train", window=30, pad=True, rotation="6d"), {}
    else:
        data, options = MotionDataset(shards, "train", num_frames=60, min_frames=30), {"collate_fn": collate}
    serial = list(DataLoader(data, batch_size=3, **options))  # reads first, so the readers hold open files
    spawned = list(DataLoader(data, batch_size=3, num_workers=2, multiprocessing_context="spawn", **options))
    assert len(serial) == len(spawned) > 1
    for one, two in zip(serial, spawned):
        _same(one, two)


def test_a_folder_is_resolved_once(shards, tmp_path):
    """WORK/shards as a link switched to a new generation: an open dataset keeps reading its own."""
    old, new = tmp_path / "gen-1", tmp_path / "gen-2"
    shutil.copytree(shards, old)
    shutil.copytree(shards, new)
    shutil.copyfile(shards / "test-00000.h5", new / "train-00000.h5")  # the new generation differs
    link = tmp_path / "shards"
    link.symlink_to(old)
    data = ShardDataset(link, "train", window=20)
    motion = MotionDataset(link, "train", num_frames=10**6)
    link.unlink()
    link.symlink_to(new)
    assert data.folder.root == old.resolve() and repr(data).startswith(f"ShardDataset({str(old.resolve())!r}")
    reference = ShardDataset(old, "train", window=20)
    assert len(data) == len(reference)
    for i in range(len(data)):
        _same(data[i], reference[i])
    with ShardReader(old / "train-00000.h5") as reader:
        seq = reader[0]
        assert torch.equal(motion.item(0, np.random.default_rng(0))["x"], features(seq.pose, seq.transl))
    assert len(ShardDataset(link, "train", window=20)) != len(reference)  # a new one reads the new generation


def test_bad_folders_and_options(shards, tmp_path):
    with pytest.raises(PrepareError, match=f"{tmp_path / 'manifest.json'}: no shard manifest"):
        ShardDataset(tmp_path)
    with pytest.raises(PrepareError, match=f"{tmp_path / 'manifest.json'}: no shard manifest"):
        MotionDataset(tmp_path)
    (tmp_path / "manifest.json").write_text('{"schema": "something else"}')
    with pytest.raises(PrepareError, match="manifest.json: not a prepare.motion-shard manifest"):
        ShardFolder(tmp_path)
    with pytest.raises(PrepareError, match=r"no shards of split 'val' \(splits: test, train\)"):
        ShardDataset(shards, "val")
    with pytest.raises(ValueError, match="rotation 'euler'"):
        ShardDataset(shards, rotation="euler")
    with pytest.raises(ValueError, match="window 0"):
        ShardDataset(shards, window=0)


def test_reprs_name_the_folder_not_the_data(shards):
    root = os.fspath(shards.resolve())
    assert repr(ShardDataset(shards, "train", window=30, stride=10)) == (
        f"ShardDataset({root!r}, split='train', items={len(ShardDataset(shards, 'train', window=30, stride=10))}, "
        "window=30, stride=10, pad=False, rotation='axis-angle')")
    motion = MotionDataset(shards, "test", num_frames=50, min_frames=20)
    assert repr(motion) == (f"MotionDataset({root!r}, split='test', mode='multi', sequences=1, "
                            f"classes={len(motion.present)}, frames=20-50)")
    assert repr(ShardFolder(shards)) == f"ShardFolder({root!r}, dataset='charades', splits=['test', 'train'])"


def test_an_open_folder_keeps_its_generation_through_any_number_of_switches(shards, tmp_path):
    """A dataset opened on WORK/shards reads its own generation after two (or more) new ones are published,
    also in a worker process it is pickled to; once every holder is gone, the next switch removes it."""
    import gc
    import pickle
    from prepare.core.manifest import publish
    link = tmp_path / "shards"
    first = tmp_path / ".shards.new"
    shutil.copytree(shards, first)
    held = publish(first, link)
    data = ShardDataset(link, "train", window=20)
    copy = pickle.loads(pickle.dumps(data))  # as a spawned DataLoader worker gets it
    for _ in range(3):
        shutil.copytree(shards, tmp_path / ".shards.new")
        publish(tmp_path / ".shards.new", link)
    assert held.exists() and link.resolve() != held
    _same(data[0], copy[0])
    _same(data[len(data) - 1], ShardDataset(held, "train", window=20)[len(data) - 1])
    del data, copy
    gc.collect()
    shutil.copytree(shards, tmp_path / ".shards.new")
    publish(tmp_path / ".shards.new", link)
    assert not held.exists()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".shards")) == [".shards.4", ".shards.5"]


def test_a_folder_switched_while_it_is_opened_is_read_whole(shards, tmp_path, monkeypatch):
    """Two generations published between resolving WORK/shards and leasing what it resolved to remove that
    generation: the folder is resolved again, and the newest one is read."""
    from prepare.outputs import dataset
    from prepare.core.manifest import publish
    link = tmp_path / "shards"
    shutil.copytree(shards, tmp_path / ".shards.new")
    publish(tmp_path / ".shards.new", link)
    real, switched = dataset.lease, []

    def late(folder):  # two `prepare shard --force` runs land just before the lease is taken
        if not switched:
            for _ in range(2):
                shutil.copytree(shards, tmp_path / ".shards.new")
                switched.append(publish(tmp_path / ".shards.new", link))
        return real(folder)

    monkeypatch.setattr(dataset, "lease", late)
    opened = ShardFolder(link)
    assert opened.root == switched[-1] and len(ShardDataset(opened, "train", window=20)) > 0


def _readme_block(marker: str) -> str:
    """The README's python example that contains ``marker``."""
    import re
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text(encoding="utf-8")
    return next(b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if marker in b)


@pytest.mark.slow
def test_the_readmes_dataloader_example_runs_under_spawn_and_names_every_batch_key(shards, tmp_path):
    import re
    import subprocess
    import sys
    example = _readme_block("DataLoader(")
    listed = set(re.findall(r'batch\["(\w+)"\]', example))
    assert listed == set(ShardDataset(shards, "train", window=60, pad=True)[0])  # every key an item has, no other
    script = tmp_path / "example.py"
    script.write_text("import multiprocessing\nmultiprocessing.set_start_method('spawn', force=True)\n"
                      + example.replace("build/sample/shards", str(shards)).replace("num_workers=4", "num_workers=2"))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
