"""Benchmark of the preparation pipeline on a larger generated sample (``make bench``).

Prints frames per second for each stage and the whole run at --jobs 1 and 2 and on a LocalCluster of
2 Dask workers, beside the floor of merely reading and parsing the same keypoint files and the contract
floor (that, loading every fit file and writing the shards' bytes once: what any run must do); warm (medians
of runs in alternation) and cold (after dropping the page cache, as root); the report's and the HumanML3D
export's rates beside the pipeline's; the time of a no-op rerun; and peak memory at two dataset sizes (it should not grow with
the dataset).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BUILD = ROOT / "build" / "bench"
SECONDS = 30.0  # Charades videos last 30 s on average
REPEATS = 3
PREPARATION = ("index", "extract", "filter", "shard")  # the whole run; the report is timed on its own


def to_make(raw: Path, what: str) -> bool:
    """Whether the generated raw folder ``raw`` must be made (it was not completed before): then it is emptied
    and the making is said. The maker touches ``raw/.complete`` when done."""
    if (raw / ".complete").exists():
        return False
    shutil.rmtree(raw, ignore_errors=True)
    print(f"{what} {raw} ...", file=sys.stderr)
    return True


def raw_dataset(videos: int) -> Path:
    raw = BUILD / f"raw-{videos}"
    if to_make(raw, f"writing a {videos}-video sample to"):
        from prepare import sample
        sample.write("charades", raw, videos=videos, seconds=SECONDS, jobs=os.cpu_count() or 1)
        (raw / ".complete").touch()
    return raw


def parse_floor(raw: Path, folders: list[Path] | None = None) -> tuple[int, float]:
    """The frames and seconds of reading and parsing every keypoint file (of ``folders``, by default all the
    videos'), nothing else (one core, one file at a time)."""
    import numpy as np
    import simdjson

    parser = simdjson.Parser()
    frames, started = 0, time.perf_counter()
    for folder in folders if folders is not None else sorted((raw / "openpose").iterdir()):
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


def floor_scaling(raw: Path) -> float:
    """How many times as fast the read + parse floor is when two processes share the videos as when one reads
    them all: what a second job can give work that reads the keypoint files, on this machine, now (a virtual
    machine's system calls may not scale with its cores)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    folders = sorted((raw / "openpose").iterdir())
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("fork")) as pool:
        list(pool.map(abs, [1, 2]))  # both workers started
        one = parse_floor(raw, folders)[1]
        started = time.perf_counter()
        list(pool.map(parse_floor, [raw, raw], [folders[0::2], folders[1::2]]))
        return one / (time.perf_counter() - started)


def contract_floor(raw: Path, shard_bytes: int) -> tuple[int, dict[str, float]]:
    """The seconds of what any run must do, one core, by part: parse every keypoint file (as ``parse_floor``),
    load every fit file (through the restricted unpickler, as the tool must) and write the shards' bytes once."""
    from prepare.formats import pickles

    frames, parsing = parse_floor(raw)
    started = time.perf_counter()
    for path in sorted((raw / "vibe").glob("*/*.pkl")):
        pickles.load(path)
    loading = time.perf_counter() - started
    started = time.perf_counter()
    target = BUILD / "floor.bin"
    block = os.urandom(1 << 22)
    with open(target, "wb") as out:
        for _ in range(shard_bytes // len(block)):
            out.write(block)
        out.write(block[:shard_bytes % len(block)])
    target.unlink()
    return frames, {"parse": parsing, "fits": loading, "write": time.perf_counter() - started}


def cannot_drop_caches() -> str | None:
    """Why the page cache cannot be dropped here (cold runs are then skipped), or None."""
    if os.geteuid() != 0:
        return "dropping the page cache needs root"
    if not os.access("/proc/sys/vm/drop_caches", os.W_OK):
        return "/proc/sys/vm/drop_caches is not writable here"
    return None


def drop_caches() -> None:
    """Empty the page cache, so that the next reads come from the disk (root only; the whole machine's)."""
    os.sync()
    Path("/proc/sys/vm/drop_caches").write_text("3\n")


def child(raw: str, work: str, jobs: int, scheduler: str, cold: bool) -> None:
    """Run the pipeline in this process and print stage timings and peak memory as JSON."""
    from prepare.core import executor
    from prepare.pipeline import STAGES, Context, parameters, run

    for stage in STAGES:  # imports are not the stages' work
        stage.load()
    ctx = Context(Path(work), parameters(), jobs, handoff={})  # as `prepare run`: extract hands the filter its rows
    timings = {}
    with executor.backend(scheduler or None, jobs, [work, raw]) as cluster:
        ctx.backend = cluster
        if scheduler:
            started = time.perf_counter()
            executor.run(abs, [-1], jobs, "start", on=cluster)  # start the cluster and check the shared folders
            timings["cluster_start"] = time.perf_counter() - started
        if cold:
            drop_caches()
        for stage in STAGES:
            t = time.perf_counter()
            run(ctx, stage.name, "charades", raw) if stage.name == "index" else run(ctx, stage.name)
            timings[stage.name] = time.perf_counter() - t
            if stage.name == PREPARATION[-1]:  # the pool's workers' seconds on the run's items (not the report's)
                busy = getattr(cluster, "busy_s", None)
    timings["run"] = sum(timings[s] for s in PREPARATION)
    if jobs == 1 and not scheduler and not cold:  # the export's figure is the warm one-process run's
        from prepare.outputs import humanml3d_dataset

        t = time.perf_counter()
        humanml3d_dataset.export(Path(work) / "shards", Path(work) / "humanml3d", say=lambda _: None)
        timings["export"] = time.perf_counter() - t
    frames = json.loads((Path(work) / "shards" / "manifest.json").read_text())["totals"]["frames_in"]
    shard_bytes = sum(p.stat().st_size for p in (Path(work) / "shards").glob("*.h5"))
    peak = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    print(json.dumps({"timings": timings, "frames": frames, "shard_bytes": shard_bytes, "peak_mb": peak / 1024,
                      "busy": busy}))


# Where a frame's time goes in the warm one-process run (``--profile``): each part is the time spent in one
# function, per input frame; a part is inside the stage above it (its rest is the stage's own Python).
PARTS = (
    ("index", None),
    ("  fingerprints: a stat per keypoint file", "prepare.core.manifest:folder_stamp"),
    ("extract", None),
    ("  list the keypoint files", "prepare.formats.openpose:list_frames"),
    ("  read them: open, read, close, parse", "prepare.formats.openpose:read_frames"),
    ("  load the fit file", "prepare.formats.kinds:_subject"),
    ("  match the person to the fit", "prepare.rules.quality:best_person"),
    ("  motion scores", "prepare.rules.scores:frame_scores"),
    ("  write the extract file (HDF5)", "prepare.pipeline.extract_file:write"),
    ("  judge the frames (the filter's rows)", "prepare.pipeline.selection:filter_frames"),
    ("filter", None),
    ("shard", None),
    ("  read the extract files", "prepare.pipeline.extract_file:ExtractFile.__getitem__"),
    ("  sequences: place, resample", "prepare.pipeline.shard:_sequence"),
    ("  motion figures (the rate check)", "prepare.rules.scores:motion"),
    ("  lay out the shards (their HDF5 tables)", "prepare.outputs.shards:lay_out"),
    ("  write the frames into them", "prepare.outputs.shards:Slot.fill"),
    ("  checksums of the shards (sha256)", "prepare.core.manifest:sha256_file"),
)


def timed_parts() -> dict[str, float]:
    """Wrap each part's function so that the seconds spent in it add up, by its label."""
    import importlib

    spent = dict.fromkeys(label for label, where in PARTS if where)
    for label, where in PARTS:
        if where is None:
            continue
        module, name = where.split(":")
        owner = importlib.import_module(module)
        *path, attribute = name.split(".")
        for part in path:
            owner = getattr(owner, part)
        inner = getattr(owner, attribute)

        def timed(*args, _inner=inner, _label=label, **kwargs):
            started = time.perf_counter()
            try:
                return _inner(*args, **kwargs)
            finally:
                spent[_label] += time.perf_counter() - started

        spent[label] = 0.0
        setattr(owner, attribute, timed)
    return spent


def profile(raw: Path) -> None:
    """Print where a frame's time goes, stage by stage, in one warm one-process run (as ``child`` runs it)."""
    from prepare.pipeline import STAGES, Context, parameters, run

    for stage in STAGES:
        stage.load()
    spent = timed_parts()
    work = BUILD / f"work-{raw.name}-profile"
    shutil.rmtree(work, ignore_errors=True)
    ctx = Context(work, parameters(), 1, handoff={})
    for stage in PREPARATION:
        started = time.perf_counter()
        run(ctx, stage, "charades", raw) if stage == "index" else run(ctx, stage)
        spent[stage] = time.perf_counter() - started
    frames = json.loads((work / "shards" / "manifest.json").read_text())["totals"]["frames_in"]
    print(f"\nwhere a frame's time goes (one warm run, jobs 1, {frames:,} frames; microseconds a frame):")
    for label, _ in PARTS:
        print(f"{label:<44}{1e6 * spent[label] / frames:>8.1f}")
    print(f"{'whole run':<44}{1e6 * sum(spent[s] for s in PREPARATION) / frames:>8.1f}")


def measure(raw: Path, jobs: int, scheduler: str = "", cold: bool = False) -> dict:
    work = BUILD / f"work-{raw.name}-j{jobs}{'-' + scheduler if scheduler else ''}"
    shutil.rmtree(work, ignore_errors=True)
    subprocess.run(["sync"], check=False)
    started = time.perf_counter()
    done = subprocess.run([sys.executable, __file__, "--child", str(raw), str(work), str(jobs), scheduler or "-",
                           "cold" if cold else "warm"], capture_output=True, text=True, check=True)
    result = json.loads(done.stdout.strip().splitlines()[-1])
    result["process"] = time.perf_counter() - started - result["timings"].get("export", 0.0)  # as `prepare run`
    started = time.perf_counter()
    subprocess.run([str(ROOT / ".venv" / "bin" / "prepare"), "run", "--dataset", "charades", "--raw", str(raw),
                    "--work", str(work), "--jobs", str(jobs), *(["--scheduler", scheduler] if scheduler else [])],
                   capture_output=True, check=True)
    result["noop"] = time.perf_counter() - started
    return result


def median(values: list[float]) -> float:
    return statistics.median(values)


def typical(trials: list[dict]) -> dict:
    """Per stage the median of the trials (peak memory: the largest)."""
    out = dict(trials[0])
    out["timings"] = {k: median([t["timings"][k] for t in trials]) for k in trials[0]["timings"]}
    for key in ("process", "noop"):
        out[key] = median([t[key] for t in trials])
    out["peak_mb"] = max(t["peak_mb"] for t in trials)
    return out


def interval(ratios: list[float], unit: str = " x", digits: int = 2) -> str:
    """Ratios measured round by round, as their mean and the half-width of its Student-t 95 % interval, and each."""
    from prepare.rtvae.metrics import summarise

    mean, half = summarise(ratios)
    return f"{mean:.{digits}f}{unit} ± {half:.{digits}f} (runs: {', '.join(f'{r:.{digits}f}' for r in ratios)})"


CONFIGS = {"jobs 1": (1, ""), "jobs 2": (2, ""), "dask 2": (2, "local")}  # dask 2: a LocalCluster of 2 workers


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--videos", type=int, default=126, help="videos in the large sample (30 s each)")
    parser.add_argument("--repeats", type=int, default=REPEATS, help="warm runs of each configuration")
    parser.add_argument("--profile", action="store_true",
                        help="only print where a frame's time goes, stage by stage, in one warm jobs-1 run")
    parser.add_argument("--child", nargs=5, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        raw, work, jobs, scheduler, cold = args.child
        child(raw, work, int(jobs), "" if scheduler == "-" else scheduler, cold == "cold")
        return
    if args.profile:
        large = raw_dataset(args.videos)
        parse_floor(large)  # the keypoint files in the page cache, as for the warm runs
        profile(large)
        return
    large, small = raw_dataset(args.videos), raw_dataset(max(7, args.videos // 4))
    load_before = os.getloadavg()
    parse_floor(large)  # not counted: the warm runs should find the keypoint files in the page cache
    # The machine may be shared: the configurations run in alternation, and each figure is a median.
    floors, scaling, contract, floor_parts, trials = [], [], [], [], {name: [] for name in CONFIGS}
    for _ in range(args.repeats):
        frames_read, seconds = parse_floor(large)
        floors.append(frames_read / seconds)
        scaling.append(floor_scaling(large))
        for name, (jobs, scheduler) in CONFIGS.items():
            trials[name].append(measure(large, jobs, scheduler))
        frames_read, parts = contract_floor(large, trials["jobs 1"][-1]["shard_bytes"])
        contract.append(frames_read / sum(parts.values()))
        floor_parts.append({k: v / frames_read for k, v in parts.items()})
    runs = {name: typical(found) for name, found in trials.items()}
    no_cold = cannot_drop_caches()
    cold, cold_floor = {}, None
    if no_cold is None:
        drop_caches()
        frames_read, seconds = parse_floor(large)
        cold_floor = frames_read / seconds
        cold = {name: measure(large, jobs, scheduler, cold=True) for name, (jobs, scheduler) in CONFIGS.items()}
    small_run = measure(small, 1)
    load_after = os.getloadavg()
    floor = median(floors)
    frames = runs["jobs 1"]["frames"]

    print(f"\nprepare benchmark: {frames:,} frames in {args.videos} videos of {SECONDS:.0f} s ({os.cpu_count()} cores; "
          f"load average {load_before[0]:.1f} before, {load_after[0]:.1f} after)")
    print(f"warm: median of {args.repeats} runs of each, in alternation; read + parse floor (one core): "
          f"{floor:,.0f} frames/s (runs: {', '.join(f'{f:,.0f}' for f in floors)})")
    print(f"cold: one run each after dropping the page cache; floor {cold_floor:,.0f} frames/s" if cold_floor
          else f"cold: skipped ({no_cold})")
    names = list(CONFIGS)

    def scaling_of(stage: str) -> list[float]:  # jobs 2 over jobs 1, round by round
        return [a["timings"][stage] / b["timings"][stage] for a, b in zip(trials["jobs 1"], trials["jobs 2"])]

    header = "".join(f"{n + ' warm':>14}" for n in names) + "".join(f"{n + ' cold':>14}" for n in names if cold)
    print(f"\n{'frames/s':<10}{header}{'2/1 warm':>10}")
    print(f"{'floor':<10}{floor:>14,.0f}{'':>28}" + (f"{cold_floor:>14,.0f}" if cold else ""))
    for stage in (*PREPARATION, "run", "report"):
        warm = [frames / runs[n]["timings"][stage] for n in names]
        chilled = [frames / cold[n]["timings"][stage] for n in names] if cold else []
        pairs = median(scaling_of(stage))
        print(f"{stage:<10}" + "".join(f"{v:>14,.0f}" for v in [*warm, *chilled]) + f"{pairs:>9.2f}x")
    whole = frames / runs["jobs 1"]["timings"]["run"]
    must = median(contract)
    print(f"\ncontract floor (one core: parse every keypoint file, load every fit file, write the shard bytes once): "
          f"{must:,.0f} frames/s (runs: {', '.join(f'{f:,.0f}' for f in contract)})")
    print(f"whole run (index to shard), jobs 1: {whole:,.0f} frames/s = {whole / must:.2f} x the contract floor "
          f"({whole / floor:.2f} x the read + parse floor)")
    scaled = scaling_of("run")
    print(f"whole run, jobs 2 / jobs 1: {interval(scaled)}; the read + parse floor shared by 2 processes in the same "
          f"rounds: {interval(scaling)}, what a second job gives work that reads the keypoint files on this machine "
          f"now; the run's over the floor's, round by round: {interval([r / f for r, f in zip(scaled, scaling)])}")
    share = [t["busy"] / (2 * t["timings"]["run"]) for t in trials["jobs 2"]]
    took = [b["busy"] / a["timings"]["run"] for a, b in zip(trials["jobs 1"], trials["jobs 2"])]
    print(f"jobs 2 / jobs 1 = 2 x busy / slower: its workers were busy on items {interval(share, '', 3)} of the two "
          f"cores' time (busy; the rest: the run's serial parts), their time on them summed {interval(took, ' x', 3)} "
          f"the jobs 1 run's (slower; above 1: the same work takes longer with two processes at once)")
    per_frame = {k: 1e6 * median([p[k] for p in floor_parts]) for k in floor_parts[0]}
    stages = {s: 1e6 * runs["jobs 1"]["timings"][s] / frames for s in PREPARATION}
    print("microseconds a frame, jobs 1: " + ", ".join(f"{s} {v:.1f}" for s, v in stages.items()) +
          f" (whole {sum(stages.values()):.1f}); the contract floor's parse {per_frame['parse']:.1f}, fits "
          f"{per_frame['fits']:.1f}, write {per_frame['write']:.1f} (whole {sum(per_frame.values()):.1f})")
    if cold:
        for stage in ("extract", "run"):
            rate = frames / cold["jobs 1"]["timings"][stage]
            what = "whole run" if stage == "run" else stage
            print(f"cold {what}, jobs 1: {rate:,.0f} frames/s = {rate / cold_floor:.2f} x the cold floor (which reads "
                  f"one file at a time): {cold_floor / rate:.2f} x its time")
    for n in names:
        report = frames / runs[n]["timings"]["report"]
        print(f"report, {n}: {report:,.0f} frames/s = {report / (frames / runs[n]['timings']['run']):.2f} x the "
              f"whole run's")
    export = frames / runs["jobs 1"]["timings"]["export"]
    print(f"export --format humanml3d (one process; per input frame, as the stages): {export:,.0f} frames/s = "
          f"{export / whole:.2f} x the whole run's (jobs 1)")
    print(f"LocalCluster of 2 workers: {runs['dask 2']['timings']['cluster_start']:.2f} s to start (not in the stages)")
    print("whole process (startup and report included): " +
          ", ".join(f"{n} {runs[n]['process']:.2f} s" for n in names))
    print("no-op rerun (whole process): " + ", ".join(f"{n} {runs[n]['noop']:.2f} s" for n in names))
    print(f"peak memory, jobs 1: {small_run['peak_mb']:.0f} MB at {small_run['frames']:,} frames, "
          f"{runs['jobs 1']['peak_mb']:.0f} MB at {frames:,} frames (jobs 2: {runs['jobs 2']['peak_mb']:.0f} MB per "
          "process)")


if __name__ == "__main__":
    main()
