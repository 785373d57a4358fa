"""tsmap bench: what it says of the machine and of each stage."""

from __future__ import annotations

import re

import pytest
from tsmap.app.bench import VECTOR_FLAGS, cpu_description, depth_backend, run_bench, stage_table

EPYC = """processor\t: 0
model name\t: AMD EPYC 9B14
flags\t\t: fpu sse4_2 avx avx2 fma avx512f avx512bw avx512vl avx512_bf16 avx512_vnni sha_ni
processor\t: 1
model name\t: AMD EPYC 9B14
flags\t\t: fpu sse4_2 avx avx2 fma avx512f avx512bw avx512vl avx512_bf16 avx512_vnni sha_ni
"""


def test_cpu_description_reads_the_model_and_the_vector_flags(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(EPYC)
    model, flags = cpu_description(str(info))
    assert model == "AMD EPYC 9B14"
    assert flags == ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl",
                     "avx512_vnni", "avx512_bf16")  # in VECTOR_FLAGS' order, sha_ni left out
    info.write_text(EPYC.replace(" avx512f avx512bw avx512vl avx512_bf16 avx512_vnni", "")
                    + "flags\t\t: amx_tile amx_bf16\n")
    assert cpu_description(str(info))[1] == ("sse4_2", "avx", "avx2", "fma")  # first flags line
    assert cpu_description(str(tmp_path / "absent")) == ("", ())
    assert {"avx2", "avx512f", "avx512_bf16", "amx_bf16"} <= set(VECTOR_FLAGS)


def test_stage_table_gives_frames_per_second():
    lines = stage_table({"depth": 250.0, "viewer": 0.0, "total": 400.0})
    assert re.fullmatch(r"\s+depth\s+250\.0\s+4\.00", lines[1])
    assert re.fullmatch(r"\s+viewer\s+0\.0\s+-", lines[2])
    assert re.fullmatch(r"\s+total\s+400\.0\s+2\.50", lines[3])


def test_depth_backend_names_the_library_or_the_runtime():
    import cv2
    from tsmap.depth.sgbm import SgbmConfig, SgbmEstimator

    est = SgbmEstimator(SgbmConfig())
    assert depth_backend(est) == (f"OpenCV {cv2.__version__} StereoSGBM, "
                                  f"{cv2.getNumThreads()} threads")
    est.backend = "openvino 2025.1"
    assert depth_backend(est) == "openvino 2025.1"


@pytest.mark.slow
def test_bench_reports_the_cpu_the_backend_and_frames_per_second():
    import torch

    report = run_bench(size="96x320", frames=2, depth="sgbm", network="none", precision="fp32")
    model, flags = cpu_description()
    cpu = next(line for line in report.splitlines() if line.startswith("CPU: "))
    assert f"torch kernels: {torch.backends.cpu.get_cpu_capability()}" in cpu
    assert cpu.endswith("bf16 native" if {"avx512_bf16", "amx_bf16"} & set(flags)
                        else "bf16 emulated")
    assert all(f in cpu for f in flags)
    assert "pipeline: depth sgbm on OpenCV " in report
    assert "StereoSGBM" in report and "16-bit integer costs" in report
    total = next(line for line in report.splitlines() if line.split()[:1] == ["total"])
    ms, fps = (float(v) for v in total.split()[1:3])
    # Both are printed rounded (ms to 0.1, frames/s to 0.01), so the frames/s lies within the
    # range the unrounded time allows, widened by its own rounding.
    assert 1000.0 / (ms + 0.05) - 0.005 <= fps <= 1000.0 / (ms - 0.05) + 0.005
