"""Fixed-interval Rauch-Tung-Striebel smoother over a recorded forward pass of the error-state filter.

The forward filter (:class:`fusion.ekf.AttitudeFilter` with ``record(smoother=True)``) keeps, at every epoch
``i`` (each IMU sample and each measurement time stamp): the nominal state ``n_i`` after injection and reset,
the posterior covariance ``P_i``, the predicted covariance ``P⁻_i``, the error transition ``Φ_i`` from epoch
``i−1`` and the correction ``δ_i`` injected at ``i``. In the multiplicative formulation the forward
*error* state is zero at every epoch, so the RTS recursion runs on the smoothed error ``e_i`` of the
smoothed state relative to the forward nominal state (``s_i = n_i ⊕ e_i``)::

    G_i  = P_i Φ_{i+1}ᵀ (P⁻_{i+1})⁻¹
    e_i  = G_i (e_{i+1} + δ_{i+1})            (s_{i+1} relative to the *predicted* nominal n⁻_{i+1}, first order)
    Pˢ_i = P_i + G_i (Pˢ_{i+1} − P⁻_{i+1}) G_iᵀ

and the smoothed attitude is ``q_i ⊗ exp(e_i[δθ])`` (bias, gyro correction, g-sensitivity and temperature
coefficients additive). Epochs where the
filter (re-)initialised break the chain: each segment is smoothed on its own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import quaternion_from_rotvec, quaternion_multiply, quaternion_normalize
from fusion.errors import RigInputError
from fusion.filter_records import Epoch, ForwardRecord

__all__ = ["SmoothedStates", "rts_smooth"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SmoothedStates:
    """Smoothed states at the IMU-sample epochs of a forward record (M samples, initialised ones only)."""

    index: NDArray[np.int64]
    """(M,) index of each sample among the record's sample epochs."""
    q_eb: FloatArray
    """(M, 4) smoothed attitude."""
    gyro_bias_rad_s: FloatArray
    """(M, 3) smoothed gyro bias ``b + m`` (its Gauss–Markov part included when estimated)."""
    gyro_correction: FloatArray
    """(M, 3, 3) smoothed gyro correction matrix C."""
    g_sensitivity: FloatArray
    """(M, 3, 3) smoothed gyro g-sensitivity matrix G ((rad/s)/(m/s²); zeros unless estimated)."""
    temp_coeff: FloatArray
    """(M, 3) smoothed gyro bias temperature coefficients K ((rad/s)/°C; zeros unless estimated)."""
    P_att: FloatArray
    """(M, 3, 3) smoothed attitude-error covariance, body axes, rad²."""


def _apply(
    ep: Epoch, e: FloatArray, nc: int, ng: int, nk: int, nm: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Smoothed bias, C, G and K of epoch ``ep`` corrected by the error ``e`` (the attitude: in :func:`rts_smooth`)."""
    b = np.array(ep.b) + e[3:6]
    if nm:
        o = 6 + nc + ng + nk
        b = b + np.array(ep.m) + e[o : o + 3]
    C = np.array(ep.C, dtype=np.float64).reshape(3, 3)
    if nc == 9:
        C = C + e[6:15].reshape(3, 3)
    elif nc == 3:
        C = C + np.diag(e[6:9])
    G = np.array(ep.G, dtype=np.float64).reshape(3, 3)
    if ng:
        G = G + e[6 + nc : 6 + nc + 9].reshape(3, 3)
    K = np.array(ep.K, dtype=np.float64)
    if nk:
        K = K + e[6 + nc + ng : 6 + nc + ng + 3]
    return b, C, G, K


def rts_smooth(record: ForwardRecord) -> SmoothedStates:
    """Run the RTS backward pass over ``record`` (made with ``smoother=True``)."""
    if not record.smoother:
        raise RigInputError("rts_smooth needs a forward record made with record(smoother=True)")
    eps = record.epochs
    n_ep = len(eps)
    sample_idx = np.cumsum([1 if ep.sample else 0 for ep in eps]) - 1
    valid = [i for i, ep in enumerate(eps) if ep.P is not None and not np.isnan(ep.q[0])]
    first_init = next((i for i, ep in enumerate(eps) if ep.brk), None)
    out_q: dict[int, tuple[float, float, float, float]] = {}  # forward attitude ...
    out_dth: dict[int, FloatArray] = {}  # ... and its smoothed error δθ (rad, body)
    out_b: dict[int, FloatArray] = {}
    out_C: dict[int, FloatArray] = {}
    out_G: dict[int, FloatArray] = {}
    out_K: dict[int, FloatArray] = {}
    out_P: dict[int, FloatArray] = {}
    if first_init is None or not valid:
        empty = np.zeros((0,), dtype=np.int64)
        z33 = np.zeros((0, 3, 3))
        return SmoothedStates(empty, np.zeros((0, 4)), np.zeros((0, 3)), z33, z33, np.zeros((0, 3)), z33)
    P0 = eps[first_init].P
    assert P0 is not None
    n = P0.shape[0]
    nc = record.n_calibration
    ng = record.n_g_sensitivity
    nk, nm = record.n_temp, record.n_gm
    e = np.zeros(n)
    Ps: FloatArray | None = None
    for i in range(n_ep - 1, first_init - 1, -1):
        ep = eps[i]
        P = ep.P
        assert P is not None
        nxt = eps[i + 1] if i + 1 < n_ep else None
        if nxt is None or nxt.brk or nxt.Phi is None or nxt.P_pred is None:
            e = np.zeros(n)
            Ps = P
        else:
            assert Ps is not None
            Phi, Pp = nxt.Phi, nxt.P_pred
            try:
                GT = np.linalg.solve(Pp, Phi @ P)
            except np.linalg.LinAlgError:
                GT = np.linalg.lstsq(Pp, Phi @ P, rcond=None)[0]
            G = GT.T
            delta = e if nxt.dx is None else e + nxt.dx
            e = G @ delta
            Ps = P + G @ (Ps - Pp) @ GT
            Ps = 0.5 * (Ps + Ps.T)
        if ep.sample:
            b, C, G, K = _apply(ep, e, nc, ng, nk, nm)
            k = int(sample_idx[i])
            out_q[k], out_dth[k] = ep.q, e[:3].copy()
            out_b[k], out_C[k], out_G[k], out_K[k] = b, C, G, K
            out_P[k] = Ps[:3, :3].copy()
    keys = sorted(out_q)
    # q ⊗ exp(δθ), all samples at once
    q_fwd = np.array([out_q[k] for k in keys], dtype=np.float64).reshape(-1, 4)
    dth = np.array([out_dth[k] for k in keys], dtype=np.float64).reshape(-1, 3)
    q_smooth = quaternion_normalize(quaternion_multiply(q_fwd, quaternion_from_rotvec(dth)))
    return SmoothedStates(
        index=np.array(keys, dtype=np.int64),
        q_eb=q_smooth,
        gyro_bias_rad_s=np.array([out_b[k] for k in keys], dtype=np.float64).reshape(-1, 3),
        gyro_correction=np.array([out_C[k] for k in keys], dtype=np.float64).reshape(-1, 3, 3),
        g_sensitivity=np.array([out_G[k] for k in keys], dtype=np.float64).reshape(-1, 3, 3),
        temp_coeff=np.array([out_K[k] for k in keys], dtype=np.float64).reshape(-1, 3),
        P_att=np.array([out_P[k] for k in keys], dtype=np.float64).reshape(-1, 3, 3),
    )
