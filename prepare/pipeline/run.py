"""Every stage in order: index -> extract -> filter -> shard -> report."""

from __future__ import annotations

import time

from . import Context, StageResult, extract, filter as filter_stage, index, report, shard

STAGES = {"index": index, "extract": extract, "filter": filter_stage, "shard": shard, "report": report}


def run_all(ctx: Context, dataset: str, raw) -> list[StageResult]:
    results = []
    for name, module in STAGES.items():
        started = time.perf_counter()
        result = module.run(ctx, dataset, raw) if name == "index" else module.run(ctx)
        seconds = time.perf_counter() - started
        ctx.say(f"{name:8s} {'up to date' if result.skipped else 'done'} ({seconds:.2f} s) {_counts(result)}")
        results.append(result)
    return results


def _counts(result: StageResult) -> str:
    counts = result.manifest.get("counts", {})
    return ", ".join(f"{k} {v}" for k, v in counts.items() if isinstance(v, int))
