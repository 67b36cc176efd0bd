"""Exports: the camera -> upright change, BVH read back, AMASS, joint positions, meshes, previews, and
`prepare generate` with names, boundaries, notes and bad suffixes."""

import json
import zipfile

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from prepare import cli
from prepare.outputs import export
from prepare.core.errors import PrepareError
from prepare.geometry.joints import SMPL_FEET, SMPL_JOINTS, SMPL_PARENTS
from prepare.rtvae import generate as gen
from prepare.rtvae.model import frame_ends
from prepare.rtvae.train import load, train

TINY = ["d_model=32", "heads=2", "ff=64", "layers=1", "min_frames=20", "num_frames=40", "batch_size=8", "lr=3e-3",
        "log_every=1", "checkpoint_every=1000"]
HEAD, FEET = SMPL_JOINTS.index("head"), list(SMPL_FEET)
FACING_CAMERA = Rotation.from_euler("x", 180, degrees=True)  # the SMPL body (y up, facing +z) seen from the camera


def walking_to_camera(frames=12, joints=24, body_model="smpl", seed=0):
    """A body upright in camera coordinates (head towards -y), facing the camera and walking towards it
    (z decreasing), with small random joint rotations."""
    rng = np.random.default_rng(seed)
    pose = rng.normal(scale=0.15, size=(frames, joints * 3)).astype(np.float32)
    turn = Rotation.from_euler("y", rng.normal(scale=0.1, size=(frames, 1)))  # a little sway about the body's up
    pose[:, :3] = (FACING_CAMERA * turn).as_rotvec()
    transl = np.stack([np.linspace(0.2, 0.3, frames), np.full(frames, 0.4), np.linspace(4.0, 3.0, frames)], 1)
    return {"pose": pose, "transl": transl.astype(np.float32), "fps": np.float32(30), "body_model": body_model,
            "actions": np.array(["c097", "c151"]), "names": np.array(["Walking", "Sitting"]),
            "ends": np.array([frames // 2, frames]), "timing": "given"}


def test_upright_turns_the_root_with_the_positions_and_faces_plus_z():
    motion = walking_to_camera()
    camera = export.rest_kinematics(motion["pose"], motion["transl"])
    moved = export.upright(motion["pose"], motion["transl"], camera, FEET)
    # The turned pose, through forward kinematics, puts every joint where the turned positions are.
    assert np.allclose(export.rest_kinematics(moved.pose, moved.transl), moved.points, atol=1e-5)
    facing = Rotation.from_rotvec(moved.pose[:, :3]).apply([0, 0, 1])
    assert (facing[:, 2] > 0.95).all()  # the body faces +Z ...
    assert moved.transl[-1, 2] - moved.transl[0, 2] == pytest.approx(1.0, abs=1e-5)  # ... and walks along +Z
    assert (moved.points[:, HEAD, 1] > moved.points[:, FEET, 1].max(1) + 1).all()  # y up
    assert moved.points[:, FEET, 1].min() == pytest.approx(0, abs=1e-6)  # on the ground
    assert np.allclose(moved.points[0, 0, [0, 2]], 0, atol=1e-6)  # the first pelvis over the origin
    assert np.allclose(moved.apply(camera), moved.points, atol=1e-5)


def test_upright_translation_accounts_for_the_rest_pelvis():
    motion = walking_to_camera()
    rest_pelvis = np.array([0.0, -0.22, 0.03])
    camera = export.rest_kinematics(motion["pose"], motion["transl"] + rest_pelvis)
    moved = export.upright(motion["pose"], motion["transl"], camera, FEET, rest_pelvis)
    # the model puts its pelvis at rest_pelvis + transl: that is where the turned pelvis is
    assert np.allclose(moved.transl + rest_pelvis, moved.points[:, 0], atol=1e-5)


def read_bvh(path):
    """(names, parents, offsets, channels, frames, frame time) of a BVH file."""
    lines = iter(path.read_text().splitlines())
    names, parents, offsets, channels, stack = [], [], [], [], []
    for line in lines:
        words = line.split()
        if words[0] in ("ROOT", "JOINT", "End"):
            names.append(words[-1] if words[0] != "End" else None)
            parents.append(stack[-1] if stack else -1)
            channels.append([])
        elif words[0] == "{":
            stack.append(len(names) - 1)
        elif words[0] == "}":
            stack.pop()
        elif words[0] == "OFFSET":
            offsets.append([float(w) for w in words[1:]])
        elif words[0] == "CHANNELS":
            channels[-1] = words[2:]
        elif words[0] == "MOTION":
            break
    count = int(next(lines).split()[1])
    frame_time = float(next(lines).split()[2])
    frames = np.array([[float(v) for v in next(lines).split()] for _ in range(count)])
    return names, parents, np.array(offsets), channels, frames, frame_time


def bvh_positions(path):
    """World positions (F, joints, 3) of the named joints by forward kinematics of the file's values."""
    names, parents, offsets, channels, frames, _ = read_bvh(path)
    out = np.zeros((len(frames), len(names), 3))
    for f, values in enumerate(frames):
        at, world = 0, [None] * len(names)
        for j, parent in enumerate(parents):
            local, rotation = offsets[j].copy(), Rotation.identity()
            for channel in channels[j]:
                axis, kind = channel[0].lower(), channel[1:]
                if kind == "position":
                    local["xyz".index(axis)] += values[at]
                else:
                    rotation = rotation * Rotation.from_euler(axis, values[at], degrees=True)
                at += 1
            if parent < 0:
                world[j], out[f, j] = rotation, local
            else:
                world[j], out[f, j] = world[parent] * rotation, out[f, parent] + world[parent].apply(local)
    keep = [j for j, name in enumerate(names) if name is not None]
    return [names[j] for j in keep], out[:, keep]


def test_bvh_is_upright_on_the_ground_and_faces_plus_z(tmp_path):
    motion = walking_to_camera()
    export.write_bvh(tmp_path / "m.bvh", motion)
    names, positions = bvh_positions(tmp_path / "m.bvh")
    assert sorted(names) == sorted(SMPL_JOINTS)
    positions = positions[:, [names.index(name) for name in SMPL_JOINTS]]
    assert read_bvh(tmp_path / "m.bvh")[5] == pytest.approx(1 / 30, abs=1e-6)
    metres = positions / 100
    assert (metres[:, HEAD, 1] > metres[:, FEET, 1].max(1) + 1).all()  # the head above the feet, in Y-up
    assert metres[:, FEET, 1].min() == pytest.approx(0, abs=1e-3)  # the lowest foot on y = 0
    assert metres[-1, 0, 2] - metres[0, 0, 2] == pytest.approx(1.0, abs=1e-3)  # walking towards +Z
    toes = (metres[:, 10] + metres[:, 11]) / 2 - (metres[:, 7] + metres[:, 8]) / 2
    assert (toes[:, 2] > 0).all()  # the feet point the way the body faces: +Z
    # exactly the upright joints of the export's own conversion
    expected = export.upright(motion["pose"], motion["transl"],
                              export.rest_kinematics(motion["pose"], motion["transl"]), FEET).points
    assert np.allclose(metres, expected, atol=1e-3)


def test_amass_npz_is_z_up_smplh_width(tmp_path, monkeypatch):
    monkeypatch.delenv("PREPARE_BODY_MODELS", raising=False)
    motion = walking_to_camera()
    notes = []
    export.write_amass(tmp_path / "m.npz", motion, None, notes.append)
    data = np.load(tmp_path / "m.npz")
    assert data["poses"].shape == (12, 156) and data["trans"].shape == (12, 3) and data["betas"].shape == (16,)
    assert str(data["gender"]) == "neutral" and float(data["mocap_framerate"]) == 30
    assert "Z-up" in str(data["coordinates"]) and str(data["source_model"]) == "smpl"
    assert np.array_equal(data["poses"][:, 3:66], motion["pose"][:, 3:66]) and not data["poses"][:, 66:].any()
    joints = export.rest_kinematics(data["poses"][:, :66], data["trans"])
    assert (joints[:, HEAD, 2] > joints[:, FEET, 2].max(1) + 1).all()  # z up
    assert joints[:, FEET, 2].min() == pytest.approx(0, abs=1e-5)
    facing = Rotation.from_rotvec(data["poses"][:, :3]).apply([0, 0, 1])
    assert (facing[:, 1] < -0.95).all()  # facing the camera is facing -Y
    assert list(data["actions"]) == ["c097", "c151"] and list(data["action_end"]) == [6, 12]
    assert len(notes) == 1 and "trans is the pelvis position" in notes[0] and "\n" not in notes[0]


def test_joint_positions_without_and_with_a_body_model(prox_raw, tmp_path, monkeypatch):
    monkeypatch.delenv("PREPARE_BODY_MODELS", raising=False)
    motion = walking_to_camera(joints=24)
    assert "rest skeleton" in export.write_joints(tmp_path / "j.npy", motion, None)
    joints = np.load(tmp_path / "j.npy")
    assert joints.shape == (12, 24, 3) and joints[:, FEET, 1].min() == pytest.approx(0, abs=1e-5)
    assert (joints[:, HEAD, 1] > joints[:, FEET, 1].max(1) + 1).all()
    # The sample's synthetic SMPL-X model is built on the rest skeleton: its 22 joints are the same,
    # but the ground is its mesh's heels and toes (a little lower than the ankles and feet).
    smplx = walking_to_camera(joints=22, body_model="smplx")
    notes = []
    assert "SMPLX body model" in export.write_joints(tmp_path / "x.npy", smplx, prox_raw / "body_models", notes.append)
    through_model = np.load(tmp_path / "x.npy")
    rest = export.upright(smplx["pose"], smplx["transl"], export.rest_kinematics(smplx["pose"], smplx["transl"]),
                          FEET).points
    assert through_model.shape == (12, 22, 3) and "for want of" not in notes[0]
    lift = through_model - rest
    assert np.allclose(lift[..., [0, 2]], 0, atol=1e-4) and np.allclose(lift[..., 1], lift[0, 0, 1], atol=1e-4)
    assert 0.01 < lift[0, 0, 1] < 0.1


def test_mesh_archive_packs_one_ply_per_frame(tmp_path):
    import trimesh
    triangle = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    frames = [triangle + [0, 0, k] for k in range(3)]
    assert export.write_mesh_archive(tmp_path / "m.zip", iter(frames), np.array([[0, 1, 2]]), {"fps": 30.0}) == 3
    with zipfile.ZipFile(tmp_path / "m.zip") as archive:
        assert sorted(archive.namelist()) == ["frame_000000.ply", "frame_000001.ply", "frame_000002.ply",
                                              "motion.json"]
        assert json.loads(archive.read("motion.json")) == {"fps": 30.0, "frames": 3}
        archive.extract("frame_000002.ply", tmp_path)
    mesh = trimesh.load(tmp_path / "frame_000002.ply", process=False)
    assert np.allclose(mesh.vertices, frames[2]) and mesh.faces.tolist() == [[0, 1, 2]]


def test_mesh_zip_through_a_body_model_is_upright(prox_raw, tmp_path, monkeypatch):
    import trimesh
    monkeypatch.delenv("PREPARE_BODY_MODELS", raising=False)
    motion = walking_to_camera(frames=4, joints=22, body_model="smplx")
    with pytest.raises(PrepareError, match="m.zip: meshes need a body model"):
        export.write_mesh_zip(tmp_path / "m.zip", motion, tmp_path / "nowhere")
    assert export.write_mesh_zip(tmp_path / "m.zip", motion, prox_raw / "body_models") == 4
    with zipfile.ZipFile(tmp_path / "m.zip") as archive:
        info = json.loads(archive.read("motion.json"))
        archive.extract("frame_000003.ply", tmp_path)
    assert info["frames"] == 4 and info["coordinates"].startswith("upright")
    assert [a["end"] for a in info["actions"]] == [2, 4]
    vertices = trimesh.load(tmp_path / "frame_000003.ply", process=False).vertices
    assert len(vertices) == 10475 and vertices[:, 1].max() > 1.4 and abs(vertices[:, 1].min()) < 0.03


def test_frame_labels_follow_the_boundaries():
    assert export.frame_labels(["walk", "sit", "reach"], [2, 3, 6], 6) == ["walk", "walk", "sit", "reach", "reach",
                                                                          "reach"]
    assert export.even_ends(3, 10) == [4, 7, 10]  # frame t belongs to action t * 3 // 10


def test_preview_writes_every_frame_with_its_label(tmp_path):
    from PIL import Image
    motion = walking_to_camera(frames=6)
    joints = export.upright(motion["pose"], motion["transl"],
                            export.rest_kinematics(motion["pose"], motion["transl"]), FEET).points
    same = np.repeat(joints[:1], 2, 0)
    one, two = export.render_frames(same, SMPL_PARENTS, ["Walking", "Sitting down"])
    differs = np.argwhere((one != two).any(2))
    assert len(differs) and differs[:, 0].max() < 40  # only the label, written at the top, differs
    assert export.write_preview(tmp_path / "p.gif", motion) == 6
    assert Image.open(tmp_path / "p.gif").n_frames == 6
    import cv2
    assert export.write_preview(tmp_path / "p.mp4", motion) == 6
    assert int(cv2.VideoCapture(str(tmp_path / "p.mp4")).get(cv2.CAP_PROP_FRAME_COUNT)) == 6
    with pytest.raises(PrepareError, match=r"p.avi: unknown preview suffix '.avi': use .mp4, .gif"):
        export.write_preview(tmp_path / "p.avi", motion)


def test_preview_draws_the_path_the_root_has_travelled():
    joints = np.zeros((10, 2, 3))
    joints[:, 1, 1] = 0.5  # a joint above the root, which walks 2 m across (x) and 1 m away (z)
    joints[:, :, 0] += np.linspace(0, 2, 10)[:, None]
    joints[:, :, 2] += np.linspace(0, 1, 10)[:, None]
    images = [image.astype(int) for image in export.render_frames(joints, [-1, 0], [""] * 10, size=200)]
    green = [(image[..., 1] > image[..., 0] + 40) & (image[..., 1] > image[..., 2] + 40) for image in images]
    columns = np.flatnonzero(green[-1].any(axis=0))
    front, side = columns[columns < 200], columns[columns >= 200]
    assert np.ptp(side) > 50 and abs(np.ptp(front) - 2 * np.ptp(side)) < 12  # twice as far across as away
    assert green[0].sum() < 30  # at the first frame there is no path yet (a dot at most)


def test_action_names_resolve_to_codes():
    classes = ["c097", "c150", "c151", "c153", "c005"]
    names = ["Walking through a doorway", "Someone is running somewhere", "Someone is going from standing to sitting",
             "Someone is sneezing", "Washing some clothes"]
    trained = classes[:4]
    assert gen.resolve_actions(["WALK", "c151", "someone is  Sneezing", "sitting"], classes, names, trained) == \
        ["c097", "c151", "c153", "c151"]
    several = r"'someone' matches several classes: c150 \(Someone is running somewhere\), c151 .*, c153 .*; give its"
    unseen = (r"action c005 \(Washing some clothes\): in the dataset, but this checkpoint was never trained on it; "
              r"it knows c097, c150, c151, c153")
    unknown = r"unknown action dance; this checkpoint knows c097, c150, c151, c153 \(Walking"
    for action, why in [("someone", several), ("washing", unseen), ("c005", "c005 .*never trained on it"),
                        ("dance", unknown)]:
        with pytest.raises(PrepareError, match=why) as error:
            gen.resolve_actions([action], classes, names, trained)
        assert "\n" not in str(error.value)


@pytest.fixture(scope="module")
def checkpoint(shards, tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    train(shards, run, "rtvae", TINY + ["timing=spans", "train.steps=3"], say=lambda _: None)  # it takes frame counts too
    return run / "checkpoint.pt"


def invoke(*args):
    return CliRunner().invoke(cli.main, ["generate", *map(str, args)], catch_exceptions=False)


def test_generate_stores_named_actions_and_their_boundaries(checkpoint, tmp_path, monkeypatch):
    monkeypatch.delenv("PREPARE_BODY_MODELS", raising=False)
    state = torch.load(checkpoint, weights_only=True)
    names = dict(zip(state["classes"], state["class_names"]))
    first, second = state["trained_classes"][:2]
    result = invoke("--checkpoint", checkpoint, "--actions", f"{first}:15,{names[second].upper()}", "--frames", 40,
                    "--out", tmp_path / "m.npz", "--preview", tmp_path / "m.gif")
    assert result.exit_code == 0, result.output
    data = np.load(tmp_path / "m.npz")
    assert list(data["actions"]) == [first, second] and list(data["action_names"]) == [names[first], names[second]]
    assert list(data["action_start"]) == [0, 15] and list(data["action_end"]) == [15, 40]
    assert str(data["action_timing"]) == "given" and data["pose"].shape == (40, 72) and "joints" not in data
    assert "BODY_25 joints left out for want of a body model" in result.stderr
    assert f"{first} frames 0–14, {second} frames 15–39" in result.stderr  # inclusive, as everywhere
    from PIL import Image
    assert Image.open(tmp_path / "m.gif").n_frames == 40
    result = invoke("--checkpoint", checkpoint, "--actions", f"{first},{second}", "--frames", 9, "--out",
                    tmp_path / "e.npz")
    data = np.load(tmp_path / "e.npz")
    # untimed, the frames are those the model's decoder gave each action, read off the latents it drew
    net, _ = load(checkpoint)
    plan = net.plan(torch.tensor([state["classes"].index(c) for c in (first, second)]), 9,
                    generator=torch.Generator().manual_seed(0))
    assert list(data["action_end"]) == frame_ends(plan["batch"]["bounds"][0]) and data["action_end"][-1] == 9
    assert str(data["action_timing"]) == "decided" and 0 < data["action_end"][0] < 9


def test_generate_errors_are_one_line(checkpoint, tmp_path):
    state = torch.load(checkpoint, weights_only=True)
    unseen = next(c for c in state["classes"] if c not in state["trained_classes"])
    for args, why in [(["--actions", unseen, "--out", tmp_path / "m.npz"], f"{unseen} (" ),
                      (["--actions", "c097", "--out", tmp_path / "m.txt"],
                       "m.txt: unknown output suffix '.txt': use .amass.npz, .npz, .bvh, .npy, .zip"),
                      (["--actions", "c097", "--out", tmp_path / "m.npz", "--preview", tmp_path / "p.avi"],
                       "p.avi: unknown preview suffix")]:
        result = invoke("--checkpoint", checkpoint, "--frames", 10, *args)
        assert result.exit_code == 1 and why in result.stderr, result.stderr
        assert result.stderr.count("\n") == 1 and not (tmp_path / "m.npz").exists()
    assert "never trained on it" in invoke("--checkpoint", checkpoint, "--frames", 10, "--actions", unseen, "--out",
                                           tmp_path / "m.npz").stderr


@pytest.mark.parametrize("name, check", [
    ("m.bvh", lambda path: read_bvh(path)[4].shape == (20, 6 + 23 * 3)),
    ("m.amass.npz", lambda path: np.load(path)["poses"].shape == (20, 156)),
    ("m.npy", lambda path: np.load(path).shape == (20, 24, 3)),
])
def test_generate_picks_the_format_from_the_name(checkpoint, tmp_path, name, check):
    result = invoke("--checkpoint", checkpoint, "--actions", "c097", "--frames", 20, "--out", tmp_path / name)
    assert result.exit_code == 0, result.stderr
    assert check(tmp_path / name)


def test_a_gif_preview_is_streamed_and_reads_back_frame_by_frame(tmp_path):
    """Memory holds one frame of a .gif however many there are, and every frame reads back as drawn."""
    import subprocess
    import sys
    from PIL import Image, ImageSequence
    rng = np.random.default_rng(0)
    colours = rng.integers(0, 256, (40, 3), dtype=np.uint8)

    def frames(n):  # 200 x 320 images of a few colours, each frame different
        for i in range(n):
            image = np.zeros((200, 320, 3), np.uint8)
            image[:, : 8 * (i % 40) + 8] = colours[i % 40]
            image[100:, :] = colours[(7 * i) % 40]
            yield image

    assert export.write_video(tmp_path / "p.gif", frames(300), fps=25.0) == 300
    # Memory, measured in a process of its own (Pillow's buffers are not Python's) by its peak resident set
    # (VmHWM: ru_maxrss would carry the parent's over exec): 1000 frames would be 192 MB.
    script = (
        "import re, sys, numpy as np\n"
        "from pathlib import Path\n"
        "from prepare.outputs import export\n"
        "def peak():\n"
        "    return int(re.search(r'VmHWM:\\s+(\\d+)', Path('/proc/self/status').read_text()).group(1))\n"
        "def frames(n):\n"
        "    for i in range(n):\n"
        "        image = np.zeros((200, 320, 3), np.uint8)\n"
        "        image[:, : 8 * (i % 40) + 8] = 40 + i % 200\n"
        "        yield image\n"
        "export.write_video(Path(sys.argv[1], 'warm.gif'), frames(5), fps=25.0)\n"
        "before = peak()\n"
        "export.write_video(Path(sys.argv[1], 'long.gif'), frames(1000), fps=25.0)\n"
        "print(peak() - before)\n")
    grown = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True, check=True)
    assert int(grown.stdout) < 40 * 1024, grown.stdout  # kilobytes
    with Image.open(tmp_path / "p.gif") as gif:
        assert gif.n_frames == 300 and gif.info["loop"] == 0
        for i, (frame, drawn) in enumerate(zip(ImageSequence.Iterator(gif), frames(300))):
            assert frame.info["duration"] == 40
            error = np.abs(np.asarray(frame.convert("RGB"), np.int16) - drawn).max()
            assert error <= (2 if i == 0 else 40)  # the first frame's colours, then the palette's grid
