"""Joint positions <-> the HumanML3D motion representation (Guo et al., CVPR 2022).

HumanML3D (github.com/EricGuo5513/HumanML3D, MIT) describes a motion of the 22 SMPL body joints at
``FPS`` = 20 frames per second by ``FEATURES`` = 263 numbers per frame. This module computes them as the
dataset's own scripts do (``motion_representation.ipynb``, ``common/skeleton.py``), in numpy.

Coordinates: metres, right-handed, y up (the upright coordinates of ``export``); a body facing +Z has its
left side on +X.

``features`` first puts the motion in HumanML3D's canonical form (``canonical``):

1. **Retarget** to ``TARGET_OFFSETS``: every bone keeps its direction and takes the target's length
   (inverse kinematics to joint rotations, forward kinematics with the target offsets); the root
   trajectory is scaled by target leg / source leg, the right thigh plus shin of the first frame.
2. **Floor**: the lowest joint over all frames on y = 0.
3. **Origin**: the first frame's pelvis over x = z = 0.
4. **Facing**: the whole motion turned about y so that the first frame faces +Z. The facing is
   ``up x across`` with ``across = (right hip - left hip) + (right shoulder - left shoulder)``.

Then, for T canonical frames, T - 1 rows (row t uses frames t and t + 1); ``GROUPS`` names the slices:

* ``root_angular_velocity`` (1): the y component of the quaternion ``r[t+1] r[t]^-1`` through arcsin,
  i.e. *half* the heading's change, in radians per frame, **negative for a left turn** (the heading
  turning from +Z towards +X). ``r[t]`` is the root rotation that turns the facing of frame t onto +Z.
  For it the facing is computed as the reference's inverse kinematics does, with the hips' vector
  the other way round (``(left hip - right hip) + (right shoulder - left shoulder)``), smoothed over
  time by a Gaussian of sigma 20 frames; ``r[0]`` is the identity whatever frame 0's facing is.
* ``root_linear_velocity`` (2): the pelvis' displacement from t to t + 1 turned by ``r[t+1]``, its x and
  z: a body walking forwards has a positive second value (z).
* ``root_height`` (1): the pelvis' y at frame t.
* ``ric`` (21 x 3): joints 1..21 at frame t relative to the pelvis in x and z (y stays the height above
  the floor), turned by ``r[t]``.
* ``rotations`` (21 x 6): each joint's rotation as the first two columns of its matrix (``R[:, 0]``,
  then ``R[:, 1]``). The rotation stored at joint j is the one of the bone that ends at j, relative to
  the bone before it along ``CHAINS`` (for the first bone of each chain, the collars included, relative
  to the root rotation ``r``); a bone's rotation is the shortest arc from its ``RAW_OFFSETS`` direction.
* ``velocities`` (22 x 3): every joint's displacement from t to t + 1 turned by ``r[t]``.
* ``contacts`` (4): left ankle, left foot, right ankle, right foot: 1 where the joint's *squared*
  displacement from t to t + 1 (m^2 per frame) is below ``contact_threshold`` (0.002: 4.5 cm a frame).

``positions`` inverts the rows as the reference's ``recover_from_ric`` does (from ``ric`` and the
root's velocities), returning one frame for each row: the canonical frames 0 .. T-2.

Three details are the reference's and kept, so that the numbers are the released dataset's: the root's
facing with the hips' vector reversed, ``r[0]`` the identity (so row 0's angular velocity is the turn from
heading 0 to frame 1's smoothed facing), and the arcsin of a quaternion whose w may be negative: in the
row where the smoothed facing passes through 180 degrees from +Z, the angular velocity has the wrong
sign, and ``positions`` turns the rest of the motion the wrong way by twice that row's turn.

Quaternions here are (w, x, y, z) and act on column vectors; ``a * b`` applies b first.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise

import numpy as np
from scipy.ndimage import gaussian_filter1d

from ..geometry.joints import SMPL_JOINTS, SMPL_PARENTS
from ..geometry.vectors import cross, lengths

FPS = 20
FEATURES = 263

JOINTS = SMPL_JOINTS[:22]  # the SMPL body joints: pelvis, left_hip, right_hip, spine1, ..., right_wrist
PARENTS = SMPL_PARENTS[:22]
# HumanML3D's kinematic chains: right leg, left leg, spine to head, right arm, left arm.
CHAINS = ((0, 2, 5, 8, 11), (0, 1, 4, 7, 10), (0, 3, 6, 9, 12, 15), (9, 14, 17, 19, 21), (9, 13, 16, 18, 20))
# Each bone's direction in the pose HumanML3D measures rotations from (the bone from PARENTS[j] to j; the
# root has none): legs and arms straight down, hips and collars sideways, feet and head along +Z.
RAW_OFFSETS = np.array([
    [0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, -1, 0], [0, 1, 0], [0, -1, 0],
    [0, -1, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1], [0, 1, 0], [1, 0, 0], [-1, 0, 0], [0, 0, 1],
    [0, -1, 0], [0, -1, 0], [0, -1, 0], [0, -1, 0], [0, -1, 0], [0, -1, 0]], dtype=np.float64)
# The target skeleton's bone lengths (metres) by the joint each bone ends at. HumanML3D retargets to the
# first frame of its motion 000021 (not released); every released motion carries those lengths: these are
# measured on the first frame of the released 012314 (new_joints), to the float32 file's precision.
BONE_LENGTHS = np.array([
    0.0, 0.103073945, 0.109883355, 0.131568247, 0.393623163, 0.390188137, 0.143190257, 0.432433014, 0.425643343,
    0.057364704, 0.143381749, 0.149418659, 0.219360001, 0.137486833, 0.143382827, 0.103039270, 0.131613988,
    0.122984308, 0.256839854, 0.263091867, 0.266011854, 0.269876299])
TARGET_OFFSETS = RAW_OFFSETS * BONE_LENGTHS[:, None]  # (22, 3)

# Left and right joints, pairwise (the mirror swaps them).
LEFT = (1, 4, 7, 10, 13, 16, 18, 20)
RIGHT = (2, 5, 8, 11, 14, 17, 19, 21)
FEET = (7, 10, 8, 11)  # the contact joints in feature order: left ankle, left foot, right ankle, right foot
HIPS = (2, 1)  # right, left
SHOULDERS = (17, 16)  # right, left
LEG = (5, 8)  # the bones ending at the right knee and ankle: the retarget's scale
SMOOTHING = 20.0  # frames: sigma of the Gaussian the root's facing is smoothed with

GROUPS = {
    "root_angular_velocity": slice(0, 1),
    "root_linear_velocity": slice(1, 3),
    "root_height": slice(3, 4),
    "ric": slice(4, 67),
    "rotations": slice(67, 193),
    "velocities": slice(193, 259),
    "contacts": slice(259, 263),
}

_UP = np.array([0.0, 1.0, 0.0])
_FORWARD = np.array([0.0, 0.0, 1.0])
_XZ = np.array([1.0, 0.0, 1.0])


def _rotation_bases() -> tuple[int, ...]:
    """For each joint, the joint whose rotation its own is stored relative to: the one before it along its
    chain, or the root (0) for the first bone of a chain (so the collars' is relative to the root's, not to
    spine3's, as in the reference)."""
    bases = [0] * len(JOINTS)
    for chain in CHAINS:
        for before, joint in pairwise(chain[1:]):
            bases[joint] = before
    return tuple(bases)


_BASES = _rotation_bases()


# --- quaternions (w, x, y, z), vectorised over leading axes ----------------------------------------

def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The product a * b (b applied first)."""
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    w = aw * bw - np.sum(av * bv, axis=-1, keepdims=True)
    return np.concatenate([w, aw * bv + bw * av + cross(av, bv)], axis=-1)


def _qinv(q: np.ndarray) -> np.ndarray:
    """The inverse of a unit quaternion (its conjugate)."""
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _qrot(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectors v (..., 3) turned by unit quaternions q (..., 4), broadcast."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * cross(u, v)
    return v + w * t + cross(u, t)


def _qbetween(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The shortest-arc rotations that turn unit directions u onto unit directions v (..., 3, broadcast).

    Opposite directions (no unique arc) get the half turn about an axis perpendicular to u."""
    u, v = np.broadcast_arrays(u, v)
    q = np.concatenate([1.0 + np.sum(u * v, axis=-1, keepdims=True), cross(u, v)], axis=-1)
    opposite = lengths(q) < 1e-9
    if opposite.any():
        axis = cross(u[opposite], [1.0, 0.0, 0.0])
        along_x = lengths(axis) < 1e-3
        axis[along_x] = cross(u[opposite][along_x], [0.0, 1.0, 0.0])
        q[opposite] = np.concatenate([np.zeros((len(axis), 1)), axis], axis=-1)
    return q / lengths(q)[..., None]


def _matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) as rotation matrices (..., 3, 3)."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    rows = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def _yaw(half_angle: np.ndarray) -> np.ndarray:
    """Rotations about +y by twice ``half_angle`` (radians), as quaternions (..., 4)."""
    zero = np.zeros_like(half_angle)
    return np.stack([np.cos(half_angle), zero, np.sin(half_angle), zero], axis=-1)


# --- input checks ---------------------------------------------------------------------------------

def _joints(positions: np.ndarray, frames: int = 2) -> np.ndarray:
    """``positions`` as float64 (T, 22, 3), T >= ``frames``, finite, or a ValueError saying why not."""
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (len(JOINTS), 3):
        raise ValueError(f"HumanML3D positions must be (frames, {len(JOINTS)}, 3), got {p.shape}")
    if len(p) < frames:
        raise ValueError(f"HumanML3D positions need at least {frames} frames, got {len(p)}")
    if not np.isfinite(p).all():
        raise ValueError("HumanML3D positions must be finite (NaN or inf found)")
    return p


def _rows(features: np.ndarray) -> np.ndarray:
    """``features`` as float64 (N, 263), N >= 1, finite, or a ValueError saying why not."""
    f = np.asarray(features, dtype=np.float64)
    if f.ndim != 2 or f.shape[1] != FEATURES or len(f) == 0:
        raise ValueError(f"HumanML3D features must be (rows >= 1, {FEATURES}), got {f.shape}")
    if not np.isfinite(f).all():
        raise ValueError("HumanML3D features must be finite (NaN or inf found)")
    return f


# --- skeleton -------------------------------------------------------------------------------------

def _unit(v: np.ndarray, what: str) -> np.ndarray:
    """v (..., 3) scaled to length 1; a ValueError naming ``what`` where a vector has no length."""
    norm = lengths(v)[..., None]
    if (norm < 1e-9).any():
        raise ValueError(f"HumanML3D positions: {what} has zero length")
    return v / norm


def bone_lengths(positions: np.ndarray) -> np.ndarray:
    """(T, 22): the length of the bone ending at each joint (0 for the root)."""
    p = np.asarray(positions, dtype=np.float64)
    bones = lengths(p[:, 1:] - p[:, list(PARENTS[1:])])
    return np.concatenate([np.zeros((len(p), 1)), bones], axis=1)


def across(positions: np.ndarray, ik: bool = False) -> np.ndarray:
    """(T, 3) across vectors, hips plus shoulders, right minus left: (right hip - left hip) + (right shoulder
    - left shoulder). ``ik`` takes the hips' vector the other way round, as the reference's inverse
    kinematics does (and so the root rotation of the features): (left hip - right hip) + (right shoulder -
    left shoulder)."""
    p = np.asarray(positions, dtype=np.float64)
    hips = p[:, HIPS[0]] - p[:, HIPS[1]]
    shoulders = p[:, SHOULDERS[0]] - p[:, SHOULDERS[1]]
    return (-hips if ik else hips) + shoulders


def facing(positions: np.ndarray) -> np.ndarray:
    """(T, 3) unit directions each frame faces: up x the unit ``across`` vector, made unit."""
    forward = cross(_UP, _unit(across(positions), "the across vector"))
    return _unit(forward, "the facing (the across vector is vertical)")


def _bone_rotations(positions: np.ndarray) -> np.ndarray:
    """(T, 21, 4): for each bone (ending at joints 1..21), the shortest arc from its ``RAW_OFFSETS``
    direction onto its direction in ``positions`` (T, 22, 3)."""
    bones = positions[:, 1:] - positions[:, list(PARENTS[1:])]
    return _qbetween(RAW_OFFSETS[1:], _unit(bones, "a bone"))


def _place(bones: np.ndarray, root: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(T, 22, 3): joints placed from the root (T, 3) outwards, each bone's rest ``offsets`` (22, 3) turned
    by its rotation ``bones`` (T, 21, 4) (in the world, as ``_bone_rotations``)."""
    turned = _qrot(bones, offsets[1:])  # every bone at once; then chained outwards
    p = np.empty((len(bones), len(JOINTS), 3))
    p[:, 0] = root
    for j in range(1, len(JOINTS)):  # PARENTS[j] < j: every parent is placed first
        p[:, j] = p[:, PARENTS[j]] + turned[:, j - 1]
    return p


def root_rotations(positions: np.ndarray, smooth: bool = True) -> np.ndarray:
    """(T, 4): HumanML3D's root rotations of joint positions (T, 22, 3): about y, turning each frame's
    facing onto +Z, the facing taken as the reference's inverse kinematics does (``across(ik=True)``),
    smoothed over time (``smooth``, sigma ``SMOOTHING`` frames) before it is made unit; frame 0's is the
    identity whatever its facing (as in the reference)."""
    p = np.asarray(positions, dtype=np.float64)
    forward = cross(_UP, _unit(across(p, ik=True), "the reference's across vector (shoulders minus hips)"))
    if smooth:
        forward = gaussian_filter1d(forward, SMOOTHING, axis=0, mode="nearest")
    r = _qbetween(_unit(forward, "the facing"), _FORWARD)
    r[0] = (1.0, 0.0, 0.0, 0.0)
    return r


def inverse_kinematics(positions: np.ndarray, smooth: bool = True) -> np.ndarray:
    """(T, 22, 4): HumanML3D's joint rotations of joint positions (T, 22, 3): index 0 the root's
    (``root_rotations``), index j > 0 the rotation of the bone ending at j relative to the one it is stored
    against (the bone before it along its chain, or the root's: see the module's notes)."""
    p = np.asarray(positions, dtype=np.float64)
    world = np.concatenate([root_rotations(p, smooth)[:, None], _bone_rotations(p)], axis=1)
    local = _qmul(_qinv(world[:, list(_BASES)]), world)
    local[:, 0] = world[:, 0]
    return local


def forward_kinematics(rotations: np.ndarray, root: np.ndarray, offsets: np.ndarray = TARGET_OFFSETS) -> np.ndarray:
    """(T, 22, 3) joint positions of ``inverse_kinematics`` rotations (T, 22, 4), the root's positions
    (T, 3) and the rest pose's bone ``offsets`` (22, 3)."""
    world = np.empty_like(rotations)
    world[:, 0] = rotations[:, 0]
    for j in range(1, len(JOINTS)):  # every joint's base comes before it
        world[:, j] = _qmul(world[:, _BASES[j]], rotations[:, j])
    return _place(world[:, 1:], root, offsets)


def retarget(positions: np.ndarray) -> np.ndarray:
    """(T, 22, 3): the motion on the target skeleton: every bone's rotation from the motion, its offset the
    target's (so its direction kept, its length ``BONE_LENGTHS``'), the root's positions scaled by target
    leg / source leg (the right thigh plus shin, on the first frame)."""
    p = _joints(positions, frames=1)
    leg = bone_lengths(p[:1])[0, list(LEG)].sum()
    if leg < 1e-9:
        raise ValueError("HumanML3D positions: the right leg has zero length")
    scale = BONE_LENGTHS[list(LEG)].sum() / leg
    return _place(_bone_rotations(p), p[:, 0] * scale, TARGET_OFFSETS)


def canonical(positions: np.ndarray) -> np.ndarray:
    """(T, 22, 3) float64: the motion retargeted, on the floor, the first pelvis over x = z = 0 and the whole
    turned about y so that the first frame faces +Z (``facing``), as ``features`` uses it."""
    p = retarget(positions)
    p[..., 1] -= p[..., 1].min()
    p -= p[0, 0] * _XZ
    turn = _qbetween(facing(p[:1])[0], _FORWARD)
    return _qrot(turn, p)


# --- features -------------------------------------------------------------------------------------

def contacts(positions: np.ndarray, threshold: float = 0.002) -> np.ndarray:
    """(T-1, 4) float32 foot contacts (left ankle, left foot, right ankle, right foot): 1 where the joint's
    squared displacement to the next frame (m^2 per frame) is below ``threshold``."""
    p = np.asarray(positions, dtype=np.float64)[:, list(FEET)]
    moved = np.sum((p[1:] - p[:-1]) ** 2, axis=-1)
    return (moved < threshold).astype(np.float32)


def features(positions: np.ndarray, contact_threshold: float = 0.002) -> np.ndarray:
    """(T-1, 263) float32 HumanML3D features of (T, 22, 3) joint positions (metres, y up, ``FPS``)."""
    if not np.isfinite(contact_threshold) or contact_threshold <= 0:
        raise ValueError(f"HumanML3D contact_threshold must be a positive number, got {contact_threshold}")
    p = canonical(_joints(positions))
    rotations = inverse_kinematics(p)
    r = rotations[:, 0]  # (T, 4): turns frame t's (smoothed) facing onto +Z
    turned = _qmul(r[1:], _qinv(r[:-1]))  # about y, by minus the heading's change
    angular = np.arcsin(np.clip(turned[:, 2:3], -1.0, 1.0))  # its half angle (w may be < 0: see above)
    linear = _qrot(r[1:], p[1:, 0] - p[:-1, 0])[:, [0, 2]]
    ric = _qrot(r[:, None], p - p[:, :1] * _XZ)[:, 1:]  # about the pelvis in x and z only
    six = _matrix(rotations[:, 1:])[..., :2].swapaxes(-1, -2)  # (T, 21, 2, 3): columns 0 and 1
    velocity = _qrot(r[:-1, None], p[1:] - p[:-1])
    n = len(p) - 1
    parts = [angular, linear, p[:-1, 0, 1:2], ric[:-1].reshape(n, -1), six[:-1].reshape(n, -1),
             velocity.reshape(n, -1), contacts(p, contact_threshold)]
    return np.concatenate(parts, axis=-1).astype(np.float32)


def positions(features: np.ndarray) -> np.ndarray:
    """(N, 22, 3) float32 joint positions of (N, 263) HumanML3D features, as ``recover_from_ric``: the
    root's heading and xz integrated from its velocities (frame 0 at heading 0 over the origin), its height
    read, the ``ric`` joints turned back and put over it."""
    f = _rows(features)
    half = np.concatenate([[0.0], np.cumsum(f[:-1, 0])])
    back = _qinv(_yaw(half))
    step = np.zeros((len(f), 3))
    step[1:, [0, 2]] = f[:-1, 1:3]
    root = np.cumsum(_qrot(back, step), axis=0)
    root[:, 1] = f[:, 3]
    joints = _qrot(back[:, None], f[:, GROUPS["ric"]].reshape(len(f), -1, 3))
    joints += root[:, None] * _XZ
    return np.concatenate([root[:, None], joints], axis=1).astype(np.float32)


class Moments:
    """Each feature's count, mean and sum of squared deviations over rows added a block at a time (blocks
    merged as Chan et al. merge them), so that statistics over a whole dataset need one block in memory."""

    def __init__(self) -> None:
        self.count, self.mean, self.squares = 0, np.zeros(FEATURES), np.zeros(FEATURES)

    def add(self, features: np.ndarray) -> None:
        """Add the rows of one (N, 263) array (finite, or a ValueError)."""
        rows = _rows(features)
        mean = rows.mean(axis=0)
        total, delta = self.count + len(rows), mean - self.mean
        self.squares += ((rows - mean) ** 2).sum(axis=0) + delta ** 2 * self.count * len(rows) / total
        self.mean += delta * len(rows) / total
        self.count = total

    def mean_std(self) -> tuple[np.ndarray, np.ndarray]:
        """See ``mean_std``."""
        if not self.count:
            raise ValueError("HumanML3D mean_std needs at least one feature array")
        std = np.sqrt(self.squares / self.count)
        for part in GROUPS.values():
            std[part] = std[part].mean()
        return self.mean.astype(np.float32), std.astype(np.float32)


def mean_std(arrays: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(263,) mean and (263,) std float32 of all rows of ``arrays`` (each (N, 263)), as HumanML3D's
    ``cal_mean_variance``: the population std, then within each of ``GROUPS`` replaced by its mean over
    the group (divided by 1: the reference scales no group). A group that never varies gets std 0. Arrays
    that are not finite are refused (the reference leaves such files out). ``Moments`` does the same a
    block at a time."""
    moments = Moments()
    for array in arrays:
        moments.add(array)
    return moments.mean_std()


def mirror(positions: np.ndarray) -> np.ndarray:
    """(T, 22, 3): HumanML3D's mirror augmentation: x negated, left and right joints swapped."""
    p = _joints(positions, frames=1) * np.array([-1.0, 1.0, 1.0])
    p[:, LEFT + RIGHT] = p[:, RIGHT + LEFT]
    return p
