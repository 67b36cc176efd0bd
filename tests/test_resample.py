from fractions import Fraction

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation, Slerp

from prepare import cli
from prepare.geometry import resample
from prepare.rules import segments
from prepare.pipeline import selection, shard
from prepare.outputs.shards import ShardReader


def slerp_by_hand(q0: np.ndarray, q1: np.ndarray, w: float) -> np.ndarray:
    """The textbook formula on unit quaternions, along the shorter arc."""
    if np.dot(q0, q1) < 0:
        q1 = -q1
    angle = np.arccos(np.clip(np.dot(q0, q1), -1, 1))
    if angle < 1e-9:
        return q0
    return (np.sin((1 - w) * angle) * q0 + np.sin(w * angle) * q1) / np.sin(angle)


def test_slerp_of_each_joint_follows_the_formula_on_random_rotations():
    rng = np.random.default_rng(0)
    pose = Rotation.random(5 * 3, random_state=1).as_rotvec().reshape(5, 9)  # 5 frames, 3 joints
    at = np.sort(rng.uniform(0, 4, 20))
    found = resample.rotations(pose, at).reshape(20, 3, 3)
    for k, p in enumerate(at):
        i = min(int(p), 3)
        for j in range(3):
            q0, q1 = (Rotation.from_rotvec(pose[f, 3 * j:3 * j + 3]).as_quat() for f in (i, i + 1))
            expected = Rotation.from_quat(slerp_by_hand(q0, q1, p - i))
            assert (Rotation.from_rotvec(found[k, j]) * expected.inv()).magnitude() < 1e-9


@pytest.mark.parametrize("frames, joints, scale, dtype", [(2, 1, 1.0, np.float64), (37, 22, 3.0, np.float32),
                                                         (300, 24, 0.05, np.float32), (90, 55, 1.0, np.float64)])
def test_every_joint_at_once_gives_scipys_slerp_of_each_joint_to_the_bit(frames, joints, scale, dtype):
    rng = np.random.default_rng(frames)
    pose = (rng.normal(size=(frames, 3 * joints)) * scale).astype(dtype)
    pose[: frames // 3] = 0  # a still stretch: arcs of no turn
    at = resample.positions(frames, Fraction(30000, 1001), Fraction(20))
    by_joint = np.stack([Slerp(np.arange(frames), Rotation.from_rotvec(pose[:, 3 * j:3 * j + 3].astype(np.float64)))(
        at).as_rotvec() for j in range(joints)], axis=1).reshape(len(at), -1).astype(dtype)
    found = resample.rotations(pose, at)
    assert found.dtype == dtype and np.array_equal(found, by_joint)  # resampled shards keep their bytes


def test_30_to_60_to_30_returns_the_input():
    rng = np.random.default_rng(2)
    pose = Rotation.random(40 * 24, random_state=3).as_rotvec().reshape(40, 72)
    joints = rng.normal(size=(40, 25, 3))
    up = resample.positions(40, Fraction(30), Fraction(60))
    assert len(up) == 79 and up[-1] == 39
    down = resample.positions(len(up), Fraction(60), Fraction(30))
    back = resample.rotations(resample.rotations(pose, up), down)
    assert np.allclose(resample.linear(resample.linear(joints, up), down), joints, atol=1e-6)
    assert (Rotation.from_rotvec(back.reshape(-1, 3)) * Rotation.from_rotvec(pose.reshape(-1, 3)).inv()
            ).magnitude().max() < 1e-6


def test_positions_never_pass_the_last_frame_and_keep_the_rate():
    for source, target in [(Fraction(30000, 1001), Fraction(20)), (Fraction(25), Fraction(20)), (Fraction(24), Fraction(30))]:
        at = resample.positions(250, source, target)
        assert at[0] == 0 and at[-1] <= 249 and 249 - at[-1] < float(source / target)
        assert np.allclose(np.diff(at), float(source / target))


@pytest.fixture(scope="module")
def resampled(charades_work, tmp_path_factory):
    import shutil
    work = tmp_path_factory.mktemp("resampled") / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    result = CliRunner().invoke(cli.main, ["shard", "--work", str(work), "--set", "shard.fps=20"], catch_exceptions=False)
    assert result.exit_code == 0
    return work


def test_resampled_actions_keep_their_times_within_half_a_frame(resampled):
    """Frame k of a sequence at 20 fps spans [t_k - 1/40, t_k + 1/40): an action's first frame begins, and
    its last frame ends, within half a frame of the annotated seconds (29.97 and 25 fps sources)."""
    checked = set()
    for path in sorted((resampled / "shards").glob("*.h5")):
        with ShardReader(path) as reader:
            for i in range(len(reader)):
                seq = reader[i]
                assert seq.rate == "20" and seq.fps == 20
                source = Fraction(seq.source_rate)
                start, end = Fraction(int(seq.source_frame[0])) / source, Fraction(int(seq.source_frame[-1])) / source
                for (code, a, b), (s, e) in zip(seq.actions, seq.action_seconds):
                    s, e = segments.exact(s), segments.exact(e)
                    if s > start:  # not cut by the segment's start
                        assert abs(start + Fraction(2 * a - 1, 40) - s) <= Fraction(1, 40)
                    if e < end:
                        assert abs(start + Fraction(2 * b - 1, 40) - e) <= Fraction(1, 40)
                checked.add(seq.source_rate)
    assert "25" in checked and any(abs(float(Fraction(r)) - 29.97) < 0.01 for r in checked)


def test_at_30_fps_the_30_fps_sequences_are_the_same_bytes_and_every_shard_verifies(charades_work, tmp_path):
    import shutil
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    result = CliRunner().invoke(cli.main, ["shard", "--work", str(work), "--set", "shard.fps=30"], catch_exceptions=False)
    assert result.exit_code == 0 and shard.verify(work / "shards") == []
    same = 0
    with ShardReader(next((charades_work / "shards").glob("train-*.h5"))) as before:
        with ShardReader(next((work / "shards").glob("train-*.h5"))) as after:
            for name in before.names:
                a, b = before[name], after[name]
                if a.rate == "30":
                    assert all(getattr(a, k).tobytes() == getattr(b, k).tobytes()
                               for k in ("pose", "transl", "joints", "keypoints", "source_frame"))
                    assert a.actions == b.actions and a.action_seconds == b.action_seconds
                    same += 1
                else:
                    assert len(b) >= len(a) and b.rate == "30" and b.source_rate == a.rate  # resampled up
    assert same >= 1


def test_the_same_rate_is_the_identity():
    row = selection.Segment.from_row({"video": "V", "segment": "0", "split": "train", "start": "10", "end": "40",
                                      "length": "30", "fps": "30.0", "actions": "c001 0 12;c002 12 30",
                                      "seconds": "c001 0.2 0.73;c002 0.73 1.5"})
    assert shard.frames_out(row, Fraction(30)) == shard.frames_out(row, None) == 30
    assert shard.segment_actions(row, Fraction(30)) == shard.segment_actions(row, None)
    assert [(a.start, a.end) for a in shard.segment_actions(row, Fraction(15))] == [(0, 6), (6, 15)]


def test_the_trainer_works_at_one_rate_and_says_when_rates_are_mixed():
    from prepare.rtvae.data import one_rate
    assert one_rate(["30", "30", "25"]) == (30.0, ["25", "30"])
    assert one_rate(["30000/1001"] * 3) == (pytest.approx(29.97003), [])
    assert one_rate(["25", "30"]) == (30.0, ["25", "30"])  # a tie: the higher rate


def test_a_sequence_whose_motion_contradicts_its_rate_is_flagged_not_dropped():
    from prepare.rules import scores
    rng = np.random.default_rng(4)
    walk = np.cumsum(rng.normal(0, 0.01, size=(90, 25, 3)), axis=0)  # about 0.5 m/s at 30 fps
    figures = [scores.motion(walk + rng.normal(0, 1e-4, walk.shape), 30.0) for _ in range(12)]
    figures.append(scores.motion(walk, 10.0))  # the same motion stated at 10 fps: three times slower
    notes = scores.rate_check([f[0] for f in figures], [f[1] for f in figures])
    assert notes[:12] == [""] * 12
    assert notes[12].startswith("median joint speed ") and "0.33x the dataset's" in notes[12]
    assert "acceleration" in notes[12]
    assert scores.rate_check([1.0, 2.0], [1.0, 2.0]) == ["", ""]  # too few sequences to judge


def test_sequences_carry_their_motion_figures(charades_work):
    import csv
    with open(charades_work / "shards" / "sequences.csv") as f:
        rows = list(csv.DictReader(f))
    assert all(0.05 < float(r["speed_m_s"]) < 2 and r["rate_check"] == "" for r in rows)


def test_training_on_mixed_rates_says_so_and_on_resampled_shards_does_not(charades_work, resampled, tmp_path):
    from prepare.rtvae.train import train
    said = []
    tiny = ["model.d_model=16", "model.ff=16", "model.layers=1", "model.heads=2", "train.batch_size=2"]
    train(charades_work / "shards", tmp_path / "a", "rtvae", tiny + ["train.steps=1"], say=said.append)
    assert any("warning: the shards mix frame rates (24, 25, 2997/100, 30 fps); the model works at the most common, "
               "29.97 fps" in line for line in said)
    said.clear()
    train(resampled / "shards", tmp_path / "b", "rtvae", tiny + ["train.steps=1"], say=said.append)
    assert not any("mix frame rates" in line for line in said)
