import hashlib

import numpy as np

from prepare import sample
from prepare.formats import charades, openpose
from prepare.sample import motion, skeleton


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


def test_keypoint_files_are_openpose_json(charades_raw):
    files = openpose.list_frames(charades_raw / "openpose" / "S0001")
    assert len(files) == 250 and files[0] == "S0001_000000000000_keypoints.json"
    assert openpose.read_file(charades_raw / "openpose" / "S0001" / files[0]).shape == (1, 25, 3)
