"""The viewer contract the pipeline talks to, a viewer that does nothing, and the Rerun config.

Light on purpose (numpy and core only): the CLI and the config loader import it for --help.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np
from tsmap.core import ConfigError, DepthFrame, PoseEstimate, StereoFrame
from tsmap.core.config import check_literals

RerunMode = Literal["save", "spawn", "connect", "serve"]
"""The ways a RerunViewer can deliver its data."""
RERUN_MODES: tuple[str, ...] = typing.get_args(RerunMode)

DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"
"""Where connect mode looks for a running viewer when no URL is given."""


@runtime_checkable
class Viewer(Protocol):
    """What the pipeline calls; every method returns quickly and never raises on data."""

    def log_frame(
        self,
        frame: StereoFrame,
        depth: DepthFrame,
        pose: PoseEstimate,
        timings_ms: dict[str, float],
        pose_error: dict[str, float] | None = None,
        gt_world_from_cam: np.ndarray | None = None,
    ) -> None:
        """Log one processed frame: images, depth, camera pose, trajectories, timings."""
        ...

    def log_map(self, points: np.ndarray, colors: np.ndarray, frame_index: int) -> None:
        """Log the fused cloud so far (Nx3 float32 metres in world, Nx3 uint8 RGB)."""
        ...

    def log_mesh(
        self,
        vertices: np.ndarray,
        triangles: np.ndarray,
        colors: np.ndarray | None,
        normals: np.ndarray | None = None,
    ) -> None:
        """Log the final mesh (Vx3 float, Tx3 int, Vx3 uint8 or float in [0, 1], Vx3 float)."""
        ...

    def log_metrics(self, metrics: dict) -> None:
        """Log the final metrics (nested dicts of numbers/strings)."""
        ...

    def revise_trajectory(self, world_from_cams: list[np.ndarray]) -> None:
        """Redraw the whole path after the pose source revised earlier frames' poses."""
        ...

    def log_loops(self, segments: np.ndarray, frame_index: int) -> None:
        """Draw the accepted loop closures so far ((N, 2, 3): each loop's two keyframe
        positions) at ``frame_index``."""
        ...

    def close(self) -> None:
        """Flush everything and release files, connections and servers. Idempotent."""
        ...

    def finish(self) -> None:
        """Flush everything and take no more data, but keep serving what was logged (serve
        mode: a browser opened later still gets the run); close() then releases it."""
        ...

    web_url: str | None
    """Serve mode: the web viewer's URL, for the user to open; None elsewhere."""


class ViewerBase:
    """Defaults of the optional parts of :class:`Viewer`, for viewers that do not need them:
    no web address, nothing to redraw, and use as a context manager."""

    web_url: str | None = None

    def revise_trajectory(self, world_from_cams: list[np.ndarray]) -> None:
        return None

    def log_loops(self, segments: np.ndarray, frame_index: int) -> None:
        return None

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        return None

    def finish(self) -> None:
        self.close()


class NullViewer(ViewerBase):
    """A viewer that drops everything (``--viewer none``); costs a method call per frame."""

    def log_frame(
        self,
        frame: StereoFrame,
        depth: DepthFrame,
        pose: PoseEstimate,
        timings_ms: dict[str, float],
        pose_error: dict[str, float] | None = None,
        gt_world_from_cam: np.ndarray | None = None,
    ) -> None:
        return None

    def log_map(self, points: np.ndarray, colors: np.ndarray, frame_index: int) -> None:
        return None

    def log_mesh(
        self,
        vertices: np.ndarray,
        triangles: np.ndarray,
        colors: np.ndarray | None,
        normals: np.ndarray | None = None,
    ) -> None:
        return None

    def log_metrics(self, metrics: dict) -> None:
        return None


@dataclass
class RerunConfig:
    """How the Rerun viewer receives the run and how much of each frame it gets."""

    # --- user settings
    url: str | None = None
    """Connect mode: the viewer's gRPC URL; None means rerun+http://127.0.0.1:9876/proxy."""
    web_port: int = 9090
    """Serve mode: the HTTP port of the web viewer on 127.0.0.1; 0 picks a free port."""
    map_every: int = 10
    """The pipeline logs the fused cloud every this many frames (0 = only at the end)."""
    serve_after_s: float | None = None
    """Serve mode: how long the viewer keeps serving after a complete run, in seconds (Ctrl-C
    ends it sooner; .inf: until Ctrl-C; 0: it stops with the run). None: until Ctrl-C when
    stdin and stdout are terminals, else 0 (scripts and CI never wait)."""

    # --- advanced
    grpc_port: int = 9876
    """Serve/spawn mode: the gRPC port on 127.0.0.1; 0 picks a free port."""
    image_scale: float = 0.5
    """Scale of the left image logged per frame, in (0, 1] (JPEG-encoded it costs little)."""
    mode: RerunMode = "save"
    """"save" (write an .rrd file), "spawn" (start the desktop viewer), "connect" (stream to a
    running viewer at ``url``) or "serve" (host gRPC + the web viewer on localhost)."""
    path: str | None = None
    """The .rrd file of save mode (the app passes <run>/recording.rrd)."""
    depth_scale: float = 0.25
    """Scale of the logged disparity and depth maps, in (0, 1]. Depth is raw uint16 and a noisy
    colour-mapped disparity compresses poorly, so this sets most of the bytes per frame
    (at 1242x375, 0.25: about 75 KB for both, 0.5: about 300 KB)."""
    max_map_points: int = 300_000
    """The logged cloud is thinned uniformly to at most this many points."""
    jpeg_quality: int | None = 85
    """JPEG quality (1-100) of the logged left image and disparity map; None logs them raw."""
    max_depth_m: float = 80.0
    """Upper end of the depth colour map, at most 255; deeper pixels are logged as invalid."""
    max_trajectory_points: int = 2000
    """Each frame re-logs the whole path; older points are thinned beyond this many so the cost
    per frame stays bounded on long drives."""
    connect_timeout_s: float = 2.0
    """Connect/spawn mode: how long to wait for the viewer's port to answer before giving up."""
    announce: bool = False
    """Serve mode: also print the web viewer URL to stderr (it is always logged and exposed
    as ``viewer.web_url``, which the app prints)."""

    def __post_init__(self) -> None:
        check_literals(self)
        for name in ("image_scale", "depth_scale"):
            value = float(getattr(self, name))
            if not 0.0 < value <= 1.0:
                raise ConfigError.field(name, value, "a scale in (0, 1]")
        if self.jpeg_quality is not None and not 1 <= int(self.jpeg_quality) <= 100:
            raise ConfigError.field("jpeg_quality", self.jpeg_quality, "1-100 or null")
        for name in ("grpc_port", "web_port"):
            port = int(getattr(self, name))
            if not 0 <= port <= 65535:
                raise ConfigError.field(name, port, "a port 0-65535")
        if self.serve_after_s is not None and not float(self.serve_after_s) >= 0:
            raise ConfigError.field("serve_after_s", self.serve_after_s, ">= 0, .inf or null")
        if self.map_every < 0:
            raise ConfigError.field("map_every", self.map_every, ">= 0")
        if self.max_map_points < 1:
            raise ConfigError.field("max_map_points", self.max_map_points, ">= 1")
        if self.max_trajectory_points < 2:
            raise ConfigError.field("max_trajectory_points", self.max_trajectory_points, ">= 2")
        if not 0 < self.max_depth_m <= 255:
            # Depth is logged as uint16 in 1/256 m.
            raise ConfigError.field("max_depth_m", self.max_depth_m, "in (0, 255]")
        if self.connect_timeout_s <= 0:
            raise ConfigError.field("connect_timeout_s", self.connect_timeout_s, "> 0")
