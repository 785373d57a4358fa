"""The backbone (trunk + FPN) of a pair at 384x1248 on torch and on two inference runtimes.

Usage: python bench/backbone_runtimes.py bundled|full|small [ROUNDS]

Needs `pip install openvino onnxruntime onnx` (not tsmap's dependencies). Times one forward
of the two images in torch fp32 and bf16 (prepared for inference: BatchNorm folded,
channels-last), OpenVINO f32 and bf16 (converted from the fp32 module) and ONNX Runtime fp32
(exported to ONNX), 2 threads each, the five interleaved round by round; prints each one's
median and the median of its per-round ratios to torch fp32. `bundled` is the shipped
weights (the small config); `full` and `small` random weights.
"""

from __future__ import annotations

import copy
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch


class _Single(torch.nn.Module):
    """The backbone of a single pair, its outputs as one flat tuple."""

    def __init__(self, backbone):
        super().__init__()
        self.bb = backbone

    def forward(self, x):
        feats, caches = self.bb(x, None)
        return (*feats, *caches)


def main() -> None:
    import onnxruntime as ort
    import openvino as ov
    from tsmap.app.estimators import BUNDLED_WEIGHTS
    from tsmap.depth.checkpoint import load_checkpoint
    from tsmap.depth.model import TemporalStereo
    from tsmap.depth.precision import autocast, prepare_for_inference
    from tsmap.depth.types import TemporalStereoConfig

    name = sys.argv[1]
    rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 5
    torch.set_num_threads(2)
    model = (load_checkpoint(BUNDLED_WEIGHTS) if name == "bundled"
             else TemporalStereo(TemporalStereoConfig.named(name))).eval()
    x = torch.rand(2, 3, 384, 1248)
    xn = x.numpy()
    fp32 = _Single(prepare_for_inference(copy.deepcopy(model), "fp32").backbone).eval()
    bf16 = _Single(prepare_for_inference(copy.deepcopy(model), "bf16").backbone).eval()
    converted = ov.convert_model(fp32, example_input=(x,))
    core = ov.Core()
    requests = {p: core.compile_model(converted, "CPU", {
        "INFERENCE_PRECISION_HINT": p, "INFERENCE_NUM_THREADS": 2,
        "PERFORMANCE_HINT": "LATENCY"}).create_infer_request() for p in ("f32", "bf16")}
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "backbone.onnx")
        torch.onnx.export(fp32, (x,), path, dynamo=False, opset_version=17)
        options = ort.SessionOptions()
        options.intra_op_num_threads = 2
        session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
    feed = {session.get_inputs()[0].name: xn}

    def torch_bf16():
        with autocast(torch.device("cpu"), "bf16"):
            return bf16(x)

    runs = {"torch fp32": lambda: fp32(x), "torch bf16": torch_bf16,
            "openvino f32": lambda: requests["f32"].infer([xn]),
            "openvino bf16": lambda: requests["bf16"].infer([xn]),
            "onnxruntime fp32": lambda: session.run(None, feed)}
    times: dict[str, list[float]] = {k: [] for k in runs}
    with torch.inference_mode():
        for run in runs.values():
            run()  # warm-up
        for _ in range(rounds):
            for key, run in runs.items():
                t0 = time.perf_counter()
                run()
                times[key].append((time.perf_counter() - t0) * 1e3)
    ref = times["torch fp32"]
    for key, ms in times.items():
        ratio = statistics.median(a / b for a, b in zip(ref, ms, strict=True))
        print(f"{name} {key}: median {statistics.median(ms):.0f} ms, x{ratio:.2f} against "
              "torch fp32")


if __name__ == "__main__":
    main()
