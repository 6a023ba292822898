"""The wind-tunnel scene behind the model: the test section's floor and far wall, and their textures.

Earth NED metres (the frame of the camera poses): the floor is the plane z = ``FLOOR_Z_M``, 12 m × 12 m, the far
wall the plane y = ``WALL_Y_M``, 12 m wide, up from the floor. The renderer draws them once per camera, through
the lens, as the static background (:class:`vision.sim.render.Renderer`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from vision.sim.texture import fractal_noise

__all__ = ["FLOOR_Z_M", "WALL_Y_M", "tunnel_mesh", "tunnel_textures"]

FloatArray = NDArray[np.float64]
U8Array = NDArray[np.uint8]

FLOOR_Z_M = 1.1
"""Floor plane of the test section, earth NED z (m, down positive: below the model)."""
WALL_Y_M = -1.6
"""Far wall of the test section, earth NED y (m)."""


def tunnel_textures(seed: int = 3) -> tuple[U8Array, U8Array]:
    """(floor, wall) grey textures (1024, 1024) uint8: concrete floor with joints, markings and scuffs;
    wall of bolted panels with seams, stencils and grime."""
    import cv2

    rng = np.random.default_rng(seed)
    n = 1024
    floor = 104.0 + 16.0 * fractal_noise((n, n), rng, base_cells=8, octaves=8, persistence=0.7)
    floor += 6.0 * rng.standard_normal((n, n))
    f8 = np.clip(floor, 0, 255).astype(np.uint8)
    step = n // 8  # 1.5 m joints on a 12 m floor
    for k in range(0, n, step):
        cv2.line(f8, (k, 0), (k, n - 1), 62, 2, cv2.LINE_AA)
        cv2.line(f8, (0, k), (n - 1, k), 62, 2, cv2.LINE_AA)
    for _ in range(220):
        c = tuple(int(v) for v in rng.integers(0, n, 2))
        cv2.ellipse(f8, c, (int(rng.integers(2, 14)), int(rng.integers(1, 5))), float(rng.uniform(0, 180)), 0, 360,
                    int(rng.integers(60, 160)), -1, cv2.LINE_AA)
    cv2.line(f8, (0, n // 2 + 60), (n - 1, n // 2 + 60), 175, 6, cv2.LINE_AA)
    cv2.line(f8, (0, n // 2 - 60), (n - 1, n // 2 - 60), 175, 6, cv2.LINE_AA)
    wall = 96.0 + 20.0 * fractal_noise((n, n), rng, base_cells=8, octaves=8, persistence=0.72)
    w8 = np.clip(wall + 7.0 * rng.standard_normal((n, n)), 0, 255).astype(np.uint8)
    for i in range(8):
        for j in range(6):
            x0, y0 = i * n // 8, j * n // 6
            shade = int(rng.integers(-14, 14))
            w8[y0 + 3:y0 + n // 6 - 3, x0 + 3:x0 + n // 8 - 3] = np.clip(
                w8[y0 + 3:y0 + n // 6 - 3, x0 + 3:x0 + n // 8 - 3].astype(int) + shade, 0, 255).astype(np.uint8)
            for bx, by in ((x0 + 10, y0 + 10), (x0 + n // 8 - 10, y0 + 10), (x0 + 10, y0 + n // 6 - 10),
                           (x0 + n // 8 - 10, y0 + n // 6 - 10)):
                cv2.circle(w8, (bx, by), 3, 150, -1, cv2.LINE_AA)
    for k in range(0, n, n // 8):
        cv2.line(w8, (k, 0), (k, n - 1), 50, 3, cv2.LINE_AA)
    for k in range(0, n, n // 6):
        cv2.line(w8, (0, k), (n - 1, k), 50, 3, cv2.LINE_AA)
    for j in range(4):
        cv2.putText(w8, f"TS-{j + 1}", (40 + j * 250, 560), cv2.FONT_HERSHEY_SIMPLEX, 1.6, 165, 4, cv2.LINE_AA)
    return f8, w8


def tunnel_mesh() -> tuple[FloatArray, NDArray[np.int32], FloatArray, NDArray[np.float32], list[int]]:
    """Floor (z = 1.1 m) and far wall (y = −1.6 m) quads in earth NED: vertices, faces, normals, uv, and the
    face count per texture (floor, wall)."""
    fz, wy = FLOOR_Z_M, WALL_Y_M
    floor_v = np.array([[-6, -6, fz], [6, -6, fz], [6, 6, fz], [-6, 6, fz]], dtype=np.float64)
    wall_v = np.array([[-6, wy, -6], [6, wy, -6], [6, wy, fz], [-6, wy, fz]], dtype=np.float64)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float32)
    v = np.vstack([floor_v, wall_v])
    n = np.vstack([np.tile([0.0, 0.0, -1.0], (4, 1)), np.tile([0.0, 1.0, 0.0], (4, 1))])
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], dtype=np.int32)
    return v, f, n, np.vstack([uv, uv]), [2, 2]
