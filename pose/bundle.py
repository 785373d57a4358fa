"""Stereo reprojection geometry for VO: motion-only refinement and windowed bundle adjustment.

Poses are ``cam_from_world`` 4x4 (the form projection wants). An observation of a 3D point is
its left pixel (u, v) and, where a stereo match exists, its right column u_R = u - d; the
right residual ties the translation to the metric baseline, so neither step drifts in scale.
Updates perturb a pose on the left: T <- exp(delta) T, delta = (rho, phi), p_c <- R(phi) p_c + rho.
"""

from __future__ import annotations

import numpy as np


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """Batch axis-angle (..., 3) -> rotation matrices (..., 3, 3)."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    safe = np.where(theta < 1e-12, 1.0, theta)
    k = w / safe[..., 0]
    kx = np.zeros(w.shape[:-1] + (3, 3))
    kx[..., 0, 1], kx[..., 0, 2] = -k[..., 2], k[..., 1]
    kx[..., 1, 0], kx[..., 1, 2] = k[..., 2], -k[..., 0]
    kx[..., 2, 0], kx[..., 2, 1] = -k[..., 1], k[..., 0]
    eye = np.broadcast_to(np.eye(3), kx.shape)
    R = eye + np.sin(theta) * kx + (1.0 - np.cos(theta)) * (kx @ kx)
    # Second-order series where the angle is tiny (k is meaningless there).
    small = theta[..., 0, 0] < 1e-12
    if np.any(small):
        wx = np.zeros(w.shape[:-1] + (3, 3))
        wx[..., 0, 1], wx[..., 0, 2] = -w[..., 2], w[..., 1]
        wx[..., 1, 0], wx[..., 1, 2] = w[..., 2], -w[..., 0]
        wx[..., 2, 0], wx[..., 2, 1] = -w[..., 1], w[..., 0]
        R = np.where(small[..., None, None], eye + wx, R)
    return R


def apply_delta(T: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """exp(delta) @ T for delta = (rho, phi) (translation first), T 4x4 or batch."""
    delta = np.asarray(delta, dtype=np.float64)
    R = _rodrigues(delta[..., 3:])
    out = np.array(T, dtype=np.float64, copy=True)
    out[..., :3, :3] = R @ out[..., :3, :3]
    out[..., :3, 3] = (R @ out[..., :3, 3][..., None])[..., 0] + delta[..., :3]
    return out


def project_stereo(pc: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                   baseline: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, u_right) of camera-frame points pc (N x 3)."""
    z = pc[:, 2]
    inv_z = 1.0 / z
    u = fx * pc[:, 0] * inv_z + cx
    v = fy * pc[:, 1] * inv_z + cy
    ur = u - fx * baseline * inv_z
    return u, v, ur


def _point_jacobians(pc: np.ndarray, fx: float, fy: float, baseline: float):
    """d(u, v, u_R)/d(p_c), each N x 3."""
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    iz = 1.0 / z
    iz2 = iz * iz
    zero = np.zeros_like(z)
    du = np.stack([fx * iz, zero, -fx * x * iz2], axis=1)
    dv = np.stack([zero, fy * iz, -fy * y * iz2], axis=1)
    dur = np.stack([fx * iz, zero, -fx * (x - baseline) * iz2], axis=1)
    return du, dv, dur


def _pose_jacobian(pc: np.ndarray, dp: np.ndarray) -> np.ndarray:
    """d(residual)/d(delta) = dp @ [I, -[p_c]x] for residual Jacobians dp (N x 3) -> N x 6."""
    # dp @ (-[p]x) = cross(p, dp) row-wise: (-[p]x)^T dp = [p]x dp = p x dp.
    return np.concatenate([dp, np.cross(pc, dp)], axis=1)


def stereo_errors(cam_from_world: np.ndarray, points_w: np.ndarray, uv: np.ndarray,
                  ur: np.ndarray, K: np.ndarray, baseline: float) -> np.ndarray:
    """Per-point reprojection error (px): max of left 2D error and right column error.

    Points behind the camera get +inf. ``ur`` is NaN where no right observation exists.
    """
    pc = points_w @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    err = np.full(len(pc), np.inf)
    front = pc[:, 2] > 1e-3
    if not np.any(front):
        return err
    u, v, urp = project_stereo(pc[front], K[0, 0], K[1, 1], K[0, 2], K[1, 2], baseline)
    e = np.hypot(u - uv[front, 0], v - uv[front, 1])
    er = np.abs(urp - ur[front])
    e = np.where(np.isfinite(er), np.maximum(e, er), e)
    err[front] = e
    return err


def refine_pose(cam_from_world: np.ndarray, points_w: np.ndarray, uv: np.ndarray,
                ur: np.ndarray, K: np.ndarray, baseline: float, iterations: int = 6,
                huber_px: float = 1.5) -> np.ndarray:
    """Motion-only Gauss-Newton with Huber weights on left and right reprojection residuals.

    ``ur`` is NaN for points without a right observation (those give left residuals only).
    Returns the refined cam_from_world.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    T = np.array(cam_from_world, dtype=np.float64, copy=True)
    stereo = np.isfinite(ur)
    for _ in range(iterations):
        pc = points_w @ T[:3, :3].T + T[:3, 3]
        front = pc[:, 2] > 1e-3
        if front.sum() < 6:
            break
        p, uvf, urf, st = pc[front], uv[front], ur[front], stereo[front]
        u, v, urp = project_stereo(p, fx, fy, cx, cy, baseline)
        du, dv, dur = _point_jacobians(p, fx, fy, baseline)
        r = np.concatenate([u - uvf[:, 0], v - uvf[:, 1], (urp - urf)[st]])
        J = np.concatenate([_pose_jacobian(p, du), _pose_jacobian(p, dv),
                            _pose_jacobian(p[st], dur[st])])
        a = np.abs(r)
        w = np.where(a <= huber_px, 1.0, huber_px / np.maximum(a, 1e-12))
        # einsum, not BLAS: OpenBLAS threads on these tiny products are far slower than no
        # threads on a busy machine (docs/experiments/stereo-vo.md).
        H = np.einsum("ni,nj->ij", J * w[:, None], J)
        g = np.einsum("ni,n->i", J, w * r)
        try:
            delta = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        T = apply_delta(T, delta)
        if np.linalg.norm(delta) < 1e-7:
            break
    return T


def _gemm_nt(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b.T for wide a (m x K), b (n x K), in K-chunks that keep OpenBLAS single-threaded.

    OpenBLAS threads a GEMM once m*n*K passes ~2.6e5; on a machine whose cores are busy those
    threads wait on each other and a 25 x 1800 x 25 product takes hundreds of times longer
    than on one thread (docs/experiments/stereo-vo.md). Chunks below the threshold never start
    threads.
    """
    m, k = a.shape
    n = b.shape[0]
    step = max(1, 200_000 // max(m * n, 1))
    out = np.zeros((m, n))
    for s in range(0, k, step):
        out += a[:, s:s + step] @ b[:, s:s + step].T
    return out


def _outer(w: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-row weighted outer products w_n a_n b_n^T -> N x i x j."""
    return (w[:, None] * a)[:, :, None] * b[:, None, :]


def _huber_weights(r: np.ndarray, k: float) -> np.ndarray:
    a = np.abs(r)
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-12))


def _huber_cost(r: np.ndarray, k: float) -> float:
    a = np.abs(r)
    return float(np.sum(np.where(a <= k, 0.5 * a * a, k * (a - 0.5 * k))))


def bundle_adjust_schur(cam_from_world: np.ndarray, n_fixed: int, points_w: np.ndarray,
                        obs_cam: np.ndarray, obs_pt: np.ndarray, obs_uv: np.ndarray,
                        obs_ur: np.ndarray, K: np.ndarray, baseline: float,
                        huber_px: float = 1.0, iterations: int = 5,
                        disparity_offset: float | None = None,
                        offset_prior: float = 0.0, offset_weight: float = 0.0
                        ) -> tuple[np.ndarray, np.ndarray, float | None]:
    """Windowed stereo bundle adjustment by Levenberg-Marquardt on the Schur complement.

    Optimises the poses ``cam_from_world[n_fixed:]`` (the first ``n_fixed`` fix the gauge) and
    all ``points_w``, minimising Huber-robust (threshold ``huber_px``, iteratively
    reweighted) left (u, v) and right (u_R) reprojection residuals of the observations:
    obs_cam[i] sees obs_pt[i] at obs_uv[i], right column obs_ur[i] or NaN. Points are
    eliminated (3x3 blocks), leaving a dense system over the window's few poses, cheap to
    solve. (scipy.optimize.least_squares with a sparse Jacobian was tried first: far slower per
    solve, and it stalled on perturbed windows; docs/experiments/stereo-vo.md.)

    With ``disparity_offset`` given (px), a global offset of the rectified pair is estimated
    too: the measured right column is modelled as u_R = u - fx b / z + offset. A constant
    disparity error of the calibration biases depth, and so the translation scale, more the
    farther a point is; with near and far points seen from several poses it is observable.
    ``offset_weight`` (1/px^2) ties it to ``offset_prior``. Returns (poses, points, offset).
    """
    poses = np.array(cam_from_world, dtype=np.float64, copy=True)
    pts = np.array(points_w, dtype=np.float64, copy=True)
    n_cam, n_pts, n_obs = len(poses), len(pts), len(obs_cam)
    n_free = n_cam - n_fixed
    est_off = disparity_offset is not None
    off = float(disparity_offset) if est_off else 0.0
    if n_free <= 0 or n_pts == 0 or n_obs == 0:
        return poses, pts, (off if est_off else None)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    st = np.isfinite(obs_ur)
    st_idx = np.flatnonzero(st)
    nc = 6 * n_free + (1 if est_off else 0)

    def residuals(P, X, o):
        pc = np.einsum("nij,nj->ni", P[obs_cam, :3, :3], X[obs_pt]) + P[obs_cam, :3, 3]
        pc[:, 2] = np.maximum(pc[:, 2], 1e-3)
        u, v, ur = project_stereo(pc, fx, fy, cx, cy, baseline)
        r = np.concatenate([u - obs_uv[:, 0], v - obs_uv[:, 1], ur[st] + o - obs_ur[st]])
        return r, pc

    def total_cost(r, o):
        c = _huber_cost(r, huber_px)
        if est_off and offset_weight > 0:
            c += 0.5 * offset_weight * (o - offset_prior) ** 2
        return c

    r, pc = residuals(poses, pts, off)
    cost = total_cost(r, off)
    lam = 1e-4
    # Observations come grouped by camera in the callers' order; sort to be sure.
    order = np.argsort(obs_cam, kind="stable")
    if np.any(order != np.arange(n_obs)):
        obs_cam, obs_pt = obs_cam[order], obs_pt[order]
        obs_uv, obs_ur = obs_uv[order], obs_ur[order]
        st = np.isfinite(obs_ur)
        st_idx = np.flatnonzero(st)
        r, pc = residuals(poses, pts, off)
    free_obs = obs_cam >= n_fixed
    blk = 6 * (obs_cam[free_obs] - n_fixed)
    for _ in range(iterations):
        du, dv, dur = _point_jacobians(pc, fx, fy, baseline)
        R_obs = poses[obs_cam, :3, :3]
        ru, rv, rr = r[:n_obs], r[n_obs:2 * n_obs], r[2 * n_obs:]
        wu, wv, wr_ = (_huber_weights(x, huber_px) for x in (ru, rv, rr))
        # Per-observation blocks (u and v rows align with observations, right rows with st_idx).
        Jcu, Jcv = _pose_jacobian(pc, du), _pose_jacobian(pc, dv)
        Jcr = _pose_jacobian(pc[st_idx], dur[st_idx])
        Jpu = np.einsum("ni,nij->nj", du, R_obs)
        Jpv = np.einsum("ni,nij->nj", dv, R_obs)
        Jpr = np.einsum("ni,nij->nj", dur[st_idx], R_obs[st_idx])
        Hcc = _outer(wu, Jcu, Jcu) + _outer(wv, Jcv, Jcv)
        Hcc[st_idx] += _outer(wr_, Jcr, Jcr)
        Hcp = _outer(wu, Jcu, Jpu) + _outer(wv, Jcv, Jpv)
        Hcp[st_idx] += _outer(wr_, Jcr, Jpr)
        Hpp = _outer(wu, Jpu, Jpu) + _outer(wv, Jpv, Jpv)
        Hpp[st_idx] += _outer(wr_, Jpr, Jpr)
        gco = (wu * ru)[:, None] * Jcu + (wv * rv)[:, None] * Jcv
        gco[st_idx] += (wr_ * rr)[:, None] * Jcr
        gpo = (wu * ru)[:, None] * Jpu + (wv * rv)[:, None] * Jpv
        gpo[st_idx] += (wr_ * rr)[:, None] * Jpr
        # Points: sum their observations (bincount per matrix entry is fast and exact).
        V = np.stack([np.bincount(obs_pt, Hpp[:, i, j], n_pts) for i in range(3)
                      for j in range(3)], axis=1).reshape(n_pts, 3, 3)
        gp = np.stack([np.bincount(obs_pt, gpo[:, i], n_pts) for i in range(3)], axis=1)
        # Reduced (camera + offset) system.
        A = np.zeros((nc, nc))
        gc = np.zeros(nc)
        for k in range(n_fixed, n_cam):
            m = obs_cam == k
            s0 = 6 * (k - n_fixed)
            A[s0:s0 + 6, s0:s0 + 6] = Hcc[m].sum(axis=0)
            gc[s0:s0 + 6] = gco[m].sum(axis=0)
        B = np.zeros((n_pts, nc, 3))
        fo = np.flatnonzero(free_obs)
        for j in range(6):
            B[obs_pt[fo], blk + j, :] = Hcp[fo, j, :]
        if est_off:
            # d(u_R)/d(offset) = 1 on right rows only.
            st_cam = obs_cam[st_idx]
            hoc = np.zeros(nc)
            for k in range(n_fixed, n_cam):
                m = st_cam == k
                s0 = 6 * (k - n_fixed)
                hoc[s0:s0 + 6] = (wr_[m, None] * Jcr[m]).sum(axis=0)
            A[-1, :] = hoc
            A[:, -1] = hoc
            A[-1, -1] = wr_.sum() + offset_weight
            gc[-1] = (wr_ * rr).sum() + offset_weight * (off - offset_prior)
            hop = wr_[:, None] * Jpr
            B[:, -1, :] = np.stack([np.bincount(obs_pt[st_idx], hop[:, i], n_pts)
                                    for i in range(3)], axis=1)
        Bf = B.transpose(1, 0, 2).reshape(nc, 3 * n_pts)
        converged = False
        while True:
            Ad = A + lam * np.diag(np.diag(A) + 1e-9)
            Vd = V + lam * (V * np.eye(3)) + 1e-9 * np.eye(3)
            try:
                Vinv = np.linalg.inv(Vd)
                BV = B @ Vinv  # batched 25x3 @ 3x3: faster than einsum here
                BVf = BV.transpose(1, 0, 2).reshape(nc, 3 * n_pts)
                S = Ad - _gemm_nt(BVf, Bf)
                rhs = -(gc - _gemm_nt(BVf, gp.reshape(1, -1))[:, 0])
                dxc = np.linalg.solve(S, rhs)
            except np.linalg.LinAlgError:
                lam *= 10.0
                if lam > 1e6:
                    return poses, pts, (off if est_off else None)
                continue
            dxp = -np.einsum("nij,nj->ni", Vinv, gp + np.einsum("nij,i->nj", B, dxc))
            new_poses = poses.copy()
            new_poses[n_fixed:] = apply_delta(poses[n_fixed:], dxc[:6 * n_free].reshape(n_free, 6))
            new_pts = pts + dxp
            new_off = off + (dxc[-1] if est_off else 0.0)
            r_new, pc_new = residuals(new_poses, new_pts, new_off)
            new_cost = total_cost(r_new, new_off)
            if new_cost < cost:
                poses, pts, off, r, pc = new_poses, new_pts, new_off, r_new, pc_new
                converged = (cost - new_cost) < 1e-6 * cost
                cost = new_cost
                lam = max(lam / 3.0, 1e-7)
                break
            lam *= 6.0
            if lam > 1e6:
                return poses, pts, (off if est_off else None)
        if converged:
            break
    return poses, pts, (off if est_off else None)
