"""`prepare export --format humanml3d`: clips, texts, the layout, and a loader that reads it as MoMask does."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import example, given, settings, strategies as st

from prepare import cli
from prepare.core.errors import PrepareError
from prepare.outputs import humanml3d, humanml3d_dataset as dataset
from prepare.rules import clips

LOADER_FPS = 20  # MoMask's Text2MotionDataset: unit_length 4, max_motion_length 196, min_motion_len 40


# --- clips ---------------------------------------------------------------------------------------

@settings(max_examples=300, deadline=None)
@given(frames=st.integers(0, 2500), boundaries=st.lists(st.integers(0, 2500), max_size=30))
@example(frames=197, boundaries=[])
@example(frames=198, boundaries=[])
def test_clips_cover_the_sequence_with_lengths_a_loader_takes(frames, boundaries):
    cuts = clips.cut(frames, boundaries)
    if frames < clips.LEAST_ROWS + 1:
        assert cuts.clips == () and cuts.short == ((0, frames) if frames else None)
        return
    assert cuts.short is None and cuts.clips[0][0] == 0 and cuts.clips[-1][1] == frames
    assert all(a[1] == b[0] for a, b in zip(cuts.clips, cuts.clips[1:]))  # every frame in one clip
    assert all(clips.LEAST_ROWS <= b - a - 1 <= clips.MOST_ROWS for a, b in cuts.clips)


def test_a_long_sequence_is_cut_at_an_action_boundary_in_range():
    assert clips.cut(300, [20, 150, 290]).clips == ((0, 150), (150, 300))  # 20 and 290 would leave a short piece
    assert clips.cut(300, []).clips == ((0, 197), (197, 300))  # none: as long as the remainder allows
    assert clips.cut(220, []).clips == ((0, 179), (179, 220))  # the remainder keeps its 41 frames
    with pytest.raises(ValueError, match="2 least"):
        clips.cut(100, [], least=40, most=60)


# --- texts ---------------------------------------------------------------------------------------

def test_captions_name_the_actions_in_order_as_a_sentence():
    assert dataset.caption(["Walking through a doorway", "Sitting in a chair"]) == \
        "a person walks through a doorway, then sits in a chair."
    assert dataset.phrase("Someone is going from standing to sitting") == "goes from standing to sitting"
    assert dataset.phrase("Reaching for and grabbing a picture") == "reaches for and grabs a picture"
    assert dataset.phrase("Watching/Reading/Looking at a book") == "watches/reads/looks at a book"
    assert dataset.phrase("Lying on a bed") == "lies on a bed" and dataset.phrase("Tidying a shelf") == "tidies a shelf"
    assert dataset.phrase("stand up") == "stands up" and dataset.phrase("touch") == "touches"  # BABEL's base forms
    assert dataset.phrase("Hopping on one foot") == "is hopping on one foot"  # a gerund it does not know


def test_every_charades_class_reads_as_a_verb_phrase():
    names = [line.split(" ", 1)[1].strip() for line in
             (Path(cli.__file__).parent / "data" / "Charades_v1_classes.txt").read_text().splitlines()]
    phrases = [dataset.phrase(n) for n in names]
    assert len(names) == 157 and not [p for p in phrases if p.split()[0].split("/")[0].endswith("ing")]
    assert not [p for p in phrases if "someone is" in p.lower()]


def test_mirrored_texts_swap_left_and_right_as_words():
    assert dataset.mirrored_text("Left hand up, then the right; bright") == "Right hand up, then the left; bright"


class _Token:
    def __init__(self, text, pos, lemma):
        self.text, self.pos_, self.lemma_ = text, pos, lemma


def test_tokens_are_lemmas_of_nouns_and_verbs_with_their_tags_and_none_are_invented():
    def nlp(text):  # what spaCy's pipeline gives for these words
        tags = {"a": ("DET", "a"), "person": ("NOUN", "person"), "walks": ("VERB", "walk"), "left": ("VERB", "leave"),
                "doors": ("NOUN", "door"), ".": ("PUNCT", ".")}
        return [_Token(w, *tags[w]) for w in text.replace(".", " .").split()]

    assert dataset.tokens("a person walks left doors.", nlp) == \
        "a/DET person/NOUN walk/VERB left/VERB door/NOUN"  # punctuation dropped; "left" kept as written
    assert dataset.tokens("a person walks.", None) == ""


def test_text_lines_give_each_action_its_span_in_seconds_inside_the_clip():
    names = {"c097": "Walking through a doorway", "c059": "Sitting in a chair"}
    lines = dataset.text_lines([("c059", 60, 120), ("c097", 0, 60)], 119, names, None)
    assert lines == ["a person walks through a doorway, then sits in a chair.##0.0#0.0",
                     "a person walks through a doorway.##0.0#3.0", "a person sits in a chair.##3.0#6.0"]
    # one action over the whole clip: its line would repeat the caption
    assert dataset.text_lines([("c097", 0, 120)], 119, names, None) == ["a person walks through a doorway.##0.0#0.0"]


# --- the export ----------------------------------------------------------------------------------

def load_like_momask(root: Path, split: str, mean: np.ndarray, std: np.ndarray) -> dict[str, dict]:
    """What MoMask's Text2MotionDataset keeps of a split: each ID's motion (40-199 rows) with its texts, and
    each text with a span as its own item (kept at 40-199 rows, else skipped), normalised by Mean/Std."""
    items = {}
    for name in (root / f"{split}.txt").read_text().split():
        motion = np.load(root / "new_joint_vecs" / f"{name}.npy")
        if len(motion) < 40 or len(motion) >= 200:
            continue
        texts, whole = [], False
        for line in (root / "texts" / f"{name}.txt").read_text(encoding="utf-8").splitlines():
            caption, tokens, start, stop = line.strip().split("#")
            start, stop = float(start), float(stop)
            text = {"caption": caption, "tokens": tokens.split(" ")}
            if start == 0.0 and stop == 0.0:
                texts.append(text)
                whole = True
                continue
            part = motion[int(start * LOADER_FPS):int(stop * LOADER_FPS)]
            if 40 <= len(part) < 200:
                items[f"{name}_{start}_{stop}"] = {"motion": (part - mean) / std, "texts": [text]}
        if whole:
            items[name] = {"motion": (motion - mean) / std, "texts": texts}
    return items


def load_like_momask_vq(root: Path, split: str, mean: np.ndarray, std: np.ndarray, window: int = 64) -> list:
    """What MoMask's MotionDataset (the VQ stage's) keeps: every motion of the split at least ``window`` rows
    long, normalised, with the number of windows it gives."""
    kept = []
    for name in (root / f"{split}.txt").read_text().split():
        motion = np.load(root / "new_joint_vecs" / f"{name}.npy")
        if motion.shape[0] >= window:
            kept.append(((motion - mean) / std, motion.shape[0] - window))
    return kept


def _digests(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def exported(charades_work, tmp_path_factory) -> tuple[Path, dict, list[str]]:
    out, said = tmp_path_factory.mktemp("hml") / "humanml3d", []
    record = dataset.export(charades_work / "shards", out, say=said.append)
    return out, record, said


def test_the_export_loads_as_momask_reads_it_and_every_clip_is_kept(exported):
    out, record, said = exported
    mean, std = np.load(out / "Mean.npy"), np.load(out / "Std.npy")
    assert mean.shape == std.shape == (humanml3d.FEATURES,) and np.all(std > 0) and np.all(np.isfinite(mean))
    for split in ("train", "val", "test"):
        names = (out / f"{split}.txt").read_text().split()
        loaded = load_like_momask(out, split, mean, std)
        assert set(names) <= set(loaded), f"{split}: skipped {set(names) - set(loaded)}"
        assert all(np.isfinite(item["motion"]).all() for item in loaded.values())
        motions = [np.load(out / "new_joint_vecs" / f"{n}.npy") for n in names]
        windows = load_like_momask_vq(out, split, mean, std)
        assert len(windows) == sum(len(m) >= 64 for m in motions)  # it skips only what its window cannot fit
        assert all(m.dtype == np.float32 and m.shape[1] == 263 and np.isfinite(m).all() for m, _ in windows)
    lists = {n: (out / f"{n}.txt").read_text().split() for n in dataset.LISTS}
    assert sorted(lists["all"]) == sorted(lists["train"] + lists["val"] + lists["test"])
    assert sorted(lists["train_val"]) == sorted(lists["train"] + lists["val"])
    assert record["counts"]["files"] == len(lists["all"]) == 2 * record["counts"]["clips"]  # and their mirrors
    assert "tokens none" in " ".join(said) or record["tokens"].startswith("spaCy")


def test_every_clip_is_canonical_on_humanml3ds_skeleton_and_its_features_give_back_its_joints(exported):
    out, record, _ = exported
    names = (out / "all.txt").read_text().split()
    assert names and len(names) == record["counts"]["files"]
    for name in names:
        joints = np.load(out / "joints" / f"{name}.npy")
        vecs = np.load(out / "new_joint_vecs" / f"{name}.npy")
        recovered = np.load(out / "new_joints" / f"{name}.npy")
        assert joints.shape[1:] == (22, 3) and vecs.shape == (len(joints) - 1, 263) and recovered.shape == (len(vecs), 22, 3)
        assert clips.LEAST_ROWS <= len(vecs) <= clips.MOST_ROWS and np.isfinite(vecs).all()
        np.testing.assert_allclose(humanml3d.bone_lengths(recovered), np.broadcast_to(
            humanml3d.BONE_LENGTHS, (len(recovered), 22)), atol=1e-4)
        assert abs(recovered[:, list(humanml3d.FEET), 1].min()) < 1e-4  # the floor at y = 0
        np.testing.assert_allclose(recovered[0, 0, [0, 2]], 0, atol=1e-5)  # the first root over the origin
        np.testing.assert_allclose(humanml3d.facing(recovered[:1])[0], [0, 0, 1], atol=1e-4)  # facing +Z
        # the raw joints, put on HumanML3D's skeleton, are what the features give back, within 1 mm
        expected = humanml3d.canonical(humanml3d.retarget(joints))[:len(vecs)]
        assert np.abs(recovered - expected).max() < 1e-3, name


def test_the_mirrored_copies_are_the_mirrored_motion_with_left_and_right_swapped_in_the_texts(exported):
    out, _, _ = exported
    for path in sorted((out / "texts").glob("M*.txt")):
        name = path.stem[1:]
        np.testing.assert_allclose(np.load(out / "joints" / f"M{name}.npy"),
                                   humanml3d.mirror(np.load(out / "joints" / f"{name}.npy")), atol=1e-6)
        assert path.read_text() == dataset.mirrored_text((out / "texts" / f"{name}.txt").read_text())


def test_the_index_and_manifest_account_for_every_frame(exported, charades_work):
    out, record, _ = exported
    shards = json.loads((charades_work / "shards" / "manifest.json").read_text())
    assert record["shards"] == {s["file"]: s["sha256"] for s in shards["shards"]}
    counts = record["counts"]
    assert counts["frames_in"] == shards["totals"]["frames_written"]
    assert counts["frames_20fps"] == counts["frames_in_clips"] + counts["frames_dropped"]
    assert counts["frames_dropped"] == sum(d["frames"] for d in record["dropped"])
    assert all(d["reason"] for d in record["dropped"])
    rows = (out / "index.csv").read_text().splitlines()
    assert rows[0].startswith("id,split,shard,sequence,video,first_source_frame,last_source_frame")
    assert len(rows) - 1 == counts["clips"] and sum(int(r.split(",")[9]) for r in rows[1:]) == counts["frames_in_clips"]


def test_a_rerun_does_no_work_and_a_fresh_export_gives_the_same_bytes(exported, charades_work, tmp_path):
    out, record, _ = exported
    before, said = _digests(out), []
    assert dataset.export(charades_work / "shards", out, say=said.append) == record
    assert said[-1].endswith("up to date (%d clips)" % record["counts"]["clips"]) and _digests(out) == before
    again = tmp_path / "again"
    dataset.export(charades_work / "shards", again, say=lambda _: None, jobs=2)  # in worker processes
    assert _digests(again) == before
    dataset.export(charades_work / "shards", again, settings=dataset.Settings(mirror=False), say=lambda _: None)
    assert not list((again / "texts").glob("M*")) and not list(again.parent.glob(".again.*"))  # replaced whole


def test_a_folder_that_is_not_an_export_is_never_replaced(charades_work, tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(PrepareError, match="not empty and not a HumanML3D export"):
        dataset.export(charades_work / "shards", tmp_path / "mine", say=lambda _: None)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_the_command_writes_the_layout(charades_work, tmp_path):
    out = tmp_path / "humanml3d"
    result = CliRunner().invoke(cli.main, ["export", "--format", "humanml3d", "--shards", str(charades_work / "shards"),
                                           "--out", str(out), "--no-mirror", "--val", "0.5"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    assert "clips" in result.output and not list((out / "texts").glob("M*"))
    for name in ("Mean.npy", "Std.npy", "train.txt", "val.txt", "test.txt", "train_val.txt", "all.txt", "index.csv",
                 "manifest.json"):
        assert (out / name).is_file(), name
    assert json.loads((out / "manifest.json").read_text())["settings"]["val"] == 0.5
    assert "SMPL body model" in json.loads((out / "manifest.json").read_text())["joints_from"]


def test_prox_exports_through_the_smplx_model(prox_work, tmp_path):
    record = dataset.export(prox_work / "shards", tmp_path / "prox", say=lambda _: None)
    assert "SMPLX body model" in record["joints_from"] and record["counts"]["clips"] > 0
