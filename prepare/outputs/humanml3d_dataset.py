"""``prepare export --format humanml3d``: a shard folder as a dataset in HumanML3D's layout.

Nearly every text-to-motion codebase (T2M, TM2T, MDM, T2M-GPT, MoMask, MotionGPT) reads this layout::

    DIR/joints/ID.npy          (F, 22, 3) float32: the clip's SMPL body joints, Y up, metres, 20 fps
    DIR/new_joint_vecs/ID.npy  (F - 1, 263) float32: the features (``humanml3d.features``)
    DIR/new_joints/ID.npy      (F - 1, 22, 3) float32: the positions recovered from them
    DIR/texts/ID.txt           caption#tokens#from#to, a line per description
    DIR/Mean.npy, Std.npy      (263,) over the train split's clips (mirrors included)
    DIR/train.txt, val.txt, test.txt, train_val.txt, all.txt   one ID a line
    DIR/index.csv              where each clip came from (shard, sequence, video, source frames, seconds)
    DIR/manifest.json          the shards' sha256s, the settings, the counts, what was dropped and why

Each sequence is resampled to 20 fps (SLERP of the pose, ``geometry.resample``), its joints come from the
body model (the rest skeleton without one, said in one line and in the manifest), turned upright
(``export.upright``), and cut into clips of 40 to 196 feature rows at action boundaries where one falls in
range (``rules.clips``). A clip gets a whole-clip caption naming its actions in order and a line per
action with its span in seconds inside the clip (none where the one action spans the whole clip: that
line would repeat the caption). ``M``-prefixed copies are mirrored left/right, texts included. Splits
follow the shards'; ``val`` is the train videos that ``rules.splits.held_out`` holds out. The export is
written to a temporary folder and renamed into place; a rerun with the same shards and settings does no
work, and one with other inputs gives the bytes a first run would.
"""

from __future__ import annotations

import functools
import io
import os
import re
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

from ..core import executor, manifest
from ..core.errors import PrepareError
from ..geometry import resample
from ..geometry.joints import SMPL_FEET
from ..rules import clips as cutting
from ..rules.splits import held_out
from . import humanml3d
from .shards import MANIFEST, ShardReader, clip_actions

SCHEMA = "prepare.humanml3d-export"
VERSION = 1
SPLITS = ("train", "val", "test")
LISTS = {"train": ("train",), "val": ("val",), "test": ("test",), "train_val": ("train", "val"),
         "all": ("train", "val", "test")}
NO_TOKENS = ("none: no spaCy English pipeline is installed, so the texts' token fields are empty (pip install "
             "'prepare[text]' && python -m spacy download en_core_web_sm)")

Say = Callable[[str], None]


@dataclass(frozen=True)
class Settings:
    """What an export is made with (recorded in its manifest; another value makes it again)."""

    val: float = 0.15  # the share of train videos held out as val (the trainer's ``train.holdout`` rule)
    mirror: bool = True
    least_rows: int = cutting.LEAST_ROWS
    most_rows: int = cutting.MOST_ROWS
    contact_threshold: float = 0.002

    def check(self) -> None:
        if not 0.0 <= self.val < 1.0:
            raise PrepareError(None, f"--val {self.val}: must be in [0, 1)")
        cutting.cut(0, (), self.least_rows, self.most_rows)  # a ValueError names bad clip lengths


# --- texts ---------------------------------------------------------------------------------------

# The verbs that open the Charades class names, as gerund -> third person singular.
THIRD_PERSON = {
    "awakening": "awakens", "closing": "closes", "consuming": "consumes", "cooking": "cooks", "dressing": "dresses",
    "drinking": "drinks", "eating": "eats", "fixing": "fixes", "going": "goes", "grabbing": "grabs", "grasping": "grasps",
    "holding": "holds", "laughing": "laughs", "looking": "looks", "lying": "lies", "making": "makes",
    "opening": "opens", "playing": "plays", "pouring": "pours", "putting": "puts", "reaching": "reaches",
    "reading": "reads", "running": "runs", "sitting": "sits", "smiling": "smiles", "sneezing": "sneezes",
    "snuggling": "snuggles", "standing": "stands", "taking": "takes", "talking": "talks", "throwing": "throws",
    "tidying": "tidies", "turning": "turns", "undressing": "undresses", "walking": "walks", "washing": "washes",
    "watching": "watches", "working": "works",
}
SUBJECT = re.compile(r"^(someone|a person|person) (is )?", re.IGNORECASE)


def _third_person(verb: str) -> str:
    """A base-form verb in the third person singular (walk -> walks, wash -> washes, carry -> carries)."""
    if re.search(r"[^aeiou]y$", verb):
        return verb[:-1] + "ies"
    return verb + ("es" if re.search(r"(s|sh|ch|x|z|o)$", verb) else "s")


def phrase(name: str) -> str:
    """An action's class name as a verb phrase after "a person": "Walking through a doorway" -> "walks through
    a doorway"; "Someone is going from standing to sitting" -> "goes from standing to sitting"; a base form
    ("stand up", BABEL's) -> "stands up"; an unknown gerund -> "is hopping"."""
    text = SUBJECT.sub("", " ".join(name.split())).strip()
    if not text:
        return "moves"
    first, _, rest = text.partition(" ")
    verbs = first.lower().split("/")
    if all(v in THIRD_PERSON for v in verbs):
        head = "/".join(THIRD_PERSON[v] for v in verbs)
    elif any(v.endswith("ing") for v in verbs):
        return "is " + text[0].lower() + text[1:]
    else:
        head = "/".join(_third_person(v) for v in verbs)
    # a second verb joined by "and" agrees with the first: "reaching for and grabbing" -> "reaches for and grabs"
    rest = re.sub(r"\band (\w+ing)\b", lambda m: f"and {THIRD_PERSON.get(m.group(1).lower(), m.group(1))}", rest)
    return head + (f" {rest}" if rest else "")


def caption(names: list[str]) -> str:
    """The caption of a clip's actions in order: "a person walks through a doorway, then sits in a chair."."""
    return "a person " + ", then ".join(phrase(n) for n in names) + "."


def mirrored_text(text: str) -> str:
    """A text for the mirrored motion: "left" and "right" swapped, as words, keeping their case."""
    swap = {"left": "right", "right": "left"}

    def turn(match: re.Match) -> str:
        word = match.group(0)
        other = swap[word.lower()]
        return other.upper() if word.isupper() else other.capitalize() if word[0].isupper() else other

    return re.sub(r"\b(left|right)\b", turn, text, flags=re.IGNORECASE)


def tokens(text: str, nlp) -> str:
    """HumanML3D's token field: ``word/POS`` for each alphabetic token, nouns and verbs lemmatised (but "left"),
    hyphens removed first; empty without an English pipeline (``nlp`` None): no POS tag is invented."""
    if nlp is None:
        return ""
    words = []
    for token in nlp(text.replace("-", "")):
        if token.text.isalpha():
            lemma = token.pos_ in ("NOUN", "VERB") and token.text != "left"
            words.append(f"{token.lemma_ if lemma else token.text}/{token.pos_}")
    return " ".join(words)


def english_pipeline():
    """spaCy's small English pipeline when it is installed, else None."""
    try:
        import spacy

        return spacy.load("en_core_web_sm")
    except (ImportError, OSError):
        return None


def text_lines(actions: list[tuple[str, int, int]], frames: int, names: dict[str, str], nlp) -> list[str]:
    """A clip's texts of its actions [(code, start, end) frames]: the whole-clip caption (0.0#0.0), then each
    action's with its span in seconds inside the clip, unless one action spans the whole clip."""
    ordered = sorted(actions, key=lambda a: (a[1], a[2], a[0]))
    whole = caption([names.get(code, code) for code, _, _ in ordered])
    lines = [(whole, 0.0, 0.0)]
    for code, a, b in ordered:
        if not (len(ordered) == 1 and a == 0 and b >= frames):
            lines.append((caption([names.get(code, code)]), a / humanml3d.FPS, b / humanml3d.FPS))
    return [f"{text}#{tokens(text, nlp)}#{start}#{end}" for text, start, end in lines]


# --- clips ---------------------------------------------------------------------------------------

@dataclass
class Clip:
    """One exported clip before its features: joints (F, 22, 3) upright at 20 fps, and where it came from."""

    split: str
    shard: str
    sequence: str
    video: str
    first: int  # the source (video) frames of its first and last frame
    last: int
    start: float  # seconds of the video
    stop: float
    actions: list[tuple[str, int, int]]  # [start, end) frames of the clip
    joints: np.ndarray = field(repr=False)


def _at_20_fps(sequence) -> tuple[np.ndarray, Fraction]:
    """Where each 20 fps frame of a sequence lies, in its frames, and its rate."""
    rate = Fraction(sequence.rate) if sequence.rate else Fraction(sequence.fps).limit_denominator(1001)
    return resample.positions(len(sequence), rate, Fraction(humanml3d.FPS)), rate


def body_joints(pose: np.ndarray, transl: np.ndarray, betas: np.ndarray, model) -> np.ndarray:
    """The SMPL body joints (N, 22, 3) of a pose (N, 66) in camera coordinates: by forward kinematics on the
    body model's rest joints for the shape ``betas`` (what the model's forward pass gives, without posing its
    mesh), or on the SMPL rest skeleton when ``model`` is None."""
    from .export import rest_kinematics

    if model is None:
        return rest_kinematics(pose, transl)
    rest = model.rest_joints(betas)[:pose.shape[1] // 3]
    return rest_kinematics(pose, rest[0] + transl, rest)


def sequence_clips(sequence, split: str, shard: str, model, settings: Settings) -> tuple[list[Clip], list[dict]]:
    """A shard sequence's clips, and what of it could not be one (a dict per dropped run, with its reason)."""
    from .export import upright

    at, rate = _at_20_fps(sequence)
    count = len(humanml3d.JOINTS)
    pose = resample.rotations(sequence.pose[:, :3 * count], at)
    transl = resample.linear(sequence.transl, at)
    joints = body_joints(pose, transl, sequence.betas, model)
    joints = upright(pose, transl, joints, SMPL_FEET, joints[0, 0] - transl[0] if len(joints) else (0, 0, 0)).points
    frames = len(joints)
    # an action [a, b) of the sequence covers the 20 fps frames k with a <= at[k] < b
    actions = [(code, int(np.searchsorted(at, a)), int(np.searchsorted(at, b))) for code, a, b in sequence.actions]
    boundaries = {k for _, a, b in actions for k in (a, b)}
    cuts = cutting.cut(frames, boundaries, settings.least_rows, settings.most_rows)
    source = np.asarray(sequence.source_frame)
    origin = float(int(source[0]) / Fraction(sequence.source_rate or rate)) if len(source) else 0.0

    def place(a: int, b: int) -> dict:
        """Frames [a, b) at 20 fps: their source frames (the nearest before and after), and the seconds of
        the video their first and last lie at (a sequence's frame k is at origin + k / its rate)."""
        return {"sequence": sequence.name, "video": sequence.video, "frames": b - a,
                "first": int(source[int(np.floor(at[a]))]), "last": int(source[int(np.ceil(at[b - 1]))]),
                "start": round(origin + a / humanml3d.FPS, 3), "stop": round(origin + (b - 1) / humanml3d.FPS, 3)}

    out, dropped = [], []
    if cuts.short:
        dropped.append({**place(*cuts.short), "reason": f"shorter than {settings.least_rows + 1} frames at 20 fps"})
    for a, b in cuts.clips:
        inside = clip_actions(actions, a, b)
        where = place(a, b)
        if not inside:
            dropped.append({**where, "reason": "no action in it (a clip needs a text)"})
            continue
        out.append(Clip(split, shard, sequence.name, sequence.video, where["first"], where["last"], where["start"],
                        where["stop"], inside, joints[a:b]))
    return out, dropped


# --- the export ----------------------------------------------------------------------------------

def _models_folder(shards: Path, body_models) -> Path | None:
    """Where the body models are: the option, else $PREPARE_BODY_MODELS, else RAW/body_models of the WORK the
    shards were made in (its index names RAW)."""
    from ..geometry.body import ENV

    if body_models or os.environ.get(ENV):
        return Path(body_models or os.environ[ENV])
    try:
        index = manifest.read_json(shards.parent / "index" / "_manifest.json")
        raw = Path(index["raw"])
        layout = index.get("layout", {})
        return raw / (layout.get("body_models") or "body_models")
    except (FileNotFoundError, NotADirectoryError, KeyError, TypeError, PrepareError):
        return None


def fingerprint(shards: dict, settings: Settings, body: str) -> str:
    return manifest.digest(SCHEMA, VERSION, shards, asdict(settings), body)


def _save(path: Path, array: np.ndarray) -> None:
    buffer = io.BytesIO()
    np.save(buffer, np.ascontiguousarray(array, np.float32))
    path.write_bytes(buffer.getvalue())


@functools.lru_cache(maxsize=8)
def _reader(path: Path) -> ShardReader:
    return ShardReader(path)  # one per shard and process: its small tables are read once


def _model(models: Path | None, body_model: str):
    from ..geometry.body import load_model

    return load_model(models, body_model) if models is not None else None


def clip_files(job: tuple[Path, str, int, str], models: Path | None, body_model: str, settings: Settings):
    """One shard sequence (``job``: the shard's path, its file name, the sequence's index, the split it goes
    to) made into its clips, each with its files' arrays [(prefix, joints, features, positions)] (a mirrored
    copy's prefix is "M"); what of it was dropped; its frames, and its frames at 20 fps. In a worker process, or
    here."""
    path, file, index, split = job
    sequence = _reader(path)[index]
    clips, dropped = sequence_clips(sequence, split, file, _model(models, body_model), settings)
    made = []
    for clip in clips:
        files = []
        for prefix in ("", "M") if settings.mirror else ("",):
            joints = humanml3d.mirror(clip.joints) if prefix else clip.joints
            vecs = humanml3d.features(joints, settings.contact_threshold)
            files.append((prefix, joints, vecs, humanml3d.positions(vecs)))
        made.append((clip, files))
    return made, dropped, len(sequence), len(_at_20_fps(sequence)[0])


def _write_clip(folder: Path, name: str, clip: Clip, files: list, lines: list[str]) -> None:
    """A clip's files and its mirror's (``clip_files``) under the export ``folder``, with its texts ``lines``
    (left and right swapped for the mirror)."""
    for prefix, joints, vecs, recovered in files:
        _save(folder / "joints" / f"{prefix}{name}.npy", joints)
        _save(folder / "new_joint_vecs" / f"{prefix}{name}.npy", vecs)
        _save(folder / "new_joints" / f"{prefix}{name}.npy", recovered)
        shown = [mirrored_text(line) for line in lines] if prefix else lines
        (folder / "texts" / f"{prefix}{name}.txt").write_text("\n".join(shown) + "\n", encoding="utf-8")


def export(shards: str | Path, out: str | Path, body_models=None, settings: Settings = Settings(),
           say: Say = print, jobs: int = 1) -> dict:
    """Write the HumanML3D dataset of a shard folder into ``out`` (the sequences made into clips in ``jobs``
    processes; the files are the same whatever their number); its manifest (the one already there when it
    is up to date)."""
    from .dataset import ShardFolder
    from ..geometry import body as bodies

    settings.check()
    shards, out = Path(shards), Path(out)
    folder = ShardFolder(shards)
    body_model = folder.manifest.get("body_model", "smpl")
    inputs = {s["file"]: s["sha256"] for s in folder.manifest["shards"]}
    models = _models_folder(shards, body_models)
    model_file = bodies.model_file(models, body_model) if models else None
    found = model_file is not None and model_file.is_file()
    body = f"the {body_model.upper()} body model ({model_file.name})" if found else \
        "the SMPL rest skeleton (no body model found)"
    made_from = fingerprint(inputs, settings, body)
    existing = _existing(out)
    if existing is not None and existing.get("fingerprint") == made_from:
        say(f"{out}: up to date ({existing['counts']['clips']} clips)")
        return existing
    if not found:
        say(f"note: no {body_model.upper()} model at {model_file or 'RAW/body_models'}: the joints come from the SMPL "
            f"rest skeleton (pass --body-models DIR for the fits' own bodies)")
    nlp = english_pipeline()
    if nlp is None:
        say(f"note: tokens {NO_TOKENS}")
    names = dict(zip(folder.classes, folder.class_names))
    started = time.perf_counter()

    partial = out.parent / f".{out.name}.partial"
    if partial.exists():
        shutil.rmtree(partial)
    for sub in ("joints", "new_joint_vecs", "new_joints", "texts"):
        (partial / sub).mkdir(parents=True)
    items = []
    for entry in folder.manifest["shards"]:
        for index, video in enumerate(_reader(folder.root / entry["file"]).videos):
            split = "val" if entry["split"] == "train" and held_out(video, settings.val) else entry["split"]
            items.append((folder.root / entry["file"], entry["file"], index, split))
    work = functools.partial(clip_files, models=models if found else None, body_model=body_model, settings=settings)
    rows, dropped, lists = [], [], {s: [] for s in SPLITS}
    train, every = humanml3d.Moments(), humanml3d.Moments()  # the statistics, a clip at a time
    frames_in, frames_20fps, number = 0, 0, 0
    try:
        for result in executor.imap(work, items, jobs, "export"):
            if isinstance(result, executor.Failure):  # a shard that cannot be read: as a stage's reader says it
                raise PrepareError(shards, result.message)
            made, lost, frames, resampled = result
            frames_in, frames_20fps, dropped = frames_in + frames, frames_20fps + resampled, dropped + lost
            for clip, files in made:
                name = f"{number:06d}"
                number += 1
                _write_clip(partial, name, clip, files, text_lines(clip.actions, len(files[0][2]), names, nlp))
                for prefix, _, vecs, _ in files:
                    lists[clip.split].append(prefix + name)
                    for moments in (every, train) if clip.split == "train" else (every,):
                        moments.add(vecs)
                rows.append([name, clip.split, clip.shard, clip.sequence, clip.video, clip.first, clip.last,
                             clip.start, clip.stop, len(clip.joints), " ".join(f"{c}:{a}-{b}" for c, a, b in clip.actions)])
    finally:
        _reader.cache_clear()  # no shard stays open in this process after the export
    sequences = len(items)
    if not rows:
        shutil.rmtree(partial)
        raise PrepareError(shards, f"no clip of at least {settings.least_rows} rows at 20 fps with an action: "
                                   "nothing to export")
    mean, std = (train if train.count else every).mean_std()
    constant = [name for name, part in humanml3d.GROUPS.items() if not std[part].any()]
    if constant:
        say(f"warning: Std.npy is 0 for {', '.join(constant)} (it never varies in these clips): loaders divide by it")
    _save(partial / "Mean.npy", mean)
    _save(partial / "Std.npy", std)
    for name, splits in LISTS.items():
        ids = sorted((i for s in splits for i in lists[s]), key=lambda i: (i.lstrip("M"), i))
        (partial / f"{name}.txt").write_text("".join(f"{i}\n" for i in ids), encoding="utf-8")
    text = io.StringIO()
    writer = manifest.csv_writer(text)
    writer.writerow(["id", "split", "shard", "sequence", "video", "first_source_frame", "last_source_frame",
                     "start_seconds", "stop_seconds", "frames", "actions"])
    writer.writerows(rows)
    (partial / "index.csv").write_text(text.getvalue(), encoding="utf-8")
    record = {
        "schema": SCHEMA, "version": VERSION, "format": "humanml3d", "fingerprint": made_from,
        "shards": inputs, "settings": asdict(settings), "fps": humanml3d.FPS, "joints_from": body,
        "tokens": "spaCy en_core_web_sm" if nlp is not None else NO_TOKENS,
        "statistics": ("Mean.npy, Std.npy over the train split's clips, mirrors included" if train.count else
                       "Mean.npy, Std.npy over every clip: the train split has none"),
        "val": f"{settings.val:g} of the train videos (a stable hash of the video id, as train.holdout)",
        "counts": {"sequences": sequences, "clips": len(rows), "files": sum(len(v) for v in lists.values()),
                   **{s: len(v) for s, v in lists.items()}, "frames_in": frames_in,
                   "frames_20fps": frames_20fps,
                   "frames_in_clips": sum(r[9] for r in rows), "frames_dropped": sum(d["frames"] for d in dropped)},
        "dropped": dropped,
    }
    manifest.write_json(partial / MANIFEST, record)
    _publish(partial, out)
    say(f"{out}: {len(rows)} clips ({record['counts']['files']} files with the mirrors) from {sequences} sequences "
        f"in {time.perf_counter() - started:.1f} s; {len(dropped)} pieces dropped "
        f"({record['counts']['frames_dropped']} frames at 20 fps, listed in manifest.json)")
    return record


def _existing(out: Path) -> dict | None:
    """The manifest of an export already at ``out``; None when there is none. A folder that is not an export
    (and not empty) is never replaced."""
    if not out.exists():
        return None
    if not out.is_dir():
        raise PrepareError(out, "exists and is not a folder")
    try:
        found = manifest.read_json(out / MANIFEST)
    except (FileNotFoundError, PrepareError):
        found = None
    if isinstance(found, dict) and found.get("schema") == SCHEMA:
        return found
    if any(out.iterdir()):
        raise PrepareError(out, "is not empty and not a HumanML3D export of this tool: give a new folder")
    return None


def _publish(partial: Path, out: Path) -> None:
    """Put the finished ``partial`` folder at ``out``, replacing an earlier export there."""
    old = out.parent / f".{out.name}.old"
    if old.exists():
        shutil.rmtree(old)
    if out.exists():
        out.rename(old)
    partial.rename(out)
    if old.exists():
        shutil.rmtree(old)
