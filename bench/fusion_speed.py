"""TSDF fusion speed and map accuracy on a KITTI-sized synthetic drive.

Usage: python bench/fusion_speed.py [--frames 51] [--height 375 --width 1242] [--voxel 0.1]
       [--noise 0.5] [--modes uniform,stereo] [--cache FILE.npz] [--png FILE.png]

Renders a synthetic street drive (ground-truth depth and poses; moving cars masked out), then
for each weighting mode fuses it twice -- exact depth, and depth from disparity with Gaussian
noise of --noise px -- and prints: integration time per frame (median / p90, wall and
process-CPU; the first frame, which allocates, is excluded from the median), mesh and cloud
extraction time of the whole map, blocks and memory, tsdf.npz save/load and PLY write times,
and map accuracy/completeness against the world's exact surfaces (fusion.evaluate).
On a shared machine the wall time includes time other processes took; `os.getloadavg()` is
printed for context. --png writes top-view and perspective screenshots of the exact-depth
uniform mesh (FILE.png and FILE_perspective.png).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from tsmap.app.datasets.synthetic import SyntheticConfig, make_synthetic
from tsmap.fusion import TsdfConfig, TsdfMap, map_accuracy, render_mesh_png, write_ply


def _frames(args):
    seq = make_synthetic(SyntheticConfig(scene="street", frames=args.frames, height=args.height,
                                         width=args.width, seed=args.seed))
    c = seq.calib
    if args.cache and Path(args.cache).is_file():
        z = np.load(args.cache)
        if z["disp"].shape[0] >= args.frames and z["disp"].shape[1:] == (args.height,
                                                                        args.width):
            # The cache is only valid for the world as the current code builds it.
            depth0 = np.where(z["disp"][0] > 0, c.fx_baseline / np.maximum(z["disp"][0], 1e-9),
                              0.0)
            if np.allclose(depth0, seq.depth(0), rtol=1e-4, atol=1e-4):
                n = args.frames
                return c, z["disp"][:n], z["left"][:n], z["dyn"][:n], z["poses"][:n], seq
            print(f"{args.cache}: stale (the synthetic world changed), rendering again")
    t = time.perf_counter()
    fr = [seq[i] for i in range(len(seq))]
    print(f"rendered {len(fr)} frames in {time.perf_counter() - t:.1f} s")
    disp = np.stack([f.gt_disparity for f in fr])
    left = np.stack([f.left for f in fr])
    dyn = np.stack([f.gt_dynamic for f in fr])
    poses = np.stack([f.gt_world_from_cam for f in fr])
    if args.cache:
        np.savez(args.cache, disp=disp, left=left, dyn=dyn, poses=poses)
    return c, disp, left, dyn, poses, seq


def _depths(calib, disp, dyn, noise: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = disp.astype(np.float64)
    if noise > 0:
        d = d + rng.normal(0.0, noise, d.shape)
    depth = np.where(d > 0.1, calib.fx_baseline / np.maximum(d, 1e-9), 0.0)
    depth[dyn] = 0.0
    return depth.astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=51)
    ap.add_argument("--height", type=int, default=375)
    ap.add_argument("--width", type=int, default=1242)
    ap.add_argument("--voxel", type=float, default=0.1)
    ap.add_argument("--noise", type=float, default=0.5, help="disparity noise sigma (px)")
    ap.add_argument("--modes", default="uniform,stereo")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", default=None, help="npz to keep the rendered frames in")
    ap.add_argument("--png", default=None, help="top-view screenshot of the exact-depth mesh")
    ap.add_argument("--no-accuracy", action="store_true")
    args = ap.parse_args()

    calib, disp, left, dyn, poses, seq = _frames(args)
    print(f"street {calib.width}x{calib.height}, {len(disp)} frames, voxel {args.voxel} m, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    samples = None
    if not args.no_accuracy:
        samples = seq.visible_surface_samples(stride=4, max_depth=TsdfConfig().depth_max)
    for noise in (0.0, args.noise):
        depths = _depths(calib, disp, dyn, noise, args.seed + 1)
        for mode in args.modes.split(","):
            cfg = TsdfConfig(voxel_size=args.voxel, weighting=mode,
                             sigma_disparity_px=max(noise, 0.5))
            tsdf = TsdfMap(cfg)
            wall, cpu = [], []
            for i in range(len(depths)):
                w0, c0 = time.perf_counter(), time.process_time()
                tsdf.integrate(depths[i], left[i], calib, poses[i])
                wall.append(time.perf_counter() - w0)
                cpu.append(time.process_time() - c0)
            w, c = np.array(wall[1:]) * 1e3, np.array(cpu[1:]) * 1e3
            t = time.perf_counter()
            mesh = tsdf.extract_mesh()
            t_mesh = time.perf_counter() - t
            t = time.perf_counter()
            cloud = tsdf.extract_point_cloud()
            t_cloud = time.perf_counter() - t
            print(f"\n[{mode}, disparity noise {noise} px] integrate per frame: median "
                  f"{np.median(w):.1f} ms wall / {np.median(c):.1f} ms cpu, p90 "
                  f"{np.percentile(w, 90):.1f} ms wall (first frame {wall[0] * 1e3:.0f} ms)")
            print(f"  map: {tsdf.num_blocks} blocks, {tsdf.memory_bytes / 2**20:.0f} MiB; mesh "
                  f"{mesh.num_vertices} vertices / {mesh.num_triangles} triangles extracted in "
                  f"{t_mesh:.2f} s; cloud {len(cloud)} points in {t_cloud:.2f} s")
            if noise == 0.0 and mode == args.modes.split(",")[0]:
                with tempfile.TemporaryDirectory() as tmp:
                    t = time.perf_counter()
                    tsdf.save(Path(tmp) / "tsdf.npz")
                    t_save = time.perf_counter() - t
                    size = (Path(tmp) / "tsdf.npz").stat().st_size
                    t = time.perf_counter()
                    TsdfMap.load(Path(tmp) / "tsdf.npz")
                    t_load = time.perf_counter() - t
                    t = time.perf_counter()
                    write_ply(Path(tmp) / "mesh.ply", mesh)
                    write_ply(Path(tmp) / "cloud.ply", cloud)
                    t_ply = time.perf_counter() - t
                print(f"  tsdf.npz {size / 2**20:.0f} MiB: save {t_save:.2f} s, load "
                      f"{t_load:.2f} s; mesh.ply + cloud.ply written in {t_ply:.2f} s")
                if args.png:
                    t = time.perf_counter()
                    render_mesh_png(mesh, args.png, view="top")
                    persp = Path(args.png).with_name(Path(args.png).stem + "_perspective.png")
                    render_mesh_png(mesh, persp, view="perspective")
                    print(f"  screenshots {args.png}, {persp} in {time.perf_counter() - t:.1f} s")
            if samples is not None:
                _accuracy(mesh, seq, samples, args.voxel, "")
                if noise > 0:
                    # The same map at stricter extraction thresholds: accuracy vs completeness.
                    field = "min_weight" if mode == "uniform" else "stereo_min_weight"
                    default = getattr(cfg, field)
                    for thr in ((2.0, 3.0) if mode == "uniform" else (0.003, 0.03)):
                        setattr(tsdf.config, field, thr)
                        _accuracy(tsdf.extract_mesh(), seq, samples, args.voxel,
                                  f" [{field}={thr}]")
                    setattr(tsdf.config, field, default)


def _accuracy(mesh, seq, samples, voxel: float, label: str) -> None:
    r = map_accuracy(mesh.vertices, seq.scene.surface_distance, samples, voxel,
                     mesh_triangles=mesh.triangles)
    print(f"  accuracy{label} mean {r['accuracy_mean_vox']:.3f} voxel "
          f"(median {r['accuracy_median_m'] * 100:.1f} cm, p90 "
          f"{r['accuracy_p90_m'] * 100:.1f} cm, within 2 voxels "
          f"{r['accuracy_within_2vox'] * 100:.1f} %), completeness "
          f"{r['completeness'] * 100:.1f} % of {r['num_samples']} samples")

if __name__ == "__main__":
    main()
