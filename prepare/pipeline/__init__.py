"""The preparation stages: index -> extract -> filter -> shard -> report, and the one runner they share.

Each stage module gives a ``plan(ctx)``: what its fingerprint covers, and the work. The runner does the
rest, the same way for every stage: it skips the work when the stored fingerprint matches, says why a
stage is stale when it is not, removes the old manifest before the work starts (so an interrupted
rewrite is never taken as complete) and writes ``_manifest.json`` last.
"""

from __future__ import annotations

import csv
import importlib
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .. import manifest, params as settings
from ..errors import PrepareError

log = logging.getLogger("prepare")


@dataclass(frozen=True)
class Stage:
    """A stage: its name (the command and the settings table), its folder under WORK, its module."""

    name: str
    folder: str
    module: str

    def load(self):
        return importlib.import_module(f"{__name__}.{self.module}")


STAGES = (Stage("index", "index", "index"), Stage("extract", "extract", "extract"),
          Stage("filter", "filter", "selection"), Stage("shard", "shards", "shard"),
          Stage("report", "reports", "report"))
BY_NAME = {s.name: s for s in STAGES}


def parameters(overrides: tuple[str, ...] | list[str] = ()) -> dict[str, dict]:
    """Every stage's resolved parameters, checked before any stage runs."""
    return settings.load(tuple(BY_NAME), overrides)


@dataclass
class Context:
    """What every stage needs: the work folder, resolved parameters and how to run."""

    work: Path
    params: dict[str, dict]
    jobs: int = 1
    force: bool = False
    body_models: str | None = None
    say: Callable[[str], None] = field(default=lambda message: log.info(message))

    def folder(self, stage: str) -> Path:
        """The folder a stage writes, by the stage's name."""
        return self.work / BY_NAME[stage].folder

    def upstream(self, stage: str) -> dict:
        """The manifest of a completed earlier stage, or a clear error."""
        found = manifest.read_manifest(self.folder(stage))
        if found is None:
            raise PrepareError(self.folder(stage), f"the {stage} stage has not completed; run `prepare {stage}` first")
        return found


@dataclass
class Plan:
    """A stage's fingerprint inputs (beside its name, version and parameters) and its work.

    ``work(fingerprint)`` writes the stage folder and returns (counts, other manifest fields).
    """

    inputs: list
    work: Callable[[str], tuple[dict, dict]]


@dataclass
class StageResult:
    stage: str
    skipped: bool
    manifest: dict


def run(ctx: Context, name: str, *args) -> StageResult:
    """Run one stage unless it is up to date."""
    module = BY_NAME[name].load()
    folder = ctx.folder(name)
    plan = module.plan(ctx, *args)
    params = ctx.params[name]
    fingerprint = manifest.digest(name, module.VERSION, params, *plan.inputs)
    found = manifest.read_manifest(folder)
    if found is not None and found.get("fingerprint") == fingerprint and not ctx.force:
        return StageResult(name, True, found)
    log.info("%s: %s", name, "--force" if found is not None and found.get("fingerprint") == fingerprint
             else stale_because(found, module.VERSION, params))
    manifest.invalidate(folder)
    counts, extra = plan.work(fingerprint)
    return StageResult(name, False, manifest.write_manifest(folder, name, module.VERSION, fingerprint, params,
                                                            counts, **extra))


def stale_because(found: dict | None, version: int, params: dict) -> str:
    """Why a stage's stored manifest no longer matches: the parameters or version that changed, else its inputs."""
    if found is None:
        return "no complete earlier run"
    if found.get("version") != version:
        return f"stage version {found.get('version')} -> {version}"
    before = found.get("parameters", {})
    changed = [f"{k} {before.get(k)!r} -> {params.get(k)!r}" for k in sorted(set(before) | set(params))
               if before.get(k) != params.get(k)]
    return f"parameters changed: {', '.join(changed)}" if changed else "its inputs changed"


def run_all(ctx: Context, dataset: str, raw: str | os.PathLike) -> list[StageResult]:
    """Every stage in order, each saying what it did."""
    results = []
    for stage in STAGES:
        started = time.perf_counter()
        result = run(ctx, stage.name, dataset, raw) if stage.name == "index" else run(ctx, stage.name)
        counts = ", ".join(f"{k} {v}" for k, v in result.manifest.get("counts", {}).items() if isinstance(v, int))
        ctx.say(f"{stage.name:8s} {'up to date' if result.skipped else 'done'} "
                f"({time.perf_counter() - started:.2f} s) {counts}")
        results.append(result)
    return results


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def write_csv(path: Path, columns: list[str], rows) -> None:
    with manifest.atomic_path(path) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f, lineterminator="\n")
            writer.writerow(columns)
            writer.writerows(rows)
