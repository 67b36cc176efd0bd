"""Rotation representations: axis-angle <-> matrix <-> 6D (the first two columns, Zhou et al. 2019).

All functions take and return torch tensors with the rotation in the last dimensions:
axis-angle (..., 3), matrix (..., 3, 3), 6D (..., 6).
"""

from __future__ import annotations

import torch


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, stable near zero."""
    angle = aa.norm(dim=-1, keepdim=True)
    axis = aa / angle.clamp_min(1e-8)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(aa.shape[:-1] + (3, 3))
    s, c = torch.sin(angle)[..., None], torch.cos(angle)[..., None]
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand(k.shape)
    return eye + s * k + (1 - c) * (k @ k)


def matrix_to_quaternion(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 4) unit quaternions (w, x, y, z), from the best-conditioned of four forms."""
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    squares = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    root = squares.clamp_min(1e-12).sqrt()  # 2 |w|, 2 |x|, 2 |y|, 2 |z|
    a = m[..., 2, 1] - m[..., 1, 2]
    b = m[..., 0, 2] - m[..., 2, 0]
    c = m[..., 1, 0] - m[..., 0, 1]
    d = m[..., 0, 1] + m[..., 1, 0]
    e = m[..., 0, 2] + m[..., 2, 0]
    f = m[..., 1, 2] + m[..., 2, 1]
    candidates = torch.stack([
        torch.stack([root[..., 0] ** 2, a, b, c], -1) / (2 * root[..., 0:1]),
        torch.stack([a, root[..., 1] ** 2, d, e], -1) / (2 * root[..., 1:2]),
        torch.stack([b, d, root[..., 2] ** 2, f], -1) / (2 * root[..., 2:3]),
        torch.stack([c, e, f, root[..., 3] ** 2], -1) / (2 * root[..., 3:4]),
    ], -2)
    best = squares.argmax(-1)
    q = torch.gather(candidates, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = torch.nn.functional.normalize(q, dim=-1)
    return torch.where(q[..., :1] < 0, -q, q)


def matrix_to_axis_angle(m: torch.Tensor) -> torch.Tensor:
    """The inverse of ``axis_angle_to_matrix`` (angles in [0, pi])."""
    q = matrix_to_quaternion(m)
    xyz = q[..., 1:]
    sin_half = xyz.norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(sin_half, q[..., :1])
    # angle / sin(angle / 2), which tends to 2 as the angle goes to zero
    scale = torch.where(sin_half > 1e-6, angle / sin_half.clamp_min(1e-12), 2 + angle ** 2 / 12)
    return xyz * scale


def matrix_to_6d(m: torch.Tensor) -> torch.Tensor:
    return m[..., :, :2].transpose(-1, -2).reshape(m.shape[:-2] + (6,))


def six_d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """Gram-Schmidt on the two columns; any 6-vector maps to a rotation."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def axis_angle_to_6d(aa: torch.Tensor) -> torch.Tensor:
    return matrix_to_6d(axis_angle_to_matrix(aa))


def six_d_to_axis_angle(d6: torch.Tensor) -> torch.Tensor:
    return matrix_to_axis_angle(six_d_to_matrix(d6))
