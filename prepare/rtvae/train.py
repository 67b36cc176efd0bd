"""Train RTVAE-Multi or a baseline on prepare's shards, with exact resume.

The loop is written out in full. Each step's batch and random numbers are a function of (seed, step)
alone, so a run resumed from a checkpoint continues exactly as the uninterrupted run would.

A run folder holds config.json (the settings, and any changed on resume), checkpoint.pt (written every
``checkpoint_every`` steps, at the end and on Ctrl-C, atomically), log.csv (the losses, the KL per
action and its weight, the duration loss, the learning rate, steps per second, and on the test (or
validation) split the reconstruction loss, the KL per action and the share of active latent units), loss.png, and TensorBoard event files
under tensorboard/ when ``torch.utils.tensorboard`` can be imported.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import fcntl
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from ..core import manifest
from ..core import params as settings
from ..core.executor import quiet
from ..core.errors import PrepareError
from ..outputs.dataset import ShardFolder
from .data import VALIDATION, MotionDataset, Selection, collate
from .model import ModelConfig, build, to_steps

from .runs import CHECKPOINT, CONFIG, LOCK, LOG, PLOT, check_start
COLUMNS = ["step", "loss", "rc", "kl", "duration", "kl_weight", "lr", "steps_per_s", "val_rc", "val_kl", "active", "seconds"]


@dataclass
class TrainConfig:
    steps: int = 2000
    batch_size: int = 16
    lr: float = 3e-4
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    log_every: int = 50
    checkpoint_every: int = 500  # and at the end, and on Ctrl-C
    validate_every: int = 250  # the test (or val) split's reconstruction loss, and at the end (0: never)
    balanced: bool = True  # class-balanced windows: a class drawn uniformly, then a window around one of its actions
    span_dropout: float = 0.5  # model.timing "spans": the fraction of items whose decoder is not told the spans
    warmup: int = 200  # steps of linear learning-rate warmup
    schedule: str = "cosine"  # then cosine decay to min_lr x lr at the last step, or "constant"
    min_lr: float = 0.05
    kl_warmup: int = 500  # steps over which the KL weight rises linearly from 0 to model.kl_weight
    classes: list = field(default_factory=list)  # train on these action codes only (empty: all) ...
    top_classes: int = 0  # ... and/or the N most frequent classes of the training split (0: all)
    threads: int = 0  # torch CPU threads; 0: 1 on machines with <= 2 cores, else torch's default
    holdout: float = 0.0  # the share of train videos held out as the validation split "val" (validated on instead of test)


class TrainingError(PrepareError):
    pass


class Interrupted(KeyboardInterrupt):
    """Ctrl-C stopped the training; ``step`` is where its checkpoint is (None: no checkpoint was written)."""

    def __init__(self, checkpoint: Path, step: int | None, steps: int):
        super().__init__(checkpoint, step, steps)  # the arguments, so that it pickles (from a worker process)
        self.checkpoint, self.step, self.steps = checkpoint, step, steps

    def __str__(self) -> str:
        if self.step is None:
            return f"{self.checkpoint}: interrupted in the middle of a weight update, which no checkpoint can keep"
        return f"{self.checkpoint}: interrupted at step {self.step} of {self.steps}; continue with --resume"


def configs(model: str | None = None, overrides: list[str] = (), steps: int | None = None,
            run: dict | None = None) -> tuple[dict, TrainConfig]:
    """Model settings and the training config: stages/train.toml (or a run's own tables), then
    ``section.key=value`` overrides, then ``model`` and ``steps`` where given; all checked."""
    values = {k: v for k, v in (("model", model), ("steps", steps)) if v is not None}
    tables = settings.load_trainer(overrides, values, run)
    ModelConfig(**tables["model"])  # the checks across settings (d_model by heads), before any work
    return tables["model"], TrainConfig(**tables["train"])


def resumed_configs(checkpoint: Path, state: dict, model: str | None = None, overrides: list[str] = (),
                    steps: int | None = None) -> tuple[dict, TrainConfig, dict]:
    """A run's own settings (from its checkpoint), with the changes asked for on purpose: ``--set``, and
    ``steps`` (how far to go). Returns them with the changes, {"train.lr": (old, new)}; any other
    difference (``model`` not as the run's) is one line naming each setting, old and new."""
    run = {"model": state["model_config"], "train": state.get("train_config", {})}
    try:
        own = configs(run=run)
    except settings.SettingError as exc:
        raise PrepareError(checkpoint, f"the checkpoint's settings do not check: {exc}") from None
    asked = configs(model, list(overrides), steps, run)
    on_purpose = configs(None, list(overrides), steps, run)
    changes, wanted = _differences(own, asked), _differences(own, on_purpose)
    refused = {name: change for name, change in changes.items() if change != wanted.get(name)}
    if refused:
        listed = ", ".join(f"{name} {old!r} -> {new!r}" for name, (old, new) in refused.items())
        raise PrepareError(checkpoint, f"the run was trained with other settings: {listed} "
                                       f"(to change them on purpose: --set NAME=VALUE)")
    return asked[0], asked[1], changes


def _differences(a: tuple[dict, TrainConfig], b: tuple[dict, TrainConfig]) -> dict:
    tables = [("model", a[0], b[0]), ("train", dataclasses.asdict(a[1]), dataclasses.asdict(b[1]))]
    return {f"{table}.{k}": (old[k], new[k]) for table, old, new in tables for k in old if old[k] != new[k]}


def pick_device(device: str = "auto") -> str:
    """``auto``: cuda when a CUDA device is available, else cpu; ``cuda`` without one is an error."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise PrepareError(None, "--device cuda: no CUDA device is available")
    return device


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
                         Selection(tuple(train_cfg.get("classes", [])), train_cfg.get("top_classes", 0),
                                   train_cfg.get("holdout", 0.0)))


def _batch(dataset: MotionDataset, cfg: TrainConfig, step: int, device) -> dict:
    """The batch of a step: a function of (seed, step) alone."""
    rng = np.random.default_rng([cfg.seed, step])
    batch = collate([dataset.draw(rng, cfg.balanced) for _ in range(cfg.batch_size)])
    batch["spans"] = torch.as_tensor(rng.random(cfg.batch_size) >= cfg.span_dropout)
    return {k: v.to(device) for k, v in batch.items()}


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """The learning rate of a step (0 is the first): linear warmup, then cosine decay to min_lr x lr."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    if cfg.schedule == "constant":
        return cfg.lr
    done = (step - cfg.warmup) / max(1, cfg.steps - 1 - cfg.warmup)
    return cfg.lr * (cfg.min_lr + (1 - cfg.min_lr) * 0.5 * (1 + math.cos(math.pi * min(done, 1.0))))


def kl_weight(model_cfg: ModelConfig, cfg: TrainConfig, step: int) -> float:
    """The KL's weight at a step: rising linearly over ``kl_warmup`` steps to ``model.kl_weight``."""
    return model_cfg.kl_weight * min(1.0, (step + 1) / cfg.kl_warmup) if cfg.kl_warmup else model_cfg.kl_weight


def _gradients(net, optimizer, batch: dict, cfg: TrainConfig, step: int, run: Path) -> dict:
    """The losses of a step (step 0 is the first) and their clipped gradients; the weights are not
    changed yet. A loss that is not finite stops the run."""
    torch.manual_seed(cfg.seed * 1_000_003 + step)  # dropout and the latent noise of this step
    _, losses = net(batch)
    weight = kl_weight(net.cfg, cfg, step)
    loss = losses["rc"] + weight * losses["kl"] + losses.get("duration", 0.0)
    if not torch.isfinite(loss):
        raise TrainingError(run, f"step {step + 1}: the loss is {loss.item()} (rc {losses['rc'].item()}, "
                                 f"kl {losses['kl'].item()}); lower lr or kl_weight")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
    return {"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in losses.items()}, "kl_weight": weight}


SMOKE_STEPS, SMOKE_SEQUENCES = 1000, 100  # a run below either trains a smoke test, not a model to judge


def smoke_test(steps: int, sequences: int | None) -> str | None:
    """One line saying that a run of ``steps`` on ``sequences`` train sequences is too small to judge, or None."""
    if steps >= SMOKE_STEPS and (sequences is None or sequences >= SMOKE_SEQUENCES):
        return None
    on = f"{sequences} sequences" if sequences is not None else "its sequences"
    return (f"note: {steps} steps on {on} train a smoke test of the trainer, not a model to judge its motion by; "
            "`make paper` trains and scores real ones on the evaluation sample (README: evaluating)")


def _save(path: Path, model, optimizer, step, model_cfg, train_cfg, dataset) -> None:
    state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step, "sequences": len(dataset),
             "model_config": model_cfg.as_dict(), "train_config": dataclasses.asdict(train_cfg),
             "classes": dataset.classes, "class_names": dataset.class_names, "fps": dataset.fps,
             "trained_classes": sorted({dataset.classes[label] for labels in dataset.labels for label in labels}),
             "body_model": dataset.manifest["body_model"], "data_fingerprint": dataset.manifest["fingerprint"]}
    with manifest.atomic_path(path) as tmp:
        torch.save(state, tmp)


@contextlib.contextmanager
def _stop_between_steps():
    """Yields a function that says whether Ctrl-C (or SIGTERM, as SLURM and Kubernetes send before they
    stop a job) came: the step under way finishes first, so that its checkpoint is whole; a second Ctrl-C
    interrupts at once. In the main thread, and only for a signal whose handler is Python's own (SIGINT)
    or the default (SIGTERM); elsewhere the signals act as usual."""
    asked = threading.Event()
    defaults = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL}

    def handler(signum, frame):
        asked.set()
        signal.signal(signal.SIGINT, signal.default_int_handler)

    main = threading.current_thread() is threading.main_thread()
    ours = [s for s, default in defaults.items() if main and signal.getsignal(s) is default]
    for signum in ours:
        signal.signal(signum, handler)
    try:
        yield asked.is_set
    finally:
        for signum in ours:
            signal.signal(signum, defaults[signum])


STARTS = ("new", "resume", "again")  # a run into a fresh folder, continued from its checkpoint, or begun again


def train(shards: str | Path, out: str | Path, model: str | None = None, overrides: list[str] = (),
          device: str = "cpu", start: str = "new", say: Callable[[str], None] = print,
          progress: bool = False) -> list[dict]:
    """Train and return this call's log rows (step, loss, rc, kl, lr, steps_per_s, val_rc, seconds).

    ``model`` and every setting default to stages/train.toml's, or when ``start`` is "resume" to the run's
    own, which ``overrides`` (``--set``: ``train.steps=N`` goes that far) change on purpose. ``progress``: a
    progress bar on stderr when it is a terminal. Ctrl-C saves a checkpoint and raises ``Interrupted``. A
    folder that holds a run is trained into again only to "resume" it or to begin it "again".
    """
    if start not in STARTS:
        raise ValueError(f"start={start!r}: one of {', '.join(STARTS)}")
    out = Path(out)
    device = pick_device(device)
    resumed = None
    check_start(shards, out, start)
    if start == "resume":
        state = read_checkpoint(out / CHECKPOINT)
        model_values, cfg, changes = resumed_configs(out / CHECKPOINT, state, model, list(overrides))
        resumed = (state, changes)
    else:
        model_values, cfg = configs(model, list(overrides))  # a bad setting fails before any work
    folder = ShardFolder(shards)  # shards that are not a shard set fail before the run folder is made
    with _held(out):
        check_start(shards, out, start)  # again: another training may have begun in it meanwhile
        with torch_threads(cfg.threads):
            return _train(folder, out, model_values, cfg, device, resumed, say, progress)


@contextlib.contextmanager
def _held(out: Path):
    """The run folder for this training alone (an advisory lock on ``out/.lock``): a second training into it,
    started before this one ends, is refused in one line instead of mixing its files with this one's."""
    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise PrepareError(out, "another training is running in this folder; wait for it to end, or give "
                                    "another --out") from None
        yield
    finally:
        os.close(fd)


def _train(folder: ShardFolder, out: Path, model_values: dict, cfg: TrainConfig, device: str,
           resumed: tuple[dict, dict] | None, say, progress: bool) -> list[dict]:
    """Train in ``out`` on the opened shard ``folder``; ``resumed``: the checkpoint's state and the settings
    changed on purpose, or None."""
    state, changes = resumed or (None, {})
    dataset = dataset_for(folder, "train", ModelConfig(**{**model_values, "num_classes": 1}), dataclasses.asdict(cfg))
    model_cfg = ModelConfig(**{**model_values, "pose_dim": dataset.pose_dim, "num_classes": len(dataset.classes)})
    validation, note = _validation_set(folder, dataset, model_cfg, cfg)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)  # the initial weights
    net = build(model_cfg)
    net.scale.fit(*dataset.feature_stats(to_steps if net.scale.steps else None))  # as the networks read them
    net = net.to(device)
    optimizer = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    checkpoint_path = out / CHECKPOINT
    start = 0
    if state is not None:
        start = _restore(checkpoint_path, state, net, optimizer, cfg, dataset, changes)
    _write_config(out, model_cfg, cfg, folder.root, device, start, changes)
    say(f"training {model_cfg.model} ({sum(p.numel() for p in net.parameters()):,} parameters) on "
        f"{len(dataset)} sequences, {len(dataset.present)} classes, steps {start}-{cfg.steps}, {device}")
    small = smoke_test(cfg.steps, len(dataset))
    if small:
        say(small)
    if changes:
        say("changed on resuming: " + ", ".join(f"{name} {old!r} -> {new!r}" for name, (old, new) in changes.items()))
    if dataset.mixed_rates:
        say(f"warning: the shards mix frame rates ({', '.join(dataset.mixed_rates)} fps); the model works at the "
            f"most common, {dataset.fps:g} fps; `prepare shard --set shard.fps={dataset.fps:g}` resamples them all")
    say(note)

    history = []
    log = RunLog(out, start)
    if log.events is None:
        say(f"no TensorBoard events (tensorboard is not installed; `pip install tensorboard` adds them): "
            f"the log is {out / LOG} and {out / PLOT}")
    bar = tqdm(total=cfg.steps, initial=start, unit="step", file=sys.stderr, dynamic_ncols=True,
               disable=None if progress and not quiet() else True)

    def tell(message: str) -> None:
        with tqdm.external_write_mode():  # a line above the bar
            say(message)

    done, mark = start, (time.perf_counter(), start)
    try:
        with _stop_between_steps() as stop_asked:
            net.train()
            for step in range(start, cfg.steps):
                for group in optimizer.param_groups:
                    group["lr"] = learning_rate(cfg, step)
                losses = _gradients(net, optimizer, _batch(dataset, cfg, step, device), cfg, step, out)
                done = None  # the weights are changing: no whole checkpoint until the update is over
                optimizer.step()
                done = step + 1
                bar.update()
                validate = validation is not None and (done % cfg.validate_every == 0 or done == cfg.steps)
                if done % cfg.log_every == 0 or done == cfg.steps or validate:
                    now = time.perf_counter()
                    record = {"step": done, **losses, "lr": optimizer.param_groups[0]["lr"],
                              "steps_per_s": (done - mark[1]) / max(now - mark[0], 1e-9),
                              **(validation_losses(net, validation, device) if validate else {})}
                    history.append(log.write(record))
                    bar.set_postfix(loss=f"{losses['loss']:.4f}", refresh=False)
                    tell(_line(record, cfg.steps))
                    mark = (time.perf_counter(), done)
                if done % cfg.checkpoint_every == 0 or done == cfg.steps:
                    _save(checkpoint_path, net, optimizer, done, model_cfg, cfg, dataset)
                if (done % cfg.checkpoint_every == 0 or validate) and done < cfg.steps:
                    log.plot()  # and at the end, on closing
                if stop_asked():
                    raise KeyboardInterrupt
    except KeyboardInterrupt:
        if done is not None:
            _save(checkpoint_path, net, optimizer, done, model_cfg, cfg, dataset)
        raise Interrupted(checkpoint_path, done, cfg.steps) from None
    finally:
        bar.close()
        log.close()
    return history


def _validation_set(shards, dataset: MotionDataset, model_cfg: ModelConfig, cfg: TrainConfig):
    """The fixed windows to validate on (of the validation split when one is held out, else of test), or
    None; and a line saying which."""
    split = VALIDATION if cfg.holdout else "test"
    if not cfg.validate_every:
        return None, "no validation (validate_every = 0)"
    if split == "test" and not any(s["split"] == "test" for s in dataset.manifest["shards"]):
        return None, "no validation: these shards have no test split"
    try:
        validation = dataset_for(shards, split, model_cfg, dataclasses.asdict(cfg))
    except PrepareError as exc:  # a split without a sequence of the kept classes
        return None, f"no validation: {exc}"
    when = "at the end" if cfg.validate_every >= cfg.steps else f"every {cfg.validate_every} steps and at the end"
    return validation, f"validation: {len(validation)} {split} sequences {when}"


def _restore(path: Path, state: dict, net, optimizer, cfg: TrainConfig, dataset: MotionDataset,
             changes: dict) -> int:
    """Load a checkpoint into the model and optimiser (at this run's learning rate); its step."""
    if state["data_fingerprint"] != dataset.manifest["fingerprint"]:
        raise PrepareError(path, "the checkpoint was trained on other shards")
    if state["step"] > cfg.steps:
        raise PrepareError(path, f"the checkpoint is at step {state['step']}, past steps={cfg.steps}")
    try:
        net.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
    except (RuntimeError, ValueError, KeyError) as exc:
        changed = ", ".join(f"{name} {old!r} -> {new!r}" for name, (old, new) in changes.items()
                            if name.startswith("model."))
        first = (str(exc).strip().splitlines() or [""])[0]
        hint = "train into a new --out" if changed else first
        raise PrepareError(path, f"the checkpoint's weights do not fit {changed or 'this model'} ({hint})") from None
    for group in optimizer.param_groups:  # a --set of these on resuming holds from here on
        group["weight_decay"] = cfg.weight_decay
    return state["step"]


def _write_config(out: Path, model_cfg: ModelConfig, cfg: TrainConfig, shards, device: str, start: int,
                  changes: dict) -> None:
    """config.json: the run's settings, and every change made on resuming it, with its step."""
    earlier = []
    if start and (out / CONFIG).exists():
        earlier = manifest.read_json(out / CONFIG).get("changes", [])
    if changes:
        earlier.append({"step": start, **{name: list(change) for name, change in changes.items()}})
    manifest.write_json(out / CONFIG, {"model": model_cfg.as_dict(), "train": dataclasses.asdict(cfg),
                                       "shards": str(Path(shards).resolve()), "device": device, "changes": earlier})


def _line(record: dict, steps: int) -> str:
    rate = record["steps_per_s"]
    eta = tqdm.format_interval((steps - record["step"]) / rate) if rate > 0 else "?"
    line = (f"step {record['step']:>6}/{steps}  loss {record['loss']:.5f}  rc {record['rc']:.5f}  "
            f"kl {record['kl']:.2f}" + (f"  duration {record['duration']:.4f}" if "duration" in record else "")
            + f"  lr {record['lr']:.3g}  {rate:.2f} steps/s  eta {eta}")
    if record.get("val_rc") is None:
        return line
    return line + f"  val_rc {record['val_rc']:.5f}  val_kl {record['val_kl']:.2f}  active {record['active']:.2f}"


class RunLog:
    """What a run keeps of its progress: log.csv, TensorBoard events (when importable), loss.png.

    Resumed at ``start``, the rows after it (written after the checkpoint) are dropped and the rest kept.
    """

    def __init__(self, out: Path, start: int):
        self.path, self.png = out / LOG, out / PLOT
        rows = [r for r in read_log(self.path) if int(r["step"]) <= start] if start else []
        self.offset = float(rows[-1].get("seconds") or 0) if rows else 0.0  # seconds of the earlier parts
        self.started = time.perf_counter()
        with manifest.atomic_path(self.path) as tmp, open(tmp, "w", newline="") as file:
            writer = csv.DictWriter(file, COLUMNS, restval="", extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
        self.events = _tensorboard(out / "tensorboard", start)

    def write(self, record: dict) -> dict:
        record = {**record, "seconds": self.offset + time.perf_counter() - self.started}
        with open(self.path, "a", newline="") as file:
            csv.DictWriter(file, COLUMNS).writerow({k: _cell(v) for k, v in record.items()})
        if self.events is not None:
            for name in COLUMNS[1:-1]:
                if record.get(name) is not None:
                    self.events.add_scalar(name, record[name], record["step"])
            self.events.flush()
        return record

    def plot(self) -> None:
        plot_log(self.path, self.png)

    def close(self) -> None:
        if self.events is not None:
            self.events.close()
        self.plot()


def _cell(value) -> str:
    """A log.csv cell: the step as it is, a number to 6 significant digits, nothing for no value."""
    return "" if value is None else str(value) if isinstance(value, int) else f"{value:.6g}"


def _tensorboard(folder: Path, start: int):
    """A TensorBoard writer when ``torch.utils.tensorboard`` imports (events after ``start`` from an
    earlier part of the run are discarded); else None."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(log_dir=str(folder), purge_step=start)


def read_log(path: Path) -> list[dict]:
    """The rows of a run's log.csv (none if there is no log)."""
    try:
        with open(path, newline="") as file:
            return list(csv.DictReader(file))
    except FileNotFoundError:
        return []


def plot_log(log: Path, png: Path) -> None:
    """The losses of a run's log against the step: loss, rc and the validation rc; and the KL apart."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_log(log)

    def column(name):
        points = [(int(r["step"]), float(r[name])) for r in rows if r.get(name)]
        return [p[0] for p in points], [p[1] for p in points]

    fig, (losses, kl) = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    for name, label, style in (("loss", "loss", "-"), ("rc", "reconstruction (train)", "-"),
                               ("val_rc", "reconstruction (test split)", "o-")):
        steps, values = column(name)
        if steps:
            losses.plot(steps, values, style, label=label, markersize=3)
    kl.plot(*column("kl"), color="tab:red")
    if any(v > 0 for v in column("loss")[1]):
        losses.set_yscale("log")
    losses.set(xlabel="step", ylabel="standardised MSE", title="losses")
    kl.plot(*column("val_kl"), "o-", color="tab:purple", markersize=3)
    kl.set(xlabel="step", title="KL per latent (nats; test split: dots)")
    for ax in (losses, kl):
        ax.grid(alpha=0.3)
    if rows:
        losses.legend(fontsize=8)
    with manifest.atomic_path(png) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


ACTIVE = 0.01  # a latent unit is active when its posterior mean varies by more than this, in prior units


def validation_losses(net, dataset: MotionDataset, device="cpu", batch_size: int = 16) -> dict:
    """Over the dataset's fixed windows, with the latents at their means: the reconstruction loss
    (val_rc), the KL per latent (val_kl, nats) and the share of active latent units (active: units whose
    posterior mean, in units of its prior's scale about its prior's mean, varies over the windows by more
    than ``ACTIVE``; Burda et al. 2016)."""
    was_training = net.training
    net.eval()
    rc = kl = 0.0
    offsets = []
    with torch.no_grad():
        for start in range(0, len(dataset), batch_size):
            items = [dataset[i] for i in range(start, min(len(dataset), start + batch_size))]
            batch = {k: v.to(device) for k, v in collate(items).items()}
            losses = net(batch, sample=False)[1]
            latents = net.latents(batch)
            rc += float(losses["rc"]) * len(items)
            kl += float(losses["kl"]) * len(items)
            offset = (latents.mu - latents.prior_mu) * (-0.5 * latents.prior_logvar).exp()
            offsets.append(offset[latents.valid.bool()].double().cpu())
    net.train(was_training)
    offsets = torch.cat(offsets)
    active = float((offsets.var(0) > ACTIVE).double().mean()) if len(offsets) > 1 else 0.0
    return {"val_rc": rc / len(dataset), "val_kl": kl / len(dataset), "active": active}


def evaluate(net, dataset: MotionDataset, device="cpu", batch_size: int = 16) -> float:
    """Mean reconstruction loss over the dataset's fixed windows, with the latents at their means."""
    return validation_losses(net, dataset, device, batch_size)["val_rc"]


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
        cfg = ModelConfig(**state["model_config"])
        with torch.device("meta"):  # the shapes its config makes, allocating nothing
            shapes = {k: tuple(v.shape) for k, v in build(cfg).state_dict().items()}
        weights = state["model"]
        if not isinstance(weights, dict) or {k: tuple(getattr(v, "shape", ())) for k, v in weights.items()} != shapes:
            raise ValueError("its weights do not have the shapes its config makes")
        net = build(cfg).to(device)
        net.load_state_dict(weights)
    except (TypeError, ValueError, RuntimeError) as exc:  # SettingError is a ValueError
        first = (str(exc).strip().splitlines() or [""])[0]
        raise PrepareError(checkpoint, f"not a checkpoint this version can load ({first})") from None
    net.eval()
    return net, state
