"""RTVAE-Multi (Briq et al., section 3) and the ACTOR baselines, in plain PyTorch.

RTVAE-Multi: a recurrent linear-attention transformer VAE. The encoder reads, frame by frame, the pose
plus the embeddings of the actions active at that frame plus a positional embedding, and gives mu and
sigma per frame; the statistics at the last frame of each action give one latent per action, to which
the action's embedding is added. The decoder's queries are positional embeddings of the timestamps;
they attend causally to the frames before (linear attention, so it runs as a recurrence with a state
of constant size) and to the stack of all k latents ("look-back-ahead").

Order and timing. Softmax cross-attention over a set of latents cannot tell [A, B, C] from [C, B, A],
so every action embedding (encoder input and decoder memory item) carries its place k in the list:
``place(k)``, a learned projection of a sinusoid of k, defined for any number of actions. Each decoder
query also carries ``place`` of its progress in action units, (t + 1/2) K / T - 1/2 (the index of its
action were the T frames split evenly; T, the total length, is always known), and, when the spans are
known (always in training except for a ``span_dropout`` fraction of items; at generation when the caller
gives ``ends``), the embeddings of its own action(s); otherwise a learned "unknown" vector. So the model
is trained both ways: with the spans, and weakly supervised with only the total length (the paper's).

``rtvae-single`` is the same network trained on single-action windows (the paper's RTVAE-Single).
Baselines: ``actor`` (ACTOR: softmax transformer VAE, one action, one-shot over the window) and
``actor-multi`` (at most M = ``max_actions`` actions, the latent split into M sub-vectors of size d/M;
the paper uses at most 8 actions per sequence).

Batches (``data.collate``): x (B, T, F) features, mask (B, T) valid frames, lengths (B,), labels (B, K)
action classes in order, label_mask (B, K), membership (B, T, K) frame t inside action k, spans (B,).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .. import params as settings

EPS = 1e-6


@dataclass
class ModelConfig:
    model: str = "rtvae"  # rtvae | rtvae-single | actor-multi | actor
    pose_dim: int = 72  # axis-angle values per frame: 72 SMPL, 66 SMPL-X body
    num_classes: int = 1
    d_model: int = 128
    heads: int = 4
    layers: int = 2
    ff: int = 256
    dropout: float = 0.1
    latent_stats: str = "last"  # rtvae: mu/sigma of an action from its last frame, or the average over it
    latent_per: str = "action"  # rtvae: a latent per action, per frame, or one per sequence (z + each action's embedding)
    look_back_ahead: bool = True  # rtvae: every frame sees all k latents (else only its own action's)
    max_actions: int = 8  # at most this many actions per training window; actor-multi: M
    min_frames: int = 60  # training windows: min(min_frames, num_frames)..num_frames frames, drawn per item
    num_frames: int = 240
    kl_weight: float = 1e-5  # ACTOR's weight of the summed KL

    def __post_init__(self):
        for name, value in self.as_dict().items():  # the same checks as the settings files and --set
            settings.coerce(f"model.{name}", value, value)
        if self.d_model % self.heads or (self.model == "actor-multi" and self.d_model % self.max_actions):
            raise settings.SettingError(f"d_model={self.d_model}: must divide by heads={self.heads}"
                                        + (f" and by max_actions={self.max_actions}" if self.model == "actor-multi" else ""))

    @property
    def single(self) -> bool:
        """Trained on single-action windows."""
        return self.model in ("actor", "rtvae-single")

    @property
    def features(self) -> int:
        """6D rotation per joint plus the root translation."""
        return self.pose_dim // 3 * 6 + 3

    def as_dict(self) -> dict:
        return asdict(self)


def positional(t: torch.Tensor, d: int) -> torch.Tensor:
    """Sinusoidal embedding (..., d) of integer timestamps t (...): defined for any length."""
    freqs = torch.exp(torch.arange(0, d, 2, device=t.device, dtype=torch.float32) * (-math.log(10000.0) / d))
    angles = t.float()[..., None] * freqs
    return torch.stack([angles.sin(), angles.cos()], dim=-1).flatten(-2)[..., :d]


def check_ends(ends, k: int, frames: int) -> None:
    """``ends``: None (only the total length is known) or k cumulative end frames, increasing, to ``frames``."""
    if ends is not None and (len(ends) != k or int(ends[-1]) != frames or
                             any(int(b) <= int(a) for a, b in zip([0, *ends], ends))):
        raise ValueError(f"ends {list(ends)}: must be {k} strictly increasing end frames, the last {frames}")


def owners(t: torch.Tensor, k: int, frames: int, ends=None) -> torch.Tensor:
    """The action of each frame t: from ``ends``, else from an even split of the frames."""
    if ends is None:
        return t * k // frames
    return torch.searchsorted(torch.as_tensor(ends, device=t.device), t, right=True)


def feature_map(x: torch.Tensor) -> torch.Tensor:
    return F.elu(x) + 1


class CausalLinearAttention(nn.Module):
    """Causal attention with the elu+1 feature map (Katharopoulos et al. 2020).

    ``forward(x, state)`` processes a chunk of frames in parallel, starting from the running sums
    state = (S (B, H, D, D), Z (B, H, D)) of the frames before it, and returns the next state. With
    no state it is the parallel (training) form; one frame at a time it is the recurrent form.
    """

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.heads, self.dim = heads, d // heads
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None, state=None):
        b, t, d = x.shape
        q, k, v = self.qkv(x).view(b, t, 3, self.heads, self.dim).permute(2, 0, 3, 1, 4)  # (B, H, T, D)
        q, k = feature_map(q), feature_map(k)
        if mask is not None:
            k = k * mask[:, None, :, None]  # padded frames contribute nothing
        causal = torch.ones(t, t, dtype=torch.bool, device=x.device).tril()
        weights = (q @ k.transpose(-1, -2)).masked_fill(~causal, 0.0)
        numerator, denominator = weights @ v, weights.sum(-1)
        if state is not None:
            s, z = state
            numerator = numerator + q @ s
            denominator = denominator + (q * z[:, :, None]).sum(-1)
        else:
            s = torch.zeros(b, self.heads, self.dim, self.dim, device=x.device, dtype=x.dtype)
            z = torch.zeros(b, self.heads, self.dim, device=x.device, dtype=x.dtype)
        out = numerator / (denominator[..., None] + EPS)
        new_state = (s + k.transpose(-1, -2) @ v, z + k.sum(2))
        return self.out(out.transpose(1, 2).reshape(b, t, d)), new_state


class CrossAttention(nn.Module):
    """Softmax attention from frames to a small memory (the latents), with a per-frame mask."""

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)

    def forward(self, x, memory, allowed):
        """x (B, T, d), memory (B, M, d), allowed (B, T, M) bool."""
        mask = (~allowed).repeat_interleave(self.attn.num_heads, dim=0)
        return self.attn(x, memory, memory, attn_mask=mask, need_weights=False)[0]


class FeedForward(nn.Sequential):
    def __init__(self, d, ff, dropout):
        super().__init__(nn.Linear(d, ff), nn.GELU(), nn.Dropout(dropout), nn.Linear(ff, d))


class RecurrentLayer(nn.Module):
    """Pre-LN block: causal linear self-attention, optional cross-attention, feed-forward."""

    def __init__(self, cfg: ModelConfig, cross: bool):
        super().__init__()
        d = cfg.d_model
        self.norm1, self.self_attn = nn.LayerNorm(d), CausalLinearAttention(d, cfg.heads)
        self.cross = CrossAttention(d, cfg.heads) if cross else None
        self.norm2 = nn.LayerNorm(d) if cross else None
        self.norm3, self.ff = nn.LayerNorm(d), FeedForward(d, cfg.ff, cfg.dropout)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x, mask=None, state=None, memory=None, allowed=None):
        h, state = self.self_attn(self.norm1(x), mask, state)
        x = x + self.drop(h)
        if self.cross is not None:
            x = x + self.drop(self.cross(self.norm2(x), memory, allowed))
        return x + self.drop(self.ff(self.norm3(x))), state


def kl_divergence(mu, logvar, mask):
    """ACTOR's KL to N(0, I): summed over latent dimensions and over the valid items of the batch."""
    kl = -0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(-1)
    return (kl * mask).sum()


class FeatureScale(nn.Module):
    """The training data's per-feature mean and scale: networks read and write standardised features.

    A feature that hardly moves in the data (a hand, the translation of fits without one) gets a scale of
    at least ``floor``, so that small errors on it are not blown up.
    """

    def __init__(self, features: int, floor: float = 0.1):
        super().__init__()
        self.floor = floor
        self.register_buffer("mean", torch.zeros(features))
        self.register_buffer("std", torch.ones(features))

    def fit(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.mean.copy_(mean)
        self.std.copy_(std.clamp_min(self.floor))

    def unit(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def real(self, y: torch.Tensor) -> torch.Tensor:
        return y * self.std + self.mean


def reconstruction(out, x, mask):
    """MSE over the valid frames (6D pose and translation)."""
    weights = mask[..., None].float()
    return ((out - x) ** 2 * weights).sum() / (weights.sum() * x.shape[-1]).clamp_min(1)


class RTVAE(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.scale = FeatureScale(cfg.features)
        self.pose_in = nn.Linear(cfg.features, d)
        self.action = nn.Embedding(cfg.num_classes, d)
        self.order = nn.Linear(d, d)  # place(k) = order(sinusoid(k)): an action's index in the list
        self.unknown = nn.Parameter(torch.randn(d) * 0.02)  # a frame whose action is not given
        self.encoder = nn.ModuleList(RecurrentLayer(cfg, cross=False) for _ in range(cfg.layers))
        self.encoder_norm = nn.LayerNorm(d)
        self.mu, self.logvar = nn.Linear(d, d), nn.Linear(d, d)
        self.decoder = nn.ModuleList(RecurrentLayer(cfg, cross=True) for _ in range(cfg.layers))
        self.decoder_norm = nn.LayerNorm(d)
        self.pose_out = nn.Linear(d, cfg.features)

    def place(self, index: torch.Tensor) -> torch.Tensor:
        """(...) integer or fractional action indices -> (..., d)."""
        return self.order(positional(index, self.cfg.d_model))

    def actions(self, labels: torch.Tensor) -> torch.Tensor:
        """(B, K) ordered labels -> (B, K, d): each action's class embedding plus its place in the list."""
        return self.action(labels) + self.place(torch.arange(labels.shape[1], device=labels.device))

    # -- encoder ---------------------------------------------------------------------------------
    def encode(self, batch):
        x, mask, membership = batch["x"], batch["mask"], batch["membership"].float()
        t = torch.arange(x.shape[1], device=x.device)
        h = self.pose_in(self.scale.unit(x)) + membership @ self.actions(batch["labels"]) + positional(t, self.cfg.d_model)
        for layer in self.encoder:
            h, _ = layer(h, mask)
        h = self.encoder_norm(h)
        return self.mu(h), self.logvar(h)

    def _action_stats(self, mu, logvar, batch):
        """Per-action statistics (B, K, d): at the action's last frame, or averaged over its frames."""
        membership = batch["membership"].float()
        if self.cfg.latent_stats == "average":
            weights = membership / membership.sum(1, keepdim=True).clamp_min(1)
            return weights.transpose(1, 2) @ mu, weights.transpose(1, 2) @ logvar
        last = batch["action_end"].clamp_min(1) - 1  # (B, K)
        index = last[..., None].expand(-1, -1, mu.shape[-1])
        return mu.gather(1, index), logvar.gather(1, index)

    def _sequence_stats(self, mu, logvar, batch):
        mask = batch["mask"].float()
        if self.cfg.latent_stats == "average":
            weights = (mask / mask.sum(1, keepdim=True).clamp_min(1))[:, None]
            return weights @ mu, weights @ logvar
        last = (batch["lengths"] - 1).clamp_min(0)[:, None, None].expand(-1, 1, mu.shape[-1])
        return mu.gather(1, last), logvar.gather(1, last)

    # -- latents -> memory -----------------------------------------------------------------------
    def memory(self, batch, sample: bool = True):
        """Encode a batch: the decoder's memory (B, M, d), which frame sees which item (B, T, M), and the KL."""
        mu, logvar = self.encode(batch)
        per = self.cfg.latent_per
        if per == "action":
            mu, logvar = self._action_stats(mu, logvar, batch)
            valid = batch["label_mask"].float()
        elif per == "sequence":
            mu, logvar = self._sequence_stats(mu, logvar, batch)
            valid = torch.ones(mu.shape[:2], device=mu.device)
        else:
            valid = batch["mask"].float()
        z = mu + (torch.randn_like(mu) * (0.5 * logvar).exp() if sample else 0)
        kl = kl_divergence(mu, logvar, valid)
        return self._memory_from(z, batch) + (kl,)

    def _memory_from(self, z, batch):
        """The memory: each latent plus its action's embedding and place (per sequence: the one latent plus
        each of the k); and which frames see which memory items."""
        labels, label_mask, membership = batch["labels"], batch["label_mask"], batch["membership"]
        b, t = membership.shape[:2]
        actions = self.actions(labels)
        if self.cfg.latent_per == "frame":  # a latent per frame, with the embeddings of the actions active there
            memory = z + membership.float() @ actions
            allowed = torch.eye(t, dtype=torch.bool, device=z.device).expand(b, t, t)
        else:
            memory = z + actions
            allowed = label_mask[:, None, :].expand(b, t, -1)
            if not self.cfg.look_back_ahead:  # each frame sees only its own action's latent
                own = membership & label_mask[:, None, :]
                allowed = torch.where(own.any(-1, keepdim=True), own, allowed)
        return memory, allowed | ~allowed.any(-1, keepdim=True)  # a frame that may see nothing sees all

    # -- decoder ---------------------------------------------------------------------------------
    def queries(self, batch, start: int, length: int) -> torch.Tensor:
        """Queries (B, length, d) of frames [start, start + length) of sequences of ``lengths`` frames: the
        timestamp, the progress in action units and, where ``spans``, the frame's own actions (else "unknown")."""
        labels, membership = batch["labels"], batch["membership"].float()
        t = torch.arange(start, start + length, device=labels.device)
        count, total = batch["label_mask"].sum(1, keepdim=True), batch["lengths"][:, None]
        progress = (t + 0.5) * count / total - 0.5  # the index of the frame's action, were the frames split evenly
        own = (membership / membership.sum(-1, keepdim=True).clamp_min(1)) @ self.actions(labels)
        span = torch.where(batch["spans"][:, None, None], own, self.unknown)
        return positional(t, self.cfg.d_model) + self.place(progress) + span

    def decode(self, memory, allowed, queries, state=None, mask=None):
        """Decode the frames of ``queries``, carrying the recurrent ``state`` from the frames before."""
        h, new_state = queries, []
        for layer, s in zip(self.decoder, state or [None] * len(self.decoder)):
            h, s = layer(h, mask, s, memory, allowed)
            new_state.append(s)
        return self.pose_out(self.decoder_norm(h)), new_state

    def forward(self, batch, sample: bool = True):
        memory, allowed, kl = self.memory(batch, sample)
        out, _ = self.decode(memory, allowed, self.queries(batch, 0, batch["x"].shape[1]), mask=batch["mask"])
        rc = reconstruction(out, self.scale.unit(batch["x"]), batch["mask"])  # in standardised features
        return self.scale.real(out), {"rc": rc, "kl": kl, "loss": rc + self.cfg.kl_weight * kl}

    @torch.no_grad()
    def generate(self, labels: torch.Tensor, frames: int, chunk: int = 64, generator=None, ends=None):
        """Yield (n, F) feature blocks, ``chunk`` frames at a time, of ``frames`` frames of the ordered actions
        ``labels`` (K,). ``ends``: the K cumulative end frames of the actions, or None (only the total length
        is known; the latents per frame and the no-look-back-ahead masks then split the frames evenly).

        The decoder runs as a recurrence: its state has a fixed size, so memory does not grow with frames.
        """
        check_ends(ends, len(labels), frames)
        device = labels.device
        k, d = len(labels), self.cfg.d_model
        batch = {"labels": labels[None], "label_mask": torch.ones(1, k, dtype=torch.bool, device=device),
                 "lengths": torch.tensor([frames], device=device),
                 "spans": torch.tensor([ends is not None], device=device)}
        shape = (1, 1 if self.cfg.latent_per == "sequence" else k, d)
        z = torch.randn(shape, generator=generator, device=device) if self.cfg.latent_per != "frame" else None
        state = None
        for start in range(0, frames, chunk):
            length = min(chunk, frames - start)
            owner = owners(torch.arange(start, start + length, device=device), k, frames, ends)
            batch["membership"] = F.one_hot(owner, k).bool()[None]
            latents = z if z is not None else torch.randn((1, length, d), generator=generator, device=device)
            memory, allowed = self._memory_from(latents, batch)
            out, state = self.decode(memory, allowed, self.queries(batch, start, length), state)
            yield self.scale.real(out[0])


class ActorVAE(nn.Module):
    """ACTOR (Petrovich et al. 2021) and the paper's ACTOR-Multi baseline.

    Softmax transformers over a fixed-length window. ``actor``: per-class mu and sigma query tokens,
    one latent plus a per-class bias as the decoder's memory. ``actor-multi``: M pairs of query tokens
    (one per action slot) give M sub-latents of size d / M, concatenated into one latent.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.slots = cfg.max_actions if cfg.model == "actor-multi" else 1
        self.sub = d // self.slots
        self.scale = FeatureScale(cfg.features)
        self.pose_in = nn.Linear(cfg.features, d)
        self.mu_query = nn.Embedding(cfg.num_classes, d)
        self.sigma_query = nn.Embedding(cfg.num_classes, d)
        self.slot = nn.Embedding(self.slots, d)
        self.bias = nn.Embedding(cfg.num_classes, self.sub)
        layer = dict(d_model=d, nhead=cfg.heads, dim_feedforward=cfg.ff, dropout=cfg.dropout, activation="gelu",
                     batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(nn.TransformerEncoderLayer(**layer), cfg.layers, enable_nested_tensor=False)
        self.decoder = nn.TransformerDecoder(nn.TransformerDecoderLayer(**layer), cfg.layers)
        self.mu, self.logvar = nn.Linear(d, self.sub), nn.Linear(d, self.sub)
        self.pose_out = nn.Linear(d, cfg.features)

    def _slots(self, batch):
        labels, valid = batch["labels"][:, : self.slots], batch["label_mask"][:, : self.slots]
        pad = self.slots - labels.shape[1]
        if pad > 0:
            labels = F.pad(labels, (0, pad))
            valid = F.pad(valid, (0, pad))
        return labels, valid

    def memory(self, batch, sample: bool = True):
        x, mask = batch["x"], batch["mask"]
        labels, valid = self._slots(batch)
        slot = self.slot.weight[None]
        queries = torch.cat([self.mu_query(labels) + slot, self.sigma_query(labels) + slot], dim=1)
        t = torch.arange(x.shape[1], device=x.device)
        h = torch.cat([queries, self.pose_in(self.scale.unit(x)) + positional(t, self.cfg.d_model)], dim=1)
        padding = torch.cat([~valid, ~valid, ~mask], dim=1)
        h = self.encoder(h, src_key_padding_mask=padding)
        mu, logvar = self.mu(h[:, : self.slots]), self.logvar(h[:, self.slots: 2 * self.slots])
        z = mu + (torch.randn_like(mu) * (0.5 * logvar).exp() if sample else 0)
        kl = kl_divergence(mu, logvar, valid.float())
        return self._memory_from(z, labels, valid), None, kl

    def _memory_from(self, z, labels, valid):
        """One memory token: the sub-latents, each plus its action's bias; empty slots are zero."""
        return ((z + self.bias(labels)) * valid[..., None]).reshape(z.shape[0], 1, -1)

    def decode(self, memory, length: int, mask=None):
        t = torch.arange(length, device=memory.device)
        queries = positional(t, self.cfg.d_model).expand(memory.shape[0], -1, -1)
        h = self.decoder(queries, memory, tgt_key_padding_mask=None if mask is None else ~mask)
        return self.pose_out(h)

    def forward(self, batch, sample: bool = True):
        memory, _, kl = self.memory(batch, sample)
        out = self.decode(memory, batch["x"].shape[1], batch["mask"])
        rc = reconstruction(out, self.scale.unit(batch["x"]), batch["mask"])  # in standardised features
        return self.scale.real(out), {"rc": rc, "kl": kl, "loss": rc + self.cfg.kl_weight * kl}

    @torch.no_grad()
    def generate(self, labels: torch.Tensor, frames: int, chunk: int = 0, generator=None, ends=None):
        """All ``frames`` frames in one shot (attention over all of them: time and memory grow as frames^2).
        ``ends`` is checked but not used: the baseline, as the paper defines it, has no timing input."""
        check_ends(ends, len(labels), frames)
        if len(labels) > self.slots:
            raise ValueError(f"{self.cfg.model} takes at most {self.slots} action(s), got {len(labels)}")
        device = labels.device
        padded = F.pad(labels, (0, self.slots - len(labels)))[None]
        valid = (torch.arange(self.slots, device=device) < len(labels))[None]
        z = torch.randn((1, self.slots, self.sub), generator=generator, device=device)
        yield self.scale.real(self.decode(self._memory_from(z, padded, valid), frames)[0])


def build(cfg: ModelConfig) -> nn.Module:
    return RTVAE(cfg) if cfg.model.startswith("rtvae") else ActorVAE(cfg)
