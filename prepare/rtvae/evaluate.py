"""The evaluation protocol of RTVAE-Multi (section 4), after Action2Motion and ACTOR.

A trained recogniser (``recognition.py``) scores real and generated motion; ``metrics.py`` holds the
definitions. The protocol, and the choices the paper leaves open:

* Conditioning windows. Each sequence of a split gives one fixed window of at most ``frames`` frames
  (``MotionDataset(shards, split, frames, mode, max_actions)[i]``: multi-action windows for RTVAE-Multi
  and ACTOR-Multi, at most ``max_actions`` actions for ACTOR-Multi, one action for ACTOR). The generator
  is asked for the window's ordered action list and as many frames as the window has. Which splits give
  the label lists is ``labels_from`` (default train and test: accuracy_tr_gen, accuracy_test_gen).
* Action spans. Generation takes ``ends`` (a partition of the frames into the K actions, cumulative,
  ``ends[-1] == frames``). Real actions may overlap or leave gaps, so the partition is derived from the
  window's actions (in their order): the boundary between action k and k+1 is the midpoint of action
  k's end and action k+1's start, kept strictly increasing so that every action has at least one frame;
  the first action starts at frame 0 and the last one ends at the window's end.
* Scoring per action segment. A multi-action sequence is scored per action: both the real window and
  the generated sequence are cut at the same partition, and each segment is classified (and gives a
  feature vector) against the label of its action. Cutting both sides the same way makes the real and
  generated segment sets comparable (FID). Segments shorter than ``min_segment`` frames are skipped;
  segments longer than the recogniser's training window are centre-cropped to it; a segment's root
  translation is re-based to its first frame, as in the recogniser's training windows.
* Metrics, each over ``repetitions`` (20) generations with different seeds, reported as mean and
  1.96 σ / √repetitions: accuracy_<split>_gt (the recogniser on the real segments; deterministic),
  accuracy_<split>_gen, FID_tr_gen (generated train-conditioned segments against the real train
  segments), diversity and multimodality of tr_gt and tr_gen (pairs drawn with the same generator on
  both sides in a repetition, 200 pairs and 20 per class), and semantic_<split>_gen: the whole generated
  sequences against the real windows of ``reference_split`` (train, the paper's "GT training set") with
  their label lists, matched ``ordered`` or as a ``set``. The reference windows are the split's first
  ``references`` windows of any number of actions, also when the generated ones are chosen to have
  exactly k: a k-action sequence must find its own labels among all of them.
* Randomness: repetition r draws the latent noise of window i of split s from a torch generator seeded
  by SeedSequence([seed, r, s, i]) and the metric pairs from numpy's default_rng([seed, r]), so an
  evaluation is repeatable.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from ..errors import PrepareError
from . import metrics
from .data import MotionDataset
from .recognition import Recognizer, features_and_predictions, load_recognizer

SPLIT_NAMES = {"train": "tr", "test": "test"}


def spans(membership: torch.Tensor) -> list[tuple[int, int]]:
    """(start, end) of each action (column) of a (T, K) membership."""
    out = []
    for k in range(membership.shape[1]):
        frames = torch.nonzero(membership[:, k]).flatten()
        out.append((int(frames[0]), int(frames[-1]) + 1) if len(frames) else (0, 0))
    return out


def partition(action_spans: Sequence[tuple[int, int]], frames: int) -> list[int]:
    """Cumulative ends (K,) of a partition of ``frames`` frames that follows the ordered actions' spans."""
    k = len(action_spans)
    if not 0 < k <= frames:
        raise ValueError(f"cannot give {k} actions a frame each in {frames} frames")
    ends = []
    for i in range(k - 1):
        boundary = (action_spans[i][1] + action_spans[i + 1][0]) // 2
        low = ends[-1] + 1 if ends else 1
        ends.append(min(max(boundary, low), frames - (k - 1 - i)))
    return ends + [frames]


def cut(x: torch.Tensor, ends: Sequence[int], joints: int, max_frames: int | None = None,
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
        segment = x[a:b].clone()
        segment[:, joints * 6:] -= segment[:1, joints * 6:].clone()
        segments.append((k, segment))
    return segments


class NoWindows(PrepareError):
    """No window of a split fits what an evaluation asks for (a length, an action count, the classes)."""


def conditioning_windows(shards: str | Path, split: str, frames: int, mode: str = "multi",
                         max_actions: int | None = None, *, actions: int | None = None,
                         classes: Sequence[str] | None = None,
                         limit: int | None = None) -> tuple[list[dict], MotionDataset]:
    """The fixed windows of a split: {x (T, F), labels [K], ends [K]} and the dataset.

    ``actions``: only windows with exactly that many actions; ``classes``: only windows whose actions
    are all of these codes (a generator trained on a class subset); ``limit``: the first so many.
    """
    dataset = MotionDataset(shards, split, frames, mode, max_actions)
    allowed = None if classes is None else {dataset.classes.index(c) for c in classes if c in dataset.classes}
    windows = []
    for i in range(len(dataset)):
        if limit is not None and len(windows) >= limit:
            break
        item = dataset[i]
        labels = item["labels"].tolist()
        if (actions is not None and len(labels) != actions) or (allowed is not None and not set(labels) <= allowed) \
                or len(labels) > len(item["x"]):  # every action needs a frame of its own
            continue
        windows.append({"x": item["x"], "labels": labels, "ends": partition(spans(item["membership"]), len(item["x"]))})
    if not windows:
        raise NoWindows(shards, f"no {split} window of {frames} frames"
                           + (f" with exactly {actions} actions" if actions is not None else "")
                           + (" of the generator's classes" if classes is not None else ""))
    return windows, dataset


def generate_sequence(net, labels: Sequence[int], ends: Sequence[int], frames: int,
                      generator: torch.Generator | None = None, chunk: int = 64, device="cpu") -> torch.Tensor:
    """(frames, F) features of the ordered actions ``labels`` with the given action ends."""
    blocks = list(net.generate(torch.tensor(list(labels), dtype=torch.long, device=device), frames, chunk=chunk,
                               generator=generator, ends=list(ends)))
    x = torch.cat(blocks).float().cpu()
    if len(x) != frames:
        raise PrepareError(None, f"the generator gave {len(x)} frames, {frames} were asked for")
    return x


def _segments(sequences: list[torch.Tensor], windows: list[dict], joints: int, max_frames: int, min_frames: int):
    segs, labels = [], []
    for x, window in zip(sequences, windows):
        for k, segment in cut(x, window["ends"], joints, max_frames, min_frames):
            segs.append(segment)
            labels.append(window["labels"][k])
    return segs, np.array(labels, dtype=np.int64)


def _seed(*values: int) -> int:
    return int(np.random.SeedSequence(list(values)).generate_state(1, np.uint64)[0] % (2 ** 63))


def evaluate_model(net, recognizer: Recognizer, shards: str | Path, frames: int = 60, *, repetitions: int = 20,
                   seed: int = 0, labels_from: Sequence[str] = ("train", "test"), reference_split: str = "train",
                   match: str = "ordered", mode: str | None = None, max_actions: int | None = None,
                   min_segment: int = 1, recognizer_frames: int | None = None, chunk: int = 64,
                   classes: Sequence[str] | None = None, trained: Sequence[str] | None = None,
                   actions: int | None = None, limit: int | None = None, references: int | None = None,
                   semantic: bool = True,
                   standard: bool = True, device: str = "cpu", say: Callable[[str], None] = print) -> dict:
    """The metrics of a generator ``net`` (anything with the ``generate(labels, frames, chunk, generator,
    ends)`` method) on a shard set, scored by ``recognizer``; see the module docstring.

    ``trained``: the classes the generator was trained on (windows of other classes are left out);
    ``actions``: only windows with exactly this many actions; ``limit``: at most this many windows per
    split; ``references``: how many real windows semantic consistency matches against [default: all];
    ``standard`` / ``semantic``: compute the recogniser's metrics / semantic consistency.
    """
    metrics.labels_match([], [], match)
    if "train" not in labels_from:
        raise ValueError("labels_from must include train (FID, diversity and multimodality use it)")
    cfg = getattr(net, "cfg", None)
    model = getattr(cfg, "model", "rtvae")
    mode = mode or ("single" if getattr(cfg, "single", model == "actor") else "multi")
    if max_actions is None and model == "actor-multi":
        max_actions = cfg.max_actions
    joints = recognizer.cfg.joints
    max_frames = recognizer_frames

    windows, datasets = {}, {}
    for split in dict.fromkeys([*labels_from, reference_split]):
        try:
            windows[split], datasets[split] = conditioning_windows(shards, split, frames, mode, max_actions,
                                                                   actions=actions, classes=trained, limit=limit)
        except NoWindows:
            if split == "train" or split == reference_split:
                raise
            say(f"no {split} window fits: its metrics are left out")
    shard_classes = datasets["train"].classes
    if classes is not None and list(classes) != list(shard_classes):
        raise PrepareError(shards, "these shards have other classes than the generator was trained on")
    if recognizer.cfg.num_classes != len(shard_classes) or datasets["train"].pose_dim != recognizer.cfg.pose_dim:
        raise PrepareError(shards, "these shards have other classes or poses than the recogniser was trained on")
    splits = [s for s in labels_from if s in windows]

    real = {}
    for split in splits:
        segs, labels = _segments([w["x"] for w in windows[split]], windows[split], joints, max_frames, min_segment)
        if not len(labels):
            raise NoWindows(shards, f"no {split} action segment of at least {min_segment} frames")
        feats, predicted = features_and_predictions(recognizer, segs, device=device)
        real[split] = {"features": feats, "labels": labels, "accuracy": metrics.accuracy(predicted, labels)}
    # The real sequences a generated one is matched against: windows of every action count (a generated
    # k-action sequence must find its labels among all of them), the first ``references`` of the split.
    if semantic:
        found, _ = conditioning_windows(shards, reference_split, frames, mode, max_actions, classes=trained,
                                        limit=references)
        reference = [w["x"].numpy() for w in found]
        reference_labels = [w["labels"] for w in found]

    runs: dict[str, list[float]] = {}

    def record(name: str, value: float | None):
        if value is not None:
            runs.setdefault(name, []).append(value)

    for r in range(repetitions):
        for s, split in enumerate(splits):
            tag = SPLIT_NAMES.get(split, split)
            sequences = [generate_sequence(net, w["labels"], w["ends"], len(w["x"]),
                                           torch.Generator(device=device).manual_seed(_seed(seed, r, s, i)), chunk,
                                           device) for i, w in enumerate(windows[split])]
            if semantic:
                record(f"semantic_{tag}_gen", metrics.semantic_consistency(
                    [x.numpy() for x in sequences], [w["labels"] for w in windows[split]], reference,
                    reference_labels, match))
            if not standard:
                continue
            segs, labels = _segments(sequences, windows[split], joints, max_frames, min_segment)
            feats, predicted = features_and_predictions(recognizer, segs, device=device)
            record(f"accuracy_{tag}_gt", real[split]["accuracy"])
            record(f"accuracy_{tag}_gen", metrics.accuracy(predicted, labels))
            if split == "train":
                gt = real["train"]
                enough = len(feats) > 1 and len(gt["features"]) > 1
                record("fid_tr_gen", metrics.fid(feats, gt["features"]) if enough else None)
                for kind, (f, lab) in {"gt": (gt["features"], gt["labels"]), "gen": (feats, labels)}.items():
                    record(f"diversity_tr_{kind}", metrics.diversity(f, np.random.default_rng([seed, r])))
                    record(f"multimodality_tr_{kind}",
                           metrics.multimodality(f, lab, np.random.default_rng([seed, r, 1])))
        say(f"repetition {r + 1}/{repetitions}")
    summary = {name: dict(zip(("mean", "interval"), metrics.summarise(values))) for name, values in runs.items()}
    return {"frames": frames, "repetitions": repetitions, "seed": seed, "mode": mode, "max_actions": max_actions,
            "match": match, "labels_from": splits, "reference_split": reference_split,
            "sequences": {s: len(windows[s]) for s in splits},
            "actions": {s: float(np.mean([len(w["labels"]) for w in windows[s]])) for s in splits},
            "segments": {s: len(real[s]["labels"]) for s in splits}, "metrics": summary, "values": runs}


def evaluate(checkpoint: str | Path, recognizer: str | Path, shards: str | Path, frames: int = 60,
             device: str = "cpu", **options) -> dict:
    """``evaluate_model`` for a generator checkpoint (``train.load``) and a recogniser file."""
    from .train import load

    net, state = load(checkpoint, device)
    model, meta = load_recognizer(recognizer, device)
    if list(meta["classes"]) != list(state["classes"]):
        raise PrepareError(recognizer, "the recogniser and the generator were trained on other class lists")
    options.setdefault("recognizer_frames", meta.get("num_frames"))
    options.setdefault("trained", state.get("trained_classes"))
    result = evaluate_model(net, model, shards, frames, classes=state["classes"], device=device, **options)
    return {"checkpoint": str(checkpoint), "recognizer": str(recognizer), "step": state.get("step"), **result}


def format_results(result: dict) -> str:
    """One line per metric: name, mean ± interval."""
    lines = [f"{result['frames']} frames, {result['repetitions']} repetitions, sequences "
             + ", ".join(f"{s} {n} ({result['segments'][s]} segments)" for s, n in result["sequences"].items())]
    for name, value in result["metrics"].items():
        lines.append(f"{name:<24} {value['mean']:10.4f} ± {value['interval']:.4f}")
    return "\n".join(lines)
