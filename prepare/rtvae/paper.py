"""``prepare paper``: the paper's tables 2-6 and the match-rate curves of its figure 5, regenerated.

Every model of section 4 is trained with several seeds on one shard set, and scored by a recogniser
trained on the same shards' real train split (``evaluate.py`` holds the protocol, ``metrics.py`` the
definitions). The report folder gets one Markdown and one CSV file per table, ``figure5.png`` and
``report.md`` with everything in one page. Each run and each evaluation is kept under ``runs/`` with
the settings and data it was made from: an interrupted ``prepare paper`` resumes where it stopped, a
rerun does no work, and a run or evaluation whose settings or data changed is made again.

Every model is scored in the paper's setting, untimed: it is given the ordered action labels and the
length, never the frames of each action (``evaluate.py``). The multi-action tables are also given
timed: each action's frames are given to the models that can take them (RTVAE-Multi trained with
``timing = "spans"``); the others are marked, not scored against spans they never saw.

Tables (as in the paper):
  2  RTVAE-Multi against ACTOR-Multi on the same multi-action windows of each length (at most 8
     actions, ACTOR-Multi's M), untimed and timed; and RTVAE-Multi generating from its prior against
     decoding the posterior mean of the real windows;
  3  RTVAE-Single against ACTOR on single-action windows of each length;
  4  the ablations at ``ablation_length`` frames: accuracy and FID;
  5  the ablations: semantic consistency (the share of correctly matched sequences);
  6  RTVAE-Multi against ACTOR-Multi trained on the ``subset_classes`` most frequent classes of a
     second shard set (the paper's 30-class Charades comparison), when one is given, untimed and timed.
Figure 5: semantic consistency against the length for one action (a) and four actions (b), and
against the number of actions at ``curve_length`` frames (c). The report also gives each model's KL per
latent and share of active latent units, and whether the paper's orderings hold, computed from the
numbers.

A figure is the mean over the seeds of each seed's mean over ``repetitions`` generations, with
1.96 sigma / sqrt(seeds) over the seeds' means (the spread that training adds); ``results.json`` keeps
every seed's figures.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..core import executor, manifest, params as settings
from ..core.errors import PrepareError
from ..core.executor import default_jobs
from ..outputs.shards import MANIFEST as SHARD_MANIFEST
from .train import configs

# name: (model, settings beside the paper's trainer settings); each ablation changes one setting
VARIANTS = {
    "RTVAE-Multi": ("rtvae", []),
    "ACTOR-Multi": ("actor-multi", []),
    "RTVAE-Multi, timed": ("rtvae", ["timing=spans"]),
    "RTVAE-Single": ("rtvae-single", []),
    "ACTOR": ("actor", []),
    "Average stats": ("rtvae", ["latent_stats=average"]),
    "All diff-latent": ("rtvae", ["latent_per=frame"]),
    "Single latent": ("rtvae", ["latent_per=sequence"]),
    "W/o look-b.-a.": ("rtvae", ["look_back_ahead=false"]),
}
MULTI, SINGLE = ("ACTOR-Multi", "RTVAE-Multi"), ("ACTOR", "RTVAE-Single")
TIMED = ("ACTOR-Multi", "RTVAE-Multi", "RTVAE-Multi, timed")  # the rows of the timed tables
TAKES_SPANS = {"RTVAE-Multi, timed"}
MAX_ACTIONS = 8  # the paper's "at most 8 actions per sequence": ACTOR-Multi's M, and every multi-action window
ABLATIONS = ("RTVAE-Multi", "Average stats", "All diff-latent", "Single latent", "W/o look-b.-a.")
STANDARD = ("accuracy_tr_gt", "accuracy_tr_gen", "accuracy_test_gt", "accuracy_test_gen", "fid_tr_gen",
            "diversity_tr_gt", "multimodality_tr_gt", "diversity_tr_gen", "multimodality_tr_gen")
UNTIMED = ("frames_tr_gen", "order_tr_gt", "order_tr_gen")  # untimed only: each action's share, all in order
PERCENT = re.compile(r"accuracy|semantic|order")  # shares, shown in %


@dataclass(frozen=True)
class Evaluation:
    """One scoring of every seed of a variant: windows of ``frames`` frames, with these options."""

    variant: str
    frames: int
    subset: bool = False  # on the second shard set, trained on its most frequent classes
    actions: int | None = None  # only windows with exactly this many actions
    max_actions: int | None = None
    standard: bool = True
    semantic: bool = False
    repetitions: int | None = None  # else the paper settings' repetitions
    timing: str = "untimed"  # or "timed": each action's frames given (only to a model that takes them)
    latents: str = "prior"  # or "posterior": decode the posterior mean of each real window
    windows: int | None = None  # conditioning windows per split, else the paper settings' windows

    @property
    def key(self) -> str:
        """A readable name for the evaluation's file (which also carries a digest of what it depends on)."""
        parts = [f"{self.frames}f", f"a{self.actions}" if self.actions else "", "std" if self.standard else "",
                 "sem" if self.semantic else "", "timed" if self.timing == "timed" else "",
                 "posterior" if self.latents == "posterior" else ""]
        return "-".join(p for p in parts if p)

    @property
    def scored(self) -> bool:
        """Whether the evaluation is run: a timed one only for a model that takes spans."""
        return self.timing == "untimed" or self.variant in TAKES_SPANS


def _both(variants, lengths, subset: bool = False) -> tuple[list[Evaluation], list[Evaluation]]:
    """The untimed and the timed evaluations of a multi-action table."""
    untimed = [Evaluation(v, n, subset, max_actions=MAX_ACTIONS) for n in lengths for v in variants]
    timed = [Evaluation(v, n, subset, max_actions=MAX_ACTIONS, timing="timed") for n in lengths for v in TIMED]
    return untimed, timed


def plan(p: dict, subset: bool) -> dict[str, list[Evaluation]]:
    """The evaluations behind each table and figure panel."""
    table2, table2_timed = _both(MULTI, p["lengths"])
    curve = {"standard": False, "semantic": True, "repetitions": p["semantic_repetitions"], "windows": p["curve_windows"]}
    out = {
        "table2": table2,
        "table2_timed": table2_timed,
        "table2_posterior": [Evaluation("RTVAE-Multi", n, max_actions=MAX_ACTIONS, latents=latents)
                             for n in p["lengths"] for latents in ("prior", "posterior")],
        "table3": [Evaluation(v, n) for n in p["lengths"] for v in SINGLE],
        "table4": [Evaluation(v, p["ablation_length"], max_actions=MAX_ACTIONS) for v in ABLATIONS],
        "table5": [Evaluation(v, p["ablation_length"], max_actions=MAX_ACTIONS, standard=False, semantic=True,
                              repetitions=p["semantic_repetitions"]) for v in ABLATIONS],
        "figure5a": [Evaluation(v, n, **curve) for n in p["curve_lengths"] for v in SINGLE],
        "figure5b": [Evaluation(v, n, actions=4, max_actions=4, **curve) for n in p["curve_lengths"] for v in MULTI],
        "figure5c": [Evaluation(v, p["curve_length"], actions=k, max_actions=k, **curve)
                     for k in p["curve_actions"] for v in MULTI],
    }
    if subset:
        out["table6"], out["table6_timed"] = _both(MULTI, p["lengths"], subset=True)
    return out


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def _run_folder(out: Path, variant: str, seed: int, subset: bool) -> Path:
    return out / "runs" / f"{_slug(variant)}{'-subset' if subset else ''}" / f"seed{seed}"


def _recognizer_folder(out: Path, subset: bool) -> Path:
    return out / "runs" / ("recognizer-subset" if subset else "recognizer")


DONE = "done.json"  # what a finished run was made from; a run made from anything else is made again


def _current(folder: Path, made_from: dict) -> bool:
    """Whether ``folder`` holds a finished run made from exactly ``made_from``; a stale one is removed."""
    done = folder / DONE
    if done.exists() and manifest.read_json(done) == made_from:
        return True
    if folder.exists():
        shutil.rmtree(folder)
    return False


def _train(job: dict) -> str:
    """One training run (or the recogniser), in a worker process; ``done.json`` is written when it is complete."""
    from .recognition import Schedule, train_recognizer
    from .train import train, torch_threads

    folder, started = Path(job["folder"]), time.perf_counter()
    os.environ[executor.QUIET] = "1"  # side by side in this pool: the parent's lines are the progress
    with torch_threads(job["threads"]):
        if job["model"] == "recognizer":
            train_recognizer(job["shards"], folder, Schedule(steps=job["steps"], num_frames=job["frames"]),
                             job["device"], say=lambda m: None)
        else:
            train(job["shards"], folder, job["model"], [*job["overrides"], f"train.steps={job['steps']}"], job["device"],
                  say=lambda m: None)
    manifest.write_json(folder / DONE, job["made_from"])
    return f"{job['name']} ({time.perf_counter() - started:.0f} s)"


def _score(job: dict) -> str:
    """One evaluation of one trained run, in a worker process, written to its JSON file."""
    from .evaluate import NoWindows, evaluate
    from .train import torch_threads

    started = time.perf_counter()
    os.environ[executor.QUIET] = "1"
    try:
        with torch_threads(job["threads"]):
            result = evaluate(job["checkpoint"], job["recognizer"], job["shards"], job["frames"], job["device"],
                              say=lambda m: None, **job["options"])
    except NoWindows as exc:  # e.g. no window with exactly k actions at this length: the point is left out
        result = {"missing": str(exc)}
    manifest.write_json(job["path"], result)
    return f"{job['name']} ({time.perf_counter() - started:.0f} s)"


class Paper:
    """The runs and evaluations of one report folder, as jobs for a pool of worker processes."""

    def __init__(self, shards: Path, out: Path, p: dict, subset_shards: Path | None, device: str, jobs: int,
                 say: Callable[[str], None]):
        self.shards, self.out, self.p, self.subset_shards = Path(shards), Path(out), p, subset_shards
        self.device, self.jobs, self.say = device, jobs, say
        self.threads = max(1, default_jobs() // jobs)
        for model, extra in VARIANTS.values():  # every run's settings are checked before any work
            model_values, _ = configs(model, [*p["trainer"], *extra], p["steps"])
            if model == "actor-multi" and max(p["curve_actions"]) > model_values["max_actions"]:
                raise settings.SettingError(f"paper.curve_actions={max(p['curve_actions'])}: must be at most "
                                            f"ACTOR-Multi's max_actions={model_values['max_actions']}")
        self.data = {s: manifest.read_json(Path(self._shards(s)) / SHARD_MANIFEST)["fingerprint"]
                     for s in ((False, True) if subset_shards else (False,))}

    def _shards(self, subset: bool) -> str:
        return str(self.subset_shards if subset else self.shards)

    def _pool(self, fn, jobs: list[dict], what: str) -> None:
        for n, result in enumerate(executor.imap(fn, jobs, self.jobs, what, start="spawn"), 1):
            if isinstance(result, executor.Failure):
                raise PrepareError(None, f"{what}: {result.message}")
            self.say(f"{what} {n}/{len(jobs)}: {result}")

    def _recognizer(self, subset: bool) -> dict:
        """What a recogniser is made from."""
        return {"steps": self.p["recognizer_steps"], "frames": self.p["recognizer_frames"], "data": self.data[subset]}

    def _run(self, variant: str, seed: int, subset: bool) -> dict:
        """What a training run is made from."""
        model, extra = VARIANTS[variant]
        overrides = [*self.p["trainer"], *extra, f"seed={seed}", f"checkpoint_every={self.p['steps']}"]
        overrides += [f"top_classes={self.p['subset_classes']}"] if subset else []
        return {"model": model, "settings": overrides, "steps": self.p["steps"], "data": self.data[subset]}

    def train(self, evaluations: list[Evaluation]) -> None:
        """Train the recognisers and every run the evaluations need that is not complete and current."""
        jobs = []
        for subset in sorted({e.subset for e in evaluations}):
            folder, made_from = _recognizer_folder(self.out, subset), self._recognizer(subset)
            if not _current(folder, made_from):
                jobs.append({"name": f"recogniser{' (class subset)' if subset else ''}", "model": "recognizer",
                             "folder": str(folder), "shards": self._shards(subset), "steps": made_from["steps"],
                             "frames": made_from["frames"], "device": self.device, "threads": self.threads,
                             "made_from": made_from})
        for variant, subset in dict.fromkeys((e.variant, e.subset) for e in evaluations):
            for seed in range(self.p["seeds"]):
                folder, made_from = _run_folder(self.out, variant, seed, subset), self._run(variant, seed, subset)
                if not _current(folder, made_from):
                    jobs.append({"name": f"{variant}{' (class subset)' if subset else ''}, seed {seed}",
                                 "model": made_from["model"], "folder": str(folder), "shards": self._shards(subset),
                                 "steps": self.p["steps"], "overrides": made_from["settings"], "device": self.device,
                                 "threads": self.threads, "made_from": made_from})
        if jobs:
            self.say(f"training {len(jobs)} runs, {self.jobs} at a time")
            self._pool(_train, jobs, "trained")

    def _options(self, e: Evaluation) -> dict:
        repetitions = 1 if e.latents == "posterior" else e.repetitions or self.p["repetitions"]  # deterministic
        return {"repetitions": repetitions, "limit": e.windows or self.p["windows"],
                "references": self.p["references"] or None,
                "actions": e.actions, "max_actions": e.max_actions, "standard": e.standard, "semantic": e.semantic,
                "timing": e.timing, "latents": e.latents, "min_segment": self.p["min_segment"],
                "labels_from": ["train", "test"] if e.standard else ["train"]}  # the curves use tr_gen alone

    def _path(self, e: Evaluation, seed: int) -> Path:
        """An evaluation's file, named by all it depends on: a change of settings is a new evaluation."""
        made_from = [self._options(e), e.frames, self._recognizer(e.subset), self._run(e.variant, seed, e.subset)]
        return _run_folder(self.out, e.variant, seed, e.subset) / "eval" / f"{e.key}-{manifest.digest(made_from)[:10]}.json"

    def evaluate(self, evaluations: list[Evaluation]) -> dict[Evaluation, list[dict]]:
        """Each evaluation's result for every seed (computed where not kept from an earlier run); an
        evaluation that is not scored (a timed one of a model without spans) has none."""
        evaluations = [e for e in evaluations if e.scored]
        jobs = []
        for e in evaluations:
            for seed in range(self.p["seeds"]):
                path = self._path(e, seed)
                if not path.exists():
                    jobs.append({"name": f"{e.variant}{' (class subset)' if e.subset else ''}, seed {seed}: {e.key}",
                                 "checkpoint": str(_run_folder(self.out, e.variant, seed, e.subset) / "checkpoint.pt"),
                                 "recognizer": str(_recognizer_folder(self.out, e.subset) / "recognizer.pt"),
                                 "shards": self._shards(e.subset), "frames": e.frames, "device": self.device,
                                 "threads": self.threads, "options": self._options(e), "path": str(path)})
        if jobs:
            self.say(f"running {len(jobs)} evaluations, {self.jobs} at a time")
            self._pool(_score, jobs, "evaluated")
        return {e: [manifest.read_json(self._path(e, seed)) for seed in range(self.p["seeds"])] for e in evaluations}

    def latents(self, variants) -> dict[str, list[dict]]:
        """Each variant's last validation row of every seed: val_kl (KL per latent), active, val_rc."""
        from .train import LOG, read_log

        out = {}
        for variant, subset in variants:
            rows = []
            for seed in range(self.p["seeds"]):
                logged = [r for r in read_log(_run_folder(self.out, variant, seed, subset) / LOG) if r.get("val_kl")]
                if logged:
                    rows.append({name: float(logged[-1][name]) for name in ("val_kl", "active", "val_rc")})
            out[f"{variant}{' (class subset)' if subset else ''}"] = rows
        return out


def spread(values) -> tuple[float, float]:
    """The mean of per-seed values and 1.96 sigma / sqrt(seeds)."""
    values = np.asarray(values, float)
    return float(values.mean()), float(1.96 * values.std() / np.sqrt(len(values))) if len(values) > 1 else 0.0


def combine(results: list[dict] | None, name: str) -> tuple[float, float] | None:
    """The mean over seeds of a metric, and 1.96 sigma / sqrt(seeds) of the seeds' means."""
    values = [r["metrics"][name]["mean"] for r in results or [] if name in r.get("metrics", {})]
    if not values:
        return None
    scale = 100.0 if PERCENT.search(name) else 1.0
    mean, interval = spread(values)
    return mean * scale, interval * scale


def _cell(value: tuple[float, float] | None, digits: int | None = None) -> str:
    if value is None:
        return "–"
    mean, interval = value
    digits = digits if digits is not None else 1 if abs(mean) < 1000 else 0
    return f"{mean:.{digits}f} ± {interval:.{digits}f}"


UNTIMED_NOTE = "untimed: no model is told the frames of each action"
TITLES = {
    "table2": f"Table 2: multi-action windows (at most 8 actions), against the sequence length; {UNTIMED_NOTE}",
    "table2_timed": "Table 2, timed: each action's frames given to the models that take them",
    "table2_posterior": "Table 2, RTVAE-Multi: generating from the prior against decoding the posterior mean of the "
                        f"real windows; {UNTIMED_NOTE}",
    "table3": "Table 3: single-action windows, against the sequence length",
    "table4": f"Table 4: ablations, standard metrics; {UNTIMED_NOTE}",
    "table5": f"Table 5: ablations, semantic consistency (correctly matched sequences, %); {UNTIMED_NOTE}",
    "table6": f"Table 6: the most frequent classes of the second shard set, multi-action windows; {UNTIMED_NOTE}",
    "table6_timed": "Table 6, timed: each action's frames given to the models that take them",
}
NOT_TIMED = "†"  # a model trained without spans: it cannot take them, so it is not scored timed
FOOTNOTE = f"{NOT_TIMED} trained without action spans: it cannot take them, so it is not scored timed.\n"


def title(name: str, p: dict) -> str:
    """A table's title with the segment rule of its scores."""
    return (f"{TITLES[name]}; windows whose actions can each have {p['min_segment']} frames, action segments of at "
            f"least {p['min_segment']}; accuracies in %")


def table(name: str, evaluations: list[Evaluation], results: dict[Evaluation, list[dict]]) -> tuple[list, list]:
    """(header, rows) of a table."""
    columns = {"table5": ("semantic_tr_gen",),
               "table4": ("accuracy_tr_gt", "accuracy_tr_gen", "accuracy_test_gt", "accuracy_test_gen", "fid_tr_gen",
                          "multimodality_tr_gt", "multimodality_tr_gen", *UNTIMED),  # accuracy bought with variety shows
               "table2_posterior": ("accuracy_tr_gt", "accuracy_tr_gen", "accuracy_test_gt", "accuracy_test_gen",
                                    "fid_tr_gen", *UNTIMED)}.get(name)
    columns = columns or (STANDARD if name.endswith("_timed") or name == "table3" else STANDARD + UNTIMED)
    lead = ["method"] if name in ("table4", "table5") else ["seq. length", "method"]
    rows = []
    for e in evaluations:
        method = e.variant + ("" if e.scored else f" {NOT_TIMED}")
        if name == "table2_posterior":
            method = f"{e.variant}, {'posterior mean' if e.latents == 'posterior' else 'prior'}"
        cells = [method] if len(lead) == 1 else [e.frames, method]
        rows.append(cells + [_cell(combine(results.get(e), c), 2 if c.startswith("frames") else None) for c in columns])
    return lead + list(columns), rows


def latent_table(latents: dict[str, list[dict]]) -> tuple[list, list]:
    """(header, rows): each model's KL per latent (nats), share of active units and reconstruction loss,
    on the test split at the end of training, mean ± 1.96 sigma / sqrt(seeds)."""
    rows = []
    for variant, seeds in latents.items():
        if seeds:
            rows.append([variant, *(_cell(spread([s[k] for s in seeds]), 2) for k in ("val_kl", "active", "val_rc"))])
    return ["method", "KL per latent (nats)", "active units (share)", "reconstruction (test)"], rows


def _better(a, b, margin: float = 0.0) -> bool | None:
    """Whether a's mean is above b's beyond both intervals (and ``margin``); None if either is missing."""
    if a is None or b is None:
        return None
    return a[0] - a[1] > b[0] + b[1] + margin


def ordering(p: dict, evaluations: dict[str, list[Evaluation]], results) -> list[str]:
    """Whether the paper's orderings hold here, each a line computed from the tables' numbers."""
    def value(variant, frames, metric, **fields):
        """The figure of the main (not subset, not curve) evaluation of a variant that gives ``metric``."""
        fields = {"actions": None, "timing": "untimed", "latents": "prior", "subset": False,
                  "semantic" if metric.startswith("semantic") else "standard": True, **fields}
        matches = [e for e in results if e.variant == variant and e.frames == frames
                   and all(getattr(e, k) == v for k, v in fields.items())]
        return combine(results[matches[0]], metric) if matches else None

    def verdict(holds: bool | None) -> str:
        return "holds" if holds else ("cannot be told (a figure is missing)" if holds is None else "does not hold")

    def show(v) -> str:
        return "–" if v is None else f"{v[0]:.1f} ± {v[1]:.1f}"

    lines = []
    for n in p["lengths"]:
        rtvae, actor = value("RTVAE-Multi", n, "accuracy_tr_gen"), value("ACTOR-Multi", n, "accuracy_tr_gen")
        lines.append(f"- {n} frames, untimed: RTVAE-Multi above ACTOR-Multi beyond both intervals (accuracy_tr_gen "
                     f"{show(rtvae)} against {show(actor)}): {verdict(_better(rtvae, actor))}")
        prior = rtvae
        posterior = value("RTVAE-Multi", n, "accuracy_tr_gen", latents="posterior")
        close = None if prior is None or posterior is None else prior[0] >= posterior[0] - 3
        lines.append(f"- {n} frames: RTVAE-Multi generating from its prior at most 3 points below decoding the "
                     f"posterior mean, so that its latents generate ({show(prior)} against {show(posterior)}): "
                     f"{verdict(close)}")
    for n in p["lengths"]:
        single, actor = value("RTVAE-Single", n, "accuracy_tr_gen"), value("ACTOR", n, "accuracy_tr_gen")
        on_par = None if single is None or actor is None else not (_better(actor, single) or _better(single, actor))
        lines.append(f"- {n} frames, one action: RTVAE-Single on par with ACTOR (no difference beyond both intervals; "
                     f"{show(single)} against {show(actor)}): {verdict(on_par)}")
    n = p["ablation_length"]
    ours = {m: value("RTVAE-Multi", n, m) for m in ("accuracy_tr_gen", "semantic_tr_gen")}
    for variant in ABLATIONS[1:]:
        for metric in ("accuracy_tr_gen", "semantic_tr_gen"):
            theirs = value(variant, n, metric)
            holds = None if ours[metric] is None or theirs is None else ours[metric][0] >= theirs[0]
            beside = _beside(value, variant, n, show) if holds is False and metric == "accuracy_tr_gen" else ""
            lines.append(f"- {n} frames: RTVAE-Multi at or above {variant} in {metric} ({show(ours[metric])} against "
                         f"{show(theirs)}{beside}): {verdict(holds)}")
    return lines


def _beside(value, variant: str, n: int, show) -> str:
    """What else differs where an ablation out-scores RTVAE-Multi in accuracy: its variety and FID, beside the real
    data's variety (accuracy can be bought by generating closer to each class's mean)."""
    parts = []
    for metric, real in (("multimodality_tr_gen", "multimodality_tr_gt"), ("diversity_tr_gen", "diversity_tr_gt"),
                         ("fid_tr_gen", None)):
        theirs, ours = value(variant, n, metric), value("RTVAE-Multi", n, metric)
        if theirs is not None and ours is not None:
            truth = value("RTVAE-Multi", n, real) if real else None
            parts.append(f"{metric} {show(theirs)} against {show(ours)}" + (f" (real {truth[0]:.1f})" if truth else ""))
    return f"; beside it, {'; '.join(parts)}" if parts else ""


def curves(evaluations: dict[str, list[Evaluation]], results) -> dict[str, dict[str, list[tuple]]]:
    """Figure 5's panels: {panel: {variant: [(x, mean, spread)]}} of semantic consistency (%)."""
    panels = {}
    for panel in ("figure5a", "figure5b", "figure5c"):
        lines: dict[str, list[tuple]] = {}
        for e in evaluations[panel]:
            value = combine(results[e], "semantic_tr_gen")
            if value is not None:
                lines.setdefault(e.variant, []).append((e.actions if panel == "figure5c" else e.frames, *value))
        panels[panel] = lines
    return panels


def _markdown(header: list, rows: list) -> str:
    lines = ["| " + " | ".join(map(str, header)) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(map(str, r)) + " |" for r in rows]) + "\n"


def _csv(header: list, rows: list) -> str:
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return text.getvalue()


def plot(panels: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    titles = {"figure5a": ("(a) one action", "sequence length (frames)"),
              "figure5b": ("(b) four actions", "sequence length (frames)"),
              "figure5c": ("(c) against the number of actions", "actions")}
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), constrained_layout=True)
    for ax, (panel, (title, xlabel)) in zip(axes, titles.items()):
        for variant, points in panels.get(panel, {}).items():
            x, mean, spread = (np.array(v, float) for v in zip(*points))
            ax.errorbar(x, mean, yerr=spread, marker="o", capsize=3, label=variant)
        ax.set(title=title, xlabel=xlabel, ylabel="matched sequences (%)", ylim=(0, 100))
        ax.grid(alpha=0.3)
        if panels.get(panel):
            ax.legend(fontsize=8)
    with manifest.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


PROFILES = ("cpu", "gpu")  # gpu: stages/paper-gpu.toml over stages/paper.toml


def profile_settings(profile: str, overrides: list[str] = ()) -> dict:
    """The paper's settings of a profile (``cpu``: stages/paper.toml; ``gpu``: with stages/paper-gpu.toml's
    values over it), then ``--set`` overrides; all checked before any work."""
    if profile not in PROFILES:
        raise settings.SettingError(f"--profile {profile}: one of {', '.join(PROFILES)}")
    config = None
    if profile == "gpu":
        table = settings.read_toml(Path(str(settings.STAGE_FILES / "paper-gpu.toml")), "profile file not found")
        config = {"paper": {k: v for k, v in table.items() if k != "version"}}
    return settings.load(("paper",), list(overrides), config)["paper"]


def run(shards: str | Path, out: str | Path, overrides: list[str] = (), subset_shards: str | Path | None = None,
        device: str = "cpu", jobs: int | None = None, say: Callable[[str], None] = print,
        profile: str = "cpu") -> dict:
    """Train, evaluate and write the report; returns {table: (header, rows)}, the curves and the orderings.

    ``jobs`` runs (trainings, then evaluations) go at a time, each in its own process with
    cores / jobs torch threads [default: one per core, the fastest on a small CPU; on cuda the
    profile's ``jobs``, side by side on the device].
    """
    p = profile_settings(profile, list(overrides))  # a bad setting fails before any work
    out = Path(out)
    jobs = jobs or (p["jobs"] if device == "cuda" else default_jobs())
    paper = Paper(Path(shards), out, p, Path(subset_shards) if subset_shards else None, device, jobs, say)
    evaluations = plan(p, subset_shards is not None)
    everything = list(dict.fromkeys(e for group in evaluations.values() for e in group))
    paper.train([e for e in everything if e.scored])
    results = paper.evaluate(everything)

    tables = {name: table(name, evaluations[name], results) for name in TITLES if name in evaluations}
    latents = latent_table(paper.latents(dict.fromkeys((e.variant, e.subset) for e in everything if e.scored)))
    orderings = ordering(p, evaluations, results)
    panels = curves(evaluations, results)
    page = [f"# The paper's tables on {shards}\n", f"Settings ({profile} profile): `{json.dumps(p)}`\n",
            "Each figure: mean over the seeds ± 1.96 σ/√seeds of the seeds' means; accuracies and semantic "
            "consistency in %. The columns are defined in the README (evaluation).\n",
            "## Does the paper's ordering hold here?\n", "\n".join(orderings) + "\n"]
    for name, (header, rows) in tables.items():
        text = _markdown(header, rows) + (f"\n{FOOTNOTE}" if name.endswith("_timed") else "")
        manifest.write_text(out / f"{name}.md", f"## {title(name, p)}\n\n" + text)
        manifest.write_text(out / f"{name}.csv", _csv(header, rows))
        page += [f"## {title(name, p)}\n", text]
    manifest.write_text(out / "latents.csv", _csv(*latents))
    page += ["## The latents: KL per latent and active units (test split, end of training)\n", _markdown(*latents)]
    curve_rows = [[panel, variant, x, f"{mean:.1f}", f"{spread:.1f}"]
                  for panel, lines in panels.items() for variant, points in lines.items() for x, mean, spread in points]
    manifest.write_text(out / "figure5.csv", _csv(["panel", "method", "x", "matched %", "spread"], curve_rows))
    plot(panels, out / "figure5.png")
    page += ["## Figure 5: semantic consistency (matched sequences, %)\n", "![figure 5](figure5.png)\n",
             _markdown(["panel", "method", "x", "matched %", "spread"], curve_rows)]
    manifest.write_text(out / "report.md", "\n".join(page))
    manifest.write_json(out / "results.json", [{"evaluation": e.__dict__, "seeds": r} for e, r in results.items()])
    say(f"report: {out / 'report.md'}")
    return {"tables": tables, "curves": panels, "latents": latents, "ordering": orderings}
