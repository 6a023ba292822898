"""Sensitivity of the paper's Euler angles to the skeleton coordinates (paper §III.H, eqs. 41–47).

The paper method computes ``R = P_f P_i†`` (eq. 40) from the 3 × N skeleton matrices of the final and the
initial frame and reads φ, θ, ψ from it (eqs. 36–38 = 41–43). Here, as in :mod:`vision.pipeline`, the attitude
is ``R_eb = P_f P_i† R_ref`` (``R_ref`` = attitude of the initial frame, identity in the paper) and the angles
are :func:`fusion.conventions.euler_from_matrix` of it. The Jacobians ∂(φ, θ, ψ)/∂P_f and ∂(φ, θ, ψ)/∂P_i are
the chain of

* ``dR = dP_f P_i† + P_f dP_i†`` with the pseudo-inverse derivative of eq. 47 (Golub & Pereyra)
  ``dP† = −P† dP P† + P† P†ᵀ dPᵀ (I − P P†) + (I − P† P) dPᵀ P†ᵀ P†``, and
* the derivative of the Euler extraction with respect to the 9 matrix entries (central differences on a
  3 × 3 matrix: exact to ~1e-10).

Table 5 of the paper is the first-order change (eqs. 44–46) for a random perturbation of every coordinate
uniform in [−1, +1] (here in units of ``perturbation_m``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion.conventions import euler_from_matrix, wrap_angle_rad

__all__ = ["SensitivityResult", "euler_from_skeletons", "pinv_differential", "skeleton_sensitivity"]

FloatArray = NDArray[np.float64]

_ENTRY_STEP = 1e-7


def euler_from_skeletons(P_f: ArrayLike, P_i: ArrayLike, R_ref: ArrayLike | None = None) -> FloatArray:
    """Euler angles (3,) rad of ``P_f P_i† R_ref``; P_f, P_i (3, N) earth metres (points as columns)."""
    Pf, Pi = np.asarray(P_f, dtype=np.float64), np.asarray(P_i, dtype=np.float64)
    Rr = np.eye(3) if R_ref is None else np.asarray(R_ref, dtype=np.float64)
    return euler_from_matrix(Pf @ np.linalg.pinv(Pi) @ Rr)


def pinv_differential(P: FloatArray, dP: FloatArray) -> FloatArray:
    """Eq. 47: the differential (N, 3) of ``P†`` for a change ``dP`` (3, N) of ``P`` (3, N)."""
    Pp = np.linalg.pinv(P)
    I_m = np.eye(P.shape[0])
    I_n = np.eye(P.shape[1])
    return np.asarray(
        -Pp @ dP @ Pp + Pp @ Pp.T @ dP.T @ (I_m - P @ Pp) + (I_n - Pp @ P) @ dP.T @ Pp.T @ Pp,
        dtype=np.float64,
    )


def _euler_entry_jacobian(M: FloatArray) -> FloatArray:
    """∂euler/∂M_jk (3, 3, 3) of euler_from_matrix at the matrix M (3, 3)."""
    J = np.zeros((3, 3, 3))
    for j in range(3):
        for k in range(3):
            d = np.zeros((3, 3))
            d[j, k] = _ENTRY_STEP
            J[:, j, k] = wrap_angle_rad(euler_from_matrix(M + d) - euler_from_matrix(M - d)) / (2 * _ENTRY_STEP)
    return J


@dataclass(frozen=True)
class SensitivityResult:
    """Jacobians of the paper's Euler angles and the Table-5 style first-order change.

    Attributes:
        J_f: (3, N, 3) ∂(φ, θ, ψ)/∂(X, Y, Z) of each final-frame skeleton point, rad per metre.
        J_i: (3, N, 3) the same for the initial frame.
        delta_f_m, delta_i_m: (3, N) the random perturbations used (metres).
        change_rad: (3,) first-order change of (φ, θ, ψ) (eqs. 44–46) for those perturbations.
        change_exact_rad: (3,) the exact change, for comparison.
    """

    J_f: FloatArray
    J_i: FloatArray
    delta_f_m: FloatArray
    delta_i_m: FloatArray
    change_rad: FloatArray
    change_exact_rad: FloatArray


def skeleton_sensitivity(
    P_f: ArrayLike,
    P_i: ArrayLike,
    *,
    R_ref: ArrayLike | None = None,
    perturbation_m: float = 1e-3,
    seed: int = 0,
) -> SensitivityResult:
    """Jacobians of φ, θ, ψ w.r.t. every coordinate of P_f and P_i (3, N) earth metres (paper §III.H), and
    the first-order change for a perturbation uniform in ±``perturbation_m`` on every coordinate."""
    Pf, Pi = np.asarray(P_f, dtype=np.float64), np.asarray(P_i, dtype=np.float64)
    Rr = np.eye(3) if R_ref is None else np.asarray(R_ref, dtype=np.float64)
    Pp = np.linalg.pinv(Pi)
    M = Pf @ Pp @ Rr
    JE = _euler_entry_jacobian(M)
    n = Pf.shape[1]
    J_f = np.zeros((3, n, 3))
    J_i = np.zeros((3, n, 3))
    for pt in range(n):
        for ax in range(3):
            E = np.zeros((3, n))
            E[ax, pt] = 1.0
            dM_f = E @ Pp @ Rr
            dM_i = Pf @ pinv_differential(Pi, E) @ Rr
            J_f[:, pt, ax] = np.einsum("ejk,jk->e", JE, dM_f)
            J_i[:, pt, ax] = np.einsum("ejk,jk->e", JE, dM_i)
    rng = np.random.default_rng(seed)
    dPf = rng.uniform(-1.0, 1.0, Pf.shape) * perturbation_m
    dPi = rng.uniform(-1.0, 1.0, Pi.shape) * perturbation_m
    change = np.einsum("enk,kn->e", J_f, dPf) + np.einsum("enk,kn->e", J_i, dPi)
    exact = wrap_angle_rad(euler_from_skeletons(Pf + dPf, Pi + dPi, Rr) - euler_from_skeletons(Pf, Pi, Rr))
    return SensitivityResult(J_f, J_i, dPf, dPi, np.asarray(change, dtype=np.float64),
                             np.asarray(exact, dtype=np.float64))
