"""SMPL-family forward passes through ``smplx``, returning BODY_25-ordered joints.

Model files are licensed and never shipped: they come from ``--body-models DIR`` or the
``PREPARE_BODY_MODELS`` environment variable, in the smplx folder convention
(``smplx/SMPLX_NEUTRAL.npz``, ``smpl/SMPL_NEUTRAL.pkl``, or an SMPL model's arrays as
``smpl/SMPL_NEUTRAL.npz``).
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
from pathlib import Path

import numpy as np

from ..core.errors import PrepareError
from .joints import BODY_POSE_SIZE, SMPL_TO_BODY_25, SMPLX_TO_BODY_25

ENV = "PREPARE_BODY_MODELS"
FILES = {"smplx": "smplx/SMPLX_{gender}.npz", "smpl": "smpl/SMPL_{gender}.pkl"}
# Also read: an SMPL model's arrays as a plain .npz (read without unpickling; how the samples carry theirs).
OTHER_FILES = {"smpl": "smpl/SMPL_{gender}.npz"}
TO_BODY_25 = {"smplx": SMPLX_TO_BODY_25, "smpl": SMPL_TO_BODY_25}
# SMPL-X inputs PROXD provides, with their sizes (hands as 12 PCA coefficients).
SMPLX_INPUTS = {"betas": 10, "global_orient": 3, "body_pose": BODY_POSE_SIZE["smplx"], "transl": 3, "left_hand_pose": 12,
                "right_hand_pose": 12, "jaw_pose": 3, "leye_pose": 3, "reye_pose": 3, "expression": 10}


def model_dir(option: str | os.PathLike | None = None, fallback: str | os.PathLike | None = None) -> Path:
    """Where body models live: the option, else $PREPARE_BODY_MODELS, else ``fallback``."""
    for candidate in (option, os.environ.get(ENV), fallback):
        if candidate:
            return Path(candidate)
    raise PrepareError(None, f"no body models: pass --body-models DIR or set {ENV}")


def model_file(directory: str | os.PathLike, model_type: str, gender: str = "neutral") -> Path:
    """The model file of a kind and gender in a body model folder: ``FILES``' name, else ``OTHER_FILES``' when
    only that one is there (the first is the one named when neither is)."""
    names = [FILES[model_type], *([OTHER_FILES[model_type]] if model_type in OTHER_FILES else [])]
    paths = [Path(directory) / name.format(gender=gender.upper()) for name in names]
    return next((p for p in paths if p.is_file()), paths[0])


@functools.lru_cache(maxsize=4)
def load_model(directory: Path, model_type: str = "smplx", gender: str = "neutral") -> "BodyModel":
    """A body model loaded once per process (loading takes most of a second)."""
    return BodyModel(directory, model_type, gender)


class BodyModel:
    """A loaded SMPL or SMPL-X model that maps parameters to BODY_25 joints (metres)."""

    def __init__(self, directory: str | os.PathLike, model_type: str = "smplx", gender: str = "neutral"):
        import smplx  # torch is imported only where a body model is needed
        import torch

        path = model_file(directory, model_type, gender)
        if not path.exists():
            raise PrepareError(path, f"{model_type.upper()} model file not found")
        self.model_type = model_type
        self._torch = torch
        # smplx reports with print(); keep that off the user's terminal.
        with contextlib.redirect_stdout(io.StringIO()):
            try:
                if model_type == "smpl" and path.suffix == ".npz":  # smplx reads SMPL from a pickle only
                    with np.load(path, allow_pickle=False) as arrays:
                        struct = smplx.utils.Struct(**{k: arrays[k] for k in arrays.files})
                    self.model = smplx.SMPL(os.fspath(path.parent), data_struct=struct, gender=gender)
                else:
                    self.model = smplx.create(os.fspath(directory), model_type=model_type, gender=gender,
                                              use_pca=True, num_pca_comps=12, flat_hand_mean=False,
                                              ext=path.suffix[1:])
            except (KeyError, ValueError, OSError, RuntimeError) as exc:
                raise PrepareError(path, f"not a usable {model_type.upper()} model ({exc})") from None
        self.to_body_25 = np.asarray(TO_BODY_25[model_type])

    def all_joints(self, params: dict[str, np.ndarray], chunk: int = 1024) -> np.ndarray:
        """Every joint the model outputs (F, J, 3) of (F, k) parameter arrays, in its own order (the pelvis
        first); (0, 0, 3) for no frame."""
        torch = self._torch
        frames = len(params["global_orient"])
        params = self._complete(params, frames)
        out = []
        with torch.no_grad():
            for start in range(0, frames, chunk):
                batch = {k: torch.as_tensor(np.array(v[start:start + chunk], np.float32)) for k, v in params.items()}
                out.append(self.model(**batch, return_verts=False).joints.numpy())
        return np.concatenate(out) if out else np.zeros((0, 0, 3), np.float32)

    def joints(self, params: dict[str, np.ndarray], chunk: int = 1024) -> np.ndarray:
        """BODY_25 joints (F, 25, 3) of (F, k) parameter arrays."""
        found = self.all_joints(params, chunk)
        return found[:, self.to_body_25] if len(found) else np.zeros((0, 25, 3), np.float32)

    def rest_joints(self, betas: np.ndarray) -> np.ndarray:
        """(J, 3) every joint at zero pose and translation of one shape ``betas`` (B,). The kinematic joints'
        posed positions follow from these by forward kinematics alone: the model regresses them from the
        shaped mesh before it is posed."""
        return self.all_joints({"global_orient": np.zeros((1, 3), np.float32),
                                "betas": np.asarray(betas, np.float32)[None]})[0]

    def rest_pelvis(self, betas: np.ndarray) -> np.ndarray:
        """(N, 3) the pelvis at zero pose and translation of each shape ``betas`` (N, B): where the root
        rotation turns the body about."""
        return self.all_joints({"global_orient": np.zeros((len(betas), 3), np.float32), "betas": betas})[:, 0]

    def _complete(self, params: dict[str, np.ndarray], frames: int) -> dict[str, np.ndarray]:
        """Every input smplx needs, zeros where not given (smplx would broadcast a batch of one)."""
        sizes = SMPLX_INPUTS if self.model_type == "smplx" else {"betas": 10, "global_orient": 3,
                                                                   "body_pose": BODY_POSE_SIZE["smpl"], "transl": 3}
        out = {key: np.zeros((frames, size), np.float32) for key, size in sizes.items()}
        out.update({key: value for key, value in params.items() if key in sizes})
        return out

    def vertices(self, params: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Posed vertices (F, V, 3) and faces (T, 3)."""
        torch = self._torch
        params = self._complete(params, len(params["global_orient"]))
        with torch.no_grad():
            batch = {k: torch.as_tensor(np.asarray(v, np.float32)) for k, v in params.items()}
            out = self.model(**batch, return_verts=True)
        return out.vertices.numpy(), np.asarray(self.model.faces, np.int64)
