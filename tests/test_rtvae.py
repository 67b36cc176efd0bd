"""The trainer: linear attention, batches, every model and ablation learning, exact resume, generation."""

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from prepare import cli
from prepare.errors import PrepareError
from prepare.rtvae import generate as gen
from prepare.rtvae import rotation
from prepare.rtvae.data import MotionDataset, collate
from prepare.rtvae.model import CausalLinearAttention, ModelConfig, build
from prepare.rtvae.train import TrainingError, evaluate, load, train

TINY = ["d_model=32", "heads=2", "ff=64", "layers=1", "num_frames=40", "batch_size=8", "lr=3e-3", "log_every=1",
        "checkpoint_every=1000"]
VARIANTS = [("rtvae", []), ("rtvae", ["latent_stats=average"]), ("rtvae", ["latent_per=frame"]),
            ("rtvae", ["latent_per=sequence"]), ("rtvae", ["look_back_ahead=false"]), ("actor-multi", []), ("actor", [])]


@pytest.fixture(scope="module")
def shards(charades_work):
    return charades_work / "shards"


@pytest.fixture(scope="module")
def trained(shards, tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    train(shards, run, "rtvae", 30, TINY, say=lambda _: None)
    return run / "checkpoint.pt"


def test_parallel_and_recurrent_linear_attention_agree():
    torch.manual_seed(0)
    attention = CausalLinearAttention(32, 4)
    x = torch.randn(3, 50, 32)
    parallel, _ = attention(x)
    state, steps = None, []
    for t in range(50):
        out, state = attention(x[:, t:t + 1], state=state)
        steps.append(out)
    assert torch.allclose(parallel, torch.cat(steps, 1), atol=1e-5)
    state, chunks = None, []
    for t in range(0, 50, 16):  # chunks of frames, carrying the state, give the same again
        out, state = attention(x[:, t:t + 16], state=state)
        chunks.append(out)
    assert torch.allclose(parallel, torch.cat(chunks, 1), atol=1e-5)


def test_linear_attention_is_causal():
    attention = CausalLinearAttention(16, 2)
    x = torch.randn(1, 20, 16)
    changed = x.clone()
    changed[:, 10:] += 1
    assert torch.allclose(attention(x)[0][:, :10], attention(changed)[0][:, :10], atol=1e-6)


def test_rotation_round_trip():
    aa = torch.randn(500, 3, dtype=torch.float64)
    back = rotation.six_d_to_axis_angle(rotation.axis_angle_to_6d(aa))
    assert torch.allclose(rotation.axis_angle_to_matrix(back), rotation.axis_angle_to_matrix(aa), atol=1e-9)


def test_batches_of_unequal_length(shards):
    data = MotionDataset(shards, "train", num_frames=80)
    rng = np.random.default_rng(0)
    items = [data.item(i, rng) for i in range(len(data))]
    batch = collate(items)
    lengths = [len(it["x"]) for it in items]
    counts = [len(it["labels"]) for it in items]
    assert len(set(lengths)) > 1 and len(set(counts)) > 1
    assert batch["x"].shape == (len(items), max(lengths), 24 * 6 + 3)
    assert batch["mask"].sum(1).tolist() == lengths and batch["label_mask"].sum(1).tolist() == counts
    for n, it in enumerate(items):
        assert not batch["x"][n, lengths[n]:].any() and not batch["membership"][n, lengths[n]:].any()
        assert torch.equal(batch["membership"][n, :lengths[n], :counts[n]], it["membership"])
        assert (batch["action_end"][n, :counts[n]] > 0).all()
        assert torch.allclose(it["x"][0, -3:], torch.zeros(3))  # translation relative to the first frame
    for config in (ModelConfig(pose_dim=72, num_classes=157, d_model=32, heads=2, ff=64, layers=1),
                   ModelConfig(model="actor-multi", pose_dim=72, num_classes=157, d_model=32, heads=2, ff=64, layers=1)):
        out, losses = build(config)(batch)
        assert out.shape == batch["x"].shape and torch.isfinite(losses["loss"])


def test_features_are_6d_rotations_of_the_poses(shards):
    data = MotionDataset(shards, "train")
    pose, transl, _ = data._read(0)
    x = data.item(0, np.random.default_rng(1))["x"]
    assert x.shape[1] == 24 * 6 + 3
    six = x[:, :144].reshape(len(x), 24, 6)
    assert torch.allclose(rotation.six_d_to_matrix(six)[..., :, :2].transpose(-1, -2).reshape(len(x), 24, 6), six,
                          atol=1e-5)


def test_class_balanced_weights(shards):
    data = MotionDataset(shards, "train")
    weights = data.weights()
    counts = np.bincount([l for labels in data.labels for l in set(labels)])
    expected = np.array([np.mean([1 / counts[l] for l in labels]) for labels in data.labels])
    assert np.allclose(weights, expected / expected.sum()) and weights.std() > 0
    assert len(MotionDataset(shards, "test")) == 1  # the test split is separate


@pytest.mark.parametrize("model, extra", VARIANTS, ids=[" ".join([m, *e]) for m, e in VARIANTS])
def test_training_lowers_the_reconstruction_loss(shards, tmp_path, model, extra):
    history = train(shards, tmp_path, model, 200, TINY + extra, say=lambda _: None)
    first = np.mean([h["rc"] for h in history[:5]])
    last = np.mean([h["rc"] for h in history[-10:]])
    assert last < 0.3 * first, (first, last)
    net, _ = load(tmp_path / "checkpoint.pt")
    assert evaluate(net, MotionDataset(shards, "train", 40, "single" if model == "actor" else "multi",
                                       4 if model == "actor-multi" else None)) < first


def test_resume_continues_exactly(shards, tmp_path):
    straight = train(shards, tmp_path / "a", "rtvae", 24, TINY, say=lambda _: None)
    train(shards, tmp_path / "b", "rtvae", 12, TINY, say=lambda _: None)
    resumed = train(shards, tmp_path / "b", "rtvae", 24, TINY, resume=True, say=lambda _: None)
    assert resumed[0]["step"] == 13
    assert [h["loss"] for h in resumed] == pytest.approx([h["loss"] for h in straight[12:]], rel=1e-6, abs=1e-9)
    a, b = (torch.load(p / "checkpoint.pt", weights_only=False) for p in (tmp_path / "a", tmp_path / "b"))
    assert a["step"] == b["step"] == 24 and set(a["optimizer"]) == {"state", "param_groups"}
    assert all(torch.allclose(a["model"][k], b["model"][k], atol=1e-6) for k in a["model"])


def test_nan_loss_stops_with_a_clear_message(shards, tmp_path):
    with pytest.raises(TrainingError, match="step 1: the loss is nan"):
        train(shards, tmp_path, "rtvae", 5, TINY + ["kl_weight=nan"], say=lambda _: None)


@pytest.mark.parametrize("frames", [10, 5000])
@pytest.mark.parametrize("count", [1, 8])
def test_generation_of_any_length_and_action_count(trained, frames, count):
    classes = torch.load(trained, weights_only=False)["trained_classes"]
    actions = (classes * 2)[:count]
    motion = gen.generate(trained, actions, frames, seed=3)
    assert motion["pose"].shape == (frames, 72) and motion["transl"].shape == (frames, 3)
    assert np.isfinite(motion["pose"]).all() and list(motion["actions"]) == actions
    again = gen.generate(trained, actions, frames, seed=3)
    assert np.array_equal(again["pose"], motion["pose"])  # seeded


def test_recurrent_generation_matches_one_shot_decoding(trained):
    net, state = load(trained)
    labels = torch.tensor([state["classes"].index(c) for c in state["trained_classes"][:3]])
    one = torch.cat(list(net.generate(labels, 90, chunk=1, generator=torch.Generator().manual_seed(0))))
    shot = torch.cat(list(net.generate(labels, 90, chunk=90, generator=torch.Generator().manual_seed(0))))
    assert torch.allclose(one, shot, atol=1e-4)


def test_unknown_action_lists_the_known_ones(trained):
    with pytest.raises(PrepareError, match=r"unknown action c999; this checkpoint knows c083, c097"):
        gen.generate(trained, ["c999"], 10)


def test_actor_multi_takes_at_most_m_actions(shards, tmp_path):
    train(shards, tmp_path, "actor-multi", 2, TINY, say=lambda _: None)
    classes = torch.load(tmp_path / "checkpoint.pt", weights_only=False)["trained_classes"]
    assert gen.generate(tmp_path / "checkpoint.pt", classes[:4], 60)["pose"].shape == (60, 72)
    with pytest.raises(PrepareError, match="at most 4 action"):
        gen.generate(tmp_path / "checkpoint.pt", classes[:5], 60)


def test_outputs_with_a_body_model(prox_work, prox_raw, tmp_path):
    train(prox_work / "shards", tmp_path / "run", "rtvae", 5, TINY, say=lambda _: None)
    checkpoint = tmp_path / "run" / "checkpoint.pt"
    classes = torch.load(checkpoint, weights_only=False)["trained_classes"]
    motion = gen.generate(checkpoint, classes[:2], 20)
    assert motion["pose"].shape == (20, 66)
    gen.write_npz(tmp_path / "m.npz", motion, prox_raw / "body_models")
    assert np.load(tmp_path / "m.npz")["joints"].shape == (20, 25, 3)
    gen.write_npz(tmp_path / "n.npz", motion, tmp_path / "nowhere")
    assert "joints" not in np.load(tmp_path / "n.npz")
    assert gen.write_meshes(tmp_path / "mesh", motion, prox_raw / "body_models") == 20
    import trimesh
    mesh = trimesh.load(tmp_path / "mesh" / "frame_000019.ply", process=False)
    assert len(mesh.vertices) == 10475


def test_bvh_export(trained, tmp_path):
    motion = gen.generate(trained, ["c097", "c151"], 30)
    gen.write_bvh(tmp_path / "m.bvh", motion)
    text = (tmp_path / "m.bvh").read_text().splitlines()
    assert text[0] == "HIERARCHY" and text[1] == "ROOT pelvis" and "Frames: 30" in text
    frame_lines = text[text.index("Frames: 30") + 2:]
    assert len(frame_lines) == 30 and all(len(line.split()) == 6 + 23 * 3 for line in frame_lines)


def test_train_and_generate_commands(shards, tmp_path):
    runner = CliRunner()
    result = runner.invoke(cli.main, ["train", "--shards", str(shards), "--out", str(tmp_path), "--steps", "3",
                                      *sum((["--set", s] for s in TINY), [])])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "config.json").exists() and (tmp_path / "log.csv").read_text().count("\n") == 4
    result = runner.invoke(cli.main, ["generate", "--checkpoint", str(tmp_path / "checkpoint.pt"), "--actions",
                                      "c097,c151", "--frames", "40", "--out", str(tmp_path / "g.npz")])
    assert result.exit_code == 0, result.output
    assert np.load(tmp_path / "g.npz")["pose"].shape == (40, 72)
    result = runner.invoke(cli.main, ["evaluate", "--checkpoint", str(tmp_path / "checkpoint.pt"), "--shards",
                                      str(shards)])
    assert result.exit_code == 0 and "reconstruction MSE" in result.output and "on 1 test sequences" in result.output
    result = runner.invoke(cli.main, ["train", "--shards", str(shards), "--out", str(tmp_path), "--set", "nope=1"])
    assert result.exit_code == 2 and "unknown setting 'nope'" in result.output


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present: the GPU path runs instead")
def test_cuda_without_a_device_is_a_clear_error(shards, tmp_path):
    with pytest.raises(PrepareError, match="no CUDA device is available"):
        train(shards, tmp_path, "rtvae", 1, TINY, device="cuda", say=lambda _: None)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
def test_training_and_generation_on_cuda(shards, tmp_path):
    history = train(shards, tmp_path, "rtvae", 50, TINY, device="cuda", say=lambda _: None)
    assert history[-1]["rc"] < history[0]["rc"]
    classes = torch.load(tmp_path / "checkpoint.pt", weights_only=False)["trained_classes"]
    assert gen.generate(tmp_path / "checkpoint.pt", classes[:3], 500, device="cuda")["pose"].shape == (500, 72)
