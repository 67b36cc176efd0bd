"""The HumanML3D representation: the released example reproduced (tests/data/humanml3d), positions recovered
from features, and each convention (facing, floor, origin, skeleton, signs, contacts, std groups, mirror)."""

from __future__ import annotations

from itertools import pairwise

import numpy as np
import pytest
from conftest import DATA
from scipy.spatial.transform import Rotation

from prepare.geometry.joints import SMPL_REST
from prepare.outputs import humanml3d as h

EXAMPLE = DATA / "humanml3d"
# Released rows computed from the same frames agree to float32 round-off (the reference computes in float32):
# the 6D rotations, sensitive to a bone's direction, to 2e-5, everything else to 5e-6; contacts exactly.
TOLERANCE = {name: 5e-6 for name in h.GROUPS} | {"rotations": 2e-5, "contacts": 0.0}
# The root's facing is smoothed by a Gaussian (sigma 20 frames) that reaches int(4 * 20 + 0.5) = 80 frames:
# without the last frame of the original motion, frames from 80 before the end on are smoothed differently.
REACH = int(4 * h.SMOOTHING + 0.5)
SIDE = {"left": "right", "right": "left"}


def released():
    """The released new_joints (170, 22, 3) and new_joint_vecs (170, 263) of motion 012314."""
    return np.load(EXAMPLE / "012314_new_joints.npy"), np.load(EXAMPLE / "012314_new_joint_vecs.npy")


def walk(frames=60, speed=0.05, turn=0.0, size=1.0, yaw=0.0, shift=(0.0, 0.0, 0.0)):
    """A body (the SMPL rest skeleton, scaled by ``size``) walking: legs swinging, the pelvis bobbing, moving
    ``speed`` m a frame along its facing, which starts ``yaw`` rad from +Z and turns ``turn`` rad a frame
    about +y (positive: a left turn, from +Z towards +X); then shifted by ``shift``."""
    rest = np.asarray(SMPL_REST[:22], dtype=np.float64) * size
    rest[:, 1] -= rest[:, 1].min()
    t = np.arange(frames)
    body = np.repeat(rest[None], frames, axis=0)
    swing = 0.4 * np.sin(2 * np.pi * t / 20)
    for leg, hip, sign in (((4, 7, 10), 1, 1.0), ((5, 8, 11), 2, -1.0)):
        rotation = Rotation.from_rotvec(np.outer(sign * swing, [1.0, 0.0, 0.0]))
        for joint in leg:
            body[:, joint] = body[:, hip] + rotation.apply(body[:, joint] - body[:, hip])
    body[..., 1] += 0.02 * np.cos(4 * np.pi * t / 20)[:, None]
    heading = yaw + turn * t
    forward = np.stack([np.sin(heading), np.zeros(frames), np.cos(heading)], axis=1)
    root = speed * (np.cumsum(forward, axis=0) - forward[0])
    turned = np.stack([Rotation.from_rotvec([0.0, a, 0.0]).apply(b) for a, b in zip(heading, body, strict=True)])
    return turned + root[:, None] + np.asarray(shift)


def facing(positions):
    """(T, 3) unit facings: up x (right hip - left hip + right shoulder - left shoulder), made unit."""
    j = {name: positions[:, h.JOINTS.index(name)] for name in ("left_hip", "right_hip", "left_shoulder",
                                                              "right_shoulder")}
    across = j["right_hip"] - j["left_hip"] + j["right_shoulder"] - j["left_shoulder"]
    forward = np.cross([0.0, 1.0, 0.0], across)
    return forward / np.linalg.norm(forward, axis=1, keepdims=True)


def group(f, name):
    return f[:, h.GROUPS[name]]


# --- the skeleton and the layout -------------------------------------------------------------------

def test_joints_parents_and_chains_are_the_smpl_body_as_humanml3d_uses_it():
    assert h.JOINTS == ("pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
                        "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
                        "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
                        "left_wrist", "right_wrist")
    from_chains = {child: parent for chain in h.CHAINS for parent, child in pairwise(chain)}
    assert h.PARENTS == (-1, *(from_chains[j] for j in range(1, 22)))
    assert sorted(j for chain in h.CHAINS for j in chain[1:]) == list(range(1, 22))
    assert [h.JOINTS[j] for j in h.RIGHT] == [h.JOINTS[j].replace("left", "right") for j in h.LEFT]
    assert [h.JOINTS[j] for j in h.FEET] == ["left_ankle", "left_foot", "right_ankle", "right_foot"]


def test_groups_tile_the_263_features_in_order():
    sizes = {name: part.stop - part.start for name, part in h.GROUPS.items()}
    assert sizes == {"root_angular_velocity": 1, "root_linear_velocity": 2, "root_height": 1, "ric": 63,
                     "rotations": 126, "velocities": 66, "contacts": 4}
    parts = list(h.GROUPS.values())
    assert parts[0].start == 0 and parts[-1].stop == h.FEATURES == 263
    assert all(a.stop == b.start for a, b in pairwise(parts))


def test_groups_are_the_groups_of_the_released_std():
    std = np.load(EXAMPLE / "Std.npy")
    parts = list(h.GROUPS.values())
    for part in parts:
        assert np.ptp(std[part]) == 0, part  # one value within each group
    for a, b in pairwise(parts):
        assert std[a.stop - 1] != std[b.start], (a, b)  # and another in the next


def test_target_offsets_are_the_released_skeleton():
    joints, _ = released()
    joints = joints.astype(np.float64)
    lengths = np.linalg.norm(joints[:, 1:] - joints[:, list(h.PARENTS[1:])], axis=-1)  # (170, 21)
    assert np.abs(np.linalg.norm(h.TARGET_OFFSETS[1:], axis=1) - lengths[0]).max() < 1e-8
    assert np.abs(lengths - lengths[0]).max() < 3e-6  # every frame carries the same skeleton
    directions = h.TARGET_OFFSETS[1:] / lengths[0][:, None]
    assert np.allclose(directions, h.RAW_OFFSETS[1:], atol=1e-6)
    assert h.TARGET_OFFSETS.shape == (22, 3) and not h.TARGET_OFFSETS[0].any()


# --- the released example --------------------------------------------------------------------------

def test_features_reproduce_the_released_vectors():
    joints, vectors = released()
    f = h.features(joints)
    assert f.shape == (169, 263) and f.dtype == np.float32
    # Row t of both comes from frames t and t + 1 of the same canonical motion: new_joints are its frames
    # 0 .. 169, new_joint_vecs' rows 0 .. 169 came from its frames 0 .. 170, so the last row has no partner.
    same = len(joints) - 1 - REACH  # rows 0 .. 88 use facings the missing frame 170 cannot reach
    for name, part in h.GROUPS.items():
        assert np.abs(f[:same, part] - vectors[:same, part]).max() <= TOLERANCE[name], name
    for name in ("root_height", "contacts"):  # no facing in them: every row matches
        assert np.abs(group(f, name) - group(vectors[:-1], name)).max() <= TOLERANCE[name], name


def test_features_reproduce_every_released_row_given_the_frame_the_last_row_moves_to():
    joints, vectors = released()
    # The last row's joint velocities (frame 169 -> 170, turned by frame 169's root rotation) give frame 170:
    # the root's half-angle at frame 169 is the sum of the angular velocities before it.
    half = vectors[:-1, 0].astype(np.float64).sum()
    velocity = group(vectors[-1:], "velocities").reshape(22, 3)
    last = joints[-1] + Rotation.from_rotvec([0.0, -2 * half, 0.0]).apply(velocity)
    f = h.features(np.concatenate([joints, last[None]]))
    assert f.shape == vectors.shape
    for name, part in h.GROUPS.items():
        assert np.abs(f[:, part] - vectors[:, part]).max() <= TOLERANCE[name], name
    # Without that frame the last rows do differ, through the smoothed facing alone.
    short = h.features(joints)
    assert np.abs(group(short, "ric")[-10:] - group(vectors[:-1], "ric")[-10:]).max() > 1e-3


def test_positions_recover_the_released_joints_from_the_released_vectors():
    joints, vectors = released()
    recovered = h.positions(vectors)
    assert recovered.shape == joints.shape and recovered.dtype == np.float32
    assert np.abs(recovered - joints).max() < 1e-5


def test_positions_invert_features_on_the_example():
    joints, _ = released()
    canonical = h.canonical(joints)
    assert np.abs(canonical - joints).max() < 1e-5  # the released frames are canonical already
    assert np.abs(h.positions(h.features(joints)) - canonical[:-1]).max() < 1e-3


def test_positions_invert_features_on_a_walk_that_turns():
    motion = walk(frames=80, turn=0.02, size=1.2, yaw=2.0, shift=(3.0, 0.5, -1.0))  # 92 degrees in all
    canonical = h.canonical(motion)
    recovered = h.positions(h.features(motion))
    assert recovered.shape == (79, 22, 3)
    assert np.abs(recovered - canonical[:-1]).max() < 1e-3
    assert np.ptp(canonical[:, 0, 0]) > 0.5 and np.ptp(canonical[:, 0, 2]) > 0.5  # it did move and turn


# --- conventions -----------------------------------------------------------------------------------

def test_walking_forwards_along_plus_z_gives_a_positive_forward_velocity():
    forwards = h.features(walk(speed=0.05))
    backwards = h.features(walk(speed=-0.05))
    scale = h.BONE_LENGTHS[list(h.LEG)].sum() / np.linalg.norm(np.diff(np.asarray(SMPL_REST)[[2, 5, 8]], axis=0),
                                                               axis=1).sum()
    linear = group(forwards, "root_linear_velocity")
    assert np.allclose(linear[:, 1], 0.05 * scale, atol=2e-3)  # z, in target-skeleton metres a frame
    assert np.abs(linear[:, 0]).max() < 2e-3  # x: no sideways motion
    assert np.allclose(group(backwards, "root_linear_velocity")[:, 1], -0.05 * scale, atol=2e-3)
    turns = group(forwards, "root_angular_velocity")
    assert np.abs(turns[1:]).max() < 1e-6
    # Row 0 turns from the identity to frame 1's facing as the root rotation sees it (the hips' vector
    # reversed): on the target skeleton, whose left and right bones differ a little, not quite +Z.
    assert 0 < abs(turns[0, 0]) < 1e-3


def test_turning_left_gives_a_negative_angular_velocity_of_half_the_turn():
    left = h.features(walk(frames=200, turn=0.01))
    right = h.features(walk(frames=200, turn=-0.01))
    middle = slice(REACH, 200 - 2 - REACH)  # rows whose smoothed facings reach neither end
    assert np.allclose(group(left, "root_angular_velocity")[middle], -0.005, atol=1e-5)
    assert np.allclose(group(right, "root_angular_velocity")[middle], 0.005, atol=1e-5)
    # The body keeps facing +Z in its own frame: it walks forwards (z), not sideways.
    linear = group(left, "root_linear_velocity")[middle]
    assert (linear[:, 1] > 0.04).all() and (np.abs(linear[:, 0]) < 2e-3).all()


def test_a_turn_through_180_degrees_flips_that_rows_sign_as_the_reference_does():
    turns = group(h.features(walk(frames=100, turn=0.05)), "root_angular_velocity")[1:, 0]  # 5 rad in all
    assert (turns < 0).sum() == len(turns) - 1  # a left turn throughout, but for one row
    flipped = np.flatnonzero(turns > 0)
    assert len(flipped) == 1 and abs(turns[flipped[0]] - 0.025) < 5e-3


def test_canonical_faces_plus_z_stands_on_the_floor_and_starts_over_the_origin():
    motion = walk(frames=40, turn=0.03, size=0.9, yaw=-2.4, shift=(1.5, 0.7, 4.0))
    assert facing(motion[:1])[0] @ [0.0, 0.0, 1.0] < 0  # it starts facing away from +Z
    canonical = h.canonical(motion)
    assert np.allclose(facing(canonical[:1])[0], [0.0, 0.0, 1.0], atol=1e-9)
    assert abs(canonical[..., 1].min()) < 1e-12
    assert np.allclose(canonical[0, 0, [0, 2]], 0.0, atol=1e-12)
    assert canonical[0, 0, 1] > 0.5  # the pelvis stays at its height


def test_retarget_gives_the_target_bone_lengths_and_keeps_the_bone_directions():
    rng = np.random.default_rng(3)
    motion = walk(frames=30, size=1.3) * rng.uniform(0.8, 1.2, size=3)  # a bigger body, other proportions
    motion += rng.normal(scale=0.01, size=motion.shape)
    target = h.retarget(motion)
    assert np.abs(h.bone_lengths(target) - h.BONE_LENGTHS).max() < 1e-9
    assert np.abs(h.bone_lengths(h.canonical(motion)) - h.BONE_LENGTHS).max() < 1e-9
    assert np.abs(h.bone_lengths(motion) - h.BONE_LENGTHS).max() > 0.05  # it was another skeleton

    def directions(p):
        bones = p[:, 1:] - p[:, list(h.PARENTS[1:])]
        return bones / np.linalg.norm(bones, axis=-1, keepdims=True)

    assert np.abs(directions(target) - directions(motion)).max() < 1e-9
    leg = np.linalg.norm(motion[0, [5, 8]] - motion[0, [2, 5]], axis=-1).sum()
    assert np.allclose(target[:, 0], motion[:, 0] * h.BONE_LENGTHS[[5, 8]].sum() / leg)


def test_contacts_are_one_for_a_planted_foot_and_zero_for_a_moving_one():
    frames = 6
    p = np.zeros((frames, 22, 3))
    step = np.arange(frames)[:, None]
    left_ankle, left_foot, right_ankle, right_foot = h.FEET
    p[:, left_ankle] = 0.3  # planted
    p[:, left_foot] = step * [0.0, 0.0, 0.05]  # 0.05 m a frame: 0.0025 m^2 >= 0.002, no contact
    p[:, right_ankle] = step * [0.1, 0.0, 0.0]  # 0.1 m a frame: 0.01 m^2
    p[:, right_foot] = step * [0.0, 0.03, 0.0]  # 0.03 m a frame (> 0.002 m): 0.0009 m^2 < 0.002, a contact
    c = h.contacts(p)
    assert c.shape == (frames - 1, 4) and c.dtype == np.float32
    assert (c == [1.0, 0.0, 0.0, 1.0]).all()  # the threshold is on the squared displacement
    assert (h.contacts(p, threshold=0.0005) == [1.0, 0.0, 0.0, 0.0]).all()


def test_feature_contacts_are_the_canonical_motions():
    motion = walk(frames=40, size=1.1)
    f = h.features(motion)
    c = group(f, "contacts")
    assert (c == h.contacts(h.canonical(motion))).all()
    assert 0 < c.mean() < 1  # some planted and some moving frames
    assert (group(h.features(motion, contact_threshold=1.0), "contacts") == 1).all()


def test_mean_std_averages_the_std_within_each_group():
    rng = np.random.default_rng(0)
    arrays = [rng.normal(size=(n, 263)) * rng.uniform(0.1, 3.0, size=263) + 5.0 for n in (7, 12)]
    mean, std = h.mean_std(arrays)
    data = np.concatenate(arrays)
    assert mean.shape == std.shape == (263,) and mean.dtype == std.dtype == np.float32
    assert np.allclose(mean, data.mean(axis=0), atol=1e-5)
    population = data.std(axis=0)  # ddof 0, as numpy's default the reference uses
    for name, part in h.GROUPS.items():
        assert np.allclose(std[part], population[part].mean(), rtol=1e-6), name
    assert std[0] == pytest.approx(population[0], rel=1e-6)  # a group of one keeps its own
    assert std[1] != pytest.approx(population[1], rel=1e-3)  # a group of two does not


def test_mean_std_rejects_what_it_cannot_use():
    with pytest.raises(ValueError, match="at least one"):
        h.mean_std([])
    with pytest.raises(ValueError, match="263"):
        h.mean_std([np.zeros((3, 262))])
    bad = np.zeros((3, 263))
    bad[1, 5] = np.nan
    with pytest.raises(ValueError, match="finite"):
        h.mean_std([np.zeros((3, 263)), bad])


def test_mirror_twice_is_the_identity_and_swaps_left_and_right():
    motion = walk(frames=10, turn=0.05, yaw=0.7, shift=(0.3, 0.0, 0.2))
    mirrored = h.mirror(motion)
    assert np.array_equal(h.mirror(mirrored), motion)
    for j, name in enumerate(h.JOINTS):
        side, _, part = name.partition("_")
        other = h.JOINTS.index(f"{SIDE[side]}_{part}") if side in SIDE else j
        assert np.array_equal(mirrored[:, j], motion[:, other] * [-1.0, 1.0, 1.0]), name


def test_mirror_turns_a_left_turn_into_a_right_turn():
    motion = walk(frames=80, turn=0.04, yaw=0.5)
    turn = group(h.features(motion), "root_angular_velocity")
    mirrored = group(h.features(h.mirror(motion)), "root_angular_velocity")
    assert (turn[20:60] < -0.01).all()
    assert np.allclose(mirrored[1:], -turn[1:], atol=1e-6)
    # Row 0 (the turn from the identity) also sees the target skeleton's own small left-right differences.
    assert np.allclose(mirrored[0], -turn[0], atol=2e-3)


# --- input checks ----------------------------------------------------------------------------------

@pytest.mark.parametrize("shape", [(10, 24, 3), (10, 22), (22, 3), (10, 22, 4)])
def test_positions_of_the_wrong_shape_are_refused(shape):
    with pytest.raises(ValueError, match=r"\(frames, 22, 3\)"):
        h.features(np.zeros(shape))


def test_bad_input_is_refused_with_a_reason():
    motion = walk(frames=5)
    with pytest.raises(ValueError, match="at least 2 frames"):
        h.features(motion[:1])
    broken = motion.copy()
    broken[2, 7, 1] = np.inf
    with pytest.raises(ValueError, match="finite"):
        h.features(broken)
    with pytest.raises(ValueError, match="contact_threshold"):
        h.features(motion, contact_threshold=0.0)
    with pytest.raises(ValueError, match="263"):
        h.positions(np.zeros((4, 251)))
    with pytest.raises(ValueError, match="finite"):
        h.positions(np.full((4, 263), np.nan))
    collapsed = motion.copy()
    collapsed[:, 5] = collapsed[:, 2]  # the right knee on the right hip
    with pytest.raises(ValueError, match="zero length"):
        h.features(collapsed)
