"""tsmap.pose: pose sources (stereo VO, KISS-ICP, ground truth, file, identity), keyframes,
trajectory I/O and trajectory metrics.

Importing the package is light: the names below are loaded from their submodules on first
use, so kiss_icp, cv2 and scipy are only imported by the code that needs them.
"""

from __future__ import annotations

from tsmap.core.lazy import lazy_exports

_EXPORTS = {
    "PoseSource": "base",
    "PoseSourceBase": "base",
    "ConstantVelocityPrior": "base",
    "update_with_depth": "base",
    "PoseConfig": "factory",
    "make_pose_source": "factory",
    "POSE_SPECS": "factory",
    "KissIcpConfig": "kiss",
    "KissIcpOdometry": "kiss",
    "VoKissConfig": "combined",
    "VoKissOdometry": "combined",
    "StereoVO": "stereo_vo",
    "StereoVOConfig": "vo_config",
    "GroundTruthPoses": "sources",
    "FilePoses": "sources",
    "IdentityPoses": "sources",
    "KeyframeSelector": "keyframes",
    "KeyframeConfig": "keyframes",
    "read_kitti": "trajectory",
    "write_kitti": "trajectory",
    "read_tum": "trajectory",
    "write_tum": "trajectory",
    "read_trajectory": "trajectory",
    "trajectory_metrics": "metrics",
    "ate": "metrics",
    "endpoint_drift": "metrics",
    "umeyama_alignment": "metrics",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
