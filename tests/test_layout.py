import os
from pathlib import Path

import pytest
from hypothesis import given, strategies as st

from prepare.core import layout


@pytest.mark.parametrize("name", ["S0001", "N3Office_00150_01", "a.b-c_d", "7"])
def test_plain_ids_are_safe(name):
    assert layout.safe_id(name) and layout.within("/work/extract", f"{name}.h5") == Path(f"/work/extract/{name}.h5")


@pytest.mark.parametrize("name", ["../X/S0000", "/abs/evil", "a/b", "..", ".hidden", "", "a\\b", "x\0y", "é", "a" * 201])
def test_names_that_could_leave_their_folder_are_refused(name):
    assert not layout.safe_id(name)
    with pytest.raises(ValueError, match="not a plain file name"):
        layout.within("/work/extract", name)


def test_every_shipped_layout_loads_and_names_its_inputs():
    for name in layout.DATASETS:
        found = layout.load(name)
        assert found.kind in layout.KINDS and found.body_model in ("smpl", "smplx")
        assert not any(".." in Path(t).parts for t in (found.keypoints, found.fits, found.motion))
        if found.kind != "amass":  # mocap has no keypoints, and one motion file per BABEL sequence
            assert "{id}" in found.keypoints and found.fits_format in layout.FITS_FORMATS


@given(st.from_regex(layout.SAFE_ID, fullmatch=True), st.sampled_from(["/raw", "/data/My RAW/x.y", "/a/./b/"]))
def test_a_layouts_file_relative_to_raw_is_os_relpath_of_its_path(video_id, raw):
    for name in layout.DATASETS:
        found = layout.load(name)
        for template in (found.videos, found.color, found.keypoints, found.fits, "a/./b/../{id}/c/", "{id}"):
            if template:
                joined = os.path.join(raw, template.format(id=video_id))
                assert found.relative(template, id=video_id) == os.path.relpath(joined, raw)


def test_a_layout_whose_files_are_not_relative_to_raw_is_refused_naming_the_field(tmp_path):
    shipped = (layout.MANIFESTS / "charades.toml").read_text()
    (tmp_path / "elsewhere.toml").write_text(shipped.replace('keypoints = "', 'keypoints = "/data/', 1))
    with pytest.raises(layout.PrepareError, match=r"elsewhere.toml: bad layout \(keypoints '/data/.*' is not relative"):
        layout.load("elsewhere", tmp_path)


def test_the_longest_id_leaves_room_for_every_file_named_after_it():
    longest = "a" * layout.ID_CHARACTERS
    assert layout.safe_id(longest) and not layout.safe_id(longest + "a")
    for suffix in (".h5", ".html"):  # extract's file and the report's page
        assert layout.within("/work/extract", longest + suffix).name == longest + suffix
