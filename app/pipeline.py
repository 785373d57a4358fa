"""The per-frame mapping loop (DESIGN.md "What flows between rooms") and its run folder.

Per frame t:
1. pose before depth where the source can (StereoVO): ``est = pose.update(frame, None)``;
   cur_from_prev for the network comes from it. Otherwise cur_from_prev = ``pose.prior(t)``.
2. ``depth = estimator(frame, cur_from_prev)`` (TemporalStereo reuses its state).
3. pose after depth where the source needs it (KISS-ICP): ``est = pose.update(frame, depth)``;
   the network's state is then re-anchored with the refined pose.
4. TSDF integration (every frame or keyframes), viewer logging, per-stage timings. While the
   pair's disparity offset is the pose source's running estimate, a frame's depth is fused
   ``pipeline.fuse_delay_frames`` frames later, with the estimate reached by then.

Files are checkpointed every ``pipeline.checkpoint_every`` frames and on interruption, so a
Ctrl-C or a crash leaves a valid, resumable run folder (``tsmap run --resume RUN_DIR``).
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import io
import logging
import math
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tsmap.core import FrameError, OutputError, PoseEstimate, TsmapError, ViewerError
from tsmap.core.allocator import allocator_mode
from tsmap.core.geometry import (
    invert,
    path_length,
    relative_pose,
    rotation_angle,
    with_disparity_offset,
)

from .config import AppConfig, from_dict, load_yaml
from .io import write_json, write_png, write_text
from .runfolder import RunManifest, is_run_dir, now_iso, prepare_run_dir, update_latest_link
from .sources import open_source

log = logging.getLogger("tsmap.app")

ADAPTED_WEIGHTS = "adapted.pt"
"""``--adapt``: the adapted weights in the run folder (a checkpoint ``--weights`` loads)."""
ADAPT_STATE = "adapt_state.pt"
"""``--adapt``: the adapter's optimiser and guard state, for ``--resume``."""
STAGES = ("load", "pose", "depth", "adapt", "fusion", "viewer", "write")


@dataclass
class FrameRecord:
    """What the run remembers of one processed frame (frames.csv, poses, metrics)."""

    index: int
    """The frame's own index (its file number)."""
    position: int
    """Position in the sequence (what --start/--frames address)."""
    timestamp_s: float
    world_from_cam: np.ndarray
    pose_valid: bool
    fused: bool
    timings_ms: dict[str, float]
    disparity_metrics: dict | None = None
    gt_world_from_cam: np.ndarray | None = None
    rss_mib: float = 0.0
    """Resident memory after the frame (frames.csv): long runs must stay flat."""
    pose_source: str = ""
    """What gave the frame's pose (frames.csv, metrics.json): the source's name, or for
    ``vo+kiss`` the frame's winner (``vo``, ``fused``, ``kiss``, ``prior``)."""
    adapt_loss: float | None = None
    """``--adapt``: the photometric loss of the frame's adaptation step (None: no step)."""
    metrics_before: dict | None = None
    """``--adapt``: the disparity metrics of the initial weights on the frame (where it has
    ground truth and the run compares)."""
    disparity_offset_px: float = 0.0
    """The pair's disparity offset added to the frame's estimated disparities (frames.csv)."""
    map_offset_px: float | None = None
    """The offset its depth had when it was fused (frames.csv): the estimate of
    ``pipeline.fuse_delay_frames`` frames later, or of the last checkpoint before that."""


@dataclass
class _PendingFusion:
    """A frame's depth waiting to be fused (``PipelineConfig.fuse_delay_frames``)."""

    image: np.ndarray
    calib: object
    world_from_cam: np.ndarray
    depth: object
    """The DepthFrame with ``offset_px`` applied (arrays copied: estimators may reuse theirs)."""
    offset_px: float
    dynamic: np.ndarray | None
    done_before: int
    """Frames done before this one: where a resume starts if its integration fails."""
    record: FrameRecord | None = None
    fused_offset_px: float | None = None


@dataclass
class RunSummary:
    """The end of a run, as the CLI reports it."""

    run_dir: Path
    status: str
    """complete | interrupted | failed"""
    frames: int
    files: list[str] = field(default_factory=list)
    metrics: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------ helpers


def _make_viewer(cfg: AppConfig, run_dir: Path, calib, console):
    kind = cfg.viewer.kind
    if kind == "none":
        from tsmap.viewers.base import NullViewer

        return NullViewer()
    from tsmap.viewers.rerun_viewer import RerunViewer

    rr_cfg = dataclasses.replace(cfg.viewer.rerun, mode=kind,
                                 path=str(run_dir / "recording.rrd"))
    try:
        viewer = RerunViewer(rr_cfg, calib, recording_name=run_dir.name)
    except ViewerError as exc:
        console.print(f"[yellow]viewer {kind} unavailable ({exc}); falling back to save: "
                      f"{run_dir / 'recording.rrd'}[/yellow]")
        rr_cfg = dataclasses.replace(rr_cfg, mode="save")
        viewer = RerunViewer(rr_cfg, calib, recording_name=run_dir.name)
    url = getattr(viewer, "web_url", None)
    if url:
        console.print(f"Rerun web viewer: [bold]{url}[/bold]")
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


class _Keyframes:
    """Keyframe fusion: a frame is fused when it moved enough since the last fused one."""

    def __init__(self, translation_m: float, rotation_deg: float):
        self.t = translation_m
        self.r = np.radians(rotation_deg)
        self.last: np.ndarray | None = None

    def __call__(self, world_from_cam: np.ndarray) -> bool:
        if self.last is None:
            self.last = world_from_cam
            return True
        rel = relative_pose(self.last, world_from_cam)
        if np.linalg.norm(rel[:3, 3]) >= self.t or rotation_angle(rel) >= self.r:
            self.last = world_from_cam
            return True
        return False


# --------------------------------------------------------------------------- run state


class MappingRun:
    """One run: the rooms, the records so far, and the files in its folder."""

    def __init__(self, cfg: AppConfig, run_dir: Path, manifest: RunManifest, console):
        from tsmap.fusion.tsdf import PARTS_DIRNAME, TsdfMap
        from tsmap.pose.base import PoseConfig, make_pose_source

        from .estimators import make_estimator, resolve_method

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
        est_cfg = getattr(self.estimator, "config", None)
        manifest.weights = str(getattr(est_cfg, "weights", None) or "")
        manifest.precision = str(getattr(self.estimator, "precision", "") or "")
        manifest.allocator = allocator_mode()
        self.adapter = getattr(self.estimator, "adapter", None)
        self.reference = None
        self._reference_decided = self.adapter is None or not cfg.depth.adapt.compare
        tsdf_cfg = cfg.tsdf
        if cfg.pipeline.device != "auto" and hasattr(tsdf_cfg, "device"):
            tsdf_cfg = dataclasses.replace(tsdf_cfg, device=cfg.pipeline.device)
        # Rolling mode streams the rolled-out surface into the run folder (bounded memory).
        self.tsdf = TsdfMap(tsdf_cfg, parts_dir=run_dir / PARTS_DIRNAME)
        self.gt_poses = self.sequence.gt_poses()
        self.viewer = None
        self.records: list[FrameRecord] = []
        self.samples: list[dict] = []
        self.keyframes = _Keyframes(cfg.pipeline.keyframe_translation_m,
                                    cfg.pipeline.keyframe_rotation_deg)
        # Maps the pose source's world into the run's world (identity unless resumed).
        self.world_from_source = np.eye(4)
        self.prev_world_from_cam: np.ndarray | None = None
        self._pending: collections.deque[_PendingFusion] = collections.deque()
        self.fusion_error: Exception | None = None
        """An integration of a waiting depth that failed (save_progress drops its frames)."""
        self.fusion_failed_at: int | None = None
        """The position of the frame whose depth the map could not take."""
        # The loop state after each frame back to the oldest one still waiting for fusion:
        # what a resume needs when the waiting frames are dropped.
        self.resume_history: collections.deque[dict] = collections.deque()

    def _reference_estimator(self, frame):
        """With --adapt on a source with ground truth (judged on the run's first frame): the
        initial weights, frozen, run on the same frames (the "before" of the adaptation's
        frame-by-frame error); else None."""
        from tsmap.depth.estimator import TemporalStereoEstimator

        from .lidar import has_lidar

        self._reference_decided = True
        if frame.gt_disparity is None and not has_lidar(self.sequence):
            return None
        # It scores disparity only: no left-right pass.
        return TemporalStereoEstimator(dataclasses.replace(self.estimator.config,
                                                           lr_check=False),
                                       model=self.adapter.initial_inference_model)

    # ---------------------------------------------------------------- one frame
    def step(self, position: int, fuse_allowed: bool = True,
             ahead: int | None = None) -> FrameRecord | None:
        """Process frame ``position``; ``ahead``: the position to be processed next, whose
        images are read in the background meanwhile (sources that can)."""
        cfg = self.cfg
        timings = dict.fromkeys(STAGES, 0.0)
        t0 = time.perf_counter()
        try:
            frame = self.sequence[position]
        except FrameError as exc:
            log.warning("frame %d skipped: %s", position, exc)
            self.manifest.skipped.append({"index": int(position), "reason": str(exc)})
            self.console.print(f"[yellow]frame {position} skipped: {exc}[/yellow]")
            return None
        t1 = time.perf_counter()
        timings["load"] = (t1 - t0) * 1e3  # with prefetching: the wait for the images
        if ahead is not None and hasattr(self.sequence, "prefetch"):
            self.sequence.prefetch(ahead)

        pose_ms = 0.0
        est: PoseEstimate | None = None
        if self.pose.before_depth:
            a = time.perf_counter()
            est = self.pose.update(frame, None)
            pose_ms += (time.perf_counter() - a) * 1e3
            used_world_from_cam = self.world_from_source @ est.world_from_cam
            cur_from_prev = (np.eye(4) if self.prev_world_from_cam is None
                             else relative_pose(used_world_from_cam, self.prev_world_from_cam))
        else:
            cur_from_prev = self.pose.prior(position)
            used_world_from_cam = (np.eye(4) if self.prev_world_from_cam is None
                                   else self.prev_world_from_cam @ invert(cur_from_prev))

        a = time.perf_counter()
        depth = self.estimator(frame, cur_from_prev)
        offset = self._disparity_offset()
        depth = with_disparity_offset(depth, offset, frame.calib.fx, frame.calib.baseline_m)
        adapt_ms = float(getattr(self.estimator, "last_adapt_ms", 0.0))
        timings["depth"] = (time.perf_counter() - a) * 1e3 - adapt_ms
        timings["adapt"] = adapt_ms
        reference_ms = 0.0
        ref_depth = None
        if not self._reference_decided:
            self.reference = self._reference_estimator(frame)
        if self.reference is not None:
            # Outside the stages (and the total): a measurement, not part of mapping.
            a = time.perf_counter()
            ref_depth = with_disparity_offset(self.reference(frame, cur_from_prev), offset,
                                              frame.calib.fx, frame.calib.baseline_m)
            reference_ms = (time.perf_counter() - a) * 1e3

        if self.pose.needs_depth:
            a = time.perf_counter()
            est = self.pose.update(frame, depth)
            pose_ms += (time.perf_counter() - a) * 1e3
            refined = self.world_from_source @ est.world_from_cam
            if hasattr(self.estimator, "reanchor") and self.prev_world_from_cam is not None:
                correction = relative_pose(refined, used_world_from_cam)
                self.estimator.reanchor(correction)
                if self.reference is not None:
                    self.reference.reanchor(correction)
        timings["pose"] = pose_ms
        self._revise_poses()
        world_from_cam = self.world_from_source @ est.world_from_cam
        pose_source = str(getattr(self.pose, "frame_info", {}).get("winner", est.source))

        a = time.perf_counter()
        fused = False
        want = fuse_allowed and depth is not None
        if want and not est.valid and not cfg.pipeline.fuse_invalid_poses:
            want = False
        if want and cfg.pipeline.fuse == "keyframes":
            want = self.keyframes(world_from_cam)
        pending = None
        earlier_ms = 0.0  # integrating earlier frames' depth: their cost, not this frame's
        if want:
            delay = self._fusion_delay()
            kept = depth if delay == 0 else dataclasses.replace(
                depth, disparity=depth.disparity.copy(), valid=depth.valid.copy(),
                depth_m=depth.depth_m.copy(),
                confidence=None if depth.confidence is None else depth.confidence.copy())
            dynamic = frame.gt_dynamic if cfg.pipeline.mask_dynamic else None
            pending = _PendingFusion(frame.left, frame.calib, world_from_cam, kept, offset,
                                     dynamic, len(self.records) + len(self.manifest.skipped))
            self._pending.append(pending)
            earlier_ms = self._fuse_pending(keep=delay)
            fused = True
        timings["fusion"] = (time.perf_counter() - a) * 1e3 - earlier_ms

        gt_rel = None
        if self.gt_poses is not None:
            origin = self.gt_poses[self.manifest.frames_planned[0]]
            gt_rel = invert(origin) @ self.gt_poses[position]
        metrics = _disparity_metrics(frame, depth) if fuse_allowed else None
        before = _disparity_metrics(frame, ref_depth) if fuse_allowed else None
        last_adapt = getattr(self.estimator, "last_adapt", None)

        a = time.perf_counter()
        if self.viewer is not None and fuse_allowed and depth is not None:
            shown = dataclasses.replace(est, world_from_cam=world_from_cam, source=pose_source)
            self.viewer.log_frame(frame, depth, shown, timings,
                                  pose_error=_pose_error(world_from_cam, gt_rel),
                                  gt_world_from_cam=gt_rel)
        timings["viewer"] = (time.perf_counter() - a) * 1e3

        a = time.perf_counter()
        if fuse_allowed and cfg.pipeline.save_disparity and depth is not None:
            from .datasets.base import disparity_png_bytes

            disp = np.where(depth.valid, depth.disparity, 0.0)
            write_png(self.run_dir / "disparity" / f"{frame.index:06d}.png",
                      disparity_png_bytes(disp))
        if fuse_allowed and depth is not None and frame.gt_disparity is not None:
            self._keep_sample(frame, depth)
        timings["write"] = (time.perf_counter() - a) * 1e3
        timings["total"] = (time.perf_counter() - t0) * 1e3 - reference_ms - earlier_ms

        self.prev_world_from_cam = world_from_cam
        rec = FrameRecord(index=int(frame.index), position=int(position),
                          timestamp_s=float(frame.timestamp_s),
                          world_from_cam=world_from_cam, pose_valid=bool(est.valid),
                          fused=fused, timings_ms=timings, disparity_metrics=metrics,
                          gt_world_from_cam=gt_rel, rss_mib=_rss_mib(),
                          pose_source=pose_source,
                          adapt_loss=(None if last_adapt is None
                                      else float(last_adapt.loss["photometric"])),
                          metrics_before=before, disparity_offset_px=offset)
        if pending is not None:
            rec.map_offset_px = pending.fused_offset_px
            pending.record = rec
        return rec

    def _revise_poses(self) -> None:
        """Take the poses the pose source has revised for earlier frames (KISS-ICP registers
        the first frames again once it applies its disparity offset): their records, the
        depths still waiting to be fused and the viewer's path get them, so the trajectory
        and the map follow the source's better estimate (0009 with ``--pose kiss``: frames
        0-15, tracked before the offset was known, were 0.4 m long by frame 15, and the path
        stepped 0.53 m at frame 16 where its neighbours step 1.1 m)."""
        take = getattr(self.pose, "take_revised_poses", None)
        revised = take() if take is not None else None
        if not revised:
            return
        changed = 0
        for rec in self.records:
            pose = revised.get(rec.index)
            if pose is not None:
                rec.world_from_cam = self.world_from_source @ pose
                changed += 1
        for item in self._pending:
            if item.record is not None and item.record.index in revised:
                item.world_from_cam = item.record.world_from_cam
        log.info("pose source revised %d earlier poses", changed)
        revise = getattr(self.viewer, "revise_trajectory", None)
        if revise is not None:
            revise([r.world_from_cam for r in self.records])

    def _fusion_delay(self) -> int:
        """Frames a depth waits before it is fused: ``pipeline.fuse_delay_frames`` while the
        offset is the pose source's running estimate, none when it is fixed or absent, and
        every frame so far while the source says its estimate may still arrive (KISS-ICP
        applies its own only once it is sure, frame 17 on 0009; checkpoints bound the wait)."""
        delay = int(self.cfg.pipeline.fuse_delay_frames)
        if (delay == 0 or self.cfg.depth.disparity_offset_px is not None
                or getattr(self.estimator, "name", "") == "gt"
                or not hasattr(self.pose, "disparity_offset_px")):
            return 0
        if getattr(self.pose, "offset_pending", False):
            return len(self._pending) + 1  # this frame's depth joins them
        return delay

    def _fuse_pending(self, keep: int = 0) -> float:
        """Fuse the waiting depths, oldest first, until ``keep`` are left, each moved to the
        offset of now (a frame's own offset has seen only the motion up to it). Each
        integration's time goes to its own frame's fusion stage (and total); returns the ms
        spent on frames already recorded."""
        recorded_ms = 0.0
        while len(self._pending) > keep:
            t0 = time.perf_counter()
            item = self._pending[0]  # left waiting if the integration fails
            offset = self._disparity_offset()
            depth = with_disparity_offset(item.depth, offset - item.offset_px, item.calib.fx,
                                          item.calib.baseline_m)
            depth_m = np.where(depth.valid, depth.depth_m, 0.0).astype(np.float32)
            if item.dynamic is not None:
                depth_m[item.dynamic] = 0.0
            weight = depth.confidence if self.cfg.pipeline.fuse_confidence else None
            self.tsdf.integrate(depth_m, item.image, item.calib, item.world_from_cam,
                                weight=weight)
            self._pending.popleft()
            item.fused_offset_px = offset
            if item.record is not None:
                item.record.map_offset_px = offset
                ms = (time.perf_counter() - t0) * 1e3
                item.record.timings_ms["fusion"] += ms
                item.record.timings_ms["total"] += ms
                recorded_ms += ms
        return recorded_ms

    def _forget_unfused(self, error: Exception) -> None:
        """The map could not take a waiting depth: the frames from that one on leave the run
        (records, skips, report samples), so what is saved is what the map holds, and a
        resume processes them again from the loop state saved after the last frame kept."""
        first = self._pending[0].record
        self.fusion_error = error
        self.fusion_failed_at = None if first is None else first.position
        cut = next((i for i, r in enumerate(self.records) if r is first), len(self.records))
        if cut < len(self.records):
            at = self.records[cut].position
            self.manifest.skipped = [x for x in self.manifest.skipped if x["index"] < at]
        dropped = {r.index for r in self.records[cut:]}
        del self.records[cut:]
        self.samples = [x for x in self.samples if x["index"] not in dropped]
        self._pending.clear()
        done = len(self.records) + len(self.manifest.skipped)
        self.resume_arrays = next((a for a in self.resume_history
                                   if int(a["frames_done"]) == done), None)
        self.manifest.status = "partial"

    def _disparity_offset(self) -> float:
        """What this frame's estimated disparities get added (DepthConfig.disparity_offset_px)."""
        if getattr(self.estimator, "name", "") == "gt":
            return 0.0  # ground truth is the geometry itself
        fixed = self.cfg.depth.disparity_offset_px
        if fixed is not None:
            return float(fixed)
        return float(getattr(self.pose, "disparity_offset_px", 0.0) or 0.0)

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

    # ------------------------------------------------------------------- files
    def save_progress(self, final: bool) -> list[str]:
        """Write what was computed so far; every file goes through an atomic rename."""
        from tsmap.pose.trajectory import write_kitti, write_tum

        # The map on disk holds every frame recorded so far (a resume continues from it).
        try:
            self._fuse_pending()
        except Exception as exc:  # the caller raises it once the files are written
            log.error("fusing the waiting depth failed: %s", exc)
            self._forget_unfused(exc)
        written = []
        d = self.run_dir
        poses = np.stack([r.world_from_cam for r in self.records]) if self.records else None
        if poses is not None:
            write_kitti(d / "poses_kitti.txt", poses)
            write_tum(d / "poses_tum.txt", np.array([r.timestamp_s for r in self.records]), poses)
            written += ["poses_kitti.txt", "poses_tum.txt"]
        self._write_tables()
        written += ["timings.csv", "frames.csv"]
        self.tsdf.save(d / "tsdf.npz")
        written.append("tsdf.npz")
        if self.samples:
            buf = io.BytesIO()
            np.savez_compressed(buf, **{f"{k}_{s['index']}": v for s in self.samples
                                        for k, v in s.items() if k != "index"})
            from .io import write_bytes

            write_bytes(d / "eval_samples.npz", buf.getvalue())
        if self.adapter is not None:
            written += self._save_adaptation()
        if final:
            written += self._export_map()
        self.manifest.frames_done = len(self.records) + len(self.manifest.skipped)
        self.manifest.save(d)
        return written

    def _save_adaptation(self) -> list[str]:
        """adapted.pt (a checkpoint --weights loads), adapt_state.pt (what --resume needs
        beyond it: optimiser, guard, records) and adapt.json (what metrics.json reports)."""
        import torch
        from tsmap.core.io import atomic_write
        from tsmap.depth.checkpoint import save_checkpoint

        d = self.run_dir
        save_checkpoint(self.adapter.model, d / ADAPTED_WEIGHTS)
        state = self.adapter.state()
        atomic_write(d / ADAPT_STATE, lambda fh: torch.save(state, fh))
        summary = self.adapter.summary()
        summary["per_frame"] = [{"index": r.index, "ms": r.ms, **r.loss}
                                for r in self.adapter.records]
        write_json(d / "adapt.json", summary)
        write_json(d / "disparity_metrics_before.json",
                   [{"index": r.index, **r.metrics_before} for r in self.records
                    if r.metrics_before])
        return [ADAPTED_WEIGHTS, ADAPT_STATE, "adapt.json"]

    def _write_tables(self) -> None:
        d = self.run_dir
        out = io.StringIO()
        w = csv.writer(out)
        w.writerow(["frame", *STAGES, "total"])
        for r in self.records:
            w.writerow([r.index, *[f"{r.timings_ms[s]:.2f}" for s in STAGES],
                        f"{r.timings_ms['total']:.2f}"])
        write_text(d / "timings.csv", out.getvalue())
        out = io.StringIO()
        w = csv.writer(out)
        w.writerow(["frame", "position", "timestamp_s", "pose_valid", "fused", "epe", "d1",
                    "density", "rss_mib", "pose_source", "adapt_loss", "epe_before",
                    "d1_before", "disparity_offset_px", "map_offset_px"])
        for r in self.records:
            m = (r.disparity_metrics or {}).get("all", {})
            b = (r.metrics_before or {}).get("all", {})
            w.writerow([r.index, r.position, f"{r.timestamp_s:.6f}", int(r.pose_valid),
                        int(r.fused), _fmt(m.get("epe")), _fmt(m.get("d1")),
                        _fmt(m.get("density")), f"{r.rss_mib:.1f}", r.pose_source,
                        _fmt(r.adapt_loss), _fmt(b.get("epe")), _fmt(b.get("d1")),
                        f"{r.disparity_offset_px:.4f}",
                        "" if r.map_offset_px is None else f"{r.map_offset_px:.4f}"])
        write_text(d / "frames.csv", out.getvalue())
        write_json(d / "disparity_metrics.json",
                   [{"index": r.index, **r.disparity_metrics} for r in self.records
                    if r.disparity_metrics])

    def _export_map(self) -> list[str]:
        # Streamed from the rolled-out parts and the grid: the whole route, in bounded memory,
        # without the floating pieces under tsdf.min_component_triangles.
        stats = self.tsdf.write_map(self.run_dir / "cloud.ply", self.run_dir / "mesh.ply",
                                    self.tsdf.config.min_component_triangles)
        self.map_sizes = stats  # sizes written, and what the clean-up removed
        if self.viewer is not None and self.cfg.viewer.kind != "none":
            cloud = self.tsdf.extract_point_cloud()
            self.viewer.log_map(cloud.points, cloud.colors, self.records[-1].index
                                if self.records else 0)
            mesh = self.tsdf.extract_mesh()
            self.viewer.log_mesh(mesh.vertices, mesh.triangles, mesh.colors,
                                 getattr(mesh, "normals", None))
        return ["cloud.ply", "mesh.ply"]

    # -------------------------------------------------------------------- resume
    def restore(self) -> int:
        """Load a partial run's records and TSDF; returns how many planned frames are done."""
        from tsmap.fusion.tsdf import PARTS_DIRNAME, TsdfMap
        from tsmap.pose.trajectory import read_kitti

        d = self.run_dir
        done = self.manifest.frames_done
        if done == 0:
            return 0
        poses = read_kitti(d / "poses_kitti.txt")
        rows = list(csv.DictReader((d / "frames.csv").open()))
        trows = {int(t["frame"]): t for t in csv.DictReader((d / "timings.csv").open())}
        metrics = {}
        mpath = d / "disparity_metrics.json"
        if mpath.is_file():
            import json

            metrics = {m.pop("index"): m for m in json.loads(mpath.read_text())}
        before = {}
        bpath = d / "disparity_metrics_before.json"
        if bpath.is_file():
            import json

            before = {m.pop("index"): m for m in json.loads(bpath.read_text())}
        if len(rows) != len(poses):
            raise OutputError(f"{d}: frames.csv and poses_kitti.txt disagree "
                              f"({len(rows)} vs {len(poses)} frames); cannot resume")
        for row, T in zip(rows, poses, strict=True):
            idx = int(row["frame"])
            t = trows.get(idx, {})
            self.records.append(FrameRecord(
                index=idx, position=int(row["position"]), timestamp_s=float(row["timestamp_s"]),
                world_from_cam=T,
                pose_valid=bool(int(row["pose_valid"])), fused=bool(int(row["fused"])),
                timings_ms={s: float(t.get(s, 0.0)) for s in (*STAGES, "total")},
                disparity_metrics=metrics.get(idx), rss_mib=float(row.get("rss_mib") or 0),
                pose_source=row.get("pose_source") or "",
                adapt_loss=float(row["adapt_loss"]) if row.get("adapt_loss") else None,
                metrics_before=before.get(idx),
                disparity_offset_px=float(row.get("disparity_offset_px") or 0.0),
                map_offset_px=(float(row["map_offset_px"]) if row.get("map_offset_px")
                               else None)))
        self.tsdf = TsdfMap.load(d / "tsdf.npz", parts_dir=d / PARTS_DIRNAME)
        if self.adapter is not None:
            self._restore_adaptation()
        return done

    def _restore_adaptation(self) -> None:
        """Continue from the adapted weights and the adapter's state the run saved."""
        import torch
        from tsmap.depth.checkpoint import load_checkpoint

        d = self.run_dir
        if not (d / ADAPTED_WEIGHTS).is_file() or not (d / ADAPT_STATE).is_file():
            return
        self.adapter.load_weights(load_checkpoint(d / ADAPTED_WEIGHTS))
        self.adapter.load_state(torch.load(d / ADAPT_STATE, map_location="cpu",
                                           weights_only=False))
        # The cadence continues from the frames saved (a stop mid-frame counted one more).
        self.adapter.frames_seen = len(self.records)
        self.estimator.model = self.adapter.inference_model


def _rss_mib() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def _heap_trimmer():
    """A call that hands the heap's free pages back to the OS (glibc malloc_trim), or None.

    glibc raises its mmap threshold to the size of each large block freed; later blocks that
    size (images, depth, scratch grids, checkpoint copies) then come from the heap, whose
    freed pages stay resident. A long run's resident memory saw-toothed by ~50 MiB that way
    (435-502 MiB after frame 100 of a 1,000-frame 188x620 drive). Trimming after every frame
    keeps it at the memory in use; its cost is recorded in each frame's ``write`` time.
    """
    import ctypes
    import sys

    if not sys.platform.startswith("linux"):
        return None
    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):  # not glibc (musl has no malloc_trim)
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return lambda: trim(0)


def _fmt(v) -> str:
    return "" if v is None else f"{float(v):.4f}"


# -------------------------------------------------------------------------- the loop


class _Interrupt:
    """SIGINT/SIGTERM set a flag; the loop finishes the frame, saves, and stops."""

    def __init__(self):
        self.hit = False
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread (tests calling run_mapping)
                pass
        return self

    def _handle(self, signum, frame):
        if self.hit:  # a second Ctrl-C: stop now
            raise KeyboardInterrupt
        self.hit = True

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def _console():
    from rich.console import Console

    return Console(stderr=True, highlight=False)


def run_mapping(cfg: AppConfig, out: Path | None = None, overwrite: bool = False) -> RunSummary:
    """Run the pipeline on ``cfg``'s source into a new run folder."""
    from tsmap import __version__

    from .datasets.base import check_range

    console = _console()
    run_dir = prepare_run_dir(out, overwrite, create=False)
    manifest = RunManifest(version=__version__, source=cfg.source.path, started=now_iso())
    # Everything that can fail on user input happens before the folder exists.
    run = MappingRun(cfg, run_dir, manifest, console)
    positions = check_range(len(run.sequence), cfg.source.start, cfg.source.frames,
                            cfg.source.path)
    manifest.frames_planned = [int(p) for p in positions]
    prepare_run_dir(run_dir, overwrite, create=True)
    write_text(run_dir / "config.yaml", cfg.to_yaml())
    manifest.save(run_dir)
    if out is None:
        update_latest_link(run_dir)
    return _loop(run, start_at=0)


def resume_run(run_dir: Path, viewer: str | None = None,
               viewer_url: str | None = None) -> RunSummary:
    """Continue a partial run from its last saved state."""
    run_dir = Path(run_dir)
    if not is_run_dir(run_dir):
        raise OutputError(f"{run_dir}: not a tsmap run folder (no run.json); nothing to resume")
    manifest = RunManifest.load(run_dir)
    if manifest.status == "complete":
        raise OutputError(f"{run_dir}: run is already complete; nothing to resume")
    data = load_yaml(run_dir / "config.yaml")
    cfg = from_dict(AppConfig, data)
    if viewer is not None:
        cfg.viewer.kind = viewer
    if viewer_url is not None:
        cfg.viewer.rerun = dataclasses.replace(cfg.viewer.rerun, url=viewer_url)
    console = _console()
    run = MappingRun(cfg, run_dir, manifest, console)
    done = run.restore()
    manifest.status = "running"
    exact = _restore_resume_state(run, done)
    how = ("the pose source's saved state restored" if exact else
           "the pose source re-started on the last saved frame")
    manifest.note = f"resumed at planned frame {done} ({how})"
    console.print(f"resuming {run_dir} after {done} of {len(manifest.frames_planned)} frames "
                  f"({how})")
    stateful_depth = hasattr(run.estimator, "reanchor")
    if done > 0 and run.records and (not exact or stateful_depth):
        # Warm the network (and a pose source without saved state) on the last saved frame;
        # a re-started source's output is mapped onto the saved pose so the trajectory
        # continues seamlessly. A restored source returns its saved pose for that frame.
        last = run.records[-1]
        if (not exact and last.disparity_offset_px and cfg.depth.disparity_offset_px is None
                and hasattr(run.pose, "continue_with_offset")):
            # A re-started KISS-ICP would map 16 frames without the offset it had estimated.
            run.pose.continue_with_offset(last.disparity_offset_px)
        if run.adapter is not None:
            run.adapter.paused = True  # that frame was adapted on already
        warm = run.step(manifest.frames_planned[done - 1], fuse_allowed=False)
        if run.adapter is not None:
            run.adapter.paused = False
        if warm is not None and not exact:
            run.world_from_source = last.world_from_cam @ invert(warm.world_from_cam)
        if not exact:
            run.prev_world_from_cam = last.world_from_cam
    return _loop(run, start_at=done)


# ------------------------------------------------------------------ resume state, crash log
# The loop state a resume needs beyond the saved files: the pose source's own state (when it
# can give one as arrays: StereoVO.snapshot) and the exact poses the next frame builds on.
# Taken after every completed frame (cheap: a few hundred kB of copies), written with every
# checkpoint and when a run stops early, so a crash mid-frame saves the state of the frame
# before it, the one the saved poses end with.


def _remember_resume_state(run: MappingRun) -> None:
    arrays = {
        "frames_done": np.array(len(run.records) + len(run.manifest.skipped)),
        "world_from_source": run.world_from_source.copy(),
        "prev_world_from_cam": (np.zeros((0, 4)) if run.prev_world_from_cam is None
                                else run.prev_world_from_cam.copy()),
        "fusion_keyframe": (np.zeros((0, 4)) if run.keyframes.last is None
                            else np.array(run.keyframes.last, dtype=np.float64)),
    }
    snapshot = getattr(run.pose, "snapshot", None)
    if callable(snapshot):
        arrays.update({f"pose.{k}": v for k, v in snapshot().items()})
    run.resume_arrays = arrays
    history = run.resume_history
    history.append(arrays)
    oldest = run._pending[0].done_before if run._pending else int(arrays["frames_done"])
    while int(history[0]["frames_done"]) < oldest:
        history.popleft()


def _write_resume_state(run: MappingRun, complete: bool) -> None:
    from .runfolder import RESUME_STATE

    path = run.run_dir / RESUME_STATE
    arrays = getattr(run, "resume_arrays", None)
    if complete or arrays is None:
        path.unlink(missing_ok=True)  # a complete run resumes nothing
        return
    from .io import write_bytes

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_bytes(path, buf.getvalue())


def _restore_resume_state(run: MappingRun, done: int) -> bool:
    """Restore the saved loop and pose-source state; False when there is none to restore
    (a source without snapshots, a run saved before the file existed, or a mismatch)."""
    from .runfolder import RESUME_STATE

    path = run.run_dir / RESUME_STATE
    restore = getattr(run.pose, "restore", None)
    if done == 0 or not path.is_file() or not callable(restore):
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        log.warning("%s unreadable (%s); the pose source re-starts instead", path, exc)
        return False
    pose_arrays = {k[len("pose."):]: v for k, v in arrays.items() if k.startswith("pose.")}
    if int(arrays.get("frames_done", -1)) != done or not pose_arrays:
        return False
    restore(pose_arrays)
    run.world_from_source = np.array(arrays["world_from_source"])
    prev = arrays["prev_world_from_cam"]
    run.prev_world_from_cam = prev.copy() if prev.size else None
    kf = arrays["fusion_keyframe"]
    run.keyframes.last = kf.copy() if kf.size else None
    return True


def _write_crash_log(run: MappingRun, error: BaseException, position: int | None,
                     also: BaseException | None) -> Path | None:
    """The traceback (and what the run was doing) in <run>/crash.log; None if unwritable."""
    import platform
    import sys
    import traceback

    from tsmap import __version__

    from .runfolder import CRASH_LOG

    lines = [f"tsmap {__version__} internal error, {now_iso()}",
             f"command: {' '.join(sys.argv)}",
             f"python {platform.python_version()} on {platform.platform()}",
             f"run folder: {run.run_dir}",
             f"frame (sequence position): {position if position is not None else 'none'}",
             f"frames saved: {run.manifest.frames_done} of {len(run.manifest.frames_planned)}",
             "", *traceback.format_exception(error)]
    if also is not None and also is not error:
        lines += ["", "saving the partial run failed as well:",
                  *traceback.format_exception(also)]
    path = run.run_dir / CRASH_LOG
    try:
        write_text(path, "\n".join(line.rstrip("\n") for line in lines) + "\n")
    except (TsmapError, OSError):
        return None
    return path


def _loop(run: MappingRun, start_at: int) -> RunSummary:
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from .runfolder import RunFailed

    cfg, console, manifest = run.cfg, run.console, run.manifest
    planned = manifest.frames_planned
    status = "complete"
    error: BaseException | None = None
    run.viewer = _make_viewer(cfg, run.run_dir, run.sequence.calib, console)
    precision = f" ({manifest.precision})" if manifest.precision else ""
    console.print(f"tsmap: {run.sequence.format} source {cfg.source.path} | "
                  f"{len(planned)} frames | pose {cfg.pose.source} | depth {run.depth_method}"
                  f"{precision} | run folder {run.run_dir}")
    columns = (TextColumn("[bold]mapping"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[fps]:.2f} fr/s"), TimeElapsedColumn(),
               TextColumn("eta"), TimeRemainingColumn())
    t_start = time.perf_counter()
    position: int | None = None
    # The network reaches the same peak at every frame (and an adapting one its training
    # graph at every step); pages handed back after each frame are faulted in again by the
    # next forward (KITTI 0009, fp32, alternated in one process: 1670 / 1622 ms a frame
    # trimmed, 1261 / 1408 untrimmed, peak RSS 1.6-1.7 -> 2.0-2.1 GiB; --adapt every 4th
    # frame: 1023 ms trimmed, 809 untrimmed). So
    # only the classical depth's runs, whose heap saw-tooths, are trimmed.
    trim = _heap_trimmer() if run.depth_method != "temporalstereo" else None
    try:
        with _Interrupt() as interrupt, Progress(*columns, console=console,
                                                 transient=False) as bar:
            task = bar.add_task("map", total=len(planned), completed=start_at, fps=0.0)
            n_new = 0
            for k in range(start_at, len(planned)):
                if interrupt.hit:
                    status = "interrupted"
                    break
                position = planned[k]
                ahead = planned[k + 1] if k + 1 < len(planned) else None
                rec = run.step(position, ahead=ahead)
                if rec is not None:
                    run.records.append(rec)
                n_new += 1
                every = cfg.viewer.rerun.map_every if cfg.viewer.kind != "none" else 0
                if every and rec is not None and len(run.records) % every == 0:
                    # The live map is part of the viewer's cost of this frame.
                    a = time.perf_counter()
                    # The thinned route plus the grid: a cost that does not grow with it.
                    cloud = run.tsdf.extract_preview_cloud()
                    run.viewer.log_map(cloud.points, cloud.colors, rec.index)
                    extra = (time.perf_counter() - a) * 1e3
                    rec.timings_ms["viewer"] += extra
                    rec.timings_ms["total"] += extra
                _remember_resume_state(run)
                if trim is not None and rec is not None:
                    a = time.perf_counter()
                    trim()
                    extra = (time.perf_counter() - a) * 1e3
                    rec.timings_ms["write"] += extra
                    rec.timings_ms["total"] += extra
                    rec.rss_mib = _rss_mib()  # after the trim: the memory in use
                position = None  # the frame is complete: a later failure is not its own
                if cfg.pipeline.checkpoint_every and (k + 1) % cfg.pipeline.checkpoint_every == 0:
                    run.save_progress(final=False)
                    _write_resume_state(run, complete=False)
                    if run.fusion_error is not None:
                        raise run.fusion_error
                bar.update(task, advance=1, fps=n_new / (time.perf_counter() - t_start))
            if interrupt.hit and status != "interrupted":
                status = "interrupted"
    except KeyboardInterrupt:
        status = "interrupted"
    except Exception as exc:  # a crash (or a user error) mid-run still saves what was computed
        status = "failed"
        error = exc
    manifest.status = "complete" if status == "complete" else "partial"
    manifest.finished = now_iso()
    files: list[str] = []
    save_error: BaseException | None = None
    try:
        files = run.save_progress(final=True)
        if run.fusion_error is not None and error is None:
            status, error = "failed", run.fusion_error
        _write_resume_state(run, complete=status == "complete")
    except Exception as exc:
        save_error = exc
    finally:
        if run.viewer is not None:
            try:
                run.viewer.close()
            except Exception as exc:
                save_error = save_error or exc
    if (run.run_dir / "recording.rrd").is_file():
        files.append("recording.rrd")
    if cfg.pipeline.save_disparity:
        files.append("disparity/")
    metrics = {}
    eval_error: BaseException | None = None
    if status == "complete" and save_error is None:
        try:
            metrics = _final_eval(run, console)
        except Exception as exc:  # a bug in the metrics: the complete map stays complete
            eval_error = exc
    manifest.save(run.run_dir)
    if eval_error is not None:
        crash_log = _write_crash_log(run, eval_error, None, None)
        raise RunFailed(run.run_dir, None, manifest.frames_done, crash_log, eval_error,
                        evaluating=True) from eval_error
    if isinstance(error, TsmapError):
        raise error  # bad input met mid-run: one line and exit 2; the partial run is saved
    if error is None and save_error is not None:
        if isinstance(save_error, TsmapError):
            raise save_error
        error, save_error = save_error, None
    if error is not None:
        if error is run.fusion_error:
            position = run.fusion_failed_at  # the frame whose depth failed, not the one after
        crash_log = _write_crash_log(run, error, position, save_error)
        raise RunFailed(run.run_dir, position, manifest.frames_done, crash_log,
                        error) from error
    summary = RunSummary(run_dir=run.run_dir, status=status, frames=len(run.records),
                         files=files, metrics=metrics)
    _print_summary(run, summary, time.perf_counter() - t_start, console)
    return summary


def _final_eval(run: MappingRun, console) -> dict:
    from .evaluate import evaluate_run

    try:
        return evaluate_run(run.run_dir, sequence=run.sequence, quiet=True, as_dict=True)
    except TsmapError as exc:
        console.print(f"[yellow]evaluation skipped: {exc}[/yellow]")
        return {}


def _number(value, spec: str, scale: float = 1.0) -> str:
    """A metric for the summary, '-' where there is none (e.g. a trajectory of one frame)."""
    if value is None or not math.isfinite(float(value)):
        return "-"
    return format(scale * float(value), spec)


def _print_summary(run: MappingRun, summary: RunSummary, wall_s: float, console) -> None:
    from rich.table import Table

    recs = run.records
    title = {"complete": "run complete", "interrupted": "run PARTIAL (interrupted)",
             "failed": "run PARTIAL (failed)"}[summary.status]
    t = Table(title=f"tsmap: {title}", show_header=False, box=None)
    depth_txt = run.depth_method + (f", {run.manifest.precision}" if run.manifest.precision
                                    else "")
    if recs and any(r.disparity_offset_px for r in recs):
        how = ("fixed" if run.cfg.depth.disparity_offset_px is not None
               else "KISS-ICP's estimate" if run.cfg.pose.source == "kiss" else "VO's estimate")
        depth_txt += f"; disparity offset {recs[-1].disparity_offset_px:+.2f} px ({how})"
    t.add_row("depth", depth_txt)
    t.add_row("frames", f"{len(recs)} mapped, {sum(r.fused for r in recs)} fused, "
              f"{len(run.manifest.skipped)} skipped, "
              f"{sum(not r.pose_valid for r in recs)} with an invalid pose")
    if recs:
        med = {s: float(np.median([r.timings_ms[s] for r in recs])) for s in (*STAGES, "total")}
        shown = [s for s in STAGES if s != "adapt" or run.adapter is not None]
        stage_txt = ", ".join(f"{s} {med[s]:.0f}" for s in shown)
        t.add_row("median ms/frame", f"{stage_txt} | total {med['total']:.0f} "
                  f"({1000.0 / max(med['total'], 1e-6):.2f} fr/s)")
        t.add_row("wall time", f"{wall_s:.1f} s")
        poses = np.stack([r.world_from_cam for r in recs])
        t.add_row("trajectory", f"{path_length(poses):.1f} m")
    sizes = getattr(run, "map_sizes", None)
    if sizes:
        t.add_row("map", f"{sizes['cloud_points']:,} points, {sizes['mesh_vertices']:,} "
                  f"vertices, {sizes['mesh_triangles']:,} triangles, "
                  f"{run.tsdf.num_blocks:,} voxel blocks")
    m = summary.metrics or {}
    traj = m.get("trajectory") or {}
    if traj and traj.get("ate_rmse_m") is None and traj.get("endpoint_drift_pct") is None:
        t.add_row("trajectory error", "- (a path of one frame)")
    elif traj:
        t.add_row("trajectory error", f"ATE {_number(traj.get('ate_rmse_m'), '.3f')} m, "
                  f"drift {_number(traj.get('endpoint_drift_pct'), '.2f')} % of path")
    disp = (m.get("disparity") or {}).get("all") or {}
    if disp:
        t.add_row("disparity error", f"EPE {_number(disp.get('epe'), '.2f')} px, "
                  f"D1 {_number(disp.get('d1'), '.1f')} % ({disp.get('n') or 0:,} gt px)")
    mp = m.get("map") or {}
    if mp:
        t.add_row("map error", f"accuracy {_number(mp.get('accuracy_mean_m'), '.3f')} m, "
                  f"completeness {_number(mp.get('completeness'), '.1f', 100)} %")
    ml = m.get("map_lidar") or {}
    at = (ml.get("at") or {}).get("0.2")
    if at:
        t.add_row("map vs LiDAR", f"at 0.2 m precision {100 * at['precision']:.1f} %, recall "
                  f"{100 * at['recall']:.1f} %, F {100 * at['fscore']:.1f} %; median error "
                  f"{ml.get('error_median_m') or float('nan'):.3f} m "
                  f"({ml.get('reference', {}).get('scans', 0)} scans)")
    tl = (m.get("trajectory_lidar") or {})
    if tl.get("estimated"):
        gt_txt = ""
        if tl.get("ground_truth"):
            gt_txt = (f"; ground truth {tl['ground_truth'].get('endpoint_drift_pct') or 0:.2f} "
                      "% off it")
        t.add_row("drift vs LiDAR", f"{tl['estimated'].get('endpoint_drift_pct') or 0:.2f} % "
                  f"of path against the LiDAR chain{gt_txt}")
    t.add_row("run folder", str(run.run_dir))
    t.add_row("files", ", ".join(summary.files + (["metrics.json", "report.md"]
                                                   if summary.metrics else [])))
    if summary.status != "complete":
        t.add_row("resume with", f"tsmap run --resume {run.run_dir}")
    else:
        look = [f"{run.run_dir / 'report.md'}"]
        if (run.run_dir / "mesh_perspective.png").is_file():
            look.append(f"{run.run_dir / 'mesh_perspective.png'}")
        if (run.run_dir / "recording.rrd").is_file():
            look.append(f"rerun {run.run_dir / 'recording.rrd'}")
        t.add_row("look at", "\n".join(look))
    console.print(t)
