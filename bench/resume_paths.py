"""A resumed run against the same run never stopped: how far apart their poses and maps end.

Usage: python bench/resume_paths.py OUT [--pose SPEC] [--depth METHOD] [--size HxW]
                                    [--seed N] [--frames N] [--stops K1,K2,...]
                                    [--set KEY=VALUE ...] [--drop-state]

Writes a synthetic street (``tsmap synth``, KITTI raw layout) to OUT/drive, maps it once
uninterrupted (OUT/whole), then for every stop K: the same run stopped by Ctrl-C after K
frames (the loop finishes the frame, saves the run as partial) and resumed with
``tsmap run --resume`` (OUT/stopK). Checkpoints every 5 frames, TSDF voxel 0.2 m. Printed per
stop: the resume note (saved state restored, or the pose source re-started), whether
poses_kitti.txt is byte-identical, the largest distance between the two runs' camera
positions (m) and rotations (deg) over the frames, both runs' ATE against the drive's exact
poses, and both maps' accuracy and completeness against its exact surface; with a network
depth also each frame's disparity EPE (px). ``--pose file:gt`` reads the drive's own
gt/poses_kitti.txt. ``--drop-state``: resume_state.npz is deleted before each resume, so even
``vo`` re-starts on the last saved frame (what a damaged or stale resume state leads to).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import signal
import sys
from pathlib import Path

import numpy as np


def _poses(run: Path) -> np.ndarray:
    rows = np.loadtxt(run / "poses_kitti.txt").reshape(-1, 3, 4)
    return np.concatenate([rows, np.tile([[[0.0, 0.0, 0.0, 1.0]]], (len(rows), 1, 1))], 1)


def _apart(a: Path, b: Path) -> tuple[np.ndarray, np.ndarray]:
    pa, pb = _poses(a), _poses(b)
    dpos = np.linalg.norm(pa[:, :3, 3] - pb[:, :3, 3], axis=1)
    chord = np.linalg.norm(pa[:, :3, :3] - pb[:, :3, :3], axis=(1, 2))  # 2 sqrt(2) sin(a/2)
    return dpos, np.degrees(2 * np.arcsin(np.clip(chord / (2 * np.sqrt(2)), 0.0, 1.0)))


def _epe(run: Path) -> list[str]:
    with (run / "frames.csv").open() as fh:
        return [r["epe"] for r in csv.DictReader(fh)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path)
    p.add_argument("--pose", default="kiss")
    p.add_argument("--depth", default="sgbm")
    p.add_argument("--size", default="188x621")
    p.add_argument("--seed", type=int, default=8)
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--stops", default="4,7,10")
    p.add_argument("--set", dest="settings", action="append", default=[])
    p.add_argument("--drop-state", action="store_true")
    a = p.parse_args()

    from tsmap.app.cli import main as tsmap
    from tsmap.app.pipeline import MappingRun
    from tsmap.app.synth import synth_command

    a.out.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(a.out / "drive", ignore_errors=True)  # rendered again: the same bytes
    drive = synth_command(out=a.out / "drive", frames=a.frames, scene="street", size=a.size,
                          seed=a.seed)
    pose = f"file:{drive / 'gt' / 'poses_kitti.txt'}" if a.pose == "file:gt" else a.pose
    cfg = a.out / "resume.yaml"
    cfg.write_text("pipeline:\n  checkpoint_every: 5\n")
    extra = [x for s in a.settings for x in ("--set", s)]

    def run_args(out: Path) -> list[str]:
        return ["run", str(drive), "--config", str(cfg), "--pose", pose, "--depth", a.depth,
                "--voxel", "0.2", "--out", str(out), *extra]

    whole = a.out / "whole"
    shutil.rmtree(whole, ignore_errors=True)
    if tsmap(run_args(whole)) != 0:
        return 1
    real = MappingRun.step
    rows = []
    for stop in (int(s) for s in a.stops.split(",")):
        cut = a.out / f"stop{stop}"
        shutil.rmtree(cut, ignore_errors=True)
        calls = []

        def step(self, *args, _stop=stop, _calls=calls, **kwargs):
            rec = real(self, *args, **kwargs)
            _calls.append(1)
            if len(_calls) == _stop:
                os.kill(os.getpid(), signal.SIGINT)
            return rec

        MappingRun.step = step
        try:
            stopped = tsmap(run_args(cut))
        finally:
            MappingRun.step = real
        if a.drop_state:
            (cut / "resume_state.npz").unlink(missing_ok=True)
        resumed = tsmap(["run", "--resume", str(cut)])
        if (stopped, resumed) != (130, 0):
            print(f"stop {stop}: exit codes {stopped}, {resumed}", file=sys.stderr)
            return 1
        dpos, drot = _apart(whole, cut)
        mw, mc = (json.loads((r / "metrics.json").read_text()) for r in (whole, cut))
        rows.append((stop, json.loads((cut / "run.json").read_text())["note"],
                     (whole / "poses_kitti.txt").read_bytes() == (cut / "poses_kitti.txt")
                     .read_bytes(), dpos.max(), drot.max(), mw, mc, _epe(whole), _epe(cut)))
    print(f"\n{a.pose} on the {a.size} street seed {a.seed}, {a.frames} frames, depth "
          f"{a.depth}")
    for stop, note, same, dp, dr, mw, mc, ew, ec in rows:
        tw, tc, gw, gc = mw["trajectory"], mc["trajectory"], mw["map"], mc["map"]
        print(f"stop {stop}: {note}; poses {'identical' if same else 'differ'}; apart "
              f"{dp:.4f} m, {dr:.3f} deg; ATE {tw['ate_rmse_m']:.4f} -> "
              f"{tc['ate_rmse_m']:.4f} m; map accuracy {gw['accuracy_mean_m']:.4f} -> "
              f"{gc['accuracy_mean_m']:.4f} m, completeness {gw['completeness']:.4f} -> "
              f"{gc['completeness']:.4f}")
        if a.depth not in ("sgbm", "gt"):
            print(f"  EPE per frame (px): {' '.join(ew)}\n              resumed: {' '.join(ec)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
