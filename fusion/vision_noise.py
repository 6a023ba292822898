"""Vision's frame-to-frame correlated error in the fused 1σ: a first-order Gauss–Markov error per axis, carried
as a *consider* term (Schmidt): its effect on the covariance, without estimating it.

Model (per body axis ``i``): the vision attitude error is ``e_k = w_k + c_k`` with ``w`` white and ``c`` a
first-order Gauss–Markov (Ornstein–Uhlenbeck) process of variance ``σ_c² = ρ R_ii`` (``ρ`` =
``FilterSettings.vision_correlated_fraction`` of the measurement's own variance ``R_ii``) and correlation time
``τ_c`` (``vision_correlation_time_s``): ``c_k = φ c_{k−1} + ...``, ``φ = exp(−Δt/τ_c)`` over the frame interval
``Δt``. The filter weighs each frame as if its error were white; where the errors are correlated it averages
them as if they were not, and its own 1σ is too small (on ``rig simulate`` + ``rig vision``: 0.15–0.4 of the
errors within 1σ instead of 0.68). A correlated error slower than the averaging is not observable from the
innovations (the filter absorbs it into the estimate: a constant vision bias never shows in them), so it is a
model parameter of the vision system, not estimated.

With the filter's steady gain ``K`` per axis (``a = 1 − K``, ``b = a φ``), the variance of the estimate's error
due to ``c`` is, for the forward (causal) filter with weights ``K a^j``,

    g_f(K, φ) = K/(2 − K) · (1 + b)/(1 − b)

and for the fixed-interval smoother with two-sided weights ``C a^|j|`` (``C = (1 − a)/(1 + a)``)

    g_s(K, φ) = C² [ (1 + a²)/(1 − a²) + 2 ((2/(1 − a²) − 1) b/(1 − b) + b/(1 − b)²) ]

(both exact sums; ``φ = 0`` gives the white-noise shares ``g_f0 = K/(2 − K)``, ``g_s0 = C²(1 + a²)/(1 − a²)``
that the filter's covariance already holds; ``φ = 1`` gives 1: a constant error passes through whole). The
reported covariance adds ``σ_c² (g − g0)`` per axis: the estimate (and its RMS) is the filter's, unchanged.
"""

from __future__ import annotations

import math

__all__ = ["correlated_excess_variance", "frame_correlation"]


def correlated_excess_variance(gain: float, phi: float) -> tuple[float, float]:
    """``(g_f − g_f0, g_s − g_s0)`` (module docstring): the share of a correlated error's variance σ_c² that a
    filter with gain ``gain`` (0..1) and a smoother on it pass into their estimates beyond the white-noise share.

    ``phi`` (0..1) is the frame-to-frame correlation ``exp(−Δt/τ_c)``.
    """
    k = min(max(float(gain), 0.0), 1.0)
    p = min(max(float(phi), 0.0), 1.0 - 1e-12)
    if k <= 0.0:
        return 0.0, 0.0
    a = 1.0 - k
    b = a * p
    gf0 = k / (2.0 - k)
    gf = gf0 * (1.0 + b) / (1.0 - b)
    c2 = (k / (1.0 + a)) ** 2
    one_a2 = 1.0 - a * a
    gs0 = c2 * (1.0 + a * a) / one_a2
    gs = gs0 + c2 * 2.0 * ((2.0 / one_a2 - 1.0) * b / (1.0 - b) + b / (1.0 - b) ** 2)
    return max(gf - gf0, 0.0), max(gs - gs0, 0.0)


def frame_correlation(dt_s: float, tau_s: float) -> float:
    """``φ = exp(−Δt/τ_c)`` for a frame interval ``dt_s`` (s) and correlation time ``tau_s`` (s)."""
    if not math.isfinite(dt_s) or dt_s <= 0.0:
        return 0.0
    return math.exp(-dt_s / tau_s)
