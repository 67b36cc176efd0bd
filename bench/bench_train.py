"""Benchmark of the trainer (``make bench-train``): RTVAE-Multi beside ACTOR-Multi.

Generation time and peak memory at 100 to 100,000 frames (each measurement in a fresh process; the
memory is the growth of the peak resident set, or of CUDA's peak allocation, over the loaded model),
and training throughput in sequences per second. RTVAE generates recurrently, chunk by chunk, so its
memory should stay flat and its time grow linearly; ACTOR-Multi attends over all frames at once. Then
the trainer's own steps per second at ``stages/train.toml``'s sizes and the paper's cpu profile's, beside
the bound its FLOPs per step (counted by torch's FlopCounterMode) set at the measured rate of float32
matrix products.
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


def matmul_rate(threads: int, size: int = 512, repeats: int = 20) -> float:
    """FLOP/s of float32 matrix products on this machine with ``threads`` torch threads (the best of a few
    runs of ``repeats`` products of two size x size matrices): what the trainer's layers are bound by."""
    import torch

    from prepare.rtvae.train import torch_threads

    a, b = torch.randn(size, size), torch.randn(size, size)
    best = 0.0
    with torch_threads(threads), torch.no_grad():
        for _ in range(5):
            started = time.perf_counter()
            for _ in range(repeats):
                torch.mm(a, b)
            best = max(best, 2 * size ** 3 * repeats / (time.perf_counter() - started))
    return best


def step_rate(shards: Path, overrides: list[str], steps: int = 20) -> dict:
    """The trainer's own steps (its batches, losses and optimiser, with its threads) at these settings: steps/s,
    FLOPs per step as torch's FlopCounterMode counts the forward and backward pass, and the bound a step
    would take at the measured matrix-product rate."""
    import dataclasses

    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from prepare.rtvae.model import ModelConfig, build
    from prepare.rtvae.train import _batch, _gradients, configs, dataset_for, torch_threads

    values, cfg = configs("rtvae", overrides)
    data = dataset_for(shards, "train", ModelConfig(**{**values, "num_classes": 1}), dataclasses.asdict(cfg))
    torch.manual_seed(0)
    net = build(ModelConfig(**{**values, "pose_dim": data.pose_dim, "num_classes": len(data.classes)})).train()
    net.scale.fit(*data.feature_stats())
    optimizer = torch.optim.AdamW(net.parameters(), lr=cfg.lr)
    with torch_threads(cfg.threads):
        batch = _batch(data, cfg, 0, "cpu")
        with FlopCounterMode(display=False) as counter:
            _gradients(net, optimizer, batch, cfg, 0, Path("."))
        flops = counter.get_total_flops()
        for step in range(3):  # warm up
            _gradients(net, optimizer, _batch(data, cfg, step, "cpu"), cfg, step, Path("."))
            optimizer.step()
        started = time.perf_counter()
        for step in range(3, 3 + steps):
            _gradients(net, optimizer, _batch(data, cfg, step, "cpu"), cfg, step, Path("."))
            optimizer.step()
        rate = steps / (time.perf_counter() - started)
    return {"steps_per_s": rate, "flops": flops, "threads": torch.get_num_threads() if not cfg.threads else cfg.threads}


SIZES = {"stages/train.toml": [], "the paper's cpu profile": None}  # None: stages/paper.toml's trainer line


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
    if args.device == "cpu":
        bound_against(args.shards)


def bound_against(shards: Path) -> None:
    """The trainer's steps/s at the default and the paper's sizes beside the bound of its FLOPs."""
    from prepare.rtvae import paper
    from prepare.rtvae.train import configs, torch_threads

    cpu = paper.profile_settings("cpu")
    sizes = {name: overrides if overrides is not None else [*cpu["trainer"], *cpu["tuned_rtvae"]]
             for name, overrides in SIZES.items()}
    _, cfg = configs("rtvae")
    with torch_threads(cfg.threads):
        import torch
        threads = torch.get_num_threads()
    rate = matmul_rate(cfg.threads)
    print(f"\ntraining against its bound (one CPU process, {threads} torch thread(s); float32 matrix products: "
          f"{rate / 1e9:.1f} GFLOP/s measured)")
    for name, overrides in sizes.items():
        found = step_rate(shards, overrides)
        bound = rate / found["flops"]
        print(f"  {name:26s} {found['steps_per_s']:6.2f} steps/s; {found['flops'] / 1e9:6.2f} GFLOP a step "
              f"(forward and backward): bound {bound:6.1f} steps/s, so {found['steps_per_s'] / bound:.2f} x the bound")


if __name__ == "__main__":
    main()
