"""index: one row per video with the inputs found, its rate, length and actions.

A rejected video's frames are accounted for all the same, counted from the best evidence there is
(``frames_from``): its container, else its keypoint files (highest frame number + 1), else its annotated
length at the dataset's median frame rate; a container whose duration disagrees with the annotated
length by more than ``max_length_mismatch_s`` rejects the video. Messages name files relative to RAW.

AMASS + BABEL (kind "amass"): one row per BABEL sequence whose AMASS file is under RAW (the sequences of
AMASS parts not downloaded are counted, not listed); its frames and rate from the npz, its actions BABEL's
seconds, one per action category (coded as ``amass.read_categories``).
"""

from __future__ import annotations

import contextlib
import functools
import os
from pathlib import Path

from ..core import executor, manifest
from ..rules import segments
from ..core.errors import PrepareError
from ..formats import amass, charades, openpose, prox, video
from ..core.layout import PLAIN, Layout, load as load_layout, relative, safe_id
from . import Context, Plan, Step, plural, read_csv, write_csv

VERSION = 2
COLUMNS = ["id", "split", "status", "message", "video", "keypoints", "fits", "has_video", "has_keypoints",
           "has_fits", "fps", "frames", "frames_from", "width", "height", "length", "actions", "fingerprint"]
# length: the annotated duration in seconds ("" where the dataset has none); actions: segments.format_times,
# in seconds as annotated; frames_from: container, keypoints, annotation or none.


def _rel(path: Path, raw: Path) -> str:
    return os.path.relpath(path, raw)


def _row(layout: Layout, video_id: str, split: str, actions, problem: str | None = None,
         length: float | None = None) -> dict:
    """One video's row: where its inputs are. An id that is not a plain name gets no paths at all."""
    if not safe_id(video_id):
        return {"id": video_id, "split": split, "video": "", "keypoints": "", "fits": "", "actions": "",
                "length": "" if length is None else repr(length),
                "problem": f"video id {video_id!r} is not a plain name ({PLAIN}); no file is read or written for it"}
    where = {k: layout.relative(template, id=video_id) for k, template in
             (("video", layout.color if layout.kind == "prox" else layout.videos), ("keypoints", layout.keypoints),
              ("fits", layout.fits))}
    return {"id": video_id, "split": split, **where, "problem": problem, "length": "" if length is None else repr(length),
            "actions": segments.format_times((a.label, a.start, a.end) for a in actions)}


@contextlib.contextmanager
def _named_in(raw: Path):
    """A problem of a file under RAW (an annotation or class file) named relative to RAW, as every other
    message names a raw file."""
    try:
        yield
    except PrepareError as exc:
        if exc.path is None or not Path(exc.path).is_relative_to(raw):
            raise
        raise PrepareError(_rel(Path(exc.path), raw), exc.problem) from None


def _once(rows: list[dict]) -> list[dict]:
    """A video listed twice (in one split, or in train and test) is one row, rejected: never counted twice."""
    first: dict[str, dict] = {}
    for row in rows:
        if row["id"] in first:
            kept = first[row["id"]]
            splits = " and ".join(dict.fromkeys([kept["split"], row["split"]]))
            kept["problem"] = f"listed more than once ({splits}); which annotation holds is unknown"
        else:
            first[row["id"]] = row
    return list(first.values())


def _charades_videos(layout: Layout, raw: Path) -> list[dict]:
    rows = []
    for split, name in layout.annotations.items():
        path = raw / name
        if not path.exists():
            continue  # a dataset may ship one split only
        rows += [_row(layout, v.id, split, v.actions, v.problem and f"{path}: {v.problem}", v.length)
                 for v in charades.read_annotations(path)]
    if not rows:
        raise PrepareError(raw, f"no annotation file found ({', '.join(layout.annotations.values())})")
    return _once(rows)


def _amass_videos(layout: Layout, raw: Path) -> tuple[list[dict], int]:
    """The BABEL sequences whose AMASS file is there, and how many name a file that is not."""
    codes = {name: code for code, name in amass.read_categories(raw / layout.classes).items()}
    rows, absent, found = [], 0, False
    for split, name in layout.annotations.items():
        if not (raw / name).exists():
            continue  # a dataset may ship one split only
        found = True
        for seq in amass.read_babel(raw / name):
            try:
                motion = amass.amass_path(raw / layout.motion, seq.feat_p)
            except PrepareError:
                absent += 1
                continue
            actions = [(codes.get(c, c.replace(" ", "_")), a.start, a.end) for a in seq.actions for c in a.categories]
            where = _rel(motion, raw) if safe_id(seq.sid) else ""
            rows.append({"id": seq.sid, "split": split, "video": where, "keypoints": "", "fits": where,
                         "length": repr(seq.duration), "actions": segments.format_times(actions),
                         "problem": None if where else f"BABEL sequence id {seq.sid!r} is not a plain name "
                                                       f"({PLAIN}); no file is read or written for it"})
    if not found:
        raise PrepareError(raw, f"no annotation file found ({', '.join(layout.annotations.values())})")
    return _once(rows), absent


def _prox_videos(layout: Layout, raw: Path) -> list[dict]:
    recordings = raw / layout.recordings
    if not recordings.is_dir():
        raise PrepareError(recordings, "no recordings folder")
    labels = prox.read_actions(raw / layout.actions) if (raw / layout.actions).exists() else {}
    rows = []
    for name in sorted(os.listdir(recordings)):
        if not (recordings / name).is_dir():
            continue  # a stray file beside the recordings
        try:
            scene, problem = prox.parse_recording_name(name)[0], None
        except PrepareError as exc:  # a folder that is not a recording: rejected with the reason, the rest go on
            scene, problem = "", exc.problem
        rows.append(_row(layout, name, "test" if scene in layout.test_scenes else "train", labels.get(name, []),
                         problem))
    return rows


def _stamp(raw: Path, row: dict) -> str:
    """A per-video fingerprint of its raw inputs (sizes and mtimes)."""
    if not row["video"]:
        return manifest.digest(row["split"], row["problem"])[:20]
    if not row["keypoints"]:  # mocap: one motion file
        return manifest.digest(row["split"], row["actions"], manifest.file_stamp(raw / row["video"]))[:20]
    video, keypoints, fits = (raw / row[k] for k in ("video", "keypoints", "fits"))
    stamp = manifest.folder_stamp if video.is_dir() else manifest.file_stamp
    fit_stamp = manifest.folder_stamp(fits) if fits.is_dir() else manifest.file_stamp(fits)
    return manifest.digest(row["split"], row["actions"], stamp(video), manifest.folder_stamp(keypoints), fit_stamp)[:20]


def _probe(raw: Path, kind: str, tolerance: float, row: dict) -> dict:
    """Fill in inputs found, rate, length and size; unreadable or contradictory inputs reject the video."""
    video_path, keypoints, fits = (raw / row[k] for k in ("video", "keypoints", "fits"))
    if not row["video"]:
        return {**row, "has_video": False, "has_keypoints": False, "has_fits": False, "status": "video_rejected",
                "message": row["problem"], "fps": "", "frames": "", "frames_from": "", "width": "", "height": ""}
    row = {**row, "has_video": video_path.exists(), "has_keypoints": bool(row["keypoints"]) and keypoints.is_dir(),
           "has_fits": fits.exists(),
           "status": "ok", "message": "", "fps": "", "frames": "", "frames_from": "", "width": "", "height": ""}
    try:
        if row["problem"]:
            raise PrepareError(None, row["problem"])
        info = {"prox": prox.probe, "amass": amass.probe}.get(kind, video.probe)(video_path)
        row.update(fps=repr(info.fps), frames=info.frames, frames_from="container", width=info.width,
                   height=info.height)
        lasts = info.frames / info.fps
        if row["length"] and abs(lasts - float(row["length"])) > tolerance:
            raise PrepareError(video_path, f"lasts {lasts:.2f} s ({info.frames} frames at {info.fps:g} fps) but "
                                           f"is annotated as {float(row['length']):g} s")
    except PrepareError as exc:
        row.update(status="video_rejected", message=relative(str(exc), raw))
        if not row["frames_from"] and row["has_keypoints"]:
            names = [n for n in os.listdir(keypoints) if n.endswith(openpose.SUFFIX)]
            if names:
                row.update(frames=_frames_named(names), frames_from="keypoints")
    return row


def _frames_named(names: list[str]) -> int:
    """The frames of a video counted from its keypoint files' names (OpenPose writes one per frame): the last
    frame named, unless that is past twice the number of files (a stray name such as frame 999999999999,
    which would count a trillion frames): then the number of files."""
    numbers = [i for i in map(openpose.frame_index, names) if i is not None]
    last = max(numbers, default=-1) + 1
    return last if 0 < last <= 2 * len(names) else len(names)


def _count_the_rest(rows: list[dict]) -> None:
    """Rejected videos with no count yet: their annotated length at the dataset's median frame rate."""
    rates = sorted(float(r["fps"]) for r in rows if r["frames_from"] == "container")
    median = rates[len(rates) // 2] if rates else None
    for row in rows:
        if not row["frames_from"]:
            known = median is not None and row.get("length")
            row.update(frames=round(float(row["length"]) * median) if known else 0,
                       frames_from="annotation" if known else "none")


def plan(step: Step, dataset: str, raw: str | os.PathLike) -> Plan:
    ctx, out = step.ctx, step.out
    raw = Path(raw).resolve()
    if not raw.is_dir():
        raise PrepareError(raw, "raw dataset folder not found")
    layout = load_layout(dataset)
    absent = None
    with _named_in(raw):
        if layout.kind == "amass":
            rows, absent = _amass_videos(layout, raw)
        else:
            rows = _prox_videos(layout, raw) if layout.kind == "prox" else _charades_videos(layout, raw)
    # Here, not on a cluster: reading sizes and mtimes is cheap, and a rerun with nothing to do starts none.
    stamps = ctx.run(functools.partial(_stamp, raw), rows, "fingerprint", here=True)
    failed = next((s for s in stamps if isinstance(s, executor.Failure)), None)
    if failed:
        raise PrepareError(raw, f"cannot fingerprint the inputs: {failed.message}")
    classes_path = raw / layout.classes

    def work():
        with _named_in(raw):
            classes = amass.read_categories(classes_path) if layout.kind == "amass" else \
                charades.read_code_file(classes_path)
        probe = functools.partial(_probe, raw, layout.kind, step.params["max_length_mismatch_s"])
        found = [{**p, "fingerprint": s} for p, s in zip(ctx.run(probe, rows, "index"), stamps)]
        _count_the_rest(found)
        write_csv(out / "videos.csv", COLUMNS, ([r[c] for c in COLUMNS] for r in found))
        write_csv(out / "classes.csv", ["code", "name"], classes.items())
        counts = {"videos": len(found), "videos_rejected": sum(r["status"] != "ok" for r in found),
                  "frames": sum(int(r["frames"] or 0) for r in found),
                  "missing": {k: sum(not r[f"has_{k}"] for r in found) for k in ("video", "keypoints", "fits")}}
        if absent is not None:
            counts["sequences_without_motion"] = absent
        return counts, {"dataset": dataset, "raw": str(raw), "layout": layout.as_dict()}

    inputs = [dataset, layout.as_dict(), str(raw), stamps, manifest.file_stamp(classes_path),
              [manifest.file_stamp(raw / a) for a in layout.annotations.values()]]
    return Plan(inputs, work)


def notes(ctx: Context, found: dict) -> list[str]:
    rejected, absent = found["counts"]["videos_rejected"], found["counts"].get("sequences_without_motion")
    said = [f"{plural(rejected, 'video')} rejected, each with its reason in {ctx.folder('index') / 'videos.csv'} (message)"] \
        if rejected else []
    if absent:
        said.append(f"{plural(absent, 'BABEL sequence')} without its AMASS file under RAW, not listed (AMASS parts "
                    "not downloaded?)")
    return said


def videos(work: Path) -> list[dict]:
    """The rows of WORK's index/videos.csv (``COLUMNS``), as written."""
    return read_csv(Path(work) / "index" / "videos.csv")


def classes(work: Path) -> dict[str, str]:
    """WORK's action classes, {code: name} (index/classes.csv)."""
    return {r["code"]: r["name"] for r in read_csv(Path(work) / "index" / "classes.csv")}
