import hashlib
import itertools
import os
from collections import Counter
from importlib import resources

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import gait
from prepare import sample
from prepare.formats import charades, openpose, prox
from prepare.pipeline import Context, parameters, run
from prepare.rules.segments import action_frames
from prepare.sample import actions, motion, skeleton
from prepare.outputs.shards import ShardReader


def digest_tree(root, exclude=(".mp4", ".jpg")):
    h = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.suffix not in exclude:
            h[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return h


def test_sample_is_deterministic(tmp_path):
    a = sample.write("charades-ego", tmp_path / "a", videos=3)
    b = sample.write("charades-ego", tmp_path / "b", videos=3)
    assert digest_tree(a) == digest_tree(b) and len(digest_tree(a)) > 100


def test_ego_sample_layout(tmp_path):
    raw = sample.write("charades-ego", tmp_path, videos=2)
    videos = charades.read_annotations(raw / "CharadesEgo_v1_train.csv")
    assert [v.id for v in videos] == ["S0000", "S0001EGO"] and videos[1].egocentric and videos[1].charades_video == "S0001"
    assert (raw / "CharadesEgo_v1_480" / "S0001EGO.mp4").exists()


def test_sample_is_small(charades_raw, prox_raw):
    for raw in (charades_raw, prox_raw):
        size = sum(p.stat().st_size for p in raw.rglob("*") if p.is_file())
        assert size < 12e6


def test_each_action_moves_differently():
    """A nearest-centroid classifier on joint trajectories tells the sample's actions apart."""
    rng = np.random.default_rng(0)
    features = {}
    for code in motion.CLASSES:
        clips = []
        for _ in range(4):
            pose, shift = motion.synthesise([(code, 0.0, 3.0)], 90, 30.0, rng)
            joints = skeleton.body_25(pose, shift)[15:75]
            clips.append(np.concatenate([joints.std(0).ravel(), (joints.mean(0) - joints[:, 8].mean(0)).ravel()]))
        features[code] = np.array(clips)
    centroids = {c: f[:2].mean(0) for c, f in features.items()}
    for code, f in features.items():
        for clip in f[2:]:
            assert min(centroids, key=lambda c: np.linalg.norm(clip - centroids[c])) == code


def test_default_walks_and_sits_have_their_spans_to_themselves():
    """In every default video of every dataset, a walk or a sit overlaps no other action and meets no planted
    problem, only upper-body actions follow a sit, and the body as written walks (gait.walks: a foot on the
    floor, the pelvis level, forward) and sits (gait.sits: down and staying down)."""
    found = Counter()
    for templates, seeds in ((sample.TEMPLATES, 0), (sample.PROX_TEMPLATES, 1000), (sample.AMASS_TEMPLATES, 2000)):
        source = sample._Default(templates, len(templates))
        for i, template in enumerate(templates):  # each video's motion as the sample draws it
            frames = round(template.seconds * template.fps)
            plan, pose, shift, _, _ = source.motion(i, np.random.default_rng([0, seeds + i]), frames, template.fps)
            pose[:, :3] = (sample.TURN_TO_CAMERA * Rotation.from_rotvec(pose[:, :3])).as_rotvec()
            transl = sample.TURN_TO_CAMERA.apply(shift)  # camera coordinates, as the shards
            codes = [code for code, _, _ in plan]
            if motion.SIT in codes:
                assert set(codes[codes.index(motion.SIT) + 1:]) <= set(motion.SEATED), plan
            for code, start, end in plan:
                if code not in motion.SOLO:
                    continue
                found[code] += 1
                assert not any(s < end and start < e for c, s, e in plan if c != code), plan
                assert not any(a < end and start < b for a, b in template.planted()), (plan, template.planted())
                f = gait.figures(pose, transl, *action_frames(start, end, template.fps, frames))
                assert (gait.walks(f) if code == motion.WALK else gait.sits(f)), f"{code} {start}-{end}: {f}"
    assert found[motion.WALK] >= 10 and found[motion.SIT] >= 1, found


def test_the_shards_walks_walk_on_the_floor_and_their_sits_sit(shards):
    """Every walk of the sample's shards walks (gait.walks: its pelvis level, a foot on the floor, half a metre
    or more forward) and every sit sits (gait.sits: 25 cm or more down, never back up): no span holds someone
    standing up, and no piece the filter cuts the videos into cuts one."""
    spans = gait.spans(shards)
    bad = [f"{name} {code}: {f}" for name, code, f in spans if not (gait.walks(f) if code == gait.WALK else gait.sits(f))]
    assert not bad, "\n".join(bad)
    assert Counter(code for _, code, _ in spans) == {gait.WALK: 5, gait.SIT: 1}


def test_keypoint_files_are_openpose_json(charades_raw):
    files, misnamed = openpose.list_frames(charades_raw / "openpose" / "S0001")
    assert len(files) == 250 and misnamed == [] and files[0] == "S0001_000000000000_keypoints.json"
    assert openpose.read_file(charades_raw / "openpose" / "S0001" / files[0]).shape == (1, 25, 3)


# --- the eval profile ---------------------------------------------------------------------------

def _features(pose, shift, scale=1.0):
    """Simple features of a clip's joint trajectories: the pose relative to the pelvis in each third
    of the clip, its spread and mean speed per joint, the pelvis path and height."""
    joints = skeleton.body_25(pose, shift, scale)
    rel = joints - joints[:, 8:9]
    thirds = [part.mean(0).ravel() for part in np.array_split(rel, 3)]
    speed = np.abs(np.diff(rel, axis=0)).mean(0).ravel() * 10
    return np.concatenate(thirds + [rel.std(0).ravel(), speed, joints[-1, 8] - joints[0, 8], [joints[:, 8, 1].mean()]])


def _single(code, style, rng, fps=30.0):
    length = float(rng.uniform(1.6, 2.8))
    return actions.synthesise([actions.Instance(code, 0.0, length, style)], int(length * fps), fps, rng)


def test_eval_classes_are_charades_codes():
    names = charades.read_code_file(resources.files("prepare.data").joinpath("Charades_v1_classes.txt"))
    assert len(actions.classes()) == 32 and all(names[c] == n for c, n in actions.classes().items())


def test_eval_plan_shapes_the_default_size():
    """Each class >= 100 times at the default size; 4-8 different actions per sequence; some overlap."""
    scripts = actions.plan(sample.EVAL_VIDEOS)
    counts = Counter(x.code for s in scripts for x in s.instances)
    assert len(counts) == 32 and min(counts.values()) >= 100
    overlaps = []
    for script in scripts:
        codes = [x.code for x in script.instances]
        assert 4 <= len(codes) <= 8 and len(set(codes)) == len(codes)
        assert script.instances[-1].end < script.seconds
        for a, b in zip(script.instances, script.instances[1:]):
            overlaps.append((a.end - b.start) / (a.end - a.start))
    overlaps = np.array(overlaps)
    share = np.mean(overlaps > 0)
    assert 0.25 < share < 0.55 and overlaps.max() < 0.32 and overlaps[overlaps > 0].min() > 0.08
    assert {len(s.instances) for s in scripts} == set(range(4, 9))


def test_eval_instances_vary():
    """Two instances of one class differ: in speed, amplitude, phase, asymmetry and offset pose."""
    rng = np.random.default_rng(3)
    styles = [actions.Style.sample(rng) for _ in range(200)]
    speeds, amplitudes = [s.speed for s in styles], [s.amplitude for s in styles]
    assert 0.75 <= min(speeds) < 0.8 and 1.25 < max(speeds) <= 1.3
    assert 0.7 <= min(amplitudes) < 0.75 and 1.25 < max(amplitudes) <= 1.3
    for code in actions.BY_CODE:
        clips = [actions.synthesise([actions.Instance(code, 0.0, 2.5, style)], 75, 30.0, np.random.default_rng(0))
                 for style in styles[:2]]
        a, b = (skeleton.body_25(pose, shift) for pose, shift in clips)
        assert np.linalg.norm(a - b, axis=-1).mean() > 0.02, code  # more than 2 cm apart on average


def test_eval_classes_are_separable():
    """A nearest-centroid classifier on joint-trajectory features of single-action clips, each with
    its own style and body scale, gets >= 90 % of held-out instances right."""
    rng = np.random.default_rng(1)
    train, test = 6, 5
    features = {code: np.array([_features(*_single(code, actions.Style.sample(rng), rng), rng.uniform(0.9, 1.1))
                                for _ in range(train + test)]) for code in actions.BY_CODE}
    centroids = np.array([f[:train].mean(0) for f in features.values()])
    codes = list(features)
    right = [codes[int(np.argmin(np.linalg.norm(centroids - x, axis=1)))] == code
             for code, f in features.items() for x in f[train:]]
    assert np.mean(right) >= 0.9


@pytest.mark.slow  # prepares a dataset
def test_eval_profile_is_deterministic(tmp_path):
    """Same bytes twice (videos and images included), whatever the number of jobs; the seed matters."""
    a = sample.write("charades", tmp_path / "a", videos=2, profile="eval")
    actions.plan.cache_clear()
    b = sample.write("charades", tmp_path / "b", videos=2, jobs=2, profile="eval")
    assert digest_tree(a, exclude=()) == digest_tree(b, exclude=()) and len(digest_tree(a)) > 600
    c = sample.write("prox", tmp_path / "c", videos=2, profile="eval")
    d = sample.write("prox", tmp_path / "d", videos=2, jobs=2, profile="eval")
    assert digest_tree(c, exclude=()) == digest_tree(d, exclude=())
    assert actions.plan(2, seed=1) != actions.plan(2, seed=0)


def test_eval_prox_layout(tmp_path):
    raw = sample.write("prox", tmp_path, videos=4, profile="eval")
    labels = prox.read_actions(raw / "actions.csv")
    classes = charades.read_code_file(raw / "classes.txt")
    assert len(classes) == 32 and len(labels) == 4
    assert all(4 <= len(acts) <= 8 and {a.label for a in acts} <= set(classes) for acts in labels.values())
    assert any(r.startswith("N3OpenArea_") for r in labels) and not all(r.startswith("N3OpenArea_") for r in labels)
    for recording in labels:
        assert len(prox.list_frames(raw / "recordings" / recording / "Color")) == len(
            os.listdir(raw / "keypoints" / recording)) == len(os.listdir(raw / "PROXD" / recording / "results"))


@pytest.mark.slow  # prepares a dataset
def test_eval_sample_passes_the_pipeline(tmp_path):
    """12 eval videos through index, extract, filter and shard: 30+ classes, 4-8 actions per sequence
    with overlaps, both splits, and nearly every frame kept."""
    raw = sample.write("charades", tmp_path / "raw", videos=12, jobs=2, profile="eval")
    ctx = Context(tmp_path / "work", parameters(), 2, False)
    run(ctx, "index", "charades", raw)
    for stage in ("extract", "filter", "shard"):
        run(ctx, stage)
    written = sum(round(s.seconds * sample.EVAL_FPS) for s in actions.plan(12))
    kept, codes, splits, overlaps = 0, set(), set(), 0
    for path in sorted((tmp_path / "work" / "shards").glob("*.h5")):
        splits.add(path.name.split("-")[0])
        with ShardReader(path) as shard:
            for seq in shard:
                kept += len(seq)
                acts = sorted(seq.actions, key=lambda a: a[1])
                assert 4 <= len(acts) <= 8, seq.name
                codes |= {a[0] for a in acts}
                overlaps += sum(b[1] < a[2] for a, b in itertools.pairwise(acts))
    assert len(codes) >= 30 and overlaps >= 5 and splits == {"train", "test"}
    assert 0.95 <= kept / written < 1.0  # a drift or two is cut out


def test_the_samples_walking_moves_through_the_room_and_its_cameras_follow(charades_raw):
    """Where a sample video walks (across the room and a little towards the camera), its fit's weak cameras
    place the body (the focal length the image diagonal, as the shard stage assumes) over half a metre of
    travel, and the keypoints, drawn through the same cameras, grow as the body comes nearer."""
    from prepare.geometry import camera
    from prepare.formats import fits
    walking = [(v, a) for v in charades.read_annotations(charades_raw / "Charades_v1_train.csv")
               for a in v.actions if a.label == "c097"]
    assert walking
    video, action = walking[0]
    track = max(fits.read_vibe(charades_raw / "vibe" / video.id / "vibe_output.pkl"), key=lambda t: len(t.frame_ids))
    fps = len(track.frame_ids) / video.length
    frames = slice(round(action.start * fps) + 15, round(action.end * fps) - 15)  # away from its ramps
    width, height = sample.CHARADES_SIZE
    where = camera.weak_perspective_translation(track.cam[frames], width, camera.diagonal_focal(width, height))
    assert np.linalg.norm(where[-1] - where[0]) > 0.5  # metres
    assert where[-1, 2] < where[0, 2] - 0.15 and track.cam[frames][-1, 0] > track.cam[frames][0, 0]  # nearer, larger
