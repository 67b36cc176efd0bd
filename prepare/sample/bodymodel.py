"""Synthetic SMPL-X and SMPL model files for the sample data, in the formats smplx reads (``.npz``, ``.pkl``).

The mesh is capsules along the skeleton's bones (built with trimesh), rigidly skinned to the bone's
parent joint; one vertex sits on each joint (the joint regressor picks it) and the vertices smplx
reads extra joints from (nose, eyes, ears, toes, heels) sit on the skeleton's extra points. The first
shape coefficient scales the body by 5 % per unit. The result loads through ``smplx.create`` and its
joints equal ``skeleton.forward`` for the same parameters.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh

from ..geometry.joints import SMPL_PARENTS, SMPLX_EXTRA_VERTICES, SMPLX_PARENTS
from .skeleton import EXTRA_BONES, EXTRA_REST, REST, smplx_rest

NUM_VERTICES = 10475  # smplx picks extra joints by vertex ids up to 9929
SMPL_VERTICES = 6890
# The vertex each SMPL extra joint is read from, in the order of SMPLX_EXTRA_VERTICES (smplx vertex_ids.py,
# its "smplh" table, which smplx uses for SMPL).
SMPL_EXTRA_VERTICES = (332, 6260, 2800, 4071, 583, 3216, 3226, 3387, 6617, 6624, 6787)
ROOT_PARENT = 4294967295
# Bones drawn as capsules: (from joint, to joint, radius); skinned to the first joint.
_BONES = ((0, 3, 0.11), (3, 6, 0.12), (6, 9, 0.13), (9, 12, 0.08), (12, 15, 0.06), (1, 4, 0.07),
          (4, 7, 0.05), (2, 5, 0.07), (5, 8, 0.05), (7, 10, 0.04), (8, 11, 0.04), (13, 16, 0.05),
          (14, 17, 0.05), (16, 18, 0.045), (17, 19, 0.045), (18, 20, 0.035), (19, 21, 0.035), (0, 1, 0.09),
          (0, 2, 0.09))
_HEAD = (15, 0.11)


def _capsule(a: np.ndarray, b: np.ndarray, radius: float) -> trimesh.Trimesh:
    length = max(float(np.linalg.norm(b - a)), 1e-3)
    mesh = trimesh.creation.capsule(height=length, radius=radius, count=[10, 10])
    # trimesh builds it along +z from z=0 (its base centre); turn it onto the bone.
    transform = trimesh.geometry.align_vectors([0, 0, 1], (b - a) / length)
    mesh.apply_transform(transform)
    mesh.apply_translation(a)
    return mesh


def _skinned(joints: np.ndarray, vertex_count: int, extra_vertices) -> dict[str, np.ndarray]:
    """The capsule mesh on the rest ``joints`` (J, 3), rigidly skinned: template, faces, weights and regressor.

    The extra points take the vertex ids ``extra_vertices``, the joints the last J ids (the regressor
    picks them); unused slots sit on the pelvis.
    """
    count = len(joints)
    parts, owners = [], []
    for a, b, radius in _BONES:
        parts.append(_capsule(joints[a], joints[b], radius))
        owners.append(a)
    head = trimesh.creation.icosphere(subdivisions=2, radius=_HEAD[1])
    head.apply_translation(joints[_HEAD[0]] + (0, 0.04, 0))
    parts.append(head)
    owners.append(_HEAD[0])

    reserved = list(extra_vertices) + list(range(vertex_count - count, vertex_count))
    free = np.setdiff1d(np.arange(vertex_count), reserved)
    vertices = np.zeros((vertex_count, 3))
    owner = np.zeros(vertex_count, np.int64)
    faces, cursor = [], 0
    for mesh, bone in zip(parts, owners):
        ids = free[cursor:cursor + len(mesh.vertices)]
        cursor += len(mesh.vertices)
        vertices[ids], owner[ids] = mesh.vertices, bone
        faces.append(ids[mesh.faces])
    vertices[free[cursor:]], owner[free[cursor:]] = joints[0], 0
    vertices[list(extra_vertices)], owner[list(extra_vertices)] = EXTRA_REST, EXTRA_BONES
    joint_ids = np.arange(vertex_count - count, vertex_count)
    vertices[joint_ids], owner[joint_ids] = joints, np.arange(count)

    weights = np.zeros((vertex_count, count))
    weights[np.arange(vertex_count), owner] = 1.0
    regressor = np.zeros((count, vertex_count))
    regressor[np.arange(count), joint_ids] = 1.0
    return {"v_template": vertices, "f": np.concatenate(faces).astype(np.int64), "weights": weights,
            "J_regressor": regressor}


def _kintree(parents) -> np.ndarray:
    parents = np.array(parents, np.int64)
    parents[0] = ROOT_PARENT
    return np.stack([parents, np.arange(len(parents))]).astype(np.int64)


def _shapedirs(vertices: np.ndarray, count: int) -> np.ndarray:
    shapedirs = np.zeros((len(vertices), 3, count))
    shapedirs[:, :, 0] = 0.05 * vertices  # beta 0: uniform scale about the origin
    return shapedirs


def build() -> dict[str, np.ndarray]:
    """The arrays of ``SMPLX_NEUTRAL.npz``."""
    mesh = _skinned(smplx_rest(), NUM_VERTICES, SMPLX_EXTRA_VERTICES)
    return {
        "v_template": mesh["v_template"], "f": mesh["f"], "shapedirs": _shapedirs(mesh["v_template"], 20),
        "posedirs": np.zeros((NUM_VERTICES, 3, 486)), "J_regressor": mesh["J_regressor"], "weights": mesh["weights"],
        "kintree_table": _kintree(SMPLX_PARENTS),
        "hands_componentsl": np.eye(45), "hands_componentsr": np.eye(45),
        "hands_meanl": np.zeros(45), "hands_meanr": np.zeros(45),
        "lmk_faces_idx": np.zeros(51, np.int64), "lmk_bary_coords": np.tile([1.0, 0.0, 0.0], (51, 1)),
        "dynamic_lmk_faces_idx": np.zeros((79, 17), np.int64),
        "dynamic_lmk_bary_coords": np.tile([1.0, 0.0, 0.0], (79, 17, 1)),
    }


def build_smpl() -> dict[str, np.ndarray]:
    """The arrays of ``SMPL_NEUTRAL.pkl``: the same body on SMPL's 24 joints and 6890 vertices."""
    mesh = _skinned(REST, SMPL_VERTICES, SMPL_EXTRA_VERTICES)
    return {**mesh, "shapedirs": _shapedirs(mesh["v_template"], 10), "posedirs": np.zeros((SMPL_VERTICES, 3, 207), np.float32),
            "kintree_table": _kintree(SMPL_PARENTS)}


def write_smpl(directory: str | os.PathLike) -> Path:
    """Write ``DIR/smpl/SMPL_NEUTRAL.npz`` (the arrays of an SMPL model, compressed: its pose correctives are
    zeros) and return its path."""
    path = Path(directory) / "smpl" / "SMPL_NEUTRAL.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.savez_compressed(f, **build_smpl())
    return path


def write(directory: str | os.PathLike) -> Path:
    """Write ``DIR/smplx/SMPLX_NEUTRAL.npz`` and return its path."""
    path = Path(directory) / "smplx" / "SMPLX_NEUTRAL.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.savez_compressed(f, **build())
    return path
