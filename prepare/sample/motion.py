"""Motion for the sample data: each action class moves in its own recognisable way.

A clip is a list of (class, start s, end s); the pose at time t is a standing base pose plus, for each
action, its movement weighted by a smooth ramp in and out of the action, so transitions are smooth and
overlapping actions blend. Poses are SMPL axis-angle (F, 72) in the SMPL canonical frame (y up).

``clip`` makes the default sample's clips: once seated, the body stays seated (``performed``), and it
stands on the floor, its height following its legs (``skeleton.stand``), so a walk keeps a foot on the
floor and a sit goes down as far as the legs take it.
"""

from __future__ import annotations

import numpy as np

from . import skeleton

# The sample's action classes: Charades codes and names, each with a movement below.
CLASSES = {
    "c097": "Walking through a doorway",
    "c151": "Someone is going from standing to sitting",
    "c083": "Reaching for and grabbing a picture",
    "c149": "Someone is laughing",
    "c150": "Someone is running somewhere",
    "c153": "Someone is sneezing",
    "c144": "Fixing their hair",
    "c126": "Throwing something on the floor",
}
RAMP_S = 0.4
WALK_VELOCITY = (0.35, 0.0, 0.1)  # m/s: across the room and a little towards the camera, 0.36 m/s
WALK = "c097"
SIT = "c151"
SOLO = (WALK, SIT)  # walking and sitting move the whole body: no other action overlaps their spans
SEATED = ("c083", "c149", "c153", "c144", "c126")  # actions of the upper body, which a seated body can do

L_HIP, R_HIP, SPINE1, L_KNEE, R_KNEE, SPINE2, SPINE3, NECK, HEAD = 1, 2, 3, 4, 5, 6, 9, 12, 15
L_SHOULDER, R_SHOULDER, L_ELBOW, R_ELBOW = 16, 17, 18, 19
X, Y, Z = 0, 1, 2


def _smooth(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def base_pose(frames: int) -> np.ndarray:
    """Standing, arms down at the sides, elbows slightly bent."""
    pose = np.zeros((frames, 24, 3))
    pose[:, L_SHOULDER, Z], pose[:, R_SHOULDER, Z] = -1.25, 1.25
    pose[:, L_ELBOW, Y], pose[:, R_ELBOW, Y] = -0.2, 0.2
    return pose


def _gait(t, pose, hz, amp, arms):
    phase = np.sin(2 * np.pi * hz * t)
    pose[:, L_HIP, X], pose[:, R_HIP, X] = -amp * phase, amp * phase
    pose[:, L_KNEE, X] = 1.4 * amp * np.clip(phase, 0, None)
    pose[:, R_KNEE, X] = 1.4 * amp * np.clip(-phase, 0, None)
    pose[:, L_SHOULDER, X], pose[:, R_SHOULDER, X] = arms * phase, -arms * phase


def walk(t, pose, transl):
    _gait(t, pose, 0.9, 0.3, 0.35)
    pose[:, 0, Y] = np.arctan2(WALK_VELOCITY[X], WALK_VELOCITY[Z])  # facing the way it walks
    return np.tile(WALK_VELOCITY, (len(t), 1))


def run(t, pose, transl):
    _gait(t, pose, 1.8, 0.8, 0.8)
    pose[:, L_ELBOW, Y], pose[:, R_ELBOW, Y] = -1.2, 1.2
    pose[:, SPINE1, X] = 0.25


def sit(t, pose, transl):
    """Down onto a seat over 1.5 s, thighs level: with the feet on the floor the pelvis is 0.38 m lower."""
    p = _smooth(t / 1.5)
    pose[:, L_HIP, X] = pose[:, R_HIP, X] = -1.57 * p
    pose[:, L_KNEE, X] = pose[:, R_KNEE, X] = 1.7 * p
    pose[:, SPINE1, X] = 0.3 * p
    transl[:, Z] = -0.15 * p


def reach(t, pose, transl):
    p = _smooth(t / 1.0) * (0.8 + 0.2 * np.cos(2 * np.pi * 0.5 * t))
    pose[:, R_SHOULDER, X] = -1.3 * p
    pose[:, R_SHOULDER, Z] = -0.9 * p
    pose[:, R_ELBOW, Y] = -0.2 * p
    pose[:, SPINE1, X] = 0.25 * p


def laugh(t, pose, transl):
    bob = np.sin(2 * np.pi * 3.0 * t)
    pose[:, SPINE2, X] = 0.22 * bob
    pose[:, HEAD, X] = -0.3 * bob
    pose[:, L_SHOULDER, Z], pose[:, R_SHOULDER, Z] = 0.15 * bob, -0.15 * bob


def sneeze(t, pose, transl):
    cycle = (t % 1.4) / 1.4
    pulse = np.exp(-((cycle - 0.5) / 0.08) ** 2)
    pose[:, SPINE1, X] = 0.55 * pulse
    pose[:, NECK, X] = 0.45 * pulse
    pose[:, L_ELBOW, Y], pose[:, R_ELBOW, Y] = -1.6 * pulse, 1.6 * pulse
    pose[:, L_SHOULDER, X] = pose[:, R_SHOULDER, X] = -0.7 * pulse


def fix_hair(t, pose, transl):
    p = _smooth(t / 0.8)
    wiggle = 0.3 * np.sin(2 * np.pi * 2.0 * t)
    pose[:, L_SHOULDER, Z], pose[:, R_SHOULDER, Z] = 1.2 * p, -1.2 * p
    pose[:, L_ELBOW, Y] = -(2.0 + wiggle) * p
    pose[:, R_ELBOW, Y] = (2.0 - wiggle) * p
    pose[:, HEAD, X] = 0.2 * p


def throw(t, pose, transl):
    cycle = (t % 1.6) / 1.6
    swing = np.where(cycle < 0.6, -2.2 * _smooth(cycle / 0.6), -2.2 + 2.8 * _smooth((cycle - 0.6) / 0.4))
    pose[:, R_SHOULDER, X] = swing
    pose[:, SPINE2, Y] = -0.15 * swing
    pose[:, SPINE1, X] = 0.4 * np.clip(swing, 0, None)


MOVES = {"c097": walk, "c151": sit, "c083": reach, "c149": laugh, "c150": run, "c153": sneeze,
         "c144": fix_hair, "c126": throw}


def synthesise(actions: list[tuple[str, float, float]], frames: int, fps: float,
               rng: np.random.Generator, moves=None) -> tuple[np.ndarray, np.ndarray]:
    """Pose (F, 72) and translation (F, 3, SMPL frame, metres) of a clip with these actions.

    ``moves`` gives each action its movement ``move(t, pose, transl)`` (default ``MOVES[code]``); a
    movement that returns a velocity (F, 3, m/s) travels: the weighted velocity is integrated.
    """
    t = np.arange(frames) / fps
    pose = base_pose(frames)
    transl = np.zeros((frames, 3))
    velocity = np.zeros((frames, 3))
    for (code, start, end), move in zip(actions, moves or [MOVES[code] for code, _, _ in actions]):
        if end <= start:
            continue
        weight = _smooth((t - start) / RAMP_S) * _smooth((end - t) / RAMP_S)
        offset, shift = np.zeros_like(pose), np.zeros_like(transl)
        travel = move(t - start, offset, shift)
        pose += weight[:, None, None] * offset
        transl += weight[:, None] * shift
        if travel is not None:
            velocity += weight[:, None] * travel
    if velocity.any():
        transl += np.cumsum(velocity, axis=0) / fps
    # Idle sway, so no two frames are identical.
    for joint, axis in ((SPINE1, Y), (SPINE3, X), (HEAD, Y), (0, Y)):
        pose[:, joint, axis] += 0.04 * np.sin(2 * np.pi * rng.uniform(0.1, 0.4) * t + rng.uniform(0, 2 * np.pi))
    return pose.reshape(frames, 72), transl


def performed(actions: list[tuple[str, float, float]]) -> list[tuple[str, float, float]]:
    """The spans the body moves through for annotated ``actions``: a sit goes on to the end of the clip (the
    body never stands up again, so that no span holds a rise)."""
    return [(code, start, np.inf if code == SIT else end) for code, start, end in actions]


def centred(transl: np.ndarray) -> np.ndarray:
    """``transl`` (F, 3) with its path (x and z) centred on the origin, in place."""
    path = transl[:, [X, Z]]
    transl[:, [X, Z]] -= (path.min(axis=0) + path.max(axis=0)) / 2
    return transl


def clip(actions: list[tuple[str, float, float]], frames: int, fps: float,
         rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Pose (F, 72) and translation (F, 3) of a default-sample clip of these annotated actions: performed
    (``performed``), blended (``synthesise``), standing on the floor (``skeleton.stand``), its path centred."""
    pose, transl = synthesise(performed(actions), frames, fps, rng)
    return pose, centred(skeleton.stand(pose, transl))
