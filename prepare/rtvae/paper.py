"""``prepare paper``: the paper's tables 2-6 and the match-rate curves of its figure 5, regenerated.

Every model of section 4 is trained with several seeds on one shard set, and scored by a recogniser
trained on the same shards' real train split (``evaluate.py`` holds the protocol, ``metrics.py`` the
definitions). The report folder gets one Markdown and one CSV file per table, ``figure5.png`` and
``report.md`` with everything in one page. Each run and each evaluation is kept under ``runs/``, so an
interrupted ``prepare paper`` resumes where it stopped and a rerun does no work.

Tables (as in the paper):
  2  RTVAE-Multi against ACTOR-Multi on multi-action windows of each length (at most 8 actions);
  3  RTVAE-Single against ACTOR on single-action windows of each length;
  4  the ablations at ``ablation_length`` frames: accuracy and FID;
  5  the ablations: semantic consistency (the share of correctly matched sequences);
  6  RTVAE-Multi against ACTOR-Multi trained on the ``subset_classes`` most frequent classes of a
     second shard set (the paper's 30-class Charades comparison), when one is given.
Figure 5: semantic consistency against the length for one action (a) and four actions (b), and
against the number of actions at ``curve_length`` frames (c).

A figure is the mean over the seeds of each seed's mean over ``repetitions`` generations, with
1.96 sigma / sqrt(seeds) over the seeds' means (the spread that training adds); ``results.json`` keeps
every seed's figures.
"""

from __future__ import annotations

import csv
import io
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .. import executor, manifest, params as settings
from ..errors import PrepareError
from ..executor import default_jobs
from .train import configs

# name: (model, settings beside the paper's trainer settings)
VARIANTS = {
    "RTVAE-Multi": ("rtvae", []),
    "ACTOR-Multi": ("actor-multi", []),
    "RTVAE-Single": ("rtvae-single", []),
    "ACTOR": ("actor", []),
    "Average stats": ("rtvae", ["latent_stats=average"]),
    "All diff-latent": ("rtvae", ["latent_per=frame"]),
    "Single latent": ("rtvae", ["latent_per=sequence"]),
    "W/o look-b.-a.": ("rtvae", ["look_back_ahead=false"]),
}
MULTI, SINGLE = ("ACTOR-Multi", "RTVAE-Multi"), ("ACTOR", "RTVAE-Single")
ABLATIONS = ("RTVAE-Multi", "Average stats", "All diff-latent", "Single latent", "W/o look-b.-a.")
STANDARD = ("accuracy_tr_gt", "accuracy_tr_gen", "accuracy_test_gen", "fid_tr_gen", "diversity_tr_gt",
            "multimodality_tr_gt", "diversity_tr_gen", "multimodality_tr_gen")
PERCENT = re.compile(r"accuracy|semantic")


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

    @property
    def key(self) -> str:
        parts = [f"{self.frames}f", f"a{self.actions}" if self.actions else "", f"m{self.max_actions}" if
                 self.max_actions else "", "std" if self.standard else "", "sem" if self.semantic else "",
                 f"r{self.repetitions}" if self.repetitions else ""]
        return "-".join(p for p in parts if p)


def plan(p: dict, subset: bool) -> dict[str, list[Evaluation]]:
    """The evaluations behind each table and figure panel."""
    out = {
        "table2": [Evaluation(v, n) for n in p["lengths"] for v in MULTI],
        "table3": [Evaluation(v, n) for n in p["lengths"] for v in SINGLE],
        "table4": [Evaluation(v, p["ablation_length"]) for v in ABLATIONS],
        "table5": [Evaluation(v, p["ablation_length"], standard=False, semantic=True) for v in ABLATIONS],
        "figure5a": [Evaluation(v, n, standard=False, semantic=True, repetitions=p["curve_repetitions"])
                     for n in p["curve_lengths"] for v in SINGLE],
        "figure5b": [Evaluation(v, n, actions=4, max_actions=4, standard=False, semantic=True,
                                repetitions=p["curve_repetitions"]) for n in p["curve_lengths"] for v in MULTI],
        "figure5c": [Evaluation(v, p["curve_length"], actions=k, max_actions=k, standard=False, semantic=True,
                                repetitions=p["curve_repetitions"]) for k in p["curve_actions"] for v in MULTI],
    }
    if subset:
        out["table6"] = [Evaluation(v, n, subset=True) for n in p["lengths"] for v in MULTI]
    return out


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def _run_folder(out: Path, variant: str, seed: int, subset: bool) -> Path:
    return out / "runs" / f"{_slug(variant)}{'-subset' if subset else ''}" / f"seed{seed}"


def _recognizer_folder(out: Path, subset: bool) -> Path:
    return out / "runs" / ("recognizer-subset" if subset else "recognizer")


def _train(job: dict) -> str:
    """One training run (or the recogniser), in a worker process; an interrupted run resumes."""
    import torch

    from .recognition import train_recognizer
    from .train import CHECKPOINT, train

    folder = Path(job["folder"])
    if job["model"] == "recognizer":
        torch.set_num_threads(job["threads"])
        train_recognizer(job["shards"], folder, steps=job["steps"], num_frames=job["frames"], device=job["device"],
                         say=lambda m: None)
    else:
        train(job["shards"], folder, job["model"], job["steps"], job["overrides"] + [f"threads={job['threads']}"],
              job["device"], resume=(folder / CHECKPOINT).exists(), say=lambda m: None)
        manifest.write_json(folder / "done.json", {"model": job["model"], "settings": job["overrides"]})
    return job["name"]


def _score(job: dict) -> str:
    """One evaluation of one trained run, in a worker process, written to its JSON file."""
    import torch

    from .evaluate import evaluate

    torch.set_num_threads(job["threads"])
    try:
        result = evaluate(job["checkpoint"], job["recognizer"], job["shards"], job["frames"], job["device"],
                          say=lambda m: None, **job["options"])
    except PrepareError as exc:  # e.g. no window with exactly k actions at this length
        result = {"missing": str(exc)}
    manifest.write_json(job["path"], result)
    return job["name"]


class Paper:
    """The runs and evaluations of one report folder, as jobs for a pool of worker processes."""

    def __init__(self, shards: Path, out: Path, p: dict, subset_shards: Path | None, device: str, jobs: int,
                 say: Callable[[str], None]):
        self.shards, self.out, self.p, self.subset_shards = Path(shards), Path(out), p, subset_shards
        self.device, self.jobs, self.say = device, jobs, say
        self.threads = max(1, default_jobs() // jobs)
        for model, extra in VARIANTS.values():  # every run's settings are checked before any work
            configs(model, [*p["trainer"], *extra], p["steps"])

    def _shards(self, subset: bool) -> str:
        return str(self.subset_shards if subset else self.shards)

    def _pool(self, fn, jobs: list[dict], what: str) -> None:
        for n, result in enumerate(executor.imap(fn, jobs, self.jobs, what, start="spawn"), 1):
            if isinstance(result, executor.Failure):
                raise PrepareError(None, f"{what}: {result.message}")
            self.say(f"{what} {n}/{len(jobs)}: {result}")

    def train(self, evaluations: list[Evaluation]) -> None:
        """Train the recognisers and every run the evaluations need that is not complete."""
        jobs = []
        for subset in sorted({e.subset for e in evaluations}):
            folder = _recognizer_folder(self.out, subset)
            if not (folder / "recognizer.pt").exists():
                jobs.append({"name": f"recogniser{' (class subset)' if subset else ''}", "model": "recognizer",
                             "folder": str(folder), "shards": self._shards(subset), "steps": self.p["recognizer_steps"],
                             "frames": self.p["recognizer_frames"], "device": self.device, "threads": self.threads})
        for variant, subset in dict.fromkeys((e.variant, e.subset) for e in evaluations):
            model, extra = VARIANTS[variant]
            for seed in range(self.p["seeds"]):
                folder = _run_folder(self.out, variant, seed, subset)
                if (folder / "done.json").exists():
                    continue
                overrides = [*self.p["trainer"], *extra, f"seed={seed}", f"checkpoint_every={self.p['steps']}"]
                overrides += [f"top_classes={self.p['subset_classes']}"] if subset else []
                jobs.append({"name": f"{variant}{' (class subset)' if subset else ''}, seed {seed}", "model": model,
                             "folder": str(folder), "shards": self._shards(subset), "steps": self.p["steps"],
                             "overrides": overrides, "device": self.device, "threads": self.threads})
        if jobs:
            self.say(f"training {len(jobs)} runs, {self.jobs} at a time")
            self._pool(_train, jobs, "trained")

    def _path(self, e: Evaluation, seed: int) -> Path:
        return _run_folder(self.out, e.variant, seed, e.subset) / "eval" / f"{e.key}.json"

    def evaluate(self, evaluations: list[Evaluation]) -> dict[Evaluation, list[dict]]:
        """Each evaluation's result for every seed (computed where not kept from an earlier run)."""
        jobs = []
        for e in evaluations:
            for seed in range(self.p["seeds"]):
                if not self._path(e, seed).exists():
                    options = {"repetitions": e.repetitions or self.p["repetitions"], "limit": self.p["windows"],
                               "actions": e.actions, "max_actions": e.max_actions, "standard": e.standard,
                               "semantic": e.semantic}
                    jobs.append({"name": f"{e.variant}{' (class subset)' if e.subset else ''}, seed {seed}: {e.key}",
                                 "checkpoint": str(_run_folder(self.out, e.variant, seed, e.subset) / "checkpoint.pt"),
                                 "recognizer": str(_recognizer_folder(self.out, e.subset) / "recognizer.pt"),
                                 "shards": self._shards(e.subset), "frames": e.frames, "device": self.device,
                                 "threads": self.threads, "options": options, "path": str(self._path(e, seed))})
        if jobs:
            self.say(f"running {len(jobs)} evaluations, {self.jobs} at a time")
            self._pool(_score, jobs, "evaluated")
        return {e: [manifest.read_json(self._path(e, seed)) for seed in range(self.p["seeds"])] for e in evaluations}


def combine(results: list[dict], name: str) -> tuple[float, float] | None:
    """The mean over seeds of a metric, and 1.96 sigma / sqrt(seeds) of the seeds' means."""
    values = [r["metrics"][name]["mean"] for r in results if name in r.get("metrics", {})]
    if not values:
        return None
    scale = 100.0 if PERCENT.search(name) else 1.0
    spread = 1.96 * np.std(values) / np.sqrt(len(values)) if len(values) > 1 else 0.0
    return float(np.mean(values)) * scale, float(spread) * scale


def _cell(value: tuple[float, float] | None) -> str:
    if value is None:
        return "–"
    mean, spread = value
    digits = 1 if abs(mean) < 1000 else 0
    return f"{mean:.{digits}f} ± {spread:.{digits}f}"


TITLES = {
    "table2": "Table 2: multi-action windows (at most 8 actions), against the sequence length",
    "table3": "Table 3: single-action windows, against the sequence length",
    "table4": "Table 4: ablations, standard metrics",
    "table5": "Table 5: ablations, semantic consistency (correctly matched sequences, %)",
    "table6": "Table 6: the most frequent classes of the second shard set, multi-action windows",
}


def table(name: str, evaluations: list[Evaluation], results: dict[Evaluation, list[dict]]) -> tuple[list, list]:
    """(header, rows) of a table."""
    columns = ("semantic_tr_gen",) if name == "table5" else (
        ("accuracy_tr_gen", "accuracy_test_gen", "fid_tr_gen") if name == "table4" else STANDARD)
    lead = ["method"] if name in ("table4", "table5") else ["seq. length", "method"]
    rows = []
    for e in evaluations:
        cells = [e.variant] if len(lead) == 1 else [e.frames, e.variant]
        rows.append(cells + [_cell(combine(results[e], c)) for c in columns])
    return lead + list(columns), rows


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


def run(shards: str | Path, out: str | Path, overrides: list[str] = (), subset_shards: str | Path | None = None,
        device: str = "cpu", jobs: int | None = None, say: Callable[[str], None] = print) -> dict:
    """Train, evaluate and write the report; returns {table: (header, rows)} and the curves.

    ``jobs`` runs (trainings, then evaluations) go at a time, each in its own process with
    cores / jobs torch threads [default: one per core, the fastest on a small CPU].
    """
    p = settings.load(("paper",), list(overrides))["paper"]  # a bad setting fails before any work
    out = Path(out)
    jobs = 1 if device == "cuda" else (jobs or default_jobs())
    paper = Paper(Path(shards), out, p, Path(subset_shards) if subset_shards else None, device, jobs, say)
    evaluations = plan(p, subset_shards is not None)
    everything = list(dict.fromkeys(e for group in evaluations.values() for e in group))
    paper.train(everything)
    results = paper.evaluate(everything)

    tables = {name: table(name, evaluations[name], results) for name in TITLES if name in evaluations}
    panels = curves(evaluations, results)
    page = [f"# The paper's tables on {shards}\n", f"Settings: `{json.dumps(p)}`\n",
            "Each figure: mean over the seeds ± 1.96 σ/√seeds of the seeds' means; accuracies and semantic "
            "consistency in %.\n"]
    for name, (header, rows) in tables.items():
        manifest.write_text(out / f"{name}.md", f"## {TITLES[name]}\n\n" + _markdown(header, rows))
        manifest.write_text(out / f"{name}.csv", _csv(header, rows))
        page += [f"## {TITLES[name]}\n", _markdown(header, rows)]
    curve_rows = [[panel, variant, x, f"{mean:.1f}", f"{spread:.1f}"]
                  for panel, lines in panels.items() for variant, points in lines.items() for x, mean, spread in points]
    manifest.write_text(out / "figure5.csv", _csv(["panel", "method", "x", "matched %", "spread"], curve_rows))
    plot(panels, out / "figure5.png")
    page += ["## Figure 5: semantic consistency (matched sequences, %)\n", "![figure 5](figure5.png)\n",
             _markdown(["panel", "method", "x", "matched %", "spread"], curve_rows)]
    manifest.write_text(out / "report.md", "\n".join(page))
    manifest.write_json(out / "results.json", [{"evaluation": e.__dict__, "seeds": r} for e, r in results.items()])
    say(f"report: {out / 'report.md'}")
    return {"tables": tables, "curves": panels}
