"""The per-frame mapping loop (DESIGN.md "What flows between rooms") and its run folder.

Per frame t (:meth:`MappingRun.step`):
1. pose before depth where the source can (StereoVO): ``est = pose.update(frame, None)``;
   cur_from_prev for the network comes from it. Otherwise cur_from_prev = ``pose.prior(t)``.
2. ``depth = estimator(frame, cur_from_prev)`` (TemporalStereo reuses its state).
3. pose after depth where the source needs it (KISS-ICP): ``est = pose.update(frame, depth)``;
   the network's state is then re-anchored with the refined pose.
4. TSDF integration (every frame or keyframes), viewer logging, per-stage timings. While the
   pair's disparity offset is the pose source's running estimate, a frame's depth is fused
   ``pipeline.fuse_delay_frames`` frames later, with the estimate reached by then
   (:mod:`.fusion_queue`).

Files are checkpointed every ``pipeline.checkpoint_every`` frames and on interruption, so a
Ctrl-C or a crash leaves a valid, resumable run folder (``tsmap run --resume RUN_DIR``;
:mod:`.resume`). The modules: :mod:`.step` (the run and one frame), :mod:`.fusion_queue`,
:mod:`.records` (frames.csv, timings.csv), :mod:`.outputs` (what a checkpoint writes),
:mod:`.resume`, :mod:`.loop` (the run loop) and :mod:`.summary`.
"""

from .loop import resume_run, run_mapping
from .records import STAGES, FrameRecord
from .step import MappingRun, make_viewer
from .summary import RunSummary

__all__ = ["STAGES", "FrameRecord", "MappingRun", "RunSummary", "make_viewer", "resume_run",
           "run_mapping"]
