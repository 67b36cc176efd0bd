"""Joint names, orders and correspondences: constant data only.

BODY_25 is the order every array in this project uses for 2D keypoints and 3D joints.
Sources: OpenPose ``doc/02_output.md`` (BODY_25, COCO-18), smplx ``joint_names.py`` and
SMPLify-X ``smpl_to_openpose`` (model joint -> BODY_25 index).
"""

BODY_25 = (
    "Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist",
    "MidHip", "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "REye", "LEye",
    "REar", "LEar", "LBigToe", "LSmallToe", "LHeel", "RBigToe", "RSmallToe", "RHeel",
)
NUM_BODY_25 = len(BODY_25)

COCO_18 = (
    "Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist",
    "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "REye", "LEye", "REar", "LEar",
)
# BODY_25 index of each COCO-18 joint (COCO has no MidHip and no feet).
COCO_18_TO_BODY_25 = tuple(BODY_25.index(name) for name in COCO_18)

# Limbs drawn in overlays (OpenPose getPosePartPairs for BODY_25).
BODY_25_LIMBS = (
    (1, 8), (1, 2), (1, 5), (2, 3), (3, 4), (5, 6), (6, 7), (8, 9), (9, 10), (10, 11),
    (8, 12), (12, 13), (13, 14), (1, 0), (0, 15), (15, 17), (0, 16), (16, 18), (14, 19),
    (19, 20), (14, 21), (11, 22), (22, 23), (11, 24),
)

# Joint j of a mirrored image is joint BODY_25_FLIP[j] of the original (left <-> right).
BODY_25_FLIP = (0, 1, 5, 6, 7, 2, 3, 4, 8, 12, 13, 14, 9, 10, 11, 16, 15, 18, 17, 22, 23, 24, 19, 20, 21)

SMPL_JOINTS = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hand", "right_hand",
)
# An approximate SMPL neutral rest skeleton (T-pose, metres, y up, pelvis at the origin): the sample's
# synthetic body and the BVH export without a body model use it.
SMPL_REST = (
    [0.00, 0.00, 0.00], [0.07, -0.09, 0.00], [-0.07, -0.09, 0.00], [0.00, 0.11, -0.01],
    [0.09, -0.47, 0.01], [-0.09, -0.47, 0.01], [0.00, 0.24, 0.00], [0.09, -0.87, -0.03],
    [-0.09, -0.87, -0.03], [0.00, 0.30, 0.01], [0.11, -0.93, 0.09], [-0.11, -0.93, 0.09],
    [0.00, 0.50, -0.01], [0.07, 0.42, 0.00], [-0.07, 0.42, 0.00], [0.00, 0.58, 0.02],
    [0.17, 0.44, -0.01], [-0.17, 0.44, -0.01], [0.42, 0.42, -0.03], [-0.42, 0.42, -0.03],
    [0.67, 0.43, -0.02], [-0.67, 0.43, -0.02], [0.75, 0.43, -0.03], [-0.75, 0.43, -0.03],
)

# Axis-angle values per frame: the global orientation (3), then the body joints (SMPL 23, SMPL-X 21).
POSE_SIZE = {"smpl": 72, "smplx": 66}
BODY_POSE_SIZE = {model: size - 3 for model, size in POSE_SIZE.items()}

SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)

# Feet in the SMPL joint order (ankles, feet) and in BODY_25 (ankles, toes, heels): they define the ground.
SMPL_FEET = (7, 8, 10, 11)
BODY_25_FEET = (11, 14, 19, 20, 21, 22, 23, 24)

# SMPL-X: the 22 body joints of SMPL, then jaw, eyes and 15 joints per hand.
SMPLX_PARENTS = SMPL_PARENTS[:22] + (15, 15, 15) + tuple(
    (wrist if k == 0 else 25 + 15 * s + 3 * f + k - 1)
    for s, wrist in enumerate((20, 21)) for f in range(5) for k in range(3)
)

# Index into the smplx output joints for each BODY_25 joint (SMPLify-X / PROX smpl_to_openpose).
SMPL_TO_BODY_25 = (24, 12, 17, 19, 21, 16, 18, 20, 0, 2, 5, 8, 1, 4, 7, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34)
SMPLX_TO_BODY_25 = (55, 12, 17, 19, 21, 16, 18, 20, 0, 2, 5, 8, 1, 4, 7, 56, 57, 58, 59, 60, 61, 62, 63, 64, 65)

# The vertex each SMPL-X extra joint is read from, in smplx's order: nose, reye, leye, rear, lear,
# LBigToe, LSmallToe, LHeel, RBigToe, RSmallToe, RHeel (smplx vertex_ids.py).
SMPLX_EXTRA_VERTICES = (9120, 9929, 9448, 616, 6, 5770, 5780, 8846, 8463, 8474, 8635)
# The BODY_25 joint each extra stands for, in the same order.
EXTRA_BODY_25 = (0, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24)

