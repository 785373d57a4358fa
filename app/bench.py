"""``tsmap bench``: where the time goes on this machine.

0. The machine: the CPU's model and its vector extensions (from /proc/cpuinfo's flags) and
   the kernels torch dispatches to (torch.backends.cpu.get_cpu_capability()), which decide
   whether bf16 is native or emulated.
1. The machine's ceiling: float32 matmul GFLOP/s (torch, 2048^3, best of a few runs), and
   that of the network's precision when it is not fp32.
2. The pipeline's per-stage timings (load, pose, depth, fusion, viewer, write) over a short
   synthetic street run at the requested size, with the viewer in save mode: median ms a
   frame and the frames/s a stage alone would run at; the depth method's backend and
   precision.
3. TemporalStereo (the chosen config, random weights with BatchNorm statistics calibrated on
   the benchmark pair, in its inference form at
   ``--precision``, and fp32 beside a bf16 network): parameters and MACs per part, CPU time
   of single-pair and temporal forwards measured side by side, achieved GFLOP/s against the
   matmul ceiling of the same dtype.
4. The ratio of everything but the network to the network, per frame.

All timings come from one process, measured back to back, so ratios are meaningful even on
a shared, noisy machine; absolute numbers are this machine's.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from .synth import parse_size

# The flags that decide which kernels run: x86 SIMD widths, the bf16 and int8 dot products,
# and AMX's tile units (the kernel's names in /proc/cpuinfo).
VECTOR_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl",
                "avx512_vnni", "avx512_bf16", "avx_vnni", "amx_tile", "amx_bf16", "amx_int8")


def cpu_description(cpuinfo: str = "/proc/cpuinfo") -> tuple[str, tuple[str, ...]]:
    """(the CPU's model name, the VECTOR_FLAGS it has) as the kernel reports them; ("", ())
    where there is no cpuinfo (not Linux)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return "", ()
    model, flags = "", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and not model:
            model = value.strip()
        elif key == "flags" and not flags:
            flags = set(value.split())
    return model, tuple(f for f in VECTOR_FLAGS if f in flags)


def _cpu_line() -> str:
    import os

    import torch

    model, flags = cpu_description()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    capability = torch.backends.cpu.get_cpu_capability()
    bf16 = "native" if {"avx512_bf16", "amx_bf16"} & set(flags) else "emulated"
    return (f"CPU: {model or 'unknown model'}, {cores} cores; vector extensions: "
            f"{' '.join(flags) or 'none listed'}; torch kernels: {capability}; bf16 {bf16}")


def depth_backend(estimator) -> str:
    """What computes the depth stage: the library (and its threads) or the network's
    inference runtime."""
    if estimator.backend:
        return estimator.backend
    if estimator.name == "sgbm":
        import cv2

        return f"OpenCV {cv2.__version__} StereoSGBM, {cv2.getNumThreads()} threads"
    if estimator.name == "temporalstereo":
        import torch

        return f"torch {torch.__version__}, {torch.get_num_threads()} threads"
    return estimator.name


def _pipeline_timings(size: tuple[int, int], frames: int, depth: str, pose: str,
                      source: str, precision: str = "fp32") -> tuple[dict, str, str]:
    import dataclasses
    import io

    from rich.console import Console

    from .config import AppConfig
    from .pipeline import MappingRun, make_viewer
    from .pipeline.depth_ahead import DepthAhead
    from .runfolder import RunManifest

    cfg = AppConfig()
    h, w = size
    cfg.source.path = source
    cfg.source.synthetic = dataclasses.replace(cfg.source.synthetic, frames=frames + 1,
                                               height=h, width=w)
    cfg.depth.method = depth
    cfg.depth.network = dataclasses.replace(cfg.depth.network, precision=precision)
    cfg.pose.source = pose
    cfg.viewer.kind = "save"
    # Every frame fused in its own step: with the depth waiting for the offset estimate, the
    # bench's last frames would never be fused (it saves nothing that would fuse them), so
    # their fusion stage would read empty; the cost per frame is the same one integration.
    cfg.pipeline.fuse_delay_frames = 0
    with tempfile.TemporaryDirectory(prefix="tsmap-bench-") as tmp:
        console = Console(file=io.StringIO())
        manifest = RunManifest(version="bench", source="synthetic",
                               frames_planned=list(range(frames + 1)))
        run = MappingRun(cfg, Path(tmp), manifest, console)
        if len(run.sequence) < frames + 1:
            from tsmap.core import RangeError

            raise RangeError(f"{source}: has {len(run.sequence)} frames, the bench needs "
                             f"--frames + 1 = {frames + 1}")
        run.viewer = make_viewer(cfg, Path(tmp), run.sequence.calib, console)
        records = []
        try:
            for k in range(frames + 1):
                upcoming = tuple(range(k + 1, frames + 1))[:DepthAhead.frames_ahead]
                rec = run.step(k, ahead=upcoming)
                if k > 0:  # frame 0 initialises every stage (no motion, cold caches)
                    records.append(rec)
        finally:
            run.close_workers()
        run.viewer.close()
        backend = depth_backend(run.estimator)
        # A network's precision; OpenCV's SGBM sums its matching costs in 16-bit integers.
        depth_precision = run.estimator.precision or (
            "16-bit integer costs" if run.estimator.name == "sgbm" else "-")
    stages = ("load", "pose", "depth", "loop", "fusion", "viewer", "write", "total")
    return ({s: statistics.median(r.timings_ms[s] for r in records) for s in stages}, backend,
            depth_precision)


def _network_report(name: str, size: tuple[int, int], precisions: list[str],
                    repeats: int = 3) -> dict:
    import copy

    import torch
    from tsmap.depth.model import TemporalStereo
    from tsmap.depth.precision import autocast, prepare_for_inference
    from tsmap.depth.profile import calibrate_batchnorm, count_macs, matmul_gflops
    from tsmap.depth.types import TemporalStereoConfig

    h = int(np.ceil(size[0] / 32) * 32)
    w = int(np.ceil(size[1] / 32) * 32)
    model = TemporalStereo(TemporalStereoConfig.named(name)).eval()
    left = torch.rand(1, 3, h, w)
    right = torch.rand(1, 3, h, w)
    calibrate_batchnorm(model, left, right)  # a trained network's activation scale
    K = torch.tensor([[[0.58 * w, 0, w / 2], [0, 0.58 * w, h / 2], [0, 0, 1]]],
                     dtype=torch.float64)
    base = torch.tensor([0.54], dtype=torch.float64)
    step = torch.eye(4, dtype=torch.float64)[None].clone()
    step[0, 2, 3] = -1.0  # one metre forward per frame
    params = model.parameter_counts()
    macs = count_macs(model, left, right)
    nets = {p: prepare_for_inference(copy.deepcopy(model), p) for p in precisions}
    dtypes = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
    ceilings = {p: matmul_gflops(dtype=dtypes[p]) for p in precisions}
    single = {p: [] for p in precisions}
    temporal = {p: [] for p in precisions}
    with torch.inference_mode():
        states = {}
        for p, net in nets.items():
            with autocast("cpu", p):
                st = net(left, right).state
                states[p] = net(left, right, state=st, cur_from_prev=step, K=K,
                                baseline=base).state
        for _ in range(repeats):  # interleaved, so drift in machine load hits all alike
            for p, net in nets.items():
                with autocast("cpu", p):
                    t0 = time.perf_counter()
                    net(left, right)
                    single[p].append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    net(left, right, state=states[p], cur_from_prev=step, K=K, baseline=base)
                    temporal[p].append(time.perf_counter() - t0)
    rows = {}
    for p in precisions:
        s, t = statistics.median(single[p]), statistics.median(temporal[p])
        rows[p] = {"single_ms": s * 1e3, "temporal_ms": t * 1e3,
                   "temporal_overhead_pct": 100.0 * (t - s) / s,
                   "gflops_single": 2.0 * macs["total"] / s / 1e9, "ceiling": ceilings[p]}
    return {"config": name, "input": f"{h}x{w}", "params": params, "macs": macs, "rows": rows}


def stage_table(stages: dict[str, float]) -> list[str]:
    """Lines of median ms a frame and frames/s per stage (a stage alone at that rate; the
    total is the pipeline's)."""
    lines = ["  stage   ms/frame  frames/s"]
    for name, ms in stages.items():
        # A stage that takes no measurable time (a viewer that logs nothing) has no rate.
        fps = f"{1000.0 / ms:9.2f}" if ms >= 0.05 else f"{'-':>9s}"
        lines.append(f"  {name:7s} {ms:8.1f} {fps}")
    return lines


def run_bench(size: str = "375x1242", frames: int = 10, depth: str = "sgbm",
              network: str = "full", pose: str = "vo", source: str = "synthetic",
              precision: str = "auto") -> str:
    """Run the benchmark and return its report as text.

    ``source`` other than 'synthetic' times the pipeline on that sequence's own frames (its
    size then replaces ``size`` for the pipeline; the network is timed at ``size``).
    ``precision`` is the network's (auto | fp32 | bf16); a bf16 network is timed beside fp32.
    """
    import os

    from tsmap.core import ConfigError
    from tsmap.depth.precision import PRECISIONS, resolve_precision

    if precision not in PRECISIONS:
        raise ConfigError(f"--precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    resolved = resolve_precision(precision, "cpu")
    hw = parse_size(size)
    load = os.getloadavg()[0]
    lines = [f"tsmap bench: {source}, {frames} frames, pose {pose}, depth {depth}; network "
             f"at {hw[0]}x{hw[1]}, {resolved} (--precision {precision}); load average "
             f"{load:.2f}", ""]
    from tsmap.depth.profile import matmul_gflops

    lines.append(_cpu_line())
    ceiling = matmul_gflops()
    lines.append(f"float32 matmul ceiling: {ceiling:.1f} GFLOP/s (torch, 2048^3)")
    stages, backend, depth_precision = _pipeline_timings(hw, frames, depth, pose, source,
                                                         resolved)
    lines.append("")
    lines.append(f"pipeline: depth {depth} on {backend}, {depth_precision}")
    lines += stage_table(stages)
    # The stages' sum, not the total less depth: with the depth made ahead, in its own thread,
    # the total is less than the sum.
    non_net_pipeline = sum(ms for name, ms in stages.items() if name not in ("depth", "total"))
    if network != "none":
        precisions = [resolved] + (["fp32"] if resolved != "fp32" else [])
        net = _network_report(network, hw, precisions)
        import torch

        lines += ["", f"TemporalStereo '{net['config']}' at {net['input']} on torch "
                      f"{torch.__version__}, {torch.get_num_threads()} threads "
                      "(random weights, BatchNorm calibrated):"]
        p = net["params"]
        lines.append("  parameters: " + ", ".join(f"{k} {v / 1e6:.2f} M" for k, v in p.items()))
        m = net["macs"]
        lines.append("  MACs: " + ", ".join(f"{k} {v / 1e9:.1f} G" for k, v in m.items()))
        for prec, row in net["rows"].items():
            lines.append(f"  CPU forward {prec}: single-pair {row['single_ms']:.0f} ms, temporal "
                         f"{row['temporal_ms']:.0f} ms (temporal adds "
                         f"{row['temporal_overhead_pct']:+.1f} %); achieved "
                         f"{row['gflops_single']:.1f} GFLOP/s = "
                         f"{100 * row['gflops_single'] / row['ceiling']:.0f} % of the {prec} "
                         f"matmul ceiling ({row['ceiling']:.0f} GFLOP/s)")
        rows = net["rows"]
        if len(rows) > 1:
            lines.append(f"  {resolved} against fp32: x"
                         f"{rows['fp32']['single_ms'] / rows[resolved]['single_ms']:.2f} "
                         "single-pair")
        ratio = non_net_pipeline / rows[resolved]["temporal_ms"]
        lines.append("")
        lines.append(f"everything but the depth stage: {non_net_pipeline:.0f} ms/frame = "
                     f"{100 * ratio:.1f} % of the network's {resolved} temporal forward")
    else:
        lines.append(f"everything but depth: {non_net_pipeline:.0f} ms/frame")
    return "\n".join(lines)
