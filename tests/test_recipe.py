import json
import shutil
from pathlib import Path

import jsonschema
import pytest
from click.testing import CliRunner

from prepare import cli
from prepare.pipeline import recipe

SCHEMA = Path(__file__).resolve().parent.parent / "manifests" / "schemas" / "recipe.schema.json"


def prepare(*args):
    return CliRunner().invoke(cli.main, [str(a) for a in args], catch_exceptions=False)


def test_a_recipe_rebuilds_byte_identical_shards_and_names_a_changed_input(charades_raw, charades_work, tmp_path):
    written = tmp_path / "recipe.json"
    assert prepare("recipe", "--work", charades_work, "--out", written).exit_code == 0
    made = json.loads(written.read_text())
    jsonschema.validate(made, json.loads(SCHEMA.read_text()))
    text = written.read_text()
    assert '"pose"' not in text and '"keypoints": [' not in text  # no body parameter, no keypoint values
    assert [v["dropped"] for v in made["videos"] if v["id"] == "S0002"][0][:1] == [[40, 50, "no_keypoints", ""]]
    first = next(s for s in made["sequences"] if s["name"] == "S0002_1")
    assert (first["source_start"], first["source_end"]) == (50, 80) and first["split"] == "train"

    result = prepare("run", "--recipe", written, "--raw", charades_raw, "--work", tmp_path / "again", "--jobs", "1")
    assert result.exit_code == 0 and "the shards are byte-identical to the recipe's (2 shards)" in result.output
    assert prepare("diff", charades_work, tmp_path / "again").exit_code == 0

    raw = tmp_path / "raw"
    shutil.copytree(charades_raw, raw)
    changed = raw / "openpose" / "S0001" / "S0001_000000000033_keypoints.json"
    changed.write_text(changed.read_text().replace("0.9", "0.8", 1))
    result = prepare("run", "--recipe", written, "--raw", raw, "--work", tmp_path / "other")
    assert result.exit_code == 1 and f"S0001: {changed.relative_to(raw)}: content differs" in result.output
    assert "nothing was run" in result.output and not (tmp_path / "other").exists()


def test_diff_says_where_two_builds_differ(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    assert prepare("run", "--dataset", "charades", "--raw", json.loads((work / "index" / "_manifest.json").read_text())
                   ["raw"], "--work", work, "--no-report", "--set", "filter.tau=2").exit_code == 0
    result = prepare("diff", charades_work, work)
    assert result.exit_code == 1
    lines = result.output.splitlines()
    assert "parameter filter.tau: 1.0 -> 2.0" in lines and "shard train-00000.h5: bytes differ" in lines
    assert any(line.startswith("frames dropped as deviation: 111 -> ") for line in lines)
    assert "sequence S0001 frames 0–121 (122 frames): only in the first" in lines


def test_a_recipe_of_an_out_of_date_work_folder_is_refused(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    assert prepare("filter", "--work", work, "--set", "filter.tau=2").exit_code == 0
    result = prepare("recipe", "--work", work, "--out", tmp_path / "r.json")
    assert result.exit_code == 1 and "is out of date" in result.output and not (tmp_path / "r.json").exists()


def test_actions_carry_the_annotations_seconds_whatever_the_rate(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    assert prepare("shard", "--work", work, "--set", "shard.fps=20").exit_code == 0
    made = recipe.build(work, inputs=False)
    first = next(s for s in made["sequences"] if s["name"] == "S0004_0")
    assert first["actions"][0] == ["c150", 13, 48, 0.62, 2.4]  # frames at 20 fps, seconds as annotated


def test_a_recipe_cannot_make_the_check_read_outside_raw(charades_raw, charades_work, tmp_path):
    made = recipe.build(charades_work)
    made["inputs"]["videos"]["S0001"]["paths"]["keypoints"] = "../../../etc"
    problems = recipe.check(made, charades_raw)
    assert problems == ["S0001: ../../../etc: missing"]  # named as the recipe names it, never read


@pytest.mark.slow  # prepares a dataset
def test_a_mocap_dataset_rebuilds_from_its_recipe(tmp_path):
    raw, work = tmp_path / "raw", tmp_path / "work"
    assert prepare("sample", "--dataset", "amass", "--out", raw).exit_code == 0
    assert prepare("run", "--dataset", "amass", "--raw", raw, "--work", work, "--no-report").exit_code == 0
    assert prepare("recipe", "--work", work, "--out", tmp_path / "r.json").exit_code == 0
    result = prepare("run", "--recipe", tmp_path / "r.json", "--raw", raw, "--work", tmp_path / "again", "--no-report")
    assert result.exit_code == 0 and "byte-identical to the recipe's" in result.output


def test_a_hostile_recipe_is_refused_before_any_of_it_is_used(charades_raw, charades_work, tmp_path):
    """Recipes come from others: a path outside RAW among the checked files, a dataset that is a path, a
    video id that is a path, a table of the wrong type, a size cap raised or JSON nested too deeply is one
    line, and nothing outside RAW is read (a matching sha256 would otherwise say nothing: a content oracle)."""
    made = recipe.build(charades_work)
    passwd = "/etc/passwd"

    def crafted(change):
        hostile = json.loads(json.dumps(made))
        change(hostile)
        return hostile

    cases = {
        "outside": (crafted(lambda r: r["inputs"]["files"].update({passwd: {"bytes": 1, "sha256": "0"}})),
                    "inputs.files names '/etc/passwd', which is not a path inside RAW"),
        "dotdot": (crafted(lambda r: r["inputs"]["files"].update({"../../x": {"bytes": 1}})), "not a path inside RAW"),
        "dataset": (crafted(lambda r: r.update(dataset="../../../../elsewhere/evil")), "is not one of charades"),
        "video": (crafted(lambda r: r["inputs"]["videos"].update({"../S0001": {"paths": {}}})), "not a plain video id"),
        "types": (crafted(lambda r: r.update(parameters=["filter"])), "parameters must be a table"),
        "no inputs": (crafted(lambda r: r.pop("inputs")), "inputs must be a table"),
        "a file's fingerprint": (crafted(lambda r: r["inputs"]["files"].update({"Charades_v1_train.csv": 1})),
                                 "inputs.files.Charades_v1_train.csv: 1 is not of type 'object'"),
        "no videos": (crafted(lambda r: r.pop("videos")), "the recipe: 'videos' is a required property"),
    }
    for name, (hostile, problem) in cases.items():
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(hostile))
        result = prepare("run", "--recipe", path, "--raw", charades_raw, "--work", tmp_path / name)
        assert result.exit_code == 1 and problem in result.output and result.output.count("\n") == 1, result.output
        assert "root:" not in result.output and not (tmp_path / name).exists()
    raised = crafted(lambda r: r["parameters"]["extract"].update(max_fit_mb=10 ** 9))
    path = tmp_path / "raised.json"
    path.write_text(json.dumps(raised))
    result = prepare("run", "--recipe", path, "--raw", charades_raw, "--work", tmp_path / "raised")
    assert result.exit_code == 1 and result.output.count("\n") == 1 and not (tmp_path / "raised").exists()
    assert "parameters.extract.max_fit_mb is 1000000000, above this install's 4096: a recipe may lower a size cap, " \
           "not raise it" in result.output, result.output
    lowered = crafted(lambda r: r["parameters"]["extract"].update(max_keypoint_file_mb=1))
    assert recipe.raised_cap(lowered) is None and recipe.raised_cap(raised, ["extract.max_fit_mb=1000000000"]) is None
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    result = prepare("run", "--recipe", deep, "--raw", charades_raw, "--work", tmp_path / "deep")
    assert result.exit_code == 1 and result.output.count("\n") == 1, result.output


def test_recipes_the_schema_takes_but_that_disagree_are_one_line(charades_raw, charades_work, tmp_path):
    made = recipe.build(charades_work)
    video = next(v for v, want in made["inputs"]["videos"].items() if isinstance(want.get("keypoints"), dict))

    def crafted(change):
        hostile = json.loads(json.dumps(made))
        change(hostile)
        return hostile

    def keypoints(change):
        return crafted(lambda r: change(r["inputs"]["videos"][video]["keypoints"]))

    cases = {
        "no digests": (keypoints(lambda k: k.pop("digests")), f"{video}: openpose/{video}: the same files, but the "
                                                              "recipe gives no digest of their content to compare"),
        "file count": (keypoints(lambda k: k.update(files=k["files"] + 1)), "other files"),
        "huge fps": (crafted(lambda r: r["parameters"]["shard"].update(fps=10 ** 400)),  # the recipe named
                     "huge fps.json: parameters: shard.fps: an integer of 401 digits is too large"),
    }
    for name, (hostile, problem) in cases.items():
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(hostile))
        result = prepare("run", "--recipe", path, "--raw", charades_raw, "--work", tmp_path / name)
        assert result.exit_code in (1, 2) and problem in result.output and "Traceback" not in result.output, \
            (name, result.output)


def test_a_size_cap_raised_in_work_params_is_named_in_one_line(charades_work, tmp_path):
    import shutil

    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    quiet = prepare("status", "--work", work)
    assert "raises" not in quiet.output
    (work / "params.toml").write_text("[extract]\nmax_fit_mb = 99999\n")  # a WORK from someone else
    result = prepare("status", "--work", work)
    line = f"warning: {work / 'params.toml'} raises extract.max_fit_mb to 99999, above this install's 4096"
    assert result.output.count(line) == 1, result.output
    own = prepare("status", "--work", work, "--set", "extract.max_fit_mb=99999")  # given on the command line: the user's
    assert "raises" not in own.output


def test_a_file_name_with_a_newline_keeps_a_recipe_message_on_one_line(tmp_path):
    folder = tmp_path / "openpose" / "S0001"
    folder.mkdir(parents=True)
    (folder / "a\nb.json").write_text("{}")
    want = recipe._input(folder)
    (folder / "a\nb.json").write_text("{ }")
    line = recipe._where(folder, want, recipe._input(folder))
    assert "\n" not in line and line.endswith("a\\nb.json': content differs") and line.startswith("'")
