"""The index on a Warp device: float32 positions in per-bundle local frames, int32 ids.

Precision policy: every position a kernel touches for bundle j is stored relative to that
bundle's neutral position ``anchor[j] = bundle_points[0, j]`` (computed in float64 on the host,
then rounded to float32). Displacements at a bundle are a few centimetres on the ICT face, so
float32 rounds them to ~1e-7 cm where absolute coordinates (~10 cm) would round to ~1e-6 cm;
barycentric coordinates ``M @ (x - P0)`` lose ten times less. Markers enter the kernels in the
same local frames (``x - anchor[bundle]``), the dense blend works in absolute float32 coordinates
(it only sums, it does not difference nearby points).

The device copy is built once per (index, device) and cached in ``index._derived``; the mesh
shapes (the large part) are uploaded only when the blend first needs them.
"""

from __future__ import annotations

import numpy as np
import warp as wp

__all__ = ["DeviceIndex", "device_index", "FLOAT32_ROUNDING_MULTIPLE"]

# Float32 rounding of a barycentric coordinate, M @ (x - P0) with x inside the simplex, is bounded
# by about FLOAT32_ROUNDING_MULTIPLE * u * ||M||_inf * max|corner| (u = 2**-24, local coordinates). On the
# ICT index, points exactly on a face or vertex measured at most 2.5 times u * ||M|| * max|corner|
# (200k samples); 8 leaves a threefold margin. The containment kernels accept coordinates down to
# -(tolerance + rounding[s]): the oracle's tolerance plus what float32 cannot resolve, a band a few
# float32 ulps of the coordinates wide, whatever the simplex's shape.
FLOAT32_ROUNDING_MULTIPLE = 8.0


def _i32(array) -> np.ndarray:
    array = np.asarray(array)
    if array.size and (array.max() > np.iinfo(np.int32).max or array.min() < np.iinfo(np.int32).min):
        raise ValueError(f"index array with values up to {array.max()} does not fit the kernels' int32 ids")
    return np.ascontiguousarray(array, dtype=np.int32)


def _f32(array) -> np.ndarray:
    return np.ascontiguousarray(array, dtype=np.float32)


class DeviceIndex:
    """Device arrays of one LgiIndex (see :class:`lgi_gpu.core.index.LgiIndex` for the shapes).

    Attributes (device arrays unless noted)
    ----------
    anchor : (J, 3) float64 NumPy (host)
        Origin of each bundle's local frame.
    points : (S + 1, J) vec3f
        Every bundle on every shape, local.
    span_origin : (J,) vec3f local ; span_normal : (J,) mat33f
        The cloud's span and the projector onto its complement, I - projector (0 for rank 3).
    simplex_shapes : (T,) vec4i ; simplex_p0 : (T,) vec3f local ; simplex_matrix : (T,) mat33f
    simplex_rounding : (T,) float32
        Bound on the float32 rounding of each simplex's barycentric coordinates (FLOAT32_ROUNDING_MULTIPLE).
    facet_offsets : (J + 1,) int32 ; facet_shapes : (H,) vec3i ; facet_owner : (H,) int32
    grid_origin : (J,) vec3f local ; grid_cell_size : (J,) vec3f ; grid_dims : (J,) vec3i
    grid_cell_offset : (J + 1,) int32 ; grid_cell_start : (C + 1,) int32 ; grid_cell_simplices : (E,) int32
    neighbour_offsets : (J + 1,) int32 ; neighbours : (K,) int32
    neutral : (V,) vec3f ; shapes : (S + 1, V) vec3f   (on first use, see :meth:`mesh`)
    """

    def __init__(self, index, device) -> None:
        self.device = wp.get_device(device)
        self.n_bundles = index.n_bundles
        self.n_vertices = index.n_vertices
        self.anchor = np.asarray(index.bundle_points[0], dtype=np.float64)
        anchor = self.anchor
        simplex_anchor = anchor[index.simplex_bundle]

        def up(array, dtype):
            return wp.array(array, dtype=dtype, device=self.device)

        self.points = up(_f32(index.bundle_points - anchor[None]), wp.vec3f)
        self.span_origin = up(_f32(index.span_origin - anchor), wp.vec3f)
        self.span_normal = up(_f32(np.eye(3)[None] - index.span_projector), wp.mat33f)
        self.simplex_shapes = up(_i32(index.simplex_shapes), wp.vec4i)
        self.simplex_p0 = up(_f32(index.simplex_corners[:, 0] - simplex_anchor), wp.vec3f)
        self.simplex_matrix = up(_f32(index.simplex_matrices), wp.mat33f)
        corner_scale = np.abs(index.simplex_corners - simplex_anchor[:, None, :]).max(axis=(1, 2))
        # Points of flat clouds come out of the span projection rounded relative to the span's
        # origin, not the anchor: include that distance in their scale.
        origin_distance = np.abs(index.span_origin - anchor).max(axis=1)[index.simplex_bundle]
        flat = index.bundle_rank[index.simplex_bundle] < 3
        corner_scale = np.where(flat, corner_scale + origin_distance, corner_scale)
        matrix_norm = np.abs(index.simplex_matrices).sum(axis=2).max(axis=1)
        self.rounding = FLOAT32_ROUNDING_MULTIPLE * 2.0**-24 * matrix_norm * corner_scale  # float64, host
        self.simplex_rounding = up(_f32(self.rounding), wp.float32)
        if np.any(np.diff(index.facet_offsets) == 0):
            raise ValueError("every bundle needs at least one hull facet for the outside projection; "
                             f"bundles {np.flatnonzero(np.diff(index.facet_offsets) == 0)[:5].tolist()} have none")
        self.facet_offsets = up(_i32(index.facet_offsets), wp.int32)
        self.facet_shapes = up(_i32(index.facet_shapes), wp.vec3i)
        self.facet_owner = up(_i32(index.facet_owner), wp.int32)
        self.grid_origin = up(_f32(index.grid_origin - anchor), wp.vec3f)
        self.grid_cell_size = up(_f32(index.grid_cell_size), wp.vec3f)
        self.grid_dims = up(_i32(index.grid_dims), wp.vec3i)
        self.grid_cell_offset = up(_i32(index.grid_cell_offset), wp.int32)
        self.grid_cell_start = up(_i32(index.grid_cell_start), wp.int32)
        self.grid_cell_simplices = up(_i32(index.grid_cell_simplices), wp.int32)
        self.neighbour_offsets = up(_i32(index.neighbour_offsets), wp.int32)
        self.neighbours = up(_i32(index.neighbours), wp.int32)
        self._index_shapes = index.shapes
        self._index_neutral = index.neutral
        self.neutral = None
        self.shapes = None

    def grid_arguments(self) -> list:
        """The grid and simplex arrays, in the order every containment-style kernel takes them."""
        return [self.grid_origin, self.grid_cell_size, self.grid_dims, self.grid_cell_offset, self.grid_cell_start,
                self.grid_cell_simplices, self.simplex_p0, self.simplex_matrix, self.simplex_rounding]

    def mesh(self):
        """(neutral, shapes) on the device, uploaded on first use."""
        if self.shapes is None:
            self.neutral = wp.array(_f32(self._index_neutral), dtype=wp.vec3f, device=self.device)
            self.shapes = wp.array(_f32(self._index_shapes), dtype=wp.vec3f, device=self.device)
        return self.neutral, self.shapes

    def nbytes(self) -> int:
        """Bytes held on the device."""
        total = 0
        for value in vars(self).values():
            if isinstance(value, wp.array):
                total += value.capacity
        return int(total)

    def to_local(self, points, bundle) -> np.ndarray:
        """(N, 3) float32: ``points - anchor[bundle]`` computed in float64."""
        return _f32(np.asarray(points, dtype=np.float64) - self.anchor[np.asarray(bundle)])

    def to_global(self, local, bundle) -> np.ndarray:
        """(N, 3) float64: ``local + anchor[bundle]``."""
        return np.asarray(local, dtype=np.float64) + self.anchor[np.asarray(bundle)]


def device_index(index, device) -> DeviceIndex:
    """The cached device copy of ``index`` on ``device`` (built on first call)."""
    key = ("warp_device_index", str(wp.get_device(device)))
    cached = index._derived.get(key)
    if cached is None:
        cached = DeviceIndex(index, device)
        index._derived[key] = cached
    return cached
