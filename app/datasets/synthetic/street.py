"""The street world: a car on a gently curving two-lane road lined with buildings, poles,
trees, parked cars and sculptures, with a lead car and oncoming cars driving independently."""

from __future__ import annotations

import math

import numpy as np
from tsmap.core import StereoCalib

from .primitives import INNER_CYL, PLANE, Builder, rot_x, rot_z
from .road import Road
from .shading import Light
from .textures import ASPHALT, PAT_BRICKS, PAT_GROUND, PAT_NONE, PAT_SKY, PAT_WINDOWS
from .world import CAM_AXES, DynamicObject, World

_STREET_BLOCK = 500.0
"""The street world is generated in whole blocks of this many metres of road."""


def street_materials(mt) -> tuple:
    """The materials of a street lined with buildings, added to ``mt`` in a fixed order (the
    material ids are in the rendered bytes): ground, backdrop, facades, roof, pole, bark,
    leaves, car colours and car glass."""
    ground = mt.add("ground", ASPHALT.tolist(), 0.22, 1.0, PAT_GROUND)
    back = mt.add("backdrop", [88, 108, 84], 0.35, 0.04, PAT_SKY)
    facades = [mt.add("facade_windows_a", [176, 150, 122], 0.2, 1.0, PAT_WINDOWS),
               mt.add("facade_windows_b", [150, 160, 170], 0.18, 1.4, PAT_WINDOWS),
               mt.add("facade_bricks", [150, 76, 56], 0.18, 1.0, PAT_BRICKS),
               mt.add("facade_plain", [212, 206, 190], 0.04, 0.6, PAT_NONE),
               mt.add("facade_concrete", [140, 138, 132], 0.35, 1.8, PAT_NONE)]
    roof = mt.add("roof", [96, 84, 80], 0.3, 1.0)
    metal = mt.add("pole", [120, 124, 130], 0.15, 3.0)
    bark = mt.add("bark", [96, 70, 48], 0.35, 4.0)
    leaves = mt.add("leaves", [64, 110, 48], 0.5, 2.5)
    car_cols = [mt.add(f"car_{i}", c, 0.12, 2.0) for i, c in enumerate(
        ([170, 30, 30], [30, 60, 150], [200, 200, 205], [40, 40, 45], [210, 170, 40],
         [60, 120, 90]))]
    glass = mt.add("car_glass", [40, 50, 60], 0.1, 2.0)
    return ground, back, facades, roof, metal, bark, leaves, car_cols, glass


class StreetWorld(World):
    """A drive at 8-12 m/s in the right lane, camera 1.65 m above the ground looking along the
    road with a slight pitch, roll and bounce; KITTI colour-pair geometry."""

    calib = StereoCalib(fx=721.5377, fy=721.5377, cx=609.5593, cy=172.854, baseline_m=0.54,
                        width=1242, height=375)
    max_depth = 40.0

    def _build(self, dynamic: bool) -> None:
        rng, mt, b = self.rng, self.mt, self.b
        self.light = Light(np.array([0.45, -0.35, 0.82]) / np.linalg.norm([0.45, -0.35, 0.82]),
                           0.55, 0.5)
        self.road = road = Road(amps=(float(rng.uniform(12, 22)), float(rng.uniform(2, 5))),
                                lengths=(float(rng.uniform(350, 550)), float(rng.uniform(90, 160))),
                                phases=(float(rng.uniform(0, 2 * np.pi)),
                                        float(rng.uniform(0, 2 * np.pi))))
        speed = float(rng.uniform(8.0, 12.0))
        self.speed = speed
        # The world is generated for a length rounded up to whole 500 m blocks, each kind of
        # object from its own random stream, so sequences of different lengths share their
        # frames: frame i of a 20-frame and of a 200-frame sequence are the same bytes.
        length = _STREET_BLOCK * math.ceil((speed * self.duration * 1.15 + 20.0) / _STREET_BLOCK)
        t_max = (length - 20.0) / (speed * 1.15)
        self.table = road.arc_table(-120.0, length + 400.0)
        self.s0 = 100.0  # arc length of the start (the table starts 120 m behind y = 0)
        self.lat_ego = 1.75
        self.cam_height = 1.65
        self.wobble = rng.uniform(0, 2 * np.pi, 4)

        ground, back, facades, roof, metal, bark, leaves, car_cols, glass = street_materials(mt)
        deco = [mt.add("deco_a", [200, 120, 60], 0.45, 2.0), mt.add("deco_b", [90, 150, 190],
                                                                    0.45, 2.0)]
        column = mt.add("column", [220, 190, 120], 0.3, 1.0, PAT_BRICKS)

        # ground plane and backdrop, sized to hold the drive
        b.add(PLANE, (0, 0, 0), (0, 0, 0), ground)
        s_end = self.s0 + length
        p_a, _ = road.frame_at(np.array([self.s0 - 60.0, s_end + 250.0]), 0.0, self.table)
        mid = p_a.mean(0)
        radius = max(280.0, 0.5 * float(np.linalg.norm(p_a[1] - p_a[0])) + 250.0)
        # the backdrop's floor lies below the ground plane, hidden by it
        b.add(INNER_CYL, (mid[0], mid[1], 149.0), (radius, radius, 150.0),
              [back, back, back, back, back, back])
        self.extent = (float(min(p_a[:, 0]) - 60), float(max(p_a[:, 0]) + 60),
                       float(p_a[0, 1]), float(p_a[1, 1]))

        def place(s, lat, z, yaw_off=0.0):
            pos, psi = road.frame_at(np.array([s]), lat, self.table)
            return np.array([pos[0, 0], pos[0, 1], z]), -float(psi[0]) + yaw_off

        def stream(kind, side):
            return np.random.default_rng([self.seed, 100 + 10 * kind + (side > 0)])

        for side in (-1.0, 1.0):
            # buildings: a row of boxes with gaps, facing the road
            rng = stream(0, side)
            s = self.s0 - 50.0 + rng.uniform(0, 8)
            while s < s_end + 200.0:
                w = rng.uniform(8, 24)
                d = rng.uniform(8, 16)
                h = rng.uniform(6, 26)
                setback = road.sidewalk + 1.0 + rng.uniform(0, 3)
                c, yaw = place(s + w / 2, side * (setback + d / 2), h / 2)
                fac = facades[int(rng.integers(len(facades)))]
                mats = [fac, fac, fac, fac, roof, roof]
                b.box(c, (w / 2, d / 2, h / 2), mats, yaw=yaw + np.pi / 2)
                s += w + (rng.uniform(2, 10) if rng.random() < 0.45 else rng.uniform(0.3, 1))
            # poles
            rng = stream(1, side)
            s = self.s0 - 30.0 + rng.uniform(0, 10)
            while s < s_end + 150.0:
                hgt = rng.uniform(5, 8)
                r = rng.uniform(0.07, 0.13)
                c, _ = place(s, side * (road.kerb + 0.4), hgt / 2)
                b.cylinder(c, r, hgt / 2, [metal, metal])
                if rng.random() < 0.5:
                    b.sphere(c + np.array([0, 0, hgt / 2 + 0.2]), 0.25, metal)
                s += rng.uniform(14, 26)
            # trees on the sidewalk
            rng = stream(2, side)
            s = self.s0 - 30.0 + rng.uniform(0, 12)
            while s < s_end + 150.0:
                trunk_h = rng.uniform(2.0, 3.2)
                c, _ = place(s, side * (road.sidewalk - 1.2), trunk_h / 2)
                b.cylinder(c, rng.uniform(0.15, 0.25), trunk_h / 2, [bark, bark])
                crown = rng.uniform(1.2, 2.0)
                b.sphere(c + np.array([0, 0, trunk_h / 2 + crown * 0.8]), crown, leaves)
                s += rng.uniform(12, 30)
            # parked cars in the parking strip
            rng = stream(3, side)
            s = self.s0 - 20.0 + rng.uniform(0, 10)
            while s < s_end + 150.0:
                if rng.random() < 0.55:
                    col = car_cols[int(rng.integers(len(car_cols)))]
                    self._car(b, place, s, side * 4.3, col, glass)
                s += rng.uniform(5.5, 12)
            # sculptures: spheres and columns on the sidewalk
            rng = stream(4, side)
            s = self.s0 - 10.0 + rng.uniform(0, 20)
            while s < s_end + 150.0:
                lat = side * rng.uniform(road.kerb + 1.2, road.sidewalk - 0.5)
                if rng.random() < 0.5:
                    r = rng.uniform(0.4, 0.9)
                    c, _ = place(s, lat, r)
                    b.sphere(c, r, deco[int(rng.integers(2))])
                else:
                    hgt = rng.uniform(2.0, 3.5)
                    c, _ = place(s, lat, hgt / 2)
                    b.cylinder(c, rng.uniform(0.4, 0.7), hgt / 2, [column, roof])
                s += rng.uniform(15, 35)

        if dynamic:
            # a car ahead in the ego lane whose gap opens and closes (so it stays in view of
            # long sequences), and oncoming cars in the other lane every few seconds
            rng = stream(5, 1.0)

            def car_parts():
                cb = Builder()
                self._car(cb, lambda s_, lat_, z_: (np.array([0.0, 0.0, z_]), 0.0), 0.0, 0.0,
                          car_cols[int(rng.integers(len(car_cols)))], glass)
                parts = cb.build()
                parts.dynamic[:] = True
                return parts

            gap0, gap_amp = rng.uniform(12, 16), rng.uniform(3, 6)
            w_gap, ph_gap = rng.uniform(0.25, 0.45), rng.uniform(0, 2 * np.pi)
            s0 = self.s0

            def lead_s(t):
                return s0 + speed * t + gap0 + gap_amp * math.sin(w_gap * t + ph_gap)

            self.dyn.append(DynamicObject(car_parts(), self._road_mover(lead_s, 1.75, False)))
            meet = 2.4
            while meet <= t_max + 6.0:
                v_onc = rng.uniform(8, 12)
                s_meet = s0 + speed * meet

                def onc_s(t, s_meet=s_meet, meet=meet, v_onc=v_onc):
                    return s_meet - v_onc * (t - meet)

                self.dyn.append(DynamicObject(car_parts(),
                                              self._road_mover(onc_s, -1.75, True)))
                meet += rng.uniform(5.0, 9.0)

    @staticmethod
    def _car(b, place, s, lat, col, glass):
        c, yaw = place(s, lat, 0.75)
        R = rot_z(yaw)
        b.box(c, (0.9, 2.1, 0.45), col, rot=R)
        b.box(c + R @ np.array([0.0, -0.2, 0.65]), (0.8, 1.1, 0.3),
              [glass, glass, glass, glass, col, col], rot=R)

    def _road_mover(self, s_of_t, lat, backwards):
        """W_from_object of a car at arc length s_of_t(t), lateral ``lat``, facing along the
        road (against it when ``backwards``)."""
        road, table = self.road, self.table

        def pose(t):
            pos, psi = road.frame_at(np.array([s_of_t(t)]), lat, table)
            yaw = -float(psi[0]) + (np.pi if backwards else 0.0)
            T = np.eye(4)
            T[:3, :3] = rot_z(yaw)
            T[:3, 3] = pos[0]
            return T

        return pose

    def w_from_cam(self, t: float) -> np.ndarray:
        s = self.s0 + self.speed * t
        pos, psi = self.road.frame_at(np.array([s]), self.lat_ego, self.table)
        ph = self.wobble
        pitch = 0.004 * math.sin(2.1 * t + ph[0]) + 0.002 * math.sin(5.3 * t + ph[1])
        roll = 0.003 * math.sin(1.7 * t + ph[2])
        bounce = 0.01 * math.sin(6.0 * t + ph[3])
        R = rot_z(-float(psi[0])) @ CAM_AXES @ rot_x(pitch) @ rot_z(roll)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = pos[0] + np.array([0.0, 0.0, self.cam_height + bounce])
        return T
