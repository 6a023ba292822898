"""Self-checks of one ``surface`` measurement against the model: a measurement that fails one is withheld.

Three independent checks, each against what the model and the measurement itself predict:

* **photometric** — the share of the candidate surface points whose patch still matches its *reference*
  appearance (NCC ≥ ``min_ncc``, within ``max_patch_shift_px`` of the prediction, not a reprojection outlier).
  A wrong appearance model (mirrored texture, texture on the wrong faces, a reference from another model)
  leaves few matching patches: flag ``appearance``.
* **reprojection per view** — each camera's residuals at the joint pose against the expected noise of the
  patch alignment: one camera whose geometry disagrees (wrong extrinsics, wrong mesh) shows it in its own
  residual before the joint fit averages it away. The expected noise of each point is the alignment's own
  (:func:`~vision.estimators.surface.align.alignment_variance`: the patch's photometric residual through its
  Gauss–Newton inverse Hessian), so the test holds at any image size and noise level; the view's noise ratio
  is ``sqrt(median(|r|² / tr Σ) / ln 2)`` (≈ 1 for white noise at that level, up to ~1.4 as the alignment
  variance is a lower bound; robust to the few outliers the fit down-weights). A ratio above
  ``max_view_noise_ratio``, or an RMS above ``max_view_rms_px``: flag ``view_residual``. This is also the
  only check of a measurement that one camera alone supports, which the two-view agreement below cannot
  check: a model whose points were cast on a wrong mesh fits one camera with residuals many times the noise
  (not a mesh merely scaled about the centre of rotation, nor the camera's own extrinsic error: one view
  absorbs both in the position).
* **two-view agreement** — the attitude fitted to each camera alone (position held at the joint fit's),
  compared with its 1σ: the difference ``δ = log(R_top R_sideᵀ)`` (rad, earth axes) against
  ``Σ_top + Σ_side``; the Mahalanobis distance above ``max_disagreement_sigma`` *and* the angle above
  ``min_disagreement_deg`` (the floor keeps good frames whose 1σ is optimistic): flag ``views_disagree``.
  Wrong extrinsics (1°) and a wrong mesh show here.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import quaternion_from_matrix, rotvec_from_quaternion
from fusion.errors import RigInputError
from vision.estimators.posefit import PoseFit, PoseObservations, fit_pose
from vision.estimators.surface.reacquire import ViewMap

__all__ = ["SELF_CHECK_FLAGS", "SelfCheck", "SelfCheckSettings", "check_measurement"]

FloatArray = NDArray[np.float64]
SELF_CHECK_FLAGS = ("appearance", "view_residual", "views_disagree", "one_view_unverified")
"""Every reason a self-check withholds a measurement: the three checks here and the estimator's rule for a
measurement only one camera supports (``SurfaceEstimator._verify_views``)."""
_T = TypeVar("_T")
_R = TypeVar("_R")


@dataclass(frozen=True)
class SelfCheckSettings:
    """Thresholds of :func:`check_measurement` (defaults measured on the standard rendered scenarios:
    docs/vision.md, "Self-checks").

    Attributes:
        min_accept_fraction: fewer of the candidate points matching their reference appearance → ``appearance``.
        max_view_rms_px: a camera's RMS residual at the joint pose above this (pixels) → ``view_residual``.
        max_view_noise_ratio: a camera's residuals at the joint pose above this many times the expected noise of
            its patch alignments → ``view_residual``.
        max_disagreement_sigma: Mahalanobis distance of the two single-view attitudes above this...
        min_disagreement_deg: ...and their angle above this (deg) → ``views_disagree``.
        min_view_points: a camera with fewer observations takes no part in the agreement check and has no noise
            ratio (a few points after a re-acquisition scatter more than the median of many).
    """

    min_accept_fraction: float = 0.5
    max_view_rms_px: float = 0.6
    max_view_noise_ratio: float = 4.0
    max_disagreement_sigma: float = 4.0
    min_disagreement_deg: float = 0.15
    min_view_points: int = 12

    def __post_init__(self) -> None:
        if not 0.0 <= self.min_accept_fraction < 1.0:
            raise RigInputError(f"SelfCheckSettings.min_accept_fraction: expected in [0, 1), got "
                                f"{self.min_accept_fraction!r}")
        for name in ("max_view_rms_px", "max_view_noise_ratio", "max_disagreement_sigma", "min_disagreement_deg"):
            if not float(getattr(self, name)) > 0:
                raise RigInputError(f"SelfCheckSettings.{name}: expected > 0, got {getattr(self, name)!r}")
        if self.min_view_points < 4:
            raise RigInputError(f"SelfCheckSettings.min_view_points: expected >= 4, got {self.min_view_points!r}")


@dataclass(frozen=True)
class SelfCheck:
    """What :func:`check_measurement` found.

    Attributes:
        accept_fraction: accepted / candidate points (photometric check).
        view_rms_px: per camera with observations, the RMS residual at the joint pose (pixels).
        disagreement_deg: angle between the two single-view attitudes (deg; NaN if not both views).
        disagreement_sigma: its Mahalanobis distance (NaN if not both views).
        view_noise_ratio: per camera with observations, its residuals over the expected noise (NaN: fewer than
            ``min_view_points`` points with a defined expected noise; empty: not computed).
        flags: the failed checks (``appearance``, ``view_residual``, ``views_disagree``).
    """

    accept_fraction: float
    view_rms_px: tuple[float, ...]
    disagreement_deg: float
    disagreement_sigma: float
    flags: tuple[str, ...]
    view_noise_ratio: tuple[float, ...] = ()

    @property
    def ok(self) -> bool:
        return not self.flags


def _serial(fn: Callable[[_T], _R], items: Iterable[_T]) -> list[_R]:
    return [fn(x) for x in items]


def _rotation_cov(fit: PoseFit) -> FloatArray:
    cov = fit.cov[:3, :3]
    if fit.cov_cluster is not None and np.trace(fit.cov_cluster[:3, :3]) > np.trace(cov):
        cov = fit.cov_cluster[:3, :3]
    return np.asarray(cov, dtype=np.float64)


def check_measurement(obs: Sequence[PoseObservations], fit: PoseFit, n_candidates: int, *,
                      settings: SelfCheckSettings, huber_px: float, min_residual_px: float,
                      view_map: ViewMap | None = None,
                      expected_var_px2: Sequence[FloatArray] | None = None) -> SelfCheck:
    """Self-checks of the joint fit ``fit`` of the observations ``obs`` (one entry per camera with points, the
    order of ``fit.residual_px``) out of ``n_candidates`` candidate points (see the module docstring).
    ``view_map`` runs the two single-view fits (``map``-like: e.g. on a thread pool; the compiled fit releases
    the GIL); None = one after the other. ``expected_var_px2``: per entry of ``obs``, each point's expected
    alignment variance (px², :func:`~vision.estimators.surface.align.alignment_variance`); None = no noise-ratio
    test."""
    s = settings
    flags: list[str] = []
    n_obs = sum(len(o.uv_px) for o in obs)
    accept = n_obs / max(n_candidates, 1)
    if accept < s.min_accept_fraction:
        flags.append("appearance")
    view_rms: list[float] = []
    noise_ratio: list[float] = []
    expected = list(expected_var_px2) if expected_var_px2 is not None and len(expected_var_px2) == len(obs) else None
    k0 = 0
    for i, o in enumerate(obs):
        r = fit.residual_px[k0: k0 + len(o.uv_px)]
        k0 += len(o.uv_px)
        view_rms.append(float(np.sqrt(np.mean(r**2))) if len(r) else float("nan"))
        if expected is not None:
            var = np.asarray(expected[i], dtype=np.float64)
            use = (np.isfinite(var) & (var > 0.0)) if len(var) == len(r) else np.zeros(len(r), dtype=bool)
            e = r[use] ** 2 / var[use]
            # |r|² / tr Σ of white noise is χ²₂ / 2, median ln 2
            noise_ratio.append(float(np.sqrt(np.median(e) / np.log(2.0))) if len(e) >= s.min_view_points
                               else float("nan"))
    if (any(np.isfinite(v) and v > s.max_view_rms_px for v in view_rms)
            or any(np.isfinite(v) and v > s.max_view_noise_ratio for v in noise_ratio)):
        flags.append("view_residual")
    big = [o for o in obs if len(o.uv_px) >= s.min_view_points]
    dis_deg = dis_sigma = float("nan")
    if len(big) >= 2:
        def single(o: PoseObservations) -> PoseFit:
            return fit_pose([o], fit.R_eb, fit.position_e_m, fit_position=False, huber_px=huber_px,
                            min_residual_px=min_residual_px)

        singles = (view_map or _serial)(single, big[:2])
        R_a, R_b = singles[0].R_eb, singles[1].R_eb
        delta = rotvec_from_quaternion(quaternion_from_matrix(R_a @ R_b.T))
        cov = _rotation_cov(singles[0]) + _rotation_cov(singles[1])
        dis_deg = float(np.degrees(np.linalg.norm(delta)))
        try:
            dis_sigma = float(np.sqrt(max(float(delta @ np.linalg.solve(cov, delta)), 0.0)))
        except np.linalg.LinAlgError:
            dis_sigma = float("inf")
        if dis_sigma > s.max_disagreement_sigma and dis_deg > s.min_disagreement_deg:
            flags.append("views_disagree")
    return SelfCheck(accept, tuple(view_rms), dis_deg, dis_sigma, tuple(flags), tuple(noise_ratio))
