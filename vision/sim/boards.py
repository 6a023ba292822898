"""Simulated calibration photographs: a printed board, posed in front of the rig cameras, rendered by the
simulator's renderer (same lens model, distortion, anti-aliasing, noise and tunnel background as a run).

The board is a flat textured plate handed to :class:`vision.sim.render.Renderer` as a model (its "body" frame is
the board frame of :mod:`vision.calibration.boards`), so a board corner ``X_b`` lands where
``camera.project(R_eb X_b + p_e)`` puts it.

Views (:func:`calibration_views`), seeded:

* ``dedicated`` — per camera, the board at 0.4–0.85 of the stand-off, tilted 10–40° about a random in-plane
  axis and turned ±25° in its plane, centred on points spread over the whole image (for intrinsics);
* ``shared`` — near the centre of rotation, facing the bisector of the two cameras (≈ 45° to each), turned
  and tilted by up to 15° (for the relative pose);
* ``place`` — one view per camera of the board lying level, printed face up, centred on the centre of
  rotation (board x north, y east; pose roll = pitch = yaw = 0): a board "at a known pose" for the top
  camera. (The side camera, level with it, sees it edge-on: its ``place`` view is omitted.)
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import euler_from_matrix, quaternion_from_matrix
from fusion.errors import RigInputError
from vision.aircraft import SKELETON_NAMES, AircraftModel
from vision.calibration.boards import Board, board_image
from vision.camera import Camera
from vision.sim.render import Renderer, RenderSettings, frame_seed

__all__ = ["BoardView", "board_model", "calibration_views", "render_views"]

FloatArray = NDArray[np.float64]
U8Array = NDArray[np.uint8]

_TEXTURE_MAX_PX = 8192


@dataclass(frozen=True)
class BoardView:
    """One simulated photograph (or a simultaneous pair) of the board.

    Attributes:
        kind: ``"dedicated"``, ``"shared"`` or ``"place"``.
        index: number within its kind (and camera, for ``dedicated``).
        cameras: names of the cameras that take this view.
        R_eb: (3, 3) board → earth (NED) rotation.
        p_e_m: (3,) board-frame origin in earth NED, m.
    """

    kind: str
    index: int
    cameras: tuple[str, ...]
    R_eb: FloatArray
    p_e_m: FloatArray

    @property
    def pose_deg_m(self) -> tuple[float, float, float, float, float, float]:
        """(roll, pitch, yaw in degrees, N, E, D in m): the ``--board-pose`` of this view."""
        e = np.degrees(euler_from_matrix(self.R_eb))
        p = self.p_e_m
        return (float(e[0]), float(e[1]), float(e[2]), float(p[0]), float(p[1]), float(p[2]))


def _pow2_at_least(n: int) -> int:
    return 1 << max(0, math.ceil(math.log2(max(1, n))))


def board_model(board: Board) -> AircraftModel:
    """The printed board (squares plus a white margin) as a flat textured plate in the board frame.

    The texture is a power of two on each side, with a power-of-two number of texels per square and the
    squares on coarse texel boundaries: the renderer's mipmap levels then halve it exactly, with no resampling
    shift (an odd-sized texture's mipmaps are shifted and scaled by up to ~0.1 %, which biases the corners
    by view distance).
    """
    sx, sy = board.squares
    px = 256
    while px > 8 and _pow2_at_least((max(sx, sy) + 1) * px) > _TEXTURE_MAX_PX:
        px //= 2
    inner, _ = board_image(board, px, margin_squares=0.0)
    w_px, h_px = _pow2_at_least((sx + 1) * px), _pow2_at_least((sy + 1) * px)
    mx = (w_px - sx * px) // 2 // (px // 2) * (px // 2)
    my = (h_px - sy * px) // 2 // (px // 2) * (px // 2)
    tex = np.full((h_px, w_px), 255, dtype=np.uint8)
    tex[my:my + sy * px, mx:mx + sx * px] = inner
    m_per_px = board.square_m / px
    x0, y0 = board.squares_origin_m
    left, top = x0 - mx * m_per_px, y0 - my * m_per_px
    right, bottom = left + w_px * m_per_px, top + h_px * m_per_px
    v = np.array([[left, top, 0.0], [right, top, 0.0], [right, bottom, 0.0], [left, bottom, 0.0]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], dtype=np.float32)
    faces = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    normals = np.tile([0.0, 0.0, -1.0], (4, 1))  # the printed face looks along -z (towards its viewer)
    skeleton = {name: v[i % 4].copy() for i, name in enumerate(SKELETON_NAMES)}
    return AircraftModel(vertices_b_m=v, faces=faces, uv=uv, texture=tex, vertex_albedo=None,
                         skeleton_b_m=skeleton, normals_b=normals, name=f"board {board.spec}")


def _rot(axis: FloatArray, angle_rad: float) -> FloatArray:
    import cv2

    r, _ = cv2.Rodrigues(np.asarray(axis, dtype=np.float64).reshape(3) * angle_rad)
    return np.asarray(r, dtype=np.float64)


def _board_centre_b(board: Board) -> FloatArray:
    x0, y0 = board.squares_origin_m
    w, h = board.size_m
    return np.array([x0 + w / 2, y0 + h / 2, 0.0])


def _visible(cam: Camera, board: Board, R_eb: FloatArray, p_e: FloatArray, min_fraction: float) -> bool:
    pts_e = board.corners_board_m @ R_eb.T + p_e
    z = cam.points_camera(pts_e)[:, 2]
    if np.any(z <= 0.1):
        return False
    uv = cam.project(pts_e)
    inside = (uv[:, 0] >= 3) & (uv[:, 0] <= cam.width - 4) & (uv[:, 1] >= 3) & (uv[:, 1] <= cam.height - 4)
    return float(np.mean(inside)) >= min_fraction


def _dedicated(cam: Camera, board: Board, rng: np.random.Generator, n: int, min_fraction: float) -> list[BoardView]:
    standoff = float(np.linalg.norm(cam.center_e_m))
    centre_b = _board_centre_b(board)
    # target pixels: a jittered grid over the image, so the corners cover it (corners and edges included)
    g = int(np.ceil(np.sqrt(n)))
    cells = [(i, j) for j in range(g) for i in range(g)]
    rng.shuffle(cells)
    views: list[BoardView] = []
    attempts = failed = 0
    while len(views) < n:
        attempts += 1
        if attempts > 200 * n:
            raise RigInputError(f"calibration views: cannot place the board {board.spec} in camera {cam.name}'s "
                                "view (board too large or too small for the lens?)")
        i, j = cells[len(views) % len(cells)]
        shrink = max(0.0, 1.0 - 0.02 * failed)  # a board that does not fit there moves towards the centre
        u = cam.width / 2 + shrink * ((i + rng.uniform(0.2, 0.8)) / g - 0.5) * cam.width
        v = cam.height / 2 + shrink * ((j + rng.uniform(0.2, 0.8)) / g - 0.5) * cam.height
        depth = standoff * rng.uniform(0.4, 0.85)
        axis_angle = rng.uniform(0, 2 * np.pi)
        tilt = np.radians(rng.uniform(20.0, 55.0))
        spin = np.radians(rng.uniform(-25.0, 25.0))
        R_cb = _rot(np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0]), tilt) @ _rot(np.array([0, 0, 1.0]), spin)
        ray = np.append(np.linalg.inv(cam.K[:2, :2]) @ (np.array([u, v]) - cam.K[:2, 2]), 1.0)
        centre_c = depth * ray
        origin_c = centre_c - R_cb @ centre_b
        R_eb = cam.R_ce.T @ R_cb
        p_e = cam.R_ce.T @ (origin_c - cam.t_ce_m)
        if _visible(cam, board, R_eb, p_e, min_fraction):
            views.append(BoardView("dedicated", len(views), (cam.name,), R_eb, p_e))
            failed = 0
        else:
            failed += 1
    return views


def _shared(cams: Sequence[Camera], board: Board, rng: np.random.Generator, n: int) -> list[BoardView]:
    centre_b = _board_centre_b(board)
    views: list[BoardView] = []
    attempts = 0
    while len(views) < n:
        attempts += 1
        if attempts > 200 * n:
            raise RigInputError(f"calibration views: cannot place the board {board.spec} where both cameras see it")
        centre_e = rng.uniform([-0.25, -0.15, -0.15], [0.25, 0.15, 0.15])
        to_cams = [c.center_e_m - centre_e for c in cams]
        bis = np.sum([d / np.linalg.norm(d) for d in to_cams], axis=0)
        z_b = -bis / np.linalg.norm(bis)
        x_b = np.array([1.0, 0.0, 0.0]) - z_b * z_b[0]
        x_b /= np.linalg.norm(x_b)
        R0 = np.column_stack([x_b, np.cross(z_b, x_b), z_b])
        axis_angle = rng.uniform(0, 2 * np.pi)
        R_eb = R0 @ _rot(np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0]), np.radians(rng.uniform(0, 15))) \
            @ _rot(np.array([0, 0, 1.0]), np.radians(rng.uniform(-15, 15)))
        p_e = centre_e - R_eb @ centre_b
        if all(_visible(c, board, R_eb, p_e, 1.0) for c in cams):
            views.append(BoardView("shared", len(views), tuple(c.name for c in cams), R_eb, p_e))
    return views


def calibration_views(cameras: Sequence[Camera], board: Board, *, seed: int, n_dedicated: int = 40,
                      n_shared: int = 16, min_fraction: float = 0.6) -> list[BoardView]:
    """The board poses of a simulated calibration session (see the module docstring).

    Args:
        cameras: the rig cameras (the first is the one placed by the ``place`` view, normally ``top``).
        board: the board.
        seed: RNG seed of the poses.
        n_dedicated: views per camera for its intrinsics.
        n_shared: simultaneous views by all cameras (skipped with fewer than two cameras).
        min_fraction: smallest fraction of a dedicated view's corners inside the image (charuco boards may be
            partly outside; a chessboard needs 1.0).
    """
    if n_dedicated < 0 or n_shared < 0:
        raise RigInputError("calibration views: counts must be >= 0")
    rng = np.random.default_rng(seed)
    frac = 1.0 if board.kind == "chessboard" else min_fraction
    views: list[BoardView] = []
    for cam in cameras:
        views += _dedicated(cam, board, rng, n_dedicated, frac)
    if len(cameras) >= 2 and n_shared:
        views += _shared(cameras, board, rng, n_shared)
    R_level = np.eye(3)
    p_level = -_board_centre_b(board)
    for cam in cameras[:1]:
        if _visible(cam, board, R_level, p_level, 1.0):
            views.append(BoardView("place", 0, (cam.name,), R_level, p_level))
    return views


def render_views(cameras: Sequence[Camera], board: Board, views: Sequence[BoardView], *, seed: int,
                 settings: RenderSettings | None = None) -> Iterator[tuple[BoardView, dict[str, U8Array]]]:
    """Render each view with each of its cameras: yields (view, {camera name: (H, W) uint8 image})."""
    model = board_model(board)
    by_name = {c.name: c for c in cameras}
    for view in views:
        for name in view.cameras:
            if name not in by_name:
                raise RigInputError(f"calibration view {view.kind} {view.index}: unknown camera {name!r}")
    renderers: dict[tuple[str, ...], Renderer] = {}
    try:
        for k, view in enumerate(views):
            if view.cameras not in renderers:
                ctx = next(iter(renderers.values())).ctx if renderers else None
                renderers[view.cameras] = Renderer(model, [by_name[n] for n in view.cameras], settings, ctx=ctx)
            images = renderers[view.cameras].render(quaternion_from_matrix(view.R_eb), view.p_e_m,
                                                    seed=frame_seed(seed, k, 7))
            yield view, dict(zip(view.cameras, images, strict=True))
    finally:
        # the first renderer owns the shared GL context: close it last
        for r in reversed(list(renderers.values())):
            r.close()
