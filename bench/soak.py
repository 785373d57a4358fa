"""Soak: long synthetic street drives through the whole pipeline, every frame's memory and time.

Usage: python bench/soak.py OUT [--frames 1000] [--size 188x620] [--seed 5]
       [--poses vo,kiss,vo+kiss] [--network-frames 300] [--network-size 192x640]
       [--no-network] [--only NAME[,NAME]] [--report-only]

Writes the synthetic street once (OUT/data, KITTI raw layout, as `tsmap synth` does), then maps
it with `tsmap run` in a separate process per configuration, so each resident memory is that
run's own: SGBM depth with each pose source for --frames frames, and the bundled network
(TemporalStereo at --network-size) with VO for --network-frames. The run folders
OUT/runs/NAME hold the per-frame resident memory (frames.csv, rss_mib) and time
(timings.csv); stdout and stderr go to OUT/logs/NAME.log.

Resumable: rerun the same command and a complete run is skipped, a partial one (stopped,
crashed, killed) continues with `tsmap run --resume`. A run that fails is reported and the
next one starts.

Ends with OUT/soak.md (per run: frames, frames/s, drift and ATE against the ground truth,
resident memory at frames 100, 500 and the last, growth after frame 100, and the whole run's
peak with the export and evaluation, OUT/logs/NAME.peak_mib.txt) and OUT/soak.png
(memory, time per frame and position error against the frame number). The machine load
(os.getloadavg) is logged around every run: time per frame on a shared machine includes other
processes' time.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

DRIVE = Path("2011_01_01") / "2011_01_01_drive_0001_sync"


def _log(msg: str) -> None:
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"[{time.strftime('%H:%M:%S')} load {load}] {msg}", flush=True)


def _tsmap(*args: str) -> list[str]:
    return [sys.executable, "-m", "tsmap.app.cli", *args]


def _data(out: Path, args) -> Path:
    drive = out / "data" / DRIVE
    done = out / "data" / "complete.json"
    want = {"frames": args.frames, "size": args.size, "seed": args.seed}
    if done.is_file() and json.loads(done.read_text()) == want:
        return drive
    frames = max(args.frames, args.network_frames)
    _log(f"writing {frames} synthetic frames at {args.size} to {out / 'data'}")
    subprocess.run(_tsmap("synth", str(out / "data"), "--frames", str(frames), "--scene",
                          "street", "--size", args.size, "--seed", str(args.seed)), check=True)
    done.write_text(json.dumps(want))
    return drive


def _configs(args) -> list[dict]:
    runs = [{"name": f"{p}_sgbm", "pose": p, "depth": "sgbm", "frames": args.frames}
            for p in args.poses.split(",")]
    if not args.no_network:
        runs.append({"name": "vo_network", "pose": "vo", "depth": "temporalstereo",
                     "frames": args.network_frames, "network_size": args.network_size})
    if args.only:
        keep = set(args.only.split(","))
        runs = [r for r in runs if r["name"] in keep]
    return runs


def _status(run_dir: Path) -> str:
    manifest = run_dir / "run.json"
    if not manifest.is_file():
        return "absent"
    return json.loads(manifest.read_text()).get("status", "absent")


def _run(out: Path, drive: Path, cfg: dict) -> dict:
    run_dir = out / "runs" / cfg["name"]
    log_path = out / "logs" / f"{cfg['name']}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    status = _status(run_dir)
    if status == "complete":
        _log(f"{cfg['name']}: complete, skipped")
        return {"exit": 0}
    if status == "absent":
        extra = []
        if "network_size" in cfg:
            h, w = (int(v) for v in cfg["network_size"].split("x"))
            yaml = out / "runs" / f"{cfg['name']}.yaml"
            yaml.parent.mkdir(parents=True, exist_ok=True)
            yaml.write_text(f"depth:\n  network:\n    network_size: [{h}, {w}]\n")
            extra = ["--config", str(yaml)]
        cmd = _tsmap("run", str(drive), "--pose", cfg["pose"], "--depth", cfg["depth"],
                     "--frames", str(cfg["frames"]), "--viewer", "none", "--out", str(run_dir),
                     "--overwrite", *extra)
    else:
        cmd = _tsmap("run", "--resume", str(run_dir))
    _log(f"{cfg['name']}: {' '.join(cmd[3:])}")
    t0 = time.perf_counter()
    with log_path.open("a") as fh:
        fh.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} load {os.getloadavg()} "
                 f"{' '.join(cmd)}\n")
        fh.flush()
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT)
        # wait4 gives this child's own peak resident memory: the whole run, export and
        # evaluation included (frames.csv's rss_mib ends with the last frame).
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = code = os.waitstatus_to_exitcode(status)
    peak = usage.ru_maxrss / 1024.0  # kB on Linux
    peaks = out / "logs" / f"{cfg['name']}.peak_mib.txt"
    with peaks.open("a") as fh:  # one line per attempt (a resume is one more)
        fh.write(f"{peak:.0f}\n")
    _log(f"{cfg['name']}: exit {code} after {time.perf_counter() - t0:.0f} s, "
         f"peak resident memory {peak:.0f} MiB")
    return {"exit": code}


def _read_csv(path: Path) -> list[dict]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def _gt(drive: Path) -> np.ndarray:
    from tsmap.app.datasets.detect import open_sequence

    gt = np.asarray(open_sequence(str(drive)).gt_poses())
    return np.linalg.inv(gt[0]) @ gt


def _summary(out: Path, drive: Path, cfg: dict, gt: np.ndarray) -> dict | None:
    from tsmap.pose.trajectory import read_kitti

    run_dir = out / "runs" / cfg["name"]
    if not (run_dir / "frames.csv").is_file():
        return None
    rows = _read_csv(run_dir / "frames.csv")
    times = _read_csv(run_dir / "timings.csv")
    rss = np.array([float(r["rss_mib"]) for r in rows])
    total = np.array([float(t["total"]) for t in times])
    pos = np.array([int(r["position"]) for r in rows])
    est = read_kitti(run_dir / "poses_kitti.txt")
    err = np.linalg.norm(est[:, :3, 3] - gt[pos, :3, 3], axis=1)
    path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[pos, :3, 3], axis=0),
                                                           axis=1))])
    from tsmap.pose.metrics import trajectory_metrics

    tm = trajectory_metrics(est, gt[pos])
    parts = run_dir / "map_parts"
    disk = sum(f.stat().st_size for f in parts.glob("*.npz")) if parts.is_dir() else 0

    peaks = out / "logs" / f"{cfg['name']}.peak_mib.txt"
    whole = (max(float(v) for v in peaks.read_text().split()) if peaks.is_file()
             else float("nan"))

    def at(frame: int) -> float:
        return float(rss[frame - 1]) if len(rss) >= frame else float("nan")

    after = rss[100:] if len(rss) > 100 else rss[-1:]
    return {
        "name": cfg["name"], "status": _status(run_dir), "frames": len(rows),
        "planned": cfg["frames"], "path_m": float(path[-1]),
        "fps_median": 1000.0 / float(np.median(total)),
        "fps_mean": len(total) / (float(total.sum()) / 1000.0),
        "drift_pct": float(tm["drift"]["percent"]),
        "ate_m": float(tm["ate"]["rmse"] if isinstance(tm["ate"], dict) else tm["ate"]),
        "end_error_m": float(err[-1]),
        "rss_100": at(100), "rss_500": at(500), "rss_last": float(rss[-1]),
        "growth_after_100_pct": 100.0 * (float(after.max()) / at(100) - 1.0),
        "peak_mib": float(rss.max()), "whole_run_peak_mib": whole, "parts_mib": disk / 2**20,
        "invalid_poses": int(sum(1 - int(r["pose_valid"]) for r in rows)),
        "series": {"rss": rss, "ms": total, "err": err, "frame": np.arange(1, len(rss) + 1)},
    }


def _report(out: Path, summaries: list[dict], results: dict, args) -> None:
    lines = ["# Soak", "",
             f"Synthetic street, seed {args.seed}, {args.size}, `--viewer none`; written by "
             f"bench/soak.py. Load average at the end: "
             f"{' '.join(f'{x:.1f}' for x in os.getloadavg())} (2 cores).", "",
             "| run | frames | path m | fr/s (median) | fr/s (mean) | drift % | ATE m | "
             "invalid poses | RSS MiB @100 | @500 | @last | growth after 100 | peak MiB | "
             "whole-run peak MiB | map parts on disk MiB | exit |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        lines.append(
            f"| {s['name']} | {s['frames']}/{s['planned']} | {s['path_m']:.0f} | "
            f"{s['fps_median']:.2f} | {s['fps_mean']:.2f} | {s['drift_pct']:.2f} | "
            f"{s['ate_m']:.2f} | {s['invalid_poses']} | {s['rss_100']:.0f} | "
            f"{s['rss_500']:.0f} | {s['rss_last']:.0f} | {s['growth_after_100_pct']:+.1f} % | "
            f"{s['peak_mib']:.0f} | {s['whole_run_peak_mib']:.0f} | {s['parts_mib']:.0f} | "
            f"{results.get(s['name'], {}).get('exit', '-')} |")
    (out / "soak.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    _plot(out / "soak.png", summaries)


def _plot(path: Path, summaries: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3, 1, figsize=(10, 11), sharex=True)
    for s in summaries:
        f = s["series"]["frame"]
        ax[0].plot(f, s["series"]["rss"], label=s["name"])
        ms = s["series"]["ms"]
        k = 25
        trail = np.array([np.median(ms[max(0, i - k + 1):i + 1]) for i in range(len(ms))])
        ax[1].plot(f, trail, label=s["name"])
        ax[2].plot(f, s["series"]["err"], label=s["name"])
    ax[0].set_ylabel("resident memory (MiB)")
    ax[0].axvline(100, color="grey", lw=0.5)
    ax[1].set_ylabel("time per frame (ms, trailing median of 25)")
    ax[1].set_yscale("log")
    ax[2].set_ylabel("position error vs ground truth (m)")
    ax[2].set_xlabel("frame")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--size", default="188x620")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--poses", default="vo,kiss,vo+kiss")
    ap.add_argument("--network-frames", type=int, default=300)
    ap.add_argument("--network-size", default="192x640")
    ap.add_argument("--no-network", action="store_true")
    ap.add_argument("--only", default="")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    drive = _data(out, args)
    configs = _configs(args)
    results = {}
    if not args.report_only:
        for cfg in configs:
            results[cfg["name"]] = _run(out, drive, cfg)
    gt = _gt(drive)
    summaries = [s for s in (_summary(out, drive, c, gt) for c in configs) if s is not None]
    _report(out, summaries, results, args)
    return 0 if all(r["exit"] == 0 for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
