"""Serve a small synthetic run with RerunViewer in serve mode, for the serve/browser tests.

    python tests/viewers/serve_demo.py --grpc-port P --web-port Q [--frames N]

Prints one JSON line {"web_url": ..., "grpc_url": ...} once serving, then keeps serving until
stdin closes or the process is terminated (the web viewer's HTTP server lives as long as the
process, so tests run it in a process of its own and kill it). The left image is pure magenta
so a test can find it on screen. Not collected by pytest.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys

import numpy as np
from tsmap.viewers.rerun_viewer import RerunConfig, RerunViewer
from viewer_testlib import make_calib, make_frame


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--grpc-port", type=int, required=True)
    ap.add_argument("--web-port", type=int, required=True)
    ap.add_argument("--frames", type=int, default=5)
    args = ap.parse_args()

    calib = make_calib(192, 64)
    cfg = RerunConfig(mode="serve", grpc_port=args.grpc_port, web_port=args.web_port,
                      image_scale=1.0, depth_scale=1.0)
    viewer = RerunViewer(cfg, calib, recording_name="browser test")
    signal.signal(signal.SIGTERM, lambda *_: (viewer.close(), sys.exit(0)))
    for i in range(args.frames):
        frame, depth, pose = make_frame(i, calib, color=(255, 0, 255), with_gt=True)
        viewer.log_frame(frame, depth, pose, {"depth": 10.0 + i, "fusion": 3.0},
                         {"translation_m": 0.01 * i})
    rng = np.random.default_rng(0)
    cloud = rng.uniform([-5, -2, 2], [5, 2, 20], (2000, 3)).astype(np.float32)
    viewer.log_map(cloud, np.full((2000, 3), (0, 200, 255), np.uint8), args.frames - 1)
    viewer.rec.flush(timeout_sec=5.0)
    print(json.dumps({"web_url": viewer.web_url, "grpc_url": viewer.grpc_url}), flush=True)
    sys.stdin.read()  # until the parent closes our stdin
    viewer.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
