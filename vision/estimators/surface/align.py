"""Template alignment: reference patches found again in a later image, warped by the surface under them.

A patch is the (2 half + 1)² pixels around a point, row by row (P = (2 half + 1)²); its warp into a later image is
either an affine map A (2, 2) or a per-pixel offset field (P, 2) (the projections of the surface under it). The
alignment is inverse-compositional Gauss–Newton on translation with gain, offset and a linear intensity ramp.
"""

from __future__ import annotations

import functools
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from vision.camera import Camera, distort_normalized
from vision.estimators.kernels import KERNELS, align_coords, align_step, surface_warp

__all__ = [
    "SUBGRID",
    "SurfaceWarp",
    "align_templates",
    "alignment_variance",
    "distortion_jacobian",
    "patch_offsets",
    "quad_design",
    "sample_templates",
    "template_products",
]

FloatArray = NDArray[np.float64]


def distortion_jacobian(xy: FloatArray, dist: FloatArray) -> FloatArray:
    """∂(distorted)/∂(ideal) normalised coordinates (N, 2, 2) of OpenCV's (k1, k2, p1, p2, k3) model at xy (N, 2)."""
    k1, k2, p1, p2, k3 = (float(v) for v in dist)
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    g = 2.0 * k1 + r2 * (4.0 * k2 + 6.0 * k3 * r2)
    j11 = radial + g * x * x + 2.0 * p1 * y + 6.0 * p2 * x
    j12 = g * x * y + 2.0 * p1 * x + 2.0 * p2 * y
    j22 = radial + g * y * y + 6.0 * p1 * y + 2.0 * p2 * x
    return np.stack([np.stack([j11, j12], axis=1), np.stack([j12, j22], axis=1)], axis=1)


def quad_design(off: FloatArray, half: int) -> FloatArray:
    """Quadratic design matrix (n, 6) ``[1, x, y, x², xy, y²]`` of offsets (n, 2) scaled by ``half``."""
    x, y = off[:, 0] / half, off[:, 1] / half
    return np.column_stack([np.ones(len(off)), x, y, x * x, x * y, y * y])


def _remap(img_f32: NDArray[np.float32], pos: FloatArray) -> NDArray[np.float32]:
    """Bilinear samples of an image at positions (..., 2) (pixels)."""
    shape = pos.shape[:-1]
    flat = pos.reshape(-1, 2)
    n = len(flat)
    cols = 1024
    rows = -(-n // cols)
    buf = np.zeros((rows * cols, 2), dtype=np.float32)  # cv2.remap needs maps under 32767 rows/cols
    buf[:n] = flat
    mx = np.ascontiguousarray(buf[:, 0].reshape(rows, cols))
    my = np.ascontiguousarray(buf[:, 1].reshape(rows, cols))
    out = cv2.remap(img_f32, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, dtype=np.float32).reshape(-1)[:n].reshape(shape)


def _remap_xy(img: NDArray[Any], x: NDArray[np.floating[Any]], y: NDArray[np.floating[Any]]) -> NDArray[np.float32]:
    """Bilinear samples (N, P) float32 at pixel coordinates x, y (N, P), P <= 32767, of an 8-bit or float32
    image. (8-bit: OpenCV rounds each sample to an integer DN — ±0.5 DN uniform, far below the sensor noise —
    and saves converting the image to float every frame.)"""
    mx = np.ascontiguousarray(x, dtype=np.float32)
    my = np.ascontiguousarray(y, dtype=np.float32)
    if mx.shape[0] >= 32767:
        return _remap(np.asarray(img, dtype=np.float32), np.stack([x, y], axis=-1))
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, dtype=np.float32)


@functools.lru_cache(maxsize=8)
def patch_offsets(half: int) -> FloatArray:
    """Pixel offsets (P, 2) of a (2 half + 1)² patch, row by row (read-only, cached)."""
    r = np.arange(-half, half + 1)
    gx, gy = np.meshgrid(r, r)
    off = np.column_stack([gx.ravel(), gy.ravel()]).astype(np.float64)
    off.flags.writeable = False
    return off


def sample_templates(img_f32: NDArray[np.float32], px: FloatArray, half: int) -> tuple[FloatArray, FloatArray]:
    """Patches (N, P) and their gradients (N, P, 2) (per pixel) around points (N, 2), P = (2 half + 1)²."""
    off = patch_offsets(half)
    base = px[:, None, :] + off[None]
    steps = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    pos = np.concatenate([base[:, None], base[:, None] + steps[None, :, None, :]], axis=1)  # (N, 5, P, 2)
    s = _remap(img_f32, pos).astype(np.float64)
    tmpl = s[:, 0]
    grad = np.stack([(s[:, 1] - s[:, 2]) * 0.5, (s[:, 3] - s[:, 4]) * 0.5], axis=-1)
    return tmpl, grad


@functools.lru_cache(maxsize=8)
def _photometric_basis(half: int) -> NDArray[np.float32]:
    """Orthonormal rows (3, P) spanning constant, x and y ramps over a (2 half + 1)² patch (read-only, cached)."""
    off = patch_offsets(half)
    b = np.stack([np.ones(len(off)), off[:, 0], off[:, 1]])
    basis = np.asarray(b / np.linalg.norm(b, axis=1, keepdims=True), dtype=np.float32)
    basis.flags.writeable = False
    return basis


def _project_out(x: NDArray[np.float32], basis: NDArray[np.float32]) -> NDArray[np.float32]:
    """Rows of ``x`` (N, P) minus their projection on the orthonormal ``basis`` (3, P)."""
    return np.asarray(x - (x @ basis.T) @ basis, dtype=np.float32)


def template_products(tmpl: NDArray[np.float32], tmpl_grad: NDArray[np.float32],
                      half: int) -> tuple[NDArray[np.float32], FloatArray]:
    """What :func:`align_templates` needs of reference patches, whatever the frame: ``V`` (N, 3, P) float32, the
    patches' x and y gradients and the patches themselves, each with their part in span{1, x, y} removed (the
    photometric model), and their Gram entries (N, 6) float64 ``[gx·gx, gx·gy, gy·gy, gx·t, gy·t, t·t]``.

    Computed once per point (at detection): the frame's warp only mixes the two gradients with per-point
    coefficients (``G = ∇T · A⁻¹``), so every per-frame product is a combination of these.
    """
    basis = _photometric_basis(half)
    n, p = tmpl.shape
    V = np.empty((n, 3, p), dtype=np.float32)
    V[:, 0] = _project_out(np.ascontiguousarray(tmpl_grad[..., 0], dtype=np.float32), basis)
    V[:, 1] = _project_out(np.ascontiguousarray(tmpl_grad[..., 1], dtype=np.float32), basis)
    V[:, 2] = _project_out(np.asarray(tmpl, dtype=np.float32), basis)
    V64 = V.astype(np.float64)
    gram = np.stack([np.einsum("np,np->n", V64[:, i], V64[:, j]) for i, j in ((0, 0), (0, 1), (1, 1), (0, 2), (1, 2),
                                                                               (2, 2))], axis=1)
    return V, np.asarray(gram, dtype=np.float64)


_Four = tuple[FloatArray, FloatArray, FloatArray, FloatArray]
_Three = tuple[FloatArray, FloatArray, FloatArray]


def _inverse_hessian(A: FloatArray, gram: FloatArray) -> tuple[_Four, _Three, NDArray[np.bool_]]:
    """Of the alignment of patches with Gram entries ``gram`` (N, 6) (:func:`template_products`) through the
    reference-patch → image maps ``A`` (N, 2, 2): A⁻¹'s entries ``(a00, a01, a10, a11)`` (as they mix the
    template gradients: ``G = ∇T · A⁻¹``), the Gauss–Newton inverse Hessian ``(GᵀG)⁻¹`` in image axes
    ``(i00, i01, i11)`` and where it is defined (N,)."""
    det_a = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    with np.errstate(all="ignore"):
        ia = 1.0 / det_a
    a00, a01 = A[:, 1, 1] * ia, -A[:, 0, 1] * ia
    a10, a11 = -A[:, 1, 0] * ia, A[:, 0, 0] * ia
    gxx, gxy, gyy = gram[:, 0], gram[:, 1], gram[:, 2]
    with np.errstate(all="ignore"):
        h00 = a00 * a00 * gxx + 2.0 * a00 * a10 * gxy + a10 * a10 * gyy
        h01 = a00 * a01 * gxx + (a00 * a11 + a10 * a01) * gxy + a10 * a11 * gyy
        h11 = a01 * a01 * gxx + 2.0 * a01 * a11 * gxy + a11 * a11 * gyy
        det = h00 * h11 - h01 * h01
    good = np.isfinite(det) & (det > 1e-9)
    safe = np.where(good, det, 1.0)
    return (a00, a01, a10, a11), (h11 / safe, -h01 / safe, h00 / safe), good


def alignment_variance(A: FloatArray, gram: FloatArray, ncc: FloatArray, half: int) -> FloatArray:
    """Expected variance (px², the trace of the 2 × 2 covariance) (N,) of each position found by
    :func:`align_templates`, from the alignment itself: its photometric residual per pixel
    ``tt (1 − ncc²) / (P − 5)`` (template units; 3 photometric and 2 position parameters) through its
    Gauss–Newton inverse Hessian: the white-noise figure at the noise level the patch shows, at any image size.
    A lower bound of the real scatter (0.5–0.9 of it on white noise: bilinear sampling correlates neighbouring
    samples and the reference patch's own noise enters its gradient). NaN where the Hessian is undefined or the
    match failed (ncc ≤ 0)."""
    _, (i00, _, i11), good = _inverse_hessian(A, gram)
    p = (2 * half + 1) ** 2
    resid = gram[:, 5] * np.clip(1.0 - ncc * ncc, 0.0, 1.0) / max(p - 5, 1)
    ok = good & (ncc > 0.0)
    return np.asarray(np.where(ok, resid * (i00 + i11), np.nan), dtype=np.float64)


def align_templates(
    img: NDArray[Any],
    start_px: FloatArray,
    A: FloatArray,
    tmpl: NDArray[np.float32],
    tmpl_grad: NDArray[np.float32],
    half: int,
    iterations: int,
    warp_off: FloatArray | tuple[NDArray[np.float32], NDArray[np.float32]] | None = None,
    products: tuple[NDArray[np.float32], FloatArray] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Align reference patches to an image: find p (N, 2) with ``α (I(p + w(δ)) − Ī) ≈ T(δ) − T̄`` (plus a
    photometric ramp), where ``w(δ) = A δ`` or, if given, the warp field ``warp_off`` (N, P, 2).

    Args:
        img: current image (H, W), uint8 or float32.
        start_px: (N, 2) initial positions; A: (N, 2, 2) reference-patch → image affine maps.
        tmpl: (N, P) reference patches; tmpl_grad: (N, P, 2) their gradients (reference pixels).
        half: patch half-size; iterations: Gauss–Newton iterations.
        warp_off: (N, P, 2) image offsets (pixels) of each reference-patch pixel from the patch centre (the
            surface-induced warp), or its x and y parts (N, P) float32 (:meth:`SurfaceWarp.warp_xy`); None = the
            affine ``A δ``. ``A`` is its derivative at the centre either way.
        products: :func:`template_products` of these patches, if kept from detection (else computed here).
    Returns: ``(positions (N, 2), ncc (N,))``. Inverse-compositional: the Jacobian is the template gradient
    carried to image axes by ``A⁻¹`` (fixed per frame), so each iteration is a single ``cv2.remap`` and one
    batched product of the samples with the three fixed vectors of each patch.
    """
    f32 = np.float32
    off = patch_offsets(half).astype(f32)
    p = start_px.astype(np.float64).copy()
    n = len(p)
    if n == 0:
        return p, np.zeros(0)
    V, gram = products if products is not None else template_products(tmpl, tmpl_grad, half)
    # G = ∇T · A⁻¹ (N, P, 2): G0 = a00 gx + a10 gy, G1 = a01 gx + a11 gy (gradients projected off span{1, x, y}:
    # the photometric model, gain, offset and a linear intensity ramp — shading across a curved patch changes
    # with the attitude; a ramp left in would pull the position). The Gauss-Newton Hessian and every product
    # with G follow from the per-patch products of gx, gy and the template (template_products).
    (a00, a01, a10, a11), (i00, i01, i11), good = _inverse_hessian(A, gram)
    gxt, gyt, tt = gram[:, 3], gram[:, 4], gram[:, 5]
    st_norm = np.sqrt(tt)
    G0st = a00 * gxt + a10 * gyt
    G1st = a01 * gxt + a11 * gyt
    basis64 = _photometric_basis(half).astype(np.float64)
    if warp_off is None:
        Af = A.astype(f32)
        wx = Af[:, 0, 0][:, None] * off[None, :, 0] + Af[:, 0, 1][:, None] * off[None, :, 1]
        wy = Af[:, 1, 0][:, None] * off[None, :, 0] + Af[:, 1, 1][:, None] * off[None, :, 1]
    elif isinstance(warp_off, tuple):
        wx, wy = np.ascontiguousarray(warp_off[0], dtype=f32), np.ascontiguousarray(warp_off[1], dtype=f32)
    else:
        wx = np.ascontiguousarray(warp_off[..., 0], dtype=f32)
        wy = np.ascontiguousarray(warp_off[..., 1], dtype=f32)
    ncc = np.zeros(n)
    active = np.arange(n)
    if KERNELS == "numba" and img.ndim == 2 and len(wx[0]) < 32767:
        coef = np.ascontiguousarray(np.column_stack([a00, a01, a10, a11, i00, i01, i11, G0st, G1st, st_norm]),
                                    dtype=np.float64)
        Vc = np.ascontiguousarray(V, dtype=f32)
        basis_c = np.ascontiguousarray(basis64)
        for _ in range(iterations):
            mx, my = align_coords(p, active, wx, wy, len(active) == n)
            samp = np.asarray(cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE),
                              dtype=f32)
            moving = align_step(samp, Vc, active, basis_c, coef, good, p, ncc)
            if not np.any(moving):
                break
            if np.mean(moving) < 0.7:
                active = active[moving]
        return p, np.where(good, ncc, -1.0)
    Va = V
    for _ in range(iterations):
        pa = p[active].astype(f32)
        full = len(active) == n
        samp = _remap_xy(img, pa[:, 0:1] + (wx if full else wx[active]), pa[:, 1:2] + (wy if full else wy[active]))
        # products of the projected sample sc = P samp with the projected vectors: (P v)·sc = (P v)·samp
        m = np.matmul(Va, samp[:, :, None])[:, :, 0].astype(np.float64)  # (n, 3): gx·s, gy·s, t·s
        s64 = samp.astype(np.float64)
        b = s64 @ basis64.T
        sc_norm2 = np.maximum(np.einsum("np,np->n", s64, s64) - np.einsum("nk,nk->n", b, b), 0.0)
        cross = m[:, 2]
        alpha = np.where(sc_norm2 > 1e-9, cross / np.maximum(sc_norm2, 1e-9), 0.0)
        # r = α sc − st; g = Gᵀ r, expanded to avoid forming r.
        g0 = alpha * (a00[active] * m[:, 0] + a10[active] * m[:, 1]) - G0st[active]
        g1 = alpha * (a01[active] * m[:, 0] + a11[active] * m[:, 1]) - G1st[active]
        ga = good[active]
        dp = -np.stack([i00[active] * g0 + i01[active] * g1, i01[active] * g0 + i11[active] * g1], axis=1)
        dp = np.clip(np.where(ga[:, None], dp, 0.0), -2.0, 2.0)
        p[active] += dp
        ncc[active] = cross / np.maximum(np.sqrt(sc_norm2) * st_norm[active], 1e-9)
        # Points that moved less than 1e-3 px are done (their NCC is of the previous position: 1e-3 px apart).
        moving = np.max(np.abs(dp), axis=1) >= 1e-3
        if not np.any(moving):
            break
        if np.mean(moving) < 0.7:
            active = active[moving]
            Va = V[active]
    ncc = np.where(good, ncc, -1.0)
    return p, ncc


SUBGRID = 5
"""The patch sub-grid ray-cast onto the mesh at detection is SUBGRID × SUBGRID pixels."""


class SurfaceWarp:
    """The surface-induced warp of reference patches of half-size ``half`` (pixels) into later images.

    A sub-grid (``subgrid`` × ``subgrid``) of each patch's pixels is ray-cast onto the mesh at detection; the warp
    of the whole patch into a later image is the quadratic through the projections of those body points (the
    surface under a patch is curved: an affine, tangent-plane warp biases oblique, curved patches by a tenth of
    a pixel).

    Attributes:
        half: patch half-size (pixels).
        sub_offsets_px: (S, 2) the sub-grid's offsets (pixels) from the patch centre, row by row.
        centre_index: index of the sub-grid point at the patch centre.
        q_sub: (S, 6) quadratic design matrix of the sub-grid (:func:`quad_design`); q_sub_pinv: (6, S) its
            pseudo-inverse.
        q_full: (P, 6) quadratic design matrix of every patch pixel.
    """

    def __init__(self, half: int, subgrid: int = SUBGRID) -> None:
        self.half = half
        r = np.linspace(-half, half, subgrid)
        gx, gy = np.meshgrid(r, r)
        self.sub_offsets_px = np.column_stack([gx.ravel(), gy.ravel()])
        self.centre_index = int(np.argmin(np.linalg.norm(self.sub_offsets_px, axis=1)))
        self.q_sub = quad_design(self.sub_offsets_px, half)
        self.q_sub_pinv: FloatArray = np.asarray(np.linalg.pinv(self.q_sub), dtype=np.float64)  # (6, S)
        self.q_full = quad_design(patch_offsets(half), half)  # (P, 6)

    def warp_xy(self, cam: Camera, X_sub_b: FloatArray, R: FloatArray, c: FloatArray
                ) -> tuple[FloatArray, tuple[NDArray[np.float32], NDArray[np.float32]], FloatArray]:
        """:meth:`warp` with the offsets split into their x and y parts (K, P) float32 (what
        :func:`align_templates` reads), compiled (:func:`vision.estimators.kernels.surface_warp`)."""
        if KERNELS == "numba":
            A, wx, wy, uv_c = surface_warp(np.ascontiguousarray(X_sub_b, dtype=np.float64), R, c, cam.R_ce,
                                           cam.t_ce_m, cam.K, np.asarray(cam.dist, dtype=np.float64),
                                           cam.has_distortion, self.q_sub_pinv, self.q_full, self.centre_index,
                                           self.half)
            return A, (wx, wy), uv_c
        A, off, uv_c = self.warp(cam, X_sub_b, R, c)
        return A, (np.ascontiguousarray(off[..., 0], dtype=np.float32),
                   np.ascontiguousarray(off[..., 1], dtype=np.float32)), uv_c

    def warp(self, cam: Camera, X_sub_b: FloatArray, R: FloatArray,
             c: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Surface-induced warp of K reference patches into ``cam`` at pose (R, c), from their sub-grid body
        points (K, S, 3): centre derivative A (K, 2, 2), offsets of every patch pixel from the centre (K, P, 2),
        and the centre pixels (K, 2).

        The quadratic through the sub-grid is fitted in ideal normalised coordinates and carried to pixels by
        the lens's Jacobian at the centre (the distortion changes by ~1e-4 over a patch); the centre itself is
        projected exactly.
        """
        k, ns = X_sub_b.shape[:2]
        X_c = (X_sub_b.reshape(-1, 3) @ R.T + c) @ cam.R_ce.T + cam.t_ce_m
        xn = (X_c[:, :2] / X_c[:, 2:3]).reshape(k, ns, 2)
        cx = xn[..., 0] @ self.q_sub_pinv.T  # (K, 6) quadratic coefficients of x
        cy = xn[..., 1] @ self.q_sub_pinv.T
        centre = xn[:, self.centre_index]
        D = cam.K[:2, :2] @ distortion_jacobian(centre, cam.dist) if cam.has_distortion else \
            np.broadcast_to(cam.K[:2, :2], (k, 2, 2))
        wx = cx[:, 1:] @ self.q_full[:, 1:].T  # (K, P) offsets from the fitted centre, normalised units
        wy = cy[:, 1:] @ self.q_full[:, 1:].T
        warp_off = np.stack([D[:, 0, 0, None] * wx + D[:, 0, 1, None] * wy,
                             D[:, 1, 0, None] * wx + D[:, 1, 1, None] * wy], axis=2)
        A_n = np.stack([np.column_stack([cx[:, 1], cy[:, 1]]), np.column_stack([cx[:, 2], cy[:, 2]])],
                       axis=2) / self.half  # (K, 2, 2) d(normalised)/d(reference pixel)
        A = D @ A_n
        uv_c = (distort_normalized(centre, cam.dist) if cam.has_distortion else centre) @ cam.K[:2, :2].T \
            + cam.K[:2, 2]
        return A, warp_off, np.asarray(uv_c, dtype=np.float64)
