import pytest

from prepare.core import params
from prepare.core.errors import PrepareError
from prepare.pipeline import parameters


def test_defaults_from_the_stage_files():
    resolved = parameters()
    assert resolved["filter"] == {"version": 1, "tau": 1.0, "min_confidence": 0.1, "max_bad_joints": 10,
                                  "min_length": 30, "head_size_m": 0.2, "excluded_joints": ["Neck", "RHip", "LHip"],
                                  "max_acceleration": "", "max_jerk": "", "max_foot_skate": "", "max_joint_limits": "",
                                  "max_shape": ""}
    assert resolved["shard"]["compression"] == "none"
    assert set(resolved) == {"index", "extract", "filter", "shard", "report"}


def test_overrides_are_typed():
    resolved = parameters(["filter.tau=1.5", "filter.max_bad_joints=8", "shard.compression=blosc-lz4",
                           "filter.excluded_joints=Neck,LHip", "filter.head_size_m=1"])
    assert resolved["filter"]["tau"] == 1.5 and resolved["filter"]["max_bad_joints"] == 8
    assert resolved["shard"]["compression"] == "blosc-lz4"
    assert resolved["filter"]["excluded_joints"] == ["Neck", "LHip"]
    assert resolved["filter"]["head_size_m"] == 1.0 and isinstance(resolved["filter"]["head_size_m"], float)


@pytest.mark.parametrize("text, problem", [
    ("tau=1", "unknown stage 'tau'"), ("nope.tau=1", "unknown stage 'nope'"), ("filter.tau", "expected NAME=VALUE"),
    ("filter.version=2", "unknown parameter"), ("filter.min_length=1.5", "filter.min_length=1.5: must be an integer"),
    ("filter.tau=abc", "filter.tau=abc: must be a number"), ("filter.tau=0", "must be a number > 0"),
    ("filter.tau=-1", "must be a number > 0"), ("filter.tau=nan", "must be a finite number"),
    ("filter.tau=inf", "must be a finite number"), ("filter.head_size_m=0", "filter.head_size_m=0: must be a number > 0"),
    ("filter.min_length=0", "must be a number >= 1"), ("filter.excluded_joints=Nek", "names from Nose, Neck"),
    ("filter.min_confidence=1.5", "from 0 to 1"), ("extract.max_people=0", "extract.max_people=0: must be a number >= 1"),
    ("shard.shard_size_mb=-4", "must be a number > 0"), ("shard.compression=lzma", "one of none, blosc-lz4"),
    ("report.overlays=true", "must be an integer"), ("filter.max_bad_joints=[1]", "must be an integer"),
    ("filter.max_jerk=p101", "a dataset percentile such as p99")])
def test_bad_overrides_name_the_setting_and_what_is_allowed(text, problem):
    with pytest.raises(params.SettingError, match=problem.replace("[", r"\[")):
        parameters([text])


@pytest.mark.parametrize("text, problem", [
    ("steps=abc", "steps=abc: must be an integer"), ("d_model=abc", "d_model=abc: must be an integer"),
    ("lr=fast", "lr=fast: must be a number"), ("d_model=-4", "d_model=-4: must be a number >= 1"),
    ("latent_per=action2", "one of action"), ("stepz=3", "stepz: unknown setting"), ("model.steps=3", "unknown setting"),
    ("dropout=1", "must be a number >= 0 and < 1"), ("balanced=yes", "must be true or false")])
def test_trainer_settings_take_the_same_path(text, problem):
    with pytest.raises(params.SettingError, match=problem):
        params.load_trainer([text])


@pytest.mark.parametrize("text, guess", [
    ("model.dmodel=3", "model.d_model"), ("train.lrr=1", "train.lr"), ("stepz=3", "train.steps"),
    ("modl.kl_weight=1", "model.kl_weight"), ("model.xyz=1", None)])
def test_a_mistyped_trainer_setting_names_the_closest(text, guess):
    with pytest.raises(params.SettingError) as caught:
        params.load_trainer([text])
    assert (f"did you mean {guess}?" in str(caught.value)) if guess else "did you mean" not in str(caught.value)


@pytest.mark.parametrize("text, guess", [
    ("filter.tua=2", "filter.tau"), ("filtr.tau=2", "filter"), ("shard.compresion=gzip", "shard.compression"),
    ("filter.zzz=1", None)])
def test_a_mistyped_stage_setting_names_the_closest(text, guess):
    with pytest.raises(params.SettingError) as caught:
        params.load(("index", "extract", "filter", "shard"), [text])
    assert (f"did you mean {guess}?" in str(caught.value)) if guess else "did you mean" not in str(caught.value)


def test_trainer_settings_by_bare_or_table_name():
    tables = params.load_trainer(["steps=7", "model.d_model=64", "lr=1"], {"model": "actor"})
    assert tables["train"]["steps"] == 7 and tables["model"]["d_model"] == 64
    assert params.load_trainer(["steps=7"], {"steps": 9})["train"]["steps"] == 9  # --steps wins over --set steps
    assert tables["train"]["lr"] == 1.0 and tables["model"]["model"] == "actor"


def test_a_bad_value_in_a_stage_file_names_the_file(monkeypatch, tmp_path):
    (tmp_path / "filter.toml").write_text("version = 1\ntau = -2.0\n")
    monkeypatch.setattr(params, "STAGE_FILES", tmp_path)
    with pytest.raises(PrepareError, match=r"filter.toml: bad value filter.tau=-2.0: must be a number > 0"):
        params.load(("filter",))
    with pytest.raises(PrepareError, match=r"shard.toml: the stage's settings file is missing"):
        params.load(("shard",))


def test_a_smoothing_window_must_hold_its_polynomial():
    assert parameters(["shard.smooth_order=8"])["shard"]["smooth_order"] == 8  # no smoothing: nothing to check
    with pytest.raises(params.SettingError, match="shard.smooth_order=9: must be smaller than shard.smooth_window"):
        parameters(["shard.smooth=savgol", "shard.smooth_order=9"])


def test_motion_score_thresholds_take_numbers_percentiles_or_nothing():
    resolved = parameters(["filter.max_jerk=600", "filter.max_foot_skate=p99.5", "filter.max_shape=2.5"])["filter"]
    assert (resolved["max_jerk"], resolved["max_foot_skate"], resolved["max_shape"]) == ("600", "p99.5", "2.5")
    for bad in ("filter.max_jerk=abc", "filter.max_jerk=-3", "filter.max_jerk=p101"):
        with pytest.raises(params.SettingError, match="a dataset percentile such as p99"):
            parameters([bad])


HUGE = "1" + "0" * 400


@pytest.mark.parametrize("text", [f"shard.fps={HUGE}", f"filter.min_length={HUGE}", f"filter.tau=-{HUGE}",
                                  f"shard.fps=[{HUGE}]"])
def test_a_huge_integer_is_one_line_naming_the_setting(text):
    name = text.partition("=")[0]
    with pytest.raises(params.SettingError) as caught:
        parameters([text])
    assert str(caught.value) == f"{name}: an integer of 401 digits is too large (at most {params.LARGEST}, 2**63 - 1)"
    with pytest.raises(params.SettingError, match="401 digits is too large"):
        params.load_trainer([f"steps={HUGE}"])


def test_a_huge_integer_in_a_settings_file_names_the_file(tmp_path):
    config = tmp_path / "run.toml"
    config.write_text(f"[shard]\nfps = {HUGE}\n")
    with pytest.raises(PrepareError, match=r"run.toml: shard.fps: an integer of 401 digits is too large"):
        params.load(("shard",), config=config)


def test_a_deeply_nested_toml_is_one_line(tmp_path):
    config = tmp_path / "deep.toml"
    config.write_text("[filter]\ntau = " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(PrepareError) as caught:
        params.load(("filter",), config=config)
    assert str(caught.value).endswith("deep.toml: not valid TOML (nested too deeply)")
    with pytest.raises(params.SettingError, match="must be a number"):  # the same in --set: not a value
        parameters(["filter.tau=" + "[" * 100_000 + "]" * 100_000])
    with pytest.raises(PrepareError, match="nested too deeply"):
        params.trainer_config(config)
