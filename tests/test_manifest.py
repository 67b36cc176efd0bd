import json
import os
from pathlib import Path

import jsonschema
import pytest

from prepare.core import manifest

SCHEMAS = Path(__file__).resolve().parent.parent / "manifests" / "schemas"


def schema(name):
    return json.loads((SCHEMAS / f"{name}.schema.json").read_text())


@pytest.mark.parametrize("stage", ["index", "extract", "filter", "shards", "reports"])
def test_stage_manifests_follow_their_schema(charades_work, prox_work, stage):
    for work in (charades_work, prox_work):
        jsonschema.validate(manifest.read_json(work / stage / manifest.MANIFEST), schema("stage-manifest"))


def test_shard_manifest_follows_its_schema(charades_work, prox_work):
    for work in (charades_work, prox_work):
        jsonschema.validate(manifest.read_json(work / "shards" / "manifest.json"), schema("shards-manifest"))


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.txt"
    with pytest.raises(RuntimeError):
        with manifest.atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    manifest.write_text(target, "whole")
    umask = os.umask(0)
    os.umask(umask)
    assert target.read_text() == "whole" and target.stat().st_mode & 0o777 == 0o666 & ~umask


def test_fingerprints_follow_content_stamps(tmp_path):
    (tmp_path / "a.json").write_text("1")
    before = manifest.folder_stamp(tmp_path)
    assert manifest.folder_stamp(tmp_path) == before
    (tmp_path / "a.json").write_text("22")  # rewritten in place, as a rerun of OpenPose would
    assert manifest.folder_stamp(tmp_path) != before
    assert manifest.folder_stamp(tmp_path / "missing") is None and manifest.file_stamp(tmp_path / "x") is None
    assert manifest.digest({"a": 1, "b": 2}) == manifest.digest({"b": 2, "a": 1})


def test_publish_switches_generations_atomically_and_keeps_the_one_being_read(tmp_path):
    link = tmp_path / "shards"
    link.mkdir()  # a plain folder, as older versions wrote it
    (link / "manifest.json").write_text("first")
    made = []
    for text in ("second", "third", "fourth"):
        new = tmp_path / f".shards.{text}.partial"
        new.mkdir()
        (new / "manifest.json").write_text(text)
        reading = link.resolve()  # a reader in the middle of the folder when the switch happens
        made.append(manifest.publish(new, link))
        assert (reading / "manifest.json").exists() and (link / "manifest.json").read_text() == text
        assert link.is_symlink() and link.resolve() == made[-1] and not new.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".shards.3", ".shards.4", "shards"]
    assert (tmp_path / ".shards.3" / "manifest.json").read_text() == "third"


def test_publish_keeps_the_generation_being_read_when_work_is_a_relative_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    link = Path("work") / "shards"  # as `make prepare WORK=build/sample` gives it
    link.parent.mkdir()
    made = []
    for text in ("first", "second", "third"):
        new = link.parent / f".shards.{text}.partial"
        new.mkdir()
        (new / "manifest.json").write_text(text)
        reading = link.resolve() if link.exists() else None
        made.append(manifest.publish(new, link))
        assert reading is None or (reading / "manifest.json").exists()  # the generation being read stays
    assert sorted(p.name for p in link.parent.iterdir()) == [".shards.2", ".shards.3", "shards"]


def test_csv_cells_a_spreadsheet_would_run_are_text_and_read_back_exactly():
    import csv
    import io

    cells = ["=1+2", "+A1", "-2+3", "@SUM(A1)", "\tx", "\rx", "=cmd|' /C calc'!A0", "'quoted", "-1.5", "+3", "1e-3",
             "plain", "", 7, -2.5]
    text = io.StringIO()
    manifest.csv_writer(text).writerows([["id"], *[[c] for c in cells]])
    raw = [row[0] for row in csv.reader(io.StringIO(text.getvalue(), newline=""))][1:]  # as a spreadsheet sees them
    # a formula (or a leading ') gets a leading '; numbers and plain text stay as they are
    assert raw[:8] == ["'" + str(c) for c in cells[:8]]
    assert raw[8:] == ["-1.5", "+3", "1e-3", "plain", "", "7", "-2.5"]
    back = list(manifest.csv_rows(io.StringIO(text.getvalue(), newline="")))
    assert [r["id"] for r in back] == [str(c) for c in cells]
