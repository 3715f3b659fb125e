"""PNG previews of a fitted asset, for a QA reviewer: which collider is wrong, at a glance.

Three files next to ``report.json`` (:func:`write_previews`):

- ``preview_front.png`` / ``preview_side.png``: orthographic views of the bind-pose mesh with
  every capsule drawn over it (the projection of a capsule under an orthographic camera is a
  stadium: the segment's projection widened by the radius), filled translucent and outlined in
  the colour of its worst QA severity -- ok green, warning amber, error red. Flagged capsules
  are drawn last (on top) and labelled; the footer lists them with their issue codes.
- ``preview_frames.png``: a contact sheet, one row per clip (at most :data:`SHEET_ROWS`; the
  clips that QA issues name come first), :data:`SHEET_COLUMNS` evenly spaced frames per row,
  each the skinned mesh with the capsules where UsdSkel puts them on that frame. Not written
  for a rig without animation.

Views: ``front`` looks at the character from +Z for a Y-up rig, from -Y for a Z-up rig (the
glTF / Mixamo and Blender conventions for the side a character faces); ``side`` from +X.

Rendering is headless numpy + Pillow: triangles are scan-converted (spans per pixel row,
depth from each triangle's plane) into a z-buffer, flat Lambert shading with both faces lit
(inconsistent winding does not matter); then the capsules are drawn with Pillow at twice the
resolution and box-filtered down (antialiased outlines). What keeps it cheap (the pictures
are the same pixels as a straightforward implementation's): the contact sheet's tiles go
through one z-buffer pass (copies of one triangle list), only the box the capsules touch is
supersampled, triangles are scanned in chunks whose temporaries glibc reuses instead of
page-faulting them in (most operations in place, gathers without bounds checks), only the
triangles nearest somewhere are shaded, and the PNGs are written with unfiltered rows
(:func:`save_png`).
"""

from __future__ import annotations

import functools
import math
import struct
import threading
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from worker.core import transforms as tf
from worker.core.fitting import CapsuleFit
from worker.core.geometry import capsule_endpoints, column_range
from worker.core.influences import concatenate_influences
from worker.core.precision import stored_animations
from worker.core.qa.motion import sample_frames
from worker.core.qa.overlaps import collider_transforms
from worker.core.rig import Animation, Rig, triangles
from worker.core.skinning import BlendMatrix

if TYPE_CHECKING:
    from PIL import Image as PILImage
    from PIL import ImageFont

    from worker.core.qa.results import QAResult

PREVIEW_SIZE = (640, 800)
"""(width, height) of ``preview_front.png`` and ``preview_side.png``."""
TILE_SIZE = (240, 300)
"""(width, height) of one contact-sheet tile."""
SHEET_COLUMNS = 4
SHEET_ROWS = 3
HEADER = 34
"""Height of the title strip (views and contact sheet)."""
FOOTER = 132
"""Height of the legend strip of the views."""

COLOURS: dict[str, tuple[int, int, int]] = {
    "ok": (34, 160, 64),
    "warning": (255, 170, 0),
    "error": (222, 30, 30),
}
BACKGROUND = (247, 247, 245)
MESH_COLOUR = np.array([196.0, 200.0, 208.0])
FILES = {"front": "preview_front.png", "side": "preview_side.png", "frames": "preview_frames.png"}
_SUPERSAMPLE = 2
_RANK = {"ok": 0, "warning": 1, "error": 2}


def sheet_size(rows: int) -> tuple[int, int]:
    """(width, height) of ``preview_frames.png`` with ``rows`` clip rows."""
    return TILE_SIZE[0] * SHEET_COLUMNS, HEADER + TILE_SIZE[1] * rows


# --------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class View:
    """An orthographic view: screen right, screen up and the direction toward the viewer."""

    name: str
    right: tuple[float, float, float]
    up: tuple[float, float, float]
    toward: tuple[float, float, float]
    label: str


def views(up_axis: str) -> dict[str, View]:
    """The ``front`` and ``side`` views of a rig with this up axis (see the module docstring)."""
    if up_axis == "Z":
        return {"front": View("front", (1, 0, 0), (0, 0, 1), (0, -1, 0), "front, from -Y"),
                "side": View("side", (0, 1, 0), (0, 0, 1), (1, 0, 0), "side, from +X")}
    return {"front": View("front", (1, 0, 0), (0, 1, 0), (0, 0, 1), "front, from +Z"),
            "side": View("side", (0, 0, -1), (0, 1, 0), (1, 0, 0), "side, from +X")}


@dataclass(frozen=True)
class Camera:
    """Rig space -> pixels (x right, y down) of one picture area."""

    view: View
    scale: float
    """Pixels per rig unit."""
    cx: float
    cy: float
    """Pixel position of the framed box's centre."""
    mid_u: float
    mid_v: float
    """Screen coordinates (rig units) of that centre."""

    def screen(self, points: NDArray[np.floating]) -> NDArray[np.float64]:
        """(..., 2) screen coordinates (rig units) of (..., 3) points."""
        basis = np.array([self.view.right, self.view.up], dtype=np.float64).T
        return np.asarray(np.asarray(points, dtype=np.float64) @ basis, dtype=np.float64)

    def project(self, points: NDArray[np.floating]) -> NDArray[np.float64]:
        """(..., 2) pixel coordinates of (..., 3) rig-space points."""
        uv = self.screen(points)
        x = self.cx + (uv[..., 0] - self.mid_u) * self.scale
        y = self.cy - (uv[..., 1] - self.mid_v) * self.scale
        return np.stack([x, y], axis=-1)

    def depth(self, points: NDArray[np.floating]) -> NDArray[np.float64]:
        """Distance toward the viewer (larger is nearer)."""
        return np.asarray(np.asarray(points, dtype=np.float64) @ np.array(self.view.toward,
                                                                          dtype=np.float64))


def frame_camera(view: View, points: NDArray[np.floating], starts: NDArray[np.floating],
                 ends: NDArray[np.floating], radii: NDArray[np.floating],
                 box: tuple[int, int, int, int], margin: float = 0.04) -> Camera:
    """The camera that fits the mesh and every capsule into pixel box ``(x0, y0, x1, y1)``."""
    pts = np.asarray(points).reshape(-1, 3)
    basis = np.array([view.right, view.up], dtype=np.float64)
    if len(pts) and (np.count_nonzero(basis, axis=1) == 1).all():
        # Screen axes along rig axes: the extremes of the projection are the projections of
        # the extremes of the box (a few corners instead of every point).
        box_lo, box_hi = column_range(pts)
        pts = np.array([[(box_lo, box_hi)[(c >> k) & 1][k] for k in range(3)] for c in range(8)])
    uv = [Camera(view, 1, 0, 0, 0, 0).screen(np.asarray(pts, dtype=np.float64))]
    r = np.asarray(radii, dtype=np.float64)[:, None]
    for ends_ in (starts, ends):
        s = Camera(view, 1, 0, 0, 0, 0).screen(np.asarray(ends_, dtype=np.float64).reshape(-1, 3))
        uv += [s - r, s + r]
    allv = np.concatenate([u for u in uv if len(u)]) if any(len(u) for u in uv) else np.zeros((1, 2))
    lo, hi = allv.min(axis=0), allv.max(axis=0)
    span = np.maximum(hi - lo, 1e-12)
    x0, y0, x1, y1 = box
    width, height = (x1 - x0) * (1 - 2 * margin), (y1 - y0) * (1 - 2 * margin)
    scale = float(min(width / span[0], height / span[1]))
    mid = (lo + hi) / 2
    return Camera(view, scale, (x0 + x1) / 2, (y0 + y1) / 2, float(mid[0]), float(mid[1]))


# --------------------------------------------------------------------------------------------
# Mesh rasterization
# --------------------------------------------------------------------------------------------

_MAX_CANDIDATES = 1 << 16
"""Candidate pixels per batch of spans (see :data:`_CHUNK`)."""
_NONE = np.iinfo(np.int64).max
"""An empty z-buffer cell."""
_BACKGROUND_RGBX = int(np.array([*BACKGROUND, 255], dtype=np.uint8).view("<u4")[0])
""":data:`BACKGROUND` as one little-endian RGBX word (how the pictures are assembled)."""


@dataclass
class _Hits:
    """What a z-buffer pass found: per covered pixel the nearest triangle.

    ``pixels`` index the stacked images (``image * height * width + row * width + column``);
    ``nearest`` index ``live``, the triangles that reached the span stage, whose depth-plane
    slopes (depth units per pixel) ``dzdx``/``dzdy`` are kept for the shading.
    """

    pixels: NDArray[np.int64]
    """(k,) covered pixels."""
    nearest: NDArray[np.int64]
    """(k,) into ``live``."""
    live: NDArray[np.int64]
    """(l,) rows of the triangles."""
    dzdx: NDArray[np.float64]
    """(l,)"""
    dzdy: NDArray[np.float64]
    """(l,)"""


def _sort3(ya: NDArray[np.float64], xa: NDArray[np.float64], yb: NDArray[np.float64],
           xb: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
    """One compare-exchange of a sorting network: the pair ordered by ``y`` (ties keep their
    order, so three of them sort as a stable argsort would).

    The ``x`` are exchanged by their bits (xor with their difference where ``swap``, zero
    elsewhere): the same values as ``np.where(swap, xb, xa)``, without its branch per
    element, which the random order of the corners mispredicts (about twice as fast).
    """
    swap = yb < ya
    bits_a, bits_b = xa.view(np.int64), xb.view(np.int64)
    diff = bits_a ^ bits_b
    diff *= swap
    return (np.minimum(ya, yb), (bits_a ^ diff).view(np.float64), np.maximum(ya, yb),
            (bits_b ^ diff).view(np.float64))


_CHUNK = 1 << 13
"""Triangles scan-converted at a time: the temporaries of a chunk stay a few hundred KiB,
which glibc keeps on its heap for the next chunk; larger ones it maps fresh and returns on
free, and the next call page-faults them in again (measured: most of the time of a pass
over 200k triangles)."""


_MEMORY = threading.local()


def _zbuffer_memory(size: int) -> NDArray[np.int64]:
    """A z-buffer of ``size`` empty cells, in memory kept per thread across calls: at most
    the largest picture's (a contact sheet's, 7 MB), page-faulted in once, not on every
    picture. The kept memory is all empty between calls: :func:`_zbuffer` empties the cells
    it wrote when it is done with them (a few per cent of the cells), instead of every cell
    being filled here."""
    held = getattr(_MEMORY, "zbuf", None)
    if held is None or len(held) < size:
        held = np.full(size, _NONE, dtype=np.int64)
        _MEMORY.zbuf = held
    zbuf: NDArray[np.int64] = held[:size]
    return zbuf


def _zbuffer(x: NDArray[np.float64], y: NDArray[np.float64], z: NDArray[np.float64],
             tris: NDArray[np.integer], size: tuple[int, int], copies: int = 1,
             stride: int = 0) -> _Hits:
    """Scan-convert triangles into a z-buffer (nearest = largest ``z``).

    Parameters
    ----------
    x, y : (n,) float64
        Pixel coordinates of the points (x right, y down; pixel ``(c, r)`` has its centre at
        ``(c + 0.5, r + 0.5)``), in the coordinates of the triangle's own image.
    z : (n,) float64
        Depth toward the viewer.
    tris : (t, 3) int
    size : (width, height)
        Of every image; a triangle is clipped to its own.
    copies, stride : int
        The triangles are drawn ``copies`` times, copy ``k`` with its corners ``k * stride``
        points on, into the ``k``-th of ``copies`` stacked images; triangle row ``k * t + i``
        (in :attr:`_Hits.live`) is copy ``k`` of ``tris[i]``. The contact sheet's tiles: one
        pass, without a (copies * t, 3) array of triangles.
    """
    width, height = size
    tri = np.asarray(tris, dtype=np.int64)
    none = np.zeros(0, dtype=np.int64)
    if len(tri) == 0 or len(x) == 0:
        return _Hits(none, none, none, np.zeros(0), np.zeros(0))
    zlo, zhi = float(z.min()), float(z.max())
    zscale = (2 ** 30 - 1) / (zhi - zlo) if zhi > zlo else 0.0
    zbuf = _zbuffer_memory(copies * width * height)
    # The corners are gathered without bounds checks (:func:`_scan`): an index out of range
    # raises here, as the checked gathers did.
    if int(tri.max()) + (copies - 1) * stride >= len(x) or int(tri.min()) < -len(x):
        raise IndexError(f"a triangle corner is out of bounds for {len(x)} points")
    # Corner-major (3, t): a chunk's corners are one contiguous (3, c) array (its copy's).
    corners = np.ascontiguousarray(tri.T)
    pieces = []
    done = 0
    try:
        for copy in range(copies):
            for lo in range(0, len(tri), _CHUNK):
                corner = corners[:, lo:lo + _CHUNK] + copy * stride
                found = _scan(x, y, z, corner, size, copy * width * height, zbuf, zhi, zscale,
                              done)
                pieces.append((found[0] + (copy * len(tri) + lo), found[1], found[2]))
                done += len(found[0])
        pixels = np.flatnonzero(zbuf != _NONE)
        nearest = np.take(zbuf, pixels)
        zbuf[pixels] = _NONE  # empty again for the next call
    except BaseException:
        zbuf.fill(_NONE)
        raise
    nearest &= 0xFFFFFFFF
    live, dzdx, dzdy = (np.concatenate([piece[k] for piece in pieces]) for k in range(3))
    return _Hits(pixels, nearest, live, dzdx, dzdy)


def _scan(x: NDArray[np.float64], y: NDArray[np.float64], z: NDArray[np.float64],
          corner: NDArray[np.int64], size: tuple[int, int], first_pixel: int,
          zbuf: NDArray[np.int64], zhi: float, zscale: float, offset: int
          ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """One chunk of :func:`_zbuffer` into ``zbuf``: triangles ``corner`` (3, c) (row ``k``:
    corner ``k`` of each) into the image that starts at pixel ``first_pixel``; its live
    triangles are numbered from ``offset`` in the keys. Returns the live columns of
    ``corner`` and their depth-plane slopes.

    Written for a chunk's few thousand items, where numpy's fixed costs per call and a
    fresh output array per operation weigh: results go into arrays already at hand
    (``out=``, in-place operators: the same operations on the same operands, so the same
    values), and every gather is ``np.take`` in "clip" or "wrap" mode (the indices are in
    range by construction, the points' checked by :func:`_zbuffer`; the default mode's
    bounds check makes it about twice as slow).
    """
    width, height = size
    # (3, c) corner arrays: 1-D gathers, contiguous rows.
    cx = np.take(x, corner, mode="wrap")  # negative from the end, as np.take's default
    cy = np.take(y, corner, mode="wrap")
    # Cull first: a triangle whose box holds no pixel centre covers no pixel (at one cell
    # per pixel, most triangles of a dense mesh are such slivers), nor does a flat one.
    row_lo = _bound(np.minimum, cy, np.ceil, np.maximum, 0)
    row_hi = _bound(np.maximum, cy, np.floor, np.minimum, height - 1)
    col_lo = _bound(np.minimum, cx, np.ceil, np.maximum, 0)
    col_hi = _bound(np.maximum, cx, np.floor, np.minimum, width - 1)
    area2 = cx[1] - cx[0]
    area2 *= cy[2] - cy[0]
    area2 -= (cy[1] - cy[0]) * (cx[2] - cx[0])
    keep = row_hi >= row_lo
    keep &= col_hi >= col_lo
    keep &= np.abs(area2) > 1e-12
    live = np.flatnonzero(keep)
    if len(live) == 0:
        return live, np.zeros(0), np.zeros(0)
    # np.take along an axis: several times faster than cx[:, live] (advanced indexing).
    cx, cy = np.take(cx, live, axis=1, mode="clip"), np.take(cy, live, axis=1, mode="clip")
    cz = np.take(z, np.take(corner, live, axis=1, mode="clip"), mode="wrap")
    area2 = np.take(area2, live, mode="clip")
    row_lo, row_hi = np.take(row_lo, live, mode="clip"), np.take(row_hi, live, mode="clip")
    # Depth from each triangle's plane z = A x + B y + C (no per-pixel edge functions).
    ex1, ey1, ez1 = cx[1] - cx[0], cy[1] - cy[0], cz[1] - cz[0]
    ex2, ey2, ez2 = cx[2] - cx[0], cy[2] - cy[0], cz[2] - cz[0]
    plane_a = ey1 * ez2
    plane_a -= ez1 * ey2
    np.negative(plane_a, out=plane_a)
    plane_a /= area2
    plane_b = ez1 * ex2
    plane_b -= ex1 * ez2
    np.negative(plane_b, out=plane_b)
    plane_b /= area2
    plane_c = plane_a * cx[0]
    np.subtract(cz[0], plane_c, out=plane_c)
    plane_c -= np.multiply(plane_b, cy[0], out=ex1)
    del ex1, ey1, ez1, ex2, ey2, ez2, area2, cz

    # Corners sorted by y (top 0, middle 1, bottom 2) by a three-exchange network (an
    # argsort along the short axis costs several times more). On every pixel row the long
    # edge 0-2 bounds the span on one side, edge 0-1 (rows above the middle corner) or 1-2
    # (the rest) on the other: each triangle is two trapezoids, an upper and a lower one,
    # each with one pair of edges, so only the covered pixels are generated.
    y0, x0, y1, x1 = _sort3(cy[0], cx[0], cy[1], cx[1])
    y1, x1, y2, x2 = _sort3(y1, x1, cy[2], cx[2])
    y0, x0, y1, x1 = _sort3(y0, x0, y1, x1)
    s02 = _slope(x0, y0, x2, y2)
    count = len(live)
    # A row's span lies between the long edge and the short edge of its half: edge 0-1
    # above the middle corner (row r with r + 0.5 < y1, i.e. r < ceil(y1 - 0.5)), edge 1-2
    # below. The short edges of both halves side by side: half h of triangle i at
    # h * count + i (copies of rows, not strided interleaving).
    mid_row = y1 - 0.5
    np.ceil(mid_row, out=mid_row)
    edge_x = np.concatenate([x0, x1])
    edge_y = np.concatenate([y0, y1])
    edge_s = np.concatenate([_slope(x0, y0, x1, y1), _slope(x1, y1, x2, y2)])
    rows = row_hi - row_lo
    rows += 1
    counts = rows.astype(np.int64)  # >= 1: a live triangle's box holds a pixel row
    spans = int(counts.sum())
    # Span -> its triangle: the one expansion; the rest are gathers through it (np.repeat
    # of a few items each costs several times a gather). Rows in order, triangle by
    # triangle: the spans of the upper half, then the lower's.
    owner = np.repeat(np.arange(count), counts)
    start_row = np.cumsum(counts)
    start_row -= counts
    start_row -= row_lo.astype(np.int64)
    row = np.arange(spans)
    row -= np.take(start_row, owner, mode="clip")
    lower = row >= np.take(mid_row, owner, mode="clip")
    trap = lower.view(np.int8).astype(np.int64)
    trap *= count
    trap += owner
    yc = row.astype(np.float64)
    yc += 0.5
    x_long = np.take(y0, owner, mode="clip")
    np.subtract(yc, x_long, out=x_long)
    x_long *= np.take(s02, owner, mode="clip")
    x_long += np.take(x0, owner, mode="clip")
    x_short = np.take(edge_y, trap, mode="clip")
    np.subtract(yc, x_short, out=x_short)
    x_short *= np.take(edge_s, trap, mode="clip")
    x_short += np.take(edge_x, trap, mode="clip")
    del trap
    edge = np.minimum(x_long, x_short)
    edge -= 0.5
    np.ceil(edge, out=edge)
    np.maximum(edge, 0, out=edge)
    span_lo = edge.astype(np.int64)
    np.maximum(x_long, x_short, out=edge)
    edge -= 0.5
    np.floor(edge, out=edge)
    np.minimum(edge, width - 1, out=edge)
    runs = edge.astype(np.int64)
    del x_long, x_short, edge
    runs -= span_lo
    runs += 1
    np.maximum(runs, 0, out=runs)
    # Per span its first pixel and that pixel's depth; a pixel is a step along its span.
    base = row
    base *= width
    base += span_lo
    if first_pixel:
        base += first_pixel
    span_a = np.take(plane_a, owner, mode="clip")
    base_depth = span_lo.astype(np.float64)
    base_depth += 0.5
    base_depth *= span_a
    yc *= np.take(plane_b, owner, mode="clip")
    base_depth += yc
    base_depth += np.take(plane_c, owner, mode="clip")
    del yc, span_lo
    owner += offset
    ends = np.cumsum(runs)
    begins = ends - runs
    start = 0
    while start < len(runs):
        # A batch of whole spans with at most _MAX_CANDIDATES pixels.
        lo = int(begins[start])
        stop = max(int(np.searchsorted(ends, lo + _MAX_CANDIDATES, side="right")), start + 1)
        span = np.repeat(np.arange(start, stop), runs[start:stop])
        step = np.arange(lo, int(ends[stop - 1]))
        step -= np.take(begins, span, mode="clip")
        depth = np.take(span_a, span, mode="clip")
        depth *= step
        depth += np.take(base_depth, span, mode="clip")
        # Nearest first: key = quantized (far - depth), then the triangle (index in live).
        np.subtract(zhi, depth, out=depth)
        depth *= zscale
        np.clip(depth, 0, 2 ** 30 - 1, out=depth)
        key = depth.astype(np.int64)
        key <<= 32
        key |= np.take(owner, span, mode="clip")
        step += np.take(base, span, mode="clip")
        np.minimum.at(zbuf, step, key)
        start = stop
    return live, plane_a, plane_b


def _bound(pick: np.ufunc, corners: NDArray[np.float64], rounding: np.ufunc, clamp: np.ufunc,
           limit: int) -> NDArray[np.float64]:
    """``clamp(rounding(pick(pick(c0, c1), c2) - 0.5), limit)`` of (3, t) ``corners``: the
    first or last pixel row (column) whose centre a triangle's box holds."""
    out: NDArray[np.float64] = pick(corners[0], corners[1])
    pick(out, corners[2], out=out)
    out -= 0.5
    rounding(out, out=out)
    clamp(out, limit, out=out)
    return out


def _slope(xk: NDArray[np.float64], yk: NDArray[np.float64], xm: NDArray[np.float64],
           ym: NDArray[np.float64]) -> NDArray[np.float64]:
    """dx/dy of the edges from (xk, yk) to (xm, ym), 0 for a horizontal one (only its own
    row, where the other edges bound): the values of ``np.where(flat, 0, dx / np.where(flat,
    1, dy))``, by masked writes in place instead of two selects that take a branch per
    element."""
    dy = ym - yk
    flat = dy == 0
    any_flat = bool(flat.any())
    if any_flat:
        np.putmask(dy, flat, 1.0)
    out = xm - xk
    out /= dy
    if any_flat:
        np.putmask(out, flat, 0.0)
    return out


def _shade(dzdx: NDArray[np.float64], dzdy: NDArray[np.float64],
           scale: float | NDArray[np.float64]) -> NDArray[np.uint32]:
    """(k,) RGBX words of triangles with these depth-plane slopes (k,): flat Lambert shading
    ``|n . light|`` (two-sided), the light from the viewer, a little up and left.

    The normal comes from the depth plane: with x = scale * u and y = -scale * v (screen
    coordinates u, v along ``view.right``/``view.up``), the surface z(u, v) has the normal
    (-A scale, B scale, 1) in the (right, up, toward) frame, the light there has the
    components (-0.3, 0.45, 1) -- the views' axes are orthonormal. ``scale``: pixels per rig
    unit, one per triangle (k,) when they come from differently framed images.
    """
    light = np.array([-0.3, 0.45, 1.0])
    light /= np.linalg.norm(light)
    du = dzdx * scale
    dv = dzdy * scale
    shade = 0.42 + 0.58 * np.abs(light[2] - light[0] * du + light[1] * dv) / np.sqrt(
        du * du + dv * dv + 1.0)
    words = np.full(len(shade), 255 << 24, dtype=np.uint32)
    for channel in range(3):
        level = np.clip(MESH_COLOUR[channel] * shade, 0, 255).astype(np.uint32)
        words |= level << (8 * channel)
    return words


def _canvas(size: tuple[int, int], images: int = 1) -> NDArray[np.uint32]:
    """(images, height, width) little-endian RGBX words, all :data:`BACKGROUND`."""
    width, height = size
    return np.full((images, height, width), _BACKGROUND_RGBX, dtype="<u4")


def _paint(canvas: NDArray[np.uint32], hits: _Hits, scale: float | NDArray[np.float64],
           per_image: int = 0) -> None:
    """The nearest triangle's colour (:func:`_shade`) into every covered pixel of ``canvas``
    (stacked images).

    Only the triangles nearest at some pixel are shaded (on a dense mesh most live ones are
    hidden or cover no pixel centre). ``scale``: pixels per rig unit, or (images,) of them
    for triangle rows ``per_image`` to an image (:func:`_zbuffer`'s copies).
    """
    shown = np.zeros(len(hits.live), dtype=bool)
    shown[hits.nearest] = True
    which = np.flatnonzero(shown)
    if per_image:
        scale = np.take(np.asarray(scale), np.take(hits.live, which) // per_image)
    words = np.zeros(len(hits.live), dtype=np.uint32)
    words[which] = _shade(np.take(hits.dzdx, which), np.take(hits.dzdy, which), scale)
    flat = canvas.reshape(-1)
    flat[hits.pixels] = np.take(words, hits.nearest)


def _as_rgb(canvas: NDArray[np.uint32]) -> NDArray[np.uint8]:
    """(..., 3) uint8 view of RGBX words."""
    return canvas.view(np.uint8).reshape(*canvas.shape, 4)[..., :3]


def rasterize(camera: Camera, points: NDArray[np.floating], tris: NDArray[np.integer],
              size: tuple[int, int]) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Flat-shaded z-buffered rendering of a triangle mesh.

    Parameters
    ----------
    camera : Camera
    points : (n, 3) float
        Rig-space points.
    tris : (t, 3) int
    size : (width, height)

    Returns
    -------
    rgb : (height, width, 3) uint8
        Shaded mesh over :data:`BACKGROUND`.
    covered : (height, width) bool
        Pixels the mesh covers.
    """
    canvas, hits = _render(camera, points, tris, size)
    width, height = size
    covered = np.zeros(width * height, dtype=bool)
    covered[hits.pixels] = True
    return _as_rgb(canvas[0]), covered.reshape(height, width)


def _render(camera: Camera, points: NDArray[np.floating], tris: NDArray[np.integer],
            size: tuple[int, int]) -> tuple[NDArray[np.uint32], _Hits]:
    """:func:`rasterize` as (1, height, width) RGBX words, and the z-buffer's findings."""
    pts = np.asarray(points, dtype=np.float64)
    xy = camera.project(pts)
    hits = _zbuffer(np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]),
                    camera.depth(pts), tris, size)
    canvas = _canvas(size)
    _paint(canvas, hits, camera.scale)
    return canvas, hits


# --------------------------------------------------------------------------------------------
# Capsules and text
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=16)
def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    """Pillow's default font at ``size`` (loaded once per process: Pillow decodes the
    embedded font on every ``load_default``)."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow without FreeType: the bitmap font
        return ImageFont.load_default()


@functools.lru_cache(maxsize=4096)
def _text_length(font: ImageFont.FreeTypeFont | ImageFont.ImageFont, text: str) -> float:
    """``ImageDraw.textlength`` of ``text`` in ``font`` on an RGB picture (a font's own
    measure, the same on every such picture), remembered: the views, the footers' fitting
    loops and the labels measure the same strings again."""
    from PIL import Image, ImageDraw

    return float(ImageDraw.Draw(Image.new("RGB", (1, 1))).textlength(text, font=font))


@functools.lru_cache(maxsize=1024)
def _text_box(font: ImageFont.FreeTypeFont | ImageFont.ImageFont, text: str, stroke: int
              ) -> tuple[float, float, float, float]:
    """``ImageDraw.textbbox`` of ``text`` at (0, 0) with a ``stroke`` (the font's own box of
    the string, shifted by the position), remembered: both views place the same labels."""
    from PIL import Image, ImageDraw

    box = ImageDraw.Draw(Image.new("RGB", (1, 1))).textbbox((0, 0), text, font=font,
                                                           stroke_width=stroke)
    return float(box[0]), float(box[1]), float(box[2]), float(box[3])


def stadium(a: NDArray[np.floating], b: NDArray[np.floating], radius: float, steps: int = 14
            ) -> list[tuple[float, float]]:
    """Outline of the stadium ``{p : dist(p, segment ab) <= radius}`` in 2D (a circle when
    ``a == b``), as a closed polygon."""
    a2, b2 = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    d = b2 - a2
    length = float(np.hypot(d[0], d[1]))
    if length < 1e-9:
        angles = np.linspace(0, 2 * np.pi, 4 * steps, endpoint=False)
        ring = a2 + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        return [(float(x), float(y)) for x, y in ring]
    base = math.atan2(d[1], d[0])
    half = np.linspace(-np.pi / 2, np.pi / 2, steps + 1)
    caps = []
    for centre, angles in ((b2, base + half), (a2, base + half + np.pi)):
        caps.append(centre + radius * np.stack([np.cos(angles), np.sin(angles)], axis=1))
    return [(float(x), float(y)) for x, y in np.concatenate(caps)]


def _stadium_outlines(a: NDArray[np.float64], b: NDArray[np.float64], radii: NDArray[np.float64],
                      steps: int = 14) -> list[NDArray[np.float64]]:
    """:func:`stadium` of every capsule at once, each as a flat ``[x0, y0, x1, y1, ...]``
    array.

    Parameters
    ----------
    a, b : (p, 2) float
    radii : (p,) float
    """
    d = b - a
    base = np.arctan2(d[:, 1], d[:, 0])
    half = np.linspace(-np.pi / 2, np.pi / 2, steps + 1)
    angles = np.concatenate([base[:, None] + half, base[:, None] + half + np.pi], axis=1)
    centres = np.concatenate([np.repeat(b[:, None], steps + 1, axis=1),
                              np.repeat(a[:, None], steps + 1, axis=1)], axis=1)
    ring = centres + radii[:, None, None] * np.stack([np.cos(angles), np.sin(angles)], axis=2)
    flat = list(ring.reshape(len(a), -1))
    spheres = np.flatnonzero(np.hypot(d[:, 0], d[:, 1]) < 1e-9)
    if len(spheres):  # a circle: stadium()'s, without its list of tuples
        around = np.linspace(0, 2 * np.pi, 4 * steps, endpoint=False)
        unit = np.stack([np.cos(around), np.sin(around)], axis=1)
        for i in spheres:
            flat[i] = (a[i] + float(radii[i]) * unit).ravel()
    return flat


@dataclass
class _Overlay:
    """The capsules (and labels) of one picture, laid out at :data:`_SUPERSAMPLE` times its
    pixels, in drawing order, with the box they touch (:func:`_overlay`)."""

    shapes: list[tuple[NDArray[np.float64], NDArray[np.float64], tuple[int, int, int],
                       bool, int]]
    """Per capsule: flat outline, (4,) axis segment, colour, flagged, outline width."""
    texts: list[tuple[float, float, str, tuple[int, int, int]]]
    """Per placed label: position, text, colour."""
    box: tuple[float, float, float, float]
    """(x0, y0, x1, y1), supersampled pixels: nothing is drawn outside."""


_LABEL_STROKE = 3 * _SUPERSAMPLE // 2


def _overlay(camera: Camera, starts: NDArray[np.float64], ends: NDArray[np.float64],
             radii: NDArray[np.float64], severities: Sequence[str],
             labels: Sequence[str] | None, size: tuple[int, int], outline: float = 2.0
             ) -> _Overlay:
    """Lay out the capsules of a picture of ``size`` (its pixels; ``camera`` maps into it):
    translucent fills outlined in the severity's colour, flagged ones on top, and the flagged
    ones' ``labels`` placed where they overlap no other label."""
    ss = _SUPERSAMPLE
    width, height = size[0] * ss, size[1] * ss
    a2 = camera.project(starts) * ss
    b2 = camera.project(ends) * ss
    r2 = np.asarray(radii) * camera.scale * ss
    order = sorted(range(len(radii)), key=lambda i: (_RANK.get(severities[i], 0), -r2[i]))
    outlines = _stadium_outlines(a2, b2, np.maximum(r2, 1.5 * ss))
    axes = np.concatenate([a2, b2], axis=1)
    shapes = []
    lines = np.zeros(len(radii), dtype=np.int64)
    for i in order:
        flagged = severities[i] != "ok"
        line = max(1, round(outline * ss * (1.6 if flagged else 1.0)))
        lines[i] = line
        shapes.append((outlines[i], axes[i], COLOURS.get(severities[i], COLOURS["ok"]),
                       flagged, line))
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    if outlines:
        # A wide line reaches half its width past the outline (plus Pillow's rounding). Each
        # capsule's extremes by one reduction over all outlines' corners.
        corners = np.concatenate(outlines).reshape(-1, 2)
        firsts = np.cumsum([0] + [len(ring) // 2 for ring in outlines[:-1]])
        lo = np.minimum.reduceat(corners, firsts, axis=0) - lines[:, None] - 2
        hi = np.maximum.reduceat(corners, firsts, axis=0) + lines[:, None] + 2
        lo, hi = lo.min(axis=0), hi.max(axis=0)
    texts: list[tuple[float, float, str, tuple[int, int, int]]] = []
    if labels is not None:
        font = _font(13 * ss)
        taken: list[tuple[float, float, float, float]] = []
        for i in reversed(order):  # errors first: they get the best spots
            if severities[i] == "ok" or not labels[i]:
                continue
            text_w = _text_length(font, labels[i])
            text_h = 15 * ss
            mid = (a2[i] + b2[i]) / 2
            gap = float(r2[i]) + 4 * ss
            candidates = [(mid[0] + gap, mid[1] - text_h / 2),
                          (mid[0] - gap - text_w, mid[1] - text_h / 2),
                          (mid[0] - text_w / 2, mid[1] - gap - text_h),
                          (mid[0] - text_w / 2, mid[1] + gap)]
            candidates += [(x, y + k * text_h) for k in (-1, 1, -2, 2) for x, y in candidates[:2]]
            best = None
            for x, y in candidates:
                x = float(np.clip(x, 2 * ss, width - text_w - 2 * ss))
                y = float(np.clip(y, 2 * ss, height - text_h - 2 * ss))
                box = (x, y, x + text_w, y + text_h)
                if not any(box[0] < o[2] and o[0] < box[2] and box[1] < o[3] and o[1] < box[3]
                           for o in taken):
                    best = box
                    break
            if best is None:
                continue  # no free spot: the footer lists it anyway
            taken.append(best)
            texts.append((best[0], best[1], labels[i], _darker(COLOURS[severities[i]], 0.7)))
            ink = _text_box(font, labels[i], _LABEL_STROKE)
            inked = (ink[0] + best[0], ink[1] + best[1], ink[2] + best[0], ink[3] + best[1])
            lo = np.minimum(lo, np.minimum(np.array(inked[:2], dtype=np.float64), best[:2]) - 2)
            hi = np.maximum(hi, np.array(inked[2:], dtype=np.float64) + 2)
    return _Overlay(shapes, texts, (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])))


def _compose(image: PILImage.Image, overlay: _Overlay, origin: tuple[int, int] = (0, 0),
             size: tuple[int, int] | None = None) -> None:
    """Draw ``overlay`` into the picture at ``origin`` (of ``size``, default all of
    ``image``) in place: supersampled and reduced back (antialiased outlines).

    Only the box the overlay touches is supersampled: a pixel that nothing is drawn on
    comes back from the nearest-neighbour enlargement and the box filter unchanged, so the
    result is the same as enlarging the whole picture. The box is cut at whole pixels (even
    supersampled ones) and every drawn coordinate shifted by it exactly (a positive double
    minus a smaller integer is exact), so Pillow rounds every point as it would have.
    """
    from PIL import Image, ImageDraw

    if not overlay.shapes and not overlay.texts:
        return
    ss = _SUPERSAMPLE
    width, height = size if size is not None else image.size
    x0, y0, x1, y1 = overlay.box
    left = max(math.floor(x0 / ss) - 1, 0) if math.isfinite(x0) else 0
    top = max(math.floor(y0 / ss) - 1, 0) if math.isfinite(y0) else 0
    right = min(math.ceil(x1 / ss) + 1, width) if math.isfinite(x1) else width
    bottom = min(math.ceil(y1 / ss) + 1, height) if math.isfinite(y1) else height
    if right <= left or bottom <= top:
        return
    ox, oy = origin
    region = image.crop((ox + left, oy + top, ox + right, oy + bottom))
    big = region.resize((region.width * ss, region.height * ss), Image.Resampling.NEAREST)
    draw = ImageDraw.Draw(big, "RGBA")
    dx, dy = float(left * ss), float(top * ss)
    for ring, axis, colour, flagged, line in overlay.shapes:
        poly = ring.copy()
        poly[0::2] -= dx
        poly[1::2] -= dy
        points = poly.tolist()
        draw.polygon(points, fill=(*colour, 92 if flagged else 52))
        draw.line([*points, points[0], points[1]], fill=(*colour, 255), width=line)
        draw.line((axis - np.array([dx, dy, dx, dy])).tolist(), fill=(*colour, 200),
                  width=max(1, ss))
    font = _font(13 * ss)
    for x, y, text, colour in overlay.texts:
        draw.text((x - dx, y - dy), text, fill=(*colour, 255), font=font,
                  stroke_width=_LABEL_STROKE, stroke_fill=(255, 255, 255, 255))
    image.paste(big.reduce(ss), (ox + left, oy + top))


# --------------------------------------------------------------------------------------------
# Scene data
# --------------------------------------------------------------------------------------------


@dataclass
class _Scene:
    points: NDArray[np.float64]
    """(n, 3) bind-pose points of all meshes."""
    tris: NDArray[np.int64]
    """(t, 3) into ``points``."""
    vertices: NDArray[np.int64] | None = None
    """Per point, the row of the rig's (all meshes') vertices whose skin weights it takes,
    when the scene is a decimated one (:func:`decimate`); ``None``: the points are the rig's
    vertices, in order."""


def _scene(rig: Rig) -> _Scene:
    if len(rig.meshes) == 1:  # the mesh's own (read-only) triangles: no two copies of them
        return _Scene(rig.bind_points(), triangles(rig.meshes[0]))
    offset = 0
    tris = []
    for mesh in rig.meshes:
        tris.append(triangles(mesh) + offset)
        offset += mesh.vertex_count
    return _Scene(rig.bind_points(),
                  np.concatenate(tris) if tris else np.zeros((0, 3), dtype=np.int64))


DECIMATE_PIXELS = 1.0
"""Cell size of the vertex clustering of :func:`decimate`, in pixels of the picture drawn."""


def decimate(scene: _Scene, cell: float) -> _Scene:
    """The scene for drawing at ``cell`` rig units per pixel: vertex clustering.

    Vertices are grouped by the cube of edge ``cell`` they fall in (Rossignac-Borrel); each
    group becomes one vertex at the cube's centre, skinned with the weights of the group's
    first vertex (:attr:`_Scene.vertices`); triangles are re-pointed to the groups and the
    collapsed ones dropped. The surface moves by at most half a cube's diagonal (under a
    pixel at ``cell`` of one pixel), and a 600k-vertex character keeps about one vertex per
    covered pixel instead of dozens (a picture of 0.5 MP does not need 1.2M triangles). A
    scene already about as coarse as the cells is returned as it is.
    """
    pts = scene.points
    if len(scene.tris) == 0 or cell <= 0 or not np.isfinite(cell):
        return scene
    lo, hi = column_range(pts)
    cells = np.floor((pts - lo) / cell)
    # The largest cell per axis is the top point's: each step is monotonic (no pass over
    # the cells).
    dims = np.floor((hi - lo) / cell) + 1
    if float(np.prod(dims)) >= 2.0 ** 62:
        return scene
    if float(np.prod(dims)) < 2.0 ** 52:  # the cube's number, exact in float64
        key = ((cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]).astype(np.int64)
    else:
        whole, size = cells.astype(np.int64), dims.astype(np.int64)
        key = (whole[:, 0] * size[1] + whole[:, 1]) * size[2] + whole[:, 2]
    # Only the vertices the triangles use; the group's representative is its lowest vertex
    # index. Sorting (cube, vertex) pairs packed in one int64 finds both at once, several
    # times faster than np.unique's stable argsort with index and inverse.
    used = np.zeros(len(pts), dtype=bool)
    used[scene.tris.reshape(-1)] = True
    ids = np.flatnonzero(used)
    shift = max(int(len(pts) - 1).bit_length(), 1)
    if float(np.prod(dims)) < 2.0 ** (62 - shift):
        packed = np.sort((key[ids] if len(ids) < len(pts) else key) << shift | ids)
        cube = packed >> shift
        starts = np.ones(len(packed), dtype=bool)
        np.not_equal(cube[1:], cube[:-1], out=starts[1:])
        groups = int(np.count_nonzero(starts))
        if groups > 0.7 * len(ids):
            return scene  # not worth it: the mesh is about as coarse as the pixels
        members = packed & ((1 << shift) - 1)
        reps = members[starts]
        remap = np.zeros(len(pts), dtype=np.int64)
        remap[members] = np.cumsum(starts) - 1
    else:
        _, first, inverse = np.unique(key[ids], return_index=True, return_inverse=True)
        if len(first) > 0.7 * len(ids):
            return scene
        reps = ids[first]
        remap = np.zeros(len(pts), dtype=np.int64)
        remap[ids] = inverse.reshape(-1)
    # Checked by the mask above (an index past the end raised, a negative one counts from
    # the end as in indexing): a gather without the bounds check.
    tris = np.take(remap, scene.tris, mode="wrap")
    keep = (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 2] != tris[:, 0])
    base = scene.vertices
    # Drawn at the cell's centre: two pieces that end within a cell of each other (a sleeve
    # over an arm, segments of a limb) meet at the same grid points, so clustering closes
    # sub-pixel gaps instead of widening them (the representative's own position could move
    # each side inwards by a cell).
    centres = lo + (np.take(cells, reps, axis=0, mode="clip") + 0.5) * cell
    return _Scene(centres, tris[keep], reps if base is None else base[reps])


def _capsule_geometry(fits: Sequence[CapsuleFit]
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    if not fits:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
    placements = np.stack([f.bind_transform for f in fits])
    lengths = np.array([f.spine_length for f in fits])
    start, end = capsule_endpoints(placements, lengths)
    return start, end, np.array([f.radius for f in fits])


def view_camera(rig: Rig, fits: Sequence[CapsuleFit], view: str,
                points: NDArray[np.floating] | None = None) -> Camera:
    """The camera of ``preview_<view>.png`` (``front`` or ``side``), for locating things in it
    (``points``: the rig's bind points, when already at hand)."""
    start, end, radii = _capsule_geometry(fits)
    width, height = PREVIEW_SIZE
    return frame_camera(views(rig.up_axis)[view],
                        rig.bind_points() if points is None else points, start, end, radii,
                        (0, HEADER, width, height - FOOTER))


# --------------------------------------------------------------------------------------------
# Pictures
# --------------------------------------------------------------------------------------------


def _counts_text(severities: Sequence[str]) -> str:
    n = {k: sum(1 for s in severities if s == k) for k in COLOURS}
    return f"{n['ok']} ok · {n['warning']} warning · {n['error']} error"


def render_view(rig: Rig, fits: Sequence[CapsuleFit], severities: Mapping[str, str],
                view: str, title: str = "", codes: Mapping[str, Sequence[str]] | None = None,
                scene: _Scene | None = None, camera: Camera | None = None,
                footer: PILImage.Image | None = None) -> PILImage.Image:
    """``preview_front.png`` / ``preview_side.png`` as a Pillow image (:data:`PREVIEW_SIZE`).

    Parameters
    ----------
    rig, fits
    severities : mapping
        Part -> ``ok`` / ``warning`` / ``error`` (parts not listed: ``ok``).
    view : {"front", "side"}
    title : str
    codes : mapping, optional
        Part -> issue codes, listed in the footer for flagged parts.
    scene : optional
        The mesh to draw (default: the rig's mesh, :func:`decimate` to the picture's pixels).
    camera : Camera, optional
        :func:`view_camera` of this view, when already at hand.
    footer : PIL image, optional
        The footer strip (:data:`FOOTER` rows) of another view of the same fits,
        severities and codes, pasted instead of drawn: the strip is filled before anything
        is drawn on it, so it does not depend on the view (:func:`_footer_strip`).
    """
    from PIL import ImageDraw

    width, height = PREVIEW_SIZE
    start, end, radii = _capsule_geometry(fits)
    if camera is None:
        camera = view_camera(rig, fits, view)
    if scene is None:
        scene = decimate(_scene(rig), DECIMATE_PIXELS / camera.scale)
    canvas, _ = _render(camera, scene.points, scene.tris, PREVIEW_SIZE)
    image = _image(canvas[0])
    sev = [severities.get(f.part, "ok") for f in fits]
    _compose(image, _overlay(camera, start, end, radii, sev, [f.part for f in fits], PREVIEW_SIZE))
    draw = ImageDraw.Draw(image)
    head_font, small = _font(15), _font(12)
    draw.rectangle((0, 0, width, HEADER - 1), fill=(255, 255, 255))
    draw.line((0, HEADER - 1, width, HEADER - 1), fill=(210, 210, 210))
    draw.text((10, 8), f"{title}  ·  {views(rig.up_axis)[view].label}", fill=(30, 30, 30),
              font=head_font)
    counts = _counts_text(sev)
    draw.text((width - 10 - _text_length(small, counts), 11), counts, fill=(80, 80, 80),
              font=small)
    if footer is not None and footer.size == (width, FOOTER):
        image.paste(footer, (0, height - FOOTER))
    else:
        _footer(draw, (0, height - FOOTER, width, height), fits, sev, codes or {}, small)
    return image


def _footer_strip(view_image: PILImage.Image) -> PILImage.Image:
    """The footer strip of a picture of :func:`render_view`, for ``render_view(footer=)``."""
    width, height = view_image.size
    return view_image.crop((0, height - FOOTER, width, height))


def _footer(draw: object, box: tuple[int, int, int, int], fits: Sequence[CapsuleFit],
            sev: Sequence[str], codes: Mapping[str, Sequence[str]],
            font: ImageFont.FreeTypeFont | ImageFont.ImageFont) -> None:
    from PIL import ImageDraw

    assert isinstance(draw, ImageDraw.ImageDraw)
    x0, y0, x1, y1 = box
    draw.rectangle((x0, y0, x1, y1), fill=(255, 255, 255))
    draw.line((x0, y0, x1, y0), fill=(210, 210, 210))
    x = x0 + 10
    for name, colour in COLOURS.items():
        draw.rectangle((x, y0 + 10, x + 14, y0 + 22), fill=colour)
        draw.text((x + 19, y0 + 9), name, fill=(40, 40, 40), font=font)
        x += 30 + int(_text_length(font, name))
    flagged = sorted((i for i, s in enumerate(sev) if s != "ok"),
                     key=lambda i: (-_RANK[sev[i]], fits[i].part))
    line_h, top = 16, y0 + 30
    rows = max((y1 - top - 2) // line_h, 1)
    columns = 1 if len(flagged) <= rows else 2
    col_w = (x1 - x0 - 20) // columns
    if not flagged:
        draw.text((x0 + 10, top), "no warnings", fill=(60, 60, 60), font=font)
    capacity = rows * columns
    for n, i in enumerate(flagged):
        x, y = x0 + 10 + (n // rows) * col_w, top + (n % rows) * line_h
        if n == capacity - 1 and len(flagged) > capacity:
            draw.text((x, y), f"… and {len(flagged) - n} more (report.json)", fill=(60, 60, 60),
                      font=font)
            break
        text = f"{fits[i].part}: {', '.join(codes.get(fits[i].part, [])) or sev[i]}"
        while _text_length(font, text) > col_w - 8 and len(text) > 10:
            text = text[:-2] + "…" if not text.endswith("…") else text[:-3] + "…"
        draw.text((x, y), text, fill=_darker(COLOURS[sev[i]], 0.75), font=font)


def _darker(colour: tuple[int, int, int], factor: float) -> tuple[int, int, int]:
    return (int(colour[0] * factor), int(colour[1] * factor), int(colour[2] * factor))


def _sheet_clips(rig: Rig, qa: QAResult | None) -> list[int]:
    """Clips for the contact sheet: the default clip (the rig's first) in the first row, then
    those that QA issues name most, then stage order."""
    named: dict[str, int] = {}
    if qa is not None:
        for item in qa.issues:
            clip = item.args.get("clip")
            if clip:
                named[str(clip)] = named.get(str(clip), 0) + 1
    order = sorted(range(len(rig.animations)),
                   key=lambda i: (i != 0, -named.get(rig.animations[i].name, 0), i))
    return sorted(order[:SHEET_ROWS])


def _sheet_scene(scene: _Scene) -> _Scene:
    """``scene`` decimated to a contact-sheet tile's pixel (about the bind pose's framing)."""
    height_px = (TILE_SIZE[1] - 16) * 0.9
    extent = float(np.subtract(*column_range(scene.points)[::-1]).max()) if len(scene.points) else 0.0
    return decimate(scene, DECIMATE_PIXELS * extent / height_px if extent > 0 else 0.0)


def render_sheet(rig: Rig, fits: Sequence[CapsuleFit], severities: Mapping[str, str],
                 title: str = "", qa: QAResult | None = None,
                 animations: Sequence[Animation] | None = None, scene: _Scene | None = None
                 ) -> PILImage.Image | None:
    """``preview_frames.png`` as a Pillow image (:func:`sheet_size`), ``None`` without clips.

    ``animations``: the clips as stored (default :func:`~worker.core.precision.
    stored_animations`), so the pictures show what UsdSkel computes from the file. ``scene``:
    the rig's mesh (or a finer decimation of it) when already at hand.
    """
    from PIL import ImageDraw

    clips = _sheet_clips(rig, qa)
    if not clips or not fits:
        return None
    stored = list(animations) if animations is not None else stored_animations(rig)
    # Tiles are small: cluster the bind-pose mesh at a tile pixel (the framing of a posed
    # frame is about that of the bind pose) and skin only the representatives.
    scene = _sheet_scene(scene if scene is not None else _scene(rig))
    idx, wts = concatenate_influences([(m.joint_indices, m.joint_weights) for m in rig.meshes])
    if scene.vertices is not None:
        idx, wts = idx[scene.vertices], wts[scene.vertices]
    blend = BlendMatrix(scene.points, idx, wts, dtype=np.float32)
    inv_bind = tf.invert_affine(rig.skeleton.bind_world)
    lengths = np.array([f.spine_length for f in fits])
    radii = np.array([f.radius for f in fits])
    sev = [severities.get(f.part, "ok") for f in fits]
    view = views(rig.up_axis)["front"]
    tw, th = TILE_SIZE
    # Every tile's pose, then the mesh skinned for all of them in one product.
    samples_of = [sample_frames(stored[c].frame_count, SHEET_COLUMNS) for c in clips]
    world_tiles = np.concatenate([stored[c].world_matrices(rig.skeleton.parents, sm.tolist())
                                  for c, sm in zip(clips, samples_of, strict=True)])
    # Tiles of one pose (a still clip's frames, a clip that starts at another's pose) are one
    # picture: drawn once (mixamo_ybot: 6 tiles, 2 poses).
    poses, pose_of = tf.distinct_poses(world_tiles)
    world_poses = world_tiles[poses]
    skinned_poses = blend.skin(world_poses @ inv_bind)
    del blend  # its dense factors (MBs) are not kept through the z-buffer pass
    start_poses, end_poses = capsule_endpoints(collider_transforms(rig, fits, world_poses), lengths)
    # One z-buffer pass for all poses: pose k's triangles are drawn in the k-th of a stack
    # of tile-sized images (each in its own camera's pixels, clipped to its tile as before).
    count, npts = len(skinned_poses), len(scene.points)
    cameras = [frame_camera(view, skinned_poses[k], start_poses[k], end_poses[k], radii,
                            (0, 16, tw, th), margin=0.05) for k in range(count)]
    x, y, z = (np.zeros(count * npts) for _ in range(3))
    for k, camera in enumerate(cameras):
        pts = np.asarray(skinned_poses[k], dtype=np.float64)
        xy = camera.project(pts)
        x[k * npts:(k + 1) * npts], y[k * npts:(k + 1) * npts] = xy[:, 0], xy[:, 1]
        z[k * npts:(k + 1) * npts] = camera.depth(pts)
    hits = _zbuffer(x, y, z, scene.tris, TILE_SIZE, count, npts)
    scales = np.array([c.scale for c in cameras])
    stack = _canvas(TILE_SIZE, count)
    _paint(stack, hits, scales, len(scene.tris))
    width, height = sheet_size(len(clips))
    pixels = _canvas((width, height))[0]
    first = np.cumsum([0] + [len(sm) for sm in samples_of])
    places = []
    for row, clip_index in enumerate(clips):
        for col in range(len(samples_of[row])):
            k = int(pose_of[int(first[row]) + col])
            x0, y0 = col * tw, HEADER + row * th
            pixels[y0:y0 + th, x0:x0 + tw] = stack[k]
            places.append((k, stored[clip_index], int(samples_of[row][col]), x0, y0))
    sheet = _image(pixels)
    draw = ImageDraw.Draw(sheet)
    head_font, small = _font(15), _font(11)
    draw.rectangle((0, 0, width, HEADER - 1), fill=(255, 255, 255))
    draw.text((10, 8), f"{title}  ·  animation, {view.label}", fill=(30, 30, 30), font=head_font)
    counts = _counts_text(sev)
    draw.text((width - 10 - _text_length(small, counts), 12), counts, fill=(80, 80, 80),
              font=small)
    composed: dict[int, PILImage.Image] = {}  # per repeated pose, its tile with the capsules
    repeats = np.bincount(pose_of, minlength=count)
    for k, anim, sample, x0, y0 in places:
        if k in composed:  # the same pixels as composing again (a tile depends on nothing else)
            sheet.paste(composed[k], (x0, y0))
        else:
            _compose(sheet, _overlay(cameras[k], start_poses[k], end_poses[k], radii, sev, None,
                                     TILE_SIZE), (x0, y0), TILE_SIZE)
            if repeats[k] > 1:
                composed[k] = sheet.crop((x0, y0, x0 + tw, y0 + th))
        label = f"{anim.name}  ·  frame {anim.start_frame + sample:g}"
        while _text_length(small, label) > tw - 8 and len(label) > 8:
            label = label[:-2]
        draw.text((x0 + 4, y0 + 2), label, fill=(50, 50, 50), font=small)
        draw.rectangle((x0, y0, x0 + tw - 1, y0 + th - 1), outline=(215, 215, 215))
    return sheet


def _image(pixels: NDArray[np.uint32]) -> PILImage.Image:
    """An RGB Pillow image of (height, width) RGBX words."""
    from PIL import Image

    height, width = pixels.shape
    return Image.frombytes("RGB", (width, height), np.ascontiguousarray(pixels), "raw", "RGBX")


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))


_PNG_ROWS = 64
"""Rows per piece fed to the deflate stream by :func:`save_png` (a piece's buffer stays
small; the stream does not depend on how its input is cut)."""


def save_png(image: PILImage.Image, path: Path) -> None:
    """Write an RGB image as a PNG: every row unfiltered, deflated at zlib level 1.

    Pillow's PNG writer tries four row filters on every row and keeps the one whose bytes
    sum smallest, which costs about as much as the deflate itself; on these pictures (flat
    colours, mostly background) unfiltered rows deflate as small or smaller, in about half
    the time. Any PNG reader decodes the same pixels. The rows go into the deflate stream
    :data:`_PNG_ROWS` at a time, each after its filter-type byte, copied from Pillow's bytes
    into one small buffer: the same stream as from one buffer of all rows (so the same
    file), without building that buffer, and with a fiftieth of the calls of a row at a time.
    """
    width, height = image.size
    data = image.tobytes() if image.mode == "RGB" else image.convert("RGB").tobytes()
    stride = 3 * width
    pixels = np.frombuffer(data, dtype=np.uint8).reshape(height, stride)
    rows = np.zeros((min(_PNG_ROWS, height), stride + 1), dtype=np.uint8)  # column 0: filter 0
    deflate = zlib.compressobj(1)
    idat = []
    for lo in range(0, height, _PNG_ROWS):
        count = min(_PNG_ROWS, height - lo)
        rows[:count, 1:] = pixels[lo:lo + count]
        idat.append(deflate.compress(rows[:count].data))
    idat.append(deflate.flush())
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8-bit RGB
    path.write_bytes(_PNG_SIGNATURE + _png_chunk(b"IHDR", header)
                     + _png_chunk(b"IDAT", b"".join(idat)) + _png_chunk(b"IEND", b""))


def write_previews(folder: Path, rig: Rig, fits: Sequence[CapsuleFit], qa: QAResult | None,
                   asset_name: str, animations: Sequence[Animation] | None = None
                   ) -> dict[str, Path]:
    """Write the previews into ``folder``; returns ``{"front"|"side"|"frames": path}``."""
    severities = qa.severities if qa is not None else {}
    codes = {p.part: p.codes for p in qa.parts} if qa is not None else {}
    written: dict[str, Path] = {}
    # One decimated mesh for both views, at the finer of their pixels; the sheet's from it.
    full = _scene(rig)
    cameras = {v: view_camera(rig, fits, v, full.points) for v in ("front", "side")}
    scene = decimate(full, DECIMATE_PIXELS / max(c.scale for c in cameras.values()))
    footer = None  # the same for both views: drawn once
    for view in ("front", "side"):
        image = render_view(rig, fits, severities, view, asset_name, codes, scene,
                            cameras[view], footer)
        footer = _footer_strip(image)
        path = folder / FILES[view]
        save_png(image, path)
        written[view] = path
    sheet = render_sheet(rig, fits, severities, asset_name, qa, animations, scene)
    if sheet is not None:
        path = folder / FILES["frames"]
        save_png(sheet, path)
        written["frames"] = path
    return written
