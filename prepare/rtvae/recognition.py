"""An ST-GCN action recogniser (Yan et al. 2018), the evaluation network of Action2Motion and ACTOR.

Input: the project's pose features (B, T, F), F = J·6 + 3 (``data.features``: the 6D rotation of each
of J = pose_dim / 3 SMPL joints, then the root translation from the window's first frame), and a mask
(B, T) of valid frames. The features are standardised with the training set's per-feature mean and
standard deviation (buffers of the model), then laid out as a graph signal (B, 9, T, J): the 6 rotation
values of each joint plus 3 translation channels, which carry the root translation on the root (pelvis)
node and are zero elsewhere.

Each block is a spatial graph convolution over the SMPL kinematic tree (``joints.SMPL_PARENTS[:J]``, the
ST-GCN "spatial" partitioning into the joint itself, its parent and its children, each part normalised
as D^-½ A_k D^-½ with D the degrees of the tree with self loops) followed by a temporal convolution
(kernel 9, optionally strided), with per-position channel normalisation and a residual connection.
Padded frames are zeroed after every block and normalisation never mixes frames, so a sequence's output
does not depend on how much padding its batch has. Masked global average pooling over frames and joints
gives the feature vector (used for FID, diversity and multimodality); a linear layer gives the logits.
``frame_logits`` pools over the joints only and keeps the time axis: per-frame class scores (a class-
activation map), which the evaluation aligns to a sequence's asked actions.

``train_recognizer`` trains it on single-action windows of the train split (random crops of sequences
drawn with weights inversely proportional to how often their labels occur) and reports accuracy on
fixed windows (``action_windows``: every action of every sequence, centre-cropped) of the test and
train splits.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..core import manifest
from ..core.errors import PrepareError
from ..core.executor import progress
from ..geometry.joints import SMPL_PARENTS
from .data import MotionDataset, collate, features
from .model import FeatureScale

RECOGNIZER = "recognizer.pt"
FORMAT = "prepare-recognizer"
VERSION = 1


@dataclass
class RecognizerConfig:
    pose_dim: int = 72  # axis-angle values per frame: 72 SMPL, 66 SMPL-X body
    num_classes: int = 1
    channels: list[int] = field(default_factory=lambda: [16, 32, 32])
    strides: list[int] = field(default_factory=lambda: [2, 2, 1])  # temporal stride of each block
    kernel: int = 9  # temporal kernel
    partitioned: bool = True  # ST-GCN spatial partitioning (self, parent, children), else one normalised A
    dropout: float = 0.0
    norm: bool = False  # LayerNorm over the channels of each (frame, joint) position

    def __post_init__(self):
        self.channels, self.strides = [int(c) for c in self.channels], [int(s) for s in self.strides]
        if len(self.channels) != len(self.strides) or not self.channels:
            raise ValueError("channels and strides need one entry per block")
        if self.kernel % 2 == 0:
            raise ValueError("the temporal kernel must be odd")
        if self.pose_dim % 3 or not 0 < self.pose_dim // 3 <= len(SMPL_PARENTS):
            raise ValueError(f"pose_dim must be 3 per SMPL joint, at most {3 * len(SMPL_PARENTS)}")

    @property
    def joints(self) -> int:
        return self.pose_dim // 3

    @property
    def features(self) -> int:
        return self.joints * 6 + 3

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def adjacency(joints: int, partitioned: bool = True) -> torch.Tensor:
    """(P, J, J) normalised adjacency of the SMPL tree's first ``joints`` joints, with self loops."""
    parents = SMPL_PARENTS[:joints]
    own, up, down = torch.eye(joints), torch.zeros(joints, joints), torch.zeros(joints, joints)
    for child, parent in enumerate(parents):
        if parent >= 0:
            up[child, parent] = 1.0  # a joint gathers from its parent
            down[parent, child] = 1.0  # and from its children
    degree = (own + up + down).sum(1)
    scale = degree.rsqrt()
    parts = torch.stack([own, up, down]) if partitioned else (own + up + down)[None]
    return scale[None, :, None] * parts * scale[None, None, :]


class ChannelNorm(nn.Module):
    """LayerNorm over the channels of each (frame, joint) position of a (B, C, T, J) tensor."""

    def __init__(self, channels: int):
        super().__init__()
        self.norm = nn.LayerNorm(channels)

    def forward(self, x):
        return self.norm(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class Block(nn.Module):
    """Spatial graph convolution, then temporal convolution; residual; padded frames zeroed."""

    def __init__(self, c_in: int, c_out: int, stride: int, kernel: int, parts: int, dropout: float, norm: bool):
        super().__init__()
        self.parts, self.stride = parts, stride
        self.spatial = nn.Conv2d(c_in * parts, c_out, 1)
        self.norm1 = ChannelNorm(c_out) if norm else nn.Identity()
        self.temporal = nn.Conv2d(c_out, c_out, (kernel, 1), (stride, 1), ((kernel - 1) // 2, 0))
        self.norm2 = ChannelNorm(c_out) if norm else nn.Identity()
        self.drop = nn.Dropout(dropout)
        self.residual = nn.Identity() if c_in == c_out and stride == 1 else nn.Conv2d(c_in, c_out, 1, (stride, 1))

    def forward(self, x, a, mask):
        b, c, t, j = x.shape
        # aggregate over the graph first (a[p, i, k]: the weight of joint i's signal at joint k), then mix
        # the channels of every part: sum_p W_p (x A_p), with fewer operations than mixing first
        h = self.spatial((x[:, None] @ a[None, :, None]).reshape(b, self.parts * c, t, j))
        h = F.relu(self.norm1(h)) * mask[:, None, :, None]
        h = self.drop(self.norm2(self.temporal(h)))
        mask = mask[:, :: self.stride]
        return F.relu(h + self.residual(x)) * mask[:, None, :, None], mask


class Recognizer(nn.Module):
    def __init__(self, cfg: RecognizerConfig):
        super().__init__()
        self.cfg = cfg
        a = adjacency(cfg.joints, cfg.partitioned)
        self.register_buffer("a", a)
        self.scale = FeatureScale(cfg.features)
        widths = [9] + cfg.channels
        self.blocks = nn.ModuleList(Block(c_in, c_out, s, cfg.kernel, len(a), cfg.dropout, cfg.norm)
                                    for c_in, c_out, s in zip(widths, widths[1:], cfg.strides))
        self.classify = nn.Linear(cfg.channels[-1], cfg.num_classes)

    def graph(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, F) features -> (B, 9, T, J): 6 rotation values per joint, the translation on the root."""
        b, t, _ = x.shape
        j = self.cfg.joints
        x = self.scale.unit(x)
        nodes = torch.zeros(b, t, j, 9, dtype=x.dtype, device=x.device)
        nodes[..., :6] = x[..., : j * 6].reshape(b, t, j, 6)
        nodes[:, :, 0, 6:] = x[..., j * 6:]
        return nodes.permute(0, 3, 1, 2).contiguous()  # channels-last crashes torch 2.13's strided conv backward

    def trunk(self, x: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, T, F), mask (B, T) -> the last block's output (B, D, T', J) and its frame mask (B, T')."""
        if x.shape[-1] != self.cfg.features:
            raise ValueError(f"expected {self.cfg.features} features per frame, got {x.shape[-1]}")
        mask = mask.to(x.dtype)
        h = self.graph(x) * mask[:, None, :, None]
        for block in self.blocks:
            h, mask = block(h, self.a, mask)
        return h, mask

    def forward(self, x: torch.Tensor, mask: torch.Tensor):
        """x (B, T, F), mask (B, T) -> logits (B, C), features (B, D)."""
        h, mask = self.trunk(x, mask)
        pooled = (h * mask[:, None, :, None]).sum((2, 3)) / (mask.sum(1, keepdim=True) * h.shape[3]).clamp_min(1)
        return self.classify(pooled), pooled

    def frame_logits(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """x (B, T, F), mask (B, T) -> per-frame logits (B, T, C), a class-activation map: the last block's
        features averaged over the joints only, through ``classify``; each strided step repeated back to
        the frames it covers. Averaged over a window's strided steps, they are ``forward``'s logits."""
        h, _ = self.trunk(x, mask)
        stride = int(np.prod(self.cfg.strides))
        return self.classify(h.mean(3).transpose(1, 2)).repeat_interleave(stride, 1)[:, : x.shape[1]]


# -- data ------------------------------------------------------------------------------------------
def action_windows(dataset: MotionDataset, num_frames: int, min_frames: int = 1) -> list[tuple[torch.Tensor, int]]:
    """Fixed evaluation windows: every action (of at least ``min_frames`` frames) of every sequence,
    centre-cropped to ``num_frames``, as (features (T, F), class index)."""
    windows = []
    for r, j in dataset.index:
        seq = dataset.readers[r][j]
        for code, a, b in seq.actions:
            if b - a < min_frames:
                continue
            start = a + max(0, (b - a - num_frames) // 2)
            end = min(b, start + num_frames)
            windows.append((features(seq.pose[start:end], seq.transl[start:end]), dataset.classes.index(code)))
    return windows


def batches(windows: Iterable, batch_size: int = 64):
    """Pad (T, F) feature windows into batches (x (B, T, F), mask (B, T))."""
    chunk = []
    for x in windows:
        chunk.append({"x": torch.as_tensor(x, dtype=torch.float32), "labels": torch.zeros(1, dtype=torch.long),
                      "membership": torch.ones(len(x), 1, dtype=torch.bool)})
        if len(chunk) == batch_size:
            batch = collate(chunk)
            yield batch["x"], batch["mask"]
            chunk = []
    if chunk:
        batch = collate(chunk)
        yield batch["x"], batch["mask"]


@torch.no_grad()
def features_and_predictions(model: Recognizer, windows: Iterable, batch_size: int = 64,
                             device: str | torch.device | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The recogniser's feature vectors (N, D) and predicted classes (N,) of (T, F) feature windows
    (tensors or arrays, of any lengths), or of one ready batch {"x": (B, T, F), "mask": (B, T)}."""
    device = device or next(model.parameters()).device
    was_training = model.training
    model.eval()
    feats, predictions = [], []
    ready = [(windows["x"], windows["mask"])] if isinstance(windows, dict) else batches(windows, batch_size)
    for x, mask in ready:
        logits, f = model(x.to(device), mask.to(device))
        feats.append(f.double().cpu().numpy())
        predictions.append(logits.argmax(1).cpu().numpy())
    model.train(was_training)
    if not feats:
        return np.zeros((0, model.cfg.channels[-1])), np.zeros(0, dtype=np.int64)
    return np.concatenate(feats), np.concatenate(predictions)


@torch.no_grad()
def frame_log_probs(model: Recognizer, windows: list, batch_size: int = 64,
                    device: str | torch.device | None = None) -> list[np.ndarray]:
    """Per-frame log-probabilities (T, C) of the classes, log_softmax of ``frame_logits``, for each of the
    (T, F) feature windows (tensors or arrays, of any lengths)."""
    device = device or next(model.parameters()).device
    was_training = model.training
    model.eval()
    out = []
    for x, mask in batches(windows, batch_size):
        scores = F.log_softmax(model.frame_logits(x.to(device), mask.to(device)).double(), -1).cpu().numpy()
        out.extend(s[:n] for s, n in zip(scores, mask.sum(1).tolist()))
    model.train(was_training)
    return out


def window_accuracy(model: Recognizer, windows: list[tuple[torch.Tensor, int]]) -> float | None:
    if not windows:
        return None
    _, predicted = features_and_predictions(model, [x for x, _ in windows])
    return float(np.mean(predicted == np.array([label for _, label in windows])))


def _draw(dataset: MotionDataset, i: int, rng: np.random.Generator, min_frames: int, tries: int = 8) -> dict:
    """A random single-action window of sequence i, redrawn (a few times) while shorter than min_frames."""
    for _ in range(tries):
        item = dataset.item(i, rng)
        if len(item["x"]) >= min_frames:
            break
    return item


# -- training --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Schedule:
    """How the recogniser is trained."""

    steps: int = 300  # optimiser steps
    batch_size: int = 16  # windows a step
    lr: float = 1e-2  # the peak of the one-cycle schedule
    seed: int = 0  # the initial weights, the windows drawn and dropout
    num_frames: int = 60  # a window holds at most this many frames of one action,
    min_frames: int = 15  # and at least this many


def train_recognizer(shards: str | Path, out: str | Path, schedule: Schedule = Schedule(), device: str = "cpu",
                     config: dict | None = None, say: Callable[[str], None] = print) -> dict:
    """Train on single-action windows of the train split; write OUT/recognizer.pt and recognizer.json.

    ``config`` changes the network's ``RecognizerConfig``. Returns the summary written to recognizer.json:
    accuracies on the fixed train and test windows (test None when the split has no action), window
    counts, steps and seconds.
    """
    out = Path(out)
    steps, batch_size, lr, seed, num_frames = (schedule.steps, schedule.batch_size, schedule.lr, schedule.seed,
                                               schedule.num_frames)
    min_frames = min(schedule.min_frames, num_frames)
    if device == "cuda" and not torch.cuda.is_available():
        raise PrepareError(None, "--device cuda: no CUDA device is available")
    train_set = MotionDataset(shards, "train", num_frames, mode="single")
    try:
        test_set = MotionDataset(shards, "test", num_frames, mode="single")
    except PrepareError:
        test_set = None
    cfg = RecognizerConfig(**{**(config or {}), "pose_dim": train_set.pose_dim, "num_classes": len(train_set.classes)})
    torch.manual_seed(seed)  # the initial weights
    model = Recognizer(cfg)
    model.scale.fit(*train_set.feature_stats())
    model.to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.01)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, lr, total_steps=steps, pct_start=0.1)
    weights = train_set.weights()
    say(f"training the recogniser ({sum(p.numel() for p in model.parameters()):,} parameters) on "
        f"{len(train_set)} sequences, {len(train_set.present)} classes present (of {len(train_set.classes)}), "
        f"{steps} steps, {device}")
    started = time.perf_counter()
    model.train()
    bar = progress(range(steps), steps, "recogniser", unit="step")
    for step in bar:
        rng = np.random.default_rng([seed, step])
        picks = rng.choice(len(train_set), size=batch_size, p=weights)
        batch = collate([_draw(train_set, int(i), rng, min_frames) for i in picks])
        torch.manual_seed(seed * 1_000_003 + step)  # dropout of this step
        logits, _ = model(batch["x"].to(device), batch["mask"].to(device))
        loss = F.cross_entropy(logits, batch["labels"][:, 0].to(device))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        if (step + 1) % 50 == 0 or step + 1 == steps:
            with bar.external_write_mode():  # a line above the bar
                say(f"step {step + 1:>5}  loss {loss.item():.4f}")
    seconds = time.perf_counter() - started
    model.eval()
    train_windows = action_windows(train_set, num_frames, min_frames)
    test_windows = action_windows(test_set, num_frames, min_frames) if test_set is not None else []
    summary = {"accuracy_train": window_accuracy(model, train_windows),
               "accuracy_test": window_accuracy(model, test_windows),
               "windows_train": len(train_windows), "windows_test": len(test_windows),
               "steps": steps, "batch_size": batch_size, "lr": lr, "seed": seed, "num_frames": num_frames,
               "min_frames": min_frames,
               "seconds": round(seconds, 2)}
    state = {"format": FORMAT, "version": VERSION, "state_dict": {k: v.cpu() for k, v in model.state_dict().items()},
             "config": cfg.as_dict(), "classes": list(train_set.classes), "class_names": list(train_set.class_names),
             "trained_classes": sorted({train_set.classes[c] for labels in train_set.labels for c in labels}),
             "num_frames": num_frames, "fps": train_set.fps, "body_model": str(train_set.manifest["body_model"]),
             "data_fingerprint": str(train_set.manifest["fingerprint"]), "summary": summary}
    out.mkdir(parents=True, exist_ok=True)
    with manifest.atomic_path(out / RECOGNIZER) as tmp:
        torch.save(state, tmp)
    manifest.write_json(out / "recognizer.json", summary)
    test = "n/a" if summary["accuracy_test"] is None else f"{summary['accuracy_test']:.3f}"
    say(f"recogniser accuracy: train {summary['accuracy_train']:.3f} ({len(train_windows)} windows), "
        f"test {test} ({len(test_windows)} windows); {seconds:.1f} s")
    return summary


def load_recognizer(path: str | Path, device: str | torch.device = "cpu") -> tuple[Recognizer, dict]:
    """The recogniser of a file written by ``train_recognizer`` (in eval mode) and its metadata.

    The file is read with ``weights_only=True``: a file holding any pickled object other than tensors
    and plain containers is refused, as is anything that is not a recogniser.
    """
    path = Path(path)

    def refuse(problem: str):
        return PrepareError(path, problem.strip().splitlines()[0] if problem.strip() else "unreadable")

    from .train import read_weights

    state = read_weights(path, device, "recogniser not found", "not a recogniser file")
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise refuse("not a recogniser file (no recogniser format marker)")
    if state.get("version") != VERSION:
        raise refuse(f"recogniser format version {state.get('version')!r}, this code reads {VERSION}")
    try:
        cfg = RecognizerConfig(**state["config"])
        model = Recognizer(cfg)
        model.load_state_dict(state["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise refuse(f"a damaged recogniser ({type(exc).__name__}: {exc})") from None
    if len(state.get("classes", [])) != cfg.num_classes:
        raise refuse("the recogniser's class list does not match its output layer")
    model.to(device).eval()
    return model, {k: v for k, v in state.items() if k != "state_dict"}
