"""A run folder's files, and what a training refuses that needs no model: without torch, so that a mistake is
answered at once (``prepare train`` asks before it loads the trainer; the trainer asks again for its callers)."""

from __future__ import annotations

from pathlib import Path

from ..core.errors import PrepareError
from ..outputs.shards import MANIFEST

CHECKPOINT = "checkpoint.pt"
CONFIG = "config.json"
LOG = "log.csv"
LOCK = ".lock"  # held while a training writes the folder
PLOT = "loss.png"


def check_start(shards: str | Path, out: str | Path, start: str) -> None:
    """One line for an ``out`` that holds a run when ``start`` is "new" (neither --resume nor --force), a "resume"
    without a checkpoint, or ``shards`` without a shard manifest (a WORK given for its shards)."""
    shards, out = Path(shards), Path(out)
    if start == "new" and (out / CHECKPOINT).exists():
        raise PrepareError(out, f"already holds a run ({CHECKPOINT}); --resume continues it, --force starts it "
                                "again from scratch (or give another --out)")
    if start == "resume" and not (out / CHECKPOINT).exists():
        raise PrepareError(out / CHECKPOINT, "no checkpoint to resume from")
    if not (shards / MANIFEST).is_file():
        if (shards / "shards" / MANIFEST).is_file():
            raise PrepareError(shards / MANIFEST, f"no shard manifest; did you mean {shards / 'shards'}?")
        raise PrepareError(shards / MANIFEST, "no shard manifest; run `prepare shard` first")
