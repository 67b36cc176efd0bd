"""Whether a walk walks and a sit sits, measured alike on the shards and on generated motion.

A motion is its pose and translation in camera coordinates (x right, y down, z forward, as the shards and
``prepare generate`` give them); its joints come through the rest skeleton (``export.rest_kinematics``), the
pelvis at the translation. Heights are metres up. Over a span of frames [start, end):

* a walk walks when its pelvis stays within ``WALK_PELVIS_M`` of its height in the first frame, its feet
  stay on the floor (in every frame the lower foot, the lowest of the ankle and foot joints
  ``joints.SMPL_FEET``, is within ``scores.CONTACT_M`` = 5 cm of the floor: the lowest that foot goes in the
  span) and its pelvis ends ``WALK_FORWARD_M`` or more ahead of where it began, along the way the body faces
  (on average over the span);
* a sit sits when its pelvis goes ``SIT_DROP_M`` or more below where it began and, ``steady``, never rises
  by more than ``SIT_RISE_M`` on the way (above the lowest it had been).

``python tests/gait.py FILE.npz`` prints the figures of each action of a generated motion, ``python
tests/gait.py WORK/shards`` those of each walk and sit in the shards.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from prepare.geometry.joints import SMPL_FEET
from prepare.outputs.export import rest_kinematics
from prepare.rules.scores import CONTACT_M

WALK, SIT = "c097", "c151"
WALK_PELVIS_M = 0.10
WALK_FORWARD_M = 0.5
SIT_DROP_M = 0.25
SIT_RISE_M = 0.02


@dataclass(frozen=True)
class Figures:
    frames: int
    pelvis: float  # the farthest the pelvis gets from its height in the first frame, up or down
    foot: float  # the highest the lower foot gets above the floor
    forward: float  # how far the pelvis ends ahead of where it began
    drop: float  # the lowest the pelvis gets below where it began
    rise: float  # the most it rises above the lowest it had been

    def __str__(self) -> str:
        return (f"{self.frames} frames: pelvis within {self.pelvis * 100:.1f} cm of its start, lower foot within "
                f"{self.foot * 100:.1f} cm of the floor, {self.forward:.2f} m forward; pelvis down "
                f"{self.drop * 100:.1f} cm, rising {self.rise * 100:.1f} cm on the way")


def figures(pose: np.ndarray, transl: np.ndarray, start: int, end: int) -> Figures:
    """The figures of frames [start, end) of a motion in camera coordinates."""
    pose, transl = np.asarray(pose[start:end], np.float64), np.asarray(transl[start:end], np.float64)
    joints = rest_kinematics(pose, transl)
    pelvis = -transl[:, 1]
    foot = (-joints[:, list(SMPL_FEET), 1]).min(axis=1)
    facing = Rotation.from_rotvec(pose[:, :3]).apply([0.0, 0.0, 1.0])[:, [0, 2]].mean(axis=0)
    ahead = (transl[-1] - transl[0])[[0, 2]] @ (facing / np.linalg.norm(facing))
    return Figures(end - start, float(np.abs(pelvis - pelvis[0]).max()), float(np.ptp(foot)), float(ahead),
                   float(pelvis[0] - pelvis.min()), float((pelvis - np.minimum.accumulate(pelvis)).max()))


def walks(f: Figures) -> bool:
    return f.pelvis <= WALK_PELVIS_M and f.foot <= CONTACT_M and f.forward >= WALK_FORWARD_M


def sits(f: Figures, steady: bool = True) -> bool:
    return f.drop >= SIT_DROP_M and (not steady or f.rise <= SIT_RISE_M)


def spans(shards: Path) -> list[tuple[str, str, Figures]]:
    """(sequence, code, figures) of each walk and sit in a shard folder."""
    from prepare.outputs.shards import ShardReader
    found = []
    for path in sorted(Path(shards).glob("*.h5")):
        with ShardReader(path) as reader:
            found += [(seq.name, code, figures(seq.pose, seq.transl, a, b)) for seq in reader
                      for code, a, b in seq.actions if code in (WALK, SIT)]
    return found


if __name__ == "__main__":
    where = Path(sys.argv[1])
    if where.suffix == ".npz":
        motion = np.load(where)
        for code, a, b in zip(motion["actions"], motion["action_start"], motion["action_end"]):
            print(f"{code} frames {a}-{b - 1}: {figures(motion['pose'], motion['transl'], a, b)}")
    else:
        for name, code, f in spans(where):
            print(f"{name} {code}: {f}")
