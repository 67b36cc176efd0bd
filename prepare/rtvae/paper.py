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

from .. import manifest, params as settings
from ..errors import PrepareError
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


class Paper:
    """The runs and evaluations of one report folder."""

    def __init__(self, shards: Path, out: Path, p: dict, subset_shards: Path | None, device: str,
                 say: Callable[[str], None]):
        self.shards, self.out, self.p, self.subset_shards = Path(shards), Path(out), p, subset_shards
        self.device, self.say = device, say
        self.trainer = list(p["trainer"])
        for model, extra in VARIANTS.values():  # every run's settings are checked before any work
            configs(model, [*self.trainer, *extra], p["steps"])

    def _shards(self, subset: bool) -> Path:
        return self.subset_shards if subset else self.shards

    def recognizer(self, subset: bool) -> Path:
        """The recogniser of a shard set, trained once."""
        from .recognition import RECOGNIZER, train_recognizer

        folder = self.out / "runs" / ("recognizer-subset" if subset else "recognizer")
        path = folder / RECOGNIZER
        if not path.exists():
            self.say(f"training the recogniser on {self._shards(subset)}")
            summary = train_recognizer(self._shards(subset), folder, steps=self.p["recognizer_steps"],
                                       num_frames=self.p["recognizer_frames"], device=self.device, say=lambda m: None)
            self.say(f"recogniser: train {summary['accuracy_train']:.1%}, test "
                     f"{summary['accuracy_test'] if summary['accuracy_test'] is None else format(summary['accuracy_test'], '.1%')}")
        return path

    def checkpoint(self, variant: str, seed: int, subset: bool) -> Path:
        """A trained run of a variant (trained now unless it is complete; an interrupted one resumes)."""
        from .train import CHECKPOINT, train

        model, extra = VARIANTS[variant]
        folder = self.out / "runs" / f"{_slug(variant)}{'-subset' if subset else ''}" / f"seed{seed}"
        overrides = [*self.trainer, *extra, f"seed={seed}", f"checkpoint_every={self.p['steps']}"]
        if subset:
            overrides.append(f"top_classes={self.p['subset_classes']}")
        done = folder / "done.json"
        if not done.exists():
            self.say(f"training {variant}{' (class subset)' if subset else ''}, seed {seed}")
            train(self._shards(subset), folder, model, self.p["steps"], overrides, self.device,
                  resume=(folder / CHECKPOINT).exists(), say=lambda m: None)
            manifest.write_json(done, {"variant": variant, "seed": seed, "settings": overrides})
        return folder / CHECKPOINT

    def evaluate(self, e: Evaluation) -> list[dict]:
        """Each seed's result of an evaluation (cached beside its run)."""
        from .evaluate import evaluate

        results = []
        for seed in range(self.p["seeds"]):
            checkpoint = self.checkpoint(e.variant, seed, e.subset)
            path = checkpoint.parent / "eval" / f"{e.key}.json"
            if not path.exists():
                self.say(f"evaluating {e.variant}, seed {seed}: {e.key}")
                try:
                    result = evaluate(checkpoint, self.recognizer(e.subset), self._shards(e.subset), e.frames,
                                      self.device, repetitions=e.repetitions or self.p["repetitions"],
                                      limit=self.p["windows"], actions=e.actions, max_actions=e.max_actions,
                                      standard=e.standard, semantic=e.semantic, say=lambda m: None)
                except PrepareError as exc:  # e.g. no window with exactly k actions at this length
                    result = {"missing": str(exc)}
                manifest.write_json(path, result)
            results.append(manifest.read_json(path))
        return results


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
        device: str = "cpu", say: Callable[[str], None] = print) -> dict:
    """Train, evaluate and write the report; returns {table: (header, rows)} and the curves."""
    p = settings.load(("paper",), list(overrides))["paper"]  # a bad setting fails before any work
    out = Path(out)
    paper = Paper(Path(shards), out, p, Path(subset_shards) if subset_shards else None, device, say)
    evaluations = plan(p, subset_shards is not None)
    everything = list(dict.fromkeys(e for group in evaluations.values() for e in group))
    results = {}
    for n, e in enumerate(everything, 1):
        say(f"[{n}/{len(everything)}] {e.variant}{' (class subset)' if e.subset else ''}, {e.key}")
        results[e] = paper.evaluate(e)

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
