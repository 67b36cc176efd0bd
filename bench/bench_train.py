"""Benchmark of the trainer (``make bench-train``): RTVAE-Multi beside ACTOR-Multi.

Generation time and peak memory at 100 to 100,000 frames (each measurement in a fresh process; the
memory is the growth of the peak resident set, or of CUDA's peak allocation, over the loaded model),
and training throughput in sequences per second. RTVAE generates recurrently, chunk by chunk, so its
memory should stay flat and its time grow linearly; ACTOR-Multi attends over all frames at once.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FRAMES = (100, 1_000, 10_000, 100_000)
TIME_LIMIT_S = 240  # a run predicted to take longer than this is reported as impractical


def _model(name: str, shards: Path, device: str):
    import torch

    from prepare.rtvae.data import MotionDataset
    from prepare.rtvae.model import ModelConfig, build
    from prepare.rtvae.train import configs

    values, _ = configs(name)
    data = MotionDataset(shards, "train", values["num_frames"])
    torch.manual_seed(0)
    return build(ModelConfig(**{**values, "pose_dim": data.pose_dim, "num_classes": len(data.classes)})).to(device).eval()


def child_generate(name: str, frames: int, shards: Path, device: str) -> dict:
    import torch

    net = _model(name, shards, device)
    labels = torch.arange(min(4, net.cfg.num_classes), device=device)
    for _ in net.generate(labels, 64):  # warm up
        pass
    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    else:
        base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    started = time.perf_counter()
    checksum = 0.0
    for block in net.generate(labels, frames, generator=torch.Generator(device=device).manual_seed(0)):
        checksum += float(block[-1, 0])  # consume each block; keep nothing
    if device == "cuda":
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated() - base
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base
    return {"seconds": time.perf_counter() - started, "peak_mb": max(0, peak) / 2 ** 20}


def throughput(name: str, shards: Path, device: str, steps: int = 30) -> float:
    """Training sequences per second (batch 16, windows of 80 frames)."""
    import numpy as np
    import torch

    from prepare.rtvae.data import MotionDataset, collate
    from prepare.rtvae.train import configs

    net = _model(name, shards, device).train()
    values, cfg = configs(name)
    data = MotionDataset(shards, "train", values["num_frames"], "multi", values["max_actions"] if name != "rtvae" else None)
    optimizer = torch.optim.AdamW(net.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(0)
    batches = [{k: v.to(device) for k, v in collate([data.item(int(i), rng) for i in rng.integers(len(data), size=16)]).items()}
               for _ in range(steps + 3)]
    for n, batch in enumerate(batches):
        if n == 3:
            if device == "cuda":
                torch.cuda.synchronize()
            started = time.perf_counter()
        losses = net(batch)[1]
        loss = losses["rc"] + net.cfg.kl_weight * losses["kl"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    if device == "cuda":
        torch.cuda.synchronize()
    return steps * 16 / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--shards", type=Path, default=ROOT / "build" / "sample" / "shards")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    parser.add_argument("--child", nargs=2, metavar=("MODEL", "FRAMES"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child_generate(args.child[0], int(args.child[1]), args.shards, args.device)))
        return

    results: dict[str, dict[int, str]] = {"rtvae": {}, "actor-multi": {}}
    for name in results:
        previous = None
        power = 1 if name == "rtvae" else 2  # how its time grows with the frames
        for frames in FRAMES:
            estimate = previous and previous["seconds"] * (frames / previous["frames"]) ** power
            if estimate and estimate > TIME_LIMIT_S:
                memory = previous["peak_mb"] * (frames / previous["frames"]) ** power / 1024
                results[name][frames] = f"impractical (~{estimate:,.0f} s, ~{memory:,.0f} GB)"
                continue
            command = [sys.executable, __file__, "--child", name, str(frames), "--shards", str(args.shards),
                       "--device", args.device]
            try:
                done = subprocess.run(command, capture_output=True, text=True, timeout=TIME_LIMIT_S * 2)
            except subprocess.TimeoutExpired:
                results[name][frames] = "timed out"
                previous = {"seconds": float("inf"), "frames": frames, "peak_mb": float("inf")}
                continue
            if done.returncode != 0:
                results[name][frames] = "failed: " + (done.stderr.strip().splitlines() or ["?"])[-1][:60]
                previous = {"seconds": float("inf"), "frames": frames, "peak_mb": float("inf")}
                continue
            measured = json.loads(done.stdout.strip().splitlines()[-1])
            previous = {**measured, "frames": frames}
            results[name][frames] = f"{measured['seconds']:9.3f} s {measured['peak_mb']:8.1f} MB"
            print(f"{name:12s} {frames:>7,} frames: {results[name][frames]}", file=sys.stderr)

    print(f"\ngeneration on {args.device} (time, peak memory growth over the loaded model)")
    print(f"{'frames':>8}  {'RTVAE-Multi':<28}{'ACTOR-Multi':<28}")
    for frames in FRAMES:
        print(f"{frames:>8,}  {results['rtvae'][frames]:<28}{results['actor-multi'][frames]:<28}")
    print("\ntraining throughput (batch 16, 80-frame windows):")
    for name in results:
        print(f"  {name:12s} {throughput(name, args.shards, args.device):8.1f} sequences/s")


if __name__ == "__main__":
    main()
