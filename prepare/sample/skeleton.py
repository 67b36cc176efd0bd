"""The sample's synthetic body: a rest skeleton in SMPL conventions and its forward kinematics.

SMPL canonical frame: y up, the body faces +z, +x is the body's left; metres, pelvis at the origin.
The forward kinematics equal linear blend skinning with rigid weights, so the synthetic SMPL-X model
built from this skeleton (``bodymodel.py``) gives the same joints through ``smplx``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry.joints import EXTRA_BODY_25, SMPL_FEET, SMPL_PARENTS, SMPL_REST, SMPL_TO_BODY_25, SMPLX_PARENTS

REST = np.array(SMPL_REST)

# The 11 extra BODY_25 points (nose, eyes, ears, toes, heels) as (bone joint, rest position),
# in the order of ``joints.EXTRA_BODY_25``.
EXTRAS = (
    (15, (0.00, 0.60, 0.12)), (15, (-0.035, 0.65, 0.09)), (15, (0.035, 0.65, 0.09)),
    (15, (-0.075, 0.62, 0.00)), (15, (0.075, 0.62, 0.00)),
    (10, (0.12, -0.96, 0.17)), (10, (0.16, -0.96, 0.14)), (7, (0.08, -0.96, -0.07)),
    (11, (-0.12, -0.96, 0.17)), (11, (-0.16, -0.96, 0.14)), (8, (-0.08, -0.96, -0.07)),
)
EXTRA_BONES = np.array([bone for bone, _ in EXTRAS])
EXTRA_REST = np.array([pos for _, pos in EXTRAS])


def smplx_rest() -> np.ndarray:
    """Rest positions of the 55 SMPL-X joints: SMPL's 22, jaw, eyes, then fingers along each hand."""
    joints = np.zeros((55, 3))
    joints[:22] = REST[:22]
    joints[22] = (0.0, 0.57, 0.06)
    joints[23], joints[24] = (0.035, 0.65, 0.08), (-0.035, 0.65, 0.08)
    for side, wrist in ((0, 20), (1, 21)):
        sign = 1 if side == 0 else -1
        for finger in range(5):
            spread = (finger - 2) * 0.018
            for k in range(3):
                joints[25 + 15 * side + 3 * finger + k] = joints[wrist] + (sign * (0.08 + 0.03 * k), 0.0, spread)
    return joints


def rotations(axis_angle: np.ndarray) -> np.ndarray:
    """(F, J, 3) axis-angle -> (F, J, 3, 3) rotation matrices."""
    shape = axis_angle.shape[:-1]
    return Rotation.from_rotvec(axis_angle.reshape(-1, 3)).as_matrix().reshape(shape + (3, 3))


def forward(pose: np.ndarray, transl: np.ndarray | None = None, scale: np.ndarray | float = 1.0,
            rest: np.ndarray | None = None, parents=SMPL_PARENTS) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics. pose (F, J*3) axis-angle -> joint positions (F, J, 3), global rotations (F, J, 3, 3).

    The root rotates about the rest pelvis (as in SMPL), ``scale`` (F,) scales the rest skeleton
    about the origin and ``transl`` (F, 3) is added last.
    """
    rest = REST if rest is None else rest
    frames, count = len(pose), len(parents)
    local = rotations(pose.reshape(frames, count, 3))
    scale = np.broadcast_to(np.asarray(scale, float), (frames,))[:, None, None]
    rest = rest[None] * scale
    glob = np.empty_like(local)
    pos = np.empty((frames, count, 3))
    glob[:, 0], pos[:, 0] = local[:, 0], rest[:, 0]
    for j in range(1, count):
        p = parents[j]
        glob[:, j] = glob[:, p] @ local[:, j]
        pos[:, j] = pos[:, p] + np.einsum("fab,fb->fa", glob[:, p], rest[:, j] - rest[:, p])
    if transl is not None:
        pos = pos + transl[:, None]
    return pos, glob


def stand(pose: np.ndarray, transl: np.ndarray) -> np.ndarray:
    """``transl`` (F, 3) with its height (y) set so that the lowest foot joint (``SMPL_FEET``) of each frame
    of ``pose`` is as high as at rest: the body stands on the floor whatever its legs do."""
    feet = list(SMPL_FEET)
    lowest = forward(pose)[0][:, feet, 1].min(axis=1)
    out = np.array(transl, float)
    out[:, 1] = REST[feet, 1].min() - lowest
    return out


def body_25(pose: np.ndarray, transl: np.ndarray | None = None, scale: np.ndarray | float = 1.0) -> np.ndarray:
    """BODY_25 joints (F, 25, 3) of SMPL pose parameters (F, 72) on the sample skeleton."""
    pos, glob = forward(pose, None, scale)
    frames = len(pose)
    scale = np.broadcast_to(np.asarray(scale, float), (frames,))[:, None, None]
    bones = pos[:, EXTRA_BONES]
    offsets = EXTRA_REST[None] * scale - REST[EXTRA_BONES][None] * scale
    extras = bones + np.einsum("fkab,fkb->fka", glob[:, EXTRA_BONES], offsets)
    model = np.concatenate([pos, extras], axis=1)  # 24 SMPL joints, then the extras in smplx order
    order = [SMPL_TO_BODY_25[b] for b in range(25)]
    out = model[:, order]
    if transl is not None:
        out = out + transl[:, None]
    return out


assert tuple(SMPL_TO_BODY_25[i] for i in EXTRA_BODY_25) == tuple(range(24, 35))
assert len(SMPLX_PARENTS) == 55
