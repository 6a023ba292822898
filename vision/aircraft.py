"""The aircraft model seen by the cameras: a textured triangle mesh plus its skeleton points (paper §III.E).

Units and axes
    Every model is held in **body FRD metres about the centre of rotation** (the rig pivot): x out of the
    nose, y out of the right wing, z down. A user mesh (STL/OBJ/PLY/GLB, anything trimesh reads) comes with a
    small TOML skeleton file that says how to get there::

        units = "mm"                 # "m" (default), "cm", "mm" or "in": units of the mesh and of the points below
        axes = ["x", "-y", "-z"]     # body FRD axes expressed in mesh axes; default ["x", "y", "z"].
                                     # e.g. a CAD mesh with x forward, y left, z up (FLU) → ["x", "-y", "-z"]
        origin = [412.0, 0.0, 35.0]  # centre of rotation in mesh coordinates (default [0, 0, 0])
        [skeleton]                   # the six points of SKELETON_NAMES, in mesh coordinates
        nose = [980.0, 0.0, 20.0]
        left_wing_tip = [300.0, 390.0, 40.0]
        ...

    The body frame must be the frame whose attitude the rig reports (zero attitude = level, nose north).
    A mesh with a UV map and an image texture keeps it (converted to grey); vertex colours become the albedo;
    a bare mesh gets a generic painted-panel texture (box-projected) so that corner trackers have features.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.errors import RigInputError
from vision.sim.hawk import ATLAS_CENTER_M, ATLAS_HALF_SIZE_M, hawk_mesh, hawk_skeleton, paint_hawk
from vision.sim.mesh_build import box_project, smooth_normals
from vision.sim.texture import generic_atlas

__all__ = [
    "SKELETON_NAMES",
    "UNITS_M",
    "AircraftModel",
    "default_aircraft",
    "load_aircraft",
    "read_skeleton_toml",
]

FloatArray = NDArray[np.float64]

SKELETON_NAMES = ("nose", "left_wing_tip", "right_wing_tip", "hs_mid", "fin_tip", "tail")
"""Skeleton points (paper §III.E, plus the tail): nose tip, wing tips, horizontal-stabiliser midpoint, fin tip,
jet-pipe end."""

UNITS_M = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
"""Mesh units accepted in a skeleton file, in metres."""

_AXES = {"x": 0, "y": 1, "z": 2}
_SKELETON_KEYS = ("units", "axes", "origin", "skeleton")
_MAX_MODEL_SIZE_M = 20.0
"""Largest model extent accepted (m): beyond it the skeleton file's ``units`` are almost surely wrong."""
_MIN_MODEL_SIZE_M = 0.01
"""Smallest model extent accepted (m): a 1 m model read as ``mm`` is 1 mm across."""


@dataclass(frozen=True, eq=False)
class AircraftModel:
    """A textured mesh in body FRD metres about the centre of rotation, and its skeleton.

    Attributes:
        vertices_b_m: (V, 3) float64 vertex positions, body FRD, m.
        faces: (F, 3) int32 vertex indices.
        uv: (V, 2) float32 texture coordinates in [0, 1] (v = 0 at the first texture row) or None.
        texture: (H, W) uint8 grey albedo or None.
        vertex_albedo: (V,) float32 albedo in [0, 1] (used when there is no texture) or None.
        skeleton_b_m: ordered dict name → (3,) body FRD m, keys :data:`SKELETON_NAMES`.
        normals_b: (V, 3) unit vertex normals (smooth shading) or None (the renderer computes them).
        name: a label.
        closed_outward: every part closed and wound counter-clockwise seen from outside (enables culling).
    """

    vertices_b_m: FloatArray
    faces: NDArray[np.int32]
    uv: NDArray[np.float32] | None
    texture: NDArray[np.uint8] | None
    vertex_albedo: NDArray[np.float32] | None
    skeleton_b_m: dict[str, FloatArray]
    normals_b: FloatArray | None = None
    name: str = "model"
    closed_outward: bool = False
    """True if every part is closed and wound counter-clockwise seen from outside (back faces may be culled)."""
    _extent: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices_b_m, dtype=np.float64)
        f = np.asarray(self.faces, dtype=np.int32)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3 or not np.all(np.isfinite(v)):
            raise RigInputError(f"aircraft {self.name}: vertices must be a finite (V, 3) array, got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) < 1 or f.min() < 0 or f.max() >= len(v):
            raise RigInputError(f"aircraft {self.name}: faces must be (F, 3) indices into {len(v)} vertices")
        _check_size(v, f"aircraft {self.name}")
        if self.uv is not None and np.shape(self.uv) != (len(v), 2):
            raise RigInputError(f"aircraft {self.name}: uv must be (V, 2), got {np.shape(self.uv)}")
        if self.texture is not None and (np.ndim(self.texture) != 2 or np.asarray(self.texture).dtype != np.uint8):
            raise RigInputError(f"aircraft {self.name}: texture must be a (H, W) uint8 array")
        if (self.texture is None) != (self.uv is None):
            raise RigInputError(f"aircraft {self.name}: texture and uv go together")
        if self.vertex_albedo is not None and np.shape(self.vertex_albedo) != (len(v),):
            raise RigInputError(f"aircraft {self.name}: vertex_albedo must be (V,), got {np.shape(self.vertex_albedo)}")
        if self.normals_b is not None and np.shape(self.normals_b) != (len(v), 3):
            raise RigInputError(f"aircraft {self.name}: normals_b must be (V, 3), got {np.shape(self.normals_b)}")
        if tuple(self.skeleton_b_m) != SKELETON_NAMES:
            raise RigInputError(f"aircraft {self.name}: skeleton keys must be {SKELETON_NAMES} in order, "
                                f"got {tuple(self.skeleton_b_m)}")
        skel = {k: np.asarray(p, dtype=np.float64).reshape(3) for k, p in self.skeleton_b_m.items()}
        object.__setattr__(self, "vertices_b_m", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "skeleton_b_m", skel)
        object.__setattr__(self, "_extent", np.vstack([v.min(axis=0), v.max(axis=0)]))

    @property
    def skeleton_array_b_m(self) -> FloatArray:
        """Skeleton points (6, 3) body FRD m in :data:`SKELETON_NAMES` order."""
        return np.vstack([self.skeleton_b_m[k] for k in SKELETON_NAMES])

    @property
    def bounds_b_m(self) -> FloatArray:
        """(2, 3) min and max corner of the axis-aligned bounding box, body FRD m."""
        return self._extent.copy()

    @property
    def bbox_corners_b_m(self) -> FloatArray:
        """(8, 3) corners of the bounding box, body FRD m."""
        lo, hi = self._extent
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def default_aircraft(*, detail: int = 1, texture_px: int = 1024) -> AircraftModel:
    """The procedural 1/12-scale Hawk-like jet (see :mod:`vision.sim.hawk`), painted, with its skeleton.

    ``detail`` scales the mesh resolution; ``texture_px`` is the size of each of the six atlas tiles.
    """
    v, f = hawk_mesh(detail)
    n = smooth_normals(v, f)
    v2, f2, n2, uv, _ = box_project(v, f, n, center_m=ATLAS_CENTER_M, half_size_m=ATLAS_HALF_SIZE_M)
    return AircraftModel(
        vertices_b_m=v2, faces=f2, uv=uv, texture=paint_hawk(texture_px), vertex_albedo=None,
        skeleton_b_m=hawk_skeleton(), normals_b=n2, name="hawk-1/12", closed_outward=True,
    )


# --- user meshes ---------------------------------------------------------------------------------------------


def _axes_matrix(axes: Any, where: str) -> FloatArray:
    """Rows: body axes in mesh axes (p_b = M @ p_mesh)."""
    if not isinstance(axes, list) or len(axes) != 3 or not all(isinstance(a, str) for a in axes):
        raise RigInputError(f"{where}: axes must be a list of three strings like [\"x\", \"-y\", \"-z\"], got {axes!r}")
    M = np.zeros((3, 3))
    for row, a in enumerate(axes):
        sign = -1.0 if a.startswith("-") else 1.0
        key = a.lstrip("+-").lower()
        if key not in _AXES:
            raise RigInputError(f"{where}: axes[{row}] = {a!r}: expected x, y or z with an optional sign")
        M[row, _AXES[key]] = sign
    if abs(abs(np.linalg.det(M)) - 1.0) > 1e-9:
        raise RigInputError(f"{where}: axes {axes!r} repeat an axis")
    if np.linalg.det(M) < 0:
        raise RigInputError(f"{where}: axes {axes!r} form a left-handed (mirrored) frame")
    return M


def _check_size(vertices_b_m: FloatArray, where: str, units: str | None = None) -> None:
    """Reject a model whose largest extent is outside [_MIN_MODEL_SIZE_M, _MAX_MODEL_SIZE_M] (wrong units)."""
    size = float(np.ptp(vertices_b_m, axis=0).max())
    if not _MIN_MODEL_SIZE_M <= size <= _MAX_MODEL_SIZE_M:
        read_as = "" if units is None else f" with units = {units!r}"
        raise RigInputError(
            f"{where}: model is {size:.4g} m across{read_as} — wrong units? (a rig model is "
            f"{_MIN_MODEL_SIZE_M:g}–{_MAX_MODEL_SIZE_M:g} m; set units = \"m\", \"cm\", \"mm\" or \"in\" "
            "in the skeleton file)"
        )


_SKELETON_MARGIN = 0.1
"""How far (fraction of the model's largest extent) a skeleton point may lie outside the mesh's bounding box."""


def _check_skeleton_on_mesh(vertices_b_m: FloatArray, skeleton_b_m: dict[str, FloatArray], where: str,
                            origin: FloatArray, scale: float, M: FloatArray) -> None:
    """Reject skeleton points that are not on the model (another unit or frame than the mesh)."""
    lo, hi = vertices_b_m.min(axis=0), vertices_b_m.max(axis=0)
    margin = _SKELETON_MARGIN * float(np.ptp(vertices_b_m, axis=0).max())
    for name, p in skeleton_b_m.items():
        if np.any(p < lo - margin) or np.any(p > hi + margin):
            lo_mesh = (lo / scale) @ M + origin
            hi_mesh = (hi / scale) @ M + origin
            box = ", ".join(f"{min(a, b):.4g}…{max(a, b):.4g}" for a, b in zip(lo_mesh, hi_mesh, strict=True))
            mesh_p = (p / scale) @ M + origin
            raise RigInputError(
                f"{where}: skeleton.{name} = {[round(float(c), 6) for c in mesh_p]} is off the mesh (mesh "
                f"coordinates x, y, z span {box}); skeleton points are in the mesh's own coordinates and units"
            )


def _vec3(value: Any, where: str) -> FloatArray:
    if not isinstance(value, list) or len(value) != 3 or not all(
            isinstance(c, int | float) and not isinstance(c, bool) and math.isfinite(c) for c in value):
        raise RigInputError(f"{where}: expected three finite numbers, got {value!r}")
    return np.asarray(value, dtype=np.float64)


def read_skeleton_toml(path: str | Path) -> tuple[float, FloatArray, FloatArray, dict[str, FloatArray]]:
    """Read a skeleton file: (metres per mesh unit, axes matrix (3, 3), origin (3,) mesh units,
    skeleton points in mesh units). Unknown keys and missing points raise :class:`RigInputError`."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise RigInputError(f"{p}: not valid TOML: {exc}") from exc
    unknown = sorted(set(data) - set(_SKELETON_KEYS))
    if unknown:
        raise RigInputError(f"{p}: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(_SKELETON_KEYS)})")
    units = data.get("units", "m")
    if units not in UNITS_M:
        raise RigInputError(f"{p}: units = {units!r}: expected one of {', '.join(UNITS_M)}")
    M = _axes_matrix(data.get("axes", ["x", "y", "z"]), f"{p}")
    origin = _vec3(data.get("origin", [0.0, 0.0, 0.0]), f"{p}: origin")
    skel_raw = data.get("skeleton")
    if not isinstance(skel_raw, dict):
        raise RigInputError(f"{p}: missing [skeleton] table with points {', '.join(SKELETON_NAMES)}")
    extra = sorted(set(skel_raw) - set(SKELETON_NAMES))
    if extra:
        raise RigInputError(f"{p}: unknown key(s) skeleton.{', skeleton.'.join(extra)} "
                            f"(allowed: {', '.join(SKELETON_NAMES)})")
    missing = [k for k in SKELETON_NAMES if k not in skel_raw]
    if missing:
        raise RigInputError(f"{p}: skeleton is missing point(s) {', '.join(missing)}")
    skel = {k: _vec3(skel_raw[k], f"{p}: skeleton.{k}") for k in SKELETON_NAMES}
    return UNITS_M[units], M, origin, skel


def _to_body(points: ArrayLike, scale: float, M: FloatArray, origin: FloatArray) -> FloatArray:
    return np.asarray((np.asarray(points, dtype=np.float64) - origin) @ M.T * scale, dtype=np.float64)


def load_aircraft(mesh_path: str | Path, skeleton_path: str | Path) -> AircraftModel:
    """A user model: mesh file (anything trimesh reads) + TOML skeleton file (see the module docstring)."""
    import trimesh

    mp = Path(mesh_path)
    if not mp.is_file():
        raise RigInputError(f"{mp}: mesh file not found")
    scale, M, origin, skel_mesh = read_skeleton_toml(skeleton_path)
    try:
        loaded = trimesh.load(str(mp), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise RigInputError(f"{mp}: cannot read mesh: {exc}") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise RigInputError(f"{mp}: no triangles in the mesh")
    v = _to_body(loaded.vertices, scale, M, origin)
    # before texturing: the generic atlas of a model read in the wrong units (1 km) would take hours
    units = next(k for k, m in UNITS_M.items() if m == scale)
    _check_size(v, f"{mp} (skeleton {Path(skeleton_path)})", units)
    f = np.asarray(loaded.faces, dtype=np.int32)
    skel = {k: _to_body(p, scale, M, origin) for k, p in skel_mesh.items()}
    _check_skeleton_on_mesh(v, skel, f"{Path(skeleton_path)}", origin, scale, M)
    uv, tex, albedo = _appearance(loaded)
    if uv is not None and tex is not None:
        n = smooth_normals(v, f)
        return AircraftModel(v, f, uv, tex, None, skel, normals_b=n, name=mp.stem)
    if albedo is not None:
        return AircraftModel(v, f, None, None, albedo, skel, normals_b=smooth_normals(v, f), name=mp.stem)
    n = smooth_normals(v, f)
    center = 0.5 * (v.min(axis=0) + v.max(axis=0))
    half = 0.5 * float(np.ptp(v, axis=0).max()) * 1.02 + 1e-3
    v2, f2, n2, uv2, _ = box_project(v, f, n, center_m=center, half_size_m=half)
    return AircraftModel(v2, f2, uv2, generic_atlas(1024, half, center), None, skel, normals_b=n2, name=mp.stem)


def _appearance(mesh: Any) -> tuple[NDArray[np.float32] | None, NDArray[np.uint8] | None, NDArray[np.float32] | None]:
    """(uv, grey texture, vertex albedo) from a trimesh visual, whichever it has."""
    visual = getattr(mesh, "visual", None)
    if visual is None:
        return None, None, None
    kind = getattr(visual, "kind", None)
    if kind == "texture":
        uv = getattr(visual, "uv", None)
        image = getattr(getattr(visual, "material", None), "image", None)
        if image is None:
            image = getattr(getattr(visual, "material", None), "baseColorTexture", None)
        if uv is not None and image is not None and len(uv) == len(mesh.vertices):
            grey = np.asarray(image.convert("L"), dtype=np.uint8)
            uv_np = np.asarray(uv, dtype=np.float32).copy()
            uv_np[:, 1] = 1.0 - uv_np[:, 1]  # OBJ/glTF v runs up from the image bottom; ours from row 0
            return uv_np % 1.0, grey, None
    if kind == "vertex":
        colors = np.asarray(visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0
        grey = (0.299 * colors[:, 0] + 0.587 * colors[:, 1] + 0.114 * colors[:, 2]).astype(np.float32)
        if float(np.ptp(grey)) > 1e-3:
            return None, None, grey
    return None, None, None
