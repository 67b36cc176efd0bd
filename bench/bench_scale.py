"""Scale benchmark (``make bench-scale``): prepare a synthetic raw dataset of up to 1,000,000 frames.

The dataset is the bench's sample of 126 thirty-second videos, repeated under new video ids as hard
links, so that the disk holds one copy of the raw files whatever the size (the runs are warm). As many
frames as the disk allows, up to ``--frames``: the work folder needs about 2 kB a frame. It is prepared
(index to shard) at --jobs 1 and 2 and, for the memory, at half the size; printed: frames/s, the peak
memory of the main process and of the largest worker at both sizes (it should not grow with the dataset),
the time 8M frames would take at 1, 2 and 16 workers, and WORK's size per stage at the full size.

Then a Charades-sized index: the full real Charades CSVs (9,848 annotated videos; ``--charades-csvs``)
beside the bench sample's videos, prepared to the report: each absent video is one rejection, and what
that costs is printed: the time and WORK's size per stage, and the report's index (its size, and the
time headless Chromium takes to load it, where Chromium is installed).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_prepare import BUILD, PREPARATION, parse_floor, raw_dataset, to_make  # noqa: E402

WORK_BYTES_PER_FRAME = 2000  # extract files, shards, filter tables
TARGET = 8_000_000
CHARADES_CSVS = Path(__file__).resolve().parents[2] / "shared" / "samples" / "real" / "charades"


def _ids(csv_path: Path) -> list[dict]:
    with open(csv_path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def scaled_raw(base: Path, copies: int) -> Path:
    """``copies`` of ``base``'s videos under new ids, as hard links (annotations rewritten)."""
    raw = BUILD / f"scale-{copies}"
    if not to_make(raw, f"linking {copies} copies of {base} into"):
        return raw
    for name in ("Charades_v1_classes.txt",):
        (raw / name).parent.mkdir(parents=True, exist_ok=True)
        os.link(base / name, raw / name)
    for folder in ("Charades_v1_480", "openpose", "vibe"):
        (raw / folder).mkdir(parents=True, exist_ok=True)
    for split in ("train", "test"):
        rows = _ids(base / f"Charades_v1_{split}.csv")
        out = []
        for copy in range(copies):
            for row in rows:
                video = row["id"]
                new = f"{video}R{copy:05d}"
                out.append({**row, "id": new})
                if (base / "Charades_v1_480" / f"{video}.mp4").exists():
                    os.link(base / "Charades_v1_480" / f"{video}.mp4", raw / "Charades_v1_480" / f"{new}.mp4")
                if (base / "vibe" / video).is_dir():
                    (raw / "vibe" / new).mkdir()
                    for name in os.listdir(base / "vibe" / video):
                        os.link(base / "vibe" / video / name, raw / "vibe" / new / name)
                if (base / "openpose" / video).is_dir():
                    (raw / "openpose" / new).mkdir()
                    for name in os.listdir(base / "openpose" / video):
                        os.link(base / "openpose" / video / name, raw / "openpose" / new / name)
        with open(raw / f"Charades_v1_{split}.csv", "w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(out)
    (raw / ".complete").touch()
    return raw


def charades_sized(base: Path, csvs: Path) -> Path:
    """``base``'s videos (hard links) with the full real Charades CSVs appended to its annotations."""
    raw = BUILD / f"charades-sized-{base.name}"
    if not to_make(raw, f"linking {base} beside the annotations of {csvs} into"):
        return raw
    shutil.copytree(base, raw, copy_function=os.link, ignore=shutil.ignore_patterns(".complete"))
    for split in ("train", "test"):
        rows = (csvs / f"Charades_v1_{split}.csv").read_text(encoding="utf-8").splitlines(keepends=True)[1:]
        target = raw / f"Charades_v1_{split}.csv"
        text = target.read_text(encoding="utf-8")
        target.unlink()  # a hard link to base's file: written anew, not through the link
        target.write_text(text + "".join(rows), encoding="utf-8")
    (raw / ".complete").touch()
    return raw


def stage_sizes(work: Path) -> dict[str, int]:
    """Bytes per stage folder of WORK (a link to a generation: the generation's)."""
    from prepare.pipeline import STAGES

    return {stage.folder: sum(p.stat().st_size for p in (work / stage.folder).resolve().rglob("*") if p.is_file())
            for stage in STAGES if (work / stage.folder).exists()}


def sizes_line(sizes: dict[str, int]) -> str:
    beyond = sum(sizes.values()) - sizes["shards"] - sizes["extract"]
    return (f"WORK {sum(sizes.values()) / 1e6:,.1f} MB: " + ", ".join(f"{k} {v / 1e6:,.1f} MB" for k, v in sizes.items())
            + f"; beyond the shards and the extract files: {beyond / 1e6:,.1f} MB = {beyond / sizes['shards']:.1%} "
            f"of the shards (extract files: {sizes['extract'] / sizes['shards']:.2f} x the shards)")


def chromium_load(page: Path) -> float | None:
    """Seconds headless Chromium takes to load ``page`` and give its DOM, or None without Chromium."""
    found = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
    if found is None:
        return None
    started = time.perf_counter()
    subprocess.run([found, "--headless", "--no-sandbox", "--disable-gpu", "--dump-dom", page.resolve().as_uri()],
                   capture_output=True, check=True, timeout=600)
    return time.perf_counter() - started


def child(raw: str, work: str, jobs: int, until: int = len(PREPARATION)) -> None:
    """Prepare RAW into WORK (index to shard, or to ``until`` stages) in this process; print timings, peak
    memory and WORK's size per stage as JSON."""
    from prepare.core import executor
    from prepare.pipeline import STAGES, Context, parameters, run

    ctx = Context(Path(work), parameters(), jobs)
    stages = {}
    with executor.backend(None, jobs) as pool:  # one pool for every stage, as a command has
        ctx.backend = pool
        for stage in STAGES[:until]:
            started = time.perf_counter()
            run(ctx, stage.name, "charades", raw) if stage.name == "index" else run(ctx, stage.name)
            stages[stage.name] = time.perf_counter() - started
    seconds = sum(stages[s] for s in PREPARATION)
    frames = json.loads((Path(work) / "shards" / "manifest.json").read_text())["totals"]["frames_in"]
    print(json.dumps({"seconds": seconds, "stages": stages, "frames": frames, "sizes": stage_sizes(Path(work)),
                      "main_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      "worker_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}))


def measure(raw: Path, jobs: int, until: int = len(PREPARATION), keep: bool = False) -> dict:
    work = BUILD / f"work-{raw.name}-j{jobs}"
    shutil.rmtree(work, ignore_errors=True)
    done = subprocess.run([sys.executable, __file__, "--child", str(raw), str(work), str(jobs), str(until)],
                          capture_output=True, text=True, check=True)
    result = json.loads(done.stdout.strip().splitlines()[-1])
    if keep:
        result["work"] = str(work)
    else:
        shutil.rmtree(work, ignore_errors=True)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=1_000_000, help="frames wanted (at most; the disk decides)")
    parser.add_argument("--charades-csvs", type=Path, default=CHARADES_CSVS,
                        help="a folder with the full Charades_v1_train.csv and _test.csv (the Charades-sized index)")
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child[0], args.child[1], int(args.child[2]), int(args.child[3]))
        return
    base = raw_dataset(126)
    base_frames = sum(len(os.listdir(base / "openpose" / v)) for v in os.listdir(base / "openpose"))
    BUILD.mkdir(parents=True, exist_ok=True)
    free = shutil.disk_usage(BUILD).free
    allowed = int(free / 4 / WORK_BYTES_PER_FRAME)  # one work folder at a time, and three quarters left free
    frames = min(args.frames, allowed)
    copies = max(2, math.ceil(frames / base_frames))
    copies -= copies % 2  # the half size is half the copies
    print(f"{free / 1e9:.0f} GB free in {BUILD}: at most {allowed:,} frames there; preparing "
          f"{copies * base_frames:,} frames ({copies} copies of {base_frames:,})", file=sys.stderr)
    full, half = scaled_raw(base, copies), scaled_raw(base, copies // 2)
    print("reading the keypoint files once, so that every run finds them in the page cache ...", file=sys.stderr)
    parse_floor(full)
    one, two, small = measure(full, 1), measure(full, 2), measure(half, 1)

    rate = {1: one["frames"] / one["seconds"], 2: two["frames"] / two["seconds"]}
    serial = max(0.0, min(1.0, 2 * two["seconds"] / one["seconds"] - 1))  # t2 / t1 = s + (1 - s) / 2
    at16 = TARGET / rate[1] * (serial + (1 - serial) / 16)
    print(f"\nprepare at scale: {one['frames']:,} frames ({copies} copies of the bench sample, hard links; "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f})")
    print(f"jobs 1: {rate[1]:,.0f} frames/s ({one['seconds']:.1f} s); jobs 2: {rate[2]:,.0f} frames/s "
          f"({two['seconds']:.1f} s), {rate[2] / rate[1]:.2f}x")
    print("per stage, frames/s at jobs 1 and 2: " + "; ".join(
        f"{name} {one['frames'] / one['stages'][name]:,.0f} and {two['frames'] / two['stages'][name]:,.0f} "
        f"({one['stages'][name] / two['stages'][name]:.2f}x)" for name in PREPARATION))
    print(f"peak memory at {small['frames']:,} frames: main {small['main_mb']:.0f} MB; at {one['frames']:,} frames: "
          f"main {one['main_mb']:.0f} MB (jobs 2: main {two['main_mb']:.0f} MB, largest worker "
          f"{two['worker_mb']:.0f} MB)")
    print(f"8M frames: jobs 1 {TARGET / rate[1] / 60:.1f} min, jobs 2 {TARGET / rate[2] / 60:.1f} min, 16 workers "
          f"about {at16 / 60:.1f} min (Amdahl's law with the serial share {serial:.2f} that jobs 1 and 2 imply)")
    print(f"at {one['frames']:,} frames, {sizes_line(one['sizes'])}")
    if not (args.charades_csvs / "Charades_v1_train.csv").exists():
        print(f"Charades-sized index: skipped (no Charades_v1_train.csv in {args.charades_csvs}; --charades-csvs)")
        return
    sized = measure(charades_sized(base, args.charades_csvs), 2, until=len(PREPARATION) + 1, keep=True)
    work = Path(sized.pop("work"))
    index = work / "reports" / "index.html"
    with open(work / "index" / "videos.csv", encoding="utf-8") as f:
        annotated = sum(1 for _ in f) - 1
    loaded = chromium_load(index)
    print(f"\nCharades-sized index: {annotated:,} annotated videos, {sized['frames']:,} frames of them in RAW "
          f"(jobs 2): " + ", ".join(f"{k} {v:.1f} s" for k, v in sized["stages"].items()))
    print(f"{sizes_line(sized['sizes'])}; frames.csv {(work / 'filter' / 'frames.csv').stat().st_size / 1e6:.1f} MB, "
          f"the report's index {index.stat().st_size / 1e6:.1f} MB, "
          + (f"loaded by headless Chromium in {loaded:.1f} s" if loaded is not None else "no Chromium to load it"))
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
