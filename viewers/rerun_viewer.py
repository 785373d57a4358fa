"""RerunViewer: streams a tsmap run to Rerun (an .rrd file, the desktop viewer, a running
viewer, or a web viewer served on localhost).

The module imports rerun and cv2 only when a viewer is built, so configs can import
``RerunConfig`` from here cheaply. World-from-camera poses become Rerun parent-from-child
transforms here and nowhere else.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
import uuid
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
from tsmap.core import (
    ConfigError,
    DepthFrame,
    PoseEstimate,
    StereoCalib,
    StereoFrame,
    ViewerError,
)

from . import paths
from .base import DEFAULT_CONNECT_URL, NullViewer, RerunConfig, Viewer, ViewerBase
from .network import (
    find_viewer_executable,
    free_port,
    parse_grpc_url,
    port_answers,
    port_is_free,
)

__all__ = [
    "APPLICATION_ID",
    "DEPTH_UNITS_PER_METER",
    "RerunConfig",
    "RerunViewer",
    "build_blueprint",
    "colorize_disparity",
    "free_port",
    "open_viewer",
]

log = logging.getLogger("tsmap.viewers")

APPLICATION_ID = "tsmap"
"""Rerun application id of every tsmap recording (blueprints are keyed by it)."""

DEPTH_UNITS_PER_METER = 256.0
"""Depth is logged as uint16 in 1/256 m (4 mm steps up to 256 m): half the bytes of float32
and finer than any stereo depth at range."""

# Time stamps above this are seconds since the Unix epoch (KITTI raw); below, seconds since
# the start of the sequence (logged as a duration so the viewer does not show 1970).
_EPOCH_THRESHOLD_S = 1e8

# How long a freshly spawned desktop viewer gets to fail at opening its window.
_SPAWN_SETTLE_S = 1.5


def colorize_disparity(disparity: np.ndarray, valid: np.ndarray | None, max_disparity: float,
                       rgb: bool = True) -> np.ndarray:
    """HxWx3 uint8 turbo colour map of ``disparity`` over [0, max_disparity]; invalid is black.

    ``rgb=False`` returns OpenCV's BGR order (what cv2.imencode wants).
    """
    import cv2

    scale = 255.0 / max(float(max_disparity), 1e-6)
    # nan_to_num: a NaN from the network must not turn into an arbitrary uint8.
    grey = np.clip(np.nan_to_num(disparity, nan=0.0, posinf=0.0, neginf=0.0) * scale, 0, 255)
    out = cv2.applyColorMap(grey.astype(np.uint8), cv2.COLORMAP_TURBO)
    invalid = ~np.isfinite(disparity) | (disparity <= 0)
    if valid is not None:
        invalid |= ~valid.astype(bool)
    out[invalid] = 0
    if rgb:
        out = out[..., ::-1]
    return np.ascontiguousarray(out)


def build_blueprint() -> Any:
    """The default layout: the 3D scene beside the image views over the time-series plots."""
    import rerun.blueprint as rrb

    image_views = rrb.Vertical(
        rrb.Spatial2DView(
            name="Left image", origin=paths.CAMERA_IMAGE, contents=f"{paths.LEFT_IMAGE}/**"
        ),
        rrb.Spatial2DView(name="Disparity", origin=paths.DISPARITY_IMAGE),
        rrb.Spatial2DView(
            name="Depth", origin=paths.DEPTH_CAMERA, contents=f"{paths.DEPTH_IMAGE}/**"
        ),
    )
    plots = rrb.Tabs(
        rrb.TimeSeriesView(name="Stage timings (ms)", origin=paths.TIMINGS),
        rrb.TimeSeriesView(name="Pose error", origin=paths.POSE_ERROR),
        rrb.TimeSeriesView(name="Pose valid", origin=paths.POSE_VALID),
        rrb.TextLogView(name="Pose source", origin=paths.POSE_SOURCE),
        rrb.TextDocumentView(name="Metrics", origin=paths.METRICS),
    )
    layout = rrb.Horizontal(
        rrb.Spatial3DView(name="3D map", origin=paths.WORLD),
        rrb.Vertical(image_views, plots, row_shares=[3, 2]),
        column_shares=[3, 2],
    )
    # Side panels collapsed: the views need the room; the time panel stays as a compact bar.
    return rrb.Blueprint(
        layout,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )


def _thin(points: np.ndarray, limit: int) -> np.ndarray:
    """Uniformly thinned rows of ``points``, at most ``limit`` of them, first and last kept."""
    n = len(points)
    if n <= limit:
        return points
    idx = np.linspace(0, n - 1, limit).round().astype(np.int64)
    return points[idx]


def _as_rgb_u8(colors: np.ndarray | None, n: int) -> np.ndarray | None:
    if colors is None:
        return None
    colors = np.asarray(colors)
    if colors.shape != (n, 3) and colors.shape != (n, 4):
        return None
    if colors.dtype != np.uint8:
        # Open3D hands colours as floats in [0, 1].
        colors = np.clip(np.asarray(colors, dtype=np.float64) * 255.0 + 0.5, 0, 255).astype(
            np.uint8
        )
    return colors


def _as_float(value: Any) -> float | None:
    """``value`` as a float, or None for None and anything not a number (skipped, not fatal)."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def _flatten(metrics: dict, prefix: str = "") -> list[tuple[str, Any]]:
    rows: list[tuple[str, Any]] = []
    for key, value in metrics.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            rows.extend(_flatten(value, f"{name}."))
        else:
            rows.append((name, value))
    return rows


def _format_value(value: Any) -> str:
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.6g}"
    if isinstance(value, (list, tuple)) and len(value) <= 8:
        return ", ".join(_format_value(v) for v in value)
    return str(value).replace("|", "\\|").replace("\n", " ")


class RerunViewer(ViewerBase):
    """Logs a tsmap run to its own ``rr.RecordingStream`` (never the global one).

    Construction connects the sink chosen by ``config.mode`` and logs the static parts (view
    coordinates, the camera's Pinhole, the blueprint); a mode that cannot work here raises
    ViewerError so the caller can fall back to save mode.
    """

    def __init__(self, config: RerunConfig, calib: StereoCalib,
                 recording_name: str = "tsmap") -> None:
        import cv2
        import rerun as rr

        self._rr = rr
        self._cv2 = cv2
        if config.mode == "save" and not config.path:
            raise ConfigError.field("path", config.path, "the .rrd file of save mode")
        self.config = config
        self.calib = calib
        self.web_url: str | None = None
        """Serve mode: the address to open in a browser."""
        self.grpc_url: str | None = None
        """Serve/spawn/connect mode: the gRPC URL the data goes to."""
        self._closed = False
        """No more data is logged (finish() or close())."""
        self._released = False
        self._pinhole_key: tuple | None = None
        self._time_is_epoch: bool | None = None
        self._last_frame: tuple[int, float] | None = None
        self._est_positions: list[np.ndarray] = []
        self._gt_positions: list[np.ndarray] = []
        self._max_disparity: float | None = None

        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
        blueprint = build_blueprint()
        try:
            self._open_sink(blueprint)
        except ViewerError:
            self.rec.disconnect()
            raise
        except Exception as exc:  # rerun raises plain RuntimeError/ValueError from its sinks
            self.rec.disconnect()
            raise ViewerError(f"Rerun {config.mode} mode failed: {exc}".splitlines()[0]) from exc
        self.rec.send_recording_name(recording_name)
        self.rec.log(paths.WORLD, rr.ViewCoordinates.RDF, static=True)
        self._log_pinholes(calib, calib.width, calib.height)

    # ----------------------------------------------------------------------------- sinks
    def _open_sink(self, blueprint: Any) -> None:
        rr, cfg = self._rr, self.config
        if cfg.mode == "save":
            path = Path(cfg.path)  # __init__ checked that save mode has one
            if not path.parent.is_dir():
                raise ViewerError(f"{path.parent}: folder for the recording does not exist")
            if not os.access(path.parent, os.W_OK):
                raise ViewerError(f"{path.parent}: folder for the recording is not writable")
            self.rec.save(str(path), default_blueprint=blueprint)
        elif cfg.mode == "connect":
            url = cfg.url or DEFAULT_CONNECT_URL
            host, port = parse_grpc_url(url)
            # connect_grpc returns at once and buffers silently when nothing listens, so ask
            # the port first: a user who asked for a live view must hear that there is none.
            if not port_answers(host, port, cfg.connect_timeout_s):
                raise ViewerError(
                    f"no Rerun viewer answers at {url} (start one with `rerun`, or use "
                    "--viewer save/serve)"
                )
            self.rec.connect_grpc(url, default_blueprint=blueprint)
            self.grpc_url = url
        elif cfg.mode == "spawn":
            if sys.platform.startswith("linux") and not (
                os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
            ):
                raise ViewerError(
                    "cannot spawn the Rerun desktop viewer: no display (DISPLAY/WAYLAND_DISPLAY "
                    "unset); use --viewer serve or save"
                )
            exe = find_viewer_executable()
            if exe is None:
                raise ViewerError(
                    "cannot spawn the Rerun desktop viewer: no `rerun` executable on PATH "
                    "(it comes with rerun-sdk)"
                )
            port = cfg.grpc_port or free_port()
            # recording= matters: without it rr.spawn looks at the global recording, finds
            # none and silently does nothing.
            rr.spawn(port=port, connect=False, executable_path=exe, hide_welcome_screen=True,
                     recording=self.rec)
            # The viewer binds its port before it opens a window, and exits when the window
            # fails (a bad DISPLAY), so ask again after it had time to try.
            alive = port_answers("127.0.0.1", port, cfg.connect_timeout_s)
            if alive:
                time.sleep(_SPAWN_SETTLE_S)
                alive = port_answers("127.0.0.1", port, cfg.connect_timeout_s)
            if not alive:
                raise ViewerError(
                    f"the Rerun desktop viewer ({exe}) did not start listening on port {port} "
                    "(no usable display?); use --viewer serve or save"
                )
            url = f"rerun+http://127.0.0.1:{port}/proxy"
            self.rec.connect_grpc(url, default_blueprint=blueprint)
            self.grpc_url = url
        elif cfg.mode == "serve":
            grpc_port = cfg.grpc_port or free_port()
            web_port = cfg.web_port or free_port()
            for name, port in (("gRPC", grpc_port), ("web viewer", web_port)):
                if not port_is_free(port):
                    raise ViewerError(f"port {port} for the Rerun {name} is already in use")
            uri = self.rec.serve_grpc(grpc_port=grpc_port, default_blueprint=blueprint)
            rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=uri)
            self.grpc_url = uri
            # With open_browser=False the page does not learn connect_to: it goes in the URL.
            self.web_url = f"http://127.0.0.1:{web_port}/?url={quote(uri, safe='')}"
            log.info("Rerun web viewer: %s", self.web_url)
            if cfg.announce:
                print(f"Rerun web viewer: open {self.web_url}", file=sys.stderr, flush=True)

    # ----------------------------------------------------------------------------- helpers
    @staticmethod
    def _scaled_size(width: int, height: int, scale: float) -> tuple[int, int]:
        return max(1, int(round(width * scale))), max(1, int(round(height * scale)))

    def _log_pinholes(self, calib: StereoCalib, width: int, height: int) -> None:
        """(Re-)log the static Pinholes of the colour and depth images for a ``width`` x
        ``height`` input, only when calibration or size changed."""
        key = (calib, width, height)
        if key == self._pinhole_key:
            return
        for path, scale in ((paths.CAMERA_IMAGE, self.config.image_scale),
                            (paths.DEPTH_CAMERA, self.config.depth_scale)):
            w, h = self._scaled_size(width, height, scale)
            small = calib.resized(w, h)
            self.rec.log(
                path,
                self._rr.Pinhole(
                    image_from_camera=small.K,
                    resolution=[w, h],
                    camera_xyz=self._rr.ViewCoordinates.RDF,
                    image_plane_distance=1.0,
                ),
                static=True,
            )
        self._pinhole_key = key

    def _downscale(self, image: np.ndarray, size: tuple[int, int], interpolation: int
                   ) -> np.ndarray:
        """``image`` resized to ``size`` (w, h); unchanged when it already has that size."""
        cv2 = self._cv2
        if (image.shape[1], image.shape[0]) == size:
            return image
        sx, sy = size[0] / image.shape[1], size[1] / image.shape[0]
        k = round(1.0 / sx)
        if k > 1 and abs(sx * k - 1.0) < 0.02 and abs(sy * k - 1.0) < 0.02:
            if interpolation == cv2.INTER_NEAREST:
                # Sample the middle of each k x k block: the pixel-centre mapping the scaled
                # Pinhole assumes (cv2's nearest takes the block's corner, k/2 px off).
                out = image[k // 2 :: k, k // 2 :: k][: size[1], : size[0]]
            else:
                # An integer factor given as fx/fy takes OpenCV's fast INTER_AREA path (far
                # faster than an explicit size such as 375 -> 188 rows, which is inexact;
                # docs/experiments/network-speed.md).
                out = cv2.resize(image, None, fx=1.0 / k, fy=1.0 / k,
                                 interpolation=interpolation)
            if (out.shape[1], out.shape[0]) == size:
                return np.ascontiguousarray(out)
        return cv2.resize(image, size, interpolation=interpolation)

    def _set_time(self, index: int, timestamp_s: float | None) -> None:
        self.rec.set_time(paths.TIMELINE_FRAME, sequence=int(index))
        if timestamp_s is None or not math.isfinite(timestamp_s):
            self.rec.disable_timeline(paths.TIMELINE_TIME)
            return
        if self._time_is_epoch is None:
            # A timeline keeps one type for the whole recording: decide on the first frame.
            self._time_is_epoch = timestamp_s > _EPOCH_THRESHOLD_S
        if self._time_is_epoch:
            self.rec.set_time(paths.TIMELINE_TIME, timestamp=float(timestamp_s))
        else:
            self.rec.set_time(paths.TIMELINE_TIME, duration=float(timestamp_s))

    def _set_time_for_index(self, frame_index: int) -> None:
        if self._last_frame is not None and self._last_frame[0] == frame_index:
            self._set_time(*self._last_frame)
        else:
            self._set_time(frame_index, None)

    def _encode_color(self, image_rgb_or_bgr: np.ndarray, is_bgr: bool) -> Any:
        rr, cv2, q = self._rr, self._cv2, self.config.jpeg_quality
        if q is None:
            return rr.Image(image_rgb_or_bgr, color_model="BGR" if is_bgr else "RGB")
        bgr = image_rgb_or_bgr if is_bgr else cv2.cvtColor(image_rgb_or_bgr, cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(q)])
        if not ok:
            return rr.Image(image_rgb_or_bgr, color_model="BGR" if is_bgr else "RGB")
        return rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg")

    def _log_strip(self, path: str, positions: list[np.ndarray], color: tuple[int, int, int]
                   ) -> None:
        if len(positions) < 2:
            return
        strip = _thin(np.asarray(positions, dtype=np.float32), self.config.max_trajectory_points)
        self.rec.log(
            path,
            self._rr.LineStrips3D([strip], colors=[color], radii=self._rr.Radius.ui_points(2.0)),
        )

    # ----------------------------------------------------------------------------- protocol
    def log_frame(
        self,
        frame: StereoFrame,
        depth: DepthFrame,
        pose: PoseEstimate,
        timings_ms: dict[str, float],
        pose_error: dict[str, float] | None = None,
        gt_world_from_cam: np.ndarray | None = None,
    ) -> None:
        """Log one frame on the "frame" and "time" timelines."""
        if self._closed:
            return
        rr, cv2, rec = self._rr, self._cv2, self.rec
        self._set_time(frame.index, frame.timestamp_s)
        self._last_frame = (int(frame.index), float(frame.timestamp_s))

        height, width = frame.left.shape[:2]
        self._log_pinholes(frame.calib, width, height)
        image_size = self._scaled_size(width, height, self.config.image_scale)
        depth_size = self._scaled_size(width, height, self.config.depth_scale)

        left = self._downscale(frame.left, image_size, cv2.INTER_AREA)
        rec.log(paths.LEFT_IMAGE, self._encode_color(np.ascontiguousarray(left), is_bgr=False))

        # Nearest, not area: averaging across a depth edge or into invalid pixels would invent
        # surfaces between fore- and background. Masking after the resize touches 1/16 of the
        # pixels at depth_scale 0.25.
        nearest = cv2.INTER_NEAREST
        valid = self._downscale(np.asarray(depth.valid, dtype=bool).view(np.uint8), depth_size,
                                nearest).astype(bool)
        disparity = self._downscale(np.asarray(depth.disparity, dtype=np.float32), depth_size,
                                    nearest)
        depth_m = self._downscale(np.asarray(depth.depth_m, dtype=np.float32), depth_size, nearest)
        disparity = np.where(valid, disparity, np.float32(0.0))
        depth_m = np.where(valid, depth_m, np.float32(0.0))

        if self._max_disparity is None:
            good = disparity[np.isfinite(disparity) & (disparity > 0)]
            if good.size:
                # Fixed after the first frame so colours mean the same distance all run long.
                self._max_disparity = float(np.percentile(good, 99.0)) * 1.2
        max_disp = self._max_disparity if self._max_disparity else 1.0
        colored = colorize_disparity(disparity, None, max_disp, rgb=False)
        rec.log(paths.DISPARITY_IMAGE, self._encode_color(colored, is_bgr=True))

        keep = np.isfinite(depth_m) & (depth_m > 0) & (depth_m <= self.config.max_depth_m)
        depth_u16 = np.zeros(depth_m.shape, dtype=np.uint16)
        depth_u16[keep] = np.round(depth_m[keep] * DEPTH_UNITS_PER_METER).astype(np.uint16)
        rec.log(
            paths.DEPTH_IMAGE,
            rr.DepthImage(
                depth_u16,
                meter=DEPTH_UNITS_PER_METER,
                colormap="turbo",
                # In the image's own units (checked in the web viewer: metres saturate it).
                depth_range=[0.0, float(self.config.max_depth_m) * DEPTH_UNITS_PER_METER],
            ),
        )

        world_from_cam = np.asarray(pose.world_from_cam, dtype=np.float64)
        rec.log(
            paths.CAMERA,
            rr.Transform3D(translation=world_from_cam[:3, 3], mat3x3=world_from_cam[:3, :3]),
        )
        self._est_positions.append(world_from_cam[:3, 3].copy())
        self._log_strip(paths.TRAJECTORY_ESTIMATED, self._est_positions, (255, 140, 0))

        gt = gt_world_from_cam if gt_world_from_cam is not None else frame.gt_world_from_cam
        if gt is not None:
            self._gt_positions.append(np.asarray(gt, dtype=np.float64)[:3, 3].copy())
            self._log_strip(paths.TRAJECTORY_GROUND_TRUTH, self._gt_positions, (40, 200, 80))

        rec.log(paths.POSE_VALID, rr.Scalars(1.0 if pose.valid else 0.0))
        rec.log(paths.POSE_SOURCE, rr.TextLog(str(pose.source)))
        for stage, ms in timings_ms.items():
            value = _as_float(ms)
            if value is not None:
                rec.log(paths.timing_path(stage), rr.Scalars(value))
        for name, err in (pose_error or {}).items():
            value = _as_float(err)
            if value is not None:
                rec.log(paths.pose_error_path(name), rr.Scalars(value))

    def revise_trajectory(self, world_from_cams: list[np.ndarray]) -> None:
        """Replace the estimated path so far (the pose source revised earlier poses); it is
        drawn with the next frame. The cameras logged on the timeline keep the poses they had
        when they were logged."""
        self._est_positions = [np.asarray(T, dtype=np.float64)[:3, 3].copy()
                               for T in world_from_cams]

    def log_loops(self, segments: np.ndarray, frame_index: int) -> None:
        """Draw the loop closures and the revised path now (a correction has just moved it)."""
        if self._closed:
            return
        segs = np.asarray(segments, dtype=np.float32).reshape(-1, 2, 3)
        self._set_time_for_index(int(frame_index))
        self.rec.log(paths.LOOP_EDGES,
                     self._rr.LineStrips3D(list(segs), colors=(230, 40, 200),
                                           radii=self._rr.Radius.ui_points(2.0)))
        self._log_strip(paths.TRAJECTORY_ESTIMATED, self._est_positions, (255, 140, 0))

    def log_map(self, points: np.ndarray, colors: np.ndarray, frame_index: int) -> None:
        """Log the fused cloud at ``frame_index`` (thinned to ``max_map_points``)."""
        if self._closed:
            return
        points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        colors_u8 = _as_rgb_u8(colors, len(points))
        stride = max(1, math.ceil(len(points) / self.config.max_map_points))
        if stride > 1:
            points = points[::stride]
            colors_u8 = colors_u8[::stride] if colors_u8 is not None else None
        self._set_time_for_index(int(frame_index))
        self.rec.log(
            paths.MAP_CLOUD,
            self._rr.Points3D(points, colors=colors_u8, radii=self._rr.Radius.ui_points(1.5)),
        )

    def log_mesh(
        self,
        vertices: np.ndarray,
        triangles: np.ndarray,
        colors: np.ndarray | None,
        normals: np.ndarray | None = None,
    ) -> None:
        """Log the final mesh at the last logged frame."""
        if self._closed:
            return
        vertices = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
        triangles = np.asarray(triangles, dtype=np.uint32).reshape(-1, 3)
        normals_arr = None
        if normals is not None:
            normals_arr = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
            if len(normals_arr) != len(vertices):
                normals_arr = None
        if self._last_frame is not None:
            self._set_time(*self._last_frame)
        self.rec.log(
            paths.MAP_MESH,
            self._rr.Mesh3D(
                vertex_positions=vertices,
                triangle_indices=triangles,
                vertex_colors=_as_rgb_u8(colors, len(vertices)),
                vertex_normals=normals_arr,
            ),
        )

    def log_metrics(self, metrics: dict) -> None:
        """Log the metrics as a Markdown table at the last logged frame."""
        if self._closed:
            return
        lines = ["| metric | value |", "|---|---|"]
        lines += [f"| {name} | {_format_value(v)} |" for name, v in _flatten(metrics)]
        if self._last_frame is not None:
            self._set_time(*self._last_frame)
        self.rec.log(
            paths.METRICS, self._rr.TextDocument("\n".join(lines), media_type="text/markdown")
        )

    def finish(self) -> None:
        """Flush and take no more data; the sinks stay open (in serve mode the servers keep
        serving the whole run to browsers that connect later). Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self.rec.flush(timeout_sec=10.0)
        except Exception as exc:  # a slow or gone viewer must not fail the run at its end
            log.warning("Rerun flush did not finish: %s", exc)

    def close(self) -> None:
        """Flush and disconnect (in serve mode this stops the gRPC server). Idempotent."""
        if self._released:
            return
        self._released = True
        self.finish()
        self.rec.disconnect()



def open_viewer(config: RerunConfig | None, calib: StereoCalib, recording_name: str = "tsmap",
                fallback_path: str | None = None) -> tuple[Viewer, str | None]:
    """The viewer for ``config`` (None -> NullViewer), falling back to save mode.

    When a live mode raises ViewerError and ``fallback_path`` is given, a save-mode viewer
    writing there is returned with a one-line note saying what happened; without a fallback
    the error propagates. Returns (viewer, note or None).
    """
    if config is None:
        return NullViewer(), None
    try:
        return RerunViewer(config, calib, recording_name), None
    except ViewerError as exc:
        if config.mode == "save" or fallback_path is None:
            raise
        from dataclasses import replace

        saved = RerunViewer(replace(config, mode="save", path=str(fallback_path)), calib,
                            recording_name)
        return saved, f"{exc}; recording to {fallback_path} instead"
