"""The trainer: linear attention, batches, every model and ablation learning, exact resume, generation."""

import json
from pathlib import Path

import gait
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from prepare import cli
from prepare.outputs import export
from prepare.core.errors import PrepareError
from prepare.core.params import trainer_config
from prepare.rtvae import generate as gen
from prepare.geometry import rotation
from prepare.rtvae import train as trainer
from prepare.rtvae.data import MotionDataset, Selection, collate
from prepare.rtvae.model import CausalLinearAttention, ModelConfig, build, even_bounds
from prepare.rtvae.train import TrainingError, dataset_for, evaluate, load, train

TINY = ["d_model=32", "heads=2", "ff=64", "layers=1", "min_frames=20", "num_frames=40", "batch_size=8", "lr=3e-3",
        "log_every=1", "checkpoint_every=1000", "schedule=constant", "warmup=0", "kl_warmup=50"]
VARIANTS = [("rtvae", []), ("rtvae", ["timing=spans"]), ("rtvae", ["latent_stats=average"]), ("rtvae", ["latent_per=frame"]),
            ("rtvae", ["latent_per=sequence"]), ("rtvae", ["look_back_ahead=false"]), ("rtvae-single", []),
            ("actor-multi", []), ("actor", [])]
SMALL = {"pose_dim": 72, "num_classes": 10, "d_model": 32, "heads": 2, "ff": 64, "layers": 1, "dropout": 0.0}


@pytest.fixture(scope="module")
def trained(shards, tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    train(shards, run, "rtvae", TINY + ["train.steps=30"], say=lambda _: None)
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
        assert out.shape == batch["x"].shape and torch.isfinite(losses["rc"] + losses["kl"])


def test_features_are_6d_rotations_of_the_poses(shards):
    from scipy.spatial.transform import Rotation
    data = MotionDataset(shards, "train", num_frames=10**6)  # the window is the whole sequence
    r, j = data.index[0]
    pose, transl = data.readers[r][j].pose, data.readers[r][j].transl
    x = data.item(0, np.random.default_rng(1))["x"]
    assert x.shape == (len(pose), 24 * 6 + 3)
    matrices = rotation.six_d_to_matrix(x[:, :144].reshape(len(x), 24, 6).double())
    expected = Rotation.from_rotvec(pose.reshape(-1, 3)).as_matrix().reshape(len(x), 24, 3, 3)
    assert np.allclose(matrices.numpy(), expected, atol=1e-5)
    assert np.allclose(x[:, 144:].numpy(), transl - transl[:1], atol=1e-5)


def test_class_balanced_weights(shards):
    """Balanced draws: every class is the action of equally many single-action windows, and is in at least
    as many multi-action windows."""
    rng, n = np.random.default_rng(0), 3000
    for mode in ("single", "multi"):
        data = MotionDataset(shards, "train", num_frames=40, mode=mode, min_frames=20)
        seen = np.zeros(len(data.classes))
        for _ in range(n):
            seen[list(set(data.draw(rng)["labels"].tolist()))] += 1
        seen = seen[data.present]
        assert len(seen) > 2 and seen.sum() >= n
        if mode == "single":
            assert np.allclose(seen, n / len(seen), rtol=0.2), seen
        else:
            assert (seen > 0.8 * n / len(seen)).all(), seen
    assert len(MotionDataset(shards, "test")) == 1  # the test split is separate


@pytest.mark.parametrize("model, extra", VARIANTS, ids=[" ".join([m, *e]) for m, e in VARIANTS])
def test_training_lowers_the_reconstruction_loss(shards, tmp_path, model, extra):
    history = train(shards, tmp_path, model, TINY + extra + ["train.steps=200"], say=lambda _: None)
    first = np.mean([h["rc"] for h in history[:5]])
    last = np.mean([h["rc"] for h in history[-10:]])
    # The loss is in standardised features: predicting the data's mean leaves each feature's variance over
    # its scale squared. In 200 steps every model explains a good part of that (about half, on this sample).
    _, std = dataset_for(shards, "train", load(tmp_path / "checkpoint.pt")[0].cfg, {}).feature_stats()
    mean_only = float((std ** 2 / std.clamp_min(0.1) ** 2).mean())
    assert last < 0.6 * mean_only and last < first, (mean_only, first, last)
    net, _ = load(tmp_path / "checkpoint.pt")
    assert evaluate(net, dataset_for(shards, "train", net.cfg, {})) < first


def test_resume_continues_exactly(shards, tmp_path):
    straight = train(shards, tmp_path / "a", "rtvae", TINY + ["train.steps=24"], say=lambda _: None)
    train(shards, tmp_path / "b", "rtvae", TINY + ["train.steps=12"], say=lambda _: None)
    resumed = train(shards, tmp_path / "b", "rtvae", TINY + ["train.steps=24"], start="resume",
                    say=lambda _: None)
    assert resumed[0]["step"] == 13
    assert [h["loss"] for h in resumed] == pytest.approx([h["loss"] for h in straight[12:]], rel=1e-6, abs=1e-9)
    a, b = (torch.load(p / "checkpoint.pt", weights_only=True) for p in (tmp_path / "a", tmp_path / "b"))
    assert a["step"] == b["step"] == 24 and set(a["optimizer"]) == {"state", "param_groups"}
    assert all(torch.allclose(a["model"][k], b["model"][k], atol=1e-6) for k in a["model"])


def test_nan_loss_stops_with_a_clear_message(shards, tmp_path, monkeypatch):
    def poisoned(items):
        batch = collate(items)
        batch["x"][0, 0, 0] = float("nan")
        return batch

    monkeypatch.setattr(trainer, "collate", poisoned)
    with pytest.raises(TrainingError, match="step 1: the loss is nan"):
        train(shards, tmp_path, "rtvae", TINY + ["train.steps=5"], say=lambda _: None)


@pytest.mark.parametrize("frames", [10, 5000])
@pytest.mark.parametrize("count", [1, 8])
def test_generation_of_any_length_and_action_count(trained, frames, count):
    classes = torch.load(trained, weights_only=True)["trained_classes"]
    actions = (classes * 2)[:count]
    motion = gen.generate(trained, actions, frames, seed=3)
    assert motion["pose"].shape == (frames, 72) and motion["transl"].shape == (frames, 3)
    assert np.isfinite(motion["pose"]).all() and list(motion["actions"]) == actions
    again = gen.generate(trained, actions, frames, seed=3)
    assert np.array_equal(again["pose"], motion["pose"])  # seeded


@pytest.fixture(scope="module")
def trained_with_spans(shards, tmp_path_factory):
    run = tmp_path_factory.mktemp("spans")
    train(shards, run, "rtvae", TINY + ["timing=spans", "train.steps=30"], say=lambda _: None)
    return run / "checkpoint.pt"


@pytest.mark.parametrize("ends", [None, [20, 45, 90]])
def test_recurrent_generation_matches_one_shot_decoding(trained, trained_with_spans, ends):
    net, state = load(trained if ends is None else trained_with_spans)
    labels = torch.tensor([state["classes"].index(c) for c in state["trained_classes"][:3]])
    one, shot = (torch.cat(list(net.generate(labels, 90, chunk=chunk, generator=torch.Generator().manual_seed(0),
                                             ends=ends))) for chunk in (1, 90))
    assert one.shape == (90, 147) and torch.allclose(one, shot, atol=1e-4)
    batched = net.sample(labels[None], torch.ones(1, 3, dtype=torch.bool), torch.tensor([90]),
                         torch.Generator().manual_seed(0), None if ends is None else torch.tensor([ends]))[0]
    assert torch.allclose(batched[0], one, atol=1e-4)  # the batched, parallel decoding is the same model


def test_batched_sampling_pads_without_changing_an_item():
    torch.manual_seed(0)
    net = build(ModelConfig(**SMALL)).eval()
    labels, mask = torch.tensor([[1, 2, 3], [4, 5, 0]]), torch.tensor([[True, True, True], [True, True, False]])
    both, bounds = net.sample(labels, mask, torch.tensor([50, 30]), torch.Generator().manual_seed(1))
    alone, _ = net.sample(labels[1:, :2], mask[1:, :2], torch.tensor([30]))
    z = net._prior_latents({"labels": labels, "label_mask": mask, "lengths": torch.tensor([50, 30])}, None,
                           torch.Generator().manual_seed(1), "cpu")
    assert both.shape == (2, 50, 147) and torch.allclose(bounds[:, -1], torch.tensor([50.0, 30.0]))
    decoded = _decode(net, labels[1, :2], z[1:, :2], frames=30)  # item 1 from its own latents, unpadded
    assert torch.allclose(both[1, :30], net.scale.real(decoded), atol=1e-4)
    assert not torch.allclose(alone[0], both[1, :30], atol=1e-3)  # other latents, other motion


def _decode(net, labels, z, ends=None, frames=60, durations_from=None):
    """Decode given latents (1, K, d) for ``labels``, one shot, in standardised features; the durations
    decided from ``durations_from`` (other latents) where given."""
    batch = net._conditions(labels[None], torch.ones(1, len(labels), dtype=torch.bool), torch.tensor([frames]),
                            None if ends is None else torch.tensor([ends]))
    membership = net._membership(torch.arange(frames), batch)
    batch = net._bounded(batch, z if durations_from is None else durations_from)
    memory, allowed = net._memory_from(z, batch, 0, frames)
    return net.decode(memory, allowed, batch, 0, membership)[0][0]


@pytest.mark.parametrize("extra", [{}, {"latent_per": "sequence"}])
def test_the_decoder_knows_the_order_of_the_actions(extra):
    torch.manual_seed(0)
    net = build(ModelConfig(**SMALL, **extra)).eval()
    labels, z = torch.tensor([1, 2, 3]), torch.randn(1, 1 if extra else 3, 32)
    forward, backward = _decode(net, labels, z), _decode(net, labels.flip(0), z.flip(1))
    assert (forward - backward).abs().mean() > 1e-2  # used to be equal to 1e-6


def test_only_a_model_trained_with_spans_is_told_the_frames_of_each_action(shards):
    torch.manual_seed(0)
    labels, z = torch.tensor([1, 2, 3]), torch.randn(1, 3, 32)
    timed = build(ModelConfig(**SMALL, timing="spans")).eval()
    unknown, even, late = (_decode(timed, labels, z, ends) for ends in (None, [20, 40, 60], [5, 10, 60]))
    assert (unknown - even).abs().mean() > 1e-2 and (even - late).abs().mean() > 1e-2
    one = torch.cat(list(timed.generate(labels, 60, chunk=7, generator=torch.Generator().manual_seed(0), ends=[5, 10, 60])))
    two = torch.cat(list(timed.generate(labels, 60, chunk=7, generator=torch.Generator().manual_seed(0))))
    assert (one - two).abs().mean() > 1e-2
    with pytest.raises(ValueError, match="strictly increasing"):
        next(timed.generate(labels, 60, ends=[30, 20, 60]))
    with pytest.raises(ValueError, match="the last 60"):
        next(timed.generate(labels, 60, ends=[10, 20, 50]))
    # The paper's decoder (timing "none") never sees the spans: the real membership of a training batch
    # does not change its output, and asking it for given spans is refused.
    data = MotionDataset(shards, "train", num_frames=80, min_frames=60)
    batch = collate([data.draw(np.random.default_rng(0)) for _ in range(4)])
    for cfg in (ModelConfig(**{**SMALL, "num_classes": 157}),
                ModelConfig(**{**SMALL, "num_classes": 157, "look_back_ahead": False})):
        net = build(cfg).eval()
        memory, allowed, told, _ = net.memory(batch, sample=False)
        moved = {**told, "membership": told["membership"].roll(7, dims=1)}  # other spans, same latents
        out, moved_out = (net.decode(memory, allowed, b, 0, b["membership"], mask=b["mask"])[0] for b in (told, moved))
        assert torch.equal(out, moved_out)
    paper = build(ModelConfig(**SMALL)).eval()
    assert not paper.takes_spans and timed.takes_spans
    with pytest.raises(ValueError, match="trained without action spans"):
        next(paper.generate(labels, 60, ends=[20, 40, 60]))


def test_each_ablation_changes_one_thing(shards):
    """Every ablation is RTVAE-Multi's network with one switch: loaded with RTVAE-Multi's weights it differs
    only where the switch says."""
    data = MotionDataset(shards, "train", num_frames=80, min_frames=60)
    batch = collate([data.draw(np.random.default_rng(0)) for _ in range(6)])
    membership, label_mask = batch["membership"], batch["label_mask"]
    torch.manual_seed(0)
    base = build(ModelConfig(**{**SMALL, "num_classes": 157})).eval()

    def make(**switch):
        net = build(ModelConfig(**{**SMALL, "num_classes": 157, **switch})).eval()
        missing, unexpected = net.load_state_dict(base.state_dict(), strict=False)
        head = ["duration.weight", "duration.bias"]  # the even split needs no head
        assert not missing and unexpected == (head if switch.get("durations") == "even" else [])
        return net

    with torch.no_grad():
        ours = float(base.latents(batch).kl())
    for stats in ("last", "average"):  # the latent of an action: mu at its last frame, or averaged over its frames
        net = make(latent_stats=stats)
        mu, _ = net.encode(batch)
        got = net.latents(batch).mu
        for n in range(len(mu)):
            for k in range(int(label_mask[n].sum())):
                frames = membership[n, :, k].nonzero()[:, 0]
                want = mu[n, frames[-1]] if stats == "last" else mu[n, frames].mean(0)
                assert torch.allclose(got[n, k], want, atol=1e-5)
    net = make(latent_per="frame")  # each frame draws its own sample of each action's latent, seeing them all
    assert torch.equal(net(batch, sample=False)[0], base(batch, sample=False)[0])  # at the means: RTVAE-Multi
    torch.manual_seed(1)
    with torch.no_grad():
        memory, allowed, _, losses = net.memory(batch)
    assert memory.shape[:3] == (*membership.shape[:2], membership.shape[2]) and torch.equal(
        allowed, base.memory(batch)[1])
    assert (memory[:, 0] - memory[:, 1]).abs().amax() > 0.1  # frames 0 and 1: different draws
    assert float(losses["kl"]) == pytest.approx(ours, rel=1e-5)  # the KL of a draw is the action latent's
    with torch.no_grad():  # a prior that is not N(0, I), so that dropping it would show
        base.prior.table.weight.normal_()
    net = make(latent_per="sequence")  # one latent, plus each of the k actions' embeddings
    memory, allowed, _, _ = net.memory(batch, sample=False)
    z = memory - net.actions(batch["labels"])
    assert memory.shape[1] == batch["labels"].shape[1] and torch.allclose(z, z[:, :1].expand_as(z), atol=1e-5)
    with torch.no_grad():  # the prior stays the class prior: of the one latent, the mean of its actions' priors
        one, each = net.latents(batch), base.latents(batch)
    weights = label_mask.float() / label_mask.sum(1, keepdim=True)
    assert torch.allclose(one.prior_mu[:, 0], (weights[..., None] * each.prior_mu).sum(1), atol=1e-5)
    assert one.prior_mu.abs().amax() > 0.1
    for look in (True, False):  # look-back-ahead: a frame sees every latent, else only its own action's
        net = make(look_back_ahead=look)
        memory, allowed, told, _ = net.memory(batch, sample=False)
        assert torch.equal(memory, base.memory(batch, sample=False)[0])
        inside = batch["mask"]
        own = net.owners(told, torch.arange(membership.shape[1]))  # of the split the untimed decoder decided
        want = label_mask[:, None].expand_as(allowed) if look else own
        assert torch.equal(allowed[inside], want[inside])
        labels, z = torch.tensor([1, 2]), torch.randn(1, 2, 32)
        changed = z.clone()
        changed[:, 1] += 3  # the second action's latent: frames of the first see it only with look-back-ahead
        first = slice(0, 30)
        differs = (_decode(net, labels, z) - _decode(net, labels, changed, durations_from=z))[first].abs().max()
        assert (differs > 1e-3) == look


def test_the_prior_is_learned_per_class_and_generation_draws_from_it():
    torch.manual_seed(0)
    net = build(ModelConfig(**SMALL)).eval()
    with torch.no_grad():
        net.prior.table.weight[3, :32] = 5.0  # class 3: mean 5 in every unit, log-variance 0
    batch = {"labels": torch.tensor([[3, 1]] * 400), "label_mask": torch.ones(400, 2, dtype=torch.bool),
             "lengths": torch.full((400,), 60)}
    z = net._prior_latents(batch, None, torch.Generator().manual_seed(0), "cpu")
    assert z[:, 0].mean().item() == pytest.approx(5.0, abs=0.05) and z[:, 1].mean().item() == pytest.approx(0, abs=0.05)
    assert z[:, 0].std().item() == pytest.approx(1.0, abs=0.05)
    standard = build(ModelConfig(**SMALL, prior="standard"))
    assert standard.prior.table is None
    from prepare.rtvae.model import gaussian_kl
    mu, logvar = torch.randn(5, 8), torch.randn(5, 8)
    pm, plv = torch.randn(5, 8), torch.randn(5, 8)
    p = torch.distributions.Normal(mu, (0.5 * logvar).exp())
    q = torch.distributions.Normal(pm, (0.5 * plv).exp())
    assert torch.allclose(gaussian_kl(mu, logvar, pm, plv), torch.distributions.kl_divergence(p, q).sum(-1), atol=1e-5)


@pytest.mark.slow  # trains the toy model (about a minute)
def test_the_decoder_finds_each_actions_frames_itself(tmp_path):
    """With spans withheld, RTVAE-Multi trained briefly on a toy set of three classes generates each asked
    action, in the asked order, in most of 20 draws from its prior (classes told apart by their pose)."""
    from prepare.rtvae.generate import to_pose
    import toy

    folder = toy.write(tmp_path / "toy")
    train(folder, tmp_path / "run", "rtvae", ["d_model=32", "heads=2", "ff=64", "layers=1", "min_frames=60",
          "num_frames=120", "batch_size=16", "lr=3e-3", "warmup=50", "kl_warmup=100", "validate_every=0", "dropout=0",
          "checkpoint_every=1000", "log_every=100", "train.steps=500"], say=lambda _: None)
    net, _ = load(tmp_path / "run" / "checkpoint.pt")
    for order in [(2, 0, 1), (1, 2, 0)]:
        found = []
        for seed in range(20):
            x = torch.cat(list(net.generate(torch.tensor(order), 100, generator=torch.Generator().manual_seed(seed))))
            found.append(toy.found(to_pose(x, 72)[0]))
        assert sum(f == list(order) for f in found) >= 14, (order, found)


@pytest.mark.slow  # trains the toy model (about a minute)
def test_the_decoder_decides_each_actions_duration(tmp_path):
    """On a toy set whose classes each have their own duration (15-25, 35-45 and 60-80 frames), RTVAE-Multi's
    latents decide the durations: from the prior, a short class gets a short share and a long class a long one,
    whichever comes first; from the posterior, the boundaries land nearer the annotated ones than an even split."""
    import toy

    folder = toy.write(tmp_path / "toy", durations=toy.UNEVEN)
    train(folder, tmp_path / "run", "rtvae", ["d_model=32", "heads=2", "ff=64", "layers=1", "min_frames=60",
          "num_frames=160", "batch_size=16", "lr=3e-3", "warmup=50", "kl_warmup=100", "validate_every=0", "dropout=0",
          "checkpoint_every=1000", "log_every=100", "balanced=false", "train.steps=400"], say=lambda _: None)
    net, state = load(tmp_path / "run" / "checkpoint.pt")
    for order in [(0, 2), (2, 0)]:
        shares = []
        for seed in range(10):
            plan = net.plan(torch.tensor(order), 100, generator=torch.Generator().manual_seed(seed))
            shares.append(float(plan["batch"]["bounds"][0, 0]) / 100)
        first = np.mean(shares)  # the first action's share: (15-25) against (60-80) frames, about 0.25
        assert (first < 0.4) if order[0] == 0 else (first > 0.6), (order, shares)
    data = MotionDataset(folder, "test", num_frames=160, min_frames=160)
    batch = collate([data[i] for i in range(len(data))])
    decided = net.reconstruct(batch)[1]
    multi = batch["label_mask"].sum(1) > 1
    inner = batch["label_mask"].clone()
    inner[torch.arange(len(inner)), batch["label_mask"].sum(1) - 1] = False  # the inner boundaries
    even = even_bounds(batch["lengths"], batch["label_mask"])
    error = (decided - batch["ends"]).abs()[inner & multi[:, None]].mean()
    assert error < 0.5 * (even - batch["ends"]).abs()[inner & multi[:, None]].mean(), error


def test_parse_actions():
    assert gen.parse_actions("c097:60,c151:90,c083", 200) == (["c097", "c151", "c083"], [60, 150, 200], 200)
    assert gen.parse_actions("c097, c151", 200) == (["c097", "c151"], None, 200)
    assert gen.parse_actions("c097:60,c151:140", 200) == (["c097", "c151"], [60, 200], 200)
    assert gen.parse_actions("c097:60,c151:90", None) == (["c097", "c151"], [60, 150], 150)  # --frames from the counts
    for bad, frames, why in [("c097:60,c151,c083", 200, "only the last"), ("c097:0", 200, "whole number"),
                             ("c097:x", 200, "whole number"), ("c097:150,c151:60", 200, "sum to 210, not --frames 200"),
                             ("c097:60,c151:90", 200, "sum to 150, not --frames 200"),
                             ("c097:200,c151", 200, "no frame for the last"), ("c097,,c151", 200, "expected CODE"),
                             ("", 200, "expected CODE"), ("c097,c151", None, "give --frames"),
                             ("c097:60,c151", None, "give --frames")]:
        with pytest.raises(PrepareError, match=why) as error:
            gen.parse_actions(bad, frames)
        assert error.value.path is None and "\n" not in str(error.value)


def test_generation_with_spans(trained, trained_with_spans):
    classes = torch.load(trained_with_spans, weights_only=True)["trained_classes"]
    codes, ends, _ = gen.parse_actions(f"{classes[0]}:10,{classes[1]}", 40)
    motion = gen.generate(trained_with_spans, codes, 40, seed=1, ends=ends)
    assert motion["pose"].shape == (40, 72) and motion["timing"] == "given"
    assert not np.array_equal(motion["pose"], gen.generate(trained_with_spans, codes, 40, seed=1)["pose"])
    with pytest.raises(PrepareError, match="strictly increasing"):
        gen.generate(trained_with_spans, codes, 40, ends=[10, 30])
    with pytest.raises(PrepareError, match=r"trained without action spans \(model.timing = none\)") as error:
        gen.generate(trained, codes, 40, ends=ends)
    assert "\n" not in str(error.value)


def test_class_subset_and_variable_windows(shards, tmp_path):
    data = MotionDataset(shards, "train", num_frames=60, min_frames=20, keep=Selection(top_classes=3))
    assert len(data.present) == 3 and set(data.present) <= set(MotionDataset(shards, "train").present)
    rng = np.random.default_rng(0)
    lengths = [len(data.draw(rng)["x"]) for _ in range(200)]
    assert min(lengths) < 40 and max(lengths) == 60 and all(set(l) <= set(data.present) for l in data.labels)
    train(shards, tmp_path, "rtvae", TINY + ["classes=c097,c151", "train.steps=2"], say=lambda _: None)
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["trained_classes"] == ["c097", "c151"]
    with pytest.raises(PrepareError, match="unknown code c999"):
        MotionDataset(shards, "train", keep=Selection(classes=("c999",)))


def test_a_validation_split_is_held_out_of_train_by_video(shards, tmp_path):
    everything = MotionDataset(shards, "train")
    train_part, held = (MotionDataset(shards, split, keep=Selection(holdout=0.4)) for split in ("train", "val"))
    videos = {split: {data.readers[r].videos[i] for r, i in data.index} for split, data in
              (("all", everything), ("train", train_part), ("val", held))}
    assert videos["train"] | videos["val"] == videos["all"] and not videos["train"] & videos["val"]
    assert 0.15 < len(videos["val"]) / len(videos["all"]) < 0.65  # about 0.4 of the videos, by a stable hash
    assert videos["val"] == {data.readers[r].videos[i] for data in [MotionDataset(shards, "val", keep=Selection(
        holdout=0.4))] for r, i in data.index}  # the same videos every time
    with pytest.raises(PrepareError, match="holdout share above 0"):
        MotionDataset(shards, "val")
    # a run with a holdout validates on the held-out videos, not on test
    said = []
    train(shards, tmp_path, "rtvae", TINY + ["holdout=0.4", "validate_every=2", "train.steps=2"], say=said.append)
    assert any(f"validation: {len(held)} val sequences" in line for line in said), said


def test_unknown_action_lists_the_known_ones(trained):
    with pytest.raises(PrepareError, match=r"unknown action c999; this checkpoint knows c083, c097"):
        gen.generate(trained, ["c999"], 10)


def test_actor_multi_takes_at_most_m_actions(shards, tmp_path):
    assert ModelConfig().max_actions == 8  # the paper: at most 8 actions per sequence
    train(shards, tmp_path, "actor-multi", TINY + ["max_actions=4", "train.steps=2"], say=lambda _: None)
    classes = torch.load(tmp_path / "checkpoint.pt", weights_only=True)["trained_classes"]
    assert gen.generate(tmp_path / "checkpoint.pt", classes[:4], 60)["pose"].shape == (60, 72)
    with pytest.raises(PrepareError, match="at most 4 action"):
        gen.generate(tmp_path / "checkpoint.pt", classes[:5], 60)


def test_outputs_with_a_body_model(prox_work, prox_raw, tmp_path):
    train(prox_work / "shards", tmp_path / "run", "rtvae", TINY + ["train.steps=5"], say=lambda _: None)
    checkpoint = tmp_path / "run" / "checkpoint.pt"
    classes = torch.load(checkpoint, weights_only=True)["trained_classes"]
    motion = gen.generate(checkpoint, classes[:2], 20)
    assert motion["pose"].shape == (20, 66)
    export.write_npz(tmp_path / "m.npz", motion, prox_raw / "body_models")
    assert np.load(tmp_path / "m.npz")["joints"].shape == (20, 25, 3)
    export.write_npz(tmp_path / "n.npz", motion, tmp_path / "nowhere")
    assert "joints" not in np.load(tmp_path / "n.npz")
    assert export.write_meshes(tmp_path / "mesh", motion, prox_raw / "body_models") == 20
    import trimesh
    mesh = trimesh.load(tmp_path / "mesh" / "frame_000019.ply", process=False)
    assert len(mesh.vertices) == 10475


def _pelvis_travel(checkpoint, action: str, seed: int, folder) -> float:
    """Metres the pelvis moves over the ground in 200 generated frames of one action, read back from the BVH."""
    from test_export import bvh_positions
    export.write_bvh(folder / "m.bvh", gen.generate(checkpoint, [action], 200, seed=seed))
    names, positions = bvh_positions(folder / "m.bvh")
    pelvis = positions[:, names.index("pelvis")] / 100  # centimetres
    return float(np.linalg.norm(pelvis[-1, [0, 2]] - pelvis[0, [0, 2]]))


def test_generated_walking_walks(eval_shards, tmp_path):
    """Trained on the evaluation sample, whose walking moves through the room and whose cameras follow it (the
    shards place the body from them), "walk" travels: its pelvis moves more than half a metre in 200 frames
    of the BVH (the training windows have at most 120: the model makes steps, not positions), and laughing
    stays about where it is."""
    train(eval_shards, tmp_path, "rtvae", ["d_model=64", "ff=128", "dropout=0", "min_frames=60", "num_frames=120",
                                           "lr=2e-3", "balanced=false", "train.steps=800"], say=lambda _: None)
    walk = [_pelvis_travel(tmp_path / "checkpoint.pt", "c097", seed, tmp_path) for seed in range(3)]
    laugh = [_pelvis_travel(tmp_path / "checkpoint.pt", "c149", seed, tmp_path) for seed in range(3)]
    assert np.median(walk) > 0.5 and np.median(walk) > 3 * np.median(laugh), (walk, laugh)


def test_make_trains_walk_walks_and_its_sit_sits(shards, tmp_path):
    """`make train`'s model (stages/train-short.toml: 450 steps on the sample's shards) and the motion it then
    generates for c097, c151, c083 in 300 frames: the walk walks, on the floor (gait.walks), and the sit goes
    25 cm or more down (gait.sits)."""
    short = Path(__file__).resolve().parent.parent / "stages" / "train-short.toml"  # as the Makefile names it
    train(shards, tmp_path, "rtvae", trainer_config(short), say=lambda _: None)
    motion = gen.generate(tmp_path / "checkpoint.pt", ["c097", "c151", "c083"], 300)
    (walk, sit, _) = [gait.figures(motion["pose"], motion["transl"], a, b)
                      for a, b in zip([0, *motion["ends"][:-1]], motion["ends"])]
    assert gait.walks(walk) and gait.sits(sit, steady=False), f"walk {walk}; sit {sit}"


def test_bvh_export(trained, tmp_path):
    motion = gen.generate(trained, ["c097", "c151"], 30)
    export.write_bvh(tmp_path / "m.bvh", motion)
    text = (tmp_path / "m.bvh").read_text().splitlines()
    assert text[0] == "HIERARCHY" and text[1] == "ROOT pelvis" and "Frames: 30" in text
    frame_lines = text[text.index("Frames: 30") + 2:]
    assert len(frame_lines) == 30 and all(len(line.split()) == 6 + 23 * 3 for line in frame_lines)


def test_train_generate_and_evaluate_commands(shards, tmp_path):
    def invoke(*args):
        return CliRunner().invoke(cli.main, [str(a) for a in args], catch_exceptions=False)

    result = invoke("train", "--shards", shards, "--out", tmp_path, "--steps", "3", *sum((["--set", s] for s in TINY), []))
    assert result.exit_code == 0, result.output
    assert (tmp_path / "config.json").exists() and (tmp_path / "log.csv").read_text().count("\n") == 4
    assert "note: 3 steps on 10 sequences train a smoke test of the trainer" in result.output  # the sample's 10
    checkpoint = tmp_path / "checkpoint.pt"
    result = invoke("generate", "--checkpoint", checkpoint, "--actions", "c097,c151", "--frames", "40", "--out",
                    tmp_path / "g.npz")
    assert result.exit_code == 0, result.output
    assert np.load(tmp_path / "g.npz")["pose"].shape == (40, 72)
    ends = np.load(tmp_path / "g.npz")["action_end"]
    assert f"c097 frames 0–{ends[0] - 1}, c151 frames {ends[0]}–39 (decided timing)" in result.output  # inclusive
    assert "smoke test" in result.output.splitlines()[-1]
    result = invoke("generate", "--checkpoint", checkpoint, "--actions", "c097:25,c151:15", "--out", tmp_path / "s.npz")
    assert result.exit_code == 1 and "give no frame counts" in result.output and not (tmp_path / "s.npz").exists()
    result = invoke("generate", "--checkpoint", checkpoint, "--actions", "c097,c151", "--out", tmp_path / "x.npz")
    assert result.exit_code == 1 and "give --frames" in result.output and not (tmp_path / "x.npz").exists()
    result = invoke("generate", "--checkpoint", checkpoint, "--actions", "c097", "--frames", "9", "--out",
                    tmp_path / "nowhere" / "g.npz")
    assert result.exit_code == 1 and "the output folder does not exist" in result.output
    result = invoke("evaluate", "--checkpoint", checkpoint, "--shards", shards)
    assert result.exit_code == 0 and "reconstruction MSE" in result.output and "on 1 test sequences" in result.output
    result = invoke("train-recognizer", "--shards", shards, "--out", tmp_path / "rec", "--steps", "3")
    assert result.exit_code == 0 and (tmp_path / "rec" / "recognizer.pt").exists(), result.output
    result = invoke("evaluate", "--checkpoint", checkpoint, "--shards", shards, "--recognizer",
                    tmp_path / "rec" / "recognizer.pt", "--frames", "40", "--repetitions", "2", "--json", tmp_path / "e.json")
    assert result.exit_code == 0 and "accuracy_tr_gen" in result.output and "fid_tr_gen" in result.output, result.output
    assert json.loads((tmp_path / "e.json").read_text())["repetitions"] == 2
    result = invoke("train", "--shards", shards, "--out", tmp_path, "--set", "nope=1")
    assert result.exit_code == 2 and "nope" in result.output and "unknown setting" in result.output


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present: the GPU path runs instead")
def test_cuda_without_a_device_is_a_clear_error(shards, tmp_path):
    with pytest.raises(PrepareError, match="no CUDA device is available"):
        train(shards, tmp_path, "rtvae", TINY + ["train.steps=1"], device="cuda", say=lambda _: None)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
def test_training_and_generation_on_cuda(shards, tmp_path):
    history = train(shards, tmp_path, "rtvae", TINY + ["train.steps=50"], device="cuda", say=lambda _: None)
    assert history[-1]["rc"] < history[0]["rc"]
    classes = torch.load(tmp_path / "checkpoint.pt", weights_only=True)["trained_classes"]
    assert gen.generate(tmp_path / "checkpoint.pt", classes[:3], 500, device="cuda")["pose"].shape == (500, 72)


class _RunsACommand:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os
        return (os.system, (f"touch {self.marker}",))


def test_a_crafted_checkpoint_is_refused_and_its_payload_does_not_run(trained, tmp_path):
    marker = tmp_path / "ran"
    state = torch.load(trained, weights_only=True)
    state["model_config"] = _RunsACommand(marker)
    torch.save(state, tmp_path / "checkpoint.pt")
    for attempt in (lambda: gen.generate(tmp_path / "checkpoint.pt", ["c097"], 10),
                    lambda: train(shards_of(trained), tmp_path, "rtvae", TINY + ["train.steps=2"], start="resume",
                                  say=lambda _: None)):
        with pytest.raises(PrepareError, match=r"checkpoint.pt: not a readable checkpoint \(UnpicklingError: ") as error:
            attempt()
        assert "\n" not in str(error.value) and not marker.exists()
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(PrepareError, match="not a readable checkpoint"):
        gen.generate(tmp_path / "checkpoint.pt", ["c097"], 10)


def shards_of(checkpoint):
    return json.loads((checkpoint.parent / "config.json").read_text())["shards"]


def test_a_checkpoint_whose_config_does_not_fit_its_weights_is_refused_before_any_allocation(trained, tmp_path):
    state = torch.load(trained, weights_only=True)
    state["model_config"] = {**state["model_config"], "d_model": 65536, "layers": 64, "ff": 65536}
    torch.save(state, tmp_path / "checkpoint.pt")
    with pytest.raises(PrepareError, match="not a checkpoint this version can load .*shapes its config makes"):
        load(tmp_path / "checkpoint.pt")
