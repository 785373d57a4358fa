"""StereoVO: feature-based stereo visual odometry on the rectified pair, before any depth network.

Per frame: KLT-track the left corners of the last frame (seeded by the landmarks projected
with the constant-velocity prior), PnP-RANSAC the tracks against their 3D landmarks, refine
the pose on left + right reprojections (the right column ties it to the metric baseline),
and on keyframes add new bucketed corners triangulated from the stereo pair and run a
windowed stereo bundle adjustment over the last keyframes. Failures (too few inliers, an
implausible jump) fall back to the prior, re-initialise the map and are logged and counted.

Choices (measured on KITTI raw 2011_09_26_drive_0009 at 1242x375, one core; the figures are
in docs/experiments/stereo-vo.md):
- GFTT corners in grid buckets + KLT rather than ORB + descriptor matching: on frame pairs
  KLT gives a lower inlier reprojection error and more PnP inliers in a fraction of the time
  (bench/vo_kitti.py --features-check).
- Stereo by KLT along the row with a row/left-right check: it agrees with SGBM at the corners.
- The bundle adjustment also estimates a disparity offset of the pair: KITTI's measured
  disparities are about half a pixel short, which otherwise makes the path too long (checked
  against Velodyne ICP, bench/vo_kitti.py --lidar-check).
"""

from __future__ import annotations

import json
import logging
import time

import numpy as np
from tsmap.core.geometry import invert, rotation_angle, translation_norm
from tsmap.core.types import DepthFrame, PoseEstimate, StereoCalib, StereoFrame
from tsmap.pose.base import ConstantVelocityPrior, PoseSourceBase, new_stats
from tsmap.pose.vo_config import StereoVOConfig
from tsmap.pose.vo_state import (
    Keyframe,
    VOState,
    VOStateError,
    check_state,
    state_arrays,
    state_from_arrays,
)

from . import bundle, features

__all__ = ["Keyframe", "StereoVO", "StereoVOConfig", "VOState", "VOStateError", "check_state"]

log = logging.getLogger("tsmap.pose.vo")


class StereoVO(PoseSourceBase):
    """Stereo visual odometry from images only (see module docstring)."""

    name = "vo"
    before_depth = True
    needs_depth = False

    def __init__(self, config: StereoVOConfig | None = None):
        self.config = config or StereoVOConfig()
        self.state: VOState | None = None
        self._motion = ConstantVelocityPrior()
        self.stats: dict = {}
        self.reset()

    # ------------------------------------------------------------------ protocol

    def reset(self) -> None:
        """Forget the map and motion; the next frame becomes the world origin."""
        self.state = None
        self._last: PoseEstimate | None = None
        self._last_index: int | None = None
        self._motion.reset()
        self.stats = new_stats()
        self.stats.update({"keyframes": 0, "mean_inliers": 0.0, "mean_tracks": 0.0,
                           "bundle_adjustments": 0, "time_ms_mean": 0.0})
        self._inlier_sum = 0
        self._track_sum = 0
        self._tracked_frames = 0
        self._time_sum = 0.0
        self._offset = float(self.config.disparity_offset_px)
        self.stats["disparity_offset_px"] = self._offset

    @property
    def disparity_offset_px(self) -> float:
        """The pair's disparity offset (px) as estimated so far (the configured value until the
        first bundle adjustment that may estimate it)."""
        return self._offset

    def continue_with_offset(self, offset_px: float) -> None:
        """A re-started source of a resumed run (or ``vo+kiss``'s) starts from the offset the
        run had estimated, not from the configured one, and goes on estimating it."""
        if self.config.estimate_disparity_offset:
            self._offset = float(offset_px)
            self.stats["disparity_offset_px"] = self._offset

    def prior(self, index: int) -> np.ndarray:
        """cur_from_prev for frame ``index``: the last estimated motion (identity at start)."""
        if self.state is None:
            return np.eye(4)
        return self._motion.predict()

    def update(self, frame: StereoFrame, depth: DepthFrame | None = None) -> PoseEstimate:
        """world_from_cam of the left camera of ``frame`` (identity on the first frame)."""
        if self._last is not None and frame.index == self._last_index:
            # The same frame again (e.g. a second call with its DepthFrame): the pose stands.
            # Compared with the last frame handed over, not the state's: after a failed frame
            # that kept the old map the state still sits on the last good one.
            return self._last
        t0 = time.perf_counter()
        cfg = self.config
        gl = features.to_gray(frame.left)
        gr = features.to_gray(frame.right)
        disp = None
        if depth is not None and cfg.use_depth:
            disp = np.where(depth.valid, depth.disparity, np.nan).astype(np.float32)
        self.stats["frames"] += 1
        if self.state is None:
            cfw = np.eye(4)
            self.state = self._new_map(frame, gl, gr, cfw, disp)
            self._checked("initialisation", frame.index)
            self.stats["keyframes"] += 1
            valid = True
        else:
            cfw, valid = self._track(frame, gl, gr, disp)
        world_from_cam = invert(cfw)
        self._motion.push(world_from_cam)
        dt = time.perf_counter() - t0
        self._time_sum += dt
        self.stats["time_ms_mean"] = 1000.0 * self._time_sum / self.stats["frames"]
        self._last = PoseEstimate(world_from_cam=world_from_cam, valid=valid, source=self.name)
        self._last_index = frame.index
        return self._last

    # ------------------------------------------------------------------ resume

    def snapshot(self) -> dict[str, np.ndarray]:
        """Everything the next ``update`` depends on, as plain arrays (copies).

        A run folder stores it so ``tsmap run --resume`` continues with the very state an
        uninterrupted run would have had (the poses after the resume point are identical).
        """
        out: dict[str, np.ndarray] = {
            "stats": np.array(json.dumps(self.stats)),
            "sums": np.array([self._inlier_sum, self._track_sum, self._tracked_frames,
                              self._time_sum], dtype=np.float64),
            "offset": np.array(self._offset),
            "last_index": np.array(-1 if self._last_index is None else self._last_index),
        }
        if self._last is not None:
            out["last_world_from_cam"] = self._last.world_from_cam.copy()
            out["last_valid"] = np.array(self._last.valid)
        out.update({f"motion.{k}": v for k, v in self._motion.snapshot().items()})
        if self.state is not None:
            out.update(state_arrays(self.state))
        return out

    def restore(self, arrays: dict[str, np.ndarray]) -> None:
        """Continue from a ``snapshot`` (of a StereoVO with the same config)."""
        self.reset()
        a = arrays
        self.stats = json.loads(str(a["stats"]))
        sums = np.asarray(a["sums"], dtype=np.float64)
        self._inlier_sum, self._track_sum = int(sums[0]), int(sums[1])
        self._tracked_frames, self._time_sum = int(sums[2]), float(sums[3])
        self._offset = float(a["offset"])
        last_index = int(a["last_index"])
        self._last_index = None if last_index < 0 else last_index
        if "last_world_from_cam" in a:
            self._last = PoseEstimate(world_from_cam=np.array(a["last_world_from_cam"]),
                                      valid=bool(a["last_valid"]), source=self.name)
        self._motion.restore({k[len("motion."):]: v for k, v in a.items()
                              if k.startswith("motion.")})
        self.state = state_from_arrays(a)
        if self.state is not None:
            self._checked("restore", self.state.index)

    # ------------------------------------------------------------------ map building

    def _stereo(self, gl, gr, uv: np.ndarray, calib: StereoCalib,
                guess: np.ndarray | None, disp: np.ndarray | None,
                levels: int | None = None, back_check: np.ndarray | None = None) -> np.ndarray:
        """Disparity of each left corner (NaN where unmatched), DepthFrame fill-in if given."""
        cfg = self.config
        if guess is None and disp is not None:
            guess = _sample(disp, uv) - self._offset  # raw disparity is short by the offset
        d = features.stereo_match(
            gl, gr, uv, calib.width, guess_disparity=guess, win=cfg.stereo_win,
            levels=cfg.stereo_levels if levels is None else levels, iters=cfg.klt_iterations,
            min_disparity=cfg.min_disparity_px,
            max_disparity=cfg.max_disparity_px, max_vertical=cfg.stereo_vertical_px,
            lr_max=cfg.stereo_lr_px, back_check=back_check)
        return d

    def _detect(self, gray: np.ndarray, existing: np.ndarray) -> np.ndarray:
        """New bucketed corners away from ``existing`` ones."""
        cfg = self.config
        cell = cfg.cell_px if cfg.cell_px > 0 else max(8, int(round(gray.shape[1] / 26)))
        dist = cfg.min_distance_px if cfg.min_distance_px > 0 else max(3, cell // 5)
        return features.detect_bucketed(gray, existing, cell, cfg.per_cell,
                                        quality=cfg.gftt_quality, min_distance=dist,
                                        border=cfg.border_px,
                                        half_resolution=cfg.detect_half_resolution)

    def _triangulate(self, uv: np.ndarray, d: np.ndarray, calib: StereoCalib, cfw: np.ndarray,
                     disp: np.ndarray | None):
        """World points of corners with raw stereo disparity ``d`` (NaN: unmatched).

        The DepthFrame's disparity fills in corners without a stereo match. Returns
        (uv M x 2, raw right column M (NaN where only the DepthFrame gave depth), points M x 3).
        """
        cfg = self.config
        ur = uv[:, 0] - d  # raw right column (the offset is modelled, never baked in)
        d = d + self._offset
        if disp is not None and len(uv):
            dd = _sample(disp, uv)
            fill = ~np.isfinite(d) & np.isfinite(dd) & (dd >= cfg.min_disparity_px)
            d = np.where(fill, dd, d)
        keep = np.isfinite(d)
        uv, d, ur = uv[keep], d[keep].astype(np.float64), ur[keep]
        z = calib.fx * calib.baseline_m / d
        pc = np.stack([(uv[:, 0] - calib.cx) / calib.fx * z, (uv[:, 1] - calib.cy) / calib.fy * z,
                       z], axis=1)
        wfc = invert(cfw)
        pw = pc @ wfc[:3, :3].T + wfc[:3, 3]
        return uv.astype(np.float32), ur.astype(np.float64), pw

    def _new_landmarks(self, gl, gr, calib: StereoCalib, existing: np.ndarray,
                       cfw: np.ndarray, disp: np.ndarray | None):
        """Fresh corners in under-filled buckets with a stereo (or DepthFrame) disparity."""
        uv = self._detect(gl, existing)
        d = self._stereo(gl, gr, uv, calib, None, disp)
        return self._triangulate(uv, d, calib, cfw, disp)

    def _new_map(self, frame: StereoFrame, gl, gr, cfw: np.ndarray,
                 disp: np.ndarray | None) -> VOState:
        """A map of the current pair alone (first frame, or re-initialisation)."""
        uv, ur, pw = self._new_landmarks(gl, gr, frame.calib, np.zeros((0, 2), np.float32),
                                         cfw, disp)
        ids = np.arange(len(pw), dtype=np.int64)
        kf = Keyframe(frame.index, cfw.copy(), ids.copy(), uv.copy(), ur.copy())
        return VOState(index=frame.index, cam_from_world=cfw.copy(), image=gl, track_uv=uv,
                       track_lm=ids, points=pw, keyframes=[kf], keyframe_tracks=len(ids))

    # ------------------------------------------------------------------ tracking

    def _track(self, frame: StereoFrame, gl, gr, disp) -> tuple[np.ndarray, bool]:
        cfg = self.config
        st = self.state
        calib = frame.calib
        K = calib.K
        b = calib.baseline_m
        prior_cfp = self._motion.predict()
        pred = prior_cfp @ st.cam_from_world
        pts = st.points[st.track_lm]
        guess = _predict_pixels(pred, pts, K, st.track_uv, calib)
        uv, ok = features.track_klt(st.image, gl, st.track_uv, guess, win=cfg.klt_win,
                                    levels=cfg.klt_levels, fb_max=cfg.klt_fb_px,
                                    iters=cfg.klt_iterations)
        ok &= _inside(uv, calib, cfg.border_px // 2)
        if ok.sum() < cfg.min_inliers:
            return self._fail(frame, gl, gr, pred, disp,
                              f"only {int(ok.sum())} corners tracked"), False
        uv, lm, pts = uv[ok], st.track_lm[ok], pts[ok]
        cfw, inl = self._pnp(pts, uv, K, pred)
        if cfw is None or inl.sum() < cfg.min_inliers:
            n = 0 if inl is None else int(inl.sum())
            return self._fail(frame, gl, gr, pred, disp, f"only {n} PnP inliers"), False
        n_inl = int(inl.sum())
        st.since_keyframe += 1
        is_kf = (st.since_keyframe >= cfg.keyframe_max_gap
                 or n_inl < cfg.keyframe_ratio * st.keyframe_tracks
                 or n_inl < cfg.keyframe_min_tracks)
        # New corners of a keyframe are matched in the same stereo KLT call as the tracks
        # (one pyramid build instead of two); tracks are seeded by the PnP pose's disparity.
        nuv = np.zeros((0, 2), np.float32)
        if is_kf:
            nuv = self._detect(gl, uv)
        pc = pts @ cfw[:3, :3].T + cfw[:3, 3]
        dguess = np.where(pc[:, 2] > 0.1, calib.fx * b / np.maximum(pc[:, 2], 0.1), np.nan)
        dguess = dguess - self._offset
        if disp is not None and len(nuv):
            nguess = _sample(disp, nuv) - self._offset
        else:
            nguess = np.full(len(nuv), np.nan)
        d_all = self._stereo(gl, gr, np.concatenate([uv, nuv]), calib,
                             np.concatenate([dguess, nguess]).astype(np.float32), None,
                             levels=cfg.stereo_levels if len(nuv) else cfg.seeded_stereo_levels,
                             back_check=None if cfg.stereo_check_tracks else
                             np.r_[np.zeros(len(uv), bool), np.ones(len(nuv), bool)])
        d, nd = d_all[:len(uv)], d_all[len(uv):]
        ur = (uv[:, 0] - d).astype(np.float64)
        urc = ur - self._offset
        cfw = bundle.refine_pose(cfw, pts[inl], uv[inl].astype(np.float64), urc[inl], K, b,
                                 iterations=cfg.refine_iterations, huber_px=cfg.huber_px)
        err = bundle.stereo_errors(cfw, pts, uv.astype(np.float64), urc, K, b)
        inl = err < cfg.inlier_px
        n_inl = int(inl.sum())
        if n_inl < cfg.min_inliers:
            return self._fail(frame, gl, gr, pred, disp,
                              f"only {n_inl} inliers after refinement"), False
        reason = self._implausible(cfw, st.cam_from_world, prior_cfp, st.valid_run)
        if reason:
            return self._fail(frame, gl, gr, pred, disp, reason), False
        self._inlier_sum += n_inl
        self._track_sum += len(uv)
        self._tracked_frames += 1
        self.stats["mean_inliers"] = self._inlier_sum / self._tracked_frames
        self.stats["mean_tracks"] = self._track_sum / self._tracked_frames
        # The frame is accepted: its inlier tracks become the state's tracks before anything
        # else touches the map, so every later step sees (and remaps) the current ids.
        st.index = frame.index
        st.cam_from_world = cfw
        st.image = gl
        st.track_uv = np.ascontiguousarray(uv[inl], dtype=np.float32)
        st.track_lm = lm[inl]
        st.valid_run += 1
        self._checked("tracking", frame.index)
        if is_kf:
            self._add_keyframe(frame, ur[inl], self._triangulate(nuv, nd, calib, cfw, disp))
        return st.cam_from_world, True

    def _pnp(self, pts: np.ndarray, uv: np.ndarray, K: np.ndarray, pred: np.ndarray):
        """PnP-RANSAC seeded by the predicted pose: (cam_from_world or None, inlier mask)."""
        import cv2

        cfg = self.config
        flags = {"iterative": cv2.SOLVEPNP_ITERATIVE, "sqpnp": cv2.SOLVEPNP_SQPNP,
                 "epnp": cv2.SOLVEPNP_EPNP, "ap3p": cv2.SOLVEPNP_AP3P}[cfg.pnp_method]
        rvec, _ = cv2.Rodrigues(pred[:3, :3])
        tvec = pred[:3, 3].reshape(3, 1).copy()
        try:
            ok, rvec, tvec, idx = cv2.solvePnPRansac(
                pts.astype(np.float64), uv.astype(np.float64), K, None, rvec, tvec,
                useExtrinsicGuess=cfg.pnp_method == "iterative",
                iterationsCount=cfg.pnp_iterations, reprojectionError=cfg.pnp_reprojection_px,
                confidence=0.999, flags=flags)
        except cv2.error:
            return None, None
        if not ok or idx is None:
            return None, None
        inl = np.zeros(len(pts), bool)
        inl[idx.ravel()] = True
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.ravel()
        return T, inl

    def _implausible(self, cfw, prev_cfw, prior_cfp, valid_run: int) -> str:
        """Why the motion prev -> cur is implausible ('' when it is plausible)."""
        cfg = self.config
        cfp = cfw @ invert(prev_cfw)
        t = translation_norm(cfp)
        r = np.degrees(rotation_angle(cfp))
        if t > cfg.max_translation_m:
            return f"jump of {t:.2f} m (limit {cfg.max_translation_m} m)"
        if r > cfg.max_rotation_deg:
            return f"rotation of {r:.1f} deg (limit {cfg.max_rotation_deg} deg)"
        if valid_run >= 2:
            dev = cfp @ invert(prior_cfp)
            td, rd = translation_norm(dev), np.degrees(rotation_angle(dev))
            if td > cfg.max_prior_deviation_m:
                return f"{td:.2f} m away from the prior (limit {cfg.max_prior_deviation_m} m)"
            if rd > cfg.max_prior_deviation_deg:
                return (f"{rd:.1f} deg away from the prior "
                        f"(limit {cfg.max_prior_deviation_deg} deg)")
        return ""

    def _fail(self, frame, gl, gr, pred, disp, reason: str) -> np.ndarray:
        """Invalid frame: the prior's pose, and a map rebuilt from this pair when it can be."""
        cfg = self.config
        self.stats["invalid"] += 1
        st = self.state
        fresh = self._new_map(frame, gl, gr, pred, disp)
        if len(fresh.track_lm) >= cfg.reinit_min_points:
            self.stats["reinitialisations"] += 1
            self.stats["keyframes"] += 1
            self.state = fresh
            self._checked("re-initialisation", frame.index)
            action = f"re-initialised the map from this pair ({len(fresh.track_lm)} points)"
        else:
            # A blank or unusable pair: keep the old map and track the next frame from the
            # last good image, whose landmarks the prior projects into the next frame.
            st.valid_run = 0
            st.cam_from_world = pred.copy()
            # Tracks stay in the last good image; the pose they are tracked from is the
            # prior's, so the next frame's seed comes from the landmarks, not the tracks.
            action = "kept the previous map (this pair gives too few stereo points)"
        log.warning("frame %d: %s; pose from the constant-velocity prior, %s",
                    frame.index, reason, action)
        return pred

    def _add_keyframe(self, frame: StereoFrame, track_ur: np.ndarray, new) -> None:
        """Make the current frame a keyframe: its tracks (right columns ``track_ur``) plus
        the ``new`` landmarks (uv, raw right column, world points), then the windowed BA,
        the culling of tracks the adjusted map no longer explains, and compaction.

        Works on the state in place; each step leaves it satisfying ``check_state``.
        """
        cfg = self.config
        st = self.state
        calib = frame.calib
        nuv, nur, npw = new
        new_ids = len(st.points) + np.arange(len(npw), dtype=np.int64)
        if len(npw):
            st.points = np.concatenate([st.points, npw])
        st.track_uv = np.ascontiguousarray(np.concatenate([st.track_uv, nuv]), dtype=np.float32)
        st.track_lm = np.concatenate([st.track_lm, new_ids])
        kf = Keyframe(frame.index, st.cam_from_world.copy(), st.track_lm.copy(),
                      st.track_uv.astype(np.float64), np.concatenate([track_ur, nur]))
        st.keyframes.append(kf)
        if len(st.keyframes) > max(cfg.ba_window, 1):
            st.keyframes = st.keyframes[-max(cfg.ba_window, 1):]
        self.stats["keyframes"] += 1
        self._checked("new landmarks", frame.index)
        if cfg.ba_window >= 2 and len(st.keyframes) >= 2:
            st.cam_from_world = self._bundle_adjust(calib)
            self._checked("window adjustment", frame.index)
            # Drop tracks the adjusted map no longer explains (the keyframe keeps them as
            # observations; they only stop being tracked).
            err = bundle.stereo_errors(st.cam_from_world, st.points[st.track_lm],
                                       st.track_uv.astype(np.float64), kf.ur - self._offset,
                                       calib.K, calib.baseline_m)
            keep = err < 2.0 * cfg.inlier_px
            st.track_uv, st.track_lm = st.track_uv[keep], st.track_lm[keep]
            self._checked("culling", frame.index)
        st.keyframe_tracks = len(st.track_lm)
        st.since_keyframe = 0
        self._compact()
        self._checked("compaction", frame.index)

    def _bundle_adjust(self, calib: StereoCalib) -> np.ndarray:
        """BA over the keyframe window; returns the newest keyframe's adjusted pose."""
        cfg = self.config
        st = self.state
        kfs = st.keyframes
        cams = np.concatenate([np.full(len(k.landmarks), i) for i, k in enumerate(kfs)])
        lms = np.concatenate([k.landmarks for k in kfs])
        uv = np.concatenate([k.uv for k in kfs])
        ur = np.concatenate([k.ur for k in kfs])
        ids, inverse, counts = np.unique(lms, return_inverse=True, return_counts=True)
        # Points seen by one keyframe do not constrain the poses; keep the best-observed.
        multi = np.flatnonzero(counts >= 2)
        if len(multi) > cfg.ba_max_points:
            multi = multi[np.argsort(-counts[multi], kind="stable")[:cfg.ba_max_points]]
        if len(multi) < cfg.min_inliers:
            return kfs[-1].cam_from_world
        local = np.full(len(ids), -1)
        local[multi] = np.arange(len(multi))
        o = local[inverse]
        use = o >= 0
        poses = np.stack([k.cam_from_world for k in kfs])
        n_stereo = len(np.unique(o[use][np.isfinite(ur[use])]))
        est = (self._offset if cfg.estimate_disparity_offset
               and n_stereo >= cfg.disparity_offset_min_points else None)
        new_poses, new_pts, off = bundle.bundle_adjust_schur(
            poses, 1, st.points[ids[multi]], cams[use], o[use], uv[use],
            ur[use] - (0.0 if est is not None else self._offset), calib.K,
            calib.baseline_m, huber_px=cfg.huber_px, iterations=cfg.ba_iterations,
            disparity_offset=est, offset_prior=self._offset,
            offset_weight=cfg.disparity_offset_weight)
        if off is not None:
            self._offset = float(off)
            self.stats["disparity_offset_px"] = self._offset
        for k, T in zip(kfs, new_poses, strict=True):
            k.cam_from_world = T
        st.points[ids[multi]] = new_pts
        self.stats["bundle_adjustments"] += 1
        return new_poses[-1]

    def _compact(self) -> None:
        """Drop the landmarks nothing refers to any more and renumber the rest.

        Runs on every keyframe (a few thousand ids: microseconds), so the table stays the
        size of the window and the renumbering is exercised all the time rather than once
        in a long drive. Renumbering keeps the order of ids, so results do not change.
        """
        st = self.state
        used = np.unique(np.concatenate([st.track_lm] + [k.landmarks for k in st.keyframes]))
        if len(used) == len(st.points):
            return
        remap = np.full(len(st.points), -1, np.int64)
        remap[used] = np.arange(len(used))
        st.points = st.points[used]
        st.track_lm = remap[st.track_lm]
        for k in st.keyframes:
            k.landmarks = remap[k.landmarks]

    def _checked(self, step: str, index: int) -> None:
        """Raise VOStateError when ``step`` left the state breaking an invariant."""
        problem = check_state(self.state, self.config.ba_window)
        if problem:
            raise VOStateError(f"StereoVO state broken after {step} at frame {index}: "
                               f"{problem}")


def _inside(uv: np.ndarray, calib: StereoCalib, margin: int) -> np.ndarray:
    return ((uv[:, 0] >= margin) & (uv[:, 0] <= calib.width - 1 - margin)
            & (uv[:, 1] >= margin) & (uv[:, 1] <= calib.height - 1 - margin))


def _predict_pixels(cfw: np.ndarray, pts: np.ndarray, K: np.ndarray, fallback: np.ndarray,
                    calib: StereoCalib) -> np.ndarray:
    """Landmarks projected with a predicted pose (the KLT seed); ``fallback`` where that fails."""
    pc = pts @ cfw[:3, :3].T + cfw[:3, 3]
    z = pc[:, 2]
    good = z > 0.5
    zs = np.where(good, z, 1.0)
    u = K[0, 0] * pc[:, 0] / zs + K[0, 2]
    v = K[1, 1] * pc[:, 1] / zs + K[1, 2]
    out = np.stack([u, v], axis=1).astype(np.float32)
    good &= _inside(out, calib, 0)
    out[~good] = fallback[~good]
    return out


def _sample(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest-pixel values of ``img`` at ``uv`` (NaN outside)."""
    h, w = img.shape[:2]
    u = np.round(uv[:, 0]).astype(np.int64)
    v = np.round(uv[:, 1]).astype(np.int64)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.full(len(uv), np.nan, np.float32)
    out[ok] = img[v[ok], u[ok]]
    return out
