"""What StereoVO carries from one frame to the next: its keyframes, tracks and landmarks, the
invariants they keep, and their form as plain arrays for a run's resume file."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Keyframe:
    """A keyframe of the local map: its pose and what it observed."""

    index: int
    """Frame index."""
    cam_from_world: np.ndarray
    """4x4 pose (updated by bundle adjustment)."""
    landmarks: np.ndarray
    """Landmark ids observed (int64)."""
    uv: np.ndarray
    """Left pixel of each observation (N x 2)."""
    ur: np.ndarray
    """Right column of each observation, NaN without a stereo match (N)."""


class VOStateError(RuntimeError):
    """The VO state broke one of its invariants (a bug in StereoVO, never bad input)."""


@dataclass
class VOState:
    """Everything StereoVO carries from one frame to the next.

    Invariants (``check_state``, run by StereoVO after every kind of update):
    - ``track_uv`` and ``track_lm`` have one row per track; track landmark ids are unique
      and index ``points``.
    - ``points`` is a finite M x 3 table; landmark ids are row numbers of it, so any step
      that compacts or replaces it remaps every id held anywhere in the state.
    - ``keyframes`` is non-empty and at most the window long; each keyframe has one
      ``uv``/``ur`` row per landmark id, ids unique and valid for ``points``.
    - When the current frame is the newest keyframe, every track is one of its observations
      at the same pixel (the tracks are what the keyframe saw, minus culled ones).
    """

    index: int
    """Index of the frame whose image the tracks live in."""
    cam_from_world: np.ndarray
    """Pose of that frame."""
    image: np.ndarray
    """Its left grey image (what the next frame is tracked from)."""
    track_uv: np.ndarray
    """Tracked corners in that frame (N x 2 float32)."""
    track_lm: np.ndarray
    """The landmark id of each track (N int64)."""
    points: np.ndarray
    """Landmark positions in the world (M x 3), indexed by landmark id."""
    keyframes: list[Keyframe] = field(default_factory=list)
    """The local window, oldest first."""
    keyframe_tracks: int = 0
    """Tracks at the last keyframe (for the track-ratio keyframe rule)."""
    since_keyframe: int = 0
    """Frames since the last keyframe."""
    valid_run: int = 0
    """Consecutive valid frames (the prior is trusted after two)."""


def check_state(st: VOState, window: int) -> str:
    """The first invariant of ``st`` that does not hold ('' when all hold; see VOState)."""
    n_pts = len(st.points)
    if st.points.ndim != 2 or st.points.shape[1] != 3:
        return f"points has shape {st.points.shape}, expected M x 3"
    if not np.all(np.isfinite(st.points)):
        return "points holds non-finite positions"
    problem = _check_ids(st.track_lm, n_pts, "track_lm")
    if problem:
        return problem
    if st.track_uv.shape != (len(st.track_lm), 2):
        return (f"track_uv has shape {st.track_uv.shape} for {len(st.track_lm)} track "
                "landmarks")
    if not st.keyframes:
        return "no keyframe"
    if len(st.keyframes) > max(window, 1):
        return f"{len(st.keyframes)} keyframes in a window of {max(window, 1)}"
    for kf in st.keyframes:
        what = f"keyframe {kf.index} landmarks"
        problem = _check_ids(kf.landmarks, n_pts, what)
        if problem:
            return problem
        if kf.uv.shape != (len(kf.landmarks), 2) or kf.ur.shape != (len(kf.landmarks),):
            return (f"keyframe {kf.index}: uv {kf.uv.shape} / ur {kf.ur.shape} for "
                    f"{len(kf.landmarks)} landmarks")
    newest = st.keyframes[-1]
    if newest.index == st.index and len(st.track_lm):
        order = np.argsort(newest.landmarks, kind="stable")
        ids = newest.landmarks[order]
        pos = np.searchsorted(ids, st.track_lm)
        seen = pos < len(ids)
        seen[seen] = ids[pos[seen]] == st.track_lm[seen]
        if not np.all(seen):
            return (f"{int((~seen).sum())} tracks are not observations of the current "
                    f"keyframe {newest.index}")
        if not np.allclose(newest.uv[order[pos]], st.track_uv, atol=1e-3):
            return f"tracks disagree with the pixels of keyframe {newest.index}"
    return ""


def _check_ids(ids: np.ndarray, n_points: int, what: str) -> str:
    if ids.ndim != 1 or ids.dtype.kind not in "iu":
        return f"{what}: expected a 1-D integer array, got {ids.dtype} {ids.shape}"
    if len(ids) == 0:
        return ""
    lo, hi = int(ids.min()), int(ids.max())
    if lo < 0 or hi >= n_points:
        return f"{what}: ids {lo}..{hi} outside the {n_points} landmarks"
    marks = np.zeros(n_points, bool)  # a table of marks: far cheaper than np.unique here
    marks[ids] = True
    if int(np.count_nonzero(marks)) != len(ids):
        return f"{what}: repeated landmark ids"
    return ""


def state_arrays(st: VOState) -> dict[str, np.ndarray]:
    """``st`` as plain arrays (copies); :func:`state_from_arrays` reads them back."""
    out = {
        "state.ints": np.array([st.index, st.keyframe_tracks, st.since_keyframe,
                                st.valid_run], dtype=np.int64),
        "state.cam_from_world": st.cam_from_world.copy(),
        "state.image": np.asarray(st.image).copy(),
        "state.track_uv": st.track_uv.copy(), "state.track_lm": st.track_lm.copy(),
        "state.points": st.points.copy(),
        "state.keyframes": np.array(len(st.keyframes)),
    }
    for i, kf in enumerate(st.keyframes):
        out.update({f"kf{i}.index": np.array(kf.index),
                    f"kf{i}.cam_from_world": kf.cam_from_world.copy(),
                    f"kf{i}.landmarks": kf.landmarks.copy(), f"kf{i}.uv": kf.uv.copy(),
                    f"kf{i}.ur": kf.ur.copy()})
    return out


def state_from_arrays(a: dict[str, np.ndarray]) -> VOState | None:
    """The VOState :func:`state_arrays` wrote (None when the arrays hold none)."""
    if "state.ints" not in a:
        return None
    index, kf_tracks, since_kf, valid_run = (int(v) for v in a["state.ints"])
    keyframes = [Keyframe(int(a[f"kf{i}.index"]), np.array(a[f"kf{i}.cam_from_world"]),
                          np.array(a[f"kf{i}.landmarks"]), np.array(a[f"kf{i}.uv"]),
                          np.array(a[f"kf{i}.ur"]))
                 for i in range(int(a["state.keyframes"]))]
    return VOState(index=index, cam_from_world=np.array(a["state.cam_from_world"]),
                   image=np.array(a["state.image"]), track_uv=np.array(a["state.track_uv"]),
                   track_lm=np.array(a["state.track_lm"]), points=np.array(a["state.points"]),
                   keyframes=keyframes, keyframe_tracks=kf_tracks, since_keyframe=since_kf,
                   valid_run=valid_run)
