"""One mapping run: the rooms it drives, the records so far, and the step of one frame."""

from __future__ import annotations

import collections
import dataclasses
import logging
import time
from pathlib import Path

import numpy as np
from tsmap.core import FrameError, PoseEstimate
from tsmap.core.allocator import allocator_mode
from tsmap.core.geometry import invert, relative_pose, rotation_angle, with_disparity_offset

from ..config import AppConfig
from ..io import write_png
from ..runfolder import RunManifest
from ..sources import open_source
from . import closure
from .depth_ahead import AheadResult, DepthAhead
from .fusion_queue import FusionQueue, PendingFusion, detached
from .records import STAGES, FrameRecord

log = logging.getLogger("tsmap.app")


def make_viewer(cfg: AppConfig, run_dir: Path, calib, console):
    """The run's viewer (``--viewer``); a live one that cannot start falls back to saving
    ``recording.rrd``, and says so."""
    kind = cfg.viewer.kind
    if kind == "none":
        from tsmap.viewers.base import NullViewer

        return NullViewer()
    from tsmap.viewers.rerun_viewer import open_viewer

    path = str(run_dir / "recording.rrd")
    rr_cfg = dataclasses.replace(cfg.viewer.rerun, mode=kind, path=path)
    viewer, note = open_viewer(rr_cfg, calib, run_dir.name, fallback_path=path)
    if note is not None:
        console.print(f"[yellow]viewer {kind} unavailable, falling back to save: "
                      f"{note}[/yellow]")
    if viewer.web_url:
        console.print(f"Rerun web viewer: [bold]{viewer.web_url}[/bold]")
    return viewer


def _disparity_metrics(frame, depth):
    if frame.gt_disparity is None or depth is None:
        return None
    from tsmap.depth.metrics import disparity_metrics

    return disparity_metrics(depth.disparity, frame.gt_disparity, pred_valid=depth.valid,
                             occlusion=frame.gt_occlusion)


def _pose_error(est: np.ndarray, gt: np.ndarray | None) -> dict | None:
    if gt is None:
        return None
    err = invert(gt) @ est
    return {"translation_m": float(np.linalg.norm(err[:3, 3])),
            "rotation_deg": float(np.degrees(rotation_angle(err)))}


def rss_mib() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


class MappingRun:
    """One run: the rooms, the records so far, and the files in its folder."""

    def __init__(self, cfg: AppConfig, run_dir: Path, manifest: RunManifest, console):
        from tsmap.fusion.framestore import FRAMES_DIRNAME
        from tsmap.fusion.tsdf import PARTS_DIRNAME, TsdfMap
        from tsmap.pose import PoseConfig, make_pose_source
        from tsmap.pose.keyframes import KeyframeSelector

        from ..estimators import make_estimator, resolve_method

        self.cfg = cfg
        self.run_dir = run_dir
        self.manifest = manifest
        self.console = console
        self.sequence = open_source(cfg)
        self.depth_method = resolve_method(cfg.depth.method, cfg.depth.weights)
        pose_cfg = PoseConfig(vo=cfg.pose.vo, kiss=cfg.pose.kiss, combined=cfg.pose.combined)
        self.pose = make_pose_source(cfg.pose.source, sequence=self.sequence, config=pose_cfg)
        self.estimator = make_estimator(cfg.depth, device=cfg.pipeline.device,
                                        sequence=self.sequence)
        manifest.depth = self.depth_method
        manifest.weights = self.estimator.weights
        manifest.precision = self.estimator.precision
        manifest.allocator = allocator_mode()
        self.adapter = self.estimator.adapter
        self.depth_ahead = (DepthAhead(self.sequence, self.estimator)
                            if (cfg.pipeline.overlap_depth and not self.estimator.stateful
                                and self.adapter is None) else None)
        """The next frames' depth made while this one is posed and fused (None: serial)."""
        self.reference = None
        self._reference_decided = self.adapter is None or not cfg.depth.adapt.compare
        tsdf_cfg = cfg.tsdf
        if cfg.pipeline.device != "auto":
            tsdf_cfg = dataclasses.replace(tsdf_cfg, device=cfg.pipeline.device)
        self.loop = closure.make_closer(cfg, self.sequence.calib, console)
        """The loop closer (None: loop closure off); the map then keeps its frames' depth."""
        # Rolling mode streams the rolled-out surface into the run folder (bounded memory).
        self.tsdf = TsdfMap(tsdf_cfg, parts_dir=run_dir / PARTS_DIRNAME,
                            frames_dir=(None if self.loop is None
                                        else run_dir / FRAMES_DIRNAME))
        self.gt_poses = self.sequence.gt_poses()
        self.viewer = None
        self.records: list[FrameRecord] = []
        self.samples: list[dict] = []
        self.keyframes = KeyframeSelector(cfg.pipeline.keyframe_translation_m,
                                          cfg.pipeline.keyframe_rotation_deg)
        # Maps the pose source's world into the run's world (identity unless resumed).
        self.world_from_source = np.eye(4)
        self.prev_world_from_cam: np.ndarray | None = None
        self.fusion = FusionQueue(cfg.pipeline.fuse_confidence)
        self.fusion_error: Exception | None = None
        """An integration of a waiting depth that failed (save_progress drops its frames)."""
        self.fusion_failed_at: int | None = None
        """The position of the frame whose depth the map could not take."""
        self.resume_arrays: dict | None = None
        """The loop state after the last completed frame (written with each checkpoint)."""
        self.resume_history: collections.deque[dict] = collections.deque()
        """The loop state after each frame back to the oldest one still waiting for fusion:
        what a resume needs when the waiting frames are dropped."""
        self.map_sizes: dict | None = None
        """What the exported map holds (and what its clean-up removed), once written."""

    def _reference_estimator(self, frame):
        """With --adapt on a source with ground truth (judged on the run's first frame): the
        initial weights, frozen, run on the same frames (the "before" of the adaptation's
        frame-by-frame error); else None."""
        from tsmap.depth.estimator import TemporalStereoEstimator

        from ..lidar import has_lidar

        self._reference_decided = True
        if frame.gt_disparity is None and not has_lidar(self.sequence):
            return None
        # It scores disparity only: no left-right pass.
        return TemporalStereoEstimator(dataclasses.replace(self.estimator.config,
                                                           lr_check=False),
                                       model=self.adapter.initial_inference_model)

    # ---------------------------------------------------------------- one frame
    def step(self, position: int, fuse_allowed: bool = True,
             ahead: tuple[int, ...] = ()) -> FrameRecord | None:
        """Process frame ``position``; ``ahead``: the positions to be processed next, in order,
        whose images (and, made ahead, depth) are made in the background meanwhile.
        ``fuse_allowed`` False: the frame only warms the rooms' state up (a resume's last saved
        frame)."""
        timings = dict.fromkeys(STAGES, 0.0)
        t0 = time.perf_counter()
        # 1. the images (and, made ahead, their depth)
        frame, made = self._load(position)
        if frame is None:
            return None
        # With prefetch: the wait; made ahead: the worker's reading.
        timings["load"] = made.load_ms if made else (time.perf_counter() - t0) * 1e3
        if self.depth_ahead is not None:
            self.depth_ahead.submit(ahead)
        elif ahead:
            self.sequence.prefetch(ahead[0])
        # 2. the pose before depth (VO), or the prior, tells the network the motion
        est, used_world_from_cam, cur_from_prev = self._pose_before_depth(frame, position,
                                                                          timings)
        # 3. depth, with the pair's disparity offset
        depth, offset, ref_depth, reference_ms = self._depth(frame, cur_from_prev, timings,
                                                             made)
        # 4. the pose after depth (KISS-ICP); the network's state follows the refined pose
        if self.pose.needs_depth:
            est = self._pose_after_depth(frame, depth, used_world_from_cam, timings)
        self._revise_poses()
        odom_world_from_cam = self.world_from_source @ est.world_from_cam
        pose_source = self.pose.frame_label(est)
        # 5. loop closure: the odometry's keyframes searched for a revisit; a loop found
        # corrects the trajectory and the map, and this frame's pose
        world_from_cam = closure.observe(self, frame, depth, est, odom_world_from_cam,
                                         fuse_allowed, timings)
        # 6. fusion, after the depth's wait for the offset estimate
        a = time.perf_counter()
        pending = None
        earlier_ms = 0.0  # integrating earlier frames' depth: their cost, not this frame's
        if self._to_fuse(depth, est, world_from_cam, fuse_allowed):
            delay = self._fusion_delay()
            pending = PendingFusion(
                frame.left, frame.calib, world_from_cam,
                depth if delay == 0 else detached(depth), offset,
                frame.gt_dynamic if self.cfg.pipeline.mask_dynamic else None,
                len(self.records) + len(self.manifest.skipped),
                frame_index=int(frame.index), odometry_world_from_cam=odom_world_from_cam)
            self.fusion.push(pending)
            earlier_ms = self.fusion.fuse(self.tsdf, self._disparity_offset(), keep=delay)
        timings["fusion"] = (time.perf_counter() - a) * 1e3 - earlier_ms
        # 7. what the run reports of the frame: metrics, the viewer, files
        gt_rel = None
        if self.gt_poses is not None:
            origin = self.gt_poses[self.manifest.frames_planned[0]]
            gt_rel = invert(origin) @ self.gt_poses[position]
        metrics = _disparity_metrics(frame, depth) if fuse_allowed else None
        before = _disparity_metrics(frame, ref_depth) if fuse_allowed else None
        last_adapt = self.estimator.last_adapt
        shown = fuse_allowed and depth is not None
        a = time.perf_counter()
        if self.viewer is not None and shown:
            self.viewer.log_frame(frame, depth,
                                  dataclasses.replace(est, world_from_cam=world_from_cam,
                                                      source=pose_source),
                                  timings, pose_error=_pose_error(world_from_cam, gt_rel),
                                  gt_world_from_cam=gt_rel)
        timings["viewer"] = (time.perf_counter() - a) * 1e3
        a = time.perf_counter()
        if shown:
            self._write_frame_files(frame, depth)
        timings["write"] = (time.perf_counter() - a) * 1e3
        timings["total"] = (time.perf_counter() - t0) * 1e3 - reference_ms - earlier_ms

        self.prev_world_from_cam = odom_world_from_cam  # the network's motion: odometry
        rec = FrameRecord(index=int(frame.index), position=int(position),
                          timestamp_s=float(frame.timestamp_s),
                          world_from_cam=world_from_cam, pose_valid=bool(est.valid),
                          odometry_world_from_cam=odom_world_from_cam,
                          fused=pending is not None, timings_ms=timings,
                          disparity_metrics=metrics, gt_world_from_cam=gt_rel,
                          rss_mib=rss_mib(), pose_source=pose_source,
                          adapt_loss=(None if last_adapt is None
                                      else float(last_adapt.loss["photometric"])),
                          metrics_before=before, disparity_offset_px=offset)
        if pending is not None:
            rec.map_offset_px = pending.fused_offset_px
            pending.record = rec
        return rec

    def _load(self, position: int) -> tuple[object | None, AheadResult | None]:
        """(the frame at ``position`` or None when it cannot be read: the run skips it, what
        the depth worker made of it or None)."""
        try:
            if self.depth_ahead is None:
                return self.sequence[position], None
            made = self.depth_ahead.take(position)
            if made.error is not None:
                raise made.error
            return made.frame, made
        except FrameError as exc:
            log.warning("frame %d skipped: %s", position, exc)
            self.manifest.skipped.append({"index": int(position), "reason": str(exc)})
            self.console.print(f"[yellow]frame {position} skipped: {exc}[/yellow]")
            return None, None

    def close_workers(self) -> None:
        """Stop the depth workers (the frames they have not started are cancelled, the
        others waited for)."""
        if self.depth_ahead is not None:
            self.depth_ahead.close()

    def _pose_before_depth(self, frame, position: int, timings: dict):
        """(estimate or None, the pose the network assumes in the run's world, its
        cur_from_prev): the source's own pose where it answers before depth, else the
        constant-velocity prior's."""
        if self.pose.before_depth:
            a = time.perf_counter()
            est = self.pose.update(frame, None)
            timings["pose"] += (time.perf_counter() - a) * 1e3
            used = self.world_from_source @ est.world_from_cam
            cur_from_prev = (np.eye(4) if self.prev_world_from_cam is None
                             else relative_pose(used, self.prev_world_from_cam))
            return est, used, cur_from_prev
        cur_from_prev = self.pose.prior(position)
        used = (np.eye(4) if self.prev_world_from_cam is None
                else self.prev_world_from_cam @ invert(cur_from_prev))
        return None, used, cur_from_prev

    def _depth(self, frame, cur_from_prev: np.ndarray, timings: dict,
               made: AheadResult | None = None):
        """(depth with the offset added, the offset, the reference network's depth or None,
        ms the reference took: a measurement, kept out of the stages and the total).
        ``made``: the depth worker's, whose time is the worker's."""
        a = time.perf_counter()
        depth = self.estimator(frame, cur_from_prev) if made is None else made.depth
        offset = self._disparity_offset()
        depth = with_disparity_offset(depth, offset, frame.calib.fx, frame.calib.baseline_m)
        adapt_ms = float(self.estimator.last_adapt_ms) if made is None else 0.0
        timings["depth"] = ((time.perf_counter() - a) * 1e3 - adapt_ms
                            + (made.depth_ms if made else 0.0))
        timings["adapt"] = adapt_ms
        if not self._reference_decided:
            self.reference = self._reference_estimator(frame)
        if self.reference is None:
            return depth, offset, None, 0.0
        a = time.perf_counter()
        ref_depth = with_disparity_offset(self.reference(frame, cur_from_prev), offset,
                                          frame.calib.fx, frame.calib.baseline_m)
        return depth, offset, ref_depth, (time.perf_counter() - a) * 1e3

    def _pose_after_depth(self, frame, depth, used_world_from_cam: np.ndarray,
                          timings: dict) -> PoseEstimate:
        """The source's pose from the frame's depth; the temporal state built in the camera
        the network assumed moves into the refined one."""
        a = time.perf_counter()
        est = self.pose.update(frame, depth)
        timings["pose"] += (time.perf_counter() - a) * 1e3
        if self.prev_world_from_cam is not None:
            correction = relative_pose(self.world_from_source @ est.world_from_cam,
                                       used_world_from_cam)
            self.estimator.reanchor(correction)
            if self.reference is not None:
                self.reference.reanchor(correction)
        return est

    def _to_fuse(self, depth, est: PoseEstimate, world_from_cam: np.ndarray,
                 fuse_allowed: bool) -> bool:
        """Whether the frame's depth goes into the map: there is one, its pose is valid (or
        ``fuse_invalid_poses``), and in keyframe mode it is a keyframe."""
        cfg = self.cfg.pipeline
        if not fuse_allowed or depth is None:
            return False
        if not est.valid and not cfg.fuse_invalid_poses:
            return False
        return cfg.fuse != "keyframes" or self.keyframes.is_keyframe(world_from_cam)

    def _write_frame_files(self, frame, depth) -> None:
        """``--save-disparity``'s PNG, and the report's sample strip."""
        if self.cfg.pipeline.save_disparity:
            from ..datasets.base import disparity_png_bytes

            disp = np.where(depth.valid, depth.disparity, 0.0)
            write_png(self.run_dir / "disparity" / f"{frame.index:06d}.png",
                      disparity_png_bytes(disp))
        if frame.gt_disparity is not None:
            self._keep_sample(frame, depth)

    def _revise_poses(self) -> None:
        """Take the poses the pose source has revised for earlier frames (KISS-ICP registers
        the first frames again once it applies its disparity offset): their records, the
        depths still waiting to be fused and the viewer's path get them, so the trajectory
        and the map follow the source's better estimate."""
        revised = self.pose.take_revised_poses()
        if not revised:
            return
        changed = 0
        for rec in self.records:
            pose = revised.get(rec.index)
            if pose is not None:
                rec.odometry_world_from_cam = self.world_from_source @ pose
                rec.world_from_cam = (rec.odometry_world_from_cam if self.loop is None else
                                      self.loop.corrected(rec.index,
                                                          rec.odometry_world_from_cam))
                changed += 1
        self.fusion.follow_revised_poses(revised)
        log.info("pose source revised %d earlier poses", changed)
        if self.viewer is not None:
            self.viewer.revise_trajectory([r.world_from_cam for r in self.records])

    def _fusion_delay(self) -> int:
        """Frames a depth waits before it is fused: ``pipeline.fuse_delay_frames`` while the
        offset is the pose source's running estimate, none when it is fixed or absent, and
        every frame so far while the source says its estimate may still arrive (KISS-ICP
        applies its own only once it is sure; checkpoints bound the wait)."""
        delay = int(self.cfg.pipeline.fuse_delay_frames)
        if (delay == 0 or self.cfg.depth.disparity_offset_px is not None
                or self.estimator.name == "gt" or self.pose.disparity_offset_px is None):
            return 0
        if self.pose.offset_pending:
            return len(self.fusion) + 1  # this frame's depth joins them
        return delay

    def _disparity_offset(self) -> float:
        """What this frame's estimated disparities get added (DepthConfig.disparity_offset_px)."""
        if self.estimator.name == "gt":
            return 0.0  # ground truth is the geometry itself
        fixed = self.cfg.depth.disparity_offset_px
        if fixed is not None:
            return float(fixed)
        return float(self.pose.disparity_offset_px or 0.0)

    def fuse_waiting(self) -> float:
        """Fuse every waiting depth now (a checkpoint, the end of the run)."""
        return self.fusion.fuse(self.tsdf, self._disparity_offset())

    def forget_unfused(self, error: Exception) -> None:
        """The map could not take a waiting depth: the frames from that one on leave the run
        (records, skips, report samples), so what is saved is what the map holds, and a
        resume processes them again from the loop state saved after the last frame kept."""
        first = self.fusion.oldest.record
        self.fusion_error = error
        self.fusion_failed_at = None if first is None else first.position
        cut = next((i for i, r in enumerate(self.records) if r is first), len(self.records))
        if cut < len(self.records):
            at = self.records[cut].position
            self.manifest.skipped = [x for x in self.manifest.skipped if x["index"] < at]
        dropped = {r.index for r in self.records[cut:]}
        del self.records[cut:]
        self.samples = [x for x in self.samples if x["index"] not in dropped]
        self.fusion.clear()
        done = len(self.records) + len(self.manifest.skipped)
        self.resume_arrays = next((a for a in self.resume_history
                                   if int(a["frames_done"]) == done), None)
        if self.loop is not None and self.records:
            # The closer has seen the dropped frames: it starts anew from the last kept one's
            # correction (its loops stay in the kept poses).
            self.loop.start_from(self.loop.map_from_odom(self.records[-1].index))
        self.manifest.status = "partial"

    def _keep_sample(self, frame, depth) -> None:
        # A few evenly spread frames for the report's disparity/error strip.
        n = max(1, self.cfg.pipeline.eval_samples)
        planned = self.manifest.frames_planned
        if len(planned) <= n:
            wanted = set(planned)
        else:
            wanted = {planned[int(round(i))] for i in np.linspace(0, len(planned) - 1, n)}
        if frame.index in wanted:
            self.samples.append({
                "index": int(frame.index),
                "left": frame.left[::2, ::2].copy(),
                "pred": np.where(depth.valid, depth.disparity, 0)[::2, ::2].astype(np.float32),
                "gt": np.asarray(frame.gt_disparity)[::2, ::2].astype(np.float32),
            })
