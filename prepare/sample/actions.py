"""The evaluation profile's 32 action classes and its sequence plans.

Each class is an ``Action`` record: a Charades code and name that fit the movement, and the movement
as channels, each one joint axis (SMPL axis-angle, added to ``motion.base_pose``) times an amplitude
times a wave of time (a hold that rises and stays, an oscillation, a periodic bump or spike). ``lift``
channels offset the translation the same way and ``travel`` is a velocity that is integrated, so a
walk ends somewhere else. Left/right pairs are mirror images (``mirror``).

Every performance of a class is one ``Instance`` with its own ``Style``: speed (x0.75-1.3), amplitude
(x0.7-1.3), phase, left/right asymmetry and a small personal offset pose held while it acts. ``plan``
deals the classes evenly into sequences of 4-8 actions, some overlapping the previous one by 10-30 %.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .motion import (HEAD, L_ELBOW, L_HIP, L_KNEE, L_SHOULDER, NECK, R_ELBOW, R_HIP, R_KNEE, R_SHOULDER,
                     SPINE1, SPINE2, SPINE3, X, Y, Z, _smooth, centred, synthesise as _blend)

Wave = Callable[[np.ndarray, float], np.ndarray]  # (scaled time since the action started s, phase) -> (F,)
ROOT = 0
MIRRORED = {1: 2, 4: 5, 7: 8, 10: 11, 13: 14, 16: 17, 18: 19, 20: 21, 22: 23}
MIRRORED.update({b: a for a, b in MIRRORED.items()})
LEFT = (1, 4, 7, 10, 13, 16, 18, 20, 22)
SIDE = np.zeros(24)  # +1 on the body's left joints, -1 on the right
SIDE[list(LEFT)], SIDE[[MIRRORED[j] for j in LEFT]] = 1.0, -1.0


# --- waves -------------------------------------------------------------------------------------

def _cycle(hz: float, shift: float, s: np.ndarray, phase: float) -> np.ndarray:
    return 2 * np.pi * (hz * s + phase + shift)


def hold(rise: float = 1.0) -> Wave:
    """Rise smoothly to 1 over ``rise`` seconds and stay."""
    return lambda s, phase: _smooth(s / rise)


def release(after: float, fall: float = 1.0) -> Wave:
    """Start at 1 and fall smoothly to 0 after ``after`` seconds."""
    return lambda s, phase: 1.0 - _smooth((s - after) / fall)


def osc(hz: float, shift: float = 0.0) -> Wave:
    return lambda s, phase: np.sin(_cycle(hz, shift, s, phase))


def half(hz: float, shift: float = 0.0) -> Wave:
    """The positive half of an oscillation (one leg of a gait)."""
    return lambda s, phase: np.clip(np.sin(_cycle(hz, shift, s, phase)), 0.0, None)


def bump(hz: float, shift: float = 0.0) -> Wave:
    """0 -> 1 -> 0 once per cycle, smoothly."""
    return lambda s, phase: 0.5 - 0.5 * np.cos(_cycle(hz, shift, s, phase))


def spike(hz: float, width: float = 0.1, shift: float = 0.0) -> Wave:
    """A short pulse once per cycle (a kick, a jump); ``width`` is a fraction of the cycle."""
    return lambda s, phase: np.exp(-((((hz * s + phase + shift) % 1.0) - 0.5) / width) ** 2)


# --- classes -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Action:
    code: str  # a Charades code whose action fits the movement
    move: str  # what the body does
    joints: tuple[tuple[int, int, float, Wave], ...]  # (joint, axis, radians, wave)
    lift: tuple[tuple[int, float, Wave], ...] = ()  # (axis, metres, wave)
    travel: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s while acting (SMPL frame: +x left, +z forward)


def mirror(action: Action, code: str, move: str) -> Action:
    """The left/right mirror image: joints swap sides, rotations about y and z and motion along x flip."""
    flip = (1.0, -1.0, -1.0)
    return Action(code, move,
                  tuple((MIRRORED.get(j, j), a, amp * flip[a], w) for j, a, amp, w in action.joints),
                  tuple((a, -m if a == X else m, w) for a, m, w in action.lift),
                  (-action.travel[0], action.travel[1], action.travel[2]))


def _legs(hz: float, hip: float, knee: float, arms: float = 0.0, march: bool = False):
    """Alternating legs: hips swing (walk, run) or lift (march), each knee bends on its leg's half
    cycle, the arms swing against the legs."""
    left, right = (half(hz), half(hz, 0.5)) if march else (osc(hz), osc(hz, 0.5))
    return ((L_HIP, X, -hip, left), (R_HIP, X, -hip, right), (L_KNEE, X, knee, half(hz)),
            (R_KNEE, X, knee, half(hz, 0.5)), (L_SHOULDER, X, arms, osc(hz)), (R_SHOULDER, X, -arms, osc(hz)))


def _both(joint: int, axis: int, amount: float, wave: Wave):
    """A channel on ``joint`` and its mirror image on the other side's joint."""
    return ((joint, axis, amount, wave), (MIRRORED[joint], axis, amount if axis == X else -amount, wave))


def _seat(depth: float, wave: Wave):
    """Hips and knees bend and the pelvis drops and moves back (sit, stand up, crouch, squat)."""
    return (_both(L_HIP, X, -1.4 * depth, wave) + _both(L_KNEE, X, 1.5 * depth, wave)
            + ((SPINE1, X, 0.3 * depth, wave),)), ((Y, -0.35 * depth, wave), (Z, -0.12 * depth, wave))


_SIT, _SIT_LIFT = _seat(1.0, hold(1.4))
_STAND, _STAND_LIFT = _seat(1.0, release(0.5, 1.3))
_CROUCH, _CROUCH_LIFT = _seat(1.45, hold(1.0))
_SQUAT, _SQUAT_LIFT = _seat(1.1, bump(0.8))
_ARMS_FORWARD = _both(L_SHOULDER, Y, -1.3, hold(0.8)) + _both(L_SHOULDER, Z, 1.0, hold(0.8))
_SIDE_STEP = Action("c082", "side steps to the left", (
    (L_HIP, Z, 0.35, bump(0.8)), (R_HIP, Z, -0.2, bump(0.8, 0.35)), (L_KNEE, X, 0.3, bump(0.8)),
    (L_SHOULDER, Z, 0.3, hold(0.6)), (R_SHOULDER, Z, -0.3, hold(0.6))), travel=(0.3, 0.0, 0.0))
_LEAN = Action("c089", "lean to the left", (
    (SPINE1, Z, -0.3, hold(1.0)), (SPINE2, Z, -0.25, hold(1.0)), (SPINE3, Z, -0.2, hold(1.0)),
    (HEAD, Z, 0.2, hold(1.0)), (R_SHOULDER, Z, -0.35, hold(1.0))))
_KNEE_UP = Action("c055", "raise the right knee, hands to the foot", (
    (R_HIP, X, -1.3, hold(0.8)), (R_KNEE, X, 1.6, hold(0.8)), (SPINE1, X, 0.45, hold(0.8)))
    + _both(L_SHOULDER, Y, -0.7, hold(0.8)) + _both(L_ELBOW, Y, -0.5, hold(0.8)), lift=((Y, 0.02, hold(0.8)),))
_WAVE = Action("c091", "wave the right arm overhead", (
    (R_SHOULDER, Z, -1.9, hold(0.5)), (R_SHOULDER, Z, 0.45, osc(1.4)), (R_ELBOW, Y, 0.7, hold(0.5)),
    (R_ELBOW, Y, 0.5, bump(1.4)), (SPINE1, Z, -0.08, osc(1.4))))

ACTIONS = (
    Action("c097", "walk forward", _legs(0.9, 0.45, 0.6, 0.35), lift=((Y, 0.03, bump(1.8)),),
           travel=(0.0, 0.0, 0.4)),
    Action("c150", "run forward", _legs(1.6, 0.8, 1.2, 0.8) + _both(L_ELBOW, Y, -1.3, hold(0.3))
           + ((SPINE1, X, 0.3, hold(0.5)),), lift=((Y, 0.07, bump(3.2)),), travel=(0.0, 0.0, 0.6)),
    Action("c060", "march in place", _legs(0.8, 1.2, 1.5, 0.5, march=True), lift=((Y, 0.02, bump(1.6)),)),
    _SIDE_STEP,
    mirror(_SIDE_STEP, "c114", "side steps to the right"),
    Action("c092", "turn around", ((ROOT, Y, np.pi, hold(1.3)),) + _legs(1.2, 0.15, 0.35)),
    Action("c148", "jump", _both(L_HIP, X, -0.7, spike(0.9, 0.14, 0.2)) + _both(L_KNEE, X, 1.1, spike(0.9, 0.14, 0.2))
           + _both(L_SHOULDER, Y, -1.4, spike(0.9, 0.12)),
           lift=((Y, 0.25, spike(0.9, 0.1)), (Y, -0.2, spike(0.9, 0.14, 0.2)))),  # crouch, then take off
    Action("c151", "sit down", _SIT, lift=_SIT_LIFT),
    Action("c154", "stand up", _STAND + _both(L_SHOULDER, Y, -0.8, release(0.3, 1.0)), lift=_STAND_LIFT),
    Action("c125", "crouch down low", _CROUCH + _ARMS_FORWARD, lift=_CROUCH_LIFT),
    Action("c127", "squat up and down, arms forward", _SQUAT + _both(L_SHOULDER, Y, -1.3, bump(0.8))
           + _both(L_SHOULDER, Z, 1.0, bump(0.8)), lift=_SQUAT_LIFT),
    Action("c056", "bend forward", (
        (SPINE1, X, 0.8, hold(1.0)), (SPINE2, X, 0.45, hold(1.0)), (NECK, X, -0.3, hold(1.0)))
        + _both(L_SHOULDER, Y, -0.9, hold(1.0))),
    Action("c079", "lunge forward on the right leg", (
        (R_HIP, X, -1.2, hold(0.9)), (R_KNEE, X, 1.3, hold(0.9)), (L_HIP, X, 0.45, hold(0.9)),
        (L_KNEE, X, 1.1, hold(0.9)), (SPINE1, X, 0.15, hold(0.9))),
        lift=((Y, -0.28, hold(0.9)), (Z, 0.25, hold(0.9)))),
    Action("c102", "twist the torso", (
        (SPINE1, Y, 0.45, osc(0.7)), (SPINE2, Y, 0.35, osc(0.7)), (SPINE3, Y, 0.25, osc(0.7)))
        + _both(L_SHOULDER, Z, 1.1, hold(0.5)) + _both(L_ELBOW, Y, 0.1, hold(0.5))),
    _LEAN,
    mirror(_LEAN, "c112", "lean to the right"),
    Action("c006", "kick with the right leg", (
        (R_HIP, X, -1.4, spike(0.7, 0.12)), (R_KNEE, X, 1.2, spike(0.7, 0.1, 0.08)),
        (SPINE1, X, -0.2, spike(0.7, 0.15))) + _both(L_SHOULDER, Z, 0.6, spike(0.7, 0.2))),
    _KNEE_UP,
    mirror(_KNEE_UP, "c057", "raise the left knee, hands to the foot"),
    Action("c083", "reach forward with the right arm", (
        (R_SHOULDER, Y, 1.4, hold(0.9)), (R_SHOULDER, Z, -1.5, hold(0.9)), (R_ELBOW, Y, -0.2, hold(0.9)),
        (SPINE1, X, 0.3, hold(0.9)), (R_SHOULDER, Y, 0.15, osc(0.5)))),
    Action("c081", "reach up with the right arm", (
        (R_SHOULDER, Z, -2.8, hold(0.9)), (R_ELBOW, Y, -0.2, hold(0.9)), (SPINE1, Z, -0.12, hold(0.9)),
        (HEAD, X, -0.25, hold(0.9))), lift=((Y, 0.04, hold(0.9)),)),
    Action("c090", "raise both arms up and down", _both(L_SHOULDER, Z, 2.7, bump(0.6)) + ((HEAD, X, -0.2, bump(0.6)),)),
    _WAVE,
    mirror(_WAVE, "c095", "wave the left arm overhead"),
    Action("c131", "clap", _both(L_SHOULDER, Y, -1.45, hold(0.5)) + _both(L_SHOULDER, Z, 1.25, hold(0.5))
           + _both(L_SHOULDER, Y, 0.35, osc(2.0)) + _both(L_ELBOW, Y, -0.4, hold(0.5))),
    Action("c007", "punch, left and right", _both(L_ELBOW, Y, -1.7, hold(0.4)) + (
        (R_SHOULDER, Y, 1.3, spike(1.0, 0.15)), (R_SHOULDER, Z, -1.2, spike(1.0, 0.15)),
        (R_ELBOW, Y, -1.5, spike(1.0, 0.15)),
        (L_SHOULDER, Y, -1.3, spike(1.0, 0.15, 0.5)), (L_SHOULDER, Z, 1.2, spike(1.0, 0.15, 0.5)),
        (L_ELBOW, Y, 1.5, spike(1.0, 0.15, 0.5)), (SPINE2, Y, 0.25, osc(1.0, 0.25)))),
    Action("c075", "circle both arms", _both(L_SHOULDER, Z, 1.25, hold(0.5)) + _both(L_SHOULDER, X, 0.5, osc(1.1))
           + _both(L_SHOULDER, Y, 0.5, osc(1.1, 0.25))),
    Action("c133", "stretch, arms high and back arched", _both(L_SHOULDER, Z, 2.4, hold(1.2)) + (
        (SPINE1, X, -0.35, hold(1.2)), (SPINE2, X, -0.25, hold(1.2)), (HEAD, X, -0.4, hold(1.2))),
        lift=((Y, 0.04, hold(1.2)),)),
    Action("c152", "nod", ((HEAD, X, 0.35, osc(1.6)), (NECK, X, 0.2, osc(1.6)))),
    Action("c149", "laugh, hands on the belly", ((SPINE2, X, 0.22, osc(3.0)), (HEAD, X, -0.3, osc(3.0)))
           + _both(L_SHOULDER, Y, -0.5, hold(0.5)) + _both(L_ELBOW, Y, -1.3, hold(0.5))),
    Action("c106", "drink, right hand to the mouth", (
        (R_SHOULDER, Y, 0.7, hold(0.7)), (R_SHOULDER, Z, -0.5, hold(0.7)), (R_ELBOW, Y, 2.1, hold(0.7)),
        (HEAD, X, -0.35, bump(0.5)), (R_SHOULDER, Z, -0.35, bump(0.5)))),
    Action("c126", "throw overarm with the right arm", (
        (R_SHOULDER, Z, -2.4, bump(0.6)), (R_SHOULDER, Y, 0.9, spike(0.6, 0.12, 0.15)), (R_ELBOW, Y, 1.2, bump(0.6)),
        (SPINE2, Y, 0.35, osc(0.6)), (SPINE1, X, 0.25, spike(0.6, 0.12, 0.15)))),
)
BY_CODE = {a.code: a for a in ACTIONS}
assert len(BY_CODE) == len(ACTIONS) == 32


@functools.cache
def classes() -> dict[str, str]:
    """{code: Charades name} of the 32 classes, from the official class list."""
    from importlib import resources

    from ..formats import charades

    with resources.as_file(resources.files("prepare.data").joinpath("Charades_v1_classes.txt")) as path:
        names = charades.read_code_file(path)
    return {a.code: names[a.code] for a in ACTIONS}


# --- instances ---------------------------------------------------------------------------------

STYLE_JOINTS = ((SPINE1, X), (SPINE1, Z), (SPINE3, Y), (HEAD, X), (HEAD, Z), (L_SHOULDER, Z), (R_SHOULDER, Z),
                (L_SHOULDER, X), (R_SHOULDER, X), (L_ELBOW, Y), (R_ELBOW, Y), (L_HIP, Z), (R_HIP, Z))


@dataclass(frozen=True)
class Style:
    """How one instance is performed."""

    speed: float = 1.0  # time runs this much faster (frequencies, rises, travel)
    amplitude: float = 1.0
    phase: float = 0.0  # where in its cycle a periodic movement starts (fraction of a cycle)
    asymmetry: float = 0.0  # the body's left side moves (1 + a) times as much, the right (1 - a)
    offset: tuple[float, ...] = (0.0,) * len(STYLE_JOINTS)  # radians on STYLE_JOINTS while acting

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Style:
        return cls(float(rng.uniform(0.75, 1.3)), float(rng.uniform(0.7, 1.3)), float(rng.uniform(0, 1)),
                   float(rng.uniform(-0.15, 0.15)), tuple(float(v) for v in rng.normal(0, 0.07, len(STYLE_JOINTS))))


@dataclass(frozen=True)
class Instance:
    code: str
    start: float
    end: float
    style: Style = Style()


def movement(code: str, style: Style = Style()):
    """``move(t, pose, transl)`` of one instance, for ``motion.synthesise``; returns its velocity."""
    action = BY_CODE[code]
    gain = style.amplitude * (1.0 + style.asymmetry * SIDE)

    def move(t, pose, transl):
        s = style.speed * t
        for joint, axis, amount, wave in action.joints:
            pose[:, joint, axis] += gain[joint] * amount * wave(s, style.phase)
        for axis, metres, wave in action.lift:
            transl[:, axis] += style.amplitude * metres * wave(s, style.phase)
        settle = _smooth(s / 0.6)
        for (joint, axis), radians in zip(STYLE_JOINTS, style.offset):
            pose[:, joint, axis] += radians * settle
        return np.tile(style.speed * np.asarray(action.travel), (len(t), 1))

    return move


def synthesise(instances: list[Instance], frames: int, fps: float,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Pose (F, 72) and translation (F, 3) of a clip; the path (x and z) is centred on the origin."""
    pose, transl = _blend([(x.code, x.start, x.end) for x in instances], frames, fps, rng,
                          [movement(x.code, x.style) for x in instances])
    return pose, centred(transl)


# --- plans -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Script:
    """One sequence: its instances (times in seconds, 2 decimals) and its length."""

    seconds: float
    instances: tuple[Instance, ...]


# Classes that share a group never meet in one sequence: walking and running both go forward, and
# together they would carry the body too far from where it started.
GROUPS = {"c150": "c097"}


def _deal(rng: np.random.Generator, counts: list[int]) -> list[list[str]]:
    """Deal the classes evenly into hands of these sizes, no class (or group) twice in one hand."""
    codes = [a.code for a in ACTIONS]
    deck = [str(c) for _ in range(-(-sum(counts) // len(codes))) for c in rng.permutation(codes)]
    hands, cursor = [], 0
    for n in counts:
        hand: list[str] = []
        while len(hand) < n:
            held = {GROUPS.get(c, c) for c in hand}
            pick = next((k for k in range(cursor, len(deck)) if GROUPS.get(deck[k], deck[k]) not in held), None)
            if pick is None:  # the rest of the deck clashes with this hand: add a card
                deck.append(next(c for c in codes if GROUPS.get(c, c) not in held))
                pick = len(deck) - 1
            deck[cursor], deck[pick] = deck[pick], deck[cursor]
            hand.append(deck[cursor])
            cursor += 1
        hands.append(hand)
    return hands


@functools.lru_cache(maxsize=4)
def plan(count: int, seed: int = 0, sizes: tuple[int, int] = (4, 8)) -> tuple[Script, ...]:
    """``count`` sequences of 4-8 actions (each 1.6-2.8 s long); 40 % of them overlap the previous one
    by 10-30 % of its length, the others follow after a gap of up to 0.5 s."""
    rng = np.random.default_rng([seed, 31337])
    counts = [int(n) for n in rng.integers(sizes[0], sizes[1] + 1, count)]
    scripts = []
    for hand in _deal(rng, counts):
        t, instances = float(rng.uniform(0.2, 0.6)), []
        for code in hand:
            length = float(rng.uniform(1.6, 2.8))
            instances.append(Instance(code, round(t, 2), round(t + length, 2), Style.sample(rng)))
            overlap = rng.random() < 0.4
            t += length * (1.0 - float(rng.uniform(0.1, 0.3))) if overlap else length + float(rng.uniform(0.0, 0.5))
        scripts.append(Script(round(instances[-1].end + float(rng.uniform(0.3, 0.8)), 2), tuple(instances)))
    return tuple(scripts)
