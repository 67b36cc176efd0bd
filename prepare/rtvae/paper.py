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
  4  the ablations at ``ablation_length`` frames: accuracy and FID (and, ``table4_floors``, the accuracy
     with wrong labels, the boundary error and the duration distance);
  5  the ablations: semantic consistency (the share of correctly matched sequences), beside the real
     windows' own, leave-one-out, and chance;
  6  RTVAE-Multi against ACTOR-Multi trained on the ``subset_classes`` most frequent classes of a
     second shard set (the paper's 30-class Charades comparison), when one is given, untimed and timed.
Beside table 2: ``table2_floors`` (the accuracy with the label lists reversed or swapped between windows
of as many actions, real and generated) and ``table2_durations`` (boundary error and duration distance
against the annotated partition; ``durations.png``). Figure 5: semantic consistency against the length
for one action (a) and four actions (b), and against the number of actions at ``curve_length`` frames
(c). The report also gives each model's KL per action and share of active latent units, and whether the
paper's orderings hold, each decided on paired differences.

A figure is the mean over the seeds of each seed's mean over ``repetitions`` generations, with the
half-width of its Student-t 95 % interval over the seeds' means (ddof 1; the spread that training adds),
and in brackets the mean over the seeds of the repetitions' own interval (what generating again adds).
An ordering is decided on the paired differences, seed by seed, with their own t interval (``paired``,
``decide``): "not distinguishable" when it covers 0; a claim of parity holds only when that interval lies
inside +- ``ON_PAR`` points (``decide_on_par``), not merely when it covers 0. ``seeds`` trains the main
models (``MAIN``), ``ablation_seeds`` every other. ``table*-values.csv`` and ``results.json`` keep every seed's and
repetition's figures. ``sweep`` (``prepare paper --sweep``) chooses the main models' lr and KL weight on
a validation split held out of train.
"""

from __future__ import annotations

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
from . import metrics
from .data import VALIDATION
from .train import configs

# name: (model, settings beside the paper's trainer settings); each ablation changes one setting
VARIANTS = {
    "RTVAE-Multi": ("rtvae", []),
    "ACTOR-Multi": ("actor-multi", ["sub_latent=32"]),  # sub-latents as wide as the paper's (d 256 / M 8)
    "RTVAE-Multi, timed": ("rtvae", ["timing=spans"]),
    "RTVAE-Single": ("rtvae-single", []),
    "ACTOR": ("actor", []),
    "Average stats": ("rtvae", ["latent_stats=average"]),
    "All diff-latent": ("rtvae", ["latent_per=frame"]),
    "Single latent": ("rtvae", ["latent_per=sequence"]),
    "W/o look-b.-a.": ("rtvae", ["look_back_ahead=false"]),
    "Even durations": ("rtvae", ["durations=even"]),
    "W/o progress, pull": ("rtvae", ["progress=false", "pull=false"]),
}
MULTI, SINGLE = ("ACTOR-Multi", "RTVAE-Multi"), ("ACTOR", "RTVAE-Single")
TIMED = ("ACTOR-Multi", "RTVAE-Multi", "RTVAE-Multi, timed")  # the rows of the timed tables
TAKES_SPANS = {"RTVAE-Multi, timed"}
MAX_ACTIONS = 8  # the paper's "at most 8 actions per sequence": ACTOR-Multi's M, and every multi-action window
ABLATIONS = ("RTVAE-Multi", "Average stats", "All diff-latent", "Single latent", "W/o look-b.-a.", "Even durations",
             "W/o progress, pull")
MAIN = MULTI  # the models trained with ``seeds`` seeds; every other with ``ablation_seeds``
STANDARD = ("accuracy_tr_gt", "accuracy_tr_gen", "accuracy_test_gt", "accuracy_test_gen", "fid_tr_gen",
            "diversity_tr_gt", "multimodality_tr_gt", "diversity_tr_gen", "multimodality_tr_gen")
UNTIMED = ("frames_tr_gen", "order_tr_gt", "order_tr_gen")  # untimed only: each action's share, all in order
# untimed, windows of 2 or more actions: the accuracy as asked and with wrong labels, real and generated
FLOORS = tuple(f"accuracy_tr_{kind}_{ask}" for kind in ("gt", "gen") for ask in ("multi", "reversed", "swapped"))
# untimed, windows of 2 or more actions: boundary error and duration distance (frames) against the annotations
DURATIONS = tuple(f"{m}_tr_{kind}" for m in ("boundary", "durations") for kind in ("even", "gt", "gen", "model"))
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
    for name in ("table2", "table4", "table6"):  # the same evaluations: the floors and the durations beside them
        if name in out:
            out[f"{name}_floors"] = out[name]
    out["table2_durations"] = out["table2"] + [e for e in out["table2_posterior"] if e.latents == "posterior"]
    return out


def tuned(p: dict, model: str) -> list[str]:
    """The settings ``prepare paper --sweep`` chose for a model's family (RTVAE's or ACTOR's)."""
    return list(p["tuned_rtvae"] if model.startswith("rtvae") else p["tuned_actor"])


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
            model_values, _ = configs(model, [*p["trainer"], *tuned(p, model), *extra], p["steps"])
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
        overrides = [*self.p["trainer"], *tuned(self.p, model), *extra, f"seed={seed}",
                     f"checkpoint_every={self.p['steps']}"]
        overrides += [f"top_classes={self.p['subset_classes']}"] if subset else []
        return {"model": model, "settings": overrides, "steps": self.p["steps"], "data": self.data[subset]}

    def seeds(self, variant: str) -> range:
        """The training seeds of a variant: ``seeds`` for the main models, ``ablation_seeds`` for the rest."""
        return range(self.p["seeds"] if variant in MAIN else self.p["ablation_seeds"])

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
            for seed in self.seeds(variant):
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
            for seed in self.seeds(e.variant):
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
        return {e: [manifest.read_json(self._path(e, seed)) for seed in self.seeds(e.variant)] for e in evaluations}

    def latents(self, variants) -> dict[str, list[dict]]:
        """Each variant's last validation row of every seed: val_kl (KL per action), active, val_rc."""
        from .train import LOG, read_log

        out = {}
        for variant, subset in variants:
            rows = []
            for seed in self.seeds(variant):
                logged = [r for r in read_log(_run_folder(self.out, variant, seed, subset) / LOG) if r.get("val_kl")]
                if logged:
                    rows.append({name: float(logged[-1][name]) for name in ("val_kl", "active", "val_rc")})
            out[f"{variant}{' (class subset)' if subset else ''}"] = rows
        return out


def spread(values) -> tuple[float, float]:
    """The mean of per-seed values and the half-width of its Student-t 95 % interval (ddof 1; nan for one
    seed): t(0.975, n - 1) s / sqrt(n)."""
    return metrics.summarise(values)


def per_seed(results: list[dict] | None, name: str) -> list[float | None]:
    """A metric's mean over the repetitions of each seed (None where a seed lacks it), in display units."""
    scale = 100.0 if PERCENT.search(name) else 1.0
    return [r["metrics"][name]["mean"] * scale if name in r.get("metrics", {}) else None for r in results or []]


def combine(results: list[dict] | None, name: str) -> tuple[float, float] | None:
    """The mean over seeds of a metric, and the t interval of the seeds' means (display units)."""
    values = [v for v in per_seed(results, name) if v is not None]
    return spread(values) if values else None


def within(results: list[dict] | None, name: str) -> float | None:
    """The spread that repeated generation adds inside a seed: the mean over the seeds of each seed's t
    interval over its repetitions (display units); None when generation is deterministic or run once."""
    scale = 100.0 if PERCENT.search(name) else 1.0
    values = [r["metrics"][name]["interval"] for r in results or [] if name in r.get("metrics", {})]
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(values)) * scale if values else None


def over_repetitions(result: dict, name: str) -> tuple[float, float] | None:
    """One seed's figure and its t interval over the repetitions (display units)."""
    figure = result.get("metrics", {}).get(name)
    if figure is None:
        return None
    scale = 100.0 if PERCENT.search(name) else 1.0
    return figure["mean"] * scale, np.nan if figure["interval"] is None else figure["interval"] * scale


def paired(a: list[dict] | None, b: list[dict] | None, name: str) -> tuple[float, float, int] | None:
    """The mean over the seeds both have of a's figure minus b's (same seed, same windows, same recogniser),
    the t interval of those differences and their number; None without two pairs.

    The interval is never narrower than what generating again adds to that mean (the repetitions' own
    intervals of the two figures, combined, over the square root of the pairs): with few seeds and a
    coarse metric, seeds can differ by exactly as much and give an interval of 0 that no rerun would."""
    pairs = [(x, y) for x, y in zip(per_seed(a, name), per_seed(b, name)) if x is not None and y is not None]
    if len(pairs) < 2:
        return None
    mean, interval = spread([x - y for x, y in pairs])
    floor = float(np.hypot(within(a, name) or 0.0, within(b, name) or 0.0)) / np.sqrt(len(pairs))
    return mean, max(interval, floor), len(pairs)


def decide(difference: tuple[float, float, int] | None) -> str:
    """"above", "below" or "not distinguishable" (the interval covers 0), or "missing"."""
    if difference is None:
        return "missing"
    mean, interval, _ = difference
    return "above" if mean - interval > 0 else "below" if mean + interval < 0 else "not distinguishable"


ON_PAR = 5.0  # points: two models are on par when the paired interval lies inside +- this margin


def decide_on_par(difference: tuple[float, float, int] | None, margin: float = ON_PAR) -> str:
    """An equivalence claim, decided on the paired interval against +- ``margin`` (the 95 % interval inside
    the margin: two one-sided tests at 2.5 % each): "on par" inside it, "apart" wholly outside it, else "not
    resolved" (the interval is wider than what it would need to show either), or "missing". A difference
    that is merely not resolved is not evidence of parity."""
    if difference is None:
        return "missing"
    mean, interval, _ = difference
    low, high = mean - interval, mean + interval
    return "on par" if -margin < low and high < margin else "apart" if low > margin or high < -margin \
        else "not resolved"


def _cell(value: tuple[float, float] | None, digits: int | None = None, inside: float | None = None) -> str:
    if value is None:
        return "–"
    mean, interval = value
    digits = digits if digits is not None else 1 if abs(mean) < 1000 else 0
    text = f"{mean:.{digits}f}" + ("" if not np.isfinite(interval) else f" ± {interval:.{digits}f}")
    return text + ("" if inside is None else f" [{inside:.{digits}f}]")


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
    "table2_floors": f"Table 2, floors: accuracy on the windows of 2 or more actions as asked, and with the label "
                     f"lists reversed or swapped between windows of as many actions; {UNTIMED_NOTE}",
    "table4_floors": f"Table 4, floors and durations of the ablations; {UNTIMED_NOTE}",
    "table6_floors": f"Table 6, floors (as table 2's); {UNTIMED_NOTE}",
    "table2_durations": "Table 2, durations: on windows of 2 or more actions, the boundary error (frames, mean absolute) "
                        "and the 1-Wasserstein distance of the per-action durations (frames), each against the "
                        f"annotated partition; {UNTIMED_NOTE}",
}
NOT_TIMED = "†"  # a model trained without spans: it cannot take them, so it is not scored timed
FOOTNOTE = f"{NOT_TIMED} trained without action spans: it cannot take them, so it is not scored timed.\n"


def title(name: str, p: dict) -> str:
    """A table's title with the segment rule of its scores."""
    return (f"{TITLES[name]}; windows whose actions can each have {p['min_segment']} frames, action segments of at "
            f"least {p['min_segment']}; accuracies in %")


def table(name: str, evaluations: list[Evaluation], results: dict[Evaluation, list[dict]]) -> tuple[list, list]:
    """(header, rows) of a table."""
    columns = {"table5": ("semantic_tr_gen", "semantic_tr_gt", "semantic_tr_chance"),
               "table2_floors": FLOORS, "table6_floors": FLOORS, "table2_durations": DURATIONS,
               "table4_floors": (*FLOORS[3:], "boundary_tr_model", "boundary_tr_gen", "durations_tr_model",
                                 "durations_tr_gen"),
               "table4": ("accuracy_tr_gt", "accuracy_tr_gen", "accuracy_test_gt", "accuracy_test_gen", "fid_tr_gen",
                          "multimodality_tr_gt", "multimodality_tr_gen", *UNTIMED),  # accuracy bought with variety shows
               "table2_posterior": ("accuracy_tr_gt", "accuracy_tr_gen", "accuracy_test_gt", "accuracy_test_gen",
                                    "fid_tr_gen", *UNTIMED)}.get(name)
    columns = columns or (STANDARD if name.endswith("_timed") or name == "table3" else STANDARD + UNTIMED)
    lead = ["method"] if name.startswith(("table4", "table5")) else ["seq. length", "method"]
    rows = []
    for e in evaluations:
        method = e.variant + ("" if e.scored else f" {NOT_TIMED}")
        if name in ("table2_posterior", "table2_durations"):
            method = f"{e.variant}, {'posterior mean' if e.latents == 'posterior' else 'prior'}"
        cells = [method] if len(lead) == 1 else [e.frames, method]
        rows.append(cells + [_cell(combine(results.get(e), c), 2 if c.startswith("frames") else None,
                                   within(results.get(e), c)) for c in columns])
    return lead + list(columns), rows


def latent_table(latents: dict[str, list[dict]]) -> tuple[list, list]:
    """(header, rows): each model's KL per action (nats), share of active units and reconstruction loss,
    on the test split at the end of training, mean ± the t interval over the seeds."""
    rows = []
    for variant, seeds in latents.items():
        if seeds:
            rows.append([variant, *(_cell(spread([s[k] for s in seeds]), 2) for k in ("val_kl", "active", "val_rc"))])
    return ["method", "KL per action (nats)", "active units (share)", "reconstruction (test)"], rows


def ordering(p: dict, evaluations: dict[str, list[Evaluation]], results) -> list[str]:
    """Whether the paper's orderings hold here, each a line decided on the paired differences of the two
    figures (seed by seed, on the same windows and recogniser) and their t interval."""
    def seeds(variant, frames, metric, **fields):
        """Every seed's result of the main (not subset, not curve) evaluation of a variant that gives ``metric``."""
        fields = {"actions": None, "timing": "untimed", "latents": "prior", "subset": False,
                  "semantic" if metric.startswith("semantic") else "standard": True, **fields}
        matches = [e for e in results if e.variant == variant and e.frames == frames
                   and all(getattr(e, k) == v for k, v in fields.items())]
        return results[matches[0]] if matches else None

    def verdict(holds: bool | None) -> str:
        return "holds" if holds else ("cannot be told (a figure is missing)" if holds is None else "does not hold")

    def compare(claim: str, a, b, metric: str, wanted: str) -> str:
        difference = paired(a, b, metric)
        found = (decide_on_par if wanted == "on par" else decide)(difference)
        shown_verdict = verdict(None if found == "missing" else found == wanted)
        if found in ("not distinguishable", "not resolved") and found != wanted:
            shown_verdict = found + (f" at ±{ON_PAR:g} points" if found == "not resolved" else "")
        shown = "" if difference is None else (f"; paired difference {difference[0]:+.1f} ± {difference[1]:.1f} "
                                               f"over {difference[2]} seeds")
        values = f"{_cell(combine(a, metric))} against {_cell(combine(b, metric))}"
        return f"- {claim} ({metric} {values}{shown}): {shown_verdict}"

    lines = []
    for n in p["lengths"]:
        rtvae, actor = seeds("RTVAE-Multi", n, "accuracy_tr_gen"), seeds("ACTOR-Multi", n, "accuracy_tr_gen")
        lines.append(compare(f"{n} frames, untimed: RTVAE-Multi above ACTOR-Multi", rtvae, actor, "accuracy_tr_gen",
                             "above"))
        posterior = seeds("RTVAE-Multi", n, "accuracy_tr_gen", latents="posterior")
        lines.append(compare(f"{n} frames: RTVAE-Multi generating from its prior on par with decoding the posterior "
                             f"mean (within ±{ON_PAR:g} points)", rtvae, posterior, "accuracy_tr_gen", "on par"))
        posterior = seeds("RTVAE-Multi", n, "boundary_tr_gen", latents="posterior")
        gen, even = combine(posterior, "boundary_tr_gen"), combine(posterior, "boundary_tr_even")
        closer = None if gen is None or even is None else gen[0] + np.nan_to_num(gen[1]) <= 0.75 * even[0]
        lines.append(f"- {n} frames: the untimed posterior reconstruction's boundaries (aligned by the recogniser) at "
                     f"least 25 % closer to the annotated ones than the even split's, beyond its interval "
                     f"({_cell(gen)} against {_cell(even)} frames): {verdict(closer)}")
    for n in p["lengths"]:
        single, actor = seeds("RTVAE-Single", n, "accuracy_tr_gen"), seeds("ACTOR", n, "accuracy_tr_gen")
        lines.append(compare(f"{n} frames, one action: RTVAE-Single on par with ACTOR (within ±{ON_PAR:g} points)",
                             single, actor, "accuracy_tr_gen", "on par"))
    n = p["ablation_length"]
    for variant in ABLATIONS[1:]:
        for metric in ("accuracy_tr_gen", "semantic_tr_gen"):
            lines.append(compare(f"{n} frames: RTVAE-Multi above {variant}", seeds("RTVAE-Multi", n, metric),
                                 seeds(variant, n, metric), metric, "above"))
    return lines


# Figure 5's scale, drawn beside the models: the real windows scored left out of their own references, and chance.
SCALE = {"semantic_tr_gt": "real, left out", "semantic_tr_chance": "chance"}


def curves(evaluations: dict[str, list[Evaluation]], results) -> dict[str, dict[str, list[tuple]]]:
    """Figure 5's panels: {panel: {line: [(x, mean, spread)]}} of semantic consistency (%), a line per
    variant and the two of ``SCALE`` (the same windows for every variant: taken once per x)."""
    panels = {}
    for panel in ("figure5a", "figure5b", "figure5c"):
        lines: dict[str, list[tuple]] = {}
        for e in evaluations[panel]:
            x = e.actions if panel == "figure5c" else e.frames
            for metric, line in (("semantic_tr_gen", e.variant), *SCALE.items()):
                value, points = combine(results[e], metric), lines.setdefault(line, [])
                if value is not None and all(p[0] != x for p in points):
                    points.append((x, *value))
        panels[panel] = {line: points for line, points in lines.items() if points}
    return panels


def unreadable(panels: dict[str, dict[str, list[tuple]]]) -> list[str]:
    """The points of figure 5 where real motion, left out of its references, matches no more often than
    chance: there the label lists are too unique for the metric to read any model."""
    notes = []
    for panel, lines in panels.items():
        chance = {x: mean for x, mean, _ in lines.get(SCALE["semantic_tr_chance"], [])}
        for x, real, _ in lines.get(SCALE["semantic_tr_gt"], []):
            if x in chance and real <= chance[x]:
                notes.append(f"- {panel}, x = {x}: the real windows left out of their references match {real:.1f} % "
                             f"and chance {chance[x]:.1f} %: each label list is (nearly) unique among the references, "
                             "so the metric cannot read any model here.")
    return notes


def values(name: str, evaluations: list[Evaluation], results: dict[Evaluation, list[dict]]) -> tuple[list, list]:
    """(header, rows) of every seed's and repetition's figure behind a table, one per row."""
    columns = table(name, evaluations, results)[0]
    metrics_shown = [c for c in columns if c not in ("seq. length", "method")]
    rows = []
    for e in evaluations:
        for seed, result in enumerate(results.get(e) or []):
            for metric in metrics_shown:
                for repetition, value in enumerate(result.get("values", {}).get(metric, [])):
                    rows.append([e.frames, e.variant, e.latents, metric, seed, repetition, value])
    return ["seq. length", "method", "latents", "metric", "seed", "repetition", "value"], rows


def plot_durations(evaluations: list[Evaluation], results, path: Path) -> None:
    """Per-action durations (frames) of the windows of 2 and 3 actions, at each length: annotated, decided by
    RTVAE-Multi from its prior, and found by the recogniser's alignment in its generated motion (seed 0)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [e for e in evaluations if e.variant == "RTVAE-Multi" and e.latents == "prior" and results.get(e)]
    fig, axes = plt.subplots(2, max(len(shown), 1), figsize=(4.2 * max(len(shown), 1), 6), constrained_layout=True,
                             squeeze=False)
    for column, e in enumerate(shown):
        ends = results[e][0].get("ends", {}).get("tr", {})
        for row, k in enumerate((2, 3)):
            ax = axes[row, column]
            for kind, label in (("annotated", "real (annotated)"), ("model", "RTVAE-Multi (decided)"),
                                ("aligned", "RTVAE-Multi (aligned)")):
                durations = [d for n, e_ in enumerate(ends.get(kind, [])) if len(ends["annotated"][n]) == k
                             for d in np.diff(e_, prepend=0)]
                if durations:
                    ax.hist(durations, bins=np.linspace(0, e.frames, 21), histtype="step", label=label, density=True)
            ax.set(title=f"{e.frames} frames, {k} actions", xlabel="frames per action")
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
    with manifest.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def _markdown(header: list, rows: list) -> str:
    lines = ["| " + " | ".join(map(str, header)) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(map(str, r)) + " |" for r in rows]) + "\n"


def _csv(header: list, rows: list) -> str:
    text = io.StringIO()
    writer = manifest.csv_writer(text)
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
        for line, points in panels.get(panel, {}).items():
            x, mean, spread = (np.array(v, float) for v in zip(*points))
            if line in SCALE.values():
                ax.plot(x, mean, ":" if line == SCALE["semantic_tr_chance"] else "--", color="0.4", label=line)
            else:
                ax.errorbar(x, mean, yerr=spread, marker="o", capsize=3, label=line)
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
            "Each figure: the mean over the seeds of each seed's mean over its repetitions, ± the half-width of the "
            "Student-t 95 % interval over the seeds (ddof 1); in brackets, the repetitions' own interval within a "
            f"seed (mean over the seeds). Seeds: {p['seeds']} for RTVAE-Multi and ACTOR-Multi, {p['ablation_seeds']} "
            "for every other model. An ordering is decided on the paired differences, seed by seed. Accuracies and "
            "semantic consistency in %; every seed's and repetition's figure is in each table's -values.csv. The "
            "columns are defined in the README (evaluation).\n",
            "## Does the paper's ordering hold here?\n", "\n".join(orderings) + "\n"]
    for name, (header, rows) in tables.items():
        text = _markdown(header, rows) + (f"\n{FOOTNOTE}" if name.endswith("_timed") else "")
        manifest.write_text(out / f"{name}.md", f"## {title(name, p)}\n\n" + text)
        manifest.write_text(out / f"{name}.csv", _csv(header, rows))
        manifest.write_text(out / f"{name}-values.csv", _csv(*values(name, evaluations[name], results)))
        page += [f"## {title(name, p)}\n", text]
    plot_durations(evaluations["table2"], results, out / "durations.png")
    page += ["## Durations: per action, real, decided and aligned (RTVAE-Multi, seed 0)\n", "![durations](durations.png)\n"]
    manifest.write_text(out / "latents.csv", _csv(*latents))
    if (out / SWEEP).exists():  # `prepare paper --sweep` into this folder: the tuning the runs' settings came from
        swept = manifest.read_json(out / SWEEP)
        page += ["## Tuning: `prepare paper --sweep`\n", f"{swept.get('title', '')}\n", _markdown(swept["header"], swept["rows"]),
                 f"The runs above use RTVAE's `{' '.join(p['tuned_rtvae'])}` and ACTOR's `{' '.join(p['tuned_actor'])}` "
                 "(`stages/paper.toml`).\n"]
    page += ["## The latents: KL per action and active units (test split, end of training)\n", _markdown(*latents)]
    curve_rows = [[panel, variant, x, f"{mean:.1f}", f"{spread:.1f}"]
                  for panel, lines in panels.items() for variant, points in lines.items() for x, mean, spread in points]
    manifest.write_text(out / "figure5.csv", _csv(["panel", "method", "x", "matched %", "spread"], curve_rows))
    plot(panels, out / "figure5.png")
    notes = unreadable(panels)
    page += ["## Figure 5: semantic consistency (matched sequences, %)\n", "![figure 5](figure5.png)\n",
             "Beside the models, two lines give the metric's scale at each point: \"real, left out\" (the real "
             "windows, each scored without itself among the references) and \"chance\". x is the most frames a "
             "window has, so where no sequence is longer, two lengths give the same windows.\n",
             *(["\n".join(notes) + "\n"] if notes else []),
             _markdown(["panel", "method", "x", "matched %", "spread"], curve_rows)]
    manifest.write_text(out / "report.md", "\n".join(page))
    manifest.write_json(out / "results.json", [{"evaluation": e.__dict__, "seeds": r} for e, r in results.items()])
    say(f"report: {out / 'report.md'}")
    return {"tables": tables, "curves": panels, "latents": latents, "ordering": orderings}


SWEPT = ("RTVAE-Multi", "ACTOR-Multi")  # the models whose trainer settings the sweep chooses
SWEEP = "sweep.json"  # in the report folder, when the sweep ran there
SWEEP_METRIC = "accuracy_val_gen"


def sweep(shards: str | Path, out: str | Path, overrides: list[str] = (), device: str = "cpu",
          jobs: int | None = None, say: Callable[[str], None] = print, profile: str = "cpu") -> dict:
    """The trainer settings of RTVAE-Multi and ACTOR-Multi, chosen on a validation split, never on a reported
    figure: each model is trained at every ``sweep_lr`` x ``sweep_kl_weight`` (the paper's trainer settings and
    steps, seed 0) on the train split less ``holdout`` of its videos, and scored untimed on those held-out
    videos' windows of ``ablation_length`` frames (accuracy_val_gen, ``sweep_repetitions`` generations). The
    highest mean wins, per model. Writes sweep.md, sweep.csv and sweep.json to ``out``; returns
    {"header", "rows", "chosen": {variant: [settings]}}. ``stages/paper.toml`` carries the chosen settings
    (``tuned_rtvae``, ``tuned_actor``), so the tables' runs need not repeat the sweep."""
    p = profile_settings(profile, list(overrides))
    out = Path(out)
    jobs = jobs or (p["jobs"] if device == "cuda" else default_jobs())
    paper = Paper(Path(shards), out, p, None, device, jobs, say)
    grid = [(variant, lr, kl) for variant in SWEPT for lr in p["sweep_lr"] for kl in p["sweep_kl_weight"]]

    def settings_of(lr, kl) -> list[str]:
        return [f"lr={lr}", f"kl_weight={kl}"]

    runs = []
    for variant, lr, kl in grid:
        model, extra = VARIANTS[variant]
        chosen = [*p["trainer"], *settings_of(lr, kl), *extra, "seed=0", f"holdout={p['holdout']}",
                  f"checkpoint_every={p['steps']}"]
        made_from = {"model": model, "settings": chosen, "steps": p["steps"], "data": paper.data[False]}
        runs.append((variant, lr, kl, out / "sweep" / f"{_slug(variant)}-lr{lr}-kl{kl}", made_from))
    recognizer, made_from = _recognizer_folder(out, False), paper._recognizer(False)
    jobs_ = [] if _current(recognizer, made_from) else [
        {"name": "recogniser", "model": "recognizer", "folder": str(recognizer), "shards": str(shards),
         "steps": made_from["steps"], "frames": made_from["frames"], "device": device, "threads": paper.threads,
         "made_from": made_from}]
    for variant, lr, kl, folder, made in runs:
        if not _current(folder, made):
            jobs_.append({"name": f"{variant}, lr {lr}, kl_weight {kl}", "model": made["model"], "folder": str(folder),
                          "shards": str(shards), "steps": p["steps"], "overrides": made["settings"], "device": device,
                          "threads": paper.threads, "made_from": made})
    if jobs_:
        say(f"training {len(jobs_)} runs, {jobs} at a time")
        paper._pool(_train, jobs_, "trained")
    options = {"repetitions": p["sweep_repetitions"], "limit": p["windows"], "max_actions": MAX_ACTIONS,
               "semantic": False, "floors": False, "min_segment": p["min_segment"], "labels_from": [VALIDATION]}
    scores, jobs_ = [], []
    for variant, lr, kl, folder, made in runs:
        path = folder / "eval" / f"val-{manifest.digest([options, p['ablation_length'], made_from, made])[:10]}.json"
        scores.append(path)
        if not path.exists():
            jobs_.append({"name": f"{variant}, lr {lr}, kl_weight {kl}", "checkpoint": str(folder / "checkpoint.pt"),
                          "recognizer": str(recognizer / "recognizer.pt"), "shards": str(shards),
                          "frames": p["ablation_length"], "device": device, "threads": paper.threads,
                          "options": options, "path": str(path)})
    if jobs_:
        paper._pool(_score, jobs_, "evaluated")
    header = ["method", "lr", "kl_weight", SWEEP_METRIC, "frames_val_gen", "accuracy_val_gt", "chosen"]
    rows, best = [], {}
    for (variant, lr, kl, _, _), path in zip(runs, scores):
        result = manifest.read_json(path)
        figure = result.get("metrics", {}).get(SWEEP_METRIC)
        rows.append([variant, lr, kl, *(_cell(over_repetitions(result, name), digits) for name, digits in
                                         ((SWEEP_METRIC, 1), ("frames_val_gen", 2), ("accuracy_val_gt", 1))), ""])
        if figure and (variant not in best or figure["mean"] > best[variant][0]):
            best[variant] = (figure["mean"], len(rows) - 1, settings_of(lr, kl))
    for variant, (_, row, _) in best.items():
        rows[row][-1] = "yes"
    chosen = {variant: settings for variant, (_, _, settings) in best.items()}
    title = (f"Trainer settings chosen on the validation split ({p['holdout']:.0%} of the train videos held out; "
             f"{p['steps']} steps, seed 0; {p['sweep_repetitions']} generations of {p['ablation_length']} frames per "
             f"held-out window, untimed; accuracy in %, ± the t interval over the generations)")
    text = f"{title}\n\n" + _markdown(header, rows)
    manifest.write_text(out / "sweep.md", text)
    manifest.write_text(out / "sweep.csv", _csv(header, rows))
    manifest.write_json(out / SWEEP, {"title": title, "header": header, "rows": rows, "chosen": chosen})
    say(text)
    say("chosen: " + "; ".join(f"{v}: {' '.join(c)}" for v, c in chosen.items()))
    return {"header": header, "rows": rows, "chosen": chosen}
