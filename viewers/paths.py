"""Entity paths and timeline names of a tsmap recording, in one place.

Everything spatial lives under ``world`` (right-down-forward, the camera convention), so one
3D view shows the camera, its images, the trajectories and the map together. The time series
live at the top level, one view per group.
"""

from __future__ import annotations

import re

WORLD = "world"
"""Root of the 3D scene; carries ``ViewCoordinates.RDF`` (static)."""

CAMERA = "world/camera"
"""The left camera: ``Transform3D`` world_from_cam per frame (parent-from-child)."""

CAMERA_IMAGE = "world/camera/image"
"""The ``Pinhole`` of the (downscaled) left camera (static); the images below sit on it."""

LEFT_IMAGE = "world/camera/image/rgb"
"""The left colour image (JPEG-encoded unless configured otherwise)."""

DEPTH_CAMERA = "world/camera/depth"
"""The ``Pinhole`` of the depth image (static): the same camera at the depth's own resolution,
which may be coarser than the colour image's."""

DEPTH_IMAGE = "world/camera/depth/image"
"""The depth image (``DepthImage``), back-projected into 3D by the viewer under its Pinhole."""

DISPARITY_IMAGE = "disparity"
"""The disparity, colour-mapped (turbo, black = invalid); outside ``world`` on purpose so it
is never mistaken for depth and back-projected."""

TRAJECTORY_ESTIMATED = "world/trajectory/estimated"
"""The estimated camera path so far (``LineStrips3D``)."""

TRAJECTORY_GROUND_TRUTH = "world/trajectory/ground_truth"
"""The ground-truth camera path so far, when the source has one (``LineStrips3D``)."""

LOOP_EDGES = "world/trajectory/loops"
"""Each accepted loop closure: a segment between the two keyframes it joined, at their
corrected positions (``LineStrips3D``), redrawn at each correction."""

MAP_CLOUD = "world/map/cloud"
"""The fused point cloud (``Points3D``), logged every ``map_every`` frames."""

MAP_MESH = "world/map/mesh"
"""The final mesh (``Mesh3D``), logged once at the end."""

TIMINGS = "timings"
"""Group of per-stage timings: ``timings/<stage>`` (``Scalars``, milliseconds)."""

POSE_ERROR = "pose_error"
"""Group of per-frame pose errors: ``pose_error/<name>`` (``Scalars``)."""

POSE_VALID = "pose/valid"
"""1 when the pose source reported a valid pose for the frame, else 0 (``Scalars``)."""

POSE_SOURCE = "pose/source"
"""What gave the frame's pose (``TextLog``): the source's name, or for ``vo+kiss`` the
frame's winner (vo, fused, kiss, prior)."""

METRICS = "metrics"
"""Final metrics as a Markdown ``TextDocument``."""

TIMELINE_FRAME = "frame"
"""Sequence timeline: the frame index."""

TIMELINE_TIME = "time"
"""Time timeline: the frame timestamp (a timestamp for epoch times, a duration otherwise)."""

_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]+")


def child(group: str, name: str) -> str:
    """``group/name`` with ``name`` reduced to one safe path part (``pose err`` -> ``pose_err``)."""
    part = _UNSAFE.sub("_", str(name)).strip("_") or "unnamed"
    return f"{group}/{part}"


def timing_path(stage: str) -> str:
    """Entity path of the timing series of ``stage``."""
    return child(TIMINGS, stage)


def pose_error_path(name: str) -> str:
    """Entity path of the pose-error series ``name``."""
    return child(POSE_ERROR, name)
