"""The voxel block grid a TSDF map lives in: Open3D's VoxelBlockGrid with tsdf, weight and
colour attributes, and the block-level operations integration, rolling and persistence share.

Open3D is imported on first use. Voxel layout (Open3D's): a block with integer coordinate
``b`` holds ``r**3`` voxels; voxel ``(x, y, z)`` of it sits at world position
``(b * r + (x, y, z)) * voxel_size`` and its value lives at ``attribute[buf, z, y, x]``.
Marching cubes builds the cube spanning voxel ``v`` to ``v + 1`` from the block that owns
``v``; the rolling mode relies on that ownership rule.
"""

from __future__ import annotations

import numpy as np
from tsmap.core.device import choose_device

from .types import Mesh, PointCloud, empty_cloud, empty_mesh, to_uint8

ATTRS = ("tsdf", "weight", "color")
"""The grid's attributes, in the order they are stored and saved."""


def o3d():
    import open3d  # heavy: imported on first use only

    return open3d


def open3d_device(name: str):
    """The Open3D device for a configured device name ("auto", "cpu" or "cuda")."""
    o3c = o3d().core
    chosen = choose_device(name, bool(o3c.cuda.is_available()))
    return o3c.Device("CUDA:0" if chosen == "cuda" else "CPU:0")


def _channels(name: str) -> int:
    return 3 if name == "color" else 1


class BlockGrid:
    """A VoxelBlockGrid of ``ATTRS`` whose blocks can be copied, read, written and dropped
    by their buffer indices, with host (numpy) copies of their values."""

    def __init__(self, voxel_size: float, block_resolution: int, block_count: int, device):
        self.voxel_size = float(voxel_size)
        self.block_resolution = int(block_resolution)
        self.device = device
        self.vbg = self._new_vbg(block_count)

    def _new_vbg(self, block_count: int):
        o3 = o3d()
        return o3.t.geometry.VoxelBlockGrid(
            attr_names=list(ATTRS),
            attr_dtypes=[o3.core.float32] * len(ATTRS),
            attr_channels=[_channels(a) for a in ATTRS],
            voxel_size=self.voxel_size,
            block_resolution=self.block_resolution,
            block_count=int(max(1, block_count)),
            device=self.device,
        )

    @property
    def num_blocks(self) -> int:
        return int(self.vbg.hashmap().size())

    @property
    def memory_bytes(self) -> int:
        """The value buffers and keys at the hash map's current capacity."""
        r3 = self.block_resolution ** 3
        channels = sum(_channels(a) for a in ATTRS)
        return int(self.vbg.hashmap().capacity()) * (r3 * channels * 4 + 3 * 4)

    @property
    def on_cpu(self) -> bool:
        return self.device.get_type() == self.device.DeviceType.CPU

    def flat(self, name: str):
        """The attribute as a flat (blocks*r^3, channels) tensor view."""
        return self.vbg.attribute(name).reshape((-1, _channels(name)))

    def keys(self) -> tuple[np.ndarray, np.ndarray]:
        """(block coords Kx3 int32, buffer indices K int64) of the allocated blocks."""
        hm = self.vbg.hashmap()
        buf = hm.active_buf_indices().to(o3d().core.int64).cpu().numpy().reshape(-1)
        keys = hm.key_tensor().cpu().numpy()[buf]
        return keys.astype(np.int32), buf

    def activate(self, keys) -> np.ndarray:
        """Allocate the blocks ``keys`` (Kx3, numpy or an Open3D tensor on the grid's device;
        those present stay as they are) and return their buffer indices."""
        o3c = o3d().core
        if isinstance(keys, np.ndarray):
            keys = o3c.Tensor(np.ascontiguousarray(keys), device=self.device)
        hm = self.vbg.hashmap()
        hm.activate(keys)
        buf, _ = hm.find(keys)
        return buf.to(o3c.int64).cpu().numpy().reshape(-1)

    def values(self, name: str, buf: np.ndarray) -> np.ndarray:
        """Host copy of attribute ``name`` of the blocks at buffer indices ``buf``."""
        t = self.vbg.attribute(name)
        idx = np.ascontiguousarray(buf, dtype=np.int64)
        if self.on_cpu:  # numpy fancy indexing on the shared buffer: far faster than Open3D's
            return t.numpy()[idx]
        o3c = o3d().core
        return t[o3c.Tensor(idx, device=t.device)].cpu().numpy()

    def set_values(self, name: str, buf: np.ndarray, values) -> None:
        """Write ``values`` (array or scalar) into attribute ``name`` of the blocks at ``buf``."""
        t = self.vbg.attribute(name)
        idx = np.ascontiguousarray(buf, dtype=np.int64)
        if self.on_cpu:
            t.numpy()[idx] = values
            return
        o3c = o3d().core
        ti = o3c.Tensor(idx, device=t.device)
        if np.isscalar(values):
            t[ti] = float(values)
        else:
            t[ti] = o3c.Tensor(np.ascontiguousarray(values, dtype=np.float32), device=t.device)

    def put_blocks(self, keys: np.ndarray, values: dict[str, np.ndarray]) -> None:
        """Allocate the blocks ``keys`` and set every attribute's values (``values[name]``
        in the order of ``keys``)."""
        if len(keys):
            buf = self.activate(keys)
            for name in ATTRS:
                self.set_values(name, buf, values[name])

    def copy(self, keys: np.ndarray, buf: np.ndarray, capacity: int) -> BlockGrid:
        """A new grid of ``capacity`` blocks holding copies of the blocks ``keys`` found at
        buffer indices ``buf`` of this one."""
        grid = BlockGrid(self.voxel_size, self.block_resolution, capacity, self.device)
        if len(keys):
            moved = grid.activate(keys)
            for name in ATTRS:  # one attribute's copy in memory at a time
                grid.set_values(name, moved, self.values(name, buf))
        return grid

    def reserve(self, extra: int) -> None:
        """Grow the hash map before activating ``extra`` blocks, to twice its capacity or
        more (the CUDA backend cannot rehash in the middle of an insertion).

        On the CPU the blocks move into a new grid instead of Open3D's in-place reserve,
        whose rehash costs several times more per block of new capacity and per block held,
        holding the GIL while it runs (docs/experiments/network-speed.md)."""
        hm = self.vbg.hashmap()
        need = int(hm.size()) + int(extra)
        cap = int(hm.capacity())
        if need <= cap:
            return
        capacity = max(need, 2 * cap)
        if not self.on_cpu:
            hm.reserve(capacity)
            return
        self.vbg = self.copy(*self.keys(), capacity).vbg

    def drop(self, keys: np.ndarray, buf: np.ndarray) -> None:
        """Free the blocks ``keys`` at buffer indices ``buf``."""
        # Zero the freed buffers: the hash map hands them out again without clearing them.
        for name in ATTRS:
            self.set_values(name, buf, 0.0)
        self.vbg.hashmap().erase(o3d().core.Tensor(np.ascontiguousarray(keys),
                                                   device=self.device))

    # ---------------------------------------------------------------- extraction

    def point_cloud(self, threshold: float) -> PointCloud:
        """Surface points of the voxels whose weight is above ``threshold``."""
        pt = self.vbg.extract_point_cloud(threshold).point
        if "positions" not in pt or pt["positions"].shape[0] == 0:
            return empty_cloud()
        return PointCloud(*_vertex_arrays(pt))

    def mesh(self, threshold: float) -> Mesh:
        """Marching-cubes mesh of the voxels whose weight is above ``threshold``."""
        tm = self.vbg.extract_triangle_mesh(threshold)
        vx = tm.vertex
        if "positions" not in vx or vx["positions"].shape[0] == 0:
            return empty_mesh()
        verts, cols, nrm = _vertex_arrays(vx)
        return Mesh(verts, tm.triangle["indices"].cpu().numpy().astype(np.int32), cols, nrm)


def _vertex_arrays(attrs) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(positions float32, colours uint8, normals float32 or None) of an Open3D point or
    vertex attribute map."""
    pts = attrs["positions"].cpu().numpy().astype(np.float32)
    cols = (to_uint8(attrs["colors"].cpu().numpy()) if "colors" in attrs
            else np.zeros((len(pts), 3), np.uint8))
    nrm = attrs["normals"].cpu().numpy().astype(np.float32) if "normals" in attrs else None
    return pts, cols, nrm
