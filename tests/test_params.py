import pytest

from prepare import params


def test_defaults_from_the_stage_files():
    resolved = params.load()
    assert resolved["filter"] == {"version": 1, "tau": 1.0, "min_confidence": 0.1, "max_bad_joints": 10,
                                  "min_length": 30, "head_size_m": 0.2, "excluded_joints": ["Neck", "RHip", "LHip"]}
    assert resolved["shard"]["compression"] == "none"


def test_overrides_are_typed():
    resolved = params.load(["filter.tau=1.5", "filter.max_bad_joints=8", "shard.compression=blosc-lz4",
                            "filter.excluded_joints=Neck", "filter.head_size_m=1"])
    assert resolved["filter"]["tau"] == 1.5 and resolved["filter"]["max_bad_joints"] == 8
    assert resolved["shard"]["compression"] == "blosc-lz4" and resolved["filter"]["excluded_joints"] == ["Neck"]
    assert resolved["filter"]["head_size_m"] == 1.0 and isinstance(resolved["filter"]["head_size_m"], float)


@pytest.mark.parametrize("text, problem", [("tau=1", "expected stage.key=value"), ("nope.tau=1", "unknown stage"),
                                           ("filter.version=2", "unknown parameter"),
                                           ("filter.min_length=1.5", "must be int")])
def test_bad_overrides(text, problem):
    with pytest.raises(ValueError, match=problem):
        params.load([text])
