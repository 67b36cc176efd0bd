"""RTVAE-Multi (Briq et al., section 3) and the ACTOR baselines, in plain PyTorch.

RTVAE-Multi: a recurrent linear-attention transformer VAE. The encoder reads, frame by frame, the pose
plus the embeddings of the actions active at that frame plus a positional embedding, and gives mu and
sigma per frame; the statistics at the last frame of each action give one latent per action. The decoder
sees the stack of all k latents, each plus its action's embedding ("look-back-ahead"), through
cross-attention, and attends causally to the frames before it (linear attention, so it runs as a
recurrence with a state of constant size).

Timing. As in the paper, the decoder is not told which frames belong to which action (``timing =
"none"``, the default): it decides. ``durations = "learned"``: a head reads each action's share of the
frames off its latent and action (a softmax over the list), trained on the annotated shares of the
window's partition (``duration_loss``, the KL of the true shares to the predicted); at generation the
latents drawn from the prior decide them, so durations vary from draw to draw as a class's do. The
bounds decided, B_k, set each query's progress through the actions in action units, k + (t + 1/2 -
B_{k-1}) / (B_k - B_{k-1}) - 1/2 (``progress``), and cross-attention prefers, by a learned amount per
head, the action that progress is in (``pull``). In training the decoder follows the annotated
partition while the head learns to predict it; it follows the head's bounds otherwise. ``durations =
"even"`` splits the frames evenly instead (the progress is then (t + 1/2) K / T - 1/2, which needs only
the length T and the number of actions K). ``timing = "spans"`` is the option for fixed durations: each
query also carries the embedding of its own action where the spans are given (in training for all but a
``span_dropout`` share of the items; at generation when the caller gives ``ends``), and the bounds are
the given ones; else a learned "unknown" vector.

Order. Softmax cross-attention over a set of latents cannot tell [A, B, C] from [C, B, A], so every
action embedding (encoder input and decoder memory item) carries its place k in the list: ``place(k)``,
a learned projection of a sinusoid of k, defined for any number of actions.

Prior. Each action latent has a learned prior of its class, p(z | a) = N(m_a, s_a^2) (``prior =
"class"``), shifted by its place in the list and the frames per action (both known at generation),
fitted by the KL term itself: the class identity of the posteriors goes into m_a instead of costing KL,
and z ~ p(z | a) lands where the decoder was trained. ``prior = "standard"`` is N(0, I).
The KL is summed over the latents and divided by the number of actions (nats per action), weighted
by ``kl_weight``: a model with one latent per action and one with a latent per sequence pay the same
price per nat of what their latents carry about a window.

Ablations, each one change: ``latent_stats = "average"`` (statistics averaged over the action's frames),
``latent_per = "frame"`` (every frame draws its own sample of each action's latent), ``latent_per =
"sequence"`` (one latent for the sequence, plus each action's embedding; its prior is the mean of its
actions' class priors), ``look_back_ahead = false`` (a frame sees only its own action's latent: of the
bounds it follows), ``durations = "even"`` (no duration head: an even split), ``progress = false`` and
``pull = false`` (the queries carry the timestamp alone, and attention has no preference).

``rtvae-single`` is the same network trained on single-action windows (the paper's RTVAE-Single).
Baselines: ``actor`` (ACTOR: softmax transformer VAE, one action, one-shot over the window) and
``actor-multi`` (at most M = ``max_actions`` actions, the latent split into M sub-vectors of size
``sub_latent``, d/M by default as in the paper; at most 8 actions per sequence). Neither takes spans.

Batches (``data.collate``): x (B, T, F) features, mask (B, T) valid frames, lengths (B,), labels (B, K)
action classes in order, label_mask (B, K), membership (B, T, K) frame t inside action k, ends (B, K)
the annotated partition's cumulative ends, spans (B,).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..core import params as settings
from .data import each_keeps_a_frame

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
    timing: str = "none"  # rtvae: the decoder finds each action's frames itself, or "spans": it can be told them
    prior: str = "class"  # the latents' prior: learned per class N(m_a, s_a), or "standard" N(0, I)
    latent_stats: str = "last"  # rtvae: mu/sigma of an action from its last frame, or the average over it
    latent_per: str = "action"  # rtvae: a latent per action, a draw per frame, or one per sequence
    look_back_ahead: bool = True  # rtvae: every frame sees all k latents (else only its own action's)
    durations: str = "learned"  # rtvae untimed: each action's share of the frames read off its latent, or "even"
    progress: bool = True  # rtvae: each query carries its progress through the actions (in action units)
    pull: bool = True  # rtvae: cross-attention prefers, by a learned amount per head, the action of that progress
    sub_latent: int = 0  # actor-multi: the size of each of the M sub-latents (0: d_model / M, the paper's)
    max_actions: int = 8  # at most this many actions per training window; actor-multi: M
    min_frames: int = 60  # training windows: min(min_frames, num_frames)..num_frames frames, drawn per item
    num_frames: int = 240
    kl_weight: float = 3e-3  # the weight of the KL per latent (nats), against the standardised MSE

    def __post_init__(self):
        for name, value in self.as_dict().items():  # the same checks as the settings files and --set
            settings.coerce(f"model.{name}", value, value)
        actor_multi = self.model == "actor-multi" and not self.sub_latent
        if self.d_model % self.heads or (actor_multi and self.d_model % self.max_actions):
            raise settings.SettingError(f"d_model={self.d_model}: must divide by heads={self.heads}"
                                        + (f" and by max_actions={self.max_actions}" if actor_multi else ""))

    @property
    def single(self) -> bool:
        """Trained on single-action windows."""
        return self.model in ("actor", "rtvae-single")

    @property
    def takes_spans(self) -> bool:
        """Whether the model follows given action spans (only RTVAE trained with timing "spans")."""
        return self.model.startswith("rtvae") and self.timing == "spans"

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


def even_membership(t: torch.Tensor, label_mask: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """(B, len(t), K) membership of the frames t in an even split of each item's frames into its actions."""
    count = label_mask.sum(1, keepdim=True)
    owner = torch.minimum(t[None] * count // lengths[:, None].clamp_min(1), (count - 1).clamp_min(0))
    inside = t[None] < lengths[:, None]
    return F.one_hot(owner, label_mask.shape[1]).bool() & inside[..., None]


def even_bounds(lengths: torch.Tensor, label_mask: torch.Tensor) -> torch.Tensor:
    """(B, K) the cumulative end frame of each action in an even split of each item's frames (padding: the
    length)."""
    count = label_mask.sum(1, keepdim=True).clamp_min(1)
    k = torch.arange(1, label_mask.shape[1] + 1, device=label_mask.device)
    total = lengths[:, None].float()
    return torch.where(label_mask, total * k / count, total)


def share_bounds(logits: torch.Tensor, label_mask: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """(B, K) cumulative end frames from each action's share of the frames, softmax(``logits``) over the
    item's actions (padding: the length)."""
    shares = logits.masked_fill(~label_mask, float("-inf")).softmax(1).nan_to_num(0.0)
    ends = shares.cumsum(1) * lengths[:, None].float()
    return torch.where(label_mask, ends, lengths[:, None].float())


def shares_of(bounds: torch.Tensor, label_mask: torch.Tensor) -> torch.Tensor:
    """(B, K) each action's share of its item's frames, from cumulative ``bounds`` (0 for padding)."""
    starts = F.pad(bounds[:, :-1], (1, 0))
    total = bounds.gather(1, (label_mask.sum(1, keepdim=True) - 1).clamp_min(0)).clamp_min(EPS)
    return torch.where(label_mask, (bounds - starts) / total, 0.0)


def where_in(bounds: torch.Tensor, label_mask: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The action (B, len(t)) each frame t lies in, of the cumulative ``bounds`` (B, K), and its progress
    through the actions in action units: k + (t + 1/2 - start_k) / (end_k - start_k) - 1/2, the index of
    its action at the action's middle frame (with even bounds, (t + 1/2) K / T - 1/2). Differentiable in
    the bounds."""
    count = label_mask.sum(1, keepdim=True)
    owner = (t[None, :, None] >= bounds[:, None, :]).sum(-1)
    owner = torch.minimum(owner, (count - 1).clamp_min(0))
    starts = F.pad(bounds[:, :-1], (1, 0))
    start, end = starts.gather(1, owner), bounds.gather(1, owner)
    return owner, owner + (t[None] + 0.5 - start) / (end - start).clamp_min(1e-3) - 0.5


def duration_loss(bounds: torch.Tensor, ends: torch.Tensor, label_mask: torch.Tensor) -> torch.Tensor:
    """KL(true || predicted) of each window's shares of its frames, the true from the partition ``ends``
    (B, K), the predicted from ``bounds``; the mean over the windows (0 for one action)."""
    true, predicted = shares_of(ends.float(), label_mask), shares_of(bounds, label_mask)
    terms = torch.where(label_mask, true * (true.clamp_min(EPS).log() - predicted.clamp_min(EPS).log()), 0.0)
    return terms.sum(1).mean()


def spans_membership(t: torch.Tensor, ends: torch.Tensor, label_mask: torch.Tensor) -> torch.Tensor:
    """(B, len(t), K) membership of the frames t in the actions of cumulative ``ends`` (B, K)."""
    ends = torch.where(label_mask, ends, ends.new_tensor(torch.iinfo(torch.long).max))
    owner = torch.searchsorted(ends.contiguous(), t[None].expand(len(ends), -1).contiguous(), right=True)
    return F.one_hot(owner.clamp_max(ends.shape[1] - 1), ends.shape[1]).bool() & label_mask[:, None, :] & \
        (owner < label_mask.sum(1, keepdim=True))[..., None]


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
        weights = (q @ k.transpose(-1, -2)).tril_()  # causal: the same values as masking the rest, in place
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
    """Softmax attention from each frame to a small memory of K items, with a per-frame mask.

    The memory is shared by the frames (B, K, d) or is each frame's own (B, T, K, d). ``distance``
    (B, T, K), when given, lowers each head's score of an item by a learned multiple of it: a soft
    preference for nearby items that the content of the scores can overrule."""

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.heads, self.dim = heads, d // heads
        self.q, self.kv, self.out = nn.Linear(d, d), nn.Linear(d, 2 * d), nn.Linear(d, d)
        self.locality = nn.Parameter(torch.zeros(heads))  # softplus: the weight of the distance, per head

    def forward(self, x, memory, allowed, distance=None):
        """x (B, T, d), memory (B, K, d) or (B, T, K, d), allowed (B, T, K) bool."""
        b, t, d = x.shape
        if memory.dim() == 3:
            memory = memory[:, None]
        q = self.q(x).view(b, t, 1, self.heads, self.dim)
        k, v = self.kv(memory).view(*memory.shape[:3], 2, self.heads, self.dim).unbind(3)  # (B, T|1, K, H, D)
        scores = (q * k).sum(-1) / math.sqrt(self.dim)  # (B, T, K, H)
        if distance is not None:
            scores = scores - F.softplus(self.locality) * distance[..., None]
        weights = scores.masked_fill(~allowed[..., None], float("-inf")).softmax(2)
        return self.out((weights[..., None] * v).sum(2).reshape(b, t, d))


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

    def forward(self, x, mask=None, state=None, memory=None, allowed=None, distance=None):
        h, state = self.self_attn(self.norm1(x), mask, state)
        x = x + self.drop(h)
        if self.cross is not None:
            x = x + self.drop(self.cross(self.norm2(x), memory, allowed, distance))
        return x + self.drop(self.ff(self.norm3(x))), state


def gaussian_kl(mu, logvar, prior_mu, prior_logvar) -> torch.Tensor:
    """KL(N(mu, e^logvar) || N(prior_mu, e^prior_logvar)) of diagonal Gaussians, summed over the last axis."""
    return 0.5 * (prior_logvar - logvar + (logvar.exp() + (mu - prior_mu) ** 2) / prior_logvar.exp() - 1).sum(-1)


class Prior(nn.Module):
    """The latents' prior: learned per class (``class``), or N(0, I) (``standard``).

    ``class``: p(z | a) = N(m_a, s_a^2), shifted by a learned linear function of what generation is also
    given: the latent's place k in the list and the frames per action, T / K (both as sinusoids), so that
    a latent's share of the timing is drawn as the encoder gives it. Both parts start at zero: N(0, I).
    """

    def __init__(self, num_classes: int, size: int, kind: str):
        super().__init__()
        self.size = size
        self.table = nn.Embedding(num_classes, 2 * size) if kind == "class" else None
        self.context = nn.Linear(2 * size, 2 * size) if kind == "class" else None
        if self.table is not None:
            for weight in (self.table.weight, self.context.weight, self.context.bias):
                nn.init.zeros_(weight)

    def forward(self, labels: torch.Tensor | None, shape, span: torch.Tensor | None = None, device=None):
        """(mu, logvar) of shape (*shape, size): per class and place when ``labels`` (shape; places on the
        last axis) are given and the prior is learned; ``span`` (B,): each item's frames per action. N(0, I)
        is on ``device``, else the labels'."""
        if self.table is None or labels is None:
            zeros = torch.zeros(*shape, self.size, device=device if labels is None else labels.device)
            return zeros, zeros
        out = self.table(labels)
        if span is not None:
            place = positional(torch.arange(labels.shape[-1], device=labels.device), self.size)
            length = positional(span, self.size).view(len(span), *[1] * (labels.dim() - 1), self.size)
            out = out + self.context(torch.cat([place.expand(*labels.shape, -1), length.expand(*labels.shape, -1)], -1))
        return out.chunk(2, -1)

    def pooled(self, labels: torch.Tensor, label_mask: torch.Tensor, span: torch.Tensor):
        """(mu, logvar) of shape (B, 1, size): the prior of one latent for each item's whole list, the mean of
        its actions' priors (each at its place)."""
        weights = (label_mask.float() / label_mask.sum(1, keepdim=True).clamp_min(1))[..., None]
        return tuple((weights * part).sum(1, keepdim=True) for part in self.forward(labels, labels.shape, span))

    def sample(self, labels: torch.Tensor | None, shape, generator=None, device=None, span=None,
               stats=None) -> torch.Tensor:
        """A draw of ``shape`` latents: of ``labels``' priors, or of given ``stats`` (mu, logvar)."""
        mu, logvar = stats if stats is not None else self.forward(labels, shape, span, device)
        noise = torch.randn((*shape, self.size), generator=generator, device=device or mu.device)
        return mu.to(noise.device) + noise * (0.5 * logvar.to(noise.device)).exp()


def frames_per_action(lengths: torch.Tensor, label_mask: torch.Tensor) -> torch.Tensor:
    """(B,) each item's frames per action, T / K."""
    return lengths.float() / label_mask.sum(1).clamp_min(1)


def per_action(kl: torch.Tensor, valid: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """The KL (nats) of the valid latents of a batch over its number of ``actions``: every model, one latent
    per action or one per sequence, pays the same weight per nat of what its latents carry about a window."""
    return (kl * valid.float()).sum() / actions.float().sum().clamp_min(1)


def to_steps(x: torch.Tensor) -> torch.Tensor:
    """Features (..., T, F) whose translation (the last three columns, from frame 0) becomes each frame's step
    from the frame before (0 on the first frame)."""
    out = x.clone()
    out[..., 1:, -3:] = x[..., 1:, -3:] - x[..., :-1, -3:]
    out[..., :1, -3:] = 0
    return out


def from_steps(y: torch.Tensor, start: torch.Tensor | None = None) -> torch.Tensor:
    """The inverse of ``to_steps``: the steps summed into the translation from frame 0, or from ``start`` (..., 3)
    (where the frames before ended)."""
    out = y.clone()
    out[..., -3:] = y[..., -3:].cumsum(-2) + (0 if start is None else start[..., None, :])
    return out


class FeatureScale(nn.Module):
    """The training data's per-feature mean and scale: networks read and write standardised features.

    A feature that hardly moves in the data (a hand, the translation of fits without one) gets a scale of
    at least ``floor``, so that small errors on it are not blown up. With ``steps``, the translation is read
    and written as each frame's step (``to_steps``), whose scale is at least ``STEP_FLOOR``: a body moves by the
    same step in every frame of a walk, wherever the frame lies in its window, which a recurrent decoder can
    go on making for any number of frames; the written steps are summed back into the translation.
    """

    STEP_FLOOR = 0.002  # metres per frame: 6 cm/s at 30 fps

    def __init__(self, features: int, floor: float = 0.1, steps: bool = False):
        super().__init__()
        self.floor, self.steps = floor, steps
        self.register_buffer("mean", torch.zeros(features))
        self.register_buffer("std", torch.ones(features))

    def fit(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """From the per-feature mean and standard deviation of the features as the network reads them. Steps are
        scaled about 0 (their root mean square), not about their mean: a network's neutral output is then a body
        that stays where it is, not one that drifts at the data's mean velocity."""
        mean, std, floor = mean.clone(), std.clone(), torch.full_like(std, self.floor)
        if self.steps:
            std[-3:] = (std[-3:] ** 2 + mean[-3:] ** 2).sqrt()
            mean[-3:], floor[-3:] = 0, self.STEP_FLOOR
        self.mean.copy_(mean)
        self.std.copy_(torch.maximum(std, floor))

    def unit(self, x: torch.Tensor) -> torch.Tensor:
        return ((to_steps(x) if self.steps else x) - self.mean) / self.std

    def real(self, y: torch.Tensor, start: torch.Tensor | None = None) -> torch.Tensor:
        """Features in real units, the translation from frame 0 or from ``start`` (with ``steps``)."""
        x = y * self.std + self.mean
        return from_steps(x, start) if self.steps else x


def reconstruction(out, x, mask):
    """MSE over the valid frames (6D pose and translation)."""
    weights = mask[..., None].float()
    return ((out - x) ** 2 * weights).sum() / (weights.sum() * x.shape[-1]).clamp_min(1)


class Latents:
    """A batch's latent statistics: mu and logvar (B, N, d), their prior's, which are valid (B, N), and the
    actions they stand for (B, K) (the valid latents, unless one latent stands for a whole list)."""

    def __init__(self, mu, logvar, prior_mu, prior_logvar, valid, actions=None):
        self.mu, self.logvar, self.prior_mu, self.prior_logvar, self.valid = mu, logvar, prior_mu, prior_logvar, valid
        self.actions = valid if actions is None else actions

    def kl(self) -> torch.Tensor:
        """The KL per action (nats)."""
        return per_action(gaussian_kl(self.mu, self.logvar, self.prior_mu, self.prior_logvar), self.valid,
                          self.actions)

    def draw(self, sample: bool) -> torch.Tensor:
        return self.mu + (torch.randn_like(self.mu) * (0.5 * self.logvar).exp() if sample else 0)


class RTVAE(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.scale = FeatureScale(cfg.features, steps=True)
        self.pose_in = nn.Linear(cfg.features, d)
        self.action = nn.Embedding(cfg.num_classes, d)
        self.order = nn.Linear(d, d)  # place(k) = order(sinusoid(k)): an action's index in the list
        if cfg.timing == "spans":
            self.unknown = nn.Parameter(torch.randn(d) * 0.02)  # a frame whose action is not given
        self.encoder = nn.ModuleList(RecurrentLayer(cfg, cross=False) for _ in range(cfg.layers))
        self.encoder_norm = nn.LayerNorm(d)
        self.mu, self.logvar = nn.Linear(d, d), nn.Linear(d, d)
        self.prior = Prior(cfg.num_classes, d, cfg.prior)
        if cfg.durations == "learned":
            self.duration = nn.Linear(d, 1)  # each action's share of the frames (a logit), off its latent
        self.decoder = nn.ModuleList(RecurrentLayer(cfg, cross=True) for _ in range(cfg.layers))
        self.decoder_norm = nn.LayerNorm(d)
        self.pose_out = nn.Linear(d, cfg.features)

    @property
    def takes_spans(self) -> bool:
        return self.cfg.takes_spans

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

    def latents(self, batch) -> Latents:
        """The posterior of each latent (per action, or one per sequence) and its prior."""
        mu, logvar = self.encode(batch)
        if self.cfg.latent_per == "sequence":
            mask = batch["mask"].float()
            if self.cfg.latent_stats == "average":
                weights = (mask / mask.sum(1, keepdim=True).clamp_min(1))[:, None]
                mu, logvar = weights @ mu, weights @ logvar
            else:
                last = (batch["lengths"] - 1).clamp_min(0)[:, None, None].expand(-1, 1, mu.shape[-1])
                mu, logvar = mu.gather(1, last), logvar.gather(1, last)
            span = frames_per_action(batch["lengths"], batch["label_mask"])
            return Latents(mu, logvar, *self.prior.pooled(batch["labels"], batch["label_mask"], span),
                           torch.ones(mu.shape[:2], device=mu.device), batch["label_mask"])
        membership = batch["membership"].float()
        if self.cfg.latent_stats == "average":
            weights = membership / membership.sum(1, keepdim=True).clamp_min(1)
            mu, logvar = weights.transpose(1, 2) @ mu, weights.transpose(1, 2) @ logvar
        else:
            last = (batch["action_end"].clamp_min(1) - 1)[..., None].expand(-1, -1, mu.shape[-1])  # (B, K, d)
            mu, logvar = mu.gather(1, last), logvar.gather(1, last)
        span = frames_per_action(batch["lengths"], batch["label_mask"])
        return Latents(mu, logvar, *self.prior(batch["labels"], batch["labels"].shape, span), batch["label_mask"])

    # -- latents -> memory -----------------------------------------------------------------------
    def memory(self, batch, sample: bool = True):
        """Encode a batch: the decoder's memory, which frame sees which item (B, T, K), the batch with the
        bounds the decoder follows, and the losses kl (per action) and duration (durations "learned")."""
        latents = self.latents(batch)
        z = latents.draw(sample)
        if self.cfg.latent_per == "frame" and sample:  # a draw per frame of each action's posterior
            t = batch["x"].shape[1]
            noise = torch.randn(z.shape[0], t, *z.shape[1:], device=z.device)
            z = latents.mu[:, None] + noise * (0.5 * latents.logvar[:, None]).exp()
        predicted = self.durations(batch, latents.mu if z.dim() == 4 else z)
        # Training, the decoder follows the annotated partition while the head learns to predict it;
        # otherwise it follows the head's (or the given spans).
        follows = batch["ends"].float() if self.training and self.cfg.durations == "learned" else predicted
        batch = {**batch, "bounds": self._told(batch, follows).detach()}
        memory, allowed = self._memory_from(z, batch, 0, batch["membership"].shape[1])
        losses = {"kl": latents.kl()}
        if self.cfg.durations == "learned":
            losses["duration"] = duration_loss(predicted, batch["ends"], batch["label_mask"])
        return memory, allowed, batch, losses

    def durations(self, batch, z: torch.Tensor) -> torch.Tensor:
        """(B, K) the cumulative end frame of each action that the decoder decides from the latents z (B, K|1,
        d): each action's share of the frames read off its latent and action (durations "learned"), else an
        even split."""
        label_mask, lengths = batch["label_mask"], batch["lengths"]
        if self.cfg.durations != "learned":
            return even_bounds(lengths, label_mask)
        logits = self.duration(z + self.actions(batch["labels"])).squeeze(-1)
        return share_bounds(logits, label_mask, lengths)

    def _told(self, batch, bounds: torch.Tensor) -> torch.Tensor:
        """The bounds the decoder follows: the given spans' ends where it is told them (timing "spans")."""
        if not self.takes_spans or "ends" not in batch:
            return bounds
        return torch.where(batch["spans"][:, None], batch["ends"].to(bounds.dtype), bounds)

    def owners(self, batch, t: torch.Tensor) -> torch.Tensor:
        """(B, len(t), K) the action of each frame t as the decoder takes it, of the batch's ``bounds``."""
        owner, _ = where_in(batch["bounds"], batch["label_mask"], t)
        return F.one_hot(owner, batch["label_mask"].shape[1]).bool() & batch["label_mask"][:, None, :]

    def _memory_from(self, z, batch, start: int, n: int):
        """The memory, each latent plus its action's embedding and place (one latent per sequence: it plus
        each of the k), and which of the frames [start, start + n) sees which item (B, n, K)."""
        labels, label_mask = batch["labels"], batch["label_mask"]
        actions = self.actions(labels)
        memory = z + (actions[:, None] if z.dim() == 4 else actions)
        allowed = label_mask[:, None, :].expand(len(labels), n, -1)
        if not self.cfg.look_back_ahead:  # each frame sees only its own action's latent
            allowed = self.owners(batch, torch.arange(start, start + n, device=labels.device))
        return memory, allowed | ~allowed.any(-1, keepdim=True)  # a frame that may see nothing sees all

    # -- decoder ---------------------------------------------------------------------------------
    def queries(self, batch, start: int, membership: torch.Tensor, place: torch.Tensor | None) -> torch.Tensor:
        """Queries (B, n, d) of the frames [start, start + n) of ``membership`` (B, n, K): the timestamp and
        (``progress``) ``place`` (B, n), the frame's progress through the actions of the batch's bounds, in
        action units; with timing "spans", also the frame's own actions where the item's spans are given (else
        "unknown")."""
        labels = batch["labels"]
        t = torch.arange(start, start + membership.shape[1], device=labels.device)
        q = positional(t, self.cfg.d_model).expand(len(labels), -1, -1)
        if self.cfg.progress:
            q = q + self.place(place)
        if not self.takes_spans:
            return q
        membership = membership.float()
        own = (membership / membership.sum(-1, keepdim=True).clamp_min(1)) @ self.actions(labels)
        return q + torch.where(batch["spans"][:, None, None], own, self.unknown)

    def decode(self, memory, allowed, batch, start: int, membership, state=None, mask=None):
        """Decode the frames [start, start + n) of ``membership`` (B, n, K), carrying the recurrent ``state``
        from the frames before. With ``pull``, cross-attention prefers the action each frame's progress
        through the batch's bounds is in."""
        t = torch.arange(start, start + membership.shape[1], device=membership.device)
        place = where_in(batch["bounds"], batch["label_mask"], t)[1] if self.cfg.progress or self.cfg.pull else None
        distance = None
        if self.cfg.pull:
            places = torch.arange(batch["labels"].shape[1], device=membership.device)
            distance = (place[..., None] - places) ** 2
        h, new_state = self.queries(batch, start, membership, place), []
        for layer, s in zip(self.decoder, state or [None] * len(self.decoder)):
            h, s = layer(h, mask, s, memory, allowed, distance)
            new_state.append(s)
        return self.pose_out(self.decoder_norm(h)), new_state

    def forward(self, batch, sample: bool = True):
        """Reconstruct a batch: the output in real units and the losses, rc (standardised MSE), kl (per
        action) and duration (durations "learned")."""
        memory, allowed, batch, losses = self.memory(batch, sample)
        out, _ = self.decode(memory, allowed, batch, 0, batch["membership"], mask=batch["mask"])
        rc = reconstruction(out, self.scale.unit(batch["x"]), batch["mask"])
        return self.scale.real(out), {"rc": rc, **losses}

    @torch.no_grad()
    def reconstruct(self, batch, spans: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, T, F) the decoding of each item's posterior mean, and (B, K) the cumulative end frames its decoder
        followed (decided by the model; the given spans' only if ``spans``)."""
        batch = {**batch, "spans": torch.full_like(batch["spans"], spans and self.takes_spans)}
        memory, allowed, batch, _ = self.memory(batch, sample=False)
        out, _ = self.decode(memory, allowed, batch, 0, batch["membership"], mask=batch["mask"])
        return self.scale.real(out), batch["bounds"]

    def _conditions(self, labels, label_mask, lengths, ends):
        """The decoder's part of a batch for generation (no frames): the labels, lengths and any spans."""
        if ends is not None and not self.takes_spans:
            raise ValueError(f"this {self.cfg.model} model was trained without action spans (model.timing = "
                             f"{self.cfg.timing}): it decides each action's frames itself; give no frame counts")
        batch = {"labels": labels, "label_mask": label_mask, "lengths": lengths,
                 "spans": torch.full((len(labels),), ends is not None, device=labels.device)}
        return batch if ends is None else {**batch, "ends": ends}

    @staticmethod
    def _membership(t, batch) -> torch.Tensor:
        """(B, len(t), K): the frames t in the given spans, or in an even split when there are none."""
        if "ends" in batch:
            return spans_membership(t, batch["ends"], batch["label_mask"])
        return even_membership(t, batch["label_mask"], batch["lengths"])

    def _prior_latents(self, batch, length: int | None, generator, device):
        """Latents drawn from the prior for a batch's labels and lengths: (B, K, d) per action, (B, 1, d) per
        sequence, or per frame of a chunk of ``length`` frames (B, length, K, d)."""
        labels, span = batch["labels"], frames_per_action(batch["lengths"], batch["label_mask"])
        if self.cfg.latent_per == "sequence":
            stats = self.prior.pooled(labels, batch["label_mask"], span)
            return self.prior.sample(None, (len(labels), 1), generator, device, stats=stats)
        if self.cfg.latent_per == "frame":
            return self.prior.sample(labels[:, None].expand(-1, length, -1), (len(labels), length, labels.shape[1]),
                                     generator, device, span)
        return self.prior.sample(labels, labels.shape, generator, device, span)

    def _bounded(self, batch, z: torch.Tensor | None) -> dict:
        """The batch with the bounds the decoder follows at generation: decided from the prior latents z (a
        draw per frame: from the prior's mean, as training decides them from the posterior's)."""
        if z is None or z.dim() == 4:
            z = self.prior(batch["labels"], batch["labels"].shape,
                           frames_per_action(batch["lengths"], batch["label_mask"]))[0]
        return {**batch, "bounds": self._told(batch, self.durations(batch, z))}

    @torch.no_grad()
    def sample(self, labels, label_mask, lengths, generator=None, ends=None) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, T, F) motion from the prior, in real units, decoded in parallel, and the (B, K) cumulative end
        frames the decoder followed: ``labels`` (B, K) padded, ``label_mask`` (B, K), ``lengths`` (B,),
        ``ends`` (B, K) cumulative end frames (timing "spans") or None. Frames past an item's length are
        padding."""
        batch = self._conditions(labels, label_mask, lengths, ends)
        t = int(lengths.max())
        batch["membership"] = self._membership(torch.arange(t, device=labels.device), batch)
        z = self._prior_latents(batch, t, generator, labels.device)
        batch = self._bounded(batch, z)
        memory, allowed = self._memory_from(z, batch, 0, t)
        mask = torch.arange(t, device=labels.device)[None] < lengths[:, None]
        out, _ = self.decode(memory, allowed, batch, 0, batch["membership"], mask=mask)
        return self.scale.real(out), batch["bounds"]

    @torch.no_grad()
    def plan(self, labels: torch.Tensor, frames: int, generator=None, ends=None) -> dict:
        """What ``play`` decodes: ``frames`` frames of the ordered actions ``labels`` (K,), their latents drawn
        from the prior, and the bounds (1, K) of the actions, the given ``ends`` (timing "spans") or the
        model's own."""
        check_ends(ends, len(labels), frames)
        device = labels.device
        ends = None if ends is None else torch.as_tensor(ends, device=device)[None]
        batch = self._conditions(labels[None], torch.ones(1, len(labels), dtype=torch.bool, device=device),
                                 torch.tensor([frames], device=device), ends)
        z = None if self.cfg.latent_per == "frame" else self._prior_latents(batch, None, generator, device)
        return {"batch": self._bounded(batch, z), "z": z, "frames": frames, "generator": generator}

    @torch.no_grad()
    def play(self, plan: dict, chunk: int = 64):
        """Yield (n, F) feature blocks of a ``plan``, ``chunk`` frames at a time. The decoder runs as a
        recurrence: its state has a fixed size, so memory does not grow with frames."""
        batch, z, frames, device = plan["batch"], plan["z"], plan["frames"], plan["batch"]["labels"].device
        state, at = None, None  # the decoder's state, where the body is after the frames so far
        for start in range(0, frames, chunk):
            length = min(chunk, frames - start)
            membership = self._membership(torch.arange(start, start + length, device=device), batch)
            latents = z if z is not None else self._prior_latents(batch, length, plan["generator"], device)
            memory, allowed = self._memory_from(latents, batch, start, length)
            out, state = self.decode(memory, allowed, batch, start, membership, state)
            motion = self.scale.real(out[0], at)
            at = motion[-1, -3:]
            yield motion

    def generate(self, labels: torch.Tensor, frames: int, chunk: int = 64, generator=None, ends=None):
        """Yield (n, F) feature blocks, ``chunk`` frames at a time, of ``frames`` frames of the ordered actions
        ``labels`` (K,); ``ends``: the K cumulative end frames of the actions (timing "spans" only), or None."""
        yield from self.play(self.plan(labels, frames, generator, ends), chunk)


class ActorVAE(nn.Module):
    """ACTOR (Petrovich et al. 2021) and the paper's ACTOR-Multi baseline.

    Softmax transformers over a fixed-length window. ``actor``: per-class mu and sigma query tokens,
    one latent plus a per-class bias as the decoder's memory. ``actor-multi``: M pairs of query tokens
    (one per action slot) give M sub-latents of size ``sub_latent`` (0: d / M, the paper's), concatenated
    into one latent (projected to d when M sub-latents are not d wide). The prior of each sub-latent is
    that of RTVAE-Multi (``prior``). Neither takes action spans; each action gets an even share of the
    frames as far as anyone outside the decoder knows.
    """

    takes_spans = False

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.slots = cfg.max_actions if cfg.model == "actor-multi" else 1
        self.sub = (cfg.sub_latent or d // self.slots) if cfg.model == "actor-multi" else d
        self.widen = nn.Linear(self.slots * self.sub, d) if self.slots * self.sub != d else nn.Identity()
        self.scale = FeatureScale(cfg.features, steps=True)
        self.pose_in = nn.Linear(cfg.features, d)
        self.mu_query = nn.Embedding(cfg.num_classes, d)
        self.sigma_query = nn.Embedding(cfg.num_classes, d)
        self.slot = nn.Embedding(self.slots, d)
        self.bias = nn.Embedding(cfg.num_classes, self.sub)
        self.prior = Prior(cfg.num_classes, self.sub, cfg.prior)
        layer = dict(d_model=d, nhead=cfg.heads, dim_feedforward=cfg.ff, dropout=cfg.dropout, activation="gelu",
                     batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(nn.TransformerEncoderLayer(**layer), cfg.layers, enable_nested_tensor=False)
        self.decoder = nn.TransformerDecoder(nn.TransformerDecoderLayer(**layer), cfg.layers)
        self.mu, self.logvar = nn.Linear(d, self.sub), nn.Linear(d, self.sub)
        self.pose_out = nn.Linear(d, cfg.features)

    def _slots(self, labels, label_mask):
        labels, valid = labels[:, : self.slots], label_mask[:, : self.slots]
        pad = self.slots - labels.shape[1]
        if pad > 0:
            labels = F.pad(labels, (0, pad))
            valid = F.pad(valid, (0, pad))
        return labels, valid

    def latents(self, batch) -> Latents:
        x, mask = batch["x"], batch["mask"]
        labels, valid = self._slots(batch["labels"], batch["label_mask"])
        slot = self.slot.weight[None]
        queries = torch.cat([self.mu_query(labels) + slot, self.sigma_query(labels) + slot], dim=1)
        t = torch.arange(x.shape[1], device=x.device)
        h = torch.cat([queries, self.pose_in(self.scale.unit(x)) + positional(t, self.cfg.d_model)], dim=1)
        padding = torch.cat([~valid, ~valid, ~mask], dim=1)
        h = self.encoder(h, src_key_padding_mask=padding)
        mu, logvar = self.mu(h[:, : self.slots]), self.logvar(h[:, self.slots: 2 * self.slots])
        span = frames_per_action(batch["lengths"], batch["label_mask"])
        return Latents(mu, logvar, *self.prior(labels, labels.shape, span), valid)

    def _memory_from(self, z, labels, valid):
        """One memory token: the sub-latents, each plus its action's bias; empty slots are zero."""
        return self.widen(((z + self.bias(labels)) * valid[..., None]).reshape(z.shape[0], 1, -1))

    def decode(self, memory, length: int, mask=None):
        t = torch.arange(length, device=memory.device)
        queries = positional(t, self.cfg.d_model).expand(memory.shape[0], -1, -1)
        h = self.decoder(queries, memory, tgt_key_padding_mask=None if mask is None else ~mask)
        return self.pose_out(h)

    def forward(self, batch, sample: bool = True):
        latents = self.latents(batch)
        labels, valid = self._slots(batch["labels"], batch["label_mask"])
        out = self.decode(self._memory_from(latents.draw(sample), labels, valid), batch["x"].shape[1], batch["mask"])
        rc = reconstruction(out, self.scale.unit(batch["x"]), batch["mask"])
        return self.scale.real(out), {"rc": rc, "kl": latents.kl()}

    @torch.no_grad()
    def reconstruct(self, batch, spans: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, T, F) the decoding of each item's posterior mean, and an even split's (B, K) ends."""
        return self.forward(batch, sample=False)[0], even_bounds(batch["lengths"], batch["label_mask"])

    @torch.no_grad()
    def sample(self, labels, label_mask, lengths, generator=None, ends=None) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, T, F) motion from the prior for padded ``labels`` (B, K), and an even split's (B, K) ends; see
        ``RTVAE.sample``."""
        if ends is not None:
            raise ValueError(f"{self.cfg.model} takes no action spans")
        if labels.shape[1] > self.slots and label_mask[:, self.slots:].any():
            raise ValueError(f"{self.cfg.model} takes at most {self.slots} action(s), got {labels.shape[1]}")
        span = frames_per_action(lengths, label_mask)
        slot_labels, valid = self._slots(labels, label_mask)
        z = self.prior.sample(slot_labels, slot_labels.shape, generator, labels.device, span)
        t = int(lengths.max())
        mask = torch.arange(t, device=labels.device)[None] < lengths[:, None]
        motion = self.scale.real(self.decode(self._memory_from(z, slot_labels, valid), t, mask))
        return motion, even_bounds(lengths, label_mask)

    @torch.no_grad()
    def plan(self, labels: torch.Tensor, frames: int, generator=None, ends=None) -> dict:
        """See ``RTVAE.plan``; the bounds are an even split's (the decoder takes no timing)."""
        check_ends(ends, len(labels), frames)
        if ends is not None:
            raise ValueError(f"{self.cfg.model} takes no action spans: give no frame counts")
        device = labels.device
        batch = {"labels": labels[None], "label_mask": torch.ones(1, len(labels), dtype=torch.bool, device=device),
                 "lengths": torch.tensor([frames], device=device)}
        return {"batch": {**batch, "bounds": even_bounds(batch["lengths"], batch["label_mask"])},
                "generator": generator}

    @torch.no_grad()
    def play(self, plan: dict, chunk: int = 0):
        """All the plan's frames in one shot (attention over all of them: time and memory grow as frames^2)."""
        batch = plan["batch"]
        yield self.sample(batch["labels"], batch["label_mask"], batch["lengths"], plan["generator"])[0][0]

    def generate(self, labels: torch.Tensor, frames: int, chunk: int = 0, generator=None, ends=None):
        """See ``RTVAE.generate``."""
        yield from self.play(self.plan(labels, frames, generator, ends), chunk)


def frame_ends(bounds: torch.Tensor) -> list[int]:
    """Whole cumulative end frames (K,) of the float ``bounds`` (K,) a decoder followed: frame t is in the
    first action whose bound exceeds it, so an end is a bound rounded up; each action keeps a frame."""
    return each_keeps_a_frame([math.ceil(b - 1e-4) for b in bounds.tolist()[:-1]], round(float(bounds[-1])))


def build(cfg: ModelConfig) -> nn.Module:
    return RTVAE(cfg) if cfg.model.startswith("rtvae") else ActorVAE(cfg)
