"""The embedded sample raw datasets, written deterministically in the official raw layouts.

``write(dataset, out, videos, seed, seconds, jobs, profile)`` has two profiles, both with real mp4
videos or colour frames, OpenPose JSON per frame, VIBE-style joblib pickles or PROXD pickles, and
official-format annotations. A skeleton moves through each video's actions; the fit is the motion plus
small noise, the keypoints its projection plus pixel noise.

``profile="default"`` makes a small dataset (a few MB, seconds) to test the pipeline: 3-4 of 8
stereotyped classes per video (``motion.py``), among them a walk to a seat and a sit, or a walk alone (or
neither) where the video has no room for both, each video following one of the templates below, which plant
the problems the pipeline must handle. No walk or sit meets a planted problem or another action, so that the shards'
walks walk on the floor and their sits go down and stay down.

``profile="eval"`` makes a dataset that can tell motion models apart (``actions.py``): 32 classes with
clearly different movements under real Charades codes, each performance with its own speed,
amplitude, phase, asymmetry and offset pose on a body of its own shape; 4-8 actions per video, some
overlapping; ~85/15 train/test (PROX: the test recordings are in its test scene, N3OpenArea). The data
are clean but for keypoint noise and, in half of the 8-action videos, a short fit drift that the
filter cuts out. Its default size, ``EVAL_VIDEOS`` = 560 videos at 30 fps, holds each class 105-106
times: Charades ~239,000 frames, ~590 MB (1.3 GB on disk), written in ~75 s with ``jobs=2``;
``prepare run`` keeps 99.5 % of the frames. ``videos=`` makes a smaller one.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import pickle
import shutil
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import cv2
import joblib
import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry import camera
from ..core import executor, layout as layouts
from ..formats import charades, openpose, prox, video, wham
from ..formats.record import MODEL_JOINTS, MotionRecord
from ..geometry.joints import BODY_25_LIMBS
from . import actions as eval_actions
from . import bodymodel, importers, motion, skeleton

CHARADES_SIZE = (320, 240)
WEAK_SCALE = 0.6  # VIBE's sx: 96 pixels per metre on a 320-pixel-wide frame, a head is ~19 px
PELVIS_BELOW_CENTRE = 0.104  # ty: the pelvis 10 px below the image centre
PROX_SIZE = (384, 216)  # PROX's 1920 x 1080 at 1/5
# PROX Color intrinsics at 1/5 scale (fx, fy, cx, cy) with a little radial distortion.
PROX_INTRINSICS = (1060.53 / 5, 1060.39 / 5, 951.30 / 5, 536.77 / 5)
PROX_DIST = (0.03, -0.01, 0.0005, -0.0003, 0.0)
PROX_SCENES = ("N3Office", "MPH11", "N3OpenArea", "BasementSittingBooth")
TURN_TO_CAMERA = Rotation.from_rotvec([np.pi, 0, 0])  # SMPL is y up; cameras are y down, facing the body


PAST_THE_END_S = 1.5  # a template's bad action past the end starts this long before the video ends


@dataclass
class Template:
    """How one sample video is made and what is wrong with it (frame ranges are [start, end))."""

    fps: float
    seconds: float
    split: str = "train"
    second_person: bool = False
    drift: list[tuple[int, int, bool]] = field(default_factory=list)  # (start, end, ramp in)
    low_confidence: list[tuple[int, int]] = field(default_factory=list)
    missing_keypoints: tuple[int, ...] = ()
    empty_keypoints: tuple[int, ...] = ()
    corrupt_keypoints: tuple[int, ...] = ()
    short_keypoints: tuple[int, ...] = ()  # 74 values instead of 75
    missing_fits: tuple[int, int] | None = None
    nan_fits: tuple[int, int] | None = None
    no_fit_file: bool = False
    truncated_video: bool = False
    bad_actions: bool = False  # one past the end (from PAST_THE_END_S before it), one with start > end
    openpose_version: float = 1.3
    mocap_model: str = "smplh"  # AMASS: the file's model (smplh: SMPL+H G, smplx: SMPL-X G)

    def planted(self) -> list[tuple[float, float]]:
        """[start, end) seconds of each planted problem in the video: the frames it drops (drift, low confidence,
        keypoints, fits) and the end that the bad action past the end labels."""
        single = (*self.missing_keypoints, *self.empty_keypoints, *self.corrupt_keypoints, *self.short_keypoints)
        ranges = [(start, end) for start, end, _ in self.drift] + list(self.low_confidence)
        ranges += [(f, f + 1) for f in single] + [r for r in (self.missing_fits, self.nan_fits) if r]
        past_the_end = [(self.seconds - PAST_THE_END_S, self.seconds)] if self.bad_actions else []
        return sorted([(start / self.fps, end / self.fps) for start, end in ranges] + past_the_end)


TEMPLATES = (
    Template(30.0, 10.0, second_person=True),
    Template(25.0, 10.0, drift=[(120, 165, True)], low_confidence=[(200, 236)]),
    # Good runs: 0-39 (40), 50-79 (30, kept), 90-118 (29, dropped as short), 129-158 (30), 171- (kept).
    Template(30000 / 1001, 10.0, missing_keypoints=(40, 41, 42, 43, 44), empty_keypoints=(45, 46, 47),
             corrupt_keypoints=(48,), short_keypoints=(49,), low_confidence=[(80, 90), (159, 171)],
             drift=[(119, 129, False)]),
    Template(24.0, 10.0, missing_fits=(50, 60), nan_fits=(150, 155), bad_actions=True, openpose_version=1.2),
    Template(30.0, 8.0, split="test"),
    Template(30.0, 6.0, truncated_video=True),
    Template(30.0, 6.0, split="test", no_fit_file=True),
)
PROX_TEMPLATES = (
    Template(prox.NOMINAL_FPS, 8.0, drift=[(100, 140, True)], missing_fits=(60, 65), nan_fits=(70, 71),
             missing_keypoints=(180, 181, 182)),
    Template(prox.NOMINAL_FPS, 8.0, low_confidence=[(30, 50)]),
    Template(prox.NOMINAL_FPS, 8.0, split="test"),
)


# AMASS + BABEL: a plain SMPL+H G sequence; a test one (BABEL's val) at 120 fps whose fit fails for 10 frames;
# an SMPL-X G one; one BABEL names whose file is not there (skipped); one whose file is truncated (rejected).
AMASS_TEMPLATES = (
    Template(60.0, 8.0),
    Template(120.0, 6.0, split="test", nan_fits=(200, 210)),
    Template(30.0, 8.0, mocap_model="smplx"),
    Template(60.0, 6.0, no_fit_file=True),
    Template(60.0, 6.0, truncated_video=True),
)
SMPL_UP_TO_Z_UP = Rotation.from_rotvec([np.pi / 2, 0, 0])  # the skeleton's y-up frame into AMASS's z-up world


# The default sample's walks and sits: each lasts 3-3.6 s (a sit mostly seated), as long as each of the three
# actions that `make train` generates in 300 frames; a walk to a seat stops there a second before the sit.
SOLO_SECONDS = (3.0, 3.6)
AT_THE_SEAT_S = 1.0
PLAN_TRIES = 10_000  # plans drawn for a default video before its walk and sit are given up as not fitting
PROFILES = ("default", "eval")
EVAL_VIDEOS = 560  # the eval profile's default size: >= 100 instances of each of its 32 classes
EVAL_FPS = 30.0
EVAL_TEST = 0.15  # the share of test videos (PROX: recordings in its test scene)
EVAL_DRIFT = 0.5  # the share of 8-action videos whose fit drifts for 15-25 frames in the 4th action
# (the filter splits them into two sequences of 4 and 5 actions)


def write(dataset: str, out: str | os.PathLike, videos: int | None = None, seed: int = 0,
          seconds: float | None = None, jobs: int = 1, profile: str = "default") -> Path:
    """Write the sample raw dataset ``dataset`` (one of ``layout.DATASETS``) into ``out``.

    phalp, pare and wham are the Charades sample with each video's fits in that format (wham with a
    synthetic SMPL model); amass writes AMASS files, BABEL labels and a synthetic SMPL model (default
    profile only).

    ``profile="default"``: ``videos`` cycles through the templates and ``seconds`` makes every video
    that long. ``profile="eval"``: ``videos`` sequences (default ``EVAL_VIDEOS``) planned by
    ``actions.plan``, whose lengths follow their actions (``seconds`` does not apply). ``jobs``
    processes write the videos or recordings in parallel (the output does not depend on it).
    """
    if profile not in PROFILES:
        raise ValueError(f"unknown sample profile {profile!r} (one of {', '.join(PROFILES)})")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    layout = layouts.load(dataset)
    if profile == "eval":
        if seconds:
            raise ValueError("seconds does not apply to the eval profile: its videos last as long as their actions")
        source: _Default | _Eval = _Eval(videos or EVAL_VIDEOS, seed)
    else:
        templates = {"prox": PROX_TEMPLATES, "amass": AMASS_TEMPLATES}.get(layout.kind, TEMPLATES)
        if seconds:
            templates = tuple(dataclasses.replace(t, seconds=seconds) for t in templates)
        source = _Default(templates, videos or len(templates))
    if layout.kind == "prox":
        _write_prox(layout, out, source, seed, jobs)
    elif layout.kind == "amass":
        if profile == "eval":
            raise ValueError("the amass sample has the default profile only")
        _write_amass(layout, out, source, seed)
    else:
        # WHAM's fits need it for their joints; every other layout's exports do (`prepare export --format humanml3d`)
        bodymodel.write_smpl(out / (layout.body_models or "body_models"))
        _write_charades(layout, out, source, seed, dataset == "charades-ego", jobs)
    return out


# --- what each video holds: the default templates or the eval profile's plan ------------------

@dataclass(frozen=True)
class _Default:
    """The default sample: the templates in turn, 3-4 of ``motion.CLASSES`` in each video (``_clip_actions``)."""

    templates: tuple[Template, ...]
    count: int
    classes = motion.CLASSES

    def template(self, i: int) -> Template:
        return self.templates[i % len(self.templates)]

    def recording(self, scene: str, i: int) -> str:
        return f"{scene}_{150 + i:05d}_{1 + i // len(self.templates):02d}"

    def motion(self, i: int, rng: np.random.Generator, frames: int, fps: float):
        """(actions, pose, translation, betas, scale) of video ``i``."""
        actions = _clip_actions(rng, frames / fps, self.template(i).planted())
        pose, shift = motion.clip(actions, frames, fps, rng)
        return (actions, pose, shift) + _subject(rng)


@dataclass(frozen=True)
class _Eval:
    """The eval profile: ``actions.plan``'s sequences, clean but for a little noise and a few drifts."""

    count: int
    seed: int

    @property
    def classes(self) -> dict[str, str]:
        return eval_actions.classes()

    @functools.cached_property
    def _templates(self) -> tuple[Template, ...]:
        rng = np.random.default_rng([self.seed, 4242])
        test = set(rng.permutation(self.count)[:max(1, round(EVAL_TEST * self.count))].tolist())
        templates = []
        for i, script in enumerate(eval_actions.plan(self.count, self.seed)):
            drift, fourth = [], script.instances[3]
            if len(script.instances) == 8 and rng.random() < EVAL_DRIFT:
                start = round((fourth.start + fourth.end) / 2 * EVAL_FPS)
                drift = [(start, start + int(rng.integers(15, 26)), False)]
            templates.append(Template(EVAL_FPS, script.seconds, "test" if i in test else "train", drift=drift))
        return tuple(templates)

    def template(self, i: int) -> Template:
        return self._templates[i]

    def recording(self, scene: str, i: int) -> str:
        return f"{scene}_{300 + i // 4:05d}_{1 + i % 4:02d}"

    def motion(self, i: int, rng: np.random.Generator, frames: int, fps: float):
        instances = eval_actions.plan(self.count, self.seed)[i].instances
        pose, shift = eval_actions.synthesise(list(instances), frames, fps, rng)
        actions = [(x.code, x.start, x.end) for x in instances]
        return (actions, pose, shift) + _subject(rng, spread=1.0)

    def __getstate__(self):  # the worker processes rebuild the plan (cached per process)
        return {"count": self.count, "seed": self.seed}


# --- shared pieces ---------------------------------------------------------------------------

def _clip_actions(rng: np.random.Generator, seconds: float,
                  planted: list[tuple[float, float]] = ()) -> list[tuple[str, float, float]]:
    """Three or four different actions in sequence, with small overlaps and gaps (2-decimal times): among
    them a walk and, AT_THE_SEAT_S after it, a sit (``motion.SOLO``: a walk to a seat), or else a walk alone,
    or neither, as far as the planted problems (``planted``: [start, end) seconds) leave room.

    A walk or a sit lasts SOLO_SECONDS, whole, and has its span to itself: it overlaps no other action and
    meets no planted problem, so that the filter keeps or drops it whole. The body stays seated after a sit
    (``motion.performed``): only actions of the upper body (``motion.SEATED``) follow it. A plan that would
    break this is drawn again.
    """
    room = _longest_clean(seconds, planted)
    for solo in (motion.SOLO, motion.SOLO[:1], ()):
        least = len(solo) * SOLO_SECONDS[0] + max(0, len(solo) - 1) * AT_THE_SEAT_S
        if least > room or least + 4 - len(solo) > seconds:  # no room for them, or for the start and 3 actions
            continue
        for _ in range(PLAN_TRIES):
            actions = _draw_actions(rng, seconds, solo)
            if _fits(actions, planted):
                return actions
    raise ValueError(f"no plan of three or four actions of a second or more fits {seconds:g} s")


def _longest_clean(seconds: float, planted: list[tuple[float, float]]) -> float:
    """The longest stretch of [0, ``seconds``) that no planted problem meets."""
    longest, clear = 0.0, 0.0  # clear: where the stretch under way began
    for start, end in sorted(planted):
        longest, clear = max(longest, start - clear), max(clear, end)
    return max(longest, seconds - clear)


def _draw_actions(rng: np.random.Generator, seconds: float, solo: tuple[str, ...]) -> list[tuple[str, float, float]]:
    """One draw of ``_clip_actions``: the ``solo`` actions in a row, among others."""
    others = [str(c) for c in rng.choice([c for c in motion.CLASSES if c not in motion.SOLO],
                                          size=int(rng.integers(3, 5)) - len(solo), replace=False)]
    at = int(rng.integers(len(others) + 1))
    codes = others[:at] + list(solo) + others[at:]
    lengths = {code: float(rng.uniform(*SOLO_SECONDS)) for code in solo}
    actions, t = [], float(rng.uniform(0.0, 0.8))
    share = (seconds - t - sum(lengths.values())) / len(others)
    for code, after in zip(codes, codes[1:] + [""]):
        length = lengths.get(code) or share * float(rng.uniform(0.8, 1.1))
        actions.append((code, round(t, 2), round(min(t + length, seconds), 2)))
        gap = float(rng.uniform(-0.3, 0.2))
        if (code, after) == motion.SOLO:
            gap = AT_THE_SEAT_S
        elif {code, after} & set(motion.SOLO):
            gap = abs(gap)
        t += length + gap
    return actions


def _fits(actions: list[tuple[str, float, float]], planted: list[tuple[float, float]]) -> bool:
    """Whether every action lasts a second or more (a walk or a sit its whole length), only upper-body actions
    follow a sit and no walk or sit meets a planted problem."""
    codes = [code for code, _, _ in actions]
    if any(end - start < (SOLO_SECONDS[0] if code in motion.SOLO else 1.0) for code, start, end in actions):
        return False
    if motion.SIT in codes and not set(codes[codes.index(motion.SIT) + 1:]) <= set(motion.SEATED):
        return False
    return not any(start < b and a < end for code, start, end in actions if code in motion.SOLO
                   for a, b in planted)


def _each(work, count: int, jobs: int):
    """``work(i)`` for each video, in order, in ``jobs`` processes; a failure stops the sample."""
    for result in executor.run(work, range(count), jobs, "sample"):
        if isinstance(result, executor.Failure):
            raise RuntimeError(f"writing a sample video failed: {result.message}")
        yield result


def _keypoints(true_2d: np.ndarray, rng: np.random.Generator, template: Template, frames: int) -> np.ndarray:
    """Observed keypoints: the true projection plus pixel noise, with confidences."""
    kp = np.empty((frames, 25, 3))
    kp[..., :2] = true_2d + rng.normal(0, 1.0, true_2d.shape)
    kp[..., 2] = rng.uniform(0.55, 0.95, (frames, 25))
    kp[:, [1, 9, 12], :2] += 3.0  # OpenPose's neck and hips are not SMPL's
    for start, end in template.low_confidence:
        kp[start:end, :15, 2] = 0.05
    return kp


def _drift(frames: int, template: Template, size: float) -> np.ndarray:
    """(F,) offset the fit drifts by: ``size`` inside each drift range (ramped in when asked)."""
    offset = np.zeros(frames)
    for start, end, ramp in template.drift:
        span = np.arange(end - start)
        offset[start:end] = size * (np.minimum(1.0, (span + 1) / 8) if ramp else 1.0)
    return offset


def _stick_figure(image: np.ndarray, points: np.ndarray, colour) -> None:
    for a, b in BODY_25_LIMBS:
        pa, pb = points[a], points[b]
        cv2.line(image, (int(pa[0]), int(pa[1])), (int(pb[0]), int(pb[1])), colour, 2, cv2.LINE_AA)
    cv2.circle(image, (int(points[0, 0]), int(points[0, 1])), 6, colour, -1, cv2.LINE_AA)


def _background(size, rng) -> np.ndarray:
    width, height = size
    base = rng.integers(60, 140, 3)
    ramp = np.linspace(0.8, 1.2, height)[:, None, None]
    return np.ascontiguousarray(np.broadcast_to(np.clip(base * ramp, 0, 255), (height, width, 3)), np.uint8)


def _write_keypoint_files(folder: Path, stem: str, kp: np.ndarray, template: Template,
                          others: np.ndarray | None = None) -> None:
    """One OpenPose JSON per frame; the planted problems replace or remove some files."""
    folder.mkdir(parents=True, exist_ok=True)
    for f in range(len(kp)):
        if f in template.missing_keypoints:
            continue
        path = folder / f"{stem}_{f:012d}{openpose.SUFFIX}"
        people = kp[f:f + 1]
        if others is not None:
            people = np.concatenate([others[f:f + 1], people])  # the bystander is listed first
        text = openpose.format_file(people, template.openpose_version)
        if f in template.empty_keypoints:
            text = openpose.format_file(kp[:0], template.openpose_version)
        elif f in template.corrupt_keypoints:
            text = text[: len(text) // 2]
        elif f in template.short_keypoints:
            head, _, rest = text.partition('"pose_keypoints_2d":[')
            values, _, tail = rest.partition("]")
            text = head + '"pose_keypoints_2d":[' + ",".join(values.split(",")[:74]) + "]" + tail
        path.write_text(text)


def _subject(rng: np.random.Generator, spread: float = 0.6) -> tuple[np.ndarray, float]:
    betas = rng.normal(0, spread, 10)
    return betas, 1.0 + 0.05 * betas[0]


# --- Charades and Charades-Ego ----------------------------------------------------------------

SCENES = ("Kitchen", "Bedroom", "Living room", "Home Office / Study (A room in a house used for work)",
          "Hallway", "Stairs", "Bathroom")


def _write_charades(layout: layouts.Layout, out: Path, source, seed: int, ego: bool, jobs: int = 1) -> None:
    rows: dict[str, list[charades.Video]] = {"train": [], "test": []}
    work = functools.partial(_write_charades_video, layout, out, source, seed, ego)
    for result in _each(work, source.count, jobs):
        rows[result[0]].append(result[1])
    for split, path in layout.annotations.items():
        charades.write_annotations(out / path, rows[split], ego=ego)
    with resources.files("prepare.data").joinpath("Charades_v1_classes.txt").open("rb") as src, \
            open(out / layout.classes, "wb") as dst:
        shutil.copyfileobj(src, dst)


def _write_charades_video(layout: layouts.Layout, out: Path, source, seed: int, ego: bool,
                          i: int) -> tuple[str, charades.Video]:
    """Write one video's mp4, keypoints and fit; return its annotation row."""
    width, height = CHARADES_SIZE
    template = source.template(i)
    rng = np.random.default_rng([seed, i])
    video_id = f"S{i:04X}" + ("EGO" if ego and i % 2 else "")
    frames = int(round(template.seconds * template.fps))
    seconds = frames / template.fps
    actions, pose, shift, betas, scale = source.motion(i, rng, frames, template.fps)
    pose[:, :3] = (TURN_TO_CAMERA * Rotation.from_rotvec(pose[:, :3])).as_rotvec()
    joints = skeleton.body_25(pose, None, scale)
    cam = _following(TURN_TO_CAMERA.apply(shift), width, height)
    true_2d = camera.weak_perspective(joints, cam, width, height)
    kp = _keypoints(true_2d, rng, template, frames)

    others = None
    if template.second_person:
        bystander = skeleton.body_25(np.tile(pose[:1], (frames, 1)), None, 0.95)
        other_cam = cam.copy()
        other_cam[:, 2] += 0.95
        others = _keypoints(camera.weak_perspective(bystander, other_cam, width, height), rng, template, frames)
    _write_keypoint_files(out / layout.keypoints.format(id=video_id), video_id, kp, template, others)

    # The fit: the motion plus a little noise, drifting where planted.
    fit_cam = cam.copy()
    fit_cam[:, 2] += _drift(frames, template, 0.6)
    tracks = {1: _vibe_track(np.arange(frames), pose, betas, joints, fit_cam, true_2d, rng, template)}
    if template.second_person:
        part = np.arange(frames // 3)
        tracks[0] = _vibe_track(part, pose[part], betas, bystander[part], other_cam[part],
                                true_2d[part], rng, Template(template.fps, 0))
    if not template.no_fit_file:
        fit_path = out / layout.fits.format(id=video_id)
        fit_path.parent.mkdir(parents=True, exist_ok=True)
        _write_fits(layout.fits_format, fit_path, tracks, video_id, template.fps)

    video_path = out / layout.videos.format(id=video_id)
    video_path.parent.mkdir(parents=True, exist_ok=True)
    background = _background(CHARADES_SIZE, rng)

    def images():
        for f in range(frames):
            image = background.copy()
            if others is not None:
                _stick_figure(image, others[f, :, :2], (170, 170, 170))
            _stick_figure(image, true_2d[f], (40, 200, 240))
            yield image

    video.write(video_path, images(), template.fps, CHARADES_SIZE)
    if template.truncated_video:
        data = video_path.read_bytes()
        video_path.write_bytes(data[: len(data) * 2 // 5])

    written = [charades.Action(code, start, end) for code, start, end in actions]
    if template.bad_actions:  # of actions that leave the body where it is: a walk's or a sit's span stays its own
        standing = [code for code, _, _ in actions if code not in motion.SOLO]
        written += [charades.Action(standing[-1], round(seconds - PAST_THE_END_S, 2), round(seconds + 2.0, 2)),
                    charades.Action(standing[0], 8.0, 5.0)]
    return template.split, charades.Video(
        id=video_id, length=round(seconds, 2), actions=written, subject=f"P{i % 7:03d}",
        scene=SCENES[i % len(SCENES)], quality=None if i % 5 == 2 else int(rng.integers(4, 8)),
        relevance=None if i % 6 == 3 else int(rng.integers(4, 8)), verified=i % 3 != 1,
        script=f"{source.classes[actions[0][0]]}, then a pause, and more.",
        objects=["doorway", "picture"][: 1 + i % 2],
        descriptions=[f"A person moves through {len(actions)} actions."],
        egocentric=video_id.endswith("EGO") if ego else None,
        charades_video=video_id.removesuffix("EGO") if ego else None)


def _following(shift_cam: np.ndarray, width: int, height: int) -> np.ndarray:
    """Weak cameras (F, 4) that see a body moved by ``shift_cam`` (F, 3, camera frame) from in front of a pinhole
    camera (the focal length the image diagonal) at WEAK_SCALE: the scale follows the depth, the offsets x and y;
    the travel is centred in x and z, so that the body stays in the picture."""
    at = shift_cam.copy()
    for axis in (0, 2):  # y is left as it is: a body that sits goes down
        at[:, axis] -= (at[:, axis].min() + at[:, axis].max()) / 2
    focal = camera.diagonal_focal(width, height)
    depth = 2 * focal / (WEAK_SCALE * width) + at[:, 2]
    sx = 2 * focal / (depth * width)
    return np.stack([sx, sx * width / height, at[:, 0], PELVIS_BELOW_CENTRE + at[:, 1]], axis=1)


def _write_fits(fits_format: str, path: Path, tracks: dict, video_id: str, fps: float) -> None:
    """The sample's VIBE tracks in ``fits_format``, as that project's code writes its file."""
    if fits_format == "vibe":
        joblib.dump(tracks, path)
        return
    width, height = CHARADES_SIZE
    records = [MotionRecord("smpl", t["pose"], t["betas"], t["frame_ids"], fps, "camera", joints=t["joints3d"][:, :25],
                            cam=t["orig_cam"], track_id=track_id) for track_id, t in sorted(tracks.items())]
    if fits_format == "phalp":
        for record in records:
            record.trans = importers.phalp_cameras(record, width, height)[1]
        importers.write_phalp(path, records, width, height, video=video_id)
    elif fits_format == "pare":
        importers.write_pare(path, records, width, height)
    else:
        importers.write_wham(path, [_wham_record(r, width) for r in records])


def _wham_record(weak: MotionRecord, width: int) -> MotionRecord:
    """The camera-frame SMPL motion WHAM would give for a weak-perspective fit: the translation that its
    pinhole camera (focal length the image diagonal) projects like the weak camera at the body's origin;
    NaN where the fit is."""
    trans = camera.weak_perspective_translation(weak.cam, width, wham.intrinsics(*CHARADES_SIZE)[0, 0])
    trans[~np.isfinite(weak.joints).all(axis=(1, 2))] = np.nan
    world_root = (TURN_TO_CAMERA.inv() * Rotation.from_rotvec(weak.pose[:, :3].astype(np.float64))).as_rotvec()
    return MotionRecord("smpl", weak.pose, weak.betas, weak.frame_ids, weak.fps, "camera",
                        trans=trans.astype(np.float32), track_id=weak.track_id,
                        extra={"pose_world": np.concatenate([world_root, weak.pose[:, 3:]], axis=1).astype(np.float32),
                               "trans_world": (trans * [1, -1, -1]).astype(np.float32)})


def _vibe_track(frame_ids, pose, betas, joints, cam, true_2d, rng, template: Template) -> dict:
    """One track in VIBE's output format (verts left out: nothing downstream reads them)."""
    n = len(frame_ids)
    fit_joints = joints + rng.normal(0, 0.004, joints.shape)
    # SPIN's 49 joints: BODY_25, then 24 more that nothing here reads (copies of nearby joints).
    extra = fit_joints[:, [11, 10, 9, 12, 13, 14, 4, 3, 2, 5, 6, 7, 1, 0, 8, 1, 1, 0, 0, 0, 16, 15, 18, 17]]
    track = {
        "pred_cam": np.tile(np.float32([0.9, 0.0, 0.0]), (n, 1)),
        "orig_cam": cam.astype(np.float32),
        "pose": (pose + rng.normal(0, 0.01, pose.shape)).astype(np.float32),
        "betas": (betas + rng.normal(0, 0.02, (n, 10))).astype(np.float32),
        "joints3d": np.concatenate([fit_joints, extra], axis=1).astype(np.float32),
        "joints2d": None,
        "bboxes": np.column_stack([true_2d[..., 0].mean(1), true_2d[..., 1].mean(1),
                                   np.ptp(true_2d[..., 1], 1) * 1.2, np.ptp(true_2d[..., 1], 1) * 1.2]).astype(np.float32),
        "frame_ids": np.asarray(frame_ids, np.int64),
    }
    keep = np.ones(n, bool)
    if template.missing_fits:
        keep[slice(*template.missing_fits)] = False
    if template.nan_fits:
        track["joints3d"][slice(*template.nan_fits)] = np.nan
    return {k: (v if v is None else v[keep]) for k, v in track.items()}


# --- PROX -------------------------------------------------------------------------------------

def _prox_calibration() -> prox.Calibration:
    fx, fy, cx, cy = PROX_INTRINSICS
    return prox.Calibration(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), np.array(PROX_DIST))


def _write_prox(layout: layouts.Layout, out: Path, source, seed: int, jobs: int = 1) -> None:
    calibration = _prox_calibration()
    (out / layout.calibration).parent.mkdir(parents=True, exist_ok=True)
    prox.write_calibration(out / layout.calibration, calibration)
    bodymodel.write(out / layout.body_models)
    label_rows = []
    work = functools.partial(_write_prox_recording, layout, out, source, seed)
    for result in _each(work, source.count, jobs):
        scene, cam2world, rows = result
        cam2world_path = out / layout.cam2world.format(scene=scene)
        cam2world_path.parent.mkdir(parents=True, exist_ok=True)
        cam2world_path.write_text(cam2world)  # in order: the last recording of a scene sets it
        label_rows += rows

    with open(out / layout.actions, "w", encoding="utf-8") as f:
        f.write("recording,label,start,end\n")
        f.writelines(f"{r},{code},{start:.2f},{end:.2f}\n" for r, code, start, end in label_rows)
    with open(out / layout.classes, "w", encoding="utf-8") as f:
        f.writelines(f"{code} {name}\n" for code, name in source.classes.items())


def _write_prox_recording(layout: layouts.Layout, out: Path, source, seed: int, i: int):
    """Write one recording's frames, keypoints and fits; return (scene, cam2world JSON, label rows)."""
    width = PROX_SIZE[0]
    calibration = _prox_calibration()
    template = source.template(i)
    rng = np.random.default_rng([seed, 1000 + i])
    scene = PROX_SCENES[2] if template.split == "test" else PROX_SCENES[i % 2 if i % 4 != 3 else 3]
    recording = source.recording(scene, i)
    frames = int(round(template.seconds * template.fps))
    times = 0.029 + np.arange(frames) / template.fps + rng.uniform(-0.003, 0.003, frames)
    stems = [prox.format_frame_name(f + 1, t) for f, t in enumerate(times)]
    actions, pose, shift, betas, scale = source.motion(i, rng, frames, template.fps)
    label_rows = [(recording, code, start, end) for code, start, end in actions]
    pose[:, :3] = (TURN_TO_CAMERA * Rotation.from_rotvec(pose[:, :3])).as_rotvec()
    transl = np.array([0.0, 0.15, 3.0]) + TURN_TO_CAMERA.apply(shift)
    transl[:, 0] += 0.3 * np.sin(np.arange(frames) / frames * 2 * np.pi)
    joints = skeleton.body_25(pose, transl, scale)
    flipped = camera.pinhole(joints, calibration.camera_matrix, calibration.dist)
    true_2d = camera.mirror(flipped, width)  # OpenPose sees the raw, mirrored frames
    kp = _keypoints(true_2d, rng, template, frames)
    cam2world = np.eye(4)
    cam2world[:3, 3] = (0.5 * i, 0.0, 1.2)

    keypoint_dir = out / layout.keypoints.format(id=recording)
    keypoint_dir.mkdir(parents=True, exist_ok=True)
    for f, stem in enumerate(stems):
        if f not in template.missing_keypoints:
            (keypoint_dir / f"{stem}{openpose.SUFFIX}").write_text(openpose.format_file(kp[f:f + 1]))

    fit_transl = transl.copy()
    fit_transl[:, 0] += _drift(frames, template, 0.4)
    fit_dir = out / layout.fits.format(id=recording)
    for f, stem in enumerate(stems):
        if template.missing_fits and template.missing_fits[0] <= f < template.missing_fits[1]:
            continue
        fit = {
            "camera_rotation": np.eye(3, dtype=np.float32)[None],
            "camera_translation": np.zeros((1, 3), np.float32),
            "betas": betas[None].astype(np.float32),
            "global_orient": pose[f:f + 1, :3].astype(np.float32),
            "body_pose": (pose[f:f + 1, 3:66] + rng.normal(0, 0.005, (1, 63))).astype(np.float32),
            "transl": fit_transl[f:f + 1].astype(np.float32),
            "left_hand_pose": np.zeros((1, 12), np.float32), "right_hand_pose": np.zeros((1, 12), np.float32),
            "jaw_pose": np.zeros((1, 3), np.float32), "leye_pose": np.zeros((1, 3), np.float32),
            "reye_pose": np.zeros((1, 3), np.float32), "expression": np.zeros((1, 10), np.float32),
            "pose_embedding": np.zeros((1, 32), np.float32),
        }
        if template.nan_fits and template.nan_fits[0] <= f < template.nan_fits[1]:
            fit["transl"][:] = np.nan
        (fit_dir / stem).mkdir(parents=True, exist_ok=True)
        with open(fit_dir / stem / "000.pkl", "wb") as fh:
            pickle.dump(fit, fh, protocol=2)

    color_dir = out / layout.color.format(id=recording)
    color_dir.mkdir(parents=True, exist_ok=True)
    background = _background(PROX_SIZE, rng)
    for f, stem in enumerate(stems):
        image = background.copy()
        _stick_figure(image, true_2d[f], (40, 200, 240))
        cv2.imwrite(str(color_dir / f"{stem}.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, 80])
    return scene, _json_matrix(cam2world), label_rows


def _json_matrix(matrix: np.ndarray) -> str:
    return "[\n" + ",\n".join("  [" + ", ".join(f"{v:.6f}" for v in row) + "]" for row in matrix) + "\n]\n"


# --- AMASS + BABEL ----------------------------------------------------------------------------

def _write_amass(layout: layouts.Layout, out: Path, source, seed: int) -> None:
    """AMASS files (SMPL+H G or SMPL-X G, z up) of the sample's motion, BABEL labels over them in seconds
    (each action its own category; a "transition" BABEL's class list lacks), the class list and a synthetic
    SMPL model."""
    categories = [name.lower() for name in source.classes.values()]
    (out / layout.classes).write_text(json.dumps({c: i for i, c in enumerate(categories)}, indent=2), encoding="utf-8")
    bodymodel.write_smpl(out / layout.body_models)
    splits: dict[str, list] = {"train": [], "test": []}
    for i in range(source.count):
        template = source.template(i)
        rng = np.random.default_rng([seed, 2000 + i])
        frames = int(round(template.seconds * template.fps))
        actions, pose, shift, betas, scale = source.motion(i, rng, frames, template.fps)
        model = template.mocap_model
        poses = np.zeros((frames, 3 * MODEL_JOINTS[model]))
        poses[:, :66] = pose[:, :66]
        poses[:, :3] = (SMPL_UP_TO_Z_UP * Rotation.from_rotvec(pose[:, :3])).as_rotvec()
        trans = SMPL_UP_TO_Z_UP.apply(shift) + [0.0, 0.0, 0.95 * scale]
        if template.nan_fits:
            trans[slice(*template.nan_fits)] = np.nan
        record = MotionRecord(model, poses.astype(np.float32), np.tile(np.r_[betas, np.zeros(6)], (frames, 1)),
                              np.arange(frames), template.fps, "world-z-up", trans=trans.astype(np.float32),
                              gender=("male", "female")[i % 2])
        feat_p = f"CMU/CMU/{i + 1:02d}/{i + 1:02d}_01_{'stageii' if model == 'smplx' else 'poses'}.npz"
        if not template.no_fit_file:
            path = importers.write_amass(out / layout.motion / Path(feat_p).relative_to("CMU"), record)
            if template.truncated_video:
                path.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 5])
        labels = [(categories[list(source.classes).index(code)], categories[list(source.classes).index(code)], start,
                   end) for code, start, end in actions]
        if i == 0:
            labels.append(("transition", "transition", round(actions[0][2] - 0.2, 2), round(actions[1][1] + 0.2, 2)))
        splits[template.split].append(importers.babel_sequence(1000 + i, feat_p, round(frames / template.fps, 2),
                                                               labels))
    for split, path in layout.annotations.items():
        importers.write_babel(out / path, splits[split])
