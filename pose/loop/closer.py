"""Loop closure over a pose source's odometry: keyframes, place recognition, the pose graph,
and the corrected pose of every frame.

The closer never feeds back into the odometry: the pose source and the network keep their
own (drifting) world, and the closer holds the correction that maps it onto the graph's.
A frame's corrected pose is its odometry pose moved with the keyframe it follows
(``map_from_odom`` of that keyframe), so frames between keyframes keep their odometry's
relative motion exactly.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from tsmap.core import ConfigError
from tsmap.core.config import check_literals
from tsmap.core.geometry import invert, relative_pose, rotation_angle

from ..keyframes import KeyframeSelector
from .graph import GraphConfig, PoseGraph, odometry_information
from .places import PlaceConfig, PlaceRecognizer

LOOP_MODES = ("auto", "on", "off")


@dataclass
class LoopConfig:
    """Loop closure: place recognition on keyframes, a pose graph, a map that follows it."""

    # --- user settings
    mode: Literal["auto", "on", "off"] = "auto"
    """auto (on where the pose source is odometry: vo, kiss, vo+kiss) | on | off."""
    keyframe_translation_m: float = 1.5
    """A loop keyframe after this much travel since the last one (m)."""
    keyframe_rotation_deg: float = 10.0
    """... or after this much rotation (degrees)."""

    # --- advanced
    rebuild_shift_m: float = 0.5
    """At a correction the map is rebuilt at once when a fused frame moved more than this
    (m) from the pose it was fused at: a wall that far off shows twice in the live map. The
    small corrections of every later loop wait for the end of the run."""
    export_shift_m: float = 0.02
    """At the end of the run the map is rebuilt once more when a fused frame still stands
    more than this (m) off its corrected pose, so the exported map is that of the corrected
    trajectory."""
    places: PlaceConfig = field(default_factory=PlaceConfig)
    """Place recognition and geometric verification."""
    graph: GraphConfig = field(default_factory=GraphConfig)
    """The pose graph."""

    def __post_init__(self) -> None:
        check_literals(self)
        for name, unit in (("keyframe_translation_m", "a number"),
                           ("keyframe_rotation_deg", "a number"),
                           ("rebuild_shift_m", "metres"), ("export_shift_m", "metres")):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and value >= 0):
                raise ConfigError.field(name, value, f"{unit} >= 0")


@dataclass
class Correction:
    """What one accepted loop changed."""

    frame_index: int
    loop: dict
    """The accepted match: frames, keyframes, inliers, where (the query's corrected position)."""
    graph_ms: float
    max_shift_m: float
    """How far the correction moved the farthest keyframe (m)."""


class LoopCloser:
    """Keyframes of the odometry, loops found among them, and the corrected trajectory."""

    def __init__(self, config: LoopConfig, K: np.ndarray, baseline_m: float) -> None:
        self.config = config
        self._K, self._baseline_m = np.asarray(K, np.float64), float(baseline_m)
        self.places = PlaceRecognizer(config.places, np.asarray(K, np.float64),
                                      float(baseline_m))
        self.graph = PoseGraph(config.graph)
        self._selector = KeyframeSelector(config.keyframe_translation_m,
                                          config.keyframe_rotation_deg)
        self.kf_frames: list[int] = []
        """Frame index of each keyframe (keyframe id = position in this list)."""
        self.kf_odom: list[np.ndarray] = []
        """Each keyframe's odometry pose."""
        self.kf_map: list[np.ndarray] = []
        """Each keyframe's corrected pose (the graph's last answer; odometry before a loop)."""
        self._kf_fix: list[np.ndarray] = []
        """Each keyframe's map_from_odom, kept as such (not formed as kf_map @ inv(kf_odom),
        whose rounding would move every pose by 1e-16 m with no loop closed)."""
        self.loops: list[dict] = []
        """Every accepted loop, in order."""
        self.graph_rejected = 0
        """Accepted loops the graph then found at odds with the odometry (place recognition
        counts the candidates its own tests rejected)."""
        self.corrections: list[dict] = []
        """Each optimisation after an accepted loop: frame, ms, how far poses moved."""
        self.ms: dict[str, float] = {"recognition": 0.0, "graph": 0.0}
        self._thread = None
        self.final_rebuild: dict | None = None
        """The map's rebuild before the export (frames, ms), once the run has ended."""
        self._base = np.eye(4)
        """The correction before the first keyframe (a resume that starts the closer anew
        continues the saved run's)."""

    # ---------------------------------------------------------------- per frame

    def map_from_odom(self, frame_index: int | None = None) -> np.ndarray:
        """The correction of the frames after keyframe ``frame_index``'s (default: the last
        keyframe's): identity until a loop is closed."""
        if not self.kf_frames:
            return self._base.copy()
        k = len(self.kf_frames) - 1 if frame_index is None else self._anchor(frame_index)
        return self._kf_fix[k].copy()

    def corrected(self, frame_index: int, odom_world_from_cam: np.ndarray) -> np.ndarray:
        """A frame's corrected pose from its odometry pose (the odometry pose itself, to the
        bit, while no loop was closed)."""
        return self.map_from_odom(frame_index) @ np.asarray(odom_world_from_cam, np.float64)

    def _anchor(self, frame_index: int) -> int:
        """The keyframe a frame follows: the last one at or before it (the first before it)."""
        k = int(np.searchsorted(np.asarray(self.kf_frames), frame_index, side="right")) - 1
        return max(k, 0)

    def observe(self, frame_index: int, odom_world_from_cam: np.ndarray, gray: np.ndarray,
                depth_m: np.ndarray) -> Correction | None:
        """Take one frame with its odometry pose and depth; a keyframe is described,
        searched for a loop and added to the graph. Returns the correction when a loop was
        accepted."""
        T = np.asarray(odom_world_from_cam, np.float64)
        if not self._selector.is_keyframe(T):
            return None
        t0 = time.perf_counter()
        kf_id = len(self.kf_frames)
        decision = self._worker().submit(self._recognise, kf_id, int(frame_index), gray,
                                         depth_m, T).result()
        self.ms["recognition"] += (time.perf_counter() - t0) * 1e3
        # The new keyframe's corrected pose follows the previous one's correction.
        prev_corr = self.map_from_odom()
        self.kf_frames.append(int(frame_index))
        self.kf_odom.append(T.copy())
        self.kf_map.append(prev_corr @ T)
        self._kf_fix.append(prev_corr)
        self.graph.add_node(kf_id, T)
        if kf_id > 0:
            rel = relative_pose(self.kf_odom[kf_id - 1], T)
            self.graph.add_odometry(kf_id - 1, kf_id, rel,
                                    odometry_information(rel, self.config.graph))
        match = decision.accepted
        if match is None:
            return None
        return self._close(frame_index, match)

    def _worker(self):
        """The thread recognition runs in: OpenCV's random generator is per thread, so the
        verification's RANSAC draws leave the odometry's (the VO's PnP-RANSAC) untouched and
        a run's poses are the same with loop closure on or off."""
        if self._thread is None:
            from concurrent.futures import ThreadPoolExecutor

            self._thread = ThreadPoolExecutor(1, thread_name_prefix="tsmap-loop")
        return self._thread

    def _recognise(self, kf_id: int, frame_index: int, gray, depth_m, T):
        import cv2

        # Each keyframe's draws from its own seed: the same after a resume.
        cv2.setRNGSeed(kf_id)
        kf = self.places.describe(kf_id, frame_index, gray, depth_m, T)
        return self.places.detect(kf)

    def _close(self, frame_index: int, match) -> Correction | None:
        """Add the loop edge, optimise, and take the graph's poses."""
        self.graph.add_loop(match.match_id, match.query_id, match.match_from_query,
                            match.information)
        t0 = time.perf_counter()
        result = self.graph.optimize()
        graph_ms = (time.perf_counter() - t0) * 1e3
        self.ms["graph"] += graph_ms
        edge = (int(match.match_id), int(match.query_id))
        if edge not in {(int(i), int(j)) for i, j in result.loops_kept}:
            # The graph found the loop at odds with the odometry and the loops it keeps.
            self.graph_rejected += 1
            return None
        before = [p.copy() for p in self.kf_map]
        for k, pose in result.poses.items():
            self.kf_map[int(k)] = np.asarray(pose, np.float64).copy()
            self._kf_fix[int(k)] = self.kf_map[int(k)] @ invert(self.kf_odom[int(k)])
        shift = max((float(np.linalg.norm(a[:3, 3] - b[:3, 3]))
                     for a, b in zip(before, self.kf_map, strict=True)), default=0.0)
        turn = max((float(np.degrees(rotation_angle(relative_pose(a, b))))
                    for a, b in zip(before, self.kf_map, strict=True)), default=0.0)
        q = self.kf_map[match.query_id][:3, 3]
        loop = {"frame": int(match.query_frame), "match_frame": int(match.match_frame),
                "keyframe": int(match.query_id), "match_keyframe": int(match.match_id),
                "inliers": int(match.inliers),
                "position_m": [round(float(v), 3) for v in q]}
        self.loops.append(loop)
        self.corrections.append({"frame": int(frame_index), "graph_ms": round(graph_ms, 2),
                                 "max_shift_m": round(shift, 4),
                                 "max_turn_deg": round(turn, 4),
                                 "nodes": len(self.kf_frames), "loops": len(self.loops)})
        return Correction(int(frame_index), loop, graph_ms, shift)

    def start_from(self, map_from_odom: np.ndarray) -> None:
        """Start with no keyframes, continuing a correction found before (a resume)."""
        self.__init__(self.config, self._K, self._baseline_m)
        self._base = np.asarray(map_from_odom, np.float64).copy()

    # ---------------------------------------------------------------- reporting

    def candidates_rejected(self) -> dict[str, int]:
        """Candidates rejected so far, by the test that rejected them (those that did)."""
        counts = {k: int(v) for k, v in self.places.stats["rejected"].items() if v}
        if self.graph_rejected:
            counts["graph"] = self.graph_rejected
        return dict(sorted(counts.items()))

    def summary(self) -> dict:
        """What metrics.json reports of the loop closure."""
        n = max(self.places.stats["queries"], 1)
        return {
            "keyframes": len(self.kf_frames),
            "loops_accepted": len(self.loops),
            "candidates_rejected": self.candidates_rejected(),
            "loops": self.loops,
            "corrections": self.corrections,
            "ms_per_keyframe": {"recognition": round(self.ms["recognition"] / n, 2)},
            "ms_per_correction": {"graph": round(self.ms["graph"] / max(len(self.corrections),
                                                                        1), 2)},
            "final_rebuild": self.final_rebuild,
            "places": self.places.stats,
        }

    # ---------------------------------------------------------------- resume

    def snapshot(self) -> dict[str, np.ndarray]:
        arrays = {
            "kf_frames": np.asarray(self.kf_frames, np.int64),
            "kf_odom": np.asarray(self.kf_odom, np.float64).reshape(-1, 4, 4),
            "kf_map": np.asarray(self.kf_map, np.float64).reshape(-1, 4, 4),
            "kf_fix": np.asarray(self._kf_fix, np.float64).reshape(-1, 4, 4),
            "selector": self._selector.snapshot(),
            "base": self._base.copy(),
            "book": np.array(json.dumps({"loops": self.loops,
                                         "graph_rejected": self.graph_rejected,
                                         "corrections": self.corrections, "ms": self.ms})),
        }
        arrays.update({f"places.{k}": v for k, v in self.places.snapshot().items()})
        arrays.update({f"graph.{k}": v for k, v in self.graph.snapshot().items()})
        return arrays

    def restore(self, arrays: dict[str, np.ndarray]) -> None:
        self.kf_frames = [int(x) for x in arrays["kf_frames"]]
        self.kf_odom = [T.copy() for T in np.asarray(arrays["kf_odom"], np.float64)]
        self.kf_map = [T.copy() for T in np.asarray(arrays["kf_map"], np.float64)]
        self._kf_fix = [T.copy() for T in np.asarray(arrays["kf_fix"], np.float64)]
        self._selector.restore(arrays["selector"])
        self._base = np.asarray(arrays["base"], np.float64).reshape(4, 4).copy()
        book = json.loads(str(arrays["book"]))
        self.loops, self.graph_rejected = book["loops"], book["graph_rejected"]
        self.corrections, self.ms = book["corrections"], book["ms"]
        self.places.restore({k[len("places."):]: v for k, v in arrays.items()
                             if k.startswith("places.")})
        self.graph.restore({k[len("graph."):]: v for k, v in arrays.items()
                            if k.startswith("graph.")})
