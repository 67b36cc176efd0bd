"""Benchmark of the preparation pipeline on a larger generated sample (``make bench``).

Prints frames per second for extract, filter, shard and the whole run at --jobs 1 and 2, beside the
floor of merely reading and parsing the same keypoint files, the time of a no-op rerun, and peak
memory at two dataset sizes (it should not grow with the dataset).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BUILD = ROOT / "build" / "bench"
SECONDS = 30.0  # Charades videos last 30 s on average
REPEATS = 3
PREPARATION = ("index", "extract", "filter", "shard")  # the whole run; the report is timed on its own


def raw_dataset(videos: int) -> Path:
    raw = BUILD / f"raw-{videos}"
    if not (raw / ".complete").exists():
        from prepare import sample
        shutil.rmtree(raw, ignore_errors=True)
        print(f"writing a {videos}-video sample to {raw} ...", file=sys.stderr)
        sample.write("charades", raw, videos=videos, seconds=SECONDS, jobs=os.cpu_count() or 1)
        (raw / ".complete").touch()
    return raw


def parse_floor(raw: Path) -> tuple[int, float]:
    """Frames per second of reading and parsing every keypoint file, nothing else (one core)."""
    import numpy as np
    import simdjson

    parser = simdjson.Parser()
    frames, started = 0, time.perf_counter()
    for folder in sorted((raw / "openpose").iterdir()):
        with os.scandir(folder) as entries:
            for entry in entries:
                fd = os.open(entry.path, os.O_RDONLY)
                data = os.read(fd, 1 << 16)
                os.close(fd)
                try:
                    doc = parser.parse(data)
                    for person in doc["people"]:
                        np.frombuffer(person["pose_keypoints_2d"].as_buffer(of_type="d"), np.float64)
                    del doc, person
                except (ValueError, RuntimeError, KeyError, NameError):
                    pass
                frames += 1
    return frames, time.perf_counter() - started


def child(raw: str, work: str, jobs: int) -> None:
    """Run the pipeline in this process and print stage timings and peak memory as JSON."""
    from prepare.pipeline import STAGES, Context, parameters, run

    ctx = Context(Path(work), parameters(), jobs)
    timings = {}
    for stage in STAGES:
        t = time.perf_counter()
        run(ctx, stage.name, "charades", raw) if stage.name == "index" else run(ctx, stage.name)
        timings[stage.name] = time.perf_counter() - t
    timings["run"] = sum(timings[s] for s in PREPARATION)
    frames = json.loads((Path(work) / "shards" / "manifest.json").read_text())["totals"]["frames_in"]
    peak = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    print(json.dumps({"timings": timings, "frames": frames, "peak_mb": peak / 1024}))


def measure(raw: Path, jobs: int) -> dict:
    work = BUILD / f"work-{raw.name}-j{jobs}"
    shutil.rmtree(work, ignore_errors=True)
    subprocess.run(["sync"], check=False)
    started = time.perf_counter()
    done = subprocess.run([sys.executable, __file__, "--child", str(raw), str(work), str(jobs)],
                          capture_output=True, text=True, check=True)
    result = json.loads(done.stdout.strip().splitlines()[-1])
    result["process"] = time.perf_counter() - started
    started = time.perf_counter()
    subprocess.run([str(ROOT / ".venv" / "bin" / "prepare"), "run", "--dataset", "charades", "--raw", str(raw),
                    "--work", str(work), "--jobs", str(jobs)], capture_output=True, check=True)
    result["noop"] = time.perf_counter() - started
    return result


def best(trials: list[dict]) -> dict:
    """Per stage the fastest of the trials (peak memory: the largest)."""
    out = dict(trials[0])
    out["timings"] = {k: min(t["timings"][k] for t in trials) for k in trials[0]["timings"]}
    for key in ("process", "noop"):
        out[key] = min(t[key] for t in trials)
    out["peak_mb"] = max(t["peak_mb"] for t in trials)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--videos", type=int, default=126, help="videos in the large sample (30 s each)")
    parser.add_argument("--child", nargs=3, metavar=("RAW", "WORK", "JOBS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child[0], args.child[1], int(args.child[2]))
        return
    large, small = raw_dataset(args.videos), raw_dataset(max(7, args.videos // 4))
    # The machine is noisy: every figure is the best of REPEATS runs, taken in alternation.
    floors, trials = [], {1: [], 2: []}
    for _ in range(REPEATS):
        frames_read, seconds = parse_floor(large)
        floors.append(frames_read / seconds)
        for jobs in (1, 2):
            trials[jobs].append(measure(large, jobs))
    floor = max(floors)
    runs = {jobs: best(trials[jobs]) for jobs in (1, 2)}
    small_run = measure(small, 1)

    frames = runs[1]["frames"]
    print(f"\nprepare benchmark: {frames:,} frames in {args.videos} videos of {SECONDS:.0f} s "
          f"({os.cpu_count()} cores)")
    print(f"best of {REPEATS} runs; read + parse floor (one core): {floor:,.0f} frames/s "
          f"(runs: {', '.join(f'{f:,.0f}' for f in floors)})\n")
    print(f"{'stage':<10}{'jobs 1 frames/s':>18}{'jobs 2 frames/s':>18}{'speed-up':>10}")
    for stage in (*PREPARATION, "run", "report"):
        one, two = (frames / runs[j]["timings"][stage] for j in (1, 2))
        print(f"{stage:<10}{one:>18,.0f}{two:>18,.0f}{two / one:>9.2f}x")
    whole = frames / runs[1]["timings"]["run"]
    print(f"\nwhole run (index to shard), one core: {whole:,.0f} frames/s = {whole / floor:.2f} x the read + parse floor")
    print(f"whole process (startup and report included): jobs 1 {runs[1]['process']:.2f} s, "
          f"jobs 2 {runs[2]['process']:.2f} s")
    print(f"no-op rerun (whole process): jobs 1 {runs[1]['noop']:.2f} s, jobs 2 {runs[2]['noop']:.2f} s")
    print(f"peak memory, jobs 1: {small_run['peak_mb']:.0f} MB at {small_run['frames']:,} frames, "
          f"{runs[1]['peak_mb']:.0f} MB at {frames:,} frames (jobs 2: {runs[2]['peak_mb']:.0f} MB per process)")


if __name__ == "__main__":
    main()
