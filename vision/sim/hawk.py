"""The procedural 1/12-scale BAe-Hawk-like jet: geometry, mesh and paint scheme.

Body FRD metres about the centre of rotation (the rig pivot, near the CG at ≈30 % of the mean chord):
nose tip at x = +0.52, jet-pipe end at x = −0.48 (length 1.00 m), wing span 0.78 m (tips at y = ±0.39),
fin tip 0.255 m above the centreline. Low swept tapered wing (26° leading-edge sweep, 2° dihedral),
all-moving tailplane with 10° anhedral, swept fin, bubble canopy, side intakes.

Paint (grey albedo): white upper surfaces, light-grey undersides, red (mid-grey) nose, wing-tip and fin
bands and cheat line, black anti-glare panel, dark canopy glazing with frames, type-D roundels, fin flash,
serials and stencils, panel lines, rivet rows, access panels, exhaust soot and weathering.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import PchipInterpolator

from vision.sim.mesh_build import Mesh, loft, merge, mirror_y, surface
from vision.sim.texture import TilePainter, apply_grime, atlas_tiles

__all__ = ["ATLAS_CENTER_M", "ATLAS_HALF_SIZE_M", "NOSE_X_M", "TAIL_X_M", "hawk_mesh", "hawk_skeleton", "paint_hawk"]

FloatArray = NDArray[np.float64]

NOSE_X_M = 0.52
TAIL_X_M = -0.48
LENGTH_M = NOSE_X_M - TAIL_X_M

ATLAS_CENTER_M = (0.0, 0.0, -0.08)
"""Body point at the centre of every atlas tile."""
ATLAS_HALF_SIZE_M = 0.56
"""Half-size of the square each atlas tile maps (m)."""

# --- fuselage: half-width, half-height up, half-height down, centre-line z, at fraction s aft of the nose ----
_FUS_S = np.array([0.0, 0.01, 0.03, 0.06, 0.10, 0.15, 0.21, 0.28, 0.34, 0.40, 0.48, 0.56, 0.64, 0.72, 0.80,
                   0.88, 0.95, 1.0])
_FUS_A = np.array([0.0, 0.009, 0.017, 0.025, 0.032, 0.038, 0.043, 0.046, 0.050, 0.054, 0.055, 0.052, 0.047,
                   0.042, 0.036, 0.031, 0.028, 0.027])
_FUS_UP = np.array([0.0, 0.009, 0.016, 0.024, 0.031, 0.037, 0.043, 0.048, 0.052, 0.054, 0.054, 0.051, 0.047,
                    0.043, 0.037, 0.032, 0.029, 0.028])
_FUS_DN = np.array([0.0, 0.009, 0.016, 0.023, 0.029, 0.034, 0.039, 0.043, 0.047, 0.050, 0.051, 0.049, 0.045,
                    0.040, 0.034, 0.029, 0.026, 0.025])
_FUS_ZC = np.array([0.012, 0.012, 0.011, 0.010, 0.008, 0.006, 0.004, 0.002, 0.001, 0.0, 0.0, -0.001, -0.003,
                    -0.005, -0.007, -0.009, -0.010, -0.010])
_SUPER = 2.6  # super-ellipse exponent of the fuselage cross-section (slightly boxy)

# --- wing (starboard), chord plane z and planform -----------------------------------------------------------
WING_ROOT_Y, WING_TIP_Y = 0.0, 0.39
WING_LE_ROOT_X, WING_CHORD_ROOT = 0.118, 0.245  # at y = 0 (inside the fuselage)
WING_LE_TIP_X, WING_CHORD_TIP = -0.072, 0.085
WING_Z_ROOT, WING_DIHEDRAL_DEG = 0.030, 2.0
# --- tailplane ---------------------------------------------------------------------------------------------
TP_ROOT_Y, TP_TIP_Y = 0.0, 0.185
TP_LE_ROOT_X, TP_CHORD_ROOT = -0.318, 0.125
TP_LE_TIP_X, TP_CHORD_TIP = -0.415, 0.050
TP_Z_ROOT, TP_ANHEDRAL_DEG = 0.004, 10.0
# --- fin (span along −z) -------------------------------------------------------------------------------------
FIN_ROOT_Z, FIN_TIP_Z = -0.030, -0.255
FIN_LE_ROOT_X, FIN_CHORD_ROOT = -0.215, 0.235
FIN_LE_TIP_X, FIN_CHORD_TIP = -0.398, 0.078


def _fuselage_profile(x: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    s = np.clip((NOSE_X_M - x) / LENGTH_M, 0.0, 1.0)
    return tuple(PchipInterpolator(_FUS_S, tab)(s) for tab in (_FUS_A, _FUS_UP, _FUS_DN, _FUS_ZC))  # type: ignore[return-value]


def _superellipse_ring(m: int, a: float, up: float, dn: float, zc: float, x: float) -> FloatArray:
    phi = np.linspace(0.0, 2.0 * np.pi, m, endpoint=False)
    c, s = np.cos(phi), np.sin(phi)
    cy = np.sign(c) * np.abs(c) ** (2.0 / _SUPER)
    sz = np.sign(s) * np.abs(s) ** (2.0 / _SUPER)
    z = zc - np.where(sz > 0, up, dn) * sz  # sin > 0: upper half (−z is up)
    return np.column_stack([np.full(m, x), a * cy, z])


def _wing_le(y: FloatArray, le_root: float, le_tip: float, y_root: float, y_tip: float) -> FloatArray:
    return np.asarray(le_root + (le_tip - le_root) * (y - y_root) / (y_tip - y_root), dtype=np.float64)


def wing_planform(y: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Starboard wing leading-edge x, chord and chord-plane z (m) at span stations y (m)."""
    le = _wing_le(y, WING_LE_ROOT_X, WING_LE_TIP_X, WING_ROOT_Y, WING_TIP_Y)
    chord = _wing_le(y, WING_CHORD_ROOT, WING_CHORD_TIP, WING_ROOT_Y, WING_TIP_Y)
    z = WING_Z_ROOT - np.tan(np.deg2rad(WING_DIHEDRAL_DEG)) * y
    return le, chord, z


def tail_planform(y: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Starboard tailplane leading-edge x, chord and chord-plane z (m) at span stations y (m)."""
    le = _wing_le(y, TP_LE_ROOT_X, TP_LE_TIP_X, TP_ROOT_Y, TP_TIP_Y)
    chord = _wing_le(y, TP_CHORD_ROOT, TP_CHORD_TIP, TP_ROOT_Y, TP_TIP_Y)
    z = TP_Z_ROOT + np.tan(np.deg2rad(TP_ANHEDRAL_DEG)) * y
    return le, chord, z


def fin_planform(z: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Fin leading-edge x and chord (m) at heights z (m, negative up)."""
    le = _wing_le(z, FIN_LE_ROOT_X, FIN_LE_TIP_X, FIN_ROOT_Z, FIN_TIP_Z)
    chord = _wing_le(z, FIN_CHORD_ROOT, FIN_CHORD_TIP, FIN_ROOT_Z, FIN_TIP_Z)
    return le, chord


def hawk_skeleton() -> dict[str, FloatArray]:
    """Skeleton points of paper §III.E (body FRD m): nose tip, wing tips (mid-chord of the tip section),
    horizontal-stabiliser midpoint (centre-line point at the tailplane root mid-chord), fin tip (mid-chord
    of the tip section) and tail (centre of the jet-pipe exit)."""
    le_w, c_w, z_w = wing_planform(np.array([WING_TIP_Y]))
    le_t, c_t, z_t = tail_planform(np.array([TP_ROOT_Y]))
    le_f, c_f = fin_planform(np.array([FIN_TIP_Z]))
    zc_nose = float(_fuselage_profile(np.array([NOSE_X_M]))[3][0])
    zc_tail = float(_fuselage_profile(np.array([TAIL_X_M]))[3][0])
    wx = float(le_w[0] - 0.5 * c_w[0])
    return {
        "nose": np.array([NOSE_X_M, 0.0, zc_nose]),
        "left_wing_tip": np.array([wx, -WING_TIP_Y, float(z_w[0])]),
        "right_wing_tip": np.array([wx, WING_TIP_Y, float(z_w[0])]),
        "hs_mid": np.array([float(le_t[0] - 0.5 * c_t[0]), 0.0, float(z_t[0])]),
        "fin_tip": np.array([float(le_f[0] - 0.5 * c_f[0]), 0.0, FIN_TIP_Z]),
        "tail": np.array([TAIL_X_M, 0.0, zc_tail]),
    }


def hawk_mesh(detail: int = 1) -> Mesh:
    """Triangle mesh of the jet (vertices (V, 3) body FRD m, faces (F, 3)); ``detail`` scales resolution."""
    m = 40 * detail
    # fuselage stations: dense at the nose
    t = np.linspace(0.0, 1.0, 60 * detail)
    xs = NOSE_X_M - LENGTH_M * (0.5 * (1 - np.cos(np.pi * t)) * 0.35 + 0.65 * t)
    a, up, dn, zc = _fuselage_profile(xs)
    rings = [_superellipse_ring(m, a[k], up[k], dn[k], zc[k], xs[k]) for k in range(len(xs))]
    fuselage = loft(rings)
    parts = [fuselage]

    # canopy: elliptic blister on the fuselage top between x = 0.325 and 0.105
    cx = np.linspace(0.325, 0.105, 22 * detail)
    u = (0.325 - cx) / (0.325 - 0.105)
    shape = np.sin(np.pi * np.clip(u, 0, 1) ** 0.8) ** 0.55
    _, up_c, _, zc_c = _fuselage_profile(cx)
    canopy_rings = []
    phi = np.linspace(0.0, np.pi, 16 * detail)
    for k in range(len(cx)):
        base_z = zc_c[k] - up_c[k] + 0.012
        half_w, h = 0.034 * shape[k] + 1e-4, 0.050 * shape[k] + 1e-4
        top = np.column_stack([np.full(len(phi), cx[k]), half_w * np.cos(phi), base_z - (h + 0.012) * np.sin(phi)])
        bottom = np.array([[cx[k], -half_w, base_z + 0.004], [cx[k], half_w, base_z + 0.004]])
        canopy_rings.append(np.vstack([top, bottom]))
    parts.append(loft(canopy_rings))

    # side intakes (starboard; mirrored): D-shaped ducts from x = 0.17 aft into the wing root
    ix = np.linspace(0.175, -0.02, 12 * detail)
    ring_pts = []
    for k, x in enumerate(ix):
        grow = min(1.0, 0.35 + 0.65 * k / 3.0)
        a_f, _, _, zc_f = _fuselage_profile(np.array([x]))
        y0 = float(a_f[0]) - 0.012
        phi_i = np.linspace(-0.5 * np.pi, 0.5 * np.pi, 14 * detail)
        outer = np.column_stack([np.full(len(phi_i), x), y0 + 0.026 * grow * np.cos(phi_i),
                                 float(zc_f[0]) + 0.004 + 0.030 * grow * np.sin(phi_i)])
        inner = np.array([[x, y0 - 0.01, float(zc_f[0]) + 0.034], [x, y0 - 0.01, float(zc_f[0]) - 0.026]])
        ring_pts.append(np.vstack([outer, inner]))
    intake = loft(ring_pts)
    parts += [intake, mirror_y(intake)]

    # wing
    yw = np.linspace(WING_ROOT_Y, WING_TIP_Y, 14 * detail)
    le, ch, zw = wing_planform(yw)
    tc = np.interp(yw, [WING_ROOT_Y, WING_TIP_Y], [0.11, 0.085])
    wing = surface(yw, le, ch, zw, tc, span_axis=1, n_chord=20 * detail)
    parts += [wing, mirror_y(wing)]
    # tailplane
    yt = np.linspace(TP_ROOT_Y, TP_TIP_Y, 8 * detail)
    le, ch, zt = tail_planform(yt)
    tail = surface(yt, le, ch, zt, 0.09, span_axis=1, n_chord=14 * detail)
    parts += [tail, mirror_y(tail)]
    # fin
    zf = np.linspace(FIN_ROOT_Z, FIN_TIP_Z, 10 * detail)
    le, ch = fin_planform(zf)
    parts.append(surface(zf, le, ch, 0.0, 0.085, span_axis=2, n_chord=16 * detail))
    return merge(parts)


# --- paint --------------------------------------------------------------------------------------------------

WHITE, LIGHT_GREY, RED, BLUE, BLACK, GLASS = 226, 168, 100, 52, 22, 38
PANEL, RIVET = 70, 120


def _roundel(p: TilePainter, c: tuple[float, float], r: float) -> None:
    p.circle(c, r, BLUE)
    p.circle(c, 0.62 * r, WHITE)
    p.circle(c, 0.30 * r, RED)


def _paint_surface_plan(p: TilePainter, rng: np.random.Generator, *, underside: bool) -> None:
    """Wings and tailplane seen from above/below, in the (x, y) tile."""
    for sign in (1.0, -1.0):
        ys = np.linspace(0.06, WING_TIP_Y, 40)
        le, ch, _ = wing_planform(ys)
        # red outer wing band (upper) / grey underside
        if not underside:
            band = ys >= 0.29
            p.polygon([[le[band][0] + 0.02, sign * 0.29], [le[band][0] + 0.02, sign * 0.42],
                       [(le - ch)[band][-1] - 0.02, sign * 0.42], [(le - ch)[band][0] - 0.02, sign * 0.29]], RED)
        # spar lines, flap/aileron hinge lines and span-wise joints
        for frac in (0.12, 0.62):
            p.polyline(np.column_stack([le - frac * ch, sign * ys]), PANEL, 0.0011)
        hinge = 0.74
        p.polyline(np.column_stack([le - hinge * ch, sign * ys]), PANEL, 0.0016)
        for yj in (0.06, 0.20, 0.23, 0.36):
            le_j, ch_j, _ = wing_planform(np.array([yj]))
            p.line((le_j[0] - hinge * ch_j[0], sign * yj), (le_j[0] - ch_j[0] - 0.005, sign * yj), PANEL, 0.0014)
        # rivet rows along spars and ribs
        for frac in (0.12, 0.62):
            pts = np.column_stack([le - frac * ch, sign * ys])[::2]
            p.dots(pts + np.array([0.0035, 0.0]), 0.0008, RIVET)
        for yr in np.arange(0.08, 0.37, 0.035):
            le_r, ch_r, _ = wing_planform(np.array([yr]))
            xs = np.linspace(le_r[0] - 0.14 * ch_r[0], le_r[0] - 0.6 * ch_r[0], 8)
            p.dots(np.column_stack([xs, np.full(8, sign * yr)]), 0.0007, RIVET)
        # access panels
        for _ in range(6):
            yy = rng.uniform(0.09, 0.33)
            le_a, ch_a, _ = wing_planform(np.array([yy]))
            xx = le_a[0] - rng.uniform(0.2, 0.55) * ch_a[0]
            w, h = rng.uniform(0.012, 0.03), rng.uniform(0.01, 0.02)
            p.polyline([[xx, sign * yy], [xx - w, sign * yy], [xx - w, sign * (yy + h)], [xx, sign * (yy + h)]],
                       PANEL, 0.0009, closed=True)
        # roundels and walkway on the upper wing, serial under the wing
        le_r, ch_r, _ = wing_planform(np.array([0.25]))
        if underside:
            p.text("XX245", (le_r[0] - 0.45 * ch_r[0], sign * 0.20), 0.045, BLACK, rotate90=True,
                   flip=0 if sign > 0 else -1)
        else:
            _roundel(p, (le_r[0] - 0.45 * ch_r[0], sign * 0.245), 0.042)
            le_w, ch_w, _ = wing_planform(np.array([0.07]))
            p.polyline([[le_w[0] - 0.2 * ch_w[0], sign * 0.075], [le_w[0] - 0.2 * ch_w[0], sign * 0.12],
                        [le_w[0] - 0.55 * ch_w[0], sign * 0.12], [le_w[0] - 0.55 * ch_w[0], sign * 0.075]], BLACK,
                       0.0018)
            p.text("NO STEP", (le_w[0] - 0.62 * ch_w[0], sign * 0.15), 0.007, BLACK)
        # tailplane: red tips, hinge line
        yt = np.linspace(0.03, TP_TIP_Y, 20)
        le_t, ch_t, _ = tail_planform(yt)
        if not underside:
            p.polygon([[le_t[-5] + 0.01, sign * yt[-5]], [le_t[-1] + 0.01, sign * 0.2], [le_t[-1] - ch_t[-1] - 0.01,
                       sign * 0.2], [le_t[-5] - ch_t[-5] - 0.01, sign * yt[-5]]], RED)
        p.polyline(np.column_stack([le_t - 0.3 * ch_t, sign * yt]), PANEL, 0.0011)
        p.polyline(np.column_stack([le_t - 0.7 * ch_t, sign * yt]), PANEL, 0.0011)


def paint_hawk(tile_px: int = 1024, seed: int = 12) -> NDArray[np.uint8]:
    """The jet's albedo atlas (2·tile_px, 3·tile_px) uint8 for the box projection of :func:`hawk_mesh`."""
    from vision.sim.mesh_build import TILE_GRID

    cols, rows = TILE_GRID
    rng = np.random.default_rng(seed)
    atlas = np.full((rows * tile_px, cols * tile_px), WHITE, np.uint8)
    tiles = atlas_tiles(atlas)
    painters = {name: TilePainter(t, name, ATLAS_CENTER_M, ATLAS_HALF_SIZE_M) for name, t in tiles.items()}

    # ---- zones from coordinates -------------------------------------------------------------------------
    for name in ("right", "left"):
        p = painters[name]
        xg, zg = p.grid_m()
        _, _, _, zc = _fuselage_profile(xg.ravel())
        zc = zc.reshape(xg.shape)
        a, up, dn, _ = _fuselage_profile(xg.ravel())
        tile = p.tile
        tile[zg > zc.reshape(zg.shape) + 0.004] = LIGHT_GREY  # underside grey below the cheat line
        # red cheat line and nose
        cheat = (np.abs(zg - (zc - 0.006)) < 0.009) & (xg < 0.36) & (xg > -0.44)
        tile[cheat] = RED
        tile[(xg > 0.41) & (zg < 0.2)] = RED
        tile[xg > 0.49] = 80  # radome tip
        tile[(xg < -0.455) & (zg > -0.05) & (zg < 0.04)] = 60  # jet pipe heat-darkened
        # red fin top band
        fin_le, fin_ch = fin_planform(zg.ravel())
        fin_le, fin_ch = fin_le.reshape(zg.shape), fin_ch.reshape(zg.shape)
        tile[(zg < -0.195) & (zg > -0.3)] = RED
        del a, up, dn, fin_le, fin_ch
    for name in ("top",):
        p = painters[name]
        xg, yg = p.grid_m()
        tile = p.tile
        tile[(xg > 0.41)] = RED
        # black anti-glare panel ahead of the windscreen
        tile[(xg > 0.325) & (xg < 0.44) & (np.abs(yg) < 0.022 + 0.2 * (0.44 - xg))] = BLACK
        tile[xg > 0.49] = 80
    p = painters["bottom"]
    xg, yg = p.grid_m()
    p.tile[:] = LIGHT_GREY
    p.tile[(xg > 0.41)] = RED
    for name in ("front", "rear"):
        painters[name].tile[:] = 185
    # intake mouths (front tile: (y, z))
    pf = painters["front"]
    for sign in (1.0, -1.0):
        a_f, _, _, zc_f = _fuselage_profile(np.array([0.175]))
        y0 = float(a_f[0]) - 0.012
        pf.polygon([[sign * (y0 - 0.005), zc_f[0] - 0.02], [sign * (y0 + 0.012), zc_f[0] - 0.018],
                    [sign * (y0 + 0.012), zc_f[0] + 0.026], [sign * (y0 - 0.005), zc_f[0] + 0.028]], 30)
    painters["rear"].circle((0.0, -0.010), 0.022, 25)  # jet pipe

    # ---- wings / tailplane ---------------------------------------------------------------------------------
    _paint_surface_plan(painters["top"], rng, underside=False)
    _paint_surface_plan(painters["bottom"], rng, underside=True)

    # ---- fuselage panel lines (frames at fixed stations, consistent across tiles) ----------------------------
    frames = [0.44, 0.36, 0.33, 0.27, 0.19, 0.10, 0.02, -0.07, -0.15, -0.22, -0.30, -0.37, -0.43]
    for name, p in painters.items():
        if name in ("front", "rear"):
            continue
        lo, hi = p.center - p.half, p.center + p.half
        for xf in frames:
            p.line((xf, lo[1]), (xf, hi[1]), PANEL, 0.0011)
            p.dots(np.column_stack([np.full(60, xf - 0.004), np.linspace(lo[1], hi[1], 60)]), 0.0007, RIVET)
        if name in ("top", "bottom"):
            for yl in (-0.024, 0.024):
                p.line((-0.45, yl), (0.41, yl), PANEL, 0.0010)
        else:
            xs = np.linspace(-0.46, 0.44, 80)
            _, _, _, zc = _fuselage_profile(xs)
            p.polyline(np.column_stack([xs, zc - 0.018]), PANEL, 0.0010)
            p.polyline(np.column_stack([xs, zc + 0.022]), PANEL, 0.0010)
        # random small access panels and fasteners on the fuselage
        for _ in range(40):
            x0 = rng.uniform(-0.44, 0.40)
            b0 = rng.uniform(-0.05, 0.05) + (0.0 if name in ("top", "bottom") else -0.005)
            w, h = rng.uniform(0.008, 0.03), rng.uniform(0.006, 0.02)
            p.polyline([[x0, b0], [x0 + w, b0], [x0 + w, b0 + h], [x0, b0 + h]], PANEL, 0.0009, closed=True)
            p.dots([[x0 + 0.002, b0 + 0.002], [x0 + w - 0.002, b0 + h - 0.002]], 0.0008, 90)

    # ---- fin: flash, panel lines, rudder ------------------------------------------------------------------
    for name, flip in (("right", None), ("left", 1)):
        p = painters[name]
        zf = np.array([-0.06, -0.19])
        le, ch = fin_planform(zf)
        for k, val in enumerate((RED, WHITE, BLUE)):
            f0, f1 = 0.10 + 0.1 * k, 0.20 + 0.1 * k
            p.polygon([[le[0] - f0 * ch[0], zf[0]], [le[0] - f1 * ch[0], zf[0]], [le[1] - f1 * ch[1], zf[1]],
                       [le[1] - f0 * ch[1], zf[1]]], val)
        zz = np.linspace(FIN_ROOT_Z - 0.01, FIN_TIP_Z, 20)
        le_z, ch_z = fin_planform(zz)
        p.polyline(np.column_stack([le_z - 0.72 * ch_z, zz]), PANEL, 0.0015)  # rudder hinge
        p.polyline(np.column_stack([le_z - 0.08 * ch_z, zz]), PANEL, 0.0010)
        for zr in np.arange(-0.07, -0.25, -0.03):
            le_r, ch_r = fin_planform(np.array([zr]))
            p.line((le_r[0] - 0.75 * ch_r[0], zr), (le_r[0] - ch_r[0], zr), PANEL, 0.0009)
        # fuselage roundel, serials, stencils, rescue arrow
        _roundel(p, (0.045, -0.004), 0.030)
        p.text("XX245", (-0.33, 0.012), 0.022, BLACK, flip=flip)
        p.text("ROYAL AIR FORCE", (-0.12, -0.033), 0.010, BLACK, flip=flip)
        p.text("RESCUE", (0.245, 0.022), 0.007, BLACK, flip=flip)
        p.polyline([[0.27, 0.012], [0.22, 0.012], [0.23, 0.006]], BLACK, 0.0015)
        p.text("DANGER", (0.13, 0.030), 0.006, RED, flip=flip)
        p.text("245", (0.38, 0.000), 0.02, BLACK, flip=flip)

    # ---- canopy glazing: top (x, y) and sides (x, z) ---------------------------------------------------------
    pt = painters["top"]
    cx = np.linspace(0.325, 0.105, 40)
    u = (0.325 - cx) / 0.22
    shape = np.sin(np.pi * np.clip(u, 0, 1) ** 0.8) ** 0.55
    half_w = 0.034 * shape
    pt.polygon(np.vstack([np.column_stack([cx, half_w - 0.003]), np.column_stack([cx[::-1], -half_w[::-1] + 0.003])]),
               GLASS)
    for xf in (0.30, 0.215, 0.20):
        pt.line((xf, -0.04), (xf, 0.04), 150, 0.003)
    pt.line((0.28, -0.012), (0.16, 0.006), 90, 0.006)  # reflection streak
    _, up_c, _, zc_c = _fuselage_profile(cx)
    for name in ("right", "left"):
        p = painters[name]
        top_z = zc_c - up_c + 0.012 - (0.050 * shape + 0.012)
        base_z = zc_c - up_c + 0.010
        p.polygon(np.vstack([np.column_stack([cx, top_z + 0.004]), np.column_stack([cx[::-1], base_z[::-1] - 0.004])]),
                  GLASS)
        for xf in (0.30, 0.215, 0.20):
            p.line((xf, -0.15), (xf, -0.04), 150, 0.003)
        p.line((0.29, -0.085), (0.14, -0.07), 95, 0.005)

    # ---- exhaust soot on the rear fuselage -----------------------------------------------------------------
    for name in ("right", "left", "top", "bottom"):
        p = painters[name]
        xg, _ = p.grid_m()
        soot = np.clip((-0.34 - xg) / 0.14, 0.0, 1.0) ** 1.5
        p.tile[:] = np.round(p.tile * (1.0 - 0.45 * soot)).astype(np.uint8)
    return apply_grime(atlas, rng)
