"""The block world: a car drives ``laps`` times round a city block -- four streets joined by
rounded corners, lined with buildings, poles, trees and parked cars on both sides -- and passes
its start again at the end of every lap (for loop closure)."""

from __future__ import annotations

import math

import numpy as np
from tsmap.core import StereoCalib

from .primitives import INNER_CYL, PLANE, rot_x, rot_z
from .road import BlockRoad
from .shading import Light
from .street import StreetWorld, street_materials
from .world import CAM_AXES, World

LANE = 3.5
"""Lane width (m): the lanes are centred 1.75 m either side of the centre line."""

CHANGE = 40.0
"""Metres before the end of lap 1 over which ``other_lane`` moves to the other lane."""

UTURN_SLOW = 4.0
"""``reverse`` drives its U-turn (radius 1.75 m) this many times slower than the laps."""


class BlockWorld(World):
    """``laps`` laps round the block at 8-10 m/s in the right lane (camera 1.65 m above the
    ground, slight pitch, roll and bounce repeating every lap); KITTI colour-pair geometry.

    ``revisit`` says how the laps after the first come back: ``same`` (the same lane and
    direction: lap k ends exactly at the start pose), ``other_lane`` (the last 40 m of lap 1
    cross to the other lane, 3.5 m to the left, and the later laps stay there, same
    direction) or ``reverse`` (a slow U-turn at the start after lap 1, then the later laps
    clockwise in the lane of that direction). The sequence's length is set by the laps
    (``frames`` is not used); the block has no independently moving objects."""

    calib = StereoCalib(fx=721.5377, fy=721.5377, cx=609.5593, cy=172.854, baseline_m=0.54,
                        width=1242, height=375)
    max_depth = 40.0

    def _build(self, dynamic: bool) -> None:
        rng, mt, b = self.rng, self.mt, self.b
        self.light = Light(np.array([0.45, -0.35, 0.82]) / np.linalg.norm([0.45, -0.35, 0.82]),
                           0.55, 0.5)
        self.road = road = BlockRoad()
        P = road.perimeter
        # a whole number of frames per lap, so lap k ends on a frame at the start pose
        self.lap_frames = n_lap = max(1, round(P * self.fps / float(rng.uniform(8.0, 10.0))))
        self.speed = P * self.fps / n_lap
        u_len = math.pi * 0.5 * LANE
        self.uturn_frames = max(1, math.ceil(u_len * self.fps * UTURN_SLOW / self.speed))
        self.lap_time = n_lap / self.fps
        self.uturn_time = self.uturn_frames / self.fps
        extra = self.uturn_frames if self.revisit == "reverse" and self.laps > 1 else 0
        self.frames = self.laps * n_lap + extra + 1
        self.duration = (self.frames - 1) / self.fps
        self.cam_height = 1.65
        self.wobble = rng.uniform(0, 2 * np.pi, 4)

        ground, back, facades, roof, metal, bark, leaves, car_cols, glass = street_materials(mt)

        b.add(PLANE, (0, 0, 0), (0, 0, 0), ground)
        # the backdrop's floor lies below the ground plane, hidden by it
        b.add(INNER_CYL, (0.0, 0.0, 149.0), (300.0, 300.0, 150.0), [back] * 6)
        m = road.corner + 40.0
        self.extent = (-road.hx - m, road.hx + m, -road.hy - m, road.hy + m)

        for k, (p0, t, n, length) in enumerate(road.straights()):
            yaw = math.atan2(t[1], t[0])

            def place(s, lat, z, p0=p0, t=t, n=n, yaw=yaw):
                xy = p0 + s * t + lat * n
                return np.array([xy[0], xy[1], z]), yaw

            for side in (-1.0, 1.0):
                def stream(kind, k=k, side=side):
                    return np.random.default_rng([self.seed, 200 + 10 * kind + 2 * k + (side > 0)])

                # buildings facing the street; outside the block the rows run on to the
                # corners' tangents, inside they stop 6 m short of them (the corner's kerb)
                rng = stream(0)
                s0, s1 = (-road.corner, length + road.corner) if side > 0 else (6.0, length - 6.0)
                s = s0 + rng.uniform(0, 4)
                while True:
                    w = rng.uniform(8, 24)
                    if s + w > s1:
                        w = s1 - s
                        if w < 4.0:
                            break
                    d = rng.uniform(8, 16)
                    h = rng.uniform(6, 26)
                    setback = road.sidewalk + 1.0 + rng.uniform(0, 3)
                    c, _ = place(s + w / 2, side * (setback + d / 2), h / 2)
                    fac = facades[int(rng.integers(len(facades)))]
                    b.box(c, (w / 2, d / 2, h / 2), [fac, fac, fac, fac, roof, roof], yaw=yaw)
                    s += w + (rng.uniform(2, 10) if rng.random() < 0.45 else rng.uniform(0.3, 1))
                # poles and trees on the sidewalk, parked cars in the parking strip
                rng = stream(1)
                s = rng.uniform(0, 10)
                while s < length:
                    hgt = rng.uniform(5, 8)
                    c, _ = place(s, side * (road.kerb + 0.4), hgt / 2)
                    b.cylinder(c, rng.uniform(0.07, 0.13), hgt / 2, [metal, metal])
                    s += rng.uniform(14, 26)
                rng = stream(2)
                s = rng.uniform(0, 12)
                while s < length:
                    trunk_h = rng.uniform(2.0, 3.2)
                    c, _ = place(s, side * (road.sidewalk - 1.2), trunk_h / 2)
                    b.cylinder(c, rng.uniform(0.15, 0.25), trunk_h / 2, [bark, bark])
                    crown = rng.uniform(1.2, 2.0)
                    b.sphere(c + np.array([0, 0, trunk_h / 2 + crown * 0.8]), crown, leaves)
                    s += rng.uniform(12, 30)
                rng = stream(3)
                s = 8.0 + rng.uniform(0, 10)
                while s < length - 8.0:
                    if rng.random() < 0.5:
                        col = car_cols[int(rng.integers(len(car_cols)))]
                        StreetWorld._car(b, lambda s_, lat_, z_: place(s_, lat_, z_), s,
                                         side * 4.3, col, glass)
                    s += rng.uniform(5.5, 12)

    def _drive(self, t: float):
        """Arc length of the centre line, lateral offset, its derivative along s, and whether
        the car drives against the loop's direction; or the U-turn's angle (else None)."""
        P, lap_t = self.road.perimeter, self.lap_time
        half = 0.5 * LANE
        if self.revisit == "reverse" and self.laps > 1 and t > lap_t:
            if t < lap_t + self.uturn_time:
                return None, (t - lap_t) / self.uturn_time * math.pi
            u = self.speed * (t - lap_t - self.uturn_time)
            return (-u, -half, 0.0, True), None
        u = self.speed * t
        if self.revisit == "other_lane" and self.laps > 1:
            a = min(max((u - (P - CHANGE)) / CHANGE, 0.0), 1.0)
            lat = half * math.cos(math.pi * a)
            dlat = -half * math.pi / CHANGE * math.sin(math.pi * a) if 0 < a < 1 else 0.0
            return (u, lat, dlat, False), None
        return (u, half, 0.0, False), None

    def w_from_cam(self, t: float) -> np.ndarray:
        road = self.road
        drive, theta = self._drive(t)
        if drive is None:
            # a left U-turn about the start of the centre line, outer lane to inner lane
            c, tan, n, _ = road.frame_at(0.0)
            r = 0.5 * LANE
            xy = c + r * (math.cos(theta) * n + math.sin(theta) * tan)
            heading = math.cos(theta) * tan - math.sin(theta) * n
            s = 0.0
        else:
            s, lat, dlat, back = drive
            c, tan, n, kappa = road.frame_at(s)
            xy = c + lat * n
            heading = tan * (1.0 + lat * kappa) + dlat * n
            heading = -heading if back else heading
        yaw = math.atan2(-heading[0], heading[1])  # rot_z(yaw) turns +y onto the heading
        # wobble repeating with the lap (whole cycles per perimeter), so laps share poses
        ph, w = self.wobble, 2.0 * math.pi * s / road.perimeter
        pitch = 0.004 * math.sin(15 * w + ph[0]) + 0.002 * math.sin(39 * w + ph[1])
        roll = 0.003 * math.sin(12 * w + ph[2])
        bounce = 0.01 * math.sin(44 * w + ph[3])
        T = np.eye(4)
        T[:3, :3] = rot_z(yaw) @ CAM_AXES @ rot_x(pitch) @ rot_z(roll)
        T[:3, 3] = (xy[0], xy[1], self.cam_height + bounce)
        return T
