"""StereoVO's state through long random drives: its invariants hold after every update.

The image front-end (corner detection, KLT, stereo matching) is replaced by a point world: a
street of 3D points seen by a moving rectified pair, where "tracking" a corner means finding
the landmark it was registered for and projecting it into the next view (with noise, lost
tracks, gross outliers, blank frames). Everything else is StereoVO's own code: PnP, the
stereo refinement, keyframes, the windowed bundle adjustment, culling, compaction and
re-initialisation. That makes a drive of hundreds of frames cost a second or two, so many
seeds with dropped and duplicated frames fit in the suite; the checks below are written
from the invariants' definition, independently of ``vo_state.check_state``.
"""

from __future__ import annotations

import numpy as np
import pytest
from tsmap.core.geometry import invert, make_pose, rotation_from_axis_angle
from tsmap.core.types import StereoCalib, StereoFrame
from tsmap.pose import bundle, features, vo_state
from tsmap.pose.stereo_vo import StereoVO, StereoVOConfig

CALIB = StereoCalib(fx=360.0, fy=360.0, cx=310.0, cy=94.0, baseline_m=0.54, width=620,
                    height=188)
SEEDS = list(range(8))
FRAMES = 300
# World density, track loss and buckets chosen so a drive creates ~20,000 landmarks between
# re-initialisations (what a 300-frame street drive did when the compaction bug struck) in a
# few seconds: ~250 tracks a frame, a tenth lost each frame.
POINTS_PER_M = 120
TRACK_LOSS = 0.10
CELL_PX = 24
PER_CELL = 4


class PointWorld:
    """The front-end functions of ``tsmap.pose.features`` over a known street of points.

    Images are integer keys; each key has a camera pose. A corner returned by detection or
    tracking is registered as (key, u, v) -> landmark, which is how a later call on that
    pixel knows what it looks at.
    """

    def __init__(self, seed: int, length_m: float):
        self.rng = np.random.default_rng(seed)
        n = int(POINTS_PER_M * (length_m + 80))
        side = self.rng.choice([-1.0, 1.0], n)
        wall = self.rng.random(n) < 0.7
        x = np.where(wall, side * self.rng.uniform(4.0, 9.0, n), self.rng.uniform(-4, 4, n))
        y = np.where(wall, self.rng.uniform(-4.0, 1.6, n), 1.6)
        z = self.rng.uniform(-20.0, length_m + 60.0, n)
        self.points = np.stack([x, y, z], 1)
        self.cam_from_world: dict[int, np.ndarray] = {}
        self.blank: set[int] = set()
        self._seen: dict[tuple[int, float, float], int] = {}
        self._proj: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    # ------------------------------------------------------------- world side
    def add_view(self, key: int, world_from_cam: np.ndarray, blank: bool) -> None:
        self.cam_from_world[key] = invert(world_from_cam)
        if blank:
            self.blank.add(key)
        for old in [k for k in self._proj if k < key - 12]:
            del self._proj[old]
        if len(self._seen) > 400_000:
            self._seen = {k: v for k, v in self._seen.items() if k[0] >= key - 12}

    def _projection(self, key: int):
        if key not in self._proj:
            T = self.cam_from_world[key]
            pc = self.points @ T[:3, :3].T + T[:3, 3]
            z = pc[:, 2]
            zs = np.where(z > 0.1, z, 1.0)
            uv = np.stack([CALIB.fx * pc[:, 0] / zs + CALIB.cx,
                           CALIB.fy * pc[:, 1] / zs + CALIB.cy], 1)
            vis = ((z > 1.0) & (z < 70.0) & (uv[:, 0] >= 14) & (uv[:, 0] <= CALIB.width - 15)
                   & (uv[:, 1] >= 14) & (uv[:, 1] <= CALIB.height - 15))
            if key in self.blank:
                vis[:] = False
            self._proj[key] = (uv, vis, z)
        return self._proj[key]

    def _register(self, key: int, uv: np.ndarray, ids: np.ndarray) -> None:
        for (u, v), i in zip(uv.astype(np.float32), ids, strict=True):
            self._seen[(key, float(u), float(v))] = int(i)

    def _lookup(self, key: int, uv: np.ndarray) -> np.ndarray:
        p = np.asarray(uv, np.float32)
        return np.array([self._seen.get((key, float(u), float(v)), -1) for u, v in p],
                        np.int64)

    # ------------------------------------------------------------- front-end side
    def to_gray(self, image):
        return int(image)

    def detect_bucketed(self, gray, existing, cell, per_cell, quality=0.01, min_distance=8,
                        border=12, block_size=3, half_resolution=False):
        uv, vis, _ = self._projection(gray)
        ids = np.flatnonzero(vis)
        ids = ids[self.rng.permutation(len(ids))]  # corner strength order
        pix = uv[ids] + self.rng.normal(0.0, 0.2, (len(ids), 2))
        gw = (CALIB.width + cell - 1) // cell
        gh = (CALIB.height + cell - 1) // cell
        room = np.full(gw * gh, per_cell)
        e = np.asarray(existing, np.float64).reshape(-1, 2)
        if len(e):
            np.subtract.at(room, (e[:, 1] // cell).astype(int).clip(0, gh - 1) * gw
                           + (e[:, 0] // cell).astype(int).clip(0, gw - 1), 1)
        cells = ((pix[:, 1] // cell).astype(int).clip(0, gh - 1) * gw
                 + (pix[:, 0] // cell).astype(int).clip(0, gw - 1))
        keep = np.zeros(len(ids), bool)
        for j in range(len(ids)):
            if room[cells[j]] > 0:
                room[cells[j]] -= 1
                keep[j] = True
        out = pix[keep].astype(np.float32)
        self._register(gray, out, ids[keep])
        return out

    def track_klt(self, prev, cur, points, guess=None, win=21, levels=3, fb_max=1.0,
                  iters=30, back_check=None):
        n = len(points)
        ids = self._lookup(prev, points)
        uv, vis, _ = self._projection(cur)
        out = np.asarray(points if guess is None else guess, np.float32).copy()
        ok = (ids >= 0) & (self.rng.random(n) > TRACK_LOSS)
        ok[ok] = vis[ids[ok]]
        out[ok] = uv[ids[ok]] + self.rng.normal(0.0, 0.2, (int(ok.sum()), 2))
        wild = ok & (self.rng.random(n) < 0.02)  # KLT locked onto the wrong patch
        out[wild] += self.rng.uniform(-15.0, 15.0, (int(wild.sum()), 2))
        self._register(cur, out[ok], ids[ok])
        return out, ok

    def stereo_match(self, left, right, points, width, guess_disparity=None, win=21,
                     levels=3, min_disparity=1.0, max_disparity=250.0, max_vertical=1.0,
                     lr_max=0.7, iters=30, back_check=None):
        n = len(points)
        ids = self._lookup(left, points)
        _, vis, z = self._projection(left)
        d = np.full(n, np.nan, np.float32)
        ok = (ids >= 0) & (self.rng.random(n) > 0.1)
        ok[ok] = vis[ids[ok]]
        d[ok] = CALIB.fx * CALIB.baseline_m / z[ids[ok]] + self.rng.normal(0.0, 0.1,
                                                                            int(ok.sum()))
        wild = ok & (self.rng.random(n) < 0.01)
        d[wild] += self.rng.uniform(-4.0, 4.0, int(wild.sum()))
        pts = np.asarray(points, np.float32).reshape(-1, 2)
        bad = (d < min_disparity) | (d > max_disparity) | (pts[:, 0] - d < 0)
        d[bad] = np.nan
        return d


def _trajectory(t: float) -> np.ndarray:
    """world_from_cam at trajectory time t (frames): forward ~1 m/frame with a gentle weave."""
    yaw = 0.06 * np.sin(t / 35.0)
    x = 0.8 * np.sin(t / 50.0)
    z = 1.0 * t + 3.0 * np.sin(t / 90.0)
    return make_pose(rotation_from_axis_angle([0.0, yaw, 0.0]), [x, 0.0, z])


def _structure_problems(st, window: int) -> list[str]:
    """Structural invariants of a VOState, from their definition."""
    out = []
    n = len(st.points)

    def ids_ok(ids, what):
        if len(ids) and (ids.min() < 0 or ids.max() >= n):
            out.append(f"{what}: ids {ids.min()}..{ids.max()} for {n} landmarks")
        if len(set(ids.tolist())) != len(ids):
            out.append(f"{what}: repeated ids")

    ids_ok(st.track_lm, "tracks")
    if st.track_uv.shape != (len(st.track_lm), 2):
        out.append(f"track_uv {st.track_uv.shape} for {len(st.track_lm)} tracks")
    if not np.isfinite(st.points).all():
        out.append("non-finite landmark")
    if not 1 <= len(st.keyframes) <= window:
        out.append(f"{len(st.keyframes)} keyframes, window {window}")
    for kf in st.keyframes:
        ids_ok(kf.landmarks, f"keyframe {kf.index}")
        if len(kf.uv) != len(kf.landmarks) or len(kf.ur) != len(kf.landmarks):
            out.append(f"keyframe {kf.index}: {len(kf.uv)} uv, {len(kf.ur)} ur, "
                       f"{len(kf.landmarks)} landmarks")
    return out


def _geometry_problems(st, cfg: StereoVOConfig) -> list[str]:
    """Tracks and keyframe observations must look at the landmarks their ids name."""
    out = []
    if _structure_problems(st, cfg.ba_window):
        return out  # indices unusable; the structural report says why
    if st.valid_run > 0 and len(st.track_lm):
        # An accepted frame keeps only tracks its (adjusted) pose explains: after refinement
        # within inlier_px, after a bundle adjustment within 2 * inlier_px.
        err = bundle.stereo_errors(st.cam_from_world, st.points[st.track_lm],
                                   st.track_uv.astype(np.float64),
                                   np.full(len(st.track_lm), np.nan), CALIB.K, CALIB.baseline_m)
        if err.max() > 2.0 * cfg.inlier_px + 1e-6:
            out.append(f"track reprojection error up to {err.max():.1f} px")
    for kf in st.keyframes:
        if len(kf.landmarks) < 20:
            continue
        err = bundle.stereo_errors(kf.cam_from_world, st.points[kf.landmarks], kf.uv,
                                   np.full(len(kf.landmarks), np.nan), CALIB.K,
                                   CALIB.baseline_m)
        # Culled outliers stay observations of their keyframe: a robust statistic.
        if np.median(err) > 2.0:
            out.append(f"keyframe {kf.index}: median observation error {np.median(err):.1f} px")
    return out


def _drive(seed: int, monkeypatch, frames: int = FRAMES, on_update=None) -> dict:
    """Run StereoVO through a random drive; returns counts of what happened."""
    world = PointWorld(seed, length_m=frames * 1.15 + 20)
    for name in ("to_gray", "detect_bucketed", "track_klt", "stereo_match"):
        monkeypatch.setattr(features, name, getattr(world, name))
    rng = np.random.default_rng(1000 + seed)
    cfg = StereoVOConfig(cell_px=CELL_PX, per_cell=PER_CELL, min_distance_px=4)
    vo = StereoVO(cfg)
    t, index = 0.0, 0
    events = dict(dropped=0, duplicated=0, repeated=0, blank=0, updates=0)
    last = None
    for _ in range(frames):
        r = rng.random()
        if r < 0.04:  # dropped frames: the camera moved on by several frames
            skip = 1 if rng.random() < 0.75 else int(rng.integers(2, 5))
            t += skip
            index += skip
            events["dropped"] += 1
        elif r < 0.08 and last is not None:  # the same image again under a new index
            events["duplicated"] += 1
        else:
            t += float(rng.uniform(0.8, 1.2))
        index += 1
        blank = rng.random() < 0.02
        events["blank"] += blank
        world.add_view(index, _trajectory(t), blank)
        frame = StereoFrame(index=index, timestamp_s=0.1 * index, left=np.array(index),
                            right=np.array(index), calib=CALIB)
        est = vo.update(frame, None)
        events["updates"] += 1
        problems = _structure_problems(vo.state, cfg.ba_window)
        problems += _geometry_problems(vo.state, cfg)
        assert not problems, f"seed {seed}, frame {index}: {problems}"
        if rng.random() < 0.03:  # the same frame handed over twice: the pose stands
            again = vo.update(frame, None)
            np.testing.assert_array_equal(again.world_from_cam, est.world_from_cam)
            events["repeated"] += 1
        last = frame
        if on_update is not None:
            on_update(vo)
    events.update(vo.stats)
    events["landmarks"] = len(vo.state.points)
    return events


@pytest.mark.parametrize("seed", [s if s < 3 else pytest.param(s, marks=pytest.mark.slow)
                                  for s in SEEDS])
def test_random_drives_keep_the_state_consistent(seed, monkeypatch):
    ev = _drive(seed, monkeypatch)
    assert ev["updates"] == FRAMES
    # The drive went through every kind of update, not only the easy path.
    assert ev["keyframes"] > 60 and ev["bundle_adjustments"] > 50
    assert ev["dropped"] > 0 and ev["duplicated"] > 0 and ev["blank"] > 0
    assert ev["invalid"] > 0
    # Compaction keeps the landmark table at the size of the window, not of the drive: at
    # most a full image of corners per keyframe.
    cells = -(-CALIB.width // CELL_PX) * -(-CALIB.height // CELL_PX)
    assert ev["landmarks"] <= StereoVOConfig().ba_window * cells * PER_CELL


def test_every_update_step_is_checked_and_holds(monkeypatch):
    """Each kind of update runs the state check, and the state passes at each of them."""
    steps: dict[str, int] = {}
    real = StereoVO._checked

    def checked(self, step, index):
        steps[step] = steps.get(step, 0) + 1
        problems = _structure_problems(self.state, self.config.ba_window)
        assert not problems, f"after {step} at frame {index}: {problems}"
        real(self, step, index)

    monkeypatch.setattr(StereoVO, "_checked", checked)
    _drive(2, monkeypatch, frames=200)  # a seed whose drive re-initialises
    assert set(steps) == {"initialisation", "tracking", "new landmarks", "window adjustment",
                          "culling", "compaction", "re-initialisation"}, steps


def test_the_check_names_a_broken_state():
    """check_state reports an out-of-range track id and tracks that left their keyframe."""
    st = vo_state.VOState(index=3, cam_from_world=np.eye(4), image=None,
                           track_uv=np.zeros((2, 2), np.float32),
                           track_lm=np.array([0, 5]), points=np.zeros((4, 3)))
    st.keyframes = [vo_state.Keyframe(3, np.eye(4), np.array([0, 1]), np.zeros((2, 2)),
                                       np.zeros(2))]
    assert "ids 0..5 outside the 4 landmarks" in vo_state.check_state(st, 5)
    st.track_lm = np.array([0, 2])
    assert "1 tracks are not observations of the current keyframe 3" in (
        vo_state.check_state(st, 5))
    st.track_lm = np.array([0, 1])
    assert vo_state.check_state(st, 5) == ""
    st.track_uv = np.ones((2, 2), np.float32)
    assert "disagree with the pixels" in vo_state.check_state(st, 5)
