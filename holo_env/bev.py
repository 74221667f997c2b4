"""The bird's-eye-view image: an ego-centred, world-axis-aligned grayscale raster.

Pixel grid. The world is cut into square pixels of ``scale`` metres: world pixel ``(ix, iy)``
covers ``[ix*scale, (ix+1)*scale) x [iy*scale, (iy+1)*scale)`` (highway-env's frame, y down). The
image of size ``n`` shows world pixels ``ix_ego - n//2 + col`` and ``iy_ego - n//2 + row``, where
``(ix_ego, iy_ego) = floor(p_ego / scale)``: the ego sits in pixel ``(row, col) = (n//2, n//2)``,
rows run along +y (down), columns along +x (right). Because the view moves by whole pixels, the
static road in two frames differs by exactly the integer shift ``floor(p1/scale) - floor(p0/scale)``
(the world model's map ``T``; see ``ego_pixel``).

Grey levels (``uint8``): off-road 0, drivable area 90, lane markings 160, ego 200, other vehicles
and obstacles 255.

The static layer (drivable area and markings) is rasterised once per road layout and cached;
each step only crops it and stamps the vehicles (no pygame).
"""

from __future__ import annotations

from collections import OrderedDict
from hashlib import blake2b

import math

import numpy as np
from numba import njit
from highway_env.road.lane import LineType

from holo_env.lane_graph import LaneGraph

OFFROAD, ROAD, MARKING, EGO, OTHER = 0, 90, 160, 200, 255
STRIPE_LENGTH, STRIPE_PERIOD = 3.0, 8.0  # [m] dashes of a striped line, as drawn by highway-env
_CACHE_SIZE = 64
_static_cache: OrderedDict = OrderedDict()


def ego_pixel(position, scale: float) -> np.ndarray:
    """World pixel ``(ix, iy)`` containing ``position`` ``(..., 2)``; shifts of it move the view."""
    return np.floor(np.asarray(position) / scale).astype(np.int64)


class StaticLayer:
    """The rasterised road of one layout: ``pixels[iy - origin[1], ix - origin[0]]``."""

    def __init__(self, graph: LaneGraph, scale: float, pad: int):
        self.scale = scale
        lo, hi = graph.bounds
        self.origin = np.floor(lo / scale).astype(np.int64) - pad
        shape = (np.floor(hi / scale).astype(np.int64) + pad + 1) - self.origin
        self.pixels = np.full((shape[1], shape[0]), OFFROAD, dtype=np.uint8)
        markings = []
        for lane in range(graph.num_lanes):
            markings.append(self._rasterise_lane(graph, lane))
        for rows, cols in markings:  # markings on top of every lane's drivable area
            self.pixels[rows, cols] = MARKING

    def _rasterise_lane(self, graph: LaneGraph, lane: int):
        outline = graph.outline[lane]
        half_width = 0.5 * graph.widths[lane]
        lo = outline.min(0) - half_width - self.scale
        hi = outline.max(0) + half_width + self.scale
        ix = np.arange(np.floor(lo[0] / self.scale), np.floor(hi[0] / self.scale) + 1).astype(np.int64)
        iy = np.arange(np.floor(lo[1] / self.scale), np.floor(hi[1] / self.scale) + 1).astype(np.int64)
        gx, gy = np.meshgrid(ix, iy)
        centres = (np.stack([gx.ravel(), gy.ravel()], -1) + 0.5) * self.scale  # (P, 2)
        proj = graph.project_on_lane(centres, lane)
        rows = gy.ravel() - self.origin[1]
        cols = gx.ravel() - self.origin[0]
        road = proj.distance <= half_width
        self.pixels[rows[road], cols[road]] = ROAD

        inside = (proj.s > 0) & (proj.s < graph.lengths[lane])
        band = 0.5 * self.scale
        line = np.zeros(len(centres), dtype=bool)
        for side, sign in ((0, -1.0), (1, 1.0)):
            kind = graph.line_types[lane][side]
            if kind == LineType.NONE:
                continue
            on = inside & (np.abs(proj.d - sign * half_width) <= band)
            if kind == LineType.STRIPED:
                on &= np.mod(proj.s, STRIPE_PERIOD) < STRIPE_LENGTH
            line |= on
        return rows[line], cols[line]


def static_layer(graph: LaneGraph, scale: float, pad: int) -> StaticLayer:
    """The cached static layer of a layout (keyed by the exact lane geometry)."""
    digest = blake2b(digest_size=16)
    for array in (graph.seg_start, graph.seg_end, graph.seg_centre, graph.seg_radius, graph.widths,
                  graph.line_types.astype(np.int64)):
        digest.update(np.ascontiguousarray(array).tobytes())
    key = (digest.hexdigest(), scale, pad)
    layer = _static_cache.get(key)
    if layer is None:
        layer = StaticLayer(graph, scale, pad)
        _static_cache[key] = layer
        if len(_static_cache) > _CACHE_SIZE:
            _static_cache.popitem(last=False)
    else:
        _static_cache.move_to_end(key)
    return layer


class BirdsEyeView:
    """Renders ``(1, size, size)`` uint8 images of one layout.

    :param graph: the layout's lane graph.
    :param size: image side [px].
    :param scale: [m/px].
    """

    def __init__(self, graph: LaneGraph, size: int = 80, scale: float = 1.0):
        self.size, self.scale = size, scale
        self.layer = static_layer(graph, scale, pad=size // 2 + 2)
        self._stamp_radius = -1
        self._stamp_offsets = np.zeros((0, 2), dtype=np.int64)

    def _offsets(self, sizes: np.ndarray) -> np.ndarray:
        """``(P, 2)`` pixel offsets around an object's pixel that cover the largest object."""
        radius = int(np.ceil(0.5 * np.hypot(*sizes.max(0)) / self.scale)) + 1
        if radius > self._stamp_radius:
            r = np.arange(-radius, radius + 1)
            ox, oy = np.meshgrid(r, r)
            self._stamp_radius, self._stamp_offsets = radius, np.stack([ox.ravel(), oy.ravel()], -1)
        return self._stamp_offsets

    def static_view(self, center_pixel: np.ndarray) -> np.ndarray:
        """``(size, size)`` crop of the static layer centred on world pixel ``center_pixel``."""
        n, half = self.size, self.size // 2
        layer = self.layer
        r0 = center_pixel[1] - half - layer.origin[1]
        c0 = center_pixel[0] - half - layer.origin[0]
        h, w = layer.pixels.shape
        if 0 <= r0 and r0 + n <= h and 0 <= c0 and c0 + n <= w:
            return layer.pixels[r0:r0 + n, c0:c0 + n].copy()
        view = np.full((n, n), OFFROAD, dtype=np.uint8)  # the ego left the rasterised map
        rs, cs = max(r0, 0), max(c0, 0)
        re, ce = min(r0 + n, h), min(c0 + n, w)
        if rs < re and cs < ce:
            view[rs - r0:re - r0, cs - c0:ce - c0] = layer.pixels[rs:re, cs:ce]
        return view

    def render(self, ego_position, positions, headings, sizes, values) -> np.ndarray:
        """The full image.

        :param ego_position: ``(2,)`` [m], the view centre.
        :param positions: ``(N, 2)`` [m] centres of the objects to draw (ego included).
        :param headings: ``(N,)`` [rad]; ``sizes``: ``(N, 2)`` ``[length, width]`` [m].
        :param values: ``(N,)`` grey level of each object, drawn in order (later on top).
        :return: ``(1, size, size)`` uint8.
        """
        center = ego_pixel(ego_position, self.scale)
        view = self.static_view(center)
        if len(positions):
            self._stamp(view, center, np.asarray(positions), np.asarray(headings),
                        np.asarray(sizes), np.asarray(values))
        return view[None]

    def _stamp(self, view, center, positions, headings, sizes, values):
        self._offsets(sizes)  # grows the stamp radius to cover the largest object
        _stamp_boxes(view, center[0], center[1], self.size // 2, self._stamp_radius, self.scale,
                     ego_pixel(positions, self.scale), positions.astype(float), headings.astype(float),
                     sizes.astype(float), values.astype(np.uint8))


@njit(cache=True)
def _stamp_boxes(view, center_x, center_y, half, radius, scale, pixels, positions, headings, sizes, values):
    """Draw each box (centre ``positions`` ``(N, 2)`` in world pixel ``pixels``, ``headings``,
    ``sizes`` ``[length, width]``) into ``view`` centred on world pixel ``(center_x, center_y)``: every
    pixel within ``radius`` of its own whose centre lies inside the box gets its ``values`` entry,
    later boxes over earlier ones. Boxes whose pixel is farther than ``half + radius`` from the
    centre on either axis are skipped."""
    n = view.shape[0]
    for i in range(len(positions)):
        px, py = pixels[i, 0], pixels[i, 1]
        if abs(px - center_x) > half + radius or abs(py - center_y) > half + radius:
            continue
        c, s = math.cos(headings[i]), math.sin(headings[i])
        half_length, half_width = 0.5 * sizes[i, 0], 0.5 * sizes[i, 1]
        for oy in range(-radius, radius + 1):
            row = py + oy - center_y + half
            if row < 0 or row >= n:
                continue
            rel_y = (py + oy + 0.5) * scale - positions[i, 1]
            for ox in range(-radius, radius + 1):
                col = px + ox - center_x + half
                if col < 0 or col >= n:
                    continue
                rel_x = (px + ox + 0.5) * scale - positions[i, 0]
                if abs(c * rel_x + s * rel_y) <= half_length and abs(-s * rel_x + c * rel_y) <= half_width:
                    view[row, col] = values[i]
