"""Place recognition on keyframes: ORB descriptors, a bag of binary words built on the fly,
and geometric verification (PnP-RANSAC of an earlier keyframe's 3D points in the current
image, then agreement across consecutive keyframes) before a loop is accepted.

A keyframe keeps its ORB keypoints and descriptors, the camera-frame 3D point of each
keypoint (from the frame's depth; NaN without one) and its odometry pose. The index is a bag
of binary words: the vocabulary is trained (k-majority on Hamming space) on the first
keyframes' descriptors, every keyframe becomes a tf-idf vector of its words, and the earlier
keyframes outside the recent window are ranked by cosine score. The best few are verified,
and a loop is accepted only once ``consecutive`` query keyframes in a row each verified a
match whose implied relative poses agree with the odometry between them (cycle
consistency). Measurements: docs/experiments/loop-closure.md, "Place recognition".
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace

import numpy as np
from tsmap.core.config import check_literals
from tsmap.core.errors import ConfigError
from tsmap.core.geometry import invert, rotation_angle

from .words import Vocabulary


@dataclass
class PlaceConfig:
    """Place recognition and geometric verification of loop candidates."""

    # --- user settings
    features: int = 1000
    """ORB keypoints per keyframe (left grey image)."""
    recent_keyframes: int = 30
    """Candidates only among keyframes at least this many keyframes before the query (45 m
    at a keyframe every 1.5 m, 300 degrees at one every 10 degrees)."""
    min_path_m: float = 5.0
    """... and at least this far back along the odometry path (m)."""
    min_inliers: int = 40
    """Fewest PnP inliers of a verified match."""
    consecutive: int = 3
    """Query keyframes in a row that must each verify a consistent match before a loop is
    accepted (1: every verified match is a loop)."""

    # --- advanced
    min_path_ratio: float = 3.0
    """A candidate is a revisit only when the odometry path back to it is at least this many
    times the straight-line distance between the two odometry positions: a keyframe further
    down the same street is seen again by driving on, which is odometry, not a loop (0: off).
    A lap with a drift of d % of its length has a ratio of 100 / d."""
    candidates: int = 4
    """Best-scored keyframes verified per query."""
    vocabulary_words: int = 1024
    """Words of the binary vocabulary."""
    vocabulary_keyframes: int = 20
    """The vocabulary is trained on the descriptors of this many first keyframes (no
    retrieval before)."""
    vocabulary_iterations: int = 8
    """k-majority iterations of the vocabulary training."""
    ratio: float = 0.8
    """Lowe's ratio test of descriptor matching (best / second-best Hamming distance)."""
    max_depth_m: float = 30.0
    """Keypoints farther than this get no 3D point (stereo depth noise grows with its
    square)."""
    pnp_reprojection_px: float = 3.0
    """PnP-RANSAC inlier threshold (px)."""
    pnp_iterations: int = 300
    """PnP-RANSAC iterations."""
    min_inlier_ratio: float = 0.3
    """Fewest PnP inliers as a share of the descriptor matches with a 3D point (repetitive
    texture makes many matches that no single pose explains)."""
    consistency_m: float = 0.5
    """Largest translation (m) of the cycle query(i-1) -> match(i-1) -> match(i) -> query(i)
    -> query(i-1) (loop, odometry, loop, odometry) between consecutive verified matches."""
    consistency_deg: float = 3.0
    """Largest rotation (degrees) of that cycle."""
    match_gap: int = 5
    """Consecutive queries' matches at most this many keyframes apart."""
    min_loop_gap: int = 5
    """After an accepted loop, the next one only this many keyframes later (each accepted
    loop costs a graph optimisation; the chain keeps growing meanwhile)."""
    information_sigma_px: float = 1.0
    """Pixel noise of a loop's inliers (the residuals' size) for its information matrix."""
    information_floor_m: float = 0.1
    """Translation noise (1 sigma, m) added to every loop's covariance: the inliers are not
    independent and the match's depth has its own error, which the Jacobian alone does not
    see (with these floors the true errors' chi-square on KITTI with SGBM depth is about a
    6-dof one's)."""
    information_floor_deg: float = 0.3
    """Rotation noise (1 sigma, degrees) added to every loop's covariance."""
    seed: int = 0
    """Seed of the vocabulary's initial words (runs are repeatable)."""

    def __post_init__(self) -> None:
        check_literals(self)
        ints = {"features": 50, "recent_keyframes": 1, "min_inliers": 6, "consecutive": 1,
                "candidates": 1, "vocabulary_words": 2, "vocabulary_keyframes": 1,
                "vocabulary_iterations": 1, "pnp_iterations": 1, "match_gap": 0,
                "min_loop_gap": 0, "seed": 0}
        for name, low in ints.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
                raise ConfigError.field(name, value, f"an integer >= {low}")
        nonneg = ("min_path_m", "min_path_ratio", "information_floor_m",
                  "information_floor_deg")
        positive = ("max_depth_m", "pnp_reprojection_px", "consistency_m", "consistency_deg",
                    "information_sigma_px")
        for name in nonneg + positive:
            value = getattr(self, name)
            ok = isinstance(value, int | float) and not isinstance(value, bool) and (
                value >= 0 if name in nonneg else value > 0) and np.isfinite(value)
            if not ok:
                raise ConfigError.field(name, value, "a number >= 0" if name in nonneg
                                        else "a number > 0")
        for name in ("ratio", "min_inlier_ratio"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not (
                    0 < value <= 1):
                raise ConfigError.field(name, value, "a number in (0, 1]")


@dataclass
class PlaceKeyframe:
    """A keyframe's keypoints, descriptors and 3D points (52 bytes a keypoint). Once indexed
    (``PlaceRecognizer.keyframes``) it keeps only the keypoints with a 3D point."""

    id: int
    frame_index: int
    keypoints: np.ndarray  # (N, 2) float32 px
    descriptors: np.ndarray  # (N, 32) uint8 ORB
    points_cam: np.ndarray  # (N, 3) float32, the keyframe's camera; NaN without depth
    world_from_cam: np.ndarray  # 4x4 float64 odometry pose
    path_m: float = 0.0
    """Odometry path length from the first keyframe (set by :meth:`PlaceRecognizer.detect`)."""
    words: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    """(N,) vocabulary word of each descriptor (empty before the vocabulary exists)."""


@dataclass
class LoopMatch:
    """A verified match of a query keyframe to an earlier one."""

    query_id: int
    match_id: int
    query_frame: int
    match_frame: int
    match_from_query: np.ndarray  # 4x4: pose of the query camera in the match's camera
    inliers: int
    information: np.ndarray | None = None
    """6 x 6 over [rotation vector, translation] of a perturbation on the right of
    match_from_query (tsmap.pose.loop.graph's convention), from the PnP inliers."""
    matches: int = 0
    """Descriptor matches with a 3D point that PnP-RANSAC started from."""
    score: float = 0.0
    """Retrieval score (cosine of the tf-idf word vectors)."""
    chain: int = 1
    """Consecutive query keyframes, this one included, with mutually consistent matches."""


@dataclass
class LoopDecision:
    """The outcome of one query: the accepted loop (or None) and every rejected candidate."""

    accepted: LoopMatch | None
    rejected: list[dict]
    """{"query_frame", "match_frame", "test", "inliers", "matches"}: matches counts the
    ratio-test descriptor matches with a 3D point. test is one of matches (fewer of those
    than min_inliers), pnp (RANSAC found no pose), inliers (below the floor or the inlier
    share), consistency (verified, but disagrees with the previous query's matches),
    consecutive (verified and consistent, the chain still short), duplicate (a complete
    chain, but another match of the same query was taken), spacing (a complete chain too
    soon after the last accepted loop)."""
    verified: list[LoopMatch] = field(default_factory=list)
    """Every match of this query that passed PnP and the inlier floor."""


REJECTION_TESTS = ("matches", "pnp", "inliers", "consistency", "consecutive", "duplicate",
                   "spacing")
_STAGES = ("describe", "retrieval", "verification")


class PlaceRecognizer:
    """Keyframes described, searched for earlier visits and verified (see the module)."""

    def __init__(self, config: PlaceConfig, K: np.ndarray, baseline_m: float) -> None:
        import cv2

        self.config = config
        self.K = np.asarray(K, np.float64).reshape(3, 3)
        self.baseline_m = float(baseline_m)
        self._orb = cv2.ORB_create(nfeatures=int(config.features))
        self._bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        self.keyframes: list[PlaceKeyframe] = []
        self._vocabulary: Vocabulary | None = None
        self._rows: list[tuple[np.ndarray, np.ndarray]] = []  # tf-idf vector per keyframe
        self._matrix = None  # CSR of the first rows (rebuilt when a query needs more)
        self._previous: list[LoopMatch] = []  # the last query's verified matches
        self._previous_query = -2
        self._last_accepted = -(10 ** 9)
        self.stats: dict = self._empty_stats()

    @staticmethod
    def _empty_stats() -> dict:
        return {"queries": 0, "candidates": 0, "verified": 0, "accepted": 0,
                "rejected": {t: 0 for t in REJECTION_TESTS},
                "ms": {s: 0.0 for s in _STAGES}, "cpu_ms": {s: 0.0 for s in _STAGES},
                "calls": {s: 0 for s in _STAGES}}

    @staticmethod
    def _clock() -> tuple[float, float]:
        return time.perf_counter(), time.process_time()

    def _timed(self, stage: str, t0: tuple[float, float]) -> None:
        wall, cpu = self._clock()
        self.stats["ms"][stage] += (wall - t0[0]) * 1e3
        self.stats["cpu_ms"][stage] += (cpu - t0[1]) * 1e3
        self.stats["calls"][stage] += 1

    def mean_ms(self, cpu: bool = False) -> dict[str, float]:
        """Mean milliseconds per call of describe, retrieval and verification (a query's
        verification: all its candidates); ``cpu``: process CPU time instead of wall time
        (on a shared machine the wall time includes waiting for a core)."""
        key = "cpu_ms" if cpu else "ms"
        return {s: self.stats[key][s] / max(self.stats["calls"][s], 1) for s in _STAGES}

    # ------------------------------------------------------------------ describe

    def describe(self, kf_id: int, frame_index: int, gray: np.ndarray, depth_m: np.ndarray,
                 world_from_cam: np.ndarray) -> PlaceKeyframe:
        """ORB keypoints and descriptors of the left grey image, each keypoint's 3D point
        from ``depth_m`` (0 = none) at its pixel."""
        t0 = self._clock()
        gray = np.asarray(gray)
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"gray: expected an HxW uint8 image, got {gray.dtype} "
                             f"{gray.shape}")
        depth = np.asarray(depth_m, np.float32)
        if depth.shape != gray.shape:
            raise ValueError(f"depth_m: expected the image's shape {gray.shape}, got "
                             f"{depth.shape}")
        kps, desc = self._orb.detectAndCompute(gray, None)
        if desc is None or not kps:
            uv = np.zeros((0, 2), np.float32)
            desc = np.zeros((0, 32), np.uint8)
        else:
            uv = np.array([kp.pt for kp in kps], np.float32)
        h, w = gray.shape
        col = np.clip(np.rint(uv[:, 0]).astype(np.intp), 0, w - 1)
        row = np.clip(np.rint(uv[:, 1]).astype(np.intp), 0, h - 1)
        z = depth[row, col] if len(uv) else np.zeros(0, np.float32)
        ok = np.isfinite(z) & (z > 0) & (z <= self.config.max_depth_m)
        pts = np.full((len(uv), 3), np.nan, np.float32)
        K = self.K
        pts[ok, 0] = (uv[ok, 0] - K[0, 2]) / K[0, 0] * z[ok]
        pts[ok, 1] = (uv[ok, 1] - K[1, 2]) / K[1, 1] * z[ok]
        pts[ok, 2] = z[ok]
        kf = PlaceKeyframe(int(kf_id), int(frame_index), uv, np.ascontiguousarray(desc),
                           pts, np.asarray(world_from_cam, np.float64).copy())
        if self._vocabulary is not None:
            kf.words = self._vocabulary.quantize(kf.descriptors)
        self._timed("describe", t0)
        return kf

    # ------------------------------------------------------------------ index

    def _path_to(self, kf: PlaceKeyframe) -> float:
        """Odometry path length from the first keyframe to ``kf`` (the next one)."""
        if not self.keyframes:
            return 0.0
        last = self.keyframes[-1]
        return last.path_m + float(np.linalg.norm(kf.world_from_cam[:3, 3]
                                                  - last.world_from_cam[:3, 3]))

    def _add(self, kf: PlaceKeyframe) -> None:
        """Index ``kf`` (a copy: the caller's keyframe is left as it is)."""
        kf = replace(kf, path_m=self._path_to(kf))
        self.keyframes.append(kf)
        if self._vocabulary is not None:
            self._index(len(self.keyframes) - 1)
        elif len(self.keyframes) >= self.config.vocabulary_keyframes:
            self._build_vocabulary()

    def _index(self, k: int) -> None:
        """The tf-idf row of keyframe ``k`` from all its words; then the keyframe keeps only
        the keypoints with a 3D point, all that verification reads of an earlier keyframe
        (about half the memory)."""
        kf = self.keyframes[k]
        if len(kf.words) != len(kf.descriptors):
            kf.words = self._vocabulary.quantize(kf.descriptors)
        self._rows.append(self._vocabulary.vector(kf.words))
        keep = np.isfinite(kf.points_cam[:, 0])
        self.keyframes[k] = replace(kf, keypoints=kf.keypoints[keep],
                                    descriptors=np.ascontiguousarray(kf.descriptors[keep]),
                                    points_cam=kf.points_cam[keep],
                                    words=np.zeros(0, np.int32))

    def _build_vocabulary(self) -> None:
        c = self.config
        descs = [k.descriptors for k in self.keyframes if len(k.descriptors)]
        if sum(len(d) for d in descs) < 2:
            return
        self._vocabulary = Vocabulary.train(descs, c.vocabulary_words,
                                             c.vocabulary_iterations, c.seed)
        self._rows = []
        for k in range(len(self.keyframes)):
            self._index(k)
        self._matrix = None

    def _eligible(self, kf: PlaceKeyframe) -> np.ndarray:
        """Ids of the earlier keyframes a query may match: outside the recent window by
        count and path, and a revisit by the path-to-distance ratio."""
        c = self.config
        last = kf.id - c.recent_keyframes
        n = min(len(self.keyframes), last + 1)
        if n <= 0:
            return np.zeros(0, np.int64)
        ids = np.arange(n)
        path = np.array([self.keyframes[i].path_m for i in ids])
        back = kf.path_m - path
        ok = back >= c.min_path_m
        if c.min_path_ratio > 0:
            pos = np.array([self.keyframes[i].world_from_cam[:3, 3] for i in ids])
            dist = np.linalg.norm(pos - kf.world_from_cam[:3, 3], axis=1)
            ok &= back >= c.min_path_ratio * dist
        return ids[ok]

    def _scores(self, kf: PlaceKeyframe, ids: np.ndarray) -> np.ndarray:
        from scipy import sparse

        need = int(ids.max()) + 1
        if self._matrix is None or self._matrix.shape[0] < need:
            k = len(self._vocabulary.words)
            n = len(self._rows)
            indptr = np.zeros(n + 1, np.int64)
            indptr[1:] = np.cumsum([len(r[0]) for r in self._rows])
            cols = np.concatenate([r[0] for r in self._rows])
            vals = np.concatenate([r[1] for r in self._rows])
            self._matrix = sparse.csr_matrix((vals, cols, indptr), shape=(n, k))
        qi, qw = self._vocabulary.vector(kf.words)
        q = sparse.csr_matrix((qw, qi, [0, len(qi)]), shape=(1, len(self._vocabulary.words)))
        return np.asarray((self._matrix[ids] @ q.T).todense()).ravel()

    def retrieve(self, kf: PlaceKeyframe) -> list[tuple[int, float]]:
        """The best-scored eligible earlier keyframes: [(id, score)], best first."""
        if self._vocabulary is None or not len(kf.descriptors):
            return []
        if len(kf.words) != len(kf.descriptors):
            kf.words = self._vocabulary.quantize(kf.descriptors)
        ids = self._eligible(kf)
        if not len(ids):
            return []
        s = self._scores(kf, ids)
        top = np.argsort(-s, kind="stable")[: self.config.candidates]
        return [(int(ids[i]), float(s[i])) for i in top if s[i] > 0]

    # ------------------------------------------------------------------ verify

    def verify(self, query: PlaceKeyframe, match: PlaceKeyframe) -> LoopMatch | dict:
        """PnP-RANSAC of ``match``'s 3D points against ``query``'s keypoints: a LoopMatch, or
        the rejection {"query_frame", "match_frame", "test", "inliers"}."""
        import cv2

        c = self.config

        def reject(test: str, inliers: int, matches: int) -> dict:
            return {"query_frame": query.frame_index, "match_frame": match.frame_index,
                    "test": test, "inliers": int(inliers), "matches": int(matches)}

        has3d = np.isfinite(match.points_cam[:, 0])
        if has3d.sum() < c.min_inliers or len(query.descriptors) < 2:
            return reject("matches", 0, 0)
        train_idx = np.flatnonzero(has3d)
        knn = self._bf.knnMatch(query.descriptors, match.descriptors[train_idx], k=2)
        qi, mi = [], []
        for pair in knn:
            if len(pair) == 2 and pair[0].distance < c.ratio * pair[1].distance:
                qi.append(pair[0].queryIdx)
                mi.append(train_idx[pair[0].trainIdx])
        # one query keypoint per match keypoint: the first (best-ranked) claim wins
        mi_arr = np.asarray(mi, np.int64)
        _, first = np.unique(mi_arr, return_index=True)
        qi_arr = np.asarray(qi, np.int64)[np.sort(first)]
        mi_arr = mi_arr[np.sort(first)]
        n = len(qi_arr)
        if n < c.min_inliers:
            return reject("matches", 0, n)
        obj = match.points_cam[mi_arr].astype(np.float64)
        img = query.keypoints[qi_arr].astype(np.float64)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            obj, img, self.K, None, iterationsCount=int(c.pnp_iterations),
            reprojectionError=float(c.pnp_reprojection_px), confidence=0.999,
            flags=cv2.SOLVEPNP_EPNP)
        if not ok or inl is None or len(inl) < 6:
            return reject("pnp", 0 if inl is None else len(inl), n)
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], self.K, None, rvec, tvec)
        # inliers again at the refined pose
        proj, _ = cv2.projectPoints(obj, rvec, tvec, self.K, None)
        err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
        R, _ = cv2.Rodrigues(rvec)
        depth_q = (obj @ R.T + tvec.reshape(1, 3))[:, 2]
        good = (err < c.pnp_reprojection_px) & (depth_q > 0)
        inliers = int(np.count_nonzero(good))
        if inliers < c.min_inliers or inliers < c.min_inlier_ratio * n:
            return reject("inliers", inliers, n)
        query_from_match = np.eye(4)
        query_from_match[:3, :3] = R
        query_from_match[:3, 3] = tvec.ravel()
        points_q = obj[good] @ R.T + tvec.reshape(1, 3)
        return LoopMatch(query.id, match.id, query.frame_index, match.frame_index,
                         invert(query_from_match), inliers,
                         self._information(points_q), matches=n)

    def _information(self, points_q: np.ndarray) -> np.ndarray:
        """6 x 6 information of ``match_from_query`` over ``[rotation vector, translation]``
        of a perturbation on its right (in the query camera: the pose graph's convention):
        the reprojection Jacobian of the inliers (query-camera points) with
        ``information_sigma_px`` of noise per pixel coordinate, its covariance plus the
        ``information_floor_*`` noise."""
        K = self.K
        X, Y, Z = points_q[:, 0], points_q[:, 1], points_q[:, 2]
        n = len(points_q)
        # d(pixel)/d(point in the query camera)
        dpi = np.zeros((n, 2, 3))
        dpi[:, 0, 0] = K[0, 0] / Z
        dpi[:, 0, 2] = -K[0, 0] * X / Z ** 2
        dpi[:, 1, 1] = K[1, 1] / Z
        dpi[:, 1, 2] = -K[1, 1] * Y / Z ** 2
        # match_from_query @ Exp(d) moves a query-camera point p to Exp(-d) p ~ p + p x w - v
        dp = np.zeros((n, 3, 6))
        dp[:, 0, 1], dp[:, 0, 2] = -Z, Y
        dp[:, 1, 0], dp[:, 1, 2] = Z, -X
        dp[:, 2, 0], dp[:, 2, 1] = -Y, X
        dp[:, :, 3:] = -np.eye(3)
        J = (dpi @ dp).reshape(-1, 6)
        c = self.config
        info = J.T @ J / c.information_sigma_px ** 2
        # a floor under the covariance: many inliers make the Jacobian's alone confident
        # beyond what the depth and the keypoints' localisation allow
        floor = np.diag([np.radians(c.information_floor_deg) ** 2] * 3
                        + [c.information_floor_m ** 2] * 3)
        try:
            cov = np.linalg.inv(info) + floor
        except np.linalg.LinAlgError:
            cov = np.linalg.pinv(info) + floor
        info = np.linalg.inv(cov)
        return 0.5 * (info + info.T)

    def _cycle_error(self, a: LoopMatch, b: LoopMatch, query: PlaceKeyframe
                     ) -> tuple[float, float]:
        """Translation (m) and rotation (deg) of the cycle qa -> ma -> mb -> qb -> qa, where
        ``a`` is a match of the previous query and ``b`` one of ``query``."""
        kfs = self.keyframes
        ma_from_mb = invert(kfs[a.match_id].world_from_cam) @ kfs[b.match_id].world_from_cam
        qa_from_qb_odom = invert(kfs[a.query_id].world_from_cam) @ query.world_from_cam
        qa_from_qb_loop = invert(a.match_from_query) @ ma_from_mb @ b.match_from_query
        e = invert(qa_from_qb_odom) @ qa_from_qb_loop
        return float(np.linalg.norm(e[:3, 3])), float(np.degrees(rotation_angle(e)))

    # ------------------------------------------------------------------ detect

    def detect(self, kf: PlaceKeyframe) -> LoopDecision:
        """Query earlier keyframes for ``kf``, verify the best, apply the consecutive rule,
        then add ``kf`` to the index. Keyframe ids must count up from 0 without gaps."""
        if kf.id != len(self.keyframes):
            raise ValueError(f"keyframe id {kf.id}: expected {len(self.keyframes)} (ids count "
                             "up from 0 in the order keyframes are detected)")
        c = self.config
        self.stats["queries"] += 1
        kf.path_m = self._path_to(kf)
        t0 = self._clock()
        cands = self.retrieve(kf)
        self._timed("retrieval", t0)
        rejected: list[dict] = []
        verified: list[LoopMatch] = []
        if cands:
            t0 = self._clock()
            for mid, score in cands:
                r = self.verify(kf, self.keyframes[mid])
                if isinstance(r, dict):
                    rejected.append(r)
                else:
                    r.score = score
                    verified.append(r)
            self._timed("verification", t0)
        self.stats["candidates"] += len(cands)
        self.stats["verified"] += len(verified)
        # chain: a match consistent with one of the previous query's extends its chain
        prev = self._previous if self._previous_query == kf.id - 1 else []
        kept: list[LoopMatch] = []
        for m in verified:
            best = 0
            for p in prev:
                if abs(m.match_id - p.match_id) > c.match_gap:
                    continue
                dt, dr = self._cycle_error(p, m, kf)
                if dt <= c.consistency_m and dr <= c.consistency_deg:
                    best = max(best, p.chain)
            m.chain = best + 1
            if prev and best == 0:
                rejected.append({"query_frame": kf.frame_index, "match_frame": m.match_frame,
                                 "test": "consistency", "inliers": m.inliers,
                                 "matches": m.matches})
            kept.append(m)
        accepted = None
        top = max(kept, key=lambda m: (m.chain, m.inliers)) if kept else None
        for m in kept:
            test = None
            if prev and m.chain == 1:
                continue  # recorded above as consistency
            if m.chain < c.consecutive:
                test = "consecutive"
            elif m is not top:
                test = "duplicate"
            elif kf.id - self._last_accepted < c.min_loop_gap:
                test = "spacing"
            else:
                accepted = m
            if test is not None:
                rejected.append({"query_frame": kf.frame_index, "match_frame": m.match_frame,
                                 "test": test, "inliers": m.inliers, "matches": m.matches})
        if accepted is not None:
            self._last_accepted = kf.id
            self.stats["accepted"] += 1
        for r in rejected:
            self.stats["rejected"][r["test"]] += 1
        self._previous, self._previous_query = kept, kf.id
        self._add(kf)
        return LoopDecision(accepted, rejected, verified)

    # ------------------------------------------------------------------ resume

    def snapshot(self) -> dict[str, np.ndarray]:
        """Every keyframe, the vocabulary and the chain state as arrays (for --resume)."""
        kfs = self.keyframes
        counts = np.array([len(k.descriptors) for k in kfs], np.int64)

        def cat(arrs, shape, dt):
            return np.concatenate(arrs).astype(dt) if arrs else np.zeros(shape, dt)

        prev = self._previous
        out = {
            "kf_ids": np.array([k.id for k in kfs], np.int64),
            "kf_frames": np.array([k.frame_index for k in kfs], np.int64),
            "kf_counts": counts,
            "kf_poses": np.array([k.world_from_cam for k in kfs], np.float64).reshape(-1, 4, 4),
            "kf_path": np.array([k.path_m for k in kfs], np.float64),
            "keypoints": cat([k.keypoints for k in kfs], (0, 2), np.float32),
            "descriptors": cat([k.descriptors for k in kfs], (0, 32), np.uint8),
            "points_cam": cat([k.points_cam for k in kfs], (0, 3), np.float32),
            "row_counts": np.array([len(r[0]) for r in self._rows], np.int64),
            "row_words": cat([r[0] for r in self._rows], (0,), np.int32),
            "row_weights": cat([r[1] for r in self._rows], (0,), np.float32),
            "vocabulary": (self._vocabulary.words if self._vocabulary is not None
                           else np.zeros((0, 32), np.uint8)),
            "idf": (self._vocabulary.idf if self._vocabulary is not None
                    else np.zeros(0, np.float32)),
            "prev_ints": np.array([[m.query_id, m.match_id, m.query_frame, m.match_frame,
                                    m.inliers, m.matches, m.chain] for m in prev],
                                  np.int64).reshape(-1, 7),
            "prev_poses": np.array([m.match_from_query for m in prev],
                                   np.float64).reshape(-1, 4, 4),
            "prev_scores": np.array([m.score for m in prev], np.float64),
            "state": np.array([self._previous_query, self._last_accepted], np.int64),
            "stats": np.array(json.dumps(self.stats)),
        }
        return out

    def restore(self, arrays: dict[str, np.ndarray]) -> None:
        """Continue from a :meth:`snapshot` (of a recognizer with the same config)."""
        a = {k: np.asarray(v) for k, v in arrays.items()}
        ends = np.cumsum(a["kf_counts"])
        starts = ends - a["kf_counts"]
        voc = a["vocabulary"]
        self._vocabulary = (Vocabulary(voc, a["idf"]) if len(voc) else None)
        self.keyframes, self._rows, self._matrix = [], [], None
        for i in range(len(a["kf_ids"])):
            s, e = int(starts[i]), int(ends[i])
            kf = PlaceKeyframe(int(a["kf_ids"][i]), int(a["kf_frames"][i]),
                               a["keypoints"][s:e].astype(np.float32).copy(),
                               np.ascontiguousarray(a["descriptors"][s:e], np.uint8),
                               a["points_cam"][s:e].astype(np.float32).copy(),
                               a["kf_poses"][i].astype(np.float64).copy(),
                               float(a["kf_path"][i]))
            self.keyframes.append(kf)
        row_ends = np.cumsum(a["row_counts"])
        for s, e in zip(row_ends - a["row_counts"], row_ends, strict=True):
            self._rows.append((a["row_words"][s:e].astype(np.int32).copy(),
                               a["row_weights"][s:e].astype(np.float32).copy()))
        self._previous = [
            LoopMatch(int(r[0]), int(r[1]), int(r[2]), int(r[3]), a["prev_poses"][j].copy(),
                      int(r[4]), None, matches=int(r[5]), score=float(a["prev_scores"][j]),
                      chain=int(r[6]))
            for j, r in enumerate(a["prev_ints"])]
        self._previous_query, self._last_accepted = (int(v) for v in a["state"])
        self.stats = json.loads(str(a["stats"]))
