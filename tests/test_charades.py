import pytest

from prepare.core.errors import PrepareError
from prepare.formats import charades

from conftest import DATA, official_csv


def test_the_whole_official_files_parse_as_released(tmp_path):
    """Counts of the release, as its files hold them: 9,848 videos, 66,500 actions, 223 videos without one,
    7 segments that start after they end, 19,623 that end past the video's length; no row is a problem."""
    videos = []
    for split in ("train", "test"):
        (tmp_path / f"{split}.csv").write_text(official_csv(split), encoding="utf-8")
        videos += charades.read_annotations(tmp_path / f"{split}.csv")
    assert len(videos) == 9848 and len({v.id for v in videos}) == 9848
    assert not [v for v in videos if v.problem]
    actions = [(v, a) for v in videos for a in v.actions]
    assert len(actions) == 66500 and sum(not v.actions for v in videos) == 223
    assert sum(a.start > a.end for _, a in actions) == 7 and sum(a.end > v.length for v, a in actions) == 19623


def test_real_train_rows():
    videos = charades.read_annotations(DATA / "Charades_v1_train.HEAD11LINES.csv")
    assert len(videos) == 10
    first = videos[0]
    assert (first.id, first.subject, first.scene, first.quality, first.relevance) == ("46GP8", "HR43", "Hallway", 6, 7)
    assert first.actions == [charades.Action("c092", 11.90, 21.20), charades.Action("c147", 0.00, 12.60)]
    assert first.length == 24.83
    assert first.objects == ["food", "stove", "window"]


def test_real_test_rows():
    videos = charades.read_annotations(DATA / "Charades_v1_test.HEAD6LINES.csv")
    assert len(videos) == 5 and all(v.length > 0 for v in videos)


def test_edge_case_rows_keep_what_was_written():
    videos = {v.id: v for v in charades.read_annotations(DATA / "Charades_v1_train.EDGECASE_ROWS.csv")}
    assert videos["0IH69"].actions == []                      # empty actions
    assert videos["FPNT1"].quality is None                    # empty quality
    assert videos["MCQO5"].relevance is None                  # empty relevance
    assert videos["5U1IT"].objects == []                      # empty objects
    assert charades.Action("c071", 18.0, 10.0) in videos["00SL4"].actions  # start > end, as written
    assert videos["MJO7C"].actions[0].end > videos["MJO7C"].length        # end past the video
    assert videos["00SL4"].script.startswith("A person is opening a closet door. The person, smiling")  # quoted


def test_ego_v0_long_decimals_and_empty_fields():
    videos = charades.read_annotations(DATA / "CharadesEgo_v0_egocentric_test.csv")
    assert len(videos) == 103 and all(v.id.endswith("EGO") for v in videos)
    assert all(v.subject == "" and v.quality is None for v in videos)
    starts = [a.start for v in videos for a in v.actions]
    assert any(round(s, 2) != s for s in starts)  # more than two decimals survive
    train = charades.read_annotations(DATA / "CharadesEgo_v0_train.HEAD4LINES.csv")
    assert len(train) == 3 and train[0].egocentric is None


def test_ego_v1_columns_round_trip(tmp_path):
    videos = [charades.Video("ABCDEEGO", 12.5, [charades.Action("c001", 0.5, 3.25)], scene="Kitchen, big",
                             egocentric=True, charades_video="ABCDE")]
    charades.write_annotations(tmp_path / "ego.csv", videos, ego=True)
    header = (tmp_path / "ego.csv").read_text().splitlines()[0].split(",")
    assert header[-2:] == ["egocentric", "charades_video"] and len(header) == 13
    back = charades.read_annotations(tmp_path / "ego.csv")[0]
    assert (back.egocentric, back.charades_video, back.scene, back.actions) == (True, "ABCDE", "Kitchen, big",
                                                                                 videos[0].actions)


def test_class_file_splits_on_the_first_space():
    from importlib import resources
    classes = charades.read_code_file(resources.files("prepare.data") / "Charades_v1_classes.txt")
    assert len(classes) == 157
    assert classes["c008"] == "Opening a door"
    assert classes["c002"] == "Taking some clothes from somewhere"
    objects = charades.read_code_file(DATA / "Charades_v1_objectclasses.txt")
    assert len(objects) == 38 and objects["o008"] == "closet/cabinet"
    assert len(charades.read_code_file(DATA / "Charades_v1_verbclasses.txt")) == 33


def test_mapping_file():
    mapping = charades.read_mapping(DATA / "Charades_v1_mapping.txt")
    assert len(mapping) == 157 and mapping["c000"] == ("o009", "v008") and mapping["c146"] == ("o000", "v000")


def test_bad_files(tmp_path):
    (tmp_path / "bad.csv").write_text("id,length\nX,1\n")
    with pytest.raises(PrepareError, match="bad.csv: missing columns"):
        charades.read_annotations(tmp_path / "bad.csv")
    with pytest.raises(PrepareError, match="malformed action segment 'c01 1 2'"):
        charades.parse_actions("c01 1 2", "row")
    with pytest.raises(PrepareError, match="file not found"):
        charades.read_annotations(tmp_path / "missing.csv")


@pytest.mark.parametrize("length", ["nan", "inf", "-5", "1e7"])
def test_a_length_that_is_not_a_duration_rejects_its_video_alone(tmp_path, length):
    header = ",".join(charades.COLUMNS)
    good = "AAAAA,S1,Kitchen,6,7,Yes,A person cooks.,stove,,c092 1.0 2.0,30.0"
    bad = f"BBBBB,S1,Kitchen,6,7,Yes,A person cooks.,stove,,c092 1.0 2.0,{length}"
    (tmp_path / "a.csv").write_text(f"{header}\n{good}\n{bad}\n")
    videos = {v.id: v for v in charades.read_annotations(tmp_path / "a.csv")}
    assert videos["AAAAA"].problem is None and videos["AAAAA"].length == 30.0
    assert videos["BBBBB"].problem == (f"line 3: video BBBBB: length {length!r} is not a duration in seconds "
                                       "(0 to 86400)") and videos["BBBBB"].length == 0.0
