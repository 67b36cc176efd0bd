"""The filtered-frame report: its numbers, its files, its overlays, why frames were dropped, and that a
browser opens it."""

import csv
import io
import re
import shutil
import subprocess
from importlib import resources

import cv2
import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from markupsafe import escape

from prepare import __version__, cli
from prepare.core import layout, manifest
from prepare.outputs import overlay, pages
from prepare.rules import quality, reasons
from prepare.formats import charades
from prepare.pipeline import run

from conftest import make_context


def referenced(page):
    return re.findall(r'(?:src|href)="([^"#]+)"', page.read_text())


def read(path):
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def dropped_runs(work, video):
    """(reason, rule, first, last) of a video's runs in frames.csv."""
    return [(r["reason"], r["rule"], int(r["start"]), int(r["end"]) - 1)
            for r in read(work / "filter" / "frames.csv") if r["video"] == video]


def run_rows(page):
    """The dropped-run table of a video page: (first, last, reason, part of the rule, overlay cell)."""
    return [(int(a), int(b or a), reason, part, cell) for a, b, reason, part, cell in re.findall(
        r'<tr class="run" data-reason="\w+"><td class="nowrap">(\d+)(?:–(\d+))?</td>.*?<code>(\w+)</code></td>'
        r'<td>([^<]*)</td>\n<td>.*?</td>\n<td>(.*?)</td></tr>', page.read_text(), re.S)]


def test_report_numbers_equal_the_shard_manifest(charades_work):
    page = (charades_work / "reports" / "index.html").read_text()
    totals = manifest.read_json(charades_work / "shards" / "manifest.json")["totals"]
    cell = lambda name: int(re.search(rf'id="{name}">([\d,]+)<', page)[1].replace(",", ""))  # noqa: E731
    for key in ("videos", "videos_rejected", "frames_in", "frames_kept", "sequences", "actions"):
        assert cell(key) == totals[key], key
    for reason in quality.REASONS:
        assert cell(f"dropped_{reason}") == totals["frames_dropped"][reason], reason


def test_every_file_the_pages_reference_exists(charades_work):
    reports = charades_work / "reports"
    pages = [reports / "index.html", *(reports / "videos").glob("*.html")]
    assert len(pages) == 8
    for page in pages:
        for target in referenced(page):
            assert (page.parent / target).exists(), f"{page.name} -> {target}"
    assert "S0005.mp4: OpenCV cannot open" in (reports / "index.html").read_text()  # rejected, with its message
    tables = ["../filter/videos.csv", "../filter/frames.csv", "../shards/sequences.csv"]  # linked, not copied
    assert [t for t in referenced(reports / "index.html") if t.endswith(".csv")] == tables
    assert not list(reports.glob("*.csv"))


def _overlay(work, video, frame):
    with h5py.File(work / "extract" / f"{video}.h5") as f:
        keypoints, projected, ppm = f["keypoints"][frame], f["projected"][frame], f["pixels_per_metre"][frame]
    image = cv2.imread(str(work / "reports" / "videos" / video / f"frame-{frame:06d}.png"))
    return image, keypoints, projected, ppm * 0.2


def _pixel(image, point):
    return tuple(int(v) for v in image[int(round(point[1])), int(round(point[0]))])


def test_drift_overlay_shows_the_point_sets_apart(charades_work):
    shown = sorted((charades_work / "reports" / "videos" / "S0001").glob("frame-*.png"))
    drift = [int(p.stem[6:]) for p in shown if 120 <= int(p.stem[6:]) < 165]
    assert drift, "an overlay of a planted drift frame"
    image, keypoints, projected, head = _overlay(charades_work, "S0001", drift[0])
    joints = quality.FilterParams().compared()
    assert np.median(np.linalg.norm(projected[joints] - keypoints[joints, :2], axis=1)) > 2 * head
    for j in joints:
        assert _pixel(image, projected[j]) == overlay.PROJECTED
        if np.linalg.norm(projected - keypoints[j, :2], axis=1).min() > 2 * overlay.RADIUS + 1:
            assert _pixel(image, keypoints[j]) == overlay.OBSERVED


def test_kept_overlay_shows_the_point_sets_together(charades_work):
    image, keypoints, projected, head = _overlay(charades_work, "S0001", 61)  # mid-frame of S0001_0
    joints = quality.FilterParams().compared()
    assert np.linalg.norm(projected[joints] - keypoints[joints, :2], axis=1).max() < 0.5 * head
    for j in joints:
        assert _pixel(image, projected[j]) == overlay.PROJECTED


def test_an_overlay_marks_the_keypoints_too_unsure_to_compare():
    """A keypoint below min_confidence is not compared: it is drawn as an orange cross, not as a green dot
    that would make a low-confidence frame look perfect; one OpenPose did not find (confidence 0) is not drawn."""
    keypoints = np.array([[20.0 + 15 * j, 40.0, 0.9] for j in range(25)], np.float32)
    keypoints[3, 2], keypoints[5, 2] = 0.05, 0.0
    projected = np.full((25, 2), np.nan, np.float32)
    drawn = overlay.draw(np.zeros((80, 400, 3), np.uint8), keypoints, projected, min_confidence=0.1)
    assert _pixel(drawn, keypoints[0]) == overlay.OBSERVED
    assert _pixel(drawn, keypoints[3]) == overlay.UNSURE
    below = np.array([0, 2, 0])  # inside a dot's radius, off the limb lines (all at y = 40)
    assert _pixel(drawn, keypoints[0] + below) == overlay.OBSERVED and _pixel(drawn, keypoints[5] + below) == (0, 0, 0)
    # drawn over a projected joint at the same place, the cross shows, wider than the joint's dot
    projected[3] = keypoints[3, :2]
    drawn = overlay.draw(np.zeros((80, 400, 3), np.uint8), keypoints, projected, min_confidence=0.1)
    assert _pixel(drawn, keypoints[3]) == overlay.UNSURE
    arm = (overlay.RADIUS + 2) / np.sqrt(2)  # along a diagonal of the cross, outside the dot
    assert _pixel(drawn, keypoints[3] + np.array([arm, arm, 0])) == overlay.UNSURE


def test_prox_report_draws_on_the_mirrored_colour_frames(prox_work):
    video = "N3Office_00150_01"
    shown = sorted((prox_work / "reports" / "videos" / video).glob("frame-*.png"))
    assert any(100 <= int(p.stem[6:]) < 140 for p in shown)  # the planted drift
    last = read(prox_work / "filter" / "selection.csv")[-1]
    kept = (int(last["start"]) + int(last["end"])) // 2  # the middle of the last kept segment
    image, keypoints, projected, head = _overlay(prox_work, last["video"], kept)
    assert image.shape == (216, 384, 3)
    for j in quality.FilterParams().compared():
        assert _pixel(image, projected[j]) == overlay.PROJECTED
        assert np.linalg.norm(projected[j] - keypoints[j, :2]) < 0.5 * head


def test_report_reruns_only_when_upstream_changes(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work)
    assert run(make_context(work), "report").skipped
    assert not run(make_context(work, ["report.overlays=1"]), "report").skipped
    assert len(list((work / "reports" / "videos" / "S0001").glob("frame-*.png"))) == 1 + 2


@pytest.mark.skipif(shutil.which("chromium") is None,
                    reason="Chromium is not installed (Debian package chromium); no screenshot taken")
def test_headless_chromium_opens_the_report(charades_work, tmp_path):
    shot = tmp_path / "report.png"
    done = subprocess.run(
        ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,2000", "--enable-logging=stderr",
         f"--screenshot={shot}", (charades_work / "reports" / "index.html").as_uri()],
        capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "Failed to load resource" not in done.stderr and "Uncaught" not in done.stderr
    image = cv2.imread(str(shot))
    assert image.shape[:2] == (2000, 1200) and image.std() > 10  # a page was drawn, not a blank
    for page, shown in [("index.html", "7 of 7 videos shown"), ("videos/S0001.html", "Dropped runs")]:
        done = subprocess.run(
            ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-sync",
             "--disable-background-networking", "--disable-component-update", f"--user-data-dir={tmp_path / 'profile'}",
             "--enable-logging=stderr", "--dump-dom", (charades_work / "reports" / page).as_uri()],
            capture_output=True, text=True, timeout=120)
        assert done.returncode == 0 and "Uncaught" not in done.stderr, done.stderr[-2000:]
        assert shown in done.stdout  # the index's script ran: it counts the rows its filters show


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Chromium is not installed (Debian package chromium)")
def test_the_videos_table_fits_a_1280_pixel_window(charades_work, tmp_path):
    """Laid out by Chromium in a window 1280 pixels wide, the index's videos table needs no horizontal scrollbar."""
    page = (charades_work / "reports" / "index.html").read_text()
    measure = ('<script>const box = document.querySelector("#video-table").parentElement;'
               'document.title = "width " + box.scrollWidth + " of " + box.clientWidth;</script>')
    copy = charades_work / "reports" / "measured-index.html"  # beside the page: its links and styles resolve
    copy.write_text(page.replace("</body>", measure + "</body>"))
    try:
        done = subprocess.run(
            ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-sync",
             "--disable-background-networking", "--disable-component-update", f"--user-data-dir={tmp_path / 'profile'}",
             "--window-size=1280,900", "--dump-dom", copy.as_uri()], capture_output=True, text=True, timeout=120)
    finally:
        copy.unlink()
    found = re.search(r"<title>width (\d+) of (\d+)</title>", done.stdout)
    assert found, done.stderr[-2000:]
    needed, shown = map(int, found.groups())
    assert 1000 < shown <= 1280 and needed <= shown


def test_the_coverage_plot_writes_each_class_name_whole_and_apart(tmp_path, monkeypatch):
    """The 30 longest Charades class names: each label is the code and the whole name (on two lines where it
    is long), inside the figure, and no two labels overlap."""
    names = charades.read_code_file(resources.files("prepare.data").joinpath("Charades_v1_classes.txt"))
    longest = sorted(names, key=lambda c: -len(names[c]))[:30]
    shown = {}
    monkeypatch.setattr(pages, "_save", lambda fig, path: shown.update(fig=fig))
    pages.coverage({c: 1000 - i for i, c in enumerate(longest)}, {c: 500 for c in longest}, names, tmp_path / "c.png")
    fig = shown["fig"]
    fig.canvas.draw()
    labels = fig.axes[0].get_yticklabels()
    assert [" ".join(t.get_text().split()) for t in labels] == [f"{c} {' '.join(names[c].split())}" for c in longest]
    boxes = [t.get_window_extent() for t in labels]
    whole = fig.bbox
    assert all(b.x0 >= whole.x0 and b.x1 <= whole.x1 and b.y0 >= whole.y0 and b.y1 <= whole.y1 for b in boxes)
    assert not any(a.overlaps(b) for a, b in zip(boxes, boxes[1:]))


def test_a_class_name_with_dollar_signs_is_drawn_as_written(tmp_path, monkeypatch):
    names = {"c001": r"Holding $\frac{$ a book", "c002": "Paying $5 and $6"}  # not formulas: the data's words
    shown = {}
    monkeypatch.setattr(pages, "_save", lambda fig, path: shown.update(fig=fig))
    pages.coverage({"c001": 10, "c002": 5}, {"c001": 5, "c002": 1}, names, tmp_path / "c.png")
    fig = shown["fig"]
    fig.canvas.draw()  # a formula parser would stop here ("Expected \frac{num}{den}")
    assert [t.get_text() for t in fig.axes[0].get_yticklabels()] == [f"{c} {names[c]}" for c in names]


@pytest.fixture(scope="module")
def edited_work(charades_work, tmp_path_factory):
    """The Charades sample's work folder with hostile text in its tables and a run whose rule part is both,
    and the report made again from them."""
    work = tmp_path_factory.mktemp("edited") / "work"
    shutil.copytree(charades_work, work)
    hostile = '<img src=x onerror="alert(1)">&S0005'

    def edit(path, change):
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            columns, rows = reader.fieldnames, [change(r) or r for r in reader]
        with open(path, "w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, columns, lineterminator="\n")
            writer.writeheader()
            writer.writerows(rows)

    def rename(key):
        return lambda row: row.update({key: hostile}) if row[key] == "S0005" else None

    absolute = f"{manifest.read_manifest(work / 'index')['raw']}/Charades_v1_480/S0005.mp4: OpenCV cannot open it"

    edit(work / "index" / "videos.csv", rename("id"))
    edit(work / "index" / "classes.csv",
         lambda row: row.update(name="Someone \u202eis sneezing\u2066") if row["code"] == "c153" else None)
    edit(work / "filter" / "videos.csv", lambda row: row.update(message=absolute) if row["video"] == "S0005" else None)
    edit(work / "filter" / "videos.csv", rename("video"))
    edit(work / "filter" / "frames.csv", rename("video"))
    edit(work / "filter" / "videos.csv",
         lambda row: row.update(message="<script>alert('gone')</script> & more") if row["video"] == "S0006" else None)
    edit(work / "filter" / "frames.csv",
         lambda row: row.update(rule="both") if row["video"] == "S0001" and row["start"] == "122" else None)
    run(make_context(work, force=True), "report")
    return work


def test_hostile_video_ids_and_messages_are_escaped(edited_work):
    index = (edited_work / "reports" / "index.html").read_text()
    assert "<img src=x" not in index and str(escape('<img src=x onerror="alert(1)">&S0005')) in index
    page = (edited_work / "reports" / "videos" / "S0006.html").read_text()
    assert "<script>alert" not in page and "&lt;script&gt;alert(&#39;gone&#39;)&lt;/script&gt; &amp; more" in page
    assert not any("img" in p.name for p in (edited_work / "reports" / "videos").iterdir())  # no page for that id
    pages = [edited_work / "reports" / "index.html", *(edited_work / "reports" / "videos").glob("*.html")]
    assert not any(c in p.read_text() for p in pages for c in "\u202e\u2066")  # reordering characters are named
    assert "Someone &lt;U+202E&gt;is sneezing&lt;U+2066&gt;" in (edited_work / "reports" / "videos" / "S0001.html").read_text()


def test_each_deviation_run_says_which_part_of_the_rule_fired(charades_work, edited_work):
    for work in (charades_work, edited_work):
        page = work / "reports" / "videos" / "S0001.html"
        expected = [(a, b, reason, reasons.RULE_PARTS.get(rule, "")) for reason, rule, a, b in dropped_runs(work, "S0001")]
        assert [row[:4] for row in run_rows(page)] == expected
        text = page.read_text()
        for a, b, reason, part, cell in run_rows(page):
            if part:  # the timeline band and the overlay's caption name the part too
                frames = f"frames {a}–{b} ({b - a + 1} frames)"
                assert f"<title>{frames}: deviation ({part})</title>" in text
                assert "href=" not in cell or f"{frames} dropped: deviation ({part}). Frame" in text
    parts = {rule for reason, rule, _, _ in dropped_runs(charades_work, "S0001") if reason == "deviation"}
    assert parts == {"deviation", "confidence"}  # the sample's two planted kinds
    text = (charades_work / "reports" / "videos" / "S0001.html").read_text()
    assert "frames 200–235 (36 frames) dropped: deviation (low confidence). Frame" in text
    assert "<td>deviation above τ and low confidence</td>" in (edited_work / "reports" / "videos" / "S0001.html").read_text()
    index = (edited_work / "reports" / "index.html").read_text()
    frames = read(edited_work / "filter" / "frames.csv")
    for rule in reasons.RULE_PARTS:
        count = sum(int(r["frames"]) for r in frames if r["reason"] == "deviation" and r["rule"] == rule)
        assert re.search(rf'id="dropped_deviation_{rule}">([\d,]+)<', index)[1] == f"{count:,}"


def _runs_and_overlays(work):
    for page in sorted((work / "reports" / "videos").glob("*.html")):
        text = page.read_text()
        figures = set(re.findall(r'<figure id="(frame-\d+)"><img class="frame" src="([^"]+)"', text))
        yield page, run_rows(page), dict(figures), text


def test_every_dropped_run_has_an_overlay_or_is_counted_as_left_out(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work)
    left = 0
    for page, rows, figures, text in _runs_and_overlays(charades_work):
        assert len(rows) == len(dropped_runs(charades_work, page.stem))
        anchors = [re.search(r'href="#(frame-\d+)"', cell) for *_, cell in rows]
        for anchor in filter(None, anchors):
            assert (page.parent / figures[anchor[1]]).exists()
        missing = anchors.count(None)
        left += missing
        if missing and "the video was not read" not in text:
            assert f"{missing} of the {len(rows)} dropped runs have no overlay on this page" in text
        for (a, b, *_), anchor in zip(rows, anchors):
            assert anchor is None or a <= int(anchor[1][6:]) <= b  # the overlay shows a frame of its own run
    assert left > 0  # the sample has more runs than the default cap on some page
    run(make_context(work, ["report.overlays=100"]), "report")
    for page, rows, figures, text in _runs_and_overlays(work):
        if "the video was not read" not in text:
            assert all("href=" in cell for *_, cell in rows), page.name
            assert "have no overlay on this page" not in text


def test_previous_next_and_next_with_reason_links_resolve(charades_work):
    videos = charades_work / "reports" / "videos"
    counts = {r["video"]: r for r in read(charades_work / "filter" / "videos.csv")}
    pages = sorted(videos.glob("*.html"))
    first = [p for p in pages if 'rel="prev"' not in p.read_text()]
    assert len(first) == 1
    order, page = [], first[0]
    while page:  # following "next" visits every page once
        order.append(page.stem)
        found = re.search(r'<a href="([^"]+)" rel="next">', page.read_text())
        page = videos / found[1] if found else None
        assert page is None or page.exists()
    assert sorted(order) == [p.stem for p in pages]
    for i, video in enumerate(order):
        text = (videos / f"{video}.html").read_text()
        if i:
            assert f'<a href="{order[i - 1]}.html" rel="prev">' in text
        for target, reason in re.findall(r'<a href="([^"]+)\.html" class="next-with" data-reason="(\w+)"', text):
            later = [v for v in order[i + 1:] if int(counts[v][reason])]
            assert (videos / f"{target}.html").exists() and target == later[0]
    assert 'data-reason="short_segment">next video with short_segment → S0002' in (videos / "S0001.html").read_text()


def test_a_video_without_a_fit_says_so_with_a_keypoint_only_frame(charades_work):
    page = (charades_work / "reports" / "videos" / "S0006.html").read_text()  # every frame no_fit
    assert "No frame of this video has a body fit" in page and "<svg" not in page
    assert "Keypoints only: no fit for this frame." in page
    [shown] = (charades_work / "reports" / "videos" / "S0006").glob("frame-*.png")
    image = cv2.imread(str(shown))
    colours = {tuple(int(v) for v in p) for p in image.reshape(-1, 3)}
    assert overlay.OBSERVED in colours and overlay.PROJECTED not in colours
    assert "<svg" in (charades_work / "reports" / "videos" / "S0001.html").read_text()  # a fitted video has its timeline


def test_an_empty_video_is_not_shown_as_ok(charades_work):
    assert {r["video"]: r["status"] for r in read(charades_work / "filter" / "videos.csv")}["S0006"] == "empty"
    index = (charades_work / "reports" / "index.html").read_text()
    row = re.search(r'<tr data-split="\w+" data-status="([\w-]+)"[^>]*>\n<td><a href="videos/S0006.html">.*?</tr>',
                    index, re.S)
    assert row[1] == "not-ok" and '<td class="bad">empty</td>' in row[0]
    counts = {r["video"]: r for r in read(charades_work / "filter" / "videos.csv")}["S0006"]
    assert f'<td>S0006</td><td class="bad">empty: read, but no frame was kept</td><td>all {int(counts["frames"])} ' \
           f'frames dropped: {int(counts["no_fit"])} no_fit</td>' in index  # among the videos not ok, with why
    assert "empty: read, but no frame was kept" in (charades_work / "reports" / "videos" / "S0006.html").read_text()


def test_reason_definitions_on_the_pages_and_in_inspect(charades_work):
    rule = quality.FilterParams.from_params(manifest.read_manifest(charades_work / "filter")["parameters"])
    definitions = reasons.definitions(rule)
    assert "τ = 1 head sizes" in definitions["deviation"] and "30 frames" in definitions["short_segment"]
    index = (charades_work / "reports" / "index.html").read_text()
    pages = list((charades_work / "reports" / "videos").glob("*.html"))
    for code, text in definitions.items():
        assert str(escape(text)) in index, code
        for page in pages:
            assert str(escape(text)) in page.read_text(), (page.name, code)
    runner = CliRunner()
    output = runner.invoke(cli.main, ["inspect", "--work", str(charades_work)], catch_exceptions=False).output
    dropped = manifest.read_json(charades_work / "shards" / "manifest.json")["totals"]["frames_dropped"]
    assert all((f"{code:<14}  {text}" in output) == bool(dropped[code]) for code, text in definitions.items())
    output = runner.invoke(cli.main, ["inspect", "--work", str(charades_work), "S0001"], catch_exceptions=False).output
    assert f"deviation      {definitions['deviation']}" in output and definitions["no_fit"] not in output
    assert "frames 200–235 (36 frames)  deviation (low confidence)" in output


def test_inspect_frames_lists_each_dropped_frame_of_one_video(charades_work):
    runner = CliRunner()
    output = runner.invoke(cli.main, ["inspect", "--work", str(charades_work), "S0002", "--frames"],
                           catch_exceptions=False).output
    listed = [line for line in output.splitlines() if line.startswith("  frame ") and " head " in line]
    row = next(r for r in read(charades_work / "filter" / "videos.csv") if r["video"] == "S0002")
    assert len(listed) == int(row["frames"]) - int(row["kept"])  # every dropped frame, one line each
    assert [int(line.split()[1]) for line in listed] == sorted(
        f for r in read(charades_work / "filter" / "frames.csv") if r["video"] == "S0002"
        for f in range(int(r["start"]), int(r["end"])))
    assert any(line.startswith("  frame     48  no_keypoints") and "S0002_000000000048_keypoints.json: not valid JSON"
               in line for line in listed)
    rejected = runner.invoke(cli.main, ["inspect", "--work", str(charades_work), "S0005", "--frames"],
                             catch_exceptions=False).output
    assert "dropped frames: the video was not judged (see its run above)" in rejected
    alone = runner.invoke(cli.main, ["inspect", "--work", str(charades_work), "--frames"], catch_exceptions=False)
    assert alone.exit_code == 2 and "--frames lists one video's frames: give its VIDEO_ID" in alone.output


def test_paths_are_shown_relative_to_raw(edited_work):
    index = (edited_work / "reports" / "index.html").read_text()
    raw = manifest.read_manifest(edited_work / "index")["raw"]
    assert raw not in index and "<td>Charades_v1_480/S0005.mp4: OpenCV cannot open it</td>" in index


def test_the_header_and_the_values_are_for_people(charades_work, charades_raw):
    index = (charades_work / "reports" / "index.html").read_text()
    fingerprint = manifest.read_manifest(charades_work / "reports")["fingerprint"]
    header = re.search(r'<p class="header">(.*?)</p>', index, re.S)[1]
    assert re.search(r"Made \d{4}-\d\d-\d\d \d\d:\d\d UTC by <code>", header)
    assert f"prepare {__version__}" in header and fingerprint in header
    assert "<td>excluded_joints</td><td>Neck, RHip, LHip</td>" in index and "[&#39;Neck" not in index
    assert "<td>c144 Fixing their hair</td>" in index  # the class name beside its code
    assert str(charades_raw) not in index and "Charades_v1_480/S0005.mp4: OpenCV cannot open" in index
    assert "c097 Walking through a doorway: frames 5–80 (76 frames)" in (charades_work / "reports" / "videos" / "S0001.html").read_text()


def test_a_forced_rerun_writes_the_same_pages_but_the_header(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work)
    run(make_context(work, force=True), "report")
    strip = lambda text: re.sub(r'<p class="header">.*?</p>', "", text, flags=re.S)  # noqa: E731
    for page in (charades_work / "reports").rglob("*"):
        again = work / "reports" / page.relative_to(charades_work / "reports")
        if page.suffix == ".html":
            assert strip(page.read_text()) == strip(again.read_text()), page.name
        elif page.suffix == ".png" and page.parent.name != "reports":
            assert page.read_bytes() == again.read_bytes(), page.name


def test_runs_split_where_a_frame_is_not_the_next_or_its_reason_or_rule_changes():
    frames = [3, 4, 5, 6, 9, 10, 11, 12, 13]
    reason = ["deviation"] * 5 + ["no_fit"] * 4
    rule = ["deviation", "deviation", "deviation", "confidence", "deviation", "", "", "", ""]
    detail = ["x", "y", "x", "z", "w", "", "", "", ""]
    median = [1.5, 2.5, 2, 0.5, 3] + [np.nan] * 4
    found = [(r.video, r.reason, r.rule, r.start, r.end, r.shown, r.detail, r.varies)
             for r in reasons.runs_of("A", frames, reason, rule, detail, median)]
    assert found == [("A", "deviation", "deviation", 3, 6, 4, "y", True), ("A", "deviation", "confidence", 6, 7, 6, "z", False),
                     ("A", "deviation", "deviation", 9, 10, 9, "w", False), ("A", "no_fit", "", 10, 14, 11, "", False)]
    assert reasons.runs_of("A", [], [], [], [], []) == []


def test_a_run_reads_back_from_its_row():
    run_ = reasons.Run("A,1", "deviation", "both", 3, 9, 5, 2.25, 'say "why", twice', True)
    text = io.StringIO()
    csv.writer(text).writerows([reasons.RUN_COLUMNS, run_.row()])
    row, = csv.DictReader(io.StringIO(text.getvalue()))
    assert reasons.Run.from_row(row) == run_ and row["frames"] == "6"
    plain = reasons.Run("B", "no_fit", "", 0, 4, 1)
    back = reasons.Run.from_row(dict(zip(reasons.RUN_COLUMNS, map(str, plain.row()))))
    assert np.isnan(back.worst) and (back.video, back.start, back.end, back.shown, back.detail, back.varies) == \
        ("B", 0, 4, 1, "", False)


def test_the_timeline_draws_each_frame_where_it_lies_and_breaks_where_it_has_no_deviation():
    tau, joints = 1.0, 8
    median = np.array([0.5, np.nan, 1.0, 2.0, 0.0])  # frame 1 has no deviation to draw
    bad = np.array([0, 3, 8, 8, 1])
    geometry = pages.timeline(median, bad, [], tau, 4, joints, width=576)  # a 500-pixel plot, 100 a frame
    left, right, top, top_bottom = geometry["left"], geometry["right"], geometry["top"], geometry["top_bottom"]
    assert right - left == 500
    pieces = [[tuple(map(float, p.split(","))) for p in piece.split(" L")]
              for piece in geometry["deviation_path"].lstrip("M").split(" M")]
    assert [[x - left for x, _ in piece] for piece in pieces] == [[50.0], [250.0, 350.0, 450.0]]  # frame centres
    height = top_bottom - top  # 0 at the bottom of the upper panel; the ceiling, here 2 tau, at its top
    assert [round((top_bottom - y) / height * float(geometry["ceiling"]), 1) for piece in pieces for _, y in piece] == \
        [0.5, 1.0, 2.0, 0.0]
    steps = re.findall(r"H([0-9.]+) V([0-9.]+)", geometry["bad_path"])
    base, bottom = geometry["base"], geometry["bottom"]
    assert geometry["bad_path"].startswith(f"M{left},{bottom:.1f} ")  # frame 0: no joint bad
    assert [round(float(x) - left) for x, _ in steps] == [100, 200, 300, 400] and geometry["bad_path"].endswith(f"H{right}")
    assert [round((bottom - float(y)) / (bottom - base) * joints) for _, y in steps] == [3, 8, 8, 1]  # from frame 1 on
    assert pages.timeline(median[:1], bad[:1], [], tau, 4, joints)["bad_path"].count("H") == 1  # one frame: one step


def test_overlays_go_to_every_reason_in_turn_the_longest_runs_first():
    make = lambda reason, start, length: reasons.Run("A", reason, "", start, start + length)  # noqa: E731
    runs = [make("deviation", 0, 5), make("deviation", 10, 40), make("no_fit", 60, 3), make("deviation", 70, 20),
            make("short_segment", 100, 8)]
    assert [(r.reason, r.start) for r in pages.pick_runs(runs, 3)] == [("deviation", 10), ("no_fit", 60),
                                                                       ("short_segment", 100)]
    assert [r.start for r in pages.pick_runs(runs, 2)] == [10, 100]  # the longest runs of their reasons
    assert [r.start for r in pages.pick_runs(runs, 4)] == [10, 60, 70, 100]
    assert pages.pick_runs(runs, 0) == []


def test_parameters_and_paths_read_as_values():
    assert [pages.value_text(v) for v in (1.0, 0.25, True, ["Neck", "RHip"], [], None, 30, {"a": 1.5})] == \
        ["1", "0.25", "true", "Neck, RHip", "(none)", "(none)", "30", "a = 1.5"]
    assert layout.relative("/data/raw/v/S1.mp4: bad; /w/extract/S1.h5: old", "/data/raw/", "/w") == \
        "v/S1.mp4: bad; extract/S1.h5: old"
    nav = pages.neighbours(["a", "b", "c"], {"a": {"no_fit"}, "b": set(), "c": {"no_fit", "deviation"}})
    assert nav["a"] == {"previous": None, "next": "b", "next_with": {"no_fit": "c", "deviation": "c"}}
    assert nav["c"] == {"previous": "b", "next": None, "next_with": {}}


def test_a_sequence_flagged_by_the_rate_check_is_listed_with_its_figures(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    table = work / "shards" / "sequences.csv"
    with open(table, newline="") as f:
        rows = list(csv.DictReader(f))
    rows[2]["rate_check"] = "median joint speed 0.09 m/s, 0.33x the dataset's 0.28"
    with open(table, "w", newline="") as f:
        writer = csv.DictWriter(f, list(rows[0]), lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    assert "none flagged" in (charades_work / "reports" / "index.html").read_text()
    run(make_context(work, force=True), "report")
    page = (work / "reports" / "index.html").read_text()
    assert "none flagged" not in page and f"<td>{rows[2]['name']}</td>" in page and "0.33x the dataset" in page
