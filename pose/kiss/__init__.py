"""KISS-ICP odometry on back-projected stereo depth, made fit for stereo noise.

Each frame's DepthFrame is back-projected (valid pixels on a ``stride`` grid, inside a range
window) into camera-frame points (x right, y down, z forward) and registered against a local
map of the frames before it; the pose is world_from_cam with world = the first camera.

Stereo clouds are not LiDAR clouds: their noise grows with the square of the range
(:mod:`.stereo`). Two parts of the ``kiss_icp`` package fail on them, its point-to-point
registration and its first-come voxel map; this package keeps what serves from ``kiss_icp``
(its voxel filter for the registration points) and replaces those two:

- :mod:`.surfels`: a voxel map of information-weighted point moments, so the nearest views
  dominate (:class:`StereoSurfelMap`), on shifted grids (:mod:`.local_map`);
- :mod:`.registration`: point-to-plane Gauss-Newton where each residual is weighed by its own
  stereo variance, under a Cauchy kernel, and the search over forward starts of the first
  registration;
- :mod:`.offset`: the pair's disparity offset, estimated from the depth itself, applied to
  the map, followed, and the first frames registered again with it;
- :mod:`.odometry`: :class:`KissIcpOdometry`, the pose source that composes them.

Shared with KISS-ICP: the range window (here from the stereo uncertainty, 39 m on KITTI), no
motion compensation (deskewing models a spinning LiDAR's sweep; a stereo pair exposes both
images at once), a constant-velocity guess of the next pose.
"""

from __future__ import annotations

from .config import KissIcpConfig
from .odometry import KissIcpOdometry
from .offset import robust_mean
from .registration import Registration
from .stereo import disparity_edges, stereo_max_depth
from .surfels import StereoSurfelMap, Surfels

__all__ = ["KissIcpConfig", "KissIcpOdometry", "Registration", "StereoSurfelMap", "Surfels",
           "disparity_edges", "robust_mean", "stereo_max_depth"]
