"""The synthetic stereo world: procedural scenes with exact ground truth.

Scenes:
- ``street``: a car drives at 8-12 m/s along a gently curving two-lane road (camera 1.65 m
  above the ground, looking forward, KITTI colour-pair geometry by default: 1242x375,
  fx = fy = 721.5377, baseline 0.54 m, 10 Hz). Buildings (facades with window grids, bricks,
  plain low-texture paint or rough concrete), poles, trees (cylinder + sphere), parked cars,
  spheres and columns line both sides; a lead car with a varying gap and recurring oncoming
  cars move independently.
- ``handheld``: smooth 6-DoF motion (translation and rotation about all axes) in a room
  (7.2 x 9.2 x 2.8 m: brick, tiled, textured and plain walls, plank floor, plain ceiling)
  with furniture; a floating box and a bouncing ball move independently. 640x480, fx = fy =
  320 (90 degree field of view), baseline 0.12 m.
- ``block``: ``laps`` laps round a city block (four streets with rounded corners, a 415 m
  centre line, the street's objects and geometry, no moving objects); each lap ends exactly
  at the start pose, and ``revisit`` makes the later laps come back in the same lane, the
  other lane or the other way round.
- ``orbit``: the handheld room, the camera carried ``laps`` times round a 1 m circle,
  looking outward; each circle ends at the start pose.

A scene is a set of analytic primitives (ground plane, boxes, capped cylinders, spheres, an
inside-out box for rooms and an inside-out capped cylinder as a far backdrop). Frames are
rendered by vectorised ray casting: every primitive is culled against the view, projected to a
screen window, and hit-tested in closed form for the pixels of that window only. Surfaces are
textured as a function of the 3D surface point (so both eyes see the same texture), band-limited
by the pixel footprint so that neither eye aliases. Shading is Lambertian under one directional
light (view independent, so both eyes see the same brightness before their gain and noise).

Coordinates: the scene is built in an internal world ``W`` (x east, y north, z up). Everything a
caller gets -- poses, ``surface_distance`` inputs, meshes, back-projected samples -- is in the
*sequence world*: the left camera frame of frame 0 (x right, y down, z forward), so the first
ground-truth pose is the identity.

Every pixel has a finite depth: rays that miss the scene hit the far backdrop (street, a sky
and hills cylinder 250 m or more away) or the room walls (handheld), so ground-truth disparity
is dense and positive everywhere. The backdrop is a static surface like any other
(``surface_distance`` includes it, ``mesh`` leaves it out unless asked).

Ground truth per frame: exact left disparity (fx * baseline / z of the left ray hit, float32)
and depth; occlusion (left pixels whose surface point the right camera does not see: hidden
behind a nearer surface, or falling outside the right image -- the left image's left edge);
and a mask of the independently moving objects. The map truth (``surface_distance``,
``visible_surface_samples``, ``mesh``) covers the static scene only.

Modules: :mod:`.config` (what to generate), :mod:`.primitives` (the analytic shapes),
:mod:`.textures` (materials and solid textures), :mod:`.road`, :mod:`.intersect` and
:mod:`.raycast` (what each pixel sees), :mod:`.shading` (its colour), :mod:`.world` with one
module per scene (:mod:`.street`, :mod:`.handheld` with the orbit,
:mod:`.block`) and their table :mod:`.worlds`,
:mod:`.scene` (the static map truth) and :mod:`.sequence` (frames and ground truth).
"""

from .config import MIN_SIZE, SCENES, Scene, SyntheticConfig
from .primitives import BOX, CYL, INNER_BOX, INNER_CYL, KIND_NAMES, PLANE, SPHERE, Primitives
from .road import Road
from .scene import SyntheticScene
from .sequence import SyntheticRender, SyntheticSequence, make_synthetic
from .textures import (
    PAT_BRICKS,
    PAT_GROUND,
    PAT_NONE,
    PAT_PLANKS,
    PAT_SKY,
    PAT_TILES,
    PAT_WINDOWS,
    Materials,
)
from .world import World
from .worlds import WORLDS, default_calib

__all__ = [
    "BOX",
    "CYL",
    "INNER_BOX",
    "INNER_CYL",
    "KIND_NAMES",
    "MIN_SIZE",
    "PAT_BRICKS",
    "PAT_GROUND",
    "PAT_NONE",
    "PAT_PLANKS",
    "PAT_SKY",
    "PAT_TILES",
    "PAT_WINDOWS",
    "PLANE",
    "SCENES",
    "SPHERE",
    "WORLDS",
    "Materials",
    "Primitives",
    "Road",
    "Scene",
    "SyntheticConfig",
    "SyntheticRender",
    "SyntheticScene",
    "SyntheticSequence",
    "World",
    "default_calib",
    "make_synthetic",
]
