"""Small mesh-building helpers for the procedural aircraft: lofts, lifting surfaces, normals, box-projected UVs.

All coordinates are body FRD metres (x nose, y right wing, z down). Meshes are ``(vertices (V, 3) float64,
faces (F, 3) int32)`` pairs; winding is not relied on (the renderer lights both sides).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "TILE_AXES",
    "TILE_GRID",
    "TILE_PAD",
    "Mesh",
    "box_project",
    "face_normals",
    "loft",
    "merge",
    "mirror_y",
    "naca_section",
    "signed_volume",
    "smooth_normals",
    "surface",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int32]
Mesh = tuple[FloatArray, IntArray]

TILE_GRID = (3, 2)
"""Atlas layout (columns, rows) of the six box-projection tiles."""
TILE_PAD = 1.0 / 128.0
"""Inset of the mapped square inside each tile (fraction of the tile), so mipmaps do not bleed across tiles."""
TILE_AXES: dict[str, tuple[int, int]] = {
    "top": (0, 1),  # faces looking up (−z): (x, y)
    "bottom": (0, 1),  # faces looking down (+z)
    "right": (0, 2),  # faces looking starboard (+y): (x, z)
    "left": (0, 2),
    "front": (1, 2),  # faces looking forward (+x): (y, z)
    "rear": (1, 2),
}
"""Body axes (u, v) that each tile maps; tile order in the atlas is the key order."""


def loft(rings: Sequence[ArrayLike], *, cap_start: bool = True, cap_end: bool = True) -> Mesh:
    """Closed tube through ``rings`` (each (M, 3), same M, points in order around the ring).

    Caps are triangle fans to each end ring's centroid; a degenerate (zero-size) ring needs no cap.
    """
    R = np.asarray([np.asarray(r, dtype=np.float64) for r in rings])
    n_rings, m = R.shape[0], R.shape[1]
    verts = [R.reshape(-1, 3)]
    faces: list[NDArray[np.int64]] = []
    i = np.arange(n_rings - 1)[:, None]
    j = np.arange(m)[None, :]
    a = i * m + j
    b = i * m + (j + 1) % m
    c = (i + 1) * m + j
    d = (i + 1) * m + (j + 1) % m
    faces.append(np.stack([a, b, d], axis=-1).reshape(-1, 3))
    faces.append(np.stack([a, d, c], axis=-1).reshape(-1, 3))
    n = n_rings * m
    for k, do in ((0, cap_start), (n_rings - 1, cap_end)):
        if not do or np.ptp(R[k], axis=0).max() < 1e-9:
            continue
        verts.append(R[k].mean(axis=0, keepdims=True))
        ring = k * m + np.arange(m)
        # the start cap is seen from the other side than the end cap
        cap = np.stack([np.full(m, n), ring, np.roll(ring, -1)], axis=-1)
        faces.append(cap if k > 0 else cap[:, ::-1])
        n += 1
    v_all, f_all = np.vstack(verts), np.vstack(faces).astype(np.int32)
    if signed_volume(v_all, f_all) < 0:  # make the winding counter-clockwise seen from outside
        f_all = f_all[:, ::-1].copy()
    return v_all, f_all


def signed_volume(vertices: FloatArray, faces: IntArray) -> float:
    """Signed volume (m³) enclosed by a closed mesh; positive when faces wind counter-clockwise seen from outside."""
    p = vertices[faces]
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def naca_section(n_chord: int, thickness: float) -> FloatArray:
    """Closed symmetric NACA 00xx section (2·n_chord − 2, 2) as (chord fraction aft from LE, thickness
    coordinate), running from the trailing edge over the upper side to the LE and back underneath."""
    beta = np.linspace(0.0, np.pi, n_chord)
    xc = 0.5 * (1.0 - np.cos(beta))  # cosine spacing, dense at LE and TE
    yt = 5.0 * thickness * (0.2969 * np.sqrt(xc) - 0.1260 * xc - 0.3516 * xc**2 + 0.2843 * xc**3 - 0.1036 * xc**4)
    upper = np.column_stack([xc[::-1], yt[::-1]])  # TE → LE
    lower = np.column_stack([xc[1:-1], -yt[1:-1]])  # LE → TE (exclusive)
    return np.vstack([upper, lower])


def surface(
    span_stations: ArrayLike,
    le_x: ArrayLike,
    chord: ArrayLike,
    plane_offset: ArrayLike,
    thickness: ArrayLike,
    *,
    span_axis: int,
    n_chord: int = 22,
) -> Mesh:
    """A lifting surface (wing, tailplane, fin) lofted through NACA sections.

    Args:
        span_stations: (S,) span coordinate (m) along ``span_axis`` (1 = y for wings, 2 = z for a fin).
        le_x: (S,) leading-edge x (m) at each station; chord (S,) chord (m), the section runs aft (−x).
        plane_offset: (S,) coordinate (m) of the chord plane along the remaining axis (z for a wing: dihedral;
            y for a fin).
        thickness: (S,) thickness/chord ratio.
        span_axis: 1 or 2.
    """
    s = np.asarray(span_stations, dtype=np.float64)
    le, c, off, tc = (np.broadcast_to(np.asarray(v, dtype=np.float64), s.shape) for v in
                      (le_x, chord, plane_offset, thickness))
    thick_axis = 2 if span_axis == 1 else 1
    rings = []
    for k in range(len(s)):
        sec = naca_section(n_chord, float(tc[k]))
        ring = np.zeros((len(sec), 3))
        ring[:, 0] = le[k] - sec[:, 0] * c[k]
        ring[:, span_axis] = s[k]
        # upper surface of a wing is −z (up); for a fin "upper" is +y (starboard)
        ring[:, thick_axis] = off[k] + (-sec[:, 1] * c[k] if span_axis == 1 else sec[:, 1] * c[k])
        rings.append(ring)
    return loft(rings)


def merge(meshes: Sequence[Mesh]) -> Mesh:
    """Concatenate meshes into one (vertices, faces)."""
    verts, faces, n = [], [], 0
    for v, f in meshes:
        verts.append(v)
        faces.append(f + n)
        n += len(v)
    return np.vstack(verts), np.vstack(faces).astype(np.int32)


def mirror_y(mesh: Mesh) -> Mesh:
    """The mesh mirrored in the body x-z plane (starboard → port)."""
    v, f = mesh
    return v * np.array([1.0, -1.0, 1.0]), f[:, ::-1].copy()


def face_normals(vertices: FloatArray, faces: IntArray) -> FloatArray:
    """Area-weighted (unnormalised) face normals (F, 3)."""
    p = vertices[faces]
    return np.asarray(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), dtype=np.float64)


def smooth_normals(vertices: FloatArray, faces: IntArray, *, weld_tol_m: float = 1e-7) -> FloatArray:
    """Unit vertex normals (V, 3) from the winding (counter-clockwise seen from outside): area-weighted face
    normals summed over all vertices at the same position (smooth across index seams)."""
    fn = face_normals(vertices, faces)
    key = np.round(vertices / weld_tol_m).astype(np.int64)
    _, inverse = np.unique(key, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    acc = np.zeros((inverse.max() + 1, 3))
    for corner in range(3):
        np.add.at(acc, inverse[faces[:, corner]], fn)
    n = acc[inverse]
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.asarray(n / np.where(norm > 0, norm, 1.0), dtype=np.float64)


def box_project(
    vertices: FloatArray,
    faces: IntArray,
    normals: FloatArray,
    *,
    center_m: ArrayLike,
    half_size_m: float,
) -> tuple[FloatArray, IntArray, FloatArray, NDArray[np.float32], NDArray[np.int8]]:
    """Box-projected texture coordinates: each face is mapped into the atlas tile of its dominant normal axis.

    Vertices are unshared (3 per face) so each face can take its own tile. Tile ``k`` (order of
    :data:`TILE_AXES`) covers body coordinates ``center ± half_size`` along its two axes; u runs with the
    first axis, v with the second.

    Returns:
        vertices (3F, 3), faces (F, 3), normals (3F, 3), uv (3F, 2) float32 in [0, 1] (v = 0 at the top
        texel row), tile index per face (F,) int8.
    """
    fn = face_normals(vertices, faces)
    # use the outward sense from the averaged vertex normals rather than winding
    avg_vn = normals[faces].mean(axis=1)
    flip = np.einsum("ij,ij->i", fn, avg_vn) < 0
    fn[flip] *= -1.0
    axis = np.argmax(np.abs(fn), axis=1)
    sign_pos = fn[np.arange(len(fn)), axis] > 0
    # tile order: top (−z), bottom (+z), right (+y), left (−y), front (+x), rear (−x)
    tile = np.select(
        [(axis == 2) & ~sign_pos, (axis == 2) & sign_pos, (axis == 1) & sign_pos, (axis == 1) & ~sign_pos,
         (axis == 0) & sign_pos],
        [0, 1, 2, 3, 4],
        default=5,
    ).astype(np.int8)
    v_out = vertices[faces].reshape(-1, 3)
    n_out = normals[faces].reshape(-1, 3)
    tile_v = np.repeat(tile, 3)
    axes = np.array(list(TILE_AXES.values()))[tile_v]
    c = np.asarray(center_m, dtype=np.float64)
    a = (v_out[np.arange(len(v_out)), axes[:, 0]] - c[axes[:, 0]]) / (2 * half_size_m) + 0.5
    b = (v_out[np.arange(len(v_out)), axes[:, 1]] - c[axes[:, 1]]) / (2 * half_size_m) + 0.5
    a = TILE_PAD + (1.0 - 2.0 * TILE_PAD) * np.clip(a, 0.0, 1.0)
    b = TILE_PAD + (1.0 - 2.0 * TILE_PAD) * np.clip(b, 0.0, 1.0)
    cols, rows = TILE_GRID
    col, row = tile_v % cols, tile_v // cols
    u = (col + a) / cols
    v = (row + b) / rows
    uv = np.column_stack([u, v]).astype(np.float32)
    f_out = np.arange(len(v_out), dtype=np.int32).reshape(-1, 3)
    return v_out, f_out, n_out, uv, tile
