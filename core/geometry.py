"""Geometry every room needs: SE(3), disparity <-> depth, back-projection and projection.

Conventions: transforms are 4x4 float64 ``a_from_b`` (a point in b's frame maps to a's frame
as ``a_from_b @ p_b``); camera axes x right, y down, z forward; pixel (u, v) is the centre of
column u, row v.
"""

from __future__ import annotations

import numpy as np

# ---------------------------------------------------------------------------------- SE(3)


def make_pose(rotation: np.ndarray | None = None, translation=None) -> np.ndarray:
    """A 4x4 transform from a 3x3 rotation and a 3-vector translation (identity by default)."""
    T = np.eye(4, dtype=np.float64)
    if rotation is not None:
        T[:3, :3] = rotation
    if translation is not None:
        T[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a batch ...x4x4), exact for orthonormal rotations."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def compose(*transforms: np.ndarray) -> np.ndarray:
    """``compose(a_from_b, b_from_c, ...)`` = a_from_b @ b_from_c @ ..."""
    out = np.eye(4, dtype=np.float64)
    for T in transforms:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def relative_pose(world_from_a: np.ndarray, world_from_b: np.ndarray) -> np.ndarray:
    """a_from_b = inv(world_from_a) @ world_from_b.

    With a = the current camera and b = the previous one this is ``cur_from_prev``.
    """
    return invert(world_from_a) @ np.asarray(world_from_b, dtype=np.float64)


def rotation_angle(T_or_R: np.ndarray) -> float:
    """Rotation angle in radians of a transform or rotation matrix (0..pi)."""
    R = np.asarray(T_or_R, dtype=np.float64)[:3, :3]
    cos = (np.trace(R) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def translation_norm(T: np.ndarray) -> float:
    """Euclidean length of a transform's translation."""
    return float(np.linalg.norm(np.asarray(T, dtype=np.float64)[:3, 3]))


def rotation_from_axis_angle(axis_angle) -> np.ndarray:
    """Rodrigues' formula: 3x3 rotation from an axis-angle 3-vector (radians)."""
    w = np.asarray(axis_angle, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(theta) * Kx + (1.0 - np.cos(theta)) * (Kx @ Kx)


def axis_angle_from_rotation(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotation_from_axis_angle` (robust near 0 and pi)."""
    R = np.asarray(R, dtype=np.float64)[:3, :3]
    theta = rotation_angle(R)
    if theta < 1e-9:
        return np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    if np.pi - theta < 1e-6:
        # Near pi the antisymmetric part vanishes; take the axis from R + I.
        M = (R + np.eye(3)) / 2.0
        axis = M[np.argmax(np.diag(M))]
        axis = axis / np.linalg.norm(axis)
        return axis * theta
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return w * (theta / (2.0 * np.sin(theta)))


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (qx, qy, qz, qw) with qw >= 0 from a rotation matrix."""
    R = np.asarray(R, dtype=np.float64)[:3, :3]
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2.0
        q = np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s,
                      (R[1, 0] - R[0, 1]) / s, 0.25 * s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k]) * 2.0
        q = np.zeros(4)
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
        q[3] = (R[k, j] - R[j, k]) / s
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def rotation_from_quaternion(q) -> np.ndarray:
    """3x3 rotation from a quaternion (qx, qy, qz, qw); normalises the input."""
    x, y, z, w = np.asarray(q, dtype=np.float64).reshape(4) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD), for matrices read from text files."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64)[:3, :3])
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def path_length(world_from_cam: np.ndarray) -> float:
    """Length of the path through the camera centres of a trajectory (N x 4 x 4)."""
    T = np.asarray(world_from_cam, dtype=np.float64)
    if len(T) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1).sum())


# ------------------------------------------------------------------- disparity <-> depth


def disparity_to_depth(disparity: np.ndarray, fx: float, baseline_m: float,
                       min_disparity: float = 1e-3) -> np.ndarray:
    """depth = fx * baseline / disparity; 0 where disparity <= min_disparity (unknown)."""
    d = np.asarray(disparity, dtype=np.float32)
    out = np.zeros_like(d)
    ok = d > min_disparity
    out[ok] = np.float32(fx * baseline_m) / d[ok]
    return out


def with_disparity_offset(depth, offset_px: float, fx: float, baseline_m: float):
    """The DepthFrame ``depth`` with ``offset_px`` more added to its valid disparities.

    A rectified pair whose disparities all come out short by a constant (KITTI raw: ~0.45
    px) makes every depth too long, the more so the farther it is. Pixels whose corrected
    disparity is not positive become invalid. Returns ``depth`` itself when there is nothing
    to add (or no depth); the result records the total offset in ``disparity_offset_px``.
    """
    import dataclasses

    if not offset_px or depth is None:
        return depth
    disp = np.asarray(depth.disparity, dtype=np.float32) + np.float32(offset_px)
    valid = np.asarray(depth.valid) & (disp > 1e-3)
    disp = np.where(valid, disp, 0.0).astype(np.float32)
    conf = depth.confidence
    if conf is not None:
        conf = np.where(valid, conf, 0.0).astype(np.float32)
    return dataclasses.replace(
        depth, disparity=disp, depth_m=disparity_to_depth(disp, fx, baseline_m), valid=valid,
        confidence=conf, disparity_offset_px=float(depth.disparity_offset_px) + float(offset_px))


def depth_to_disparity(depth_m: np.ndarray, fx: float, baseline_m: float) -> np.ndarray:
    """disparity = fx * baseline / depth; 0 where depth <= 0 (unknown)."""
    z = np.asarray(depth_m, dtype=np.float32)
    out = np.zeros_like(z)
    ok = z > 0
    out[ok] = np.float32(fx * baseline_m) / z[ok]
    return out


def resize_disparity(disparity: np.ndarray, width: int, height: int,
                     interpolation: str = "nearest") -> np.ndarray:
    """Resize a disparity map and scale its values by the horizontal factor.

    Disparity is a horizontal pixel distance, so only width/old_width scales the values.
    ``nearest`` keeps sparse maps sparse (zeros stay unknown); ``linear`` suits dense maps.
    """
    import cv2

    d = np.asarray(disparity, dtype=np.float32)
    sx = width / d.shape[1]
    interp = cv2.INTER_NEAREST if interpolation == "nearest" else cv2.INTER_LINEAR
    return cv2.resize(d, (int(width), int(height)), interpolation=interp) * np.float32(sx)


# ------------------------------------------------------------- projection / back-projection


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) float64 arrays of shape HxW holding each pixel's column and row."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return u, v


def backproject(depth_m: np.ndarray, K: np.ndarray, valid: np.ndarray | None = None,
                max_depth: float | None = None, min_depth: float = 0.0,
                stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame 3D points of the valid pixels of a depth map.

    Returns ``(points Nx3 float64, mask HxW bool)``: a pixel is used when depth > min_depth,
    finite, below ``max_depth`` (when given), inside ``valid`` (when given), and on the
    ``stride`` grid. Points are in the order of ``np.nonzero(mask)``.
    """
    z = np.asarray(depth_m, dtype=np.float64)
    mask = np.isfinite(z) & (z > min_depth)
    if max_depth is not None:
        mask &= z <= max_depth
    if valid is not None:
        mask &= np.asarray(valid, dtype=bool)
    if stride > 1:
        keep = np.zeros_like(mask)
        keep[::stride, ::stride] = True
        mask &= keep
    vs, us = np.nonzero(mask)
    zs = z[vs, us]
    K = np.asarray(K, dtype=np.float64)
    x = (us - K[0, 2]) * zs / K[0, 0]
    y = (vs - K[1, 2]) * zs / K[1, 1]
    return np.stack([x, y, zs], axis=1), mask


def project(points_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of camera-frame points: returns ``(uv Nx2, depth N)``; depth <= 0 is behind."""
    P = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    K = np.asarray(K, dtype=np.float64)
    z = P[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * P[:, 0] / z + K[0, 2]
        v = K[1, 1] * P[:, 1] / z + K[1, 2]
    return np.stack([u, v], axis=1), z


def transform_points(a_from_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to Nx3 points."""
    T = np.asarray(a_from_b, dtype=np.float64)
    P = np.asarray(points_b, dtype=np.float64).reshape(-1, 3)
    return P @ T[:3, :3].T + T[:3, 3]


# ----------------------------------------------------------------------------- voxels


def pack_voxel_keys(cells: np.ndarray) -> np.ndarray:
    """One int64 per integer voxel coordinate triple (each within +-2^20), for set
    operations and sorting: 21 bits per axis, x highest."""
    c = np.asarray(cells).astype(np.int64) + (1 << 20)
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One packed key per point: the voxel of side ``voxel_size`` (grid at the origin) it
    lies in."""
    cells = np.floor(np.asarray(points, np.float64) / float(voxel_size)).astype(np.int64)
    return pack_voxel_keys(cells)
