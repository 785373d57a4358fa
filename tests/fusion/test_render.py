"""The software rasteriser on scenes whose pictures are known."""

from __future__ import annotations

import numpy as np
from tsmap.core.geometry import make_pose
from tsmap.fusion import Mesh, render_mesh_png
from tsmap.fusion.render import render_mesh

BG = np.array([245, 245, 245])


def _quad(x0, x1, z0, z1, y, rgb) -> Mesh:
    """A horizontal rectangle at height y (y down) in the x-z plane."""
    v = np.array([[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    return Mesh(v, f, np.tile(np.array(rgb, np.uint8), (4, 1)))


def _concat(*meshes: Mesh) -> Mesh:
    off = np.cumsum([0] + [m.num_vertices for m in meshes[:-1]])
    return Mesh(np.concatenate([m.vertices for m in meshes]),
                np.concatenate([m.triangles + o for m, o in zip(meshes, off, strict=True)]),
                np.concatenate([m.colors for m in meshes]))


def test_top_view_coverage_and_zbuffer():
    # A 10 x 10 m floor (y = 2) in grey and a 2 x 2 m red roof above it (y = 0, nearer to a
    # viewer looking down +y), drawn after the floor and before it: the roof must win.
    floor = _quad(-5, 5, -5, 5, 2.0, [100, 100, 100])
    roof = _quad(-1, 1, -1, 1, 0.0, [255, 0, 0])
    for mesh in (_concat(floor, roof), _concat(roof, floor)):
        img = render_mesh(mesh, 200, 200, view="top")
        red = (img[..., 0] > 120) & (img[..., 1] < 60)
        # The floor spans 10 m over 200 px / 1.05: the roof covers (2/10.5*200)^2 px.
        expect = (2 / 10.5 * 200) ** 2
        assert abs(red.sum() - expect) / expect < 0.1
        ys, xs = np.nonzero(red)
        assert abs(xs.mean() - 99.5) < 2 and abs(ys.mean() - 99.5) < 2
        floor_px = (~red) & np.any(img != BG, axis=-1)
        assert abs(floor_px.sum() + red.sum() - (200 / 1.05) ** 2) / (200 / 1.05) ** 2 < 0.05


def test_top_view_orientation():
    # Forward (+z) is up in the image and +x right: a marker at (+4, +4) lands top right.
    floor = _quad(-5, 5, -5, 5, 2.0, [100, 100, 100])
    mark = _quad(3, 5, 3, 5, 1.0, [0, 0, 255])
    img = render_mesh(_concat(floor, mark), 100, 100, view="top")
    blue = (img[..., 2] > 120) & (img[..., 0] < 60)
    ys, xs = np.nonzero(blue)
    assert xs.mean() > 70 and ys.mean() < 30


def test_perspective_and_camera_pose(tmp_path):
    wall = Mesh(np.array([[-1, -1, 5], [1, -1, 5], [1, 1, 5], [-1, 1, 5]], np.float32),
                np.array([[0, 1, 2], [0, 2, 3]], np.int32),
                np.tile(np.array([0, 200, 0], np.uint8), (4, 1)))
    # Camera at the origin looking down +z: the 2 m wall at 5 m spans 2/5*f = 0.4*0.9*W px.
    img = render_mesh(wall, 160, 120, camera_pose=make_pose())
    green = (img[..., 1] > 100) & (img[..., 0] < 100)
    side = 0.4 * 0.9 * 160
    assert abs(green.sum() - side * side) / (side * side) < 0.1
    # Behind the camera: nothing drawn.
    behind = render_mesh(wall, 160, 120, camera_pose=make_pose(None, [0, 0, 10]))
    assert (behind == BG).all()
    path = render_mesh_png(wall, tmp_path / "shot.png", 160, 120, view="perspective")
    import cv2

    png = cv2.imread(str(path))
    assert png.shape == (120, 160, 3) and (png != BG[::-1]).any()
