"""A pose graph over keyframes: odometry edges weighed by the odometry's uncertainty, loop
edges from place recognition under a robust kernel, the first node fixed.

Conventions (``tsmap.core.geometry``): a node's pose is ``world_from_cam``; an edge ``(i, j,
i_from_j)`` measures node j's camera in node i's. An edge's 6 x 6 information is over the
error ``[rotation vector, translation]`` of ``inv(i_from_j) @ inv(world_from_i) @
world_from_j`` (rotation first, in node j's frame), the convention of GTSAM's
``BetweenFactorPose3``: GTSAM (the optional extra ``loop``) is the solver.

A wrong loop must not bend the map, and two tests stand in its way (:meth:`PoseGraph.optimize`):
a gate against the odometry alone (a loop further from where the odometry puts it than the
odometry's uncertainty allows is rejected for good: nothing else can contradict a first,
lone loop), then a robust solve of all loops together (a loop the others disagree with is
set aside and judged again at the next optimisation), and a final least-squares solve of
the odometry and the loops kept.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from tsmap.core.config import check_literals
from tsmap.core.errors import ConfigError, TsmapError
from tsmap.core.geometry import (
    axis_angle_from_rotation,
    invert,
    rotation_angle,
    rotation_from_axis_angle,
)

GTSAM_MISSING = ("loop closure needs GTSAM, which is not installed: pip install 'tsmap[loop]' "
                 "(or run with --loop off)")
ODOMETRY, LOOP = 0, 1
# A loop edge's state: not judged yet, kept, rejected by the gate (for good), rejected by the
# robust solve (judged again at the next optimisation).
_NEW, _KEPT, _GATED, _SET_ASIDE = 0, 1, 2, 3
_SNAPSHOT_VERSION = 1


@dataclass
class GraphConfig:
    """The pose graph: the odometry's uncertainty model, the loops' robust kernel, the solver."""

    # --- user settings
    loop_kernel: Literal["dcs", "gnc", "cauchy", "none"] = "dcs"
    """Robust kernel on loop edges: dynamic covariance scaling or Cauchy, both started from the
    least-squares answer; graduated non-convexity of a truncated quadratic (GTSAM's GNC, the
    odometry edges known inliers: as robust on the block, several times slower); or none
    (least squares: a wrong loop that passed the gate pulls true ones out)."""
    loop_kernel_chi2: float = 20.0
    """Scale of the kernel, as a loop's squared whitened error (chi-square, 6 dof): dcs's Phi,
    gnc's inlier threshold, Cauchy's c^2."""
    gate_chi2: float = 50.0
    """A new loop is rejected for good when its squared Mahalanobis distance from the
    relative pose the odometry gives is above this (chi-square with 6 dof where the odometry
    model holds: 22.5 at 99.9 %)."""
    reject_chi2: float = 20.0
    """A loop whose squared whitened error is above this after the robust solve is set aside
    and the graph solved without it (judged again at the next optimisation)."""

    # --- advanced
    odometry_translation_floor_m: float = 0.01
    """Translation noise (1 sigma, m) of an odometry edge of no travel."""
    odometry_translation_rw: float = 0.04
    """Translation noise growth: sigma^2 grows by this^2 per metre of travel (m/sqrt(m))."""
    odometry_rotation_floor_deg: float = 0.01
    """Rotation noise (1 sigma, degrees) of an odometry edge of no motion."""
    odometry_rotation_rw_deg: float = 0.025
    """Rotation noise growth with travel: sigma^2 grows by this^2 per metre (deg/sqrt(m))."""
    odometry_turn_rw_deg: float = 0.03
    """Rotation noise growth with turning: sigma^2 grows by this^2 per degree turned
    (deg/sqrt(deg))."""
    loop_translation_sigma_m: float = 0.05
    """Translation noise (1 sigma, m) of a loop edge that comes without its own information."""
    loop_rotation_sigma_deg: float = 0.3
    """Rotation noise (1 sigma, degrees) of a loop edge that comes without its information."""
    max_iterations: int = 100
    """Most solver iterations per solve."""

    def __post_init__(self) -> None:
        check_literals(self)
        for name in ("loop_kernel_chi2", "gate_chi2", "reject_chi2", "loop_translation_sigma_m",
                     "loop_rotation_sigma_deg"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError.field(name, value, "a number > 0")
        for name in ("odometry_translation_floor_m", "odometry_translation_rw",
                     "odometry_rotation_floor_deg", "odometry_rotation_rw_deg",
                     "odometry_turn_rw_deg"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ConfigError.field(name, value, "a number >= 0")
        if not (self.odometry_translation_floor_m > 0 or self.odometry_translation_rw > 0):
            raise ConfigError.field("odometry_translation_floor_m",
                                    self.odometry_translation_floor_m,
                                    "> 0 when odometry_translation_rw is 0")
        if not (self.odometry_rotation_floor_deg > 0 or self.odometry_rotation_rw_deg > 0
                or self.odometry_turn_rw_deg > 0):
            raise ConfigError.field("odometry_rotation_floor_deg",
                                    self.odometry_rotation_floor_deg,
                                    "> 0 when both rotation growths are 0")
        if not (isinstance(self.max_iterations, int | np.integer) and self.max_iterations >= 1):
            raise ConfigError.field("max_iterations", self.max_iterations, "an integer >= 1")


def gtsam_available() -> bool:
    """Whether GTSAM, the graph's solver (the optional extra ``loop``), can be imported."""
    try:
        import gtsam  # noqa: F401
    except ImportError:
        return False
    return True


def odometry_information(i_from_j: np.ndarray, config: GraphConfig) -> np.ndarray:
    """The 6 x 6 information of an odometry edge: a random walk whose variance grows with the
    edge's travel (translation and rotation) and its turn (rotation), above a floor.

    A random walk keeps the model independent of where the keyframes fall: two edges of half
    the travel compose to the variance of one of the whole.
    """
    T = np.asarray(i_from_j, dtype=np.float64)
    d = float(np.linalg.norm(T[:3, 3]))
    turn_deg = float(np.degrees(rotation_angle(T)))
    var_t = config.odometry_translation_floor_m ** 2 + config.odometry_translation_rw ** 2 * d
    var_r_deg = (config.odometry_rotation_floor_deg ** 2
                 + config.odometry_rotation_rw_deg ** 2 * d
                 + config.odometry_turn_rw_deg ** 2 * turn_deg)
    var_r = var_r_deg * (np.pi / 180.0) ** 2
    return np.diag([1.0 / var_r] * 3 + [1.0 / var_t] * 3)


def _adjoint(T: np.ndarray) -> np.ndarray:
    """The 6 x 6 adjoint of a transform (or a batch ...x4x4) on ``[rotation, translation]``
    tangent vectors: ``T @ exp(xi) = exp(Ad(T) xi) @ T``."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3]
    tx = np.zeros(T.shape[:-2] + (3, 3))
    tx[..., 0, 1], tx[..., 0, 2], tx[..., 1, 2] = -t[..., 2], t[..., 1], -t[..., 0]
    tx[..., 1, 0], tx[..., 2, 0], tx[..., 2, 1] = t[..., 2], -t[..., 1], t[..., 0]
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., 3:, 3:] = R
    A[..., 3:, :3] = tx @ R
    return A


def loop_information(config: GraphConfig) -> np.ndarray:
    """The information of a loop edge that comes without one (``loop_*_sigma``)."""
    sr = np.radians(config.loop_rotation_sigma_deg)
    st = config.loop_translation_sigma_m
    return np.diag([1.0 / sr ** 2] * 3 + [1.0 / st ** 2] * 3)


def edge_errors(i_from_j: np.ndarray, world_from_i: np.ndarray, world_from_j: np.ndarray
                ) -> np.ndarray:
    """The 6-vectors ``[rotation vector, translation]`` of ``inv(i_from_j) @ inv(world_from_i)
    @ world_from_j`` (batches ...x4x4): zero where the poses agree with the edge."""
    from scipy.spatial.transform import Rotation

    E = invert(i_from_j) @ invert(world_from_i) @ np.asarray(world_from_j, np.float64)
    rotvec = Rotation.from_matrix(E[..., :3, :3].reshape(-1, 3, 3)).as_rotvec()
    return np.concatenate([rotvec.reshape(E.shape[:-2] + (3,)), E[..., :3, 3]], axis=-1)


@dataclass
class GraphResult:
    """One optimisation's answer."""

    poses: dict[int, np.ndarray]
    """Every node's optimised world_from_cam (the first node's is its initial pose)."""
    ms: float
    """Wall time of the optimisation (all its solves), milliseconds."""
    loops_kept: list[tuple[int, int]] = field(default_factory=list)
    """(i, j) of the loops the solution keeps."""
    loops_rejected: list[tuple[int, int]] = field(default_factory=list)
    """(i, j) of the loops rejected: by the gate, or set aside by the robust solve."""
    loops_gated: list[tuple[int, int]] = field(default_factory=list)
    """(i, j) of the loops the gate rejected (the odometry cannot explain them)."""
    loop_chi2: list[float] = field(default_factory=list)
    """Each loop's squared whitened error at the final poses, in the order loops were added."""
    loop_gate: list[float] = field(default_factory=list)
    """Each loop's gate statistic (squared Mahalanobis distance from the odometry's relative
    pose), in the order loops were added."""
    cost_before: float = 0.0
    """Half the sum of squared whitened errors of the odometry and kept loop edges, at the
    poses before the optimisation."""
    cost_after: float = 0.0
    """The same at the optimised poses."""
    solves: int = 0
    """Solver runs: the robust solve (when there are loops) and the final least squares."""


class PoseGraph:
    """Keyframe nodes, odometry and loop edges; :meth:`optimize` after a loop is added."""

    def __init__(self, config: GraphConfig | None = None) -> None:
        if not gtsam_available():
            raise TsmapError(GTSAM_MISSING)
        self.config = config if config is not None else GraphConfig()
        self._ids: list[int] = []
        self._index: dict[int, int] = {}
        self._initial: list[np.ndarray] = []
        self._estimate: list[np.ndarray] = []
        self._edges: list[tuple[int, int]] = []
        self._kind: list[int] = []
        self._measurement: list[np.ndarray] = []
        self._information: list[np.ndarray] = []
        self._state: list[int] = []
        self._gate: list[float] = []
        self._into: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}
        """The odometry edge into each node (index) from an earlier one, for the gate."""

    # ------------------------------------------------------------------ building

    @property
    def nodes(self) -> list[int]:
        return list(self._ids)

    @property
    def edge_count(self) -> tuple[int, int]:
        """(odometry edges, loop edges)."""
        loops = sum(self._kind)
        return len(self._kind) - loops, loops

    def poses(self) -> dict[int, np.ndarray]:
        """Every node's current estimate: the last optimisation's, and for nodes added since,
        their odometry moved with the correction of the node before them."""
        return {nid: self._estimate[k].copy() for k, nid in enumerate(self._ids)}

    def add_node(self, node_id: int, world_from_cam: np.ndarray) -> None:
        """A keyframe with its odometry pose. Once the graph has been optimised, its estimate
        starts where the last node's correction puts it."""
        node_id = int(node_id)
        if node_id in self._index:
            raise ValueError(f"pose graph: node {node_id} is already in the graph")
        T = _pose(world_from_cam, f"node {node_id}")
        if self._ids:
            last = len(self._ids) - 1
            estimate = self._estimate[last] @ invert(self._initial[last]) @ T
        else:
            estimate = T.copy()
        self._index[node_id] = len(self._ids)
        self._ids.append(node_id)
        self._initial.append(T)
        self._estimate.append(estimate)

    def add_odometry(self, i: int, j: int, i_from_j: np.ndarray,
                     information: np.ndarray) -> None:
        self._add_edge(ODOMETRY, i, j, i_from_j, information)

    def add_loop(self, i: int, j: int, i_from_j: np.ndarray,
                 information: np.ndarray | None = None) -> None:
        """A loop edge (from a LoopMatch: i = match, j = query, ``match_from_query``);
        without an information the ``loop_*_sigma`` settings give it one."""
        if information is None:
            information = loop_information(self.config)
        self._add_edge(LOOP, i, j, i_from_j, information)

    def _add_edge(self, kind: int, i: int, j: int, i_from_j, information) -> None:
        what = ("odometry" if kind == ODOMETRY else "loop") + f" edge ({i}, {j})"
        for n in (i, j):
            if int(n) not in self._index:
                raise ValueError(f"pose graph: {what} names node {n}, which is not in the graph")
        if int(i) == int(j):
            raise ValueError(f"pose graph: {what} joins a node to itself")
        T = _pose(i_from_j, what)
        info = np.asarray(information, dtype=np.float64)
        if info.shape != (6, 6) or not np.all(np.isfinite(info)):
            raise ValueError(f"pose graph: {what}: information must be a finite 6 x 6 matrix, "
                             f"got shape {info.shape}")
        info = 0.5 * (info + info.T)
        if np.linalg.eigvalsh(info)[0] <= 0:
            raise ValueError(f"pose graph: {what}: information must be positive definite")
        self._edges.append((int(i), int(j)))
        self._kind.append(kind)
        self._measurement.append(T)
        self._information.append(info)
        self._state.append(_NEW if kind == LOOP else _KEPT)
        self._gate.append(float("nan"))
        if kind == ODOMETRY:
            self._track_odometry(len(self._edges) - 1)

    # ------------------------------------------------------------------ solving

    def optimize(self) -> GraphResult:
        """Judge the loops, solve, and keep the answer as the graph's estimate.

        1. Each loop added since the last optimisation is gated against the odometry alone:
           its squared Mahalanobis distance from the relative pose the odometry chain gives
           (with both uncertainties) above ``gate_chi2`` rejects it for good, as no other
           loop can make it right.
        2. The loops past the gate are solved together under the robust kernel; those whose
           squared whitened error is above ``reject_chi2`` there are set aside (judged again
           at the next optimisation: a later loop can side with them).
        3. The odometry and the loops kept are solved by least squares from there.

        The first node stays where it is.
        """
        t0 = time.perf_counter()
        if not self._ids:
            return GraphResult(poses={}, ms=0.0)
        cfg = self.config
        start = np.asarray(self._estimate)
        loops = [e for e, k in enumerate(self._kind) if k == LOOP]
        for e in loops:
            if self._state[e] == _NEW:
                self._gate[e] = self._gate_chi2(e)
                self._state[e] = _GATED if self._gate[e] > cfg.gate_chi2 else _KEPT
        candidates = [e for e in loops if self._state[e] != _GATED]
        active = np.array([k == ODOMETRY for k in self._kind], dtype=bool)
        active[candidates] = True
        poses = start
        solves = 0
        if candidates:
            poses = self._solve_gtsam(poses, active, robust=True)
            solves += 1
            chi2 = self._chi2_all(poses, candidates)
            for e, c in zip(candidates, chi2, strict=True):
                self._state[e] = _KEPT if c <= cfg.reject_chi2 else _SET_ASIDE
                active[e] = c <= cfg.reject_chi2
        poses = self._solve_gtsam(poses, active, robust=False)
        solves += 1
        # The first node is fixed exactly (the solver holds it to its own tolerance).
        poses = self._estimate[0] @ invert(poses[0]) @ poses
        poses[0] = self._estimate[0]
        self._estimate = [T.copy() for T in poses]
        return GraphResult(
            poses={nid: poses[k].copy() for k, nid in enumerate(self._ids)},
            ms=(time.perf_counter() - t0) * 1e3,
            loops_kept=[self._edges[e] for e in loops if self._state[e] == _KEPT],
            loops_rejected=[self._edges[e] for e in loops if self._state[e] != _KEPT],
            loops_gated=[self._edges[e] for e in loops if self._state[e] == _GATED],
            loop_chi2=[float(c) for c in self._chi2_all(poses, loops)],
            loop_gate=[float(self._gate[e]) for e in loops],
            cost_before=self._cost(start, active), cost_after=self._cost(poses, active),
            solves=solves)

    def _gate_chi2(self, e: int) -> float:
        """Squared Mahalanobis distance of loop ``e`` from the odometry chain's relative pose
        between its nodes (first-order propagation of the chain's edge covariances); inf when
        no chain of odometry edges joins them."""
        i, j = (self._index[n] for n in self._edges[e])
        lo, hi = min(i, j), max(i, j)
        steps = []
        k = hi
        while k != lo:
            edge = self._into.get(k)
            if edge is None or edge[0] < lo:
                return float("inf")
            steps.append(edge)
            k = edge[0]
        steps.reverse()
        T = np.stack([s_[1] for s_ in steps])  # (n, 4, 4): each node's pose in the previous
        C = np.stack([s_[2] for s_ in steps])
        W = np.empty_like(T)  # lo_from_node after each step
        acc = np.eye(4)
        for n, step in enumerate(T):
            acc = acc @ step
            W[n] = acc
        # Edge n's noise reaches the end through the edges after it: Ad(inv(W_end) @ W_n).
        A = _adjoint(invert(W[-1]) @ W)
        cov = np.einsum("nij,njk,nlk->il", A, C, A)
        P = W[-1]  # lo_from_hi
        if i > j:  # the loop measures hi_from_lo
            A = _adjoint(P)
            cov = A @ cov @ A.T
            P = invert(P)
        r = edge_errors(self._measurement[e], np.eye(4), P)
        total = cov + np.linalg.inv(self._information[e])
        return float(r @ np.linalg.solve(total, r))

    def _track_odometry(self, e: int) -> None:
        """Note odometry edge ``e`` as the way into its later node: (earlier index,
        earlier_from_later, covariance)."""
        a, b = (self._index[n] for n in self._edges[e])
        T, cov = self._measurement[e], np.linalg.inv(self._information[e])
        if a < b:
            self._into.setdefault(b, (a, T, cov))
        else:
            # Written later_from_earlier: turned round, its covariance moved by the adjoint.
            A = _adjoint(T)
            self._into.setdefault(a, (b, invert(T), A @ cov @ A.T))

    def _cost(self, poses: np.ndarray, active: np.ndarray) -> float:
        return 0.5 * float(self._chi2_all(poses, np.flatnonzero(active)).sum())

    def _chi2_all(self, poses: np.ndarray, edges) -> np.ndarray:
        """Squared whitened errors of the edges ``edges`` (indices) at ``poses``, batched."""
        edges = np.asarray(edges, dtype=np.int64)
        if len(edges) == 0:
            return np.zeros(0)
        ij = np.asarray(self._edges, dtype=np.int64)[edges]
        a = np.array([self._index[i] for i in ij[:, 0]])
        b = np.array([self._index[j] for j in ij[:, 1]])
        Z = np.asarray(self._measurement)[edges]
        r = edge_errors(Z, poses[a], poses[b])
        info = np.asarray(self._information)[edges]
        return np.einsum("ni,nij,nj->n", r, info, r)

    def _solve_gtsam(self, poses: np.ndarray, active: np.ndarray, robust: bool) -> np.ndarray:
        import gtsam

        cfg = self.config
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for k, T in enumerate(poses):
            values.insert(k, gtsam.Pose3(T))
        # The gauge: the first node held (then placed exactly in optimize).
        graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(poses[0]),
                                         gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        known = [0]
        kernel = cfg.loop_kernel if robust else "none"
        for e, (i, j) in enumerate(self._edges):
            if not active[e]:
                continue
            noise = gtsam.noiseModel.Gaussian.Information(self._information[e])
            if self._kind[e] == LOOP and kernel in ("dcs", "cauchy"):
                est = gtsam.noiseModel.mEstimator
                m = (est.DCS.Create(cfg.loop_kernel_chi2) if kernel == "dcs"
                     else est.Cauchy.Create(float(np.sqrt(cfg.loop_kernel_chi2))))
                noise = gtsam.noiseModel.Robust.Create(m, noise)
            if self._kind[e] == ODOMETRY:
                known.append(graph.size())
            graph.add(gtsam.BetweenFactorPose3(self._index[i], self._index[j],
                                               gtsam.Pose3(self._measurement[e]), noise))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(cfg.max_iterations)
        if kernel in ("dcs", "cauchy"):
            # The kernels start from the least-squares answer, where a true loop that the
            # odometry drifted far from is no longer an outlier (at the odometry poses a
            # 3 m gap under a 2 cm loop sigma would weigh nothing).
            values = gtsam.LevenbergMarquardtOptimizer(
                self._without_kernel(graph, gtsam), values, params).optimize()
        if kernel == "gnc":
            gnc = gtsam.GncLMParams(params)
            gnc.setLossType(gtsam.GncLossType.TLS)
            gnc.setKnownInliers(known)
            opt = gtsam.GncLMOptimizer(graph, values, gnc)
            # GNC's threshold is on a factor's cost, half its squared whitened error.
            opt.setInlierCostThresholds(0.5 * cfg.loop_kernel_chi2)
            result = opt.optimize()
        else:
            result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        return np.stack([result.atPose3(k).matrix() for k in range(len(poses))])

    @staticmethod
    def _without_kernel(graph, gtsam):
        out = gtsam.NonlinearFactorGraph()
        for k in range(graph.size()):
            f = graph.at(k)
            noise = f.noiseModel()
            if isinstance(noise, gtsam.noiseModel.Robust):
                f = gtsam.BetweenFactorPose3(f.keys()[0], f.keys()[1], f.measured(),
                                             noise.noise())
            out.add(f)
        return out

    # ------------------------------------------------------------------ resume

    def snapshot(self) -> dict[str, np.ndarray]:
        """The whole graph as arrays (for a run's resume file); :meth:`restore` reads it."""
        n, m = len(self._ids), len(self._edges)
        return {
            "version": np.array(_SNAPSHOT_VERSION, dtype=np.int64),
            "node_ids": np.asarray(self._ids, dtype=np.int64).reshape(n),
            "node_initial": np.asarray(self._initial, dtype=np.float64).reshape(n, 4, 4),
            "node_estimate": np.asarray(self._estimate, dtype=np.float64).reshape(n, 4, 4),
            "edge_nodes": np.asarray(self._edges, dtype=np.int64).reshape(m, 2),
            "edge_kind": np.asarray(self._kind, dtype=np.int8).reshape(m),
            "edge_measurement": np.asarray(self._measurement, dtype=np.float64).reshape(m, 4, 4),
            "edge_information": np.asarray(self._information,
                                           dtype=np.float64).reshape(m, 6, 6),
            "edge_state": np.asarray(self._state, dtype=np.int8).reshape(m),
            "edge_gate": np.asarray(self._gate, dtype=np.float64).reshape(m),
        }

    def restore(self, arrays: dict[str, np.ndarray]) -> None:
        """Replace the graph with one from :meth:`snapshot`."""
        missing = [k for k in self.snapshot() if k not in arrays]
        if missing:
            raise ValueError(f"pose graph snapshot: missing {', '.join(missing)}")
        version = int(np.asarray(arrays["version"]))
        if version != _SNAPSHOT_VERSION:
            raise ValueError(f"pose graph snapshot: version {version}, expected "
                             f"{_SNAPSHOT_VERSION}")
        ids = np.asarray(arrays["node_ids"], dtype=np.int64).reshape(-1)
        n = len(ids)
        m = len(np.asarray(arrays["edge_kind"]).reshape(-1))
        shapes = {"node_initial": (n, 4, 4), "node_estimate": (n, 4, 4),
                  "edge_nodes": (m, 2), "edge_measurement": (m, 4, 4),
                  "edge_information": (m, 6, 6), "edge_state": (m,), "edge_gate": (m,)}
        for key, shape in shapes.items():
            if np.asarray(arrays[key]).shape != shape:
                raise ValueError(f"pose graph snapshot: {key} has shape "
                                 f"{np.asarray(arrays[key]).shape}, expected {shape}")
        self._ids = [int(x) for x in ids]
        self._index = {nid: k for k, nid in enumerate(self._ids)}
        self._initial = [T.copy() for T in np.asarray(arrays["node_initial"], np.float64)]
        self._estimate = [T.copy() for T in np.asarray(arrays["node_estimate"], np.float64)]
        self._edges = [(int(a), int(b)) for a, b in np.asarray(arrays["edge_nodes"])]
        self._kind = [int(k) for k in np.asarray(arrays["edge_kind"]).reshape(-1)]
        self._measurement = [T.copy() for T in np.asarray(arrays["edge_measurement"],
                                                          np.float64)]
        self._information = [I.copy() for I in np.asarray(arrays["edge_information"],
                                                          np.float64)]
        self._state = [int(r) for r in np.asarray(arrays["edge_state"]).reshape(-1)]
        self._gate = [float(g) for g in np.asarray(arrays["edge_gate"]).reshape(-1)]
        self._into = {}
        for e, kind in enumerate(self._kind):
            if kind == ODOMETRY:
                self._track_odometry(e)


def correct_frames(odometry: np.ndarray, keyframe_frames, keyframe_poses: np.ndarray,
                   mode: Literal["anchor", "interpolate"] = "anchor") -> np.ndarray:
    """Every frame's corrected pose from the optimised keyframe poses.

    ``odometry``: (N, 4, 4) odometry world_from_cam of all frames; ``keyframe_frames``: the
    frame index of each keyframe (increasing); ``keyframe_poses``: (K, 4, 4) their optimised
    poses. ``anchor`` moves a frame with the last keyframe at or before it (frames before the
    first keyframe with the first), so it keeps its odometry motion from that keyframe;
    ``interpolate`` blends the poses that the keyframes before and after it give, by the
    share of the odometry path between them.
    """
    odo = np.asarray(odometry, dtype=np.float64)
    frames = np.asarray(keyframe_frames, dtype=np.int64).reshape(-1)
    opt = np.asarray(keyframe_poses, dtype=np.float64)
    if odo.ndim != 3 or odo.shape[1:] != (4, 4):
        raise ValueError(f"correct_frames: odometry must be N x 4 x 4, got {odo.shape}")
    if opt.shape != (len(frames), 4, 4) or len(frames) == 0:
        raise ValueError(f"correct_frames: {len(frames)} keyframe frames but keyframe poses "
                         f"of shape {opt.shape}")
    if np.any(np.diff(frames) <= 0) or frames[0] < 0 or frames[-1] >= len(odo):
        raise ValueError("correct_frames: keyframe frames must increase within the "
                         f"{len(odo)} frames")
    if mode not in ("anchor", "interpolate"):
        raise ValueError(f"correct_frames: mode={mode!r}: expected anchor or interpolate")
    # map_from_odom of each keyframe: the correction its frames are moved with.
    corr = opt @ invert(odo[frames])
    k = np.clip(np.searchsorted(frames, np.arange(len(odo)), side="right") - 1, 0, None)
    out = corr[k] @ odo
    if mode == "anchor" or len(frames) < 2:
        return out
    steps = np.linalg.norm(np.diff(odo[:, :3, 3], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(steps)])
    for a in range(len(frames) - 1):
        f0, f1 = frames[a], frames[a + 1]
        span = s[f1] - s[f0]
        for f in range(f0 + 1, f1):
            w = (s[f] - s[f0]) / span if span > 1e-9 else (f - f0) / (f1 - f0)
            A = corr[a] @ odo[f]
            B = corr[a + 1] @ odo[f]
            out[f] = _blend(A, B, w)
    return out


def _blend(A: np.ndarray, B: np.ndarray, w: float) -> np.ndarray:
    """The pose a share ``w`` of the way from A to B (rotation on the geodesic, translation
    on the straight line)."""
    R = A[:3, :3] @ rotation_from_axis_angle(w * axis_angle_from_rotation(A[:3, :3].T
                                                                          @ B[:3, :3]))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = (1.0 - w) * A[:3, 3] + w * B[:3, 3]
    return T


def _pose(T, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"pose graph: {what}: pose must be a finite 4 x 4 matrix, got shape "
                         f"{T.shape}")
    return T.copy()
