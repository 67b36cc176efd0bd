"""Train RTVAE-Multi or a baseline on prepare's shards, with exact resume.

The loop is written out in full. Each step's batch and random numbers are a function of (seed, step)
alone, so a run resumed from a checkpoint continues exactly as the uninterrupted run would.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .. import manifest
from .. import params as settings
from ..errors import PrepareError
from .data import MotionDataset, collate
from .model import ModelConfig, build

CHECKPOINT = "checkpoint.pt"


@dataclass
class TrainConfig:
    steps: int = 2000
    batch_size: int = 16
    lr: float = 3e-4
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    log_every: int = 50
    checkpoint_every: int = 500
    balanced: bool = True  # class-balanced windows: a class drawn uniformly, then a window around one of its actions
    span_dropout: float = 0.5  # the fraction of items whose decoder is not told the frames of each action
    classes: list = field(default_factory=list)  # train on these action codes only (empty: all) ...
    top_classes: int = 0  # ... and/or the N most frequent classes of the training split (0: all)
    threads: int = 0  # torch CPU threads; 0: 1 on machines with <= 2 cores, else torch's default


class TrainingError(PrepareError):
    pass


def configs(model: str, overrides: list[str] = (), steps: int | None = None) -> tuple[dict, TrainConfig]:
    """Model settings and the training config: stages/train.toml, then ``key=value`` overrides, checked."""
    values = {"model": model, **({} if steps is None else {"steps": steps})}
    tables = settings.load_trainer(overrides, values)
    ModelConfig(**tables["model"])  # the checks across settings (d_model by heads), before any work
    return tables["model"], TrainConfig(**tables["train"])


@contextlib.contextmanager
def torch_threads(threads: int = 0):
    """Run with ``threads`` torch CPU threads (0: 1 where there are <= 2 cores, which on a loaded 2-core
    machine ran 6x faster per step than torch's default); the previous number is restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads or (1 if (os.cpu_count() or 1) <= 2 else before))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def dataset_for(shards, split: str, model_cfg: ModelConfig, train_cfg: dict) -> MotionDataset:
    """The windows a model trains on (single- or multi-action, the lengths, the classes kept)."""
    return MotionDataset(shards, split, model_cfg.num_frames, "single" if model_cfg.single else "multi",
                         None if model_cfg.single else model_cfg.max_actions, model_cfg.min_frames,
                         train_cfg.get("classes", []), train_cfg.get("top_classes", 0))


def _batch(dataset: MotionDataset, cfg: TrainConfig, step: int, device) -> dict:
    """The batch of a step: a function of (seed, step) alone."""
    rng = np.random.default_rng([cfg.seed, step])
    batch = collate([dataset.draw(rng, cfg.balanced) for _ in range(cfg.batch_size)])
    batch["spans"] = torch.as_tensor(rng.random(cfg.batch_size) >= cfg.span_dropout)
    return {k: v.to(device) for k, v in batch.items()}


def _save(path: Path, model, optimizer, step, model_cfg, train_cfg, dataset) -> None:
    state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
             "model_config": model_cfg.as_dict(), "train_config": dataclasses.asdict(train_cfg),
             "classes": dataset.classes, "class_names": dataset.class_names, "fps": dataset.fps,
             "trained_classes": sorted({dataset.classes[label] for labels in dataset.labels for label in labels}),
             "body_model": dataset.manifest["body_model"], "data_fingerprint": dataset.manifest["fingerprint"]}
    with manifest.atomic_path(path) as tmp:
        torch.save(state, tmp)


def train(shards: str | Path, out: str | Path, model: str = "rtvae", steps: int | None = None,
          overrides: list[str] = (), device: str = "cpu", resume: bool = False,
          say: Callable[[str], None] = print) -> list[dict]:
    """Train and return the logged history [{step, loss, rc, kl}]; RUN holds config, log and checkpoint."""
    model_values, cfg = configs(model, list(overrides), steps)  # a bad setting fails before any work
    with torch_threads(cfg.threads):
        return _train(shards, Path(out), model_values, cfg, device, resume, say)


def _train(shards, out: Path, model_values: dict, cfg: TrainConfig, device: str, resume: bool, say) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    if device == "cuda" and not torch.cuda.is_available():
        raise PrepareError(None, "--device cuda: no CUDA device is available")
    dataset = dataset_for(shards, "train", ModelConfig(**{**model_values, "num_classes": 1}), dataclasses.asdict(cfg))
    model_cfg = ModelConfig(**{**model_values, "pose_dim": dataset.pose_dim, "num_classes": len(dataset.classes)})
    torch.manual_seed(cfg.seed)  # the initial weights
    net = build(model_cfg)
    net.scale.fit(*dataset.feature_stats())  # the networks read and write standardised features
    net = net.to(device)
    optimizer = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = 0
    checkpoint_path = out / CHECKPOINT
    if resume:
        if not checkpoint_path.exists():
            raise PrepareError(checkpoint_path, "no checkpoint to resume from")
        state = read_checkpoint(checkpoint_path, device)
        if state["model_config"] != model_cfg.as_dict():
            raise PrepareError(checkpoint_path, "the checkpoint's model config differs from this run's")
        if state["data_fingerprint"] != dataset.manifest["fingerprint"]:
            raise PrepareError(checkpoint_path, "the checkpoint was trained on other shards")
        net.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        start = state["step"]
    manifest.write_json(out / "config.json", {"model": model_cfg.as_dict(), "train": dataclasses.asdict(cfg),
                                              "shards": str(Path(shards).resolve()), "device": device})
    say(f"training {model_cfg.model} ({sum(p.numel() for p in net.parameters()):,} parameters) on "
        f"{len(dataset)} sequences, {len(dataset.present)} classes, steps {start}-{cfg.steps}, {device}")

    history = []
    log_path = out / "log.csv"
    new_log = not (resume and log_path.exists())
    with open(log_path, "w" if new_log else "a", newline="") as log_file:
        log = csv.writer(log_file)
        if new_log:
            log.writerow(["step", "loss", "rc", "kl", "seconds"])
        started = time.perf_counter()
        net.train()
        for step in range(start, cfg.steps):
            batch = _batch(dataset, cfg, step, device)
            torch.manual_seed(cfg.seed * 1_000_003 + step)  # dropout and the latent noise of this step
            _, losses = net(batch)
            loss = losses["loss"]
            if not torch.isfinite(loss):
                raise TrainingError(out, f"step {step + 1}: the loss is {loss.item()} (rc {losses['rc'].item()}, "
                                         f"kl {losses['kl'].item()}); lower lr or kl_weight")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
            optimizer.step()
            done = step + 1
            if done % cfg.log_every == 0 or done == cfg.steps:
                record = {"step": done, **{k: float(v.detach()) for k, v in losses.items()}}
                history.append(record)
                log.writerow([done, f"{record['loss']:.6g}", f"{record['rc']:.6g}", f"{record['kl']:.6g}",
                              f"{time.perf_counter() - started:.1f}"])
                log_file.flush()
                say(f"step {done:>6}  loss {record['loss']:.5f}  rc {record['rc']:.5f}  kl {record['kl']:.1f}")
            if done % cfg.checkpoint_every == 0 or done == cfg.steps:
                _save(checkpoint_path, net, optimizer, done, model_cfg, cfg, dataset)
    return history


def evaluate(net, dataset: MotionDataset, device="cpu", batch_size: int = 16) -> float:
    """Mean reconstruction loss over the dataset's fixed windows, with the latents at their means."""
    net.eval()
    total = 0.0
    with torch.no_grad():
        for start in range(0, len(dataset), batch_size):
            items = [dataset[i] for i in range(start, min(len(dataset), start + batch_size))]
            batch = {k: v.to(device) for k, v in collate(items).items()}
            total += float(net(batch, sample=False)[1]["rc"]) * len(items)
    net.train()
    return total / len(dataset)


def evaluate_checkpoint(checkpoint: str | Path, shards: str | Path, split: str = "test", device: str = "cpu") -> dict:
    """Reconstruction error of a checkpoint on one split of a shard set."""
    net, state = load(checkpoint, device)
    cfg = net.cfg
    dataset = dataset_for(shards, split, cfg, state["train_config"])
    if dataset.classes != state["classes"] or dataset.pose_dim != cfg.pose_dim:
        raise PrepareError(shards, "these shards have other classes or poses than the checkpoint was trained on")
    return {"split": split, "sequences": len(dataset), "rc": evaluate(net, dataset, device), "step": state["step"]}


def read_weights(path: str | Path, device, missing: str, unreadable: str):
    """A file of weights, read with ``weights_only=True`` (tensors and plain data only: nothing runs);
    a file that is not there or will not read is one line naming it."""
    try:
        return torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise PrepareError(path, missing) from None
    except Exception as exc:  # noqa: BLE001 - whatever torch raises for a file it will not read
        first = (str(exc).strip().splitlines() or [""])[0]
        raise PrepareError(path, f"{unreadable} ({type(exc).__name__}: {first})") from None


def read_checkpoint(path: str | Path, device: str = "cpu") -> dict:
    """A checkpoint's contents."""
    state = read_weights(path, device, "checkpoint not found", "not a readable checkpoint")
    if not isinstance(state, dict) or not {"model", "model_config", "step"} <= set(state):
        raise PrepareError(path, "not a checkpoint of `prepare train`")
    return state


def load(checkpoint: str | Path, device: str = "cpu"):
    """The model of a checkpoint (in eval mode) and the checkpoint's metadata."""
    state = read_checkpoint(checkpoint, device)
    try:
        net = build(ModelConfig(**state["model_config"])).to(device)
        net.load_state_dict(state["model"])
    except (TypeError, ValueError, RuntimeError) as exc:  # SettingError is a ValueError
        first = (str(exc).strip().splitlines() or [""])[0]
        raise PrepareError(checkpoint, f"not a checkpoint this version can load ({first})") from None
    net.eval()
    return net, state
