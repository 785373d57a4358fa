"""The stereo pair's disparity offset, estimated from the depth the odometry registers.

Disparities short by a constant (KITTI raw's) make every depth too long, the more so the
farther, and the path too long. Registering against the map cannot see it (the map bends with
the same offset), so a frame 6-9 frames after the current first view is fitted to that view's
own surfels (on the map's shifted grids), motion and offset together, both from their pixels
away from disparity edges, where a matcher smears the near side over the far one, more so in
the farther view. Each view's median pair offset goes into a Cauchy mean; once two views put
it over ``disparity_offset_min_px`` from the configured value it is applied: the map moves
with it (each voxel keeps its points' mean derivative by the offset), the first frames are
registered again with it (:class:`FirstFrames`), and from then on the offset follows the
estimate.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from tsmap.core.geometry import make_pose, orthonormalize, rotation_from_axis_angle

from .config import KissIcpConfig
from .registration import RegisteringPart, downsample
from .surfels import Surfels, shifted_grids


def robust_mean(values, scale: float, iterations: int = 20) -> float:
    """The Cauchy M-estimate of a location (iteratively reweighted from the median): values
    many ``scale`` away from the bulk count little."""
    v = np.asarray(values, dtype=np.float64)
    m = float(np.median(v))
    for _ in range(iterations):
        w = 1.0 / (1.0 + ((v - m) / scale) ** 2)
        m_new = float(np.sum(w * v) / np.sum(w))
        if abs(m_new - m) < 1e-6:
            return m_new
        m = m_new
    return m


class FirstView(NamedTuple):
    """The first view of the offset pairs: an earlier frame's own points."""

    points: np.ndarray
    """Camera-frame points, the range window's far margin cut off."""
    offset: float
    """The disparity offset they are at."""
    world_from_cam: np.ndarray
    frame: int
    """Its number among the committed frames."""


class OffsetEstimate:
    """The running estimate of the offset: a Cauchy mean over the first views' pair offsets."""

    def __init__(self, config: KissIcpConfig) -> None:
        self.config = config
        self.value: float | None = None
        """The running estimate, applied or not (None before the first pair)."""
        self.applied = False
        """Whether the estimate has been applied (from then on it is followed)."""
        self._pairs: dict[int, list[float]] = {}  # first view's frame -> its pairs' offsets
        self._medians: dict[int, float] = {}
        self._continued: list[float] = []  # see continue_with

    def add_pair(self, offset: float, view: int) -> float | None:
        """Fold the offset of a pair with first view ``view`` into the running estimate;
        returns the estimate when it is to be applied (None while it is not: too few views,
        or too near the configured offset)."""
        c = self.config
        # One value per first view (the median of its pairs): its pairs share its errors.
        pairs = self._pairs.setdefault(view, [])
        pairs.append(offset)
        self._medians[view] = float(np.median(pairs))
        per_view = [*self._medians.values(), *self._continued]
        self.value = float(np.clip(robust_mean(per_view, c.disparity_offset_pair_sigma_px),
                                   c.disparity_offset_px - c.disparity_offset_max_px,
                                   c.disparity_offset_px + c.disparity_offset_max_px))
        if not self.applied:
            if (len(self._medians) < c.disparity_offset_min_views
                    or abs(self.value - c.disparity_offset_px) <= c.disparity_offset_min_px):
                return None
            self.applied = True
        return self.value

    def continue_with(self, offset_px: float) -> None:
        """Start from an offset applied before (a resumed run). It counts as the views that
        had it applied, so that one new pair, which can be far off, does not move it alone."""
        self.applied = True
        self._continued = [float(offset_px)] * self.config.disparity_offset_min_views


class PairFit(RegisteringPart):
    """The fit of a frame to the first view, its motion and the offset together."""

    def __post_init__(self) -> None:
        self.view: FirstView | None = None

    def due(self, frames_committed: int) -> bool:
        """Whether the frame registered now is far enough from the first view to pair with it."""
        return (self.view is not None
                and frames_committed - self.view.frame >= self.config.disparity_offset_min_gap)

    def remember_view(self, points_cam: np.ndarray, offset: float, world_from_cam: np.ndarray,
                      frame: int) -> None:
        """Make committed frame number ``frame`` the first view of the next pairs, once the
        current one has served ``disparity_offset_gap`` frames."""
        c, calib = self.config, self.noise.calib
        if self.view is not None and frame - self.view.frame < c.disparity_offset_gap:
            return
        # The range window cuts the noisy far points unevenly: near the cut only those that
        # noise brought nearer remain, which a larger offset would explain. The view keeps
        # the surfaces 3 sigma_z inside it (35 m on KITTI).
        margin = 3.0 * self.max_depth_m ** 2 * c.disparity_sigma_px / (calib.fx * calib.baseline_m)
        pts = points_cam[points_cam[:, 2] <= self.max_depth_m - margin]
        self.view = FirstView(pts, offset, world_from_cam.copy(), frame)

    # -- the pair fit ------------------------------------------------------------------------
    def fit(self, points_cam: np.ndarray, prev_from_cur: np.ndarray, base: float
            ) -> tuple[float, float, np.ndarray] | None:
        """The disparity offset that best fits this frame's points (at offset ``base``) to
        the first view.

        Both views' depths are taken with one common offset and fitted together with their
        relative motion: Gauss-Newton over 7 unknowns from ``prev_from_cur`` (first view from
        this frame), point-to-plane against the first view's own surfels, which move with the
        offset by their points' mean derivative, each residual under the stereo variance and
        the Cauchy kernel of the registration. The surfels are rebuilt at the new offset and
        the fit repeated while it moves by more than 0.02 px (their normals and voxels are
        those of the offset they were built at). Returns (offset px, its information 1/px^2
        with the motion marginalised, the refined prev_from_cur), or None when too few points
        pair up or the fit runs off (beyond ``disparity_offset_max_px``, a px from where a
        pass began, or moving the pair's motion by over 10 % + 0.1 m).
        """
        c = self.config
        source = downsample(np.ascontiguousarray(points_cam, dtype=np.float64).reshape(-1, 3),
                            self.voxel_size_m * c.source_voxel_factor)
        if len(source) < c.min_points:
            return None
        offset = base
        T = np.asarray(prev_from_cur, dtype=np.float64).copy()
        for _ in range(3):
            start = offset
            surf = self._view_surfels(start)
            if any(x.tree is None or len(x) < c.min_points // 4 for x in surf):
                return None
            found = self._fit_pass(source, base, surf, start, T)
            if found is None:
                return None
            offset, H, T = found
            if abs(offset - base) > 1.0:
                return None  # a px away from where the fit began: a fit that runs off
            if abs(offset - start) < 0.02:
                break
        c0 = np.asarray(prev_from_cur, dtype=np.float64)[:3, 3]
        if (abs(offset - c.disparity_offset_px) > c.disparity_offset_max_px
                or np.linalg.norm(T[:3, 3] - c0) > 0.1 * np.linalg.norm(c0) + 0.1):
            return None  # a fit that ran off: the view holds too little to fix the offset
        Hxx, Hxd = H[:6, :6], H[:6, 6]
        try:
            information = float(H[6, 6] - Hxd @ np.linalg.solve(Hxx + 1e-9 * np.eye(6), Hxd))
        except np.linalg.LinAlgError:
            return None
        return offset, max(information, 0.0), T

    def _view_surfels(self, offset: float) -> list[Surfels]:
        """The first view's own surfels (its camera frame) with its depths at ``offset``, one
        set per grid, shifted as the map's are: on one grid a pair's offset depends on where
        the voxel borders fall."""
        view = self.view
        pts = self.noise.rescaled(view.points, offset - view.offset)
        weights, noise6, _, _ = self.noise.statistics(pts, np.eye(3))
        grad = self.noise.offset_gradient(pts)
        c = self.config
        out = []
        for grid in shifted_grids(self.voxel_size_m, c.grids):
            grid.add(pts, weights, noise6, grad)
            out.append(grid.surfels(c.min_surfel_points, 1, c.max_planarity))
        return out

    def _fit_pass(self, source: np.ndarray, base: float, surfs: list[Surfels],
                  surf_offset: float, T: np.ndarray
                  ) -> tuple[float, np.ndarray, np.ndarray] | None:
        """One Gauss-Newton fit of (prev_from_cur, offset); ``source`` holds this frame's
        points at offset ``base``, ``surfs`` the first view's surfels (one set per grid) at
        ``surf_offset``. Returns (offset, the 7 x 7 information, prev_from_cur)."""
        from scipy.spatial import cKDTree

        c = self.config
        offset = surf_offset
        T = T.copy()
        trees = [(surf.tree, surf_offset) for surf in surfs]
        share = 1.0 / len(surfs)  # every grid gives each point one residual
        H = np.zeros((7, 7))
        for _ in range(c.max_iterations):
            pts = self.noise.rescaled(source, offset - base)
            grad = self.noise.offset_gradient(pts)
            along_per_m, lateral = self.noise.sigmas(pts)
            R, t = T[:3, :3], T[:3, 3]
            world = pts @ R.T + t
            ray = pts @ R.T
            H, g = np.zeros((7, 7)), np.zeros(7)
            for k, surf in enumerate(surfs):
                mean = surf.mean + surf.mean_grad * (offset - surf_offset)
                tree, tree_offset = trees[k]
                if abs(offset - tree_offset) > 0.05:
                    tree = cKDTree(mean)
                    trees[k] = (tree, offset)
                moved = Surfels(mean=mean, normal=surf.normal, variance=surf.variance, tree=tree)
                ok, j, n, r, var = self.registration.residuals(moved, world, ray, along_per_m,
                                                               lateral)
                if len(ok) < c.min_points // 4:
                    return None
                z = r / np.sqrt(var)
                w = share / (var * (1.0 + (z / c.robust_sigmas) ** 2))
                dr = (np.einsum("ni,ni->n", n, grad[ok] @ R.T)
                      - np.einsum("ni,ni->n", n, surf.mean_grad[j]))
                J = np.concatenate([n, np.cross(world[ok], n), dr[:, None]], axis=1)
                Jw = J * w[:, None]
                H += Jw.T @ J
                g += Jw.T @ r
            try:
                step = -np.linalg.solve(H + 1e-9 * np.eye(7), g)
            except np.linalg.LinAlgError:
                return None
            T = make_pose(rotation_from_axis_angle(step[3:6]), step[:3]) @ T
            T[:3, :3] = orthonormalize(T[:3, :3])
            offset += float(step[6])
            if abs(offset - surf_offset) > 0.5:
                # The surfels move by their linearised derivative: far from where they were
                # built, end the pass and let them be rebuilt here.
                break
            if np.linalg.norm(step) < c.convergence:
                break
        return offset, H, T


class FirstFrames:
    """The first frames' points, held to be registered again when the applied offset moves:
    the motion of those frames, measured with depths that were too long or too short, would
    otherwise stay in every later pose."""

    def __init__(self, count: int, replay_px: float) -> None:
        self.count = count
        self.replay_px = replay_px
        self.frames: list[tuple[np.ndarray, float, int | None]] | None = []
        """(points as given, the offset they are at, frame index) of each first frame; None
        once they are no longer held (they stay as they were registered)."""
        self.start = np.eye(4)
        """world_from_cam the first of them began at."""
        self.offset: float | None = None
        """The offset they were last registered again with (None: not yet)."""
        self.replaying = False
        self.revised: dict[int, np.ndarray] = {}
        """{frame index: world_from_cam} registered again, not yet taken."""

    def keep(self, points_cam: np.ndarray, offset: float, index: int | None,
             last_pose: np.ndarray) -> None:
        """Hold a frame just committed at ``last_pose``."""
        if self.frames is None:
            return
        if not self.frames:
            self.start = last_pose.copy()
        if len(self.frames) >= self.count:
            self.frames = None
            return
        self.frames.append((points_cam, offset, index))

    def due(self, offset: float) -> bool:
        """Whether the frames are to be registered again at the applied ``offset``."""
        return bool(self.frames) and (self.offset is None
                                      or abs(offset - self.offset) > self.replay_px)
