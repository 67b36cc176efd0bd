"""extract: per video, the subject's fit, its joints, the camera and projection, and the matching keypoints.

Each layout kind's inputs come from its adapter (``formats/kinds.py``) as one record; this stage matches the
OpenPose person to the fit, gives each frame its status and why, scores the fit's motion and writes
``WORK/extract/<video>.h5`` (the format: ``extract_file.py``), reusing a sound file with the same fingerprint.
"""

from __future__ import annotations

import functools
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core import executor, manifest
from ..rules import quality, scores
from ..core.errors import PrepareError
from ..formats import kinds
from ..geometry.joints import NUM_BODY_25
from ..core.layout import relative, within
from . import Plan, Step, extract_file, index, plural, selection

log = logging.getLogger(__name__)

VERSION = 2


def _body_model(raw: Path, layout: dict, body_models: str | None, kind: str, gender: str = "neutral"):
    """The layout's body model: the option, else $PREPARE_BODY_MODELS, else the layout's ``body_models``; a
    gendered model where that file is there, else the neutral one."""
    from ..geometry.body import load_model, model_dir, model_file
    directory = model_dir(body_models, raw / layout["body_models"] if layout["body_models"] else None)
    if not model_file(directory, kind, gender).exists():
        gender = "neutral"
    return load_model(directory, kind, gender)


def _assemble(raw: Path, row: dict, inputs: kinds.Inputs, params: dict) -> dict:
    """A video's extract datasets: its keypoints matched to the fit (none for mocap), each frame's status
    and why."""
    fitted, people = inputs.fitted, inputs.people
    frames = len(fitted.has_fit)
    if people is None:  # mocap: nothing to match, a frame is as sound as its fit
        keypoints, person, note = np.zeros((frames, NUM_BODY_25, 3), np.float32), np.zeros(frames, np.int16), ""
        status = np.where(fitted.usable, quality.OK, quality.BAD_FIT).astype(np.uint8)
        why = fitted.why
    else:
        keypoints_missing = ("no keypoint file for this frame" if (raw / row["keypoints"]).is_dir()
                             else f"no keypoint folder {row['keypoints']}")
        person = quality.best_person(fitted.projected, people.people, people.count, fitted.pixels_per_metre,
                                     params["match_min_confidence"])
        keypoints, note = people.people[np.arange(frames), person], people.note
        status = np.full(frames, quality.OK, np.uint8)
        status[people.count == 0] = quality.NO_KEYPOINTS
        status[fitted.has_fit & ~fitted.usable] = quality.BAD_FIT
        status[~fitted.has_fit] = quality.NO_FIT
        why = np.where(people.present, "OpenPose found no person in this frame", keypoints_missing).astype(object)
        for frame, problem in people.problems.items():
            why[frame] = problem
        why = np.where(status == quality.NO_KEYPOINTS, why, fitted.why)
        why[status == quality.OK] = ""
    starts, texts = _why_runs(raw, why)
    return {"keypoints": keypoints, "projected": fitted.projected, "pixels_per_metre": fitted.pixels_per_metre,
            "status": status, "person": person.astype(np.int16), "why_start": starts, "why": texts,
            "problems": inputs.problems, "note": note, "body_model": fitted.body_model,
            "projection": fitted.projection, **fitted.datasets()}


def _why_runs(raw, why: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F,) why texts as runs: each run's first frame and its text (paths relative to RAW)."""
    starts = np.flatnonzero(np.r_[True, why[1:] != why[:-1]]) if len(why) else np.zeros(0, np.int64)
    return starts.astype(np.int64), np.array([relative(str(w), raw) for w in why[starts]], dtype=object)


@dataclass(frozen=True)
class Extracting:
    """How every video of a run is extracted: from RAW (a layout of ``kind``), with extract's ``params``, into
    ``out``; ``reuse``: a sound file with the same fingerprint is kept; with ``judging`` (``selection.Judging``),
    the filter's rows of each video extracted are made from its data, as ``judged`` (the fused path)."""

    raw: Path
    kind: str
    layout: dict
    params: dict
    out: Path
    body_models: str | None = None
    reuse: bool = True
    judging: selection.Judging | None = None


def extract_video(how: Extracting, row: dict) -> dict:
    """Extract one video into ``out/<id>.h5`` unless a sound file with the same fingerprint is there to reuse (the
    fingerprint sees the inputs' sizes and mtimes: ``--force`` reads them all again)."""
    raw, kind, layout, params, judging = how.raw, how.kind, how.layout, how.params, how.judging
    target = within(how.out, f"{row['id']}.h5")
    fingerprint = manifest.digest(VERSION, params, row["fingerprint"])[:20]
    if how.reuse and target.exists() and (done := extract_file.reusable(target, fingerprint)) is not None:
        return done
    inputs = kinds.ADAPTERS[kind](raw, row, params, layout, functools.partial(_body_model, raw, layout,
                                                                              how.body_models))
    data = _assemble(raw, row, inputs, params)
    usable = ~np.isin(data["status"], (quality.NO_FIT, quality.BAD_FIT))
    motion = scores.frame_scores(data["joints"], data["pose"], data["betas"], float(row["fps"]), usable)
    data.update({f"score_{name}": values for name, values in motion.items()})
    problems = [relative(p, raw) for p in data.pop("problems")]
    for problem in problems:
        log.warning("%s", problem)
    note = data.pop("note", "")
    body_model = data.pop("body_model")
    projection = data.pop("projection")
    attrs = dict(video=row["id"], fps=float(row["fps"]), frames=int(row["frames"]), width=int(row["width"]),
                 height=int(row["height"]), body_model=body_model, fingerprint=fingerprint,
                 problems=json.dumps(problems), content=extract_file.content(data), projection=json.dumps(projection))
    if note:  # only where there is one: the files of pixel keypoints are as before
        attrs["keypoints_note"] = note
    done = extract_file.summary(attrs, data["status"], target, extract_file.write(target, data, attrs))
    if judging is not None:
        done["judged"] = judging.rows(selection.Extracted.of(data, attrs, judging.limits), row, row["message"] or note)
    return done


def _needs_body_model(layout: dict) -> bool:
    """Whether the layout's fits become joints through a body model (PROXD, AMASS, WHAM)."""
    return layout["kind"] in ("prox", "amass") or layout.get("fits_format") == "wham"


def plan(step: Step) -> Plan:
    layout = step.upstream["layout"]
    body_stamp = None
    if _needs_body_model(layout):
        from ..geometry.body import ENV
        body_stamp = [step.ctx.body_models or os.environ.get(ENV)]
    return Plan([body_stamp], functools.partial(_extract_all, step))


def require_body_model(raw: Path, layout: dict, body_models: str | None) -> None:
    """Before any video: the layout's body model must be there (else every video would be rejected for it),
    or this is one line naming the file and how to give the folder."""
    from ..geometry.body import ENV, FILES, model_dir, model_file
    kind = layout["body_model"]
    try:
        directory = model_dir(body_models, raw / layout["body_models"] if layout["body_models"] else None)
    except PrepareError:
        directory = None
    path = model_file(directory, kind) if directory is not None else None
    if path is None or not path.is_file():
        raise PrepareError(path, f"the {kind.upper()} model file is needed for these fits and was not found: pass "
                                 f"--body-models DIR or set {ENV} (DIR/{FILES[kind].format(gender='NEUTRAL')})")


def _extract_all(step: Step) -> tuple[dict, dict]:
    ctx, layout, raw = step.ctx, step.upstream["layout"], Path(step.upstream["raw"])
    if _needs_body_model(layout):
        require_body_model(raw, layout, ctx.body_models)
    step.out.mkdir(parents=True, exist_ok=True)
    rows = [r for r in index.videos(ctx.work) if r["status"] == "ok"]
    judging = selection.ahead(ctx)
    run = functools.partial(extract_video, Extracting(raw, layout["kind"], layout, step.params, step.out,
                                                      ctx.body_models, not ctx.force, judging))
    videos, judged = {}, {}
    for row, result in zip(rows, ctx.run(run, rows, "extract")):
        if isinstance(result, executor.Failure):
            videos[row["id"]] = {"status": "video_rejected", "message": relative(result.message, raw)}
        else:
            if "judged" in result:
                judged[row["id"]] = (result["sha256"], result.pop("judged"))
            videos[row["id"]] = {"status": "ok", **result}
    if judging is not None:
        ctx.handoff[selection.HANDOFF] = {"judging": judging, "videos": judged}
    ok = [v for v in videos.values() if v["status"] == "ok"]
    counts = {"videos": len(rows), "videos_rejected": len(rows) - len(ok), "frames": sum(v["frames"] for v in ok),
              **{reason: sum(v[reason] for v in ok) for reason in quality.STATUS_REASON.values()},
              "problems": sum(v["problems"] for v in ok)}
    return counts, {"videos": videos}


def notes(ctx, found: dict) -> list[str]:
    counts = found["counts"]
    where = "the filter's frames.csv"  # its notes say where that is
    said = [f"{plural(counts['videos_rejected'], 'video')} rejected, each with its reason in the extract manifest and in "
            f"{where} (detail)"] if counts["videos_rejected"] else []
    if counts.get("problems"):
        said.append(f"{plural(counts['problems'], 'input file')} could not be used; the detail column of {where} names "
                    "them with their problem (`prepare inspect VIDEO --frames`: each frame's)")
    return said
