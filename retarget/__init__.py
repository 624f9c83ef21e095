"""Inspire hand <-> MANO retargeting: kinematics of both hands and batched, differentiable solvers.

Public API: `inspire_fk`, `mano_fk`, `inspire_to_mano`, `mano_to_inspire` (all jit- and vmap-able), plus the
keypoint solver, sequence solver, frames and model loading helpers below.
"""
from .frames import base_to_camera, hand_orient, wrist_correction, wrist_in_camera
from .inspire import ACTUATED, JOINTS, KEYPOINTS, TIPS, InspireConfig, expand, inspire_fk, limits, load_config
from .mano import Skeleton, builtin_skeleton, load_mano, mano_fk, mirror_pose
from .solve import inspire_to_mano, keypoints_to_inspire, mano_to_inspire, mano_to_inspire_sequence

__all__ = ["inspire_fk", "mano_fk", "inspire_to_mano", "mano_to_inspire", "keypoints_to_inspire",
           "mano_to_inspire_sequence", "expand", "limits", "load_config", "InspireConfig", "ACTUATED", "JOINTS",
           "KEYPOINTS", "TIPS", "Skeleton", "builtin_skeleton", "load_mano", "mirror_pose", "base_to_camera",
           "wrist_in_camera", "wrist_correction", "hand_orient"]
