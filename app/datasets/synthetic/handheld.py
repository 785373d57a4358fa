"""The handheld world: smooth 6-DoF motion through a furnished room, with a floating box and a
bouncing ball moving independently."""

from __future__ import annotations

import math

import numpy as np
from tsmap.core import StereoCalib

from .primitives import INNER_BOX, Builder, rot_x, rot_z
from .shading import Light
from .textures import PAT_BRICKS, PAT_PLANKS, PAT_TILES
from .world import CAM_AXES, DynamicObject, World


class HandheldWorld(World):
    """A camera carried 1.25-1.65 m above the floor of a 7.2 x 9.2 x 2.8 m room, turning about
    all three axes; a 90 degree VGA rig with a 0.12 m baseline."""

    calib = StereoCalib(fx=320.0, fy=320.0, cx=319.5, cy=239.5, baseline_m=0.12, width=640,
                        height=480)
    max_depth = 10.0

    def _build(self, dynamic: bool) -> None:
        rng, mt, b = self.rng, self.mt, self.b
        self.light = Light(np.array([0.3, -0.4, 0.87]) / np.linalg.norm([0.3, -0.4, 0.87]),
                           0.6, 0.4)
        hx, hy, hz = 3.6, 4.6, 1.4
        floor = mt.add("floor_planks", [150, 105, 65], 0.2, 1.5, PAT_PLANKS)
        ceiling = mt.add("ceiling", [225, 225, 220], 0.03, 0.5)
        wall_b = mt.add("wall_bricks", [165, 85, 62], 0.15, 1.5, PAT_BRICKS)
        wall_p = mt.add("wall_plain", [200, 196, 182], 0.05, 0.8)
        wall_t = mt.add("wall_textured", [120, 150, 160], 0.45, 2.0)
        wall_w = mt.add("wall_tiles", [190, 190, 200], 0.25, 2.0, PAT_TILES)
        wood = mt.add("wood", [140, 95, 55], 0.35, 3.0, PAT_PLANKS)
        fabric = [mt.add("fabric_a", [70, 90, 140], 0.5, 4.0), mt.add("fabric_b", [150, 60, 60],
                                                                      0.5, 4.0)]
        metal = mt.add("metal", [150, 150, 160], 0.3, 5.0)
        deco = [mt.add("deco_a", [210, 170, 60], 0.5, 5.0), mt.add("deco_b", [60, 160, 120],
                                                                   0.5, 5.0)]
        mover = mt.add("mover", [230, 120, 30], 0.45, 6.0)
        # room: faces -x, +x, -y, +y, floor, ceiling
        b.add(INNER_BOX, (0, 0, hz), (hx, hy, hz), [wall_t, wall_w, wall_p, wall_b, floor,
                                                     ceiling])
        self.extent = (-hx, hx, -hy, hy)
        # furniture against the walls, the middle stays free for the camera
        b.box((-hx + 0.45, 1.0, 1.0), (0.45, 1.2, 1.0), [wood] * 6)  # cabinet
        b.box((-hx + 0.3, -2.2, 0.9), (0.3, 0.9, 0.9), [wood] * 6)  # shelf
        for k in range(3):
            b.box((-hx + 0.35, -2.2 + rng.uniform(-0.6, 0.6), 0.3 + 0.6 * k + 0.12),
                  (0.15, rng.uniform(0.08, 0.2), 0.12), fabric[k % 2], yaw=rng.uniform(-.3, .3))
        b.box((hx - 0.5, -1.5, 0.25), (0.5, 1.1, 0.25), fabric[0])  # sofa seat
        b.box((hx - 0.12, -1.5, 0.6), (0.12, 1.1, 0.35), fabric[0])  # sofa back
        tx, ty = 1.6, 3.1
        b.box((tx, ty, 0.74), (0.8, 0.5, 0.03), [wood] * 6)  # table top
        for sx in (-1, 1):
            for sy in (-1, 1):
                b.cylinder((tx + sx * 0.7, ty + sy * 0.4, 0.355), 0.035, 0.355, [metal, metal])
        b.sphere((tx - 0.3, ty, 0.77 + 0.12), 0.12, deco[0])
        b.cylinder((tx + 0.35, ty + 0.1, 0.77 + 0.15), 0.07, 0.15, [deco[1], deco[1]])
        b.box((-1.6, 3.9, 0.45), (0.9, 0.4, 0.45), [wood] * 6, yaw=0.12)  # dresser
        b.sphere((-2.6, 3.8, 0.3), 0.3, deco[1])
        b.cylinder((2.9, 3.9, 1.2), 0.15, 1.2, [metal, metal])  # lamp post
        b.sphere((2.9, 3.9, 2.5), 0.25, deco[0])
        b.cylinder((-2.5, -3.9, 0.4), 0.3, 0.4, [deco[0], metal])  # bin
        b.box((1.0, -4.0, 0.5), (1.0, 0.35, 0.5), [wood] * 6, yaw=-0.05)
        self.hand = rng.uniform(0, 2 * np.pi, 8)
        if dynamic:
            parts = Builder()
            parts.box((0, 0, 0), (0.22, 0.22, 0.22), mover)
            mp = parts.build()
            mp.dynamic[:] = True
            ph = rng.uniform(0, 2 * np.pi)

            def pose(t):
                T = np.eye(4)
                T[:3, :3] = rot_z(0.8 * t) @ rot_x(0.5 * t)
                T[:3, 3] = (1.1 * math.sin(0.9 * t + ph), 2.4 + 0.3 * math.cos(0.7 * t),
                            1.3 + 0.35 * math.sin(1.3 * t))
                return T

            self.dyn.append(DynamicObject(mp, pose))
            bp = Builder()
            bp.sphere((0, 0, 0), 0.15, deco[1])
            sp = bp.build()
            sp.dynamic[:] = True

            def pose2(t):
                T = np.eye(4)
                T[:3, 3] = (-1.2 + 0.5 * math.sin(1.1 * t), 2.2 + 0.6 * math.sin(0.6 * t + ph),
                            0.15 + 0.9 * abs(math.sin(1.8 * t)))
                return T

            self.dyn.append(DynamicObject(sp, pose2))

    def w_from_cam(self, t: float) -> np.ndarray:
        p = self.hand
        pos = np.array([0.6 * math.sin(0.55 * t + p[0]) + 0.2 * math.sin(1.3 * t + p[1]),
                        -0.8 + 0.7 * math.sin(0.4 * t + p[2]),
                        1.45 + 0.2 * math.sin(0.8 * t + p[3])])
        yaw = 0.45 * math.sin(0.5 * t + p[4])
        pitch = 0.18 * math.sin(0.7 * t + p[5]) - 0.08
        roll = 0.12 * math.sin(0.9 * t + p[6])
        R = rot_z(-yaw) @ CAM_AXES @ rot_x(pitch) @ rot_z(roll)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = pos
        return T


ORBIT_FRAMES_S = 12.0
"""Seconds per circle of the orbit (120 frames at 10 Hz)."""


class OrbitWorld(HandheldWorld):
    """The handheld room, the camera carried ``laps`` times round a 1 m circle about the
    room's free middle at 1.45 m, looking outward (30 degrees ahead of the radius) with a
    gentle pitch, roll and height change repeating every circle, so each circle ends on a
    frame at the start pose. The sequence's length is set by the laps (``frames`` unused)."""

    def _build(self, dynamic: bool) -> None:
        super()._build(dynamic)
        self.lap_frames = max(1, round(ORBIT_FRAMES_S * self.fps))
        self.frames = self.laps * self.lap_frames + 1
        self.duration = (self.frames - 1) / self.fps

    def w_from_cam(self, t: float) -> np.ndarray:
        a = 2.0 * math.pi * t * self.fps / self.lap_frames
        p = self.hand
        pos = np.array([math.cos(a), -0.8 + math.sin(a), 1.45 + 0.1 * math.sin(2 * a + p[3])])
        # outward radius (cos a, sin a) turned 30 degrees ahead, as a yaw of the +y view
        look = a + math.radians(30.0)
        yaw = math.atan2(-math.cos(look), math.sin(look))
        pitch = 0.1 * math.sin(3 * a + p[5]) - 0.05
        roll = 0.08 * math.sin(2 * a + p[6])
        T = np.eye(4)
        T[:3, :3] = rot_z(yaw) @ CAM_AXES @ rot_x(pitch) @ rot_z(roll)
        T[:3, 3] = pos
        return T
