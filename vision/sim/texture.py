"""Procedural texture helpers: fractal noise and a painter that draws in body metres onto an atlas tile.

The atlas is the box-projection layout of :mod:`vision.sim.mesh_build`: six square tiles (top, bottom, right,
left, front, rear) in a 3 × 2 grid; each tile maps two body axes (metres) onto its texels. Albedo is
8-bit grey (0 = black paint, 255 = white).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from vision.sim.mesh_build import TILE_AXES, TILE_GRID, TILE_PAD

__all__ = ["TilePainter", "apply_grime", "atlas_tiles", "fractal_noise", "generic_atlas"]

FloatArray = NDArray[np.float64]
U8Array = NDArray[np.uint8]

_SHIFT = 4  # cv2 fixed-point bits for sub-texel drawing
_SCALE = 1 << _SHIFT


def fractal_noise(shape: tuple[int, int], rng: np.random.Generator, *, base_cells: int = 4,
                  octaves: int = 7, persistence: float = 0.6) -> NDArray[np.float32]:
    """Value noise (H, W) float32, roughly zero-mean with unit std, summed over octaves of doubling detail."""
    h, w = shape
    out = np.zeros(shape, dtype=np.float32)
    amp, cells = 1.0, base_cells
    for _ in range(octaves):
        grid = rng.standard_normal((cells + 1, cells + 1)).astype(np.float32)
        out += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        amp *= persistence
        cells *= 2
        if cells > max(h, w):
            break
    std = float(out.std())
    return out / (std if std > 0 else 1.0)


class TilePainter:
    """Draws shapes given in body metres onto one atlas tile (uint8 array, modified in place).

    Args:
        tile: (T, T) uint8 view of the tile.
        name: tile name (key of :data:`vision.sim.mesh_build.TILE_AXES`).
        center_m: (3,) body point at the tile centre; half_size_m: half of the mapped square (m).
    """

    def __init__(self, tile: U8Array, name: str, center_m: ArrayLike, half_size_m: float) -> None:
        self.tile = tile
        self.name = name
        self.axes = TILE_AXES[name]
        c = np.asarray(center_m, dtype=np.float64)
        self.center = np.array([c[self.axes[0]], c[self.axes[1]]])
        self.half = float(half_size_m)
        self.size = tile.shape[0]
        self.px_per_m = self.size * (1.0 - 2.0 * TILE_PAD) / (2.0 * self.half)

    def to_px(self, pts_m: ArrayLike) -> FloatArray:
        """Tile texel coordinates (N, 2) (col, row) of points (N, 2) given in the tile's two body axes (m)."""
        p = np.asarray(pts_m, dtype=np.float64).reshape(-1, 2)
        return np.asarray((p - self.center) * self.px_per_m + 0.5 * self.size - 0.5, dtype=np.float64)

    def grid_m(self) -> tuple[FloatArray, FloatArray]:
        """Body coordinates (T, T) of the texel centres along the tile's two axes."""
        idx = (np.arange(self.size) + 0.5 - 0.5 * self.size) / self.px_per_m
        a = self.center[0] + idx
        b = self.center[1] + idx
        aa, bb = np.meshgrid(a, b)
        return aa, bb

    def _fixed(self, pts_m: ArrayLike) -> NDArray[np.int32]:
        return np.round(self.to_px(pts_m) * _SCALE).astype(np.int32)

    def polygon(self, pts_m: ArrayLike, value: int) -> None:
        """Fill a polygon (N, 2) metres."""
        cv2.fillPoly(self.tile, [self._fixed(pts_m)], int(value), cv2.LINE_AA, _SHIFT)

    def polyline(self, pts_m: ArrayLike, value: int, width_m: float, *, closed: bool = False) -> None:
        """Stroke a polyline (N, 2) metres with a line ``width_m`` wide."""
        th = max(1, round(width_m * self.px_per_m))
        cv2.polylines(self.tile, [self._fixed(pts_m)], closed, int(value), th, cv2.LINE_AA, _SHIFT)

    def line(self, p0: Sequence[float], p1: Sequence[float], value: int, width_m: float) -> None:
        """A straight line between two points (m)."""
        self.polyline([p0, p1], value, width_m)

    def circle(self, center: ArrayLike, radius_m: float, value: int) -> None:
        """A filled disc."""
        c = self._fixed(np.asarray(center, dtype=np.float64).reshape(1, 2))[0]
        cv2.circle(self.tile, (int(c[0]), int(c[1])), round(radius_m * self.px_per_m * _SCALE), int(value), -1,
                   cv2.LINE_AA, _SHIFT)

    def dots(self, pts_m: ArrayLike, radius_m: float, value: int) -> None:
        """Rivet/screw heads: small discs at each point (N, 2)."""
        for p in np.asarray(pts_m, dtype=np.float64).reshape(-1, 2):
            self.circle(p, radius_m, value)

    def text(self, s: str, center: Sequence[float], height_m: float, value: int, *, flip: int | None = None,
             rotate90: bool = False, thickness: float = 0.12) -> None:
        """Stencilled text centred at ``center`` (m), letter height ``height_m``.

        ``flip`` (cv2.flip code: 1 horizontal, 0 vertical) mirrors it so that it reads correctly on tiles that
        are seen from the other side; ``rotate90`` turns it by 90° (text along the second axis).
        """
        font = cv2.FONT_HERSHEY_SIMPLEX
        scale = 2.0
        (tw, th), base = cv2.getTextSize(s, font, scale, 2)
        px_h = height_m * self.px_per_m
        k = px_h / th
        thick = max(1, round(thickness * th))
        canvas = np.zeros((th + base + 2 * thick + 4, tw + 2 * thick + 4), np.uint8)
        cv2.putText(canvas, s, (thick + 2, th + thick + 2), font, scale, 255, thick, cv2.LINE_AA)
        out_w, out_h = max(1, round(canvas.shape[1] * k)), max(1, round(canvas.shape[0] * k))
        patch: NDArray[np.uint8] = np.asarray(cv2.resize(canvas, (out_w, out_h), interpolation=cv2.INTER_AREA),
                                              dtype=np.uint8)
        if rotate90:
            patch = np.asarray(cv2.rotate(patch, cv2.ROTATE_90_CLOCKWISE), dtype=np.uint8)
        if flip is not None:
            patch = np.asarray(cv2.flip(patch, flip), dtype=np.uint8)
        c = self.to_px([center])[0]
        x0, y0 = round(c[0] - patch.shape[1] / 2), round(c[1] - patch.shape[0] / 2)
        x1, y1 = x0 + patch.shape[1], y0 + patch.shape[0]
        cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, self.size), min(y1, self.size)
        if cx1 <= cx0 or cy1 <= cy0:
            return
        alpha = patch[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0].astype(np.float32) / 255.0
        region = self.tile[cy0:cy1, cx0:cx1].astype(np.float32)
        self.tile[cy0:cy1, cx0:cx1] = np.round(region * (1 - alpha) + value * alpha).astype(np.uint8)


def atlas_tiles(atlas: U8Array) -> dict[str, U8Array]:
    """Views (T, T) of the six tiles of an atlas (rows·T, cols·T), keyed as :data:`TILE_AXES`."""
    cols, rows = TILE_GRID
    t = atlas.shape[1] // cols
    assert atlas.shape[0] == rows * t
    out = {}
    for k, name in enumerate(TILE_AXES):
        r, c = divmod(k, cols)
        out[name] = atlas[r * t:(r + 1) * t, c * t:(c + 1) * t]
    return out


def apply_grime(atlas: U8Array, rng: np.random.Generator, *, strength: float = 0.05,
                speckle: float = 0.03) -> U8Array:
    """Multiply weathering (fractal noise, ±``strength``) and add fine speckle to an albedo atlas."""
    a = atlas.astype(np.float32)
    shape = (a.shape[0], a.shape[1])
    grime = 1.0 + strength * fractal_noise(shape, rng, base_cells=24, octaves=7, persistence=0.75)
    fine = np.asarray(cv2.GaussianBlur(speckle * 255.0 * rng.standard_normal(shape).astype(np.float32), (0, 0), 0.7),
                      dtype=np.float32)
    out = np.asarray(a * grime + fine, dtype=np.float32)
    return np.asarray(np.clip(np.round(out), 0, 255), dtype=np.uint8)


def generic_atlas(tile_px: int, half_size_m: float, center_m: ArrayLike, seed: int = 7) -> U8Array:
    """A plain painted-model atlas for user meshes without a texture: light grey paint, a 5 cm panel grid,
    rivet rows and weathering, so that corner trackers find features everywhere."""
    cols, rows = TILE_GRID
    atlas = np.full((rows * tile_px, cols * tile_px), 175, np.uint8)
    rng = np.random.default_rng(seed)
    for name, tile in atlas_tiles(atlas).items():
        p = TilePainter(tile, name, center_m, half_size_m)
        lo, hi = p.center - half_size_m, p.center + half_size_m
        pitch = 0.05
        for a in np.arange(np.floor(lo[0] / pitch) * pitch, hi[0], pitch):
            p.line((a, lo[1]), (a, hi[1]), 90, 0.0012)
        for b in np.arange(np.floor(lo[1] / pitch) * pitch, hi[1], pitch):
            p.line((lo[0], b), (hi[0], b), 90, 0.0012)
        n_panels = int(((hi - lo) ** 2).sum() / 0.01)
        for _ in range(n_panels):
            c = rng.uniform(lo, hi)
            w = rng.uniform(0.01, 0.04, 2)
            p.polygon(np.array([c - w / 2, (c[0] + w[0] / 2, c[1] - w[1] / 2), c + w / 2,
                                (c[0] - w[0] / 2, c[1] + w[1] / 2)]), int(rng.integers(60, 230)))
    return apply_grime(atlas, rng)
