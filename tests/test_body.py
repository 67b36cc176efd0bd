import numpy as np
import pytest

from prepare.geometry.body import BodyModel, model_dir
from prepare.core.errors import PrepareError
from prepare.sample import bodymodel, skeleton


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    folder = tmp_path_factory.mktemp("models")
    bodymodel.write(folder)
    return BodyModel(folder, "smplx")


def test_smplx_forward_of_the_synthetic_model_equals_the_skeleton(model):
    rng = np.random.default_rng(3)
    frames = 6
    params = {"global_orient": rng.normal(0, 0.5, (frames, 3)), "body_pose": rng.normal(0, 0.3, (frames, 63)),
              "transl": rng.normal(0, 1, (frames, 3)), "betas": np.zeros((frames, 10))}
    params["betas"][:, 0] = rng.normal(0, 1, frames)
    joints = model.joints(params)
    pose = np.concatenate([params["global_orient"], params["body_pose"], np.zeros((frames, 6))], axis=1)
    expected = skeleton.body_25(pose, params["transl"], 1 + 0.05 * params["betas"][:, 0])
    assert joints.shape == (frames, 25, 3)
    assert np.abs(joints - expected).max() < 1e-5


def test_mesh_of_the_synthetic_model(model):
    vertices, faces = model.vertices({"global_orient": np.zeros((1, 3))})
    assert vertices.shape == (1, bodymodel.NUM_VERTICES, 3) and faces.max() < bodymodel.NUM_VERTICES


def test_missing_model_files(tmp_path, monkeypatch):
    with pytest.raises(PrepareError, match="SMPLX_NEUTRAL.npz: SMPLX model file not found"):
        BodyModel(tmp_path, "smplx")
    monkeypatch.delenv("PREPARE_BODY_MODELS", raising=False)
    with pytest.raises(PrepareError, match="--body-models"):
        model_dir(None)
    monkeypatch.setenv("PREPARE_BODY_MODELS", str(tmp_path))
    assert model_dir(None) == tmp_path


def test_an_smpl_model_as_arrays_is_read_without_unpickling_and_moves_as_its_pickle_does(tmp_path):
    import pickle

    arrays = bodymodel.build_smpl()
    (tmp_path / "pkl" / "smpl").mkdir(parents=True)
    with open(tmp_path / "pkl" / "smpl" / "SMPL_NEUTRAL.pkl", "wb") as f:
        pickle.dump(arrays, f, protocol=4)
    bodymodel.write_smpl(tmp_path / "npz")
    rng = np.random.default_rng(5)
    params = {"global_orient": rng.normal(0, 0.5, (4, 3)), "body_pose": rng.normal(0, 0.3, (4, 69)),
              "transl": rng.normal(0, 1, (4, 3)), "betas": rng.normal(0, 1, (4, 10))}
    from_pickle, from_arrays = BodyModel(tmp_path / "pkl", "smpl"), BodyModel(tmp_path / "npz", "smpl")
    np.testing.assert_allclose(from_arrays.joints(params), from_pickle.joints(params), atol=1e-6)
    # an array of Python objects would need unpickling: refused, in one line naming the file
    bad = tmp_path / "bad" / "smpl"
    bad.mkdir(parents=True)
    np.savez(bad / "SMPL_NEUTRAL.npz", **{**arrays, "f": np.array([object()], dtype=object)})
    with pytest.raises(PrepareError, match="SMPL_NEUTRAL.npz: not a usable SMPL model"):
        BodyModel(tmp_path / "bad", "smpl")
