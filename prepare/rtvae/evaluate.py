"""The evaluation protocol of RTVAE-Multi (section 4), after Action2Motion and ACTOR.

A trained recogniser (``recognition.py``) scores real and generated motion; ``metrics.py`` holds the
definitions. The protocol, and the choices the paper leaves open (``EvalOptions`` holds the options):

* Conditioning windows. Each sequence of a split gives one fixed window of at most ``frames`` frames
  (``MotionDataset(shards, split, frames, mode, max_actions)[i]``: multi-action windows for RTVAE-Multi
  and ACTOR-Multi, at most ``max_actions`` actions for ACTOR-Multi, one action for ACTOR). The generator
  is asked for the window's ordered action list and as many frames as the window has, ``batch_size``
  windows at a time (``net.sample(labels, label_mask, lengths, generator, ends)``). Which splits give the
  label lists is ``labels_from`` (default train and test: accuracy_tr_gen, accuracy_test_gen). Only
  windows whose K actions can each have ``min_segment`` of its T frames (K min_segment <= T) are used:
  the recogniser is trained on windows of at least that many frames, so a shorter segment could not be
  told apart by it, real or generated (at 80 frames and a min_segment of 15: at most 5 actions).
* Timing: what the generator is told besides the labels and the length.
  ``untimed`` (the default, the paper's setting: "we let the decoder reason about the number of frames"):
  nothing more, ``ends=None``.
  ``timed``: the action spans, ``ends``, a partition of the frames into the K actions (cumulative,
  ``ends[-1] == frames``). Real actions may overlap or leave gaps, so the partition is derived from the
  window's actions (in their order): the boundary between action k and k+1 is the midpoint of action k's
  end and action k+1's start, kept strictly increasing so that every action has at least one frame; the
  first action starts at frame 0 and the last one ends at the window's end. Only a generator trained to
  follow spans (``net.takes_spans``) is scored timed; asking it of another raises ``Untimed``, so that a
  caller can mark the model rather than score it in a setting it never learnt.
* Latents. ``prior`` (the default): the generator samples. ``posterior``: the decoded posterior mean of
  each real window instead (``net.reconstruct``, told the spans only when timed), the reference that
  generation from the prior is compared against; deterministic, so one repetition.
* Scoring per action segment. A multi-action sequence is cut into one segment per action, and each
  segment is classified on its own (argmax over all classes) against the label of its action and gives
  a feature vector. Untimed, a sequence, generated or real, is segmented by the monotone alignment of its
  frames to its asked actions (``metrics.align``) on the recogniser's per-frame log-probabilities
  (``Recognizer.frame_logits``): contiguous segments in the asked order, covering every frame, each of at
  least L = min_segment frames (the windows leave room for it). Every asked action gets a segment and is scored, so a
  generator that leaves an action out cannot hide it: the action's segment is scored as whatever fills
  it. The real windows are aligned the same way, not cut at their annotations, so accuracy_<split>_gt is
  measured as the generated figure beside it is. Timed, both sides are cut at the window's partition and
  segments shorter than ``min_segment`` frames (15) are skipped, on both sides alike. Cutting both sides
  the same way makes the real and generated segment sets comparable (FID). Segments longer than the
  recogniser's training window are centre-cropped to it; a segment's root translation is re-based to its
  first frame, as in the recogniser's training windows.
* Metrics, each over ``repetitions`` (20) generations with different seeds, reported as the mean and the
  half-width of its Student-t 95 % interval (ddof 1; ``metrics.summarise``): accuracy_<split>_gt (the recogniser on the real segments; deterministic),
  accuracy_<split>_gen, FID_tr_gen (generated train-conditioned segments against the real train
  segments), diversity and multimodality of tr_gt and tr_gen (pairs drawn with the same generator on
  both sides in a repetition, 200 pairs and 20 per class), and semantic_<split>_gen: the whole generated
  sequences against the real windows of ``reference_split`` (train, the paper's "GT training set") with
  their label lists, matched ``ordered`` or as a ``set`` (by dynamic time warping, ``metrics.py``). The
  reference windows are the split's first ``references`` windows of any number of actions, also when the
  generated ones are chosen to have exactly k: a k-action sequence must find its own labels among all of
  them. Untimed also, for generated (gen) and real (gt) sequences: frames_<split>_* (``metrics.frame_share``:
  per asked action, the frames of its aligned segment that the recogniser's per-frame argmax gives its
  class, over an even share T / K; the mean over the actions, then over the sequences: 0 when none of an
  action is seen, about 1 for an even, recognised share) and order_<split>_* (the share of sequences
  whose asked actions are all found in order, ``metrics.in_order`` with runs under L // 2 frames dropped;
  a sequence of one distinct action meets it trivially).
* Randomness: repetition r draws the latent noise of the b-th batch of windows of split s from a torch
  generator seeded by SeedSequence([seed, r, s, b]) (batches of a fixed ``batch_size``) and the metric
  pairs from numpy's default_rng([seed, r]), so an evaluation is repeatable.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from ..core.errors import PrepareError
from ..core.executor import progress
from . import metrics
from .data import VALIDATION, MotionDataset, Selection, collate, partition, rebased, spans
from ..outputs.export import even_ends
from .model import frame_ends
from .recognition import Recognizer, features_and_predictions, frame_log_probs, load_recognizer

SPLIT_NAMES = {"train": "tr", "test": "test", VALIDATION: VALIDATION}
TIMINGS = ("untimed", "timed")
LATENTS = ("prior", "posterior")
MODES = ("multi", "single")


def cut(x: torch.Tensor, ends: Sequence[int], max_frames: int | None = None,
        min_frames: int = 1) -> list[tuple[int, torch.Tensor]]:
    """(action index, segment) for each action's frames of x (T, F): centre-cropped to ``max_frames``,
    translation re-based to the segment's first frame; segments under ``min_frames`` are left out."""
    segments, start = [], 0
    for k, end in enumerate(ends):
        a, b = start, end
        start = end
        if b - a < min_frames:
            continue
        if max_frames is not None and b - a > max_frames:
            a += (b - a - max_frames) // 2
            b = a + max_frames
        segments.append((k, rebased(x[a:b])))
    return segments


class NoWindows(PrepareError):
    """No window of a split fits what an evaluation asks for (a length, an action count, the classes)."""


@dataclass(frozen=True)
class Which:
    """Which windows of a split are taken. ``actions``: only windows with exactly that many actions;
    ``classes``: only windows whose actions are all of these codes (a generator trained on a class subset);
    ``limit``: the first so many; ``segment``: only windows whose K actions can each have that many of the T
    frames (K segment <= T)."""

    actions: int | None = None
    classes: Sequence[str] | None = None
    limit: int | None = None
    segment: int = 1


def conditioning_windows(shards: str | Path, split: str, frames: int, mode: str = "multi",
                         max_actions: int | None = None, which: Which = Which(),
                         holdout: float = 0.0) -> tuple[list[dict], MotionDataset]:
    """The fixed windows of a split (``which`` of them): {x (T, F), labels [K], membership (T, K), ends [K],
    index (the dataset's item)} and the dataset; ``holdout``: the share of train held out as the validation
    split (``data.MotionDataset``)."""
    actions, classes, limit, segment = which.actions, which.classes, which.limit, which.segment
    dataset = MotionDataset(shards, split, frames, mode, max_actions, keep=Selection(holdout=holdout))
    allowed = None if classes is None else {dataset.classes.index(c) for c in classes if c in dataset.classes}
    windows = []
    for i in range(len(dataset)):
        if limit is not None and len(windows) >= limit:
            break
        item = dataset[i]
        labels = item["labels"].tolist()
        if (actions is not None and len(labels) != actions) or (allowed is not None and not set(labels) <= allowed) \
                or len(labels) * segment > len(item["x"]):  # every action needs its frames
            continue
        windows.append({"x": item["x"], "labels": labels, "membership": item["membership"], "index": i,
                        "ends": partition(spans(item["membership"]), len(item["x"]))})
    if not windows:
        raise NoWindows(shards, f"no {split} window of {frames} frames"
                           + (f" with exactly {actions} actions" if actions is not None else "")
                           + (" of the generator's classes" if classes is not None else ""))
    return windows, dataset


class Untimed(PrepareError):
    """A timed evaluation asked of a generator trained without action spans."""


@dataclass(frozen=True)
class EvalOptions:
    """What an evaluation scores and how (see the module docstring).

    ``classes``: the generator's class list (it must be the shards'); ``trained``: the classes it was
    trained on (windows of other classes are left out); ``actions``: only windows with exactly this many
    actions; ``limit``: at most this many windows per split; ``references``: how many real windows semantic
    consistency matches against [default: all]; ``standard`` / ``semantic``: compute the recogniser's
    metrics / semantic consistency; ``recognizer_frames``: the recogniser's training window; ``floors``: the
    accuracy with wrong labels beside the accuracy (untimed, multi-action windows); ``holdout``: the share of
    train held out as the validation split (the generator's own, from its checkpoint, unless given).
    """

    frames: int = 60
    repetitions: int = 20
    seed: int = 0
    labels_from: tuple[str, ...] = ("train", "test")
    reference_split: str = "train"
    match: str = "ordered"
    timing: str = "untimed"
    latents: str = "prior"
    min_segment: int = 15
    recognizer_frames: int | None = None
    classes: tuple[str, ...] | None = None
    trained: tuple[str, ...] | None = None
    actions: int | None = None
    limit: int | None = None
    references: int | None = None
    semantic: bool = True
    standard: bool = True
    max_actions: int | None = None
    mode: str | None = None
    batch_size: int = 64
    floors: bool = True
    holdout: float = 0.0

    def __post_init__(self):
        for name in ("labels_from", "classes", "trained"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, (value,) if isinstance(value, str) else tuple(value))
        for name in ("frames", "repetitions", "min_segment", "batch_size", "recognizer_frames", "actions", "limit",
                     "references", "max_actions"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"{name}={value!r}: must be an integer of at least 1")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed={self.seed!r}: must be an integer of at least 0")
        for name, allowed in (("timing", TIMINGS), ("latents", LATENTS), ("mode", (None, *MODES))):
            value = getattr(self, name)
            if value not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(a for a in allowed if a)}, got {value!r}")
        metrics.labels_match([], [], self.match)
        if "train" not in self.labels_from and self.labels_from != (VALIDATION,):
            raise ValueError(f"labels_from must include train (FID, diversity and multimodality use it), or be "
                             f"{VALIDATION} alone")


def _seed(*values: int) -> int:
    return int(np.random.SeedSequence(list(values)).generate_state(1, np.uint64)[0] % (2 ** 63))


@torch.no_grad()
def _generate(net, windows: list[dict], options: EvalOptions, repetition: int, split: int,
              device: str) -> tuple[list[torch.Tensor], list[list[int]]]:
    """A sequence (T, F) for each window, sampled from the prior or its decoded posterior mean, and the
    cumulative end frames (K,) the decoder followed (given, decided by the model, or an even split)."""
    sequences, decided = [], []
    for b, first in enumerate(range(0, len(windows), options.batch_size)):
        chunk = windows[first:first + options.batch_size]
        batch = {name: value.to(device) for name, value in collate(
            [{"x": w["x"], "labels": torch.tensor(w["labels"]), "membership": w["membership"]} for w in chunk]).items()}
        timed = options.timing == "timed"
        if options.latents == "posterior":
            x, bounds = net.reconstruct(batch, spans=timed)
        else:
            generator = torch.Generator(device=device).manual_seed(_seed(options.seed, repetition, split, b))
            x, bounds = net.sample(batch["labels"], batch["label_mask"], batch["lengths"], generator=generator,
                                   ends=batch["ends"] if timed else None)
        if tuple(x.shape[:2]) != tuple(batch["x"].shape[:2]) or x.shape[2] != chunk[0]["x"].shape[1]:
            raise PrepareError(None, f"the generator gave a batch of shape {tuple(x.shape)}, "
                                     f"{tuple(batch['x'].shape)} was asked for")
        sequences.extend(x[n, :len(w["x"])].float().cpu() for n, w in enumerate(chunk))
        decided.extend(frame_ends(bounds[n, :len(w["labels"])].float().cpu()) for n, w in enumerate(chunk))
    return sequences, decided


def _score(recognizer: Recognizer, sequences: list[torch.Tensor], windows: list[dict], options: EvalOptions,
           device: str, scores: list | None = None) -> dict:
    """The action segments of sequences conditioned on these windows, classified: their features, labels and
    accuracy; untimed, also the aligned ends, the frame share and the in-order share of the sequences, from
    the recogniser's per-frame log-probabilities ``scores`` (computed when not given)."""
    scored = {}
    if options.timing == "timed":
        ends, shortest = [w["ends"] for w in windows], options.min_segment
    else:
        scores = scores if scores is not None else frame_log_probs(recognizer, sequences, options.batch_size, device)
        least = [metrics.least_frames(len(x), len(w["labels"]), options.min_segment)
                 for x, w in zip(sequences, windows)]
        ends = [metrics.align(s, w["labels"], n) for s, w, n in zip(scores, windows, least)]
        scored["frames"] = float(np.mean([metrics.frame_share(s.argmax(1), w["labels"], e)
                                          for s, w, e in zip(scores, windows, ends)]))
        scored["order"] = float(np.mean([metrics.in_order(s, w["labels"], n // 2)
                                         for s, w, n in zip(scores, windows, least)]))
        scored.update(ends=ends, scores=scores)
        shortest = 1  # the alignment gave every action its least frames: none is left out
    segments, labels = [], []
    for x, window, cuts in zip(sequences, windows, ends):
        for k, segment in cut(x, cuts, options.recognizer_frames, shortest):
            segments.append(segment)
            labels.append(window["labels"][k])
    feats, predicted = features_and_predictions(recognizer, segments, options.batch_size, device)
    labels = np.array(labels, dtype=np.int64)
    scored.update(features=feats, labels=labels, accuracy=metrics.accuracy(predicted, labels) if len(labels) else None)
    return scored


def swapped(windows: list[dict]) -> list[list[int]]:
    """Each window's label list replaced by that of the next window with as many actions (in order, the
    last taking the first's): labels that belong to another window of the same K."""
    out, groups = [list(w["labels"]) for w in windows], {}
    for n, w in enumerate(windows):
        groups.setdefault(len(w["labels"]), []).append(n)
    for members in groups.values():
        for n, other in zip(members, members[1:] + members[:1]):
            out[n] = list(windows[other]["labels"])
    return out


def floors(recognizer: Recognizer, sequences: list[torch.Tensor], windows: list[dict], options: EvalOptions,
           device: str, scores: list) -> dict:
    """Untimed accuracy on the windows of at least 2 actions: as asked (``multi``), and what the same
    scoring gives with wrong labels, the lists ``reversed`` and ``swapped`` among windows of the same K
    (windows alone with their K are left out of that one): a floor for the alignment, which finds each
    asked action's best segment, and so gives some accuracy to any motion."""
    multi = [n for n, w in enumerate(windows) if len(w["labels"]) >= 2]
    other = swapped([windows[n] for n in multi])
    count = Counter(len(windows[n]["labels"]) for n in multi)
    kept = [p for p, n in enumerate(multi) if count[len(windows[n]["labels"])] > 1]
    asks = {"multi": (multi, [windows[n]["labels"] for n in multi]),
            "reversed": (multi, [windows[n]["labels"][::-1] for n in multi]),
            "swapped": ([multi[p] for p in kept], [other[p] for p in kept])}
    out = {}
    for name, (which, labels) in asks.items():
        if which:
            scored = _score(recognizer, [sequences[n] for n in which], [{**windows[n], "labels": list(l)}
                            for n, l in zip(which, labels)], options, device, [scores[n] for n in which])
            out[name] = scored["accuracy"]
    return out


def evaluate_model(net, recognizer: Recognizer, shards: str | Path, options: EvalOptions | None = None,
                   device: str = "cpu", say: Callable[[str], None] = print) -> dict:
    """The metrics of a generator ``net`` on a shard set, scored by ``recognizer``; see the module docstring.

    ``net`` has ``sample(labels, label_mask, lengths, generator, ends)`` (prior latents),
    ``reconstruct(batch, spans)`` (posterior latents) and ``takes_spans`` (whether it may be scored timed).
    """
    options = options or EvalOptions()
    cfg = getattr(net, "cfg", None)
    model = getattr(cfg, "model", "rtvae")
    if options.timing == "timed" and not getattr(net, "takes_spans", False):
        raise Untimed(None, f"{getattr(cfg, 'model', type(net).__name__)} was trained without action spans: "
                            "it cannot be scored timed")
    mode = options.mode or ("single" if getattr(cfg, "single", model == "actor") else "multi")
    max_actions = options.max_actions
    if max_actions is None and model == "actor-multi":
        max_actions = cfg.max_actions
    repetitions = 1 if options.latents == "posterior" else options.repetitions
    frames, seed, match = options.frames, options.seed, options.match

    windows, datasets = {}, {}
    for split in dict.fromkeys([*options.labels_from, options.reference_split]):
        try:
            windows[split], datasets[split] = conditioning_windows(
                shards, split, frames, mode, max_actions,
                Which(options.actions, options.trained, options.limit, options.min_segment), options.holdout)
        except NoWindows:
            if split == "train" or split == options.reference_split:
                raise
            say(f"no {split} window fits: its metrics are left out")
    shard_classes = datasets["train"].classes
    if options.classes is not None and list(options.classes) != list(shard_classes):
        raise PrepareError(shards, "these shards have other classes than the generator was trained on")
    if recognizer.cfg.num_classes != len(shard_classes) or datasets["train"].pose_dim != recognizer.cfg.pose_dim:
        raise PrepareError(shards, "these shards have other classes or poses than the recogniser was trained on")
    splits = [s for s in options.labels_from if s in windows]

    untimed, multi = options.timing == "untimed", mode == "multi"
    real, real_floors = {}, {}
    for split in splits:
        real[split] = _score(recognizer, [w["x"] for w in windows[split]], windows[split], options, device)
        if not len(real[split]["labels"]):
            raise NoWindows(shards, f"no {split} action segment of at least {options.min_segment} frames")
        if untimed and multi and options.floors:
            real_floors[split] = floors(recognizer, [w["x"] for w in windows[split]], windows[split], options,
                                        device, real[split]["scores"])
    # The real sequences a generated one is matched against: windows of every action count (a generated
    # k-action sequence must find its labels among all of them), the first ``references`` of the split.
    if options.semantic:
        found, _ = conditioning_windows(shards, options.reference_split, frames, mode, max_actions,
                                        Which(classes=options.trained, limit=options.references), options.holdout)
        reference = [w["x"].numpy() for w in found]
        reference_labels = [w["labels"] for w in found]
        position = {w["index"]: n for n, w in enumerate(found)}
        # A window scored against the split it comes from leaves itself out of the references.
        exclude = {split: [position.get(w["index"], -1) if split == options.reference_split else -1
                           for w in windows[split]] for split in splits}

    runs: dict[str, list[float]] = {}

    def record(name: str, value: float | None):
        if value is not None:
            runs.setdefault(name, []).append(value)

    for split in splits:  # what real motion and chance give, once
        tag, annotated = SPLIT_NAMES.get(split, split), [w["ends"] for w in windows[split]]
        if options.semantic:
            labels = [w["labels"] for w in windows[split]]
            record(f"semantic_{tag}_gt", metrics.semantic_consistency(
                [w["x"].numpy() for w in windows[split]], labels, reference, reference_labels, match, exclude[split]))
            record(f"semantic_{tag}_chance", metrics.semantic_chance(labels, reference_labels, match, exclude[split]))
        if options.standard and untimed and multi:
            even = [even_ends(len(w["labels"]), len(w["x"])) for w in windows[split]]
            for kind, ends in (("gt", real[split]["ends"]), ("even", even)):
                record(f"boundary_{tag}_{kind}", metrics.boundary_error(ends, annotated))
                record(f"durations_{tag}_{kind}", metrics.duration_distance(ends, annotated))
            for name, value in real_floors.get(split, {}).items():
                record(f"accuracy_{tag}_gt_{name}", value)
    examples = {}

    for r in progress(range(repetitions), repetitions, "evaluate", unit="generation"):
        for s, split in enumerate(splits):
            tag = SPLIT_NAMES.get(split, split)
            sequences, decided = _generate(net, windows[split], options, r, s, device)
            if options.semantic:
                record(f"semantic_{tag}_gen", metrics.semantic_consistency(
                    [x.numpy() for x in sequences], [w["labels"] for w in windows[split]], reference,
                    reference_labels, match, exclude[split]))
            if not options.standard:
                continue
            gen = _score(recognizer, sequences, windows[split], options, device)
            for kind, scored in (("gt", real[split]), ("gen", gen)):
                for name in ("accuracy", "frames", "order"):
                    record(f"{name}_{tag}_{kind}", scored.get(name))
            if untimed and multi:
                annotated = [w["ends"] for w in windows[split]]
                for kind, ends in (("gen", gen["ends"]), ("model", decided)):
                    record(f"boundary_{tag}_{kind}", metrics.boundary_error(ends, annotated))
                    record(f"durations_{tag}_{kind}", metrics.duration_distance(ends, annotated))
                if options.floors:
                    for name, value in floors(recognizer, sequences, windows[split], options, device,
                                              gen["scores"]).items():
                        record(f"accuracy_{tag}_gen_{name}", value)
                if r == 0:
                    examples[tag] = {"annotated": annotated, "aligned": gen["ends"], "model": decided,
                                     "real_aligned": real[split]["ends"]}
            if split == "train":
                gt = real["train"]
                enough = len(gen["features"]) > 1 and len(gt["features"]) > 1
                record("fid_tr_gen", metrics.fid(gen["features"], gt["features"]) if enough else None)
                for kind, scored in (("gt", gt), ("gen", gen)):
                    record(f"diversity_tr_{kind}",
                           metrics.diversity(scored["features"], np.random.default_rng([seed, r])))
                    record(f"multimodality_tr_{kind}", metrics.multimodality(
                        scored["features"], scored["labels"], np.random.default_rng([seed, r, 1])))
        say(f"repetition {r + 1}/{repetitions}")
    summary = {}
    for name, values in runs.items():
        mean, interval = metrics.summarise(values)
        summary[name] = {"mean": mean, "interval": None if np.isnan(interval) else interval}  # once: no interval
    return {"frames": frames, "repetitions": repetitions, "seed": seed, "mode": mode, "max_actions": max_actions,
            "match": match, "timing": options.timing, "latents": options.latents, "min_segment": options.min_segment,
            "labels_from": splits, "reference_split": options.reference_split,
            "sequences": {s: len(windows[s]) for s in splits},
            "actions": {s: float(np.mean([len(w["labels"]) for w in windows[s]])) for s in splits},
            "segments": {s: len(real[s]["labels"]) for s in splits}, "metrics": summary, "values": runs,
            "ends": examples}


def evaluate(checkpoint: str | Path, recognizer: str | Path, shards: str | Path, frames: int | None = None,
             device: str = "cpu", say: Callable[[str], None] = print, options: EvalOptions | None = None,
             **fields) -> dict:
    """``evaluate_model`` for a generator checkpoint (``train.load``) and a recogniser file, with ``options``
    (default ``EvalOptions()``) and any of its fields, ``frames`` among them, given by name.

    The recogniser's window and the generator's trained classes fill ``recognizer_frames`` and ``trained``
    where they are not given.
    """
    from .train import load

    if frames is not None:
        fields["frames"] = frames
    options = dataclasses.replace(options or EvalOptions(), **fields)  # bad values fail before any loading
    net, state = load(checkpoint, device)
    model, meta = load_recognizer(recognizer, device)
    if list(meta["classes"]) != list(state["classes"]):
        raise PrepareError(recognizer, "the recogniser and the generator were trained on other class lists")
    filled = {"classes": state["classes"]}
    if options.recognizer_frames is None and "recognizer_frames" not in fields:
        filled["recognizer_frames"] = meta.get("num_frames")
    if options.trained is None and "trained" not in fields:
        filled["trained"] = state.get("trained_classes")
    if "holdout" not in fields:
        filled["holdout"] = state.get("train_config", {}).get("holdout", 0.0)
    try:
        result = evaluate_model(net, model, shards, dataclasses.replace(options, **filled), device, say)
    except Untimed as exc:
        raise Untimed(checkpoint, exc.problem) from None
    return {"checkpoint": str(checkpoint), "recognizer": str(recognizer), "step": state.get("step"), **result}


def format_results(result: dict) -> str:
    """One line per metric: name, mean ± interval."""
    lines = [f"{result['frames']} frames, {result.get('timing', 'timed')}, {result.get('latents', 'prior')} latents, "
             f"{result['repetitions']} repetitions, sequences "
             + ", ".join(f"{s} {n} ({result['segments'][s]} segments)" for s, n in result["sequences"].items())]
    for name, value in result["metrics"].items():
        spread = "" if value["interval"] is None else f" ± {value['interval']:.4f}"
        lines.append(f"{name:<28} {value['mean']:10.4f}{spread}")
    return "\n".join(lines)
