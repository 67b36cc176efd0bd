"""The preparation stages: index -> extract -> filter -> shard (-> report).

Each stage reads only its declared inputs under WORK, writes into its own folder atomically, and
writes ``_manifest.json`` last; when the stored fingerprint matches, it does no work.
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .. import manifest
from ..errors import PrepareError

log = logging.getLogger("prepare")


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
        return self.work / stage

    def upstream(self, stage: str) -> dict:
        """The manifest of a completed earlier stage, or a clear error."""
        found = manifest.read_manifest(self.folder(stage))
        if found is None:
            raise PrepareError(self.folder(stage), f"the {stage} stage has not completed; run `prepare {stage}` first")
        return found


@dataclass
class StageResult:
    stage: str
    skipped: bool
    manifest: dict


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def write_csv(path: Path, columns: list[str], rows) -> None:
    with manifest.atomic_path(path) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f, lineterminator="\n")
            writer.writerow(columns)
            writer.writerows(rows)
