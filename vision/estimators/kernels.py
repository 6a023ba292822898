"""Compiled (numba) inner loops of the vision estimators, with their numpy references beside the callers.

- :func:`lm_fit` — the Levenberg–Marquardt loop of :func:`vision.estimators.posefit.fit_pose`
  (``_residuals_and_jacobian`` and the loop of ``fit_pose`` written over scalars);
- :func:`align_coords` and :func:`align_step` — one Gauss–Newton iteration of
  :func:`vision.estimators.surface.align.align_templates` around its ``cv2.remap``.

Both run a few iterations on a few hundred points per frame, where numpy's per-call overhead dominates.
Compiled with ``nogil=True``: the cameras' work (and the self-check's single-view fits) run in parallel threads.
Results equal the references to round-off (sums are taken in another order, float32 products summed in
float64). ``RIG_VISION_KERNELS=numpy`` in the environment selects the numpy references.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

__all__ = ["KERNELS", "align_coords", "align_step", "lm_fit", "surface_warp", "undistort_newton"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
F = TypeVar("F", bound=Callable[..., Any])

KERNELS = "numpy" if os.environ.get("RIG_VISION_KERNELS") == "numpy" else "numba"
"""``numba`` (the default) or ``numpy`` (``RIG_VISION_KERNELS=numpy``): which implementation the callers use."""


def _jit(fn: F) -> F:
    """``numba.njit(cache=True, nogil=True)`` (:func:`fusion.filter_kernels._jit`: without a writable cache
    location, compiled in memory)."""
    from fusion.filter_kernels import _jit as jit

    return jit(fn, nogil=True)


@_jit
def _residuals_and_jacobian(P_b: FloatArray, uv_px: FloatArray, off: IntArray, R_ce: FloatArray, t_ce: FloatArray,
                            K: FloatArray, R: FloatArray, c: FloatArray, k: int, r: FloatArray,
                            J: FloatArray) -> None:
    """Residuals ``r`` (2N,) and Jacobian ``J`` (2N, k) written in place (see posefit._residuals_and_jacobian).

    Points of camera ``i`` are ``off[i]:off[i+1]``; ``R_ce`` (C, 3, 3), ``t_ce`` (C, 3) m, ``K`` (C, 3, 3)."""
    for ci in range(off.shape[0] - 1):
        fx, sk, cx = K[ci, 0, 0], K[ci, 0, 1], K[ci, 0, 2]
        fy, cy = K[ci, 1, 1], K[ci, 1, 2]
        Rc = R_ce[ci]
        for i in range(off[ci], off[ci + 1]):
            p0, p1, p2 = P_b[i, 0], P_b[i, 1], P_b[i, 2]
            x0 = p0 * R[0, 0] + p1 * R[0, 1] + p2 * R[0, 2]
            x1 = p0 * R[1, 0] + p1 * R[1, 1] + p2 * R[1, 2]
            x2 = p0 * R[2, 0] + p1 * R[2, 1] + p2 * R[2, 2]
            e0, e1, e2 = x0 + c[0], x1 + c[1], x2 + c[2]
            X0 = e0 * Rc[0, 0] + e1 * Rc[0, 1] + e2 * Rc[0, 2] + t_ce[ci, 0]
            X1 = e0 * Rc[1, 0] + e1 * Rc[1, 1] + e2 * Rc[1, 2] + t_ce[ci, 1]
            X2 = e0 * Rc[2, 0] + e1 * Rc[2, 1] + e2 * Rc[2, 2] + t_ce[ci, 2]
            iz = 1.0 / X2
            xn = X0 * iz
            yn = X1 * iz
            r[2 * i] = fx * xn + sk * yn + cx - uv_px[i, 0]
            r[2 * i + 1] = fy * yn + cy - uv_px[i, 1]
            a00 = fx * iz
            a01 = sk * iz
            a02 = -(fx * xn + sk * yn) * iz
            a11 = fy * iz
            a12 = -fy * yn * iz
            for row in range(2):
                if row == 0:
                    d0 = a00 * Rc[0, 0] + a01 * Rc[1, 0] + a02 * Rc[2, 0]
                    d1 = a00 * Rc[0, 1] + a01 * Rc[1, 1] + a02 * Rc[2, 1]
                    d2 = a00 * Rc[0, 2] + a01 * Rc[1, 2] + a02 * Rc[2, 2]
                else:
                    d0 = a11 * Rc[1, 0] + a12 * Rc[2, 0]
                    d1 = a11 * Rc[1, 1] + a12 * Rc[2, 1]
                    d2 = a11 * Rc[1, 2] + a12 * Rc[2, 2]
                q = 2 * i + row
                J[q, 0] = x1 * d2 - x2 * d1
                J[q, 1] = x2 * d0 - x0 * d2
                J[q, 2] = x0 * d1 - x1 * d0
                if k == 6:
                    J[q, 3] = d0
                    J[q, 4] = d1
                    J[q, 5] = d2


@_jit
def _cost(r: FloatArray, w_pt: FloatArray, huber_px: float) -> float:
    """Σ w ρ(|r_i|), Huber ρ, per point (r (2N,), w_pt (N,))."""
    s = 0.0
    for i in range(w_pt.shape[0]):
        nrm = math.sqrt(r[2 * i] ** 2 + r[2 * i + 1] ** 2)
        rho = 0.5 * nrm**2 if nrm <= huber_px else huber_px * (nrm - 0.5 * huber_px)
        s += rho * w_pt[i]
    return s


@_jit
def _rotation_exp(v: FloatArray) -> FloatArray:
    """Rodrigues (posefit.rotation_exp)."""
    angle = math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
    out = np.eye(3)
    if angle < 1e-12:
        out[0, 1], out[0, 2], out[1, 2] = -v[2], v[1], -v[0]
        out[1, 0], out[2, 0], out[2, 1] = v[2], -v[1], v[0]
        return out
    a0, a1, a2 = v[0] / angle, v[1] / angle, v[2] / angle
    kx = np.zeros((3, 3))
    kx[0, 1], kx[0, 2], kx[1, 2] = -a2, a1, -a0
    kx[1, 0], kx[2, 0], kx[2, 1] = a2, -a1, a0
    s, c1 = math.sin(angle), 1.0 - math.cos(angle)
    kk = kx @ kx
    for i in range(3):
        for j in range(3):
            out[i, j] += s * kx[i, j] + c1 * kk[i, j]
    return out


@_jit
def _solve(A: FloatArray, b: FloatArray, x: FloatArray) -> bool:
    """x = A⁻¹ b by Gaussian elimination with partial pivoting (A, b overwritten); False on an exactly zero pivot
    (where LAPACK's gesv reports a singular matrix)."""
    n = A.shape[0]
    for col in range(n):
        p = col
        best = abs(A[col, col])
        for row in range(col + 1, n):
            if abs(A[row, col]) > best:
                best = abs(A[row, col])
                p = row
        if A[p, col] == 0.0:
            return False
        if p != col:
            for j in range(n):
                A[col, j], A[p, j] = A[p, j], A[col, j]
            b[col], b[p] = b[p], b[col]
        for row in range(col + 1, n):
            f = A[row, col] / A[col, col]
            for j in range(col, n):
                A[row, j] -= f * A[col, j]
            b[row] -= f * b[col]
    for i in range(n - 1, -1, -1):
        s = b[i]
        for j in range(i + 1, n):
            s -= A[i, j] * x[j]
        x[i] = s / A[i, i]
    return True


@_jit
def lm_fit(P_b: FloatArray, uv_px: FloatArray, off: IntArray, R_ce: FloatArray, t_ce: FloatArray, K: FloatArray,
           w_pt: FloatArray, R0: FloatArray, c0: FloatArray, fit_position: bool, huber_px: float,
           max_iterations: int, tol_step: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, int, bool]:
    """The Levenberg–Marquardt loop of ``fit_pose`` (Huber IRLS weights per point, prior weights ``w_pt`` (N,)):
    ``(R (3, 3), c (3,), r (2N,), J (2N, k), iterations, converged)`` at the solution."""
    k = 6 if fit_position else 3
    n = P_b.shape[0]
    R = R0.copy()
    c = c0.copy()
    r = np.empty(2 * n)
    J = np.empty((2 * n, k))
    r_new = np.empty(2 * n)
    J_new = np.empty((2 * n, k))
    _residuals_and_jacobian(P_b, uv_px, off, R_ce, t_ce, K, R, c, k, r, J)
    cur = _cost(r, w_pt, huber_px)
    lam = 1e-3
    converged = False
    it = 0
    H = np.zeros((k, k))
    g = np.zeros(k)
    A = np.zeros((k, k))
    b = np.zeros(k)
    dx = np.zeros(k)
    c_new = c.copy()
    for it in range(1, max_iterations + 1):  # noqa: B007 - iteration count is reported
        H[:, :] = 0.0
        g[:] = 0.0
        for i in range(n):
            nrm = math.sqrt(r[2 * i] ** 2 + r[2 * i + 1] ** 2)
            wr = 1.0 if nrm <= huber_px else huber_px / max(nrm, 1e-12)
            w = wr * w_pt[i]
            for q in range(2 * i, 2 * i + 2):
                for a in range(k):
                    jw = J[q, a] * w
                    g[a] += jw * r[q]
                    for bb in range(k):
                        H[a, bb] += jw * J[q, bb]
        step_ok = False
        for _ in range(8):
            for a in range(k):
                for bb in range(k):
                    A[a, bb] = H[a, bb]
                A[a, a] += lam * (H[a, a] + 1e-12)
                b[a] = g[a]
            if not _solve(A, b, dx):
                lam *= 10.0
                continue
            for a in range(k):
                dx[a] = -dx[a]
            R_new = _rotation_exp(dx[:3]) @ R
            for a in range(3):
                c_new[a] = c[a] + dx[3 + a] if fit_position else c[a]
            _residuals_and_jacobian(P_b, uv_px, off, R_ce, t_ce, K, R_new, c_new, k, r_new, J_new)
            new = _cost(r_new, w_pt, huber_px)
            if new <= cur:
                R = R_new
                c[:] = c_new
                r, r_new = r_new, r
                J, J_new = J_new, J
                cur = new
                lam = max(lam * 0.3, 1e-7)
                step_ok = True
                break
            lam *= 10.0
        if not step_ok or np.max(np.abs(dx)) < tol_step:
            converged = True
            break
    return R, c, r, J, it, converged


@_jit
def align_coords(p: FloatArray, active: IntArray, wx: NDArray[np.float32], wy: NDArray[np.float32],
                 full: bool) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Sample coordinates (n, P) float32 of the active patches: ``float32(p[active]) + w[active]``."""
    n = active.shape[0]
    P = wx.shape[1]
    mx = np.empty((n, P), dtype=np.float32)
    my = np.empty((n, P), dtype=np.float32)
    for i in range(n):
        a = i if full else active[i]
        px = np.float32(p[active[i], 0])
        py = np.float32(p[active[i], 1])
        for j in range(P):
            mx[i, j] = px + wx[a, j]
            my[i, j] = py + wy[a, j]
    return mx, my


@_jit
def align_step(samp: NDArray[np.float32], V: NDArray[np.float32], active: IntArray, basis: FloatArray,
               coef: FloatArray, good: NDArray[np.bool_], p: FloatArray, ncc: FloatArray) -> NDArray[np.bool_]:
    """One Gauss–Newton update of the active patches from their samples ``samp`` (n, P): moves ``p`` (N, 2) and
    sets ``ncc`` (N,) in place; returns which moved by at least 1e-3 px (n,).

    ``coef`` (N, 10): ``a00, a01, a10, a11`` (A⁻¹), ``i00, i01, i11`` (inverse Hessian), ``G0st, G1st``, ‖st‖; ``basis``
    (3, P) the photometric basis; ``V`` (N, 3, P) the projected template vectors (template_products)."""
    n = active.shape[0]
    P = samp.shape[1]
    moving = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        a = active[i]
        m0 = 0.0
        m1 = 0.0
        m2 = 0.0
        ss = 0.0
        b0 = 0.0
        b1 = 0.0
        b2 = 0.0
        for j in range(P):
            s = samp[i, j]
            m0 += V[a, 0, j] * s
            m1 += V[a, 1, j] * s
            m2 += V[a, 2, j] * s
            sd = np.float64(s)
            ss += sd * sd
            b0 += sd * basis[0, j]
            b1 += sd * basis[1, j]
            b2 += sd * basis[2, j]
        sc_norm2 = max(ss - (b0 * b0 + b1 * b1 + b2 * b2), 0.0)
        alpha = m2 / max(sc_norm2, 1e-9) if sc_norm2 > 1e-9 else 0.0
        a00, a01, a10, a11 = coef[a, 0], coef[a, 1], coef[a, 2], coef[a, 3]
        g0 = alpha * (a00 * m0 + a10 * m1) - coef[a, 7]
        g1 = alpha * (a01 * m0 + a11 * m1) - coef[a, 8]
        d0 = 0.0
        d1 = 0.0
        if good[a]:
            d0 = min(max(-(coef[a, 4] * g0 + coef[a, 5] * g1), -2.0), 2.0)
            d1 = min(max(-(coef[a, 5] * g0 + coef[a, 6] * g1), -2.0), 2.0)
        p[a, 0] += d0
        p[a, 1] += d1
        ncc[a] = m2 / max(math.sqrt(sc_norm2) * coef[a, 9], 1e-9)
        moving[i] = max(abs(d0), abs(d1)) >= 1e-3
    return moving


@_jit
def undistort_newton(target: FloatArray, dist: FloatArray, iterations: int) -> FloatArray:
    """:func:`vision.camera.undistort_normalized` over scalars (the same operations in the same order: equal bit
    for bit): undistorted normalised coordinates (N, 2) of distorted ones ``target`` (N, 2)."""
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    n = target.shape[0]
    xy = target.copy()
    s0 = np.empty(n)
    s1 = np.empty(n)
    for _ in range(iterations):
        big = 0.0
        nan = False
        for i in range(n):
            x, y = xy[i, 0], xy[i, 1]
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            g = 2.0 * k1 + r2 * (4.0 * k2 + 6.0 * k3 * r2)
            xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            res0 = xd - target[i, 0]
            res1 = yd - target[i, 1]
            j11 = radial + g * x * x + 2.0 * p1 * y + 6.0 * p2 * x
            j12 = g * x * y + 2.0 * p1 * x + 2.0 * p2 * y
            j22 = radial + g * y * y + 6.0 * p1 * y + 2.0 * p2 * x
            det = j11 * j22 - j12 * j12
            s0[i] = (j22 * res0 - j12 * res1) / det
            s1[i] = (j11 * res1 - j12 * res0) / det
            for s in (s0[i], s1[i]):
                if math.isnan(s):
                    nan = True
                elif abs(s) > big:
                    big = abs(s)
        for i in range(n):
            xy[i, 0] -= s0[i]
            xy[i, 1] -= s1[i]
        if not nan and big < 1e-15:
            break
    return xy


@_jit
def surface_warp(X_sub_b: FloatArray, R: FloatArray, c: FloatArray, R_ce: FloatArray, t_ce: FloatArray,
                 K: FloatArray, dist: FloatArray, distorted: bool, q_sub_pinv: FloatArray, q_full: FloatArray,
                 centre_index: int, half: int) -> tuple[FloatArray, NDArray[np.float32], NDArray[np.float32],
                                                          FloatArray]:
    """:meth:`vision.estimators.surface.align.SurfaceWarp.warp` over scalars: ``(A (K, 2, 2), warp offsets x and
    y (K, P) float32, centre pixels (K, 2))`` of the patches' sub-grid body points ``X_sub_b`` (K, S, 3)."""
    nk, ns = X_sub_b.shape[0], X_sub_b.shape[1]
    npix = q_full.shape[0]
    A = np.empty((nk, 2, 2))
    wx_out = np.empty((nk, npix), dtype=np.float32)
    wy_out = np.empty((nk, npix), dtype=np.float32)
    uv_c = np.empty((nk, 2))
    xs = np.empty(ns)
    ys = np.empty(ns)
    cx = np.empty(6)
    cy = np.empty(6)
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    for q in range(nk):
        for s in range(ns):
            p0, p1_, p2_ = X_sub_b[q, s, 0], X_sub_b[q, s, 1], X_sub_b[q, s, 2]
            e0 = p0 * R[0, 0] + p1_ * R[0, 1] + p2_ * R[0, 2] + c[0]
            e1 = p0 * R[1, 0] + p1_ * R[1, 1] + p2_ * R[1, 2] + c[1]
            e2 = p0 * R[2, 0] + p1_ * R[2, 1] + p2_ * R[2, 2] + c[2]
            X0 = e0 * R_ce[0, 0] + e1 * R_ce[0, 1] + e2 * R_ce[0, 2] + t_ce[0]
            X1 = e0 * R_ce[1, 0] + e1 * R_ce[1, 1] + e2 * R_ce[1, 2] + t_ce[1]
            X2 = e0 * R_ce[2, 0] + e1 * R_ce[2, 1] + e2 * R_ce[2, 2] + t_ce[2]
            xs[s] = X0 / X2
            ys[s] = X1 / X2
        for j in range(6):
            ax = 0.0
            ay = 0.0
            for s in range(ns):
                ax += xs[s] * q_sub_pinv[j, s]
                ay += ys[s] * q_sub_pinv[j, s]
            cx[j] = ax
            cy[j] = ay
        x, y = xs[centre_index], ys[centre_index]
        if distorted:
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            g = 2.0 * k1 + r2 * (4.0 * k2 + 6.0 * k3 * r2)
            j11 = radial + g * x * x + 2.0 * p1 * y + 6.0 * p2 * x
            j12 = g * x * y + 2.0 * p1 * x + 2.0 * p2 * y
            j22 = radial + g * y * y + 6.0 * p1 * y + 2.0 * p2 * x
            xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        else:
            j11, j12, j22 = 1.0, 0.0, 1.0
            xd, yd = x, y
        # D = K₂ · ∂(distorted)/∂(ideal)
        d00 = K[0, 0] * j11 + K[0, 1] * j12
        d01 = K[0, 0] * j12 + K[0, 1] * j22
        d10 = K[1, 0] * j11 + K[1, 1] * j12
        d11 = K[1, 0] * j12 + K[1, 1] * j22
        for pix in range(npix):
            wxn = 0.0
            wyn = 0.0
            for j in range(1, 6):
                wxn += cx[j] * q_full[pix, j]
                wyn += cy[j] * q_full[pix, j]
            wx_out[q, pix] = np.float32(d00 * wxn + d01 * wyn)
            wy_out[q, pix] = np.float32(d10 * wxn + d11 * wyn)
        # A = D A_n, A_n = [[cx1, cx2], [cy1, cy2]] / half
        n00, n01 = cx[1] / half, cx[2] / half
        n10, n11 = cy[1] / half, cy[2] / half
        A[q, 0, 0] = d00 * n00 + d01 * n10
        A[q, 0, 1] = d00 * n01 + d01 * n11
        A[q, 1, 0] = d10 * n00 + d11 * n10
        A[q, 1, 1] = d10 * n01 + d11 * n11
        uv_c[q, 0] = xd * K[0, 0] + yd * K[0, 1] + K[0, 2]
        uv_c[q, 1] = xd * K[1, 0] + yd * K[1, 1] + K[1, 2]
    return A, wx_out, wy_out, uv_c
