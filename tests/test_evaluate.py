"""The evaluation protocol on stub generators (the real models are tested in test_rtvae.py)."""

import dataclasses
import itertools

import numpy as np
import pytest
import torch

from prepare.rtvae import evaluate as ev
from prepare.rtvae import recognition as rec
from prepare.rtvae.data import MotionDataset
from prepare.rtvae.model import even_bounds

torch.set_num_threads(1)
FRAMES = 60
QUIET = dict(device="cpu", say=lambda _: None)
STANDARD = {"accuracy_tr_gt", "accuracy_tr_gen", "accuracy_test_gt", "accuracy_test_gen", "fid_tr_gen",
            "diversity_tr_gt", "diversity_tr_gen", "multimodality_tr_gt", "multimodality_tr_gen",
            "semantic_tr_gen", "semantic_test_gen", "semantic_tr_gt", "semantic_test_gt", "semantic_tr_chance",
            "semantic_test_chance"}
UNTIMED = {f"{name}_{split}_{kind}" for name in ("frames", "order") for split in ("tr", "test")
           for kind in ("gt", "gen")} | {f"{name}_{split}_{kind}" for name in ("boundary", "durations")
                                         for split in ("tr", "test") for kind in ("gt", "even", "gen", "model")}


@pytest.fixture(scope="module")
def recognizer(shards):
    torch.manual_seed(0)  # untrained: the protocol, not the recogniser, is under test here
    model = rec.Recognizer(rec.RecognizerConfig(pose_dim=72, num_classes=157))
    model.scale.fit(*MotionDataset(shards, "train", FRAMES, "single").feature_stats())
    return model.eval()


@pytest.fixture(scope="module")
def trained(shards, tmp_path_factory):
    """A recogniser that tells the sample's actions apart (most of them)."""
    out = tmp_path_factory.mktemp("recognizer")
    rec.train_recognizer(shards, out, rec.Schedule(steps=200, seed=0), say=lambda _: None)
    return rec.load_recognizer(out / rec.RECOGNIZER)[0]


class Stub:
    """The generator interface: sample(labels, label_mask, lengths, generator, ends), reconstruct(batch, spans)
    and takes_spans; ``make(labels, frames, ends, generator)`` gives one sequence (frames, F)."""

    def __init__(self, make, takes_spans: bool = False):
        self.make, self.takes_spans = make, takes_spans
        self.calls, self.reconstructed = [], []

    def sample(self, labels, label_mask, lengths, generator=None, ends=None):
        if ends is not None and not self.takes_spans:
            raise ValueError("this generator was trained without spans")
        assert labels.shape == label_mask.shape == (len(lengths), label_mask.sum(1).max())
        out = torch.full((len(labels), int(lengths.max()), 24 * 6 + 3), float("nan"))  # padding must not count
        for n, frames in enumerate(lengths.tolist()):
            k = int(label_mask[n].sum())
            asked, spans = labels[n, :k].tolist(), None if ends is None else ends[n, :k].tolist()
            self.calls.append((asked, frames, spans))
            out[n, :frames] = self.make(asked, frames, spans, generator)
        return out, even_bounds(lengths, label_mask) if ends is None else ends

    def reconstruct(self, batch, spans=False):
        self.reconstructed.append((len(batch["x"]), spans))
        return batch["x"].clone(), batch["ends"].float()  # the real motion, on its annotated partition


def windows(shards, segment: int = ev.EvalOptions.min_segment) -> list[dict]:
    """The windows an evaluation asks the generator for, in its order (train, then test): those whose actions
    can each have ``segment`` frames (``EvalOptions.min_segment``). Two of them may share labels and length."""
    return [w for split in ("train", "test") for w in ev.conditioning_windows(shards, split, FRAMES,
                                                                              which=ev.Which(segment=segment))[0]]


def in_turn(shards, segment: int, emit):
    """A Stub's ``make``: ``emit(window, frames)`` of each evaluated window in turn, every repetition, each
    checked to be the one asked for."""
    order = itertools.cycle(windows(shards, segment))

    def make(labels, frames, ends, generator):
        w = next(order)
        assert (w["labels"], len(w["x"])) == (labels, frames)
        return emit(w, frames)

    return make


def real_data_stub(shards, segment: int = ev.EvalOptions.min_segment, takes_spans: bool = False) -> Stub:
    return Stub(in_turn(shards, segment, lambda w, frames: w["x"]), takes_spans)


def first_action_stub(shards) -> Stub:
    """The real motion of the first asked action only, looped over the whole sequence."""
    def first(w, frames):
        motion = w["x"][:w["ends"][0]]
        return motion.repeat(-(-frames // len(motion)), 1)[:frames]

    return Stub(in_turn(shards, ev.EvalOptions.min_segment, first))


def test_partition_and_cut():
    assert ev.partition([(20, 95), (95, 167), (166, 242)], 300) == [95, 166, 300]
    assert ev.partition([(0, 35), (0, 6)], 35) == [17, 35]  # nested actions: the midpoint
    assert ev.partition([(0, 5), (0, 5), (0, 5)], 3) == [1, 2, 3]  # every action keeps a frame
    with pytest.raises(ValueError):
        ev.partition([(0, 1)] * 4, 3)
    x = torch.arange(10.0)[:, None].repeat(1, 9)  # one joint: 6 rotation values, 3 translation
    segments = ev.cut(x, [4, 10], max_frames=4)
    assert [k for k, _ in segments] == [0, 1]
    assert segments[1][1][:, 0].tolist() == [5, 6, 7, 8]  # centre-cropped
    assert segments[1][1][:, 6].tolist() == [0, 1, 2, 3]  # translation from the segment's first frame
    assert [k for k, _ in ev.cut(x, [1, 10], min_frames=2)] == [1]


def test_frame_logits_are_a_class_activation_map():
    torch.manual_seed(0)
    model = rec.Recognizer(rec.RecognizerConfig(pose_dim=72, num_classes=7)).eval()
    x, mask = torch.randn(2, 37, 147), torch.ones(2, 37, dtype=torch.bool)
    mask[1, 21:] = False
    frames = model.frame_logits(x, mask)
    assert frames.shape == (2, 37, 7)
    assert torch.equal(frames[:, 0], frames[:, 3]) and not torch.equal(frames[:, 3], frames[:, 4])  # stride 4
    logits, _ = model(x, mask)
    steps = [10, 6]  # ceil(37 / 4), ceil(21 / 4)
    for n, count in enumerate(steps):  # averaged over the strided steps: the window's logits
        assert torch.allclose(frames[n, ::4][:count].mean(0), logits[n], atol=1e-5)
    alone = rec.frame_log_probs(model, [x[1, :21]])[0]
    batched = rec.frame_log_probs(model, [x[0], x[1, :21]])[1]
    assert alone.shape == (21, 7) and np.allclose(alone, batched, atol=1e-5)  # padding does not matter
    assert np.allclose(np.exp(alone).sum(1), 1.0)


@pytest.mark.parametrize("timing", ["untimed", "timed"])
def test_a_stub_emitting_real_data_scores_as_the_real_data(shards, recognizer, timing, monkeypatch):
    aligned = []
    align = ev.metrics.align
    monkeypatch.setattr(ev.metrics, "align", lambda *args: aligned.append(args[1]) or align(*args))
    stub = real_data_stub(shards, segment=20, takes_spans=True)
    # min_segment above T / K of some 30-frame windows; no floors (they align the same motion with other labels)
    options = ev.EvalOptions(repetitions=2, timing=timing, min_segment=20, floors=False)
    result = ev.evaluate_model(stub, recognizer, shards, options, **QUIET)
    m = result["metrics"]
    assert result["timing"] == timing and result["latents"] == "prior" and result["min_segment"] == 20
    roomy = {s: len(ev.conditioning_windows(shards, s, FRAMES, which=ev.Which(segment=20))[0]) for s in ("train", "test")}
    assert roomy["train"] < len(ev.conditioning_windows(shards, "train", FRAMES)[0])  # some windows left out
    n = roomy["train"] + roomy["test"]
    assert result["sequences"] == roomy and len(stub.calls) == 2 * n
    assert len(aligned) == (n + 2 * n if timing == "untimed" else 0)  # the real windows once, the generated ones
    used = windows(shards, 20)
    assert [ends for _, _, ends in stub.calls] == [None if timing == "untimed" else w["ends"] for w in used * 2]
    # boundaries and durations are scored where a split has windows of two actions or more
    alone = {tag for split, tag in (("train", "tr"), ("test", "test"))
             if all(len(w["labels"]) < 2 for w in ev.conditioning_windows(shards, split, FRAMES, which=ev.Which(segment=20))[0])}
    untimed = {name for name in UNTIMED if name.split("_")[0] in ("frames", "order") or name.split("_")[1] not in alone}
    assert set(m) == STANDARD | (untimed if timing == "untimed" else set())
    assert all(set(v) == {"mean", "interval"} for v in m.values())
    for name in m:
        if name.endswith("_gen") and name.replace("_gen", "_gt") in m:
            assert m[name]["mean"] == m[name.replace("_gen", "_gt")]["mean"], name
    assert abs(m["fid_tr_gen"]["mean"]) < 1e-3
    # each copy is matched against the other references, as the real window is (leave-one-out): not 100 %
    assert m["semantic_tr_gen"]["mean"] == m["semantic_tr_gt"]["mean"] < 1.0
    actions = sum(len(w["labels"]) for w in used)
    if timing == "untimed":  # every asked action is scored
        assert result["segments"]["train"] + result["segments"]["test"] == actions
    else:  # segments under min_segment frames are skipped
        assert result["segments"]["train"] + result["segments"]["test"] < actions
    assert timing in ev.format_results(result)


def test_a_generator_that_leaves_actions_out_cannot_hide_them_untimed(shards, trained):
    options = ev.EvalOptions(repetitions=1, recognizer_frames=FRAMES, semantic=False)
    honest = ev.evaluate_model(real_data_stub(shards), trained, shards, options, **QUIET)["metrics"]
    lazy = ev.evaluate_model(first_action_stub(shards), trained, shards, options, **QUIET)["metrics"]
    for name in ("accuracy_tr_gen", "frames_tr_gen", "order_tr_gen"):
        assert lazy[name]["mean"] < honest[name]["mean"], name
    assert honest["accuracy_tr_gen"]["mean"] >= 0.6 and lazy["accuracy_tr_gt"] == honest["accuracy_tr_gt"]
    # The floors: the same scoring with wrong labels gives the real motion much less than its own labels.
    for kind in ("gt", "gen"):
        asked = honest[f"accuracy_tr_{kind}_multi"]["mean"]
        assert max(honest[f"accuracy_tr_{kind}_reversed"]["mean"], honest[f"accuracy_tr_{kind}_swapped"]["mean"]) \
            < asked - 0.15, kind
    # A copy of the real windows is aligned as the real ones are; the stub's own split is even.
    assert honest["boundary_tr_gen"] == honest["boundary_tr_gt"] and honest["durations_tr_model"] == honest["durations_tr_even"]


def test_timed_evaluation_needs_a_model_trained_with_spans(shards, recognizer):
    stub = real_data_stub(shards)
    with pytest.raises(ev.Untimed, match="trained without action spans"):
        ev.evaluate_model(stub, recognizer, shards, ev.EvalOptions(repetitions=1, timing="timed"), **QUIET)
    with pytest.raises(ev.Untimed):
        ev.evaluate_model(stub, recognizer, shards, ev.EvalOptions(timing="timed", latents="posterior"), **QUIET)
    assert not stub.calls and not stub.reconstructed


@pytest.mark.parametrize("timing", ["untimed", "timed"])
def test_posterior_latents_decode_the_real_windows_once(shards, recognizer, timing):
    stub = Stub(None, takes_spans=True)
    options = ev.EvalOptions(repetitions=5, latents="posterior", timing=timing, batch_size=4)
    result = ev.evaluate_model(stub, recognizer, shards, options, **QUIET)
    m = result["metrics"]
    assert result["repetitions"] == 1 and result["latents"] == "posterior" and not stub.calls
    assert stub.reconstructed == [(4, timing == "timed"), (4, timing == "timed"), (2, timing == "timed"),
                                  (1, timing == "timed")]  # train in batches of 4, then test
    assert m["accuracy_tr_gen"] == m["accuracy_tr_gt"]
    # a copy of each window is not matched to itself: it scores what real motion scores leave-one-out
    assert m["semantic_tr_gen"]["mean"] == m["semantic_tr_gt"]["mean"] < 1.0
    assert m["semantic_tr_chance"]["interval"] is None  # computed once, from the label lists alone


def test_generation_is_batched_seeded_and_repeatable(shards, recognizer):
    def constant(labels, frames, ends, generator):
        x = torch.zeros(frames, 24 * 6 + 3)
        for k, (a, b) in enumerate(zip([0, *ends], ends)):
            x[a:b, :144] = labels[k] / 157 + torch.randn(1, generator=generator)
        return x

    def untimed(labels, frames, ends, generator):
        return constant(labels, frames, [frames * (k + 1) // len(labels) for k in range(len(labels))], generator)

    options = ev.EvalOptions(repetitions=3, labels_from=("train",), match="set", batch_size=4)
    first = ev.evaluate_model(Stub(untimed), recognizer, shards, options, **QUIET)
    m = first["metrics"]
    assert first["labels_from"] == ["train"] and "accuracy_test_gen" not in m
    assert m["fid_tr_gen"]["mean"] > 1e-2 and m["fid_tr_gen"]["interval"] > 0
    assert m["semantic_tr_gen"]["mean"] < 1.0
    again = ev.evaluate_model(Stub(untimed), recognizer, shards, options, **QUIET)
    assert again["metrics"] == m and again["values"] == first["values"]  # repeatable
    timed = dataclasses.replace(options, timing="timed")
    assert ev.evaluate_model(Stub(constant, True), recognizer, shards, timed, **QUIET)["metrics"] == \
        ev.evaluate_model(Stub(constant, True), recognizer, shards, timed, **QUIET)["metrics"]

    draws = []
    stub = Stub(lambda labels, frames, ends, generator: torch.zeros(frames, 147))
    stub.sample = lambda labels, label_mask, lengths, generator=None, ends=None: (
        draws.append(torch.rand(1, generator=generator).item()) or torch.zeros(len(labels), int(lengths.max()), 147),
        even_bounds(lengths, label_mask))
    ev.evaluate_model(stub, recognizer, shards, dataclasses.replace(options, repetitions=2, semantic=False), **QUIET)
    assert len(draws) == 2 * 3 and len(set(draws)) == 6  # 10 windows in batches of 4; a seed per batch and repetition


def test_options_are_checked_before_any_work(shards):
    assert ev.EvalOptions().min_segment == 15 and ev.EvalOptions().timing == "untimed"
    assert ev.EvalOptions(labels_from=["train"], trained=["c001"]).labels_from == ("train",)
    for bad in [{"timing": "sometimes"}, {"latents": "mean"}, {"min_segment": 0}, {"batch_size": 0},
                {"labels_from": ("test",)}, {"match": "bag"}, {"mode": "both"}, {"frames": 0}, {"seed": -1}]:
        with pytest.raises(ValueError) as info:
            ev.EvalOptions(**bad)
        assert "\n" not in str(info.value)
    with pytest.raises(ValueError, match="timing"):  # before the missing checkpoint is looked for
        ev.evaluate("missing.pt", "missing.pt", shards, frames=40, timing="sometimes")
    with pytest.raises(ValueError, match="frames"):
        ev.evaluate("missing.pt", "missing.pt", shards, 0, "cpu")


def test_conditioning_follows_the_windows(shards):
    found, dataset = ev.conditioning_windows(shards, "train", FRAMES)
    for i, w in enumerate(found):
        item = dataset[i]
        assert w["labels"] == item["labels"].tolist() and w["ends"][-1] == len(item["x"]) <= FRAMES
        assert np.all(np.diff([0] + w["ends"]) > 0) and torch.equal(w["membership"], item["membership"])
    single, _ = ev.conditioning_windows(shards, "train", FRAMES, mode="single")
    assert all(len(w["labels"]) == 1 for w in single)
    roomy, _ = ev.conditioning_windows(shards, "train", FRAMES, which=ev.Which(segment=20))  # K actions need 20 K frames
    kept = [(w["labels"], len(w["x"])) for w in found if len(w["labels"]) * 20 <= len(w["x"])]
    assert 0 < len(kept) < len(found) and kept == [(w["labels"], len(w["x"])) for w in roomy]
