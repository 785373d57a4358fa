"""KissIcpOdometry: the pose source that registers each frame's back-projected depth."""

from __future__ import annotations

import numpy as np
from tsmap.core.errors import ConfigError
from tsmap.core.geometry import invert
from tsmap.core.types import DepthFrame, PoseEstimate, StereoCalib, StereoFrame
from tsmap.pose.base import PoseSourceBase, new_stats

from .config import KissIcpConfig
from .local_map import LocalMap
from .offset import FirstFrames, OffsetEstimate, PairFit
from .registration import PointToPlane, Registration, downsample
from .stereo import (
    StereoNoise,
    depth_at_offset,
    disparity_edges,
    stereo_max_depth,
    window_points,
)


class KissIcpOdometry(PoseSourceBase):
    """PoseSource: KISS-ICP registration of each frame's back-projected depth.

    The range, the map and the noise model are set up on the first frame, when the
    calibration is known.
    """

    name = "kiss"
    before_depth = False
    needs_depth = True

    def __init__(self, config: KissIcpConfig | None = None) -> None:
        c = self.config = config or KissIcpConfig()
        self.disparity_offset_px: float = float(c.disparity_offset_px)
        """The offset this source registers with: the configured one, the one ``vo+kiss``
        gives, or the running estimate; the pipeline adds it to the depth when
        ``depth.disparity_offset_px`` is null."""
        self._points_offset = self.disparity_offset_px  # the offset of the last points()
        self._offset = OffsetEstimate(c)
        self._first = FirstFrames(4 * c.disparity_offset_min_gap, c.disparity_offset_replay_px)
        self._frame_index: int | None = None  # the frame update() registers (None: register())
        self._calib: StereoCalib | None = None
        self.max_depth_m: float | None = None
        self.voxel_size_m: float | None = None
        self.noise: StereoNoise | None = None
        self.registration: PointToPlane | None = None
        self.local_map: LocalMap | None = None
        self.pair_fit: PairFit | None = None
        self.last_pose = np.eye(4)
        self.last_delta = np.eye(4)  # prev_from_cur of the last frame (KISS-ICP convention)
        self._motion_given = False  # continue_with_motion: the second frame needs no bootstrap
        self.last_registration: Registration | None = None
        self.stats = new_stats()
        self.stats.update(points=0, diverged=0, too_few_points=0, too_few_inliers=0,
                          map_rejected_points=0)

    def _setup(self, calib: StereoCalib) -> None:
        c = self.config
        if c.max_depth_m is not None:
            max_depth = float(c.max_depth_m)
        else:
            max_depth = min(stereo_max_depth(calib, c.disparity_sigma_px, c.max_depth_sigma_m),
                            c.max_depth_cap_m)
        if max_depth <= c.min_depth_m:
            raise ConfigError(
                f"kiss max depth {max_depth:.2f} m must exceed min depth {c.min_depth_m} m"
            )
        voxel = (c.voxel_size_m if c.voxel_size_m is not None
                 else min(max(max_depth / 100.0, 0.2), 0.5))
        self.max_depth_m, self.voxel_size_m, self._calib = max_depth, voxel, calib
        self.noise = StereoNoise(calib, c.disparity_sigma_px, c.lateral_sigma_px)
        self.registration = PointToPlane(c, self.noise, voxel)
        self.local_map = LocalMap(c, self.noise, self.registration, voxel, max_depth)
        self.pair_fit = PairFit(c, self.noise, self.registration, voxel, max_depth)

    # -- protocol ---------------------------------------------------------------------------
    def prior(self, index: int) -> np.ndarray:
        """cur_from_prev by constant velocity: the inverse of the last prev_from_cur."""
        return invert(self.last_delta)

    def predicted_world_from_cam(self) -> np.ndarray:
        """The constant-velocity guess for the next frame: last_pose @ last_delta."""
        return self.last_pose @ self.last_delta

    def update(self, frame: StereoFrame, depth: DepthFrame | None,
               initial_guess: np.ndarray | None = None) -> PoseEstimate:
        """Register ``depth`` of ``frame``; ``initial_guess`` (world_from_cam) overrides the
        constant-velocity guess. Returns world_from_cam of the left camera."""
        if depth is None:
            raise ValueError("KissIcpOdometry.update needs the frame's depth (needs_depth=True)")
        # One range input for both point sets; the offset's only differs where edges are cut.
        z, valid = self._range_input(frame, depth)
        # While the offset is estimated the points reach past the range window (register()
        # applies it): a frame's points are rescaled when the offset moves, and those the
        # window cut at the old offset would be missing at the new one.
        wide = self._estimating()
        offset_points = None
        if wide and self.config.disparity_offset_edge_px is not None:
            offset_points = self._backproject(frame, z, valid & ~self._edges(depth), wide)
        self._frame_index = int(frame.index)
        try:
            return self.register(self._backproject(frame, z, valid, wide), initial_guess,
                                 offset_points)
        finally:
            self._frame_index = None

    def reset(self) -> None:
        """Drop the map, the motion model and the counters; the next frame is the new origin."""
        self.__init__(self.config)

    @property
    def offset_pending(self) -> bool:
        """True while the offset estimate may still be applied to the first frames (it is
        estimated, not applied yet, and those frames are still held for registering again):
        depth corrected with today's offset would miss it (the pipeline holds it back)."""
        return (self._estimating() and not self._offset.applied
                and self._first.frames is not None)

    @property
    def offset_estimate(self) -> float | None:
        """The running estimate of the offset, applied or not (None before the first pair)."""
        return self._offset.value

    def continue_with_offset(self, offset_px: float) -> None:
        """Start from an offset applied before (a resumed run): registered with from the
        first frame, followed by the estimate from the first pair on."""
        if not self._estimating():
            return
        self.disparity_offset_px = self._points_offset = float(offset_px)
        self._first.offset = float(offset_px)
        self._offset.continue_with(offset_px)

    def continue_with_motion(self, cur_from_prev: np.ndarray) -> None:
        """Register the next frame from the run's last motion. A re-started source holds one
        frame; with no motion known it would try the forward starts of
        ``bootstrap_forward_m``, and along a street one of them can fit the road and the
        walls better than the true step (the track is then lost at the resume point)."""
        self.last_delta = invert(np.asarray(cur_from_prev, dtype=np.float64))
        self._motion_given = True

    def take_revised_poses(self) -> dict[int, np.ndarray]:
        """{frame index: world_from_cam} of earlier frames registered again since the last
        call (the first frames, once the estimated offset is applied), and forget them. Only
        frames given to :meth:`update` have an index; a caller that keeps poses (the
        pipeline: its records, the depths waiting to be fused) replaces theirs with these."""
        revised, self._first.revised = self._first.revised, {}
        return revised

    # -- the frame's points -------------------------------------------------------------------
    def points(self, frame: StereoFrame, depth: DepthFrame, *,
               away_from_edges: bool = False) -> np.ndarray:
        """Camera-frame points (N x 3 float64) this source registers for ``frame``;
        ``away_from_edges``: only those the offset is estimated from (see
        ``disparity_offset_edge_px``)."""
        z, valid = self._range_input(frame, depth)
        if away_from_edges:
            valid = valid & ~self._edges(depth)
        return self._backproject(frame, z, valid)

    def _range_input(self, frame: StereoFrame, depth: DepthFrame
                     ) -> tuple[np.ndarray, np.ndarray]:
        """The depth at the offset this source registers with, and the pixels it may use."""
        if self._calib is None:
            self._setup(frame.calib)
        applied = float(depth.disparity_offset_px or 0.0)
        # Depth the pipeline corrected already (DepthFrame.disparity_offset_px) is kept,
        # unless the offset is estimated here.
        target = applied if applied and not self._estimating() else self.disparity_offset_px
        self._points_offset = target
        return depth_at_offset(frame, depth, target)

    def _edges(self, depth: DepthFrame) -> np.ndarray:
        """The pixels left out of the offset estimate (``disparity_offset_edge_px``)."""
        c = self.config
        if c.disparity_offset_edge_px is None:
            return np.zeros_like(depth.valid)
        return disparity_edges(depth.disparity, depth.valid, c.disparity_offset_edge_px,
                               c.disparity_offset_edge_margin_px)

    def _backproject(self, frame: StereoFrame, z: np.ndarray, valid: np.ndarray,
                     wide: bool = False) -> np.ndarray:
        """Points of the valid pixels inside the range window (``wide``: out to the depth
        the window's far end reaches with ``disparity_offset_max_px`` less disparity)."""
        c = self.config
        return window_points(frame, z, valid, c.min_depth_m, self.max_depth_m, c.stride,
                             c.disparity_offset_max_px if wide else None)

    def _windowed(self, held: np.ndarray, held_opts: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Both point sets inside the range window; the second is the first when it was."""
        def window(pts: np.ndarray) -> np.ndarray:
            z = pts[:, 2]
            return pts[(z > self.config.min_depth_m) & (z <= self.max_depth_m)]

        pts = window(held)
        return pts, (pts if held_opts is held else window(held_opts))

    # -- registration -------------------------------------------------------------------------
    def register(self, points_cam: np.ndarray, initial_guess: np.ndarray | None = None,
                 offset_points: np.ndarray | None = None) -> PoseEstimate:
        """Register camera-frame points against the local map, starting from ``initial_guess``
        (world_from_cam; None: constant velocity), and add them to the map. On too few points,
        too few inliers or divergence the guess is returned with ``valid=False`` and the map
        is left untouched. ``offset_points``: the frame's points the disparity offset is
        estimated from (None: ``points_cam``). Points outside the range window are not
        registered, mapped or fitted; they are held with the frame, to be rescaled when the
        offset moves."""
        if self._calib is None:
            raise RuntimeError("register() before the first update(): the range is not set")
        c, frames = self.config, self.local_map.frames
        # 1. The guess: the caller's, else constant velocity.
        guess = (self.predicted_world_from_cam() if initial_guess is None
                 else np.asarray(initial_guess, dtype=np.float64).reshape(4, 4))
        # 2. The points as given are held (to be rescaled when the offset moves); those
        #    inside the range window are registered, mapped and fitted.
        held = np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 3)
        held_opts = (held if offset_points is None
                     else np.ascontiguousarray(offset_points, dtype=np.float64).reshape(-1, 3))
        pts, opts = self._windowed(held, held_opts)
        # 3. The first frame starts the map at the guess.
        if frames == 0:
            self.stats["frames"] += 1
            if len(downsample(pts, self.voxel_size_m)) < c.min_points:
                self.stats["too_few_points"] += 1
                return self._fail(guess)
            return self._add(pts, opts, held, guess)
        # 4. Register against the map; the second frame, with no velocity known yet, tries
        #    forward starts (a street cloud slides along the road: started at rest, ICP
        #    stays at rest).
        bootstrap = (frames == 1 and initial_guess is None and not self._motion_given
                     and bool(c.bootstrap_forward_m))
        reg = self.align(pts, guess, bootstrap=bootstrap)
        # 5. Too few points or inliers, or a jump from the guess: the guess, marked invalid.
        if not self.check(reg, guess):
            return self._fail(guess)
        if self._estimating() and self.pair_fit.due(frames):
            # 6. Fit the offset to the first view; when the applied offset moves, the frame's
            #    points move with it.
            view_from_cam = invert(self.pair_fit.view.world_from_cam) @ reg.world_from_cam
            delta = self._follow_offset(opts, view_from_cam)
            if delta:
                same = held_opts is held
                held = self.noise.rescaled(held, delta)
                held_opts = held if same else self.noise.rescaled(held_opts, delta)
                pts, opts = self._windowed(held, held_opts)
            # 7. Once the offset is applied, the first frames are registered again each
            #    time it has moved on since they last were (and this frame after them).
            if self._offset.applied and self._first.due(self.disparity_offset_px):
                return self._replay(held)
        # 8. The frame joins the map at its registered pose.
        return self._add(pts, opts, held, reg.world_from_cam)

    def align(self, points_cam: np.ndarray, guess: np.ndarray, *, bootstrap: bool = False,
              prior_information: np.ndarray | None = None,
              data_weight: float = 1.0) -> Registration:
        """Register points against the map from ``guess`` without changing the map.

        ``prior_information`` (6 x 6, over the camera position and rotation in world axes)
        adds a Gaussian prior around ``guess``. ``data_weight`` scales the information of the
        map residuals against it (1 / the square of how much larger ICP's real errors are
        than its formal ones). ``bootstrap`` tries the forward starts of
        ``bootstrap_forward_m``.
        """
        if self.local_map is None:
            raise RuntimeError("align() needs a first frame")
        c = self.config
        self.stats["frames"] += 1
        source = downsample(np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 3),
                            self.voxel_size_m * c.source_voxel_factor)
        self.stats["points"] += int(len(source))
        surfels = self.local_map.take_surfels()
        if len(source) < c.min_points or min(map(len, surfels)) < c.min_points // 4:
            return Registration(guess.copy(), 0, int(len(source)), np.zeros((6, 6)), 0)
        return self.registration.register(surfels, source, guess, bootstrap=bootstrap,
                                          prior_information=prior_information,
                                          data_weight=data_weight)

    def check(self, reg: Registration, guess: np.ndarray) -> bool:
        """Whether a registration is usable; counts the reason when it is not."""
        failure = self.registration.failure(reg, guess)
        if failure:
            self.stats[failure] += 1
            return False
        self.last_registration = reg
        return True

    def commit(self, points_cam: np.ndarray, world_from_cam: np.ndarray) -> None:
        """Add a frame's points to the map at ``world_from_cam`` and make it the last pose."""
        # Frames registered again keep their derivative too: the offset moves on after.
        self.stats["map_rejected_points"] += self.local_map.add(
            points_cam, world_from_cam, with_offset_gradient=self.config.estimate_disparity_offset)
        self._advance(world_from_cam)

    def _add(self, pts: np.ndarray, opts: np.ndarray, held: np.ndarray,
             world_from_cam: np.ndarray) -> PoseEstimate:
        """Commit a registered frame, make it the first view of the next pairs when due and
        hold it for registering again."""
        self.commit(pts, world_from_cam)
        if self._estimating():
            self.pair_fit.remember_view(opts, self._points_offset, self.last_pose,
                                        self.local_map.frames - 1)
            self._first.keep(held, self._points_offset, self._frame_index, self.last_pose)
        return PoseEstimate(world_from_cam=world_from_cam.copy(), valid=True, source=self.name)

    def _advance(self, pose: np.ndarray) -> None:
        self.last_delta = invert(self.last_pose) @ pose
        self.last_pose = pose.copy()

    def _fail(self, guess: np.ndarray) -> PoseEstimate:
        self.stats["invalid"] += 1
        self._advance(guess)
        return PoseEstimate(world_from_cam=guess.copy(), valid=False, source=self.name)

    # -- the pair's disparity offset ---------------------------------------------------------
    def _estimating(self) -> bool:
        """Whether the offset is being estimated now (not while the first frames are
        registered again)."""
        return self.config.estimate_disparity_offset and not self._first.replaying

    def estimate_offset(self, points_cam: np.ndarray, prev_from_cur: np.ndarray
                        ) -> tuple[float, float, np.ndarray] | None:
        """The offset that best fits this frame's points to the first view (see
        :meth:`PairFit.fit`): (offset px, its information, the refined prev_from_cur)."""
        return self.pair_fit.fit(points_cam, prev_from_cur, self._points_offset)

    def _follow_offset(self, offset_pts: np.ndarray, prev_from_cur: np.ndarray) -> float:
        """Fold this pair's offset (fitted on ``offset_pts``) into the running estimate; when
        the applied offset moves, move the map with it. Returns how far it moved (px; the
        frame's points are to be rescaled by it)."""
        found = self.estimate_offset(offset_pts, prev_from_cur)
        if found is None:
            return 0.0
        new = self._offset.add_pair(found[0], self.pair_fit.view.frame)
        self.stats["disparity_offset_estimate_px"] = self._offset.value
        if new is None:
            return 0.0
        delta = new - self._points_offset
        self.disparity_offset_px = new
        if delta:
            self.local_map.shift(delta)
            self._points_offset = new
        return delta

    def _replay(self, points_cam: np.ndarray) -> PoseEstimate:
        """Register the held first frames and then this one again from where the first
        began, with the offset now applied. This frame's pose is the first of the new chain;
        the held frames' new poses wait for :meth:`take_revised_poses` (the estimates already
        returned are not changed)."""
        first = self._first
        frames, kept_stats, current = first.frames, self.stats, self._frame_index
        revised = {}
        # The frames of the replay are counted once, as they were first registered.
        self.stats = new_stats()
        self.stats.update(kept_stats)
        self.local_map.clear()
        self.last_pose, self.last_delta = first.start.copy(), np.eye(4)
        first.replaying = True
        try:
            for pts, offset, index in frames:
                self._frame_index = index
                again = self.register(self.noise.rescaled(pts, self._points_offset - offset))
                if again.valid and index is not None:
                    revised[index] = again.world_from_cam.copy()
            estimate = self.register(points_cam)
        finally:
            first.replaying = False
            self._frame_index = current
            self.stats = kept_stats
        first.revised.update(revised)
        first.offset = self._points_offset
        self.stats["revised_poses"] = self.stats.get("revised_poses", 0) + len(revised)
        self.stats["replays"] = self.stats.get("replays", 0) + 1
        self.stats["replayed_frames"] = self.stats.get("replayed_frames", 0) + len(frames)
        if estimate.valid:
            self._first.keep(np.ascontiguousarray(points_cam, dtype=np.float64),
                             self._points_offset, self._frame_index, self.last_pose)
        return estimate
