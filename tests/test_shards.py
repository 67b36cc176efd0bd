import h5py
import numpy as np
import pytest

from prepare import shards
from prepare.errors import PrepareError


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


def test_plain_h5py_reads_the_schema(tmp_path):
    path = tmp_path / "s.h5"
    shards.write(path, sequences(np.random.default_rng(1), [5, 6]), [("c000", "zero"), ("c001", "one")],
                 dataset="sample", split="test", body_model="smpl")
    with h5py.File(path) as f:
        assert f.attrs["schema"] == "prepare.motion-shard" and f.attrs["schema_version"] == 1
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
    with pytest.raises(PrepareError, match="not a prepare.motion-shard v1 shard"):
        shards.ShardReader(tmp_path / "x.h5")
    (tmp_path / "y.h5").write_text("nope")
    with pytest.raises(PrepareError, match="y.h5: not a readable HDF5"):
        shards.ShardReader(tmp_path / "y.h5")
