"""Model registration: the 6-DOF pose of the model's mesh in a reference frame pair, from its silhouette, then
from its textured appearance.

The CAD mesh's pose at the reference is never known exactly; a nominal pose (from an inclinometer, the sting's
drawing) may be a few degrees and millimetres off. :func:`register_model` refines it by aligning the mesh's
**outer silhouette** with the images of every camera — a cue that does not depend on the model's paint,
lighting or texture, only on its shape and the cameras' calibration.

Pose
    ``q_eb`` (4,) [w, x, y, z] body → earth and ``p_e_m`` (3,) earth NED metres: a body point ``p_b`` (FRD,
    metres about the model's body origin) is at ``R_eb(q_eb) p_b + p_e_m``, as the renderer
    (:mod:`vision.sim.render`) draws it and as :class:`vision.camera.Camera` projects it. The fit perturbs the
    pose as ``R = exp([δ]×) R₀`` (δ in earth axes, rotation about the body origin) and ``p = p₀ + δp``.

Method (per camera; all cameras fitted jointly, ``scipy.optimize.least_squares``)
    1. **Silhouette samples.** The mesh's contour generators at the current pose: edges where the surface folds
       over as seen from the camera (both adjacent triangles' third vertices project to the same side of the
       edge; open boundary edges too) — a test that needs no consistent winding, so any user mesh works.
       Points are sampled along them every ``sample_step_px`` and kept only where they lie on the *outer*
       outline: the mesh's rasterised silhouette (:func:`cv2.fillConvexPoly` of the projected triangles) is
       empty just outside the point and filled just inside (parts thinner than 5 px are skipped). Each keeps its
       body coordinates and its outward image normal. In the last fine iterations, **occluding contours** inside
       the silhouette join (found by ray casting the mesh: nothing in front of the sample, a surface well behind
       it) — at a level attitude they are what carries roll in a top and a side view.
    2. **Coarse: directional chamfer**, on an image pyramid (``coarse_levels``). Canny edges, split into
       ``orientation_bins`` by gradient direction, each bin's distance transform
       (:func:`cv2.distanceTransform`) truncated at ``chamfer_truncation_px``; a silhouette sample reads the
       distance transform of its normal's bin (a background stripe or a painted line across the outline does
       not attract it). Robust (soft-ℓ1) least squares over the 6 parameters, samples re-extracted at the new
       pose until the pose settles.
    3. **Fine: sub-pixel edges**, full resolution. Along each sample's normal (±``search_px``) the smoothed
       image's profile; the strongest gradient (weighted towards the prediction, its direction within
       ``max_normal_angle_deg`` of the normal) located to sub-pixel by a parabola; Huber least squares on the
       signed normal distances plus one outline offset per view (a nuisance parameter: the edge detector's bias
       from blur and from the shading of surfaces seen edge-on), re-associated at each new pose, the search
       narrowing, until the step is negligible.
    4. **1σ**: Gauss–Newton covariance at the solution scaled by the residual variance, and its cluster-robust
       (sandwich) version over ``cluster_px`` image cells (neighbouring samples share edge-localisation errors);
       the larger of the two per parameter. Rotation 1σ is about body axes (the right-multiplied error of
       :func:`fusion.conventions.attitude_error_rotvec`), position 1σ in earth NED.
    5. **Refusal**: a registration is ``converged=False`` (with the reason in ``message``) when, in any view, too
       few silhouette samples find their edge (``min_inlier_fraction``), the residual RMS exceeds
       ``max_rms_px``, the solution moved more than ``max_correction_deg`` / ``max_correction_m`` from the
       nominal pose, or the fine iterations did not settle — a start too far off, images that do not show the
       model, or cameras that do not match.
    6. **Photometric stage** (``photometric``; from the converged outline pose). The model's appearance — its texture
       or vertex albedo, unlit, as each camera sees it at the current pose (:func:`rendered_appearance`, or the
       caller's :data:`AppearancePredictor`) — gives up to ``max_patches_per_view`` textured patches per view (the
       strongest corners, a patch inside the silhouette and on one smooth surface: no occluding edge or crease in
       it). Each is aligned to the image with the ``surface`` tracker's template alignment (translation; gain, offset
       and a linear ramp taken out: the light is not part of the prediction), and the body point under its centre
       (ray cast) and where it was found give a reprojection residual, weighted by the patch's alignment information
       (its 2 × 2 gradient matrix: a patch along one painted line counts across it only); the 6-DOF pose by Huber
       least squares over both views, the appearance re-rendered at the new pose until the pose settles
       (``photometric_settle_deg`` / ``photometric_settle_m``). The texture's many edges constrain the pose far
       better than the outline (about ten times in attitude, twenty in position on rendered frames). Its 1σ: the
       larger of the residual-scaled Gauss–Newton and the cluster-robust covariance, plus a shift shared by all
       patches of a view (``patch_bias_px``). The stage's pose is **used only if it fits**: in every view at least
       ``min_patch_fraction`` of the patches match (NCC ≥ ``min_ncc``), the patch residual RMS is at most
       ``max_patch_rms_px``, it settled, and it lies within ``photometric_gate_sigma`` of the outline pose's 1σ on
       every axis. Otherwise (a wrong or mirrored texture, no texture, no OpenGL) the outline pose and 1σ are
       returned unchanged, ``method = "outline"``, and ``message`` says why.

Bad input (image sizes, counts, a non-finite or non-unit pose, a model out of every view at the nominal pose)
raises :class:`RegistrationError`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from fusion.conventions import matrix_from_quaternion, quaternion_from_matrix, quaternion_normalize
from fusion.errors import RigInputError
from vision.aircraft import AircraftModel
from vision.camera import Camera
from vision.estimators.geometry import project_pinhole
from vision.estimators.surface.raycast import cast_pixels, mesh_mask

__all__ = ["AppearancePredictor", "Registration", "RegistrationError", "RegistrationSettings", "register_model",
           "rendered_appearance"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
U8Array = NDArray[np.uint8]

_WELD_M = 1e-7
"""Vertices closer than this (m) are one vertex when the mesh's edges are built (UV seams split vertices)."""
_VISIBILITY_OFFSET_PX = 2.0
"""Outline samples are tested this far (pixels) outside them (empty, or a surface well behind)."""
_OWN_SURFACE_M = 0.02
"""The ray just inside a sample must hit within this distance (m) of the sample: nothing of the model in front."""
_DEPTH_JUMP_M = 0.03
"""An occluding contour: the surface just outside the sample is at least this much (m) farther from the camera."""
_THIN_PART_PX = 5.0
"""...and full this far inside: parts thinner than this (a probe, a fin seen end-on) have both edges in one edge
search and are not used."""
_EDGE_MARGIN_PX = 6.0
"""Samples closer than this to the image border are not used (their search profile would leave the image)."""
_MIN_SAMPLES_PER_VIEW = 40
"""Fewer outer-silhouette samples than this in a view: the view cannot constrain the pose."""
_PROFILE_STEP_PX = 0.5
"""Spacing of the intensity profile along a sample's normal (pixels)."""
_MIN_SEARCH_PX = 2.0
"""Narrowest edge search of the fine stage's later iterations (± pixels)."""


class RegistrationError(RigInputError):
    """Model registration cannot run on this input (image sizes or count, pose, model out of view), or did not
    converge and the caller asked for an exception (:meth:`Registration.raise_if_failed`)."""


@dataclass(frozen=True)
class RegistrationSettings:
    """Settings of :func:`register_model` (defaults measured on rendered 1280×1024 frames, bench/registration.py).

    Attributes:
        coarse_levels: pyramid levels of the directional-chamfer stage, coarse to fine (level L = 1/2^L size; at
            1/8 of 1280×1024 one start in eight at roll −10° ran away 21° in roll).
        orientation_bins: gradient-direction bins (over 180°) of the directional chamfer.
        canny_low, canny_high: Canny hysteresis thresholds (3×3 Sobel of the image blurred by ``edge_sigma_px``).
        chamfer_truncation_px: distance-transform truncation (pixels of the level).
        chamfer_scale_px: soft-ℓ1 scale of the chamfer residuals (pixels of the level).
        coarse_iterations: silhouette re-extractions per pyramid level at most.
        sample_step_px: spacing of the silhouette samples (full-resolution pixels; × 2^L on level L).
        edge_sigma_px: Gaussian smoothing of the image before the coarse stage's edges (pixels).
        profile_sigma_px: Gaussian smoothing of the image before the fine stage's profiles (pixels): the shading
            of the surfaces seen edge-on ramps the intensity towards the outline, and the more the image is
            smoothed the farther inward that ramp moves the gradient peak (measured at a level pose, 1280×1024:
            roll error 0.22° at 1.5 px, 0.12° at 1 px, 0.04° at 0.5 and 0.3 px, ∝ the blur's variance).
        image_blur_px: the image's own blur (Gaussian 1σ, pixels; a pixel's footprint alone is 0.29): with the
            profile smoothing, the variance by which an intensity ramp beside an edge moves its gradient peak,
            which the fine stage corrects.
        search_px: half-length of the fine stage's edge search along each normal (full-resolution pixels).
        max_normal_angle_deg: an edge whose image gradient is further than this from the sample's normal is
            not the silhouette.
        min_gradient_dn_px: weakest accepted edge (grey levels per pixel of the smoothed image).
        huber_px: Huber scale of the fine residuals (pixels).
        inlier_px: fine residuals within this are inliers (RMS, covariance, inlier fraction).
        fine_iterations: re-associations of the fine stage at most.
        settle_deg, settle_m: the fine stage has converged when a re-association moves the pose less.
        min_inlier_fraction: refuse when, in any view, fewer silhouette samples find their edge as inliers.
        max_rms_px: refuse when any view's inlier RMS is above this.
        max_correction_deg, max_correction_m: refuse a solution this far from the nominal pose.
        cluster_px: image cell (pixels) of the cluster-robust covariance.
        photometric: run the photometric stage after the outline stages (needs the model's texture or vertex
            albedo and an OpenGL context to predict its appearance; without them the outline result is kept).
        patch_half_px: the stage's patches are (2 half + 1)² pixels, half = this at an image 1024 px high, scaled
            with the camera's height, at least 3 (measured: at 1280×1024 half 4 beat 3 and 5, at 640×512 half 3
            beat 4 and 5).
        max_patches_per_view: most textured patches per view (strongest corners of the predicted appearance).
        min_ncc: a patch matches its predicted appearance at this normalised cross-correlation or above (after
            gain, offset and a linear ramp are taken out).
        min_patch_fraction: fewer of a view's patches matching → the appearance model does not fit the images:
            the outline result is kept.
        max_patch_rms_px: a view's RMS patch reprojection residual above this → the outline result is kept.
        photometric_iterations: re-renders of the predicted appearance at most.
        photometric_settle_deg, photometric_settle_m: the stage has settled when a re-render moves the pose less.
        photometric_gate_sigma: the stage's pose may differ from the outline result by at most this many of the
            outline result's 1σ per axis (a wrong appearance model must not pull the pose away from the outline).
        photometric_cluster_px: image cell (pixels) of the stage's cluster-robust covariance.
        patch_bias_px: 1σ of a shift shared by all patches of one view (pixels, along u and along v), in the
            stage's covariance: the predicted appearance and the image differ in ways a per-patch gain, offset and
            ramp do not take out (lighting across a curved patch, the lens's and the renderer's pixel footprints),
            alike over a view. Measured on rendered 1280×1024 frames (bench/registration.py): the errors of 8
            starts on 4 poses correspond to 0.01–0.02 px.
    """

    coarse_levels: tuple[int, ...] = (2, 1)
    orientation_bins: int = 8
    canny_low: float = 20.0
    canny_high: float = 40.0
    chamfer_truncation_px: float = 8.0
    chamfer_scale_px: float = 1.5
    coarse_iterations: int = 3
    sample_step_px: float = 2.0
    edge_sigma_px: float = 1.0
    profile_sigma_px: float = 0.5
    image_blur_px: float = 0.29
    search_px: float = 4.0
    max_normal_angle_deg: float = 30.0
    min_gradient_dn_px: float = 2.0
    huber_px: float = 0.5
    inlier_px: float = 1.5
    fine_iterations: int = 10
    settle_deg: float = 0.02
    settle_m: float = 5e-5
    min_inlier_fraction: float = 0.6
    max_rms_px: float = 0.6
    max_correction_deg: float = 10.0
    max_correction_m: float = 0.05
    cluster_px: float = 32.0
    photometric: bool = True
    patch_half_px: int = 4
    max_patches_per_view: int = 400
    min_ncc: float = 0.9
    min_patch_fraction: float = 0.5
    max_patch_rms_px: float = 0.25
    photometric_iterations: int = 12
    photometric_settle_deg: float = 0.0005
    photometric_settle_m: float = 2e-6
    photometric_gate_sigma: float = 5.0
    photometric_cluster_px: float = 128.0
    patch_bias_px: float = 0.015
    patch_quality: float = 0.02

    def __post_init__(self) -> None:
        levels = tuple(self.coarse_levels)
        if not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 5 for v in levels):
            raise RigInputError(f"registration.coarse_levels: expected integers 0..5, got {self.coarse_levels!r}")
        if list(levels) != sorted(levels, reverse=True):
            raise RigInputError(f"registration.coarse_levels: expected coarse to fine (decreasing), got {levels!r}")
        object.__setattr__(self, "coarse_levels", levels)
        if not isinstance(self.orientation_bins, int) or not 1 <= self.orientation_bins <= 36:
            raise RigInputError(f"registration.orientation_bins: expected an integer 1..36, got "
                                f"{self.orientation_bins!r}")
        for name in ("canny_low", "canny_high", "chamfer_truncation_px", "chamfer_scale_px", "sample_step_px",
                     "edge_sigma_px", "profile_sigma_px", "image_blur_px", "search_px", "min_gradient_dn_px",
                     "huber_px", "inlier_px", "settle_deg", "settle_m", "max_rms_px", "max_correction_deg",
                     "max_correction_m", "cluster_px", "min_ncc", "min_patch_fraction", "max_patch_rms_px",
                     "photometric_settle_deg", "photometric_settle_m", "photometric_gate_sigma",
                     "photometric_cluster_px", "patch_bias_px"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise RigInputError(f"registration.{name}: expected a finite number > 0, got {v!r}")
        if self.canny_low > self.canny_high:
            raise RigInputError(f"registration.canny_low: expected <= canny_high ({self.canny_high!r}), got "
                                f"{self.canny_low!r}")
        if self.search_px < 2 * _PROFILE_STEP_PX:
            raise RigInputError(f"registration.search_px: expected >= {2 * _PROFILE_STEP_PX} px, got "
                                f"{self.search_px!r}")
        if not 0 < self.max_normal_angle_deg < 90:
            raise RigInputError(f"registration.max_normal_angle_deg: expected in (0, 90), got "
                                f"{self.max_normal_angle_deg!r}")
        if not isinstance(self.photometric, bool):
            raise RigInputError(f"registration.photometric: expected true or false, got {self.photometric!r}")
        if self.min_ncc >= 1 or self.min_patch_fraction > 1:
            raise RigInputError(f"registration.min_ncc / min_patch_fraction: expected < 1 / <= 1, got "
                                f"{self.min_ncc!r} / {self.min_patch_fraction!r}")
        for name, lo, hi in (("patch_half_px", 2, 15), ("max_patches_per_view", 20, 5000)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise RigInputError(f"registration.{name}: expected an integer {lo}..{hi}, got {v!r}")
        for name in ("coarse_iterations", "fine_iterations", "photometric_iterations"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 50:
                raise RigInputError(f"registration.{name}: expected an integer 1..50, got {v!r}")
        if not 0 < self.min_inlier_fraction <= 1:
            raise RigInputError(f"registration.min_inlier_fraction: expected in (0, 1], got "
                                f"{self.min_inlier_fraction!r}")


@dataclass(frozen=True)
class Registration:
    """The registered pose of the model and how well it is known.

    Attributes:
        q_eb: (4,) attitude [w, x, y, z] body → earth (canonical sign).
        p_e_m: (3,) earth NED position (m) of the model's body origin.
        sigma_rot_deg: (3,) 1σ of the attitude about body axes x, y, z (deg).
        sigma_pos_m: (3,) 1σ of the position along NED x, y, z (m).
        residual_px: inlier RMS of the silhouette-edge distances per view (camera order, pixels).
        converged: False = refused (see ``message``): the pose must not be used as a reference.
        message: what was done, or why it was refused.
        n_samples: silhouette samples per view at the solution.
        inlier_fraction: fraction of each view's samples whose edge was found within ``inlier_px``.
        method: ``"photometric"`` (the pose of the photometric stage) or ``"outline"`` (the outline stages'
            pose: the photometric stage was off, could not run, or did not fit — ``message`` says why).
        patch_residual_px: RMS patch reprojection residual per view of the photometric stage, information-weighted
            (pixels for a patch of median texture; empty if it did not run).
        n_patches: matched patches per view of the photometric stage (empty if it did not run).
    """

    q_eb: FloatArray
    p_e_m: FloatArray
    sigma_rot_deg: FloatArray
    sigma_pos_m: FloatArray
    residual_px: tuple[float, ...]
    converged: bool
    message: str
    n_samples: tuple[int, ...] = ()
    inlier_fraction: tuple[float, ...] = ()
    method: str = "outline"
    patch_residual_px: tuple[float, ...] = ()
    n_patches: tuple[int, ...] = ()

    def raise_if_failed(self) -> Registration:
        """This registration if it converged, else :class:`RegistrationError` with its message."""
        if not self.converged:
            raise RegistrationError(f"model registration: {self.message}")
        return self


# --- geometry ----------------------------------------------------------------------------------------------


def _skew_rows(v: FloatArray) -> FloatArray:
    """Cross-product matrices (N, 3, 3) of rows (N, 3)."""
    z = np.zeros(len(v))
    x, y, w = v[:, 0], v[:, 1], v[:, 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], axis=-2)


def _rot_exp(rv: FloatArray) -> FloatArray:
    """Rotation matrix (3, 3) of a rotation vector (3,) (rad)."""
    R, _ = cv2.Rodrigues(np.asarray(rv, dtype=np.float64).reshape(3, 1))
    return np.asarray(R, dtype=np.float64)


def _apply(R_eb: FloatArray, p_e_m: FloatArray, x: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The pose perturbed by ``x`` (6,): ``exp([x₀₋₂]×) R_eb``, ``p_e_m + x₃₋₅``."""
    return _rot_exp(x[:3]) @ R_eb, p_e_m + x[3:]


def _project(cam: Camera, X_b: FloatArray, R_eb: FloatArray, p_e_m: FloatArray,
             with_jacobian: bool) -> tuple[FloatArray, FloatArray | None, FloatArray]:
    """Pixels (N, 2) of body points (N, 3) at the pose, their Jacobian (N, 2, 6) with respect to the perturbation
    of :func:`_apply` (or None), and the depths (N,) in the camera (m)."""
    X_r = X_b @ R_eb.T
    X_c = (X_r + p_e_m) @ cam.R_ce.T + cam.t_ce_m
    n = len(X_c)
    if n == 0:
        return np.zeros((0, 2)), (np.zeros((0, 2, 6)) if with_jacobian else None), np.zeros(0)
    zero = np.zeros(3)
    # Projecting camera-frame points with a zero extrinsic: the Jacobian with respect to tvec is d(uv)/d(X_c).
    uv, J = cv2.projectPoints(np.ascontiguousarray(X_c.reshape(-1, 1, 3)), zero, zero, np.asarray(cam.K),
                              np.asarray(cam.dist))
    uv_px = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if not with_jacobian:
        return uv_px, None, X_c[:, 2]
    duv_dXc = np.asarray(J, dtype=np.float64)[:, 3:6].reshape(n, 2, 3)
    dXc_drot = -np.einsum("ij,njk->nik", cam.R_ce, _skew_rows(X_r))  # d(R_ce exp(δ) X_r)/dδ at δ = 0
    jac = np.empty((n, 2, 6))
    jac[:, :, :3] = np.einsum("nij,njk->nik", duv_dXc, dXc_drot)
    jac[:, :, 3:] = duv_dXc @ cam.R_ce
    return uv_px, jac, X_c[:, 2]


@dataclass(frozen=True)
class _Edges:
    """The welded mesh's edges: endpoints (E, 2) and the third vertex of each adjacent face (E,) (−1: none)."""

    vertices_b_m: FloatArray
    faces: NDArray[np.int64]
    ends: NDArray[np.int64]
    opposite_1: NDArray[np.int64]
    opposite_2: NDArray[np.int64]


def _mesh_edges(model: AircraftModel) -> _Edges:
    """Edges of the model's mesh with vertices welded (seams of a texture atlas split vertices)."""
    v = np.asarray(model.vertices_b_m, dtype=np.float64)
    key = np.round(v / _WELD_M).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    V = v[first]
    F = inverse.reshape(-1)[np.asarray(model.faces, dtype=np.int64)]
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 2] != F[:, 0])]
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    opp = np.concatenate([F[:, 2], F[:, 0], F[:, 1]])
    e_sorted = np.sort(e, axis=1)
    uniq, inv, counts = np.unique(e_sorted, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    starts = np.cumsum(counts) - counts
    o1 = opp[order[starts]]
    o2 = np.full(len(uniq), -1, dtype=np.int64)
    two = counts >= 2
    o2[two] = opp[order[starts[two] + 1]]
    return _Edges(V, F, uniq.astype(np.int64), o1.astype(np.int64), o2)


@dataclass(frozen=True)
class _Samples:
    """Outline samples of one view: body points (N, 3), outward unit image normals (N, 2), their pixels (N, 2) at
    the pose they were extracted at, and whether each is on the outer silhouette (N,) (else an occluding contour
    over a farther part of the model)."""

    X_b: FloatArray
    normal: FloatArray
    uv_px: FloatArray
    outer: BoolArray


def _silhouette_samples(cam: Camera, edges: _Edges, R_eb: FloatArray, p_e_m: FloatArray,
                        step_px: float, *, occluding: bool = False) -> _Samples:
    """Points on the mesh's visible outline in ``cam`` at the pose, about every ``step_px`` pixels: the outer
    silhouette, and with ``occluding`` also the occluding contours inside it."""
    V = edges.vertices_b_m
    uv, _, depth = _project(cam, V, R_eb, p_e_m, with_jacobian=False)
    ok_v = depth > 0.05
    a_i, b_i = edges.ends[:, 0], edges.ends[:, 1]
    a, b, c1 = uv[a_i], uv[b_i], uv[edges.opposite_1]
    d = b - a
    s1 = d[:, 0] * (c1[:, 1] - a[:, 1]) - d[:, 1] * (c1[:, 0] - a[:, 0])
    has2 = edges.opposite_2 >= 0
    c2 = uv[np.where(has2, edges.opposite_2, 0)]
    s2 = d[:, 0] * (c2[:, 1] - a[:, 1]) - d[:, 1] * (c2[:, 0] - a[:, 0])
    # a contour generator: the surface folds over (both faces on one side of the edge), or an open boundary
    cand = np.where(has2, s1 * s2 > 0, True) & ok_v[a_i] & ok_v[b_i] & (np.abs(s1) > 1e-9)
    length = np.linalg.norm(d, axis=1)
    W, H = cam.width, cam.height
    # edges near the image only (a model far out of view would otherwise be sampled over millions of pixels)
    near = (np.minimum(a[:, 0], b[:, 0]) < 1.5 * W) & (np.maximum(a[:, 0], b[:, 0]) > -0.5 * W) \
        & (np.minimum(a[:, 1], b[:, 1]) < 1.5 * H) & (np.maximum(a[:, 1], b[:, 1]) > -0.5 * H) & (length < 2 * (W + H))
    cand &= (length > 1e-6) & near
    idx = np.nonzero(cand)[0]
    empty = _Samples(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=bool))
    if len(idx) == 0:
        return empty
    n_per = np.maximum(1, np.ceil(length[idx] / step_px).astype(np.int64))
    e_rep = np.repeat(idx, n_per)
    k = np.arange(int(n_per.sum())) - np.repeat(np.cumsum(n_per) - n_per, n_per)
    t = (k + 0.5) / np.repeat(n_per, n_per)
    X_b = V[a_i[e_rep]] + t[:, None] * (V[b_i[e_rep]] - V[a_i[e_rep]])
    dd = d[e_rep] / length[e_rep, None]
    normal = np.column_stack([dd[:, 1], -dd[:, 0]])
    # outward: away from the adjacent faces' side (s1 > 0: c1 lies along (−dy, dx) from the edge, so (dy, −dx)
    # points away from it)
    flip = s1[e_rep] < 0
    normal[flip] *= -1.0
    pts, _, z = _project(cam, X_b, R_eb, p_e_m, with_jacobian=False)
    inside = (z > 0.05) & (pts[:, 0] >= _EDGE_MARGIN_PX) & (pts[:, 0] <= W - 1 - _EDGE_MARGIN_PX) \
        & (pts[:, 1] >= _EDGE_MARGIN_PX) & (pts[:, 1] <= H - 1 - _EDGE_MARGIN_PX)
    if not np.any(inside):
        return empty
    X_b, normal, pts = X_b[inside], normal[inside], pts[inside]
    # one sample per step × step cell (short mesh edges along the outline would otherwise crowd it)
    cell = np.floor(pts / step_px).astype(np.int64)
    _, keep = np.unique(cell[:, 0] * 1_000_003 + cell[:, 1], return_index=True)
    keep = np.sort(keep)
    X_b, normal, pts = X_b[keep], normal[keep], pts[keep]
    # Visible outlines only. The outer silhouette: the mesh's rasterised silhouette is empty just outside the
    # sample and full just inside and deeper inside (not a thin part).
    tri_e = edges.vertices_b_m[edges.faces] @ R_eb.T + p_e_m
    mask = mesh_mask(cam, tri_e)

    def filled(uv: FloatArray) -> BoolArray:
        q = np.rint(uv).astype(np.int64)
        q[:, 0] = np.clip(q[:, 0], 0, W - 1)
        q[:, 1] = np.clip(q[:, 1], 0, H - 1)
        return np.asarray(mask[q[:, 1], q[:, 0]] > 0)

    full_in = filled(pts - _VISIBILITY_OFFSET_PX * normal) & filled(pts - _THIN_PART_PX * normal)
    full_out = filled(pts + _VISIBILITY_OFFSET_PX * normal)
    outer = full_in & ~full_out
    inner = np.zeros(len(pts), dtype=bool)
    behind = np.nonzero(full_in & full_out)[0] if occluding else np.zeros(0, dtype=np.int64)
    if len(behind):
        # Occluding contours inside the silhouette (the fin over the fuselage, a wing over the body: they carry
        # roll at level attitudes), by casting rays onto the mesh: just inside the sample the first surface hit
        # is the sample's own (nothing in front of it), just outside it is well behind.
        tri_uv = project_pinhole(cam, tri_e.reshape(-1, 3)).reshape(-1, 3, 2)
        centre = cam.center_e_m
        dist = np.linalg.norm(X_b[behind] @ R_eb.T + p_e_m - centre, axis=1)
        hit_in, _ = cast_pixels(cam, pts[behind] - 0.5 * normal[behind], tri_e, tri_uv)
        hit_out, _ = cast_pixels(cam, pts[behind] + _VISIBILITY_OFFSET_PX * normal[behind], tri_e, tri_uv)
        d_in = np.linalg.norm(hit_in - centre, axis=1)
        d_out = np.linalg.norm(hit_out - centre, axis=1)
        inner[behind] = np.isfinite(d_in) & (np.abs(d_in - dist) < _OWN_SURFACE_M) & np.isfinite(d_out) \
            & (d_out > dist + _DEPTH_JUMP_M)
    use = outer | inner if occluding else outer
    return _Samples(X_b[use], normal[use], pts[use], outer[use])


# --- coarse stage: directional chamfer -----------------------------------------------------------------------


@dataclass(frozen=True)
class _ChamferLevel:
    """Per-orientation truncated distance transforms (B, H, W) float32 of one pyramid level of one view."""

    level: int
    dt: NDArray[np.float32]


def _smoothed(image: U8Array, sigma_px: float) -> NDArray[np.float32]:
    return np.asarray(cv2.GaussianBlur(image.astype(np.float32), (0, 0), sigma_px), dtype=np.float32)


def _chamfer_level(image: U8Array, level: int, s: RegistrationSettings) -> _ChamferLevel:
    img = image
    for _ in range(level):
        img = np.asarray(cv2.pyrDown(img), dtype=np.uint8)
    blur = np.asarray(cv2.GaussianBlur(img, (0, 0), s.edge_sigma_px), dtype=np.uint8)
    gx = cv2.Sobel(blur, cv2.CV_16S, 1, 0, ksize=3)
    gy = cv2.Sobel(blur, cv2.CV_16S, 0, 1, ksize=3)
    edges = cv2.Canny(gx, gy, s.canny_low, s.canny_high, L2gradient=True)
    theta = np.mod(np.arctan2(gy.astype(np.float32), gx.astype(np.float32)), np.pi)
    nb = s.orientation_bins
    width = np.pi / nb
    on = edges > 0
    dts = np.empty((nb, *img.shape), dtype=np.float32)
    for k in range(nb):
        centre = (k + 0.5) * width
        diff = np.abs(np.mod(theta - centre + 0.5 * np.pi, np.pi) - 0.5 * np.pi)
        sel = on & (diff <= width) if nb > 1 else on
        src = np.where(sel, 0, 255).astype(np.uint8)
        dt = cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        dts[k] = np.minimum(dt, s.chamfer_truncation_px)
    return _ChamferLevel(level, dts)


def _orientation_bin(normal: FloatArray, bins: int) -> NDArray[np.int64]:
    ang = np.mod(np.arctan2(normal[:, 1], normal[:, 0]), np.pi)
    return np.minimum((ang / (np.pi / bins)).astype(np.int64), bins - 1)


def _bilinear(stack: NDArray[np.float32], b: NDArray[np.int64], uv: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Values (N,) and gradients (N, 2) (d/du, d/dv) of the bilinear interpolant of ``stack[b]`` at ``uv``."""
    _, H, W = stack.shape
    u = np.clip(uv[:, 0], 0.0, W - 1.001)
    v = np.clip(uv[:, 1], 0.0, H - 1.001)
    u0 = np.floor(u).astype(np.int64)
    v0 = np.floor(v).astype(np.int64)
    fu, fv = u - u0, v - v0
    f00 = stack[b, v0, u0].astype(np.float64)
    f01 = stack[b, v0, u0 + 1].astype(np.float64)
    f10 = stack[b, v0 + 1, u0].astype(np.float64)
    f11 = stack[b, v0 + 1, u0 + 1].astype(np.float64)
    val = (1 - fv) * ((1 - fu) * f00 + fu * f01) + fv * ((1 - fu) * f10 + fu * f11)
    du = (1 - fv) * (f01 - f00) + fv * (f11 - f10)
    dv = (1 - fu) * (f10 - f00) + fu * (f11 - f01)
    return val, np.column_stack([du, dv])


# --- fine stage: sub-pixel edges along the normals ----------------------------------------------------------------


@dataclass(frozen=True)
class _FineView:
    """Smoothed image (H, W) float32 and its gradients of one view."""

    image: NDArray[np.float32]
    gx: NDArray[np.float32]
    gy: NDArray[np.float32]


def _fine_view(image: U8Array, s: RegistrationSettings) -> _FineView:
    sm = _smoothed(image, s.profile_sigma_px)
    gx = np.asarray(cv2.Sobel(sm, cv2.CV_32F, 1, 0, ksize=3), dtype=np.float32) / 8.0
    gy = np.asarray(cv2.Sobel(sm, cv2.CV_32F, 0, 1, ksize=3), dtype=np.float32) / 8.0
    return _FineView(sm, gx, gy)


def _find_edges(view: _FineView, uv_px: FloatArray, normal: FloatArray, search_px: float,
                s: RegistrationSettings) -> tuple[FloatArray, BoolArray]:
    """Signed offsets (N,) along the normals (pixels) of the silhouette edge nearest each predicted point, searched
    within ±``search_px``, and whether one was found (N,)."""
    n = len(uv_px)
    if n == 0:
        return np.zeros(0), np.zeros(0, dtype=bool)
    steps = np.arange(-search_px - _PROFILE_STEP_PX, search_px + 1.5 * _PROFILE_STEP_PX, _PROFILE_STEP_PX)
    pos = uv_px[:, None, :] + steps[None, :, None] * normal[:, None, :]
    mx = pos[..., 0].astype(np.float32)
    my = pos[..., 1].astype(np.float32)
    prof = cv2.remap(view.image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    deriv = (prof[:, 2:] - prof[:, :-2]) / (2 * _PROFILE_STEP_PX)  # at steps[1:-1]
    mid = steps[1:-1]
    mag = np.abs(deriv)
    weight = np.exp(-0.5 * (mid / (0.5 * search_px)) ** 2)
    # candidates: interior local maxima of |d| (the parabola needs both neighbours); the strongest, weighted
    # towards the prediction
    peak = np.zeros_like(mag, dtype=bool)
    peak[:, 1:-1] = (mag[:, 1:-1] >= mag[:, :-2]) & (mag[:, 1:-1] >= mag[:, 2:])
    score = np.where(peak, mag * weight, -1.0)
    k = np.argmax(score, axis=1)
    rows = np.arange(n)
    a, b, c = mag[rows, k - 1], mag[rows, k], mag[rows, k + 1]
    denom = a - 2 * b + c
    with np.errstate(divide="ignore", invalid="ignore"):
        sub = np.where(denom < 0, 0.5 * (a - c) / denom, 0.0)
    sub = np.clip(sub, -0.5, 0.5)
    offset = mid[k] + sub * _PROFILE_STEP_PX
    found = peak[rows, k] & (b >= s.min_gradient_dn_px) & (np.abs(offset) <= search_px)
    # the image gradient at the edge must be across the outline, not along it (a stripe crossing it)
    at = uv_px + offset[:, None] * normal
    gx = cv2.remap(view.gx, at[:, 0:1].astype(np.float32), at[:, 1:2].astype(np.float32), cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_REPLICATE).reshape(-1).astype(np.float64)
    gy = cv2.remap(view.gy, at[:, 0:1].astype(np.float32), at[:, 1:2].astype(np.float32), cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_REPLICATE).reshape(-1).astype(np.float64)
    g = np.hypot(gx, gy)
    cos = np.abs(gx * normal[:, 0] + gy * normal[:, 1]) / np.maximum(g, 1e-9)
    found &= cos >= math.cos(math.radians(s.max_normal_angle_deg))
    return offset + _ramp_shift(view, at, normal, s), found


_RAMP_NEAR_PX, _RAMP_FAR_PX = 1.5, 3.0
"""The intensity slopes on either side of an edge are measured between these distances from it (pixels)."""
_MAX_RAMP_SHIFT_PX = 0.5
"""The ramp correction of one edge is clipped to this (pixels)."""


def _ramp_shift(view: _FineView, at: FloatArray, normal: FloatArray, s: RegistrationSettings) -> FloatArray:
    """Correction (N,) along the normals (pixels) of gradient-peak edges at ``at`` (N, 2) for the intensity ramps
    beside them. An edge of height h between sides sloping by s_in (inside) and s_out (outside), blurred by a
    Gaussian of variance σ², has its gradient peak at σ² (s_out − s_in) / h from the true edge: the shading of a
    surface seen edge-on ramps the intensity towards the outline, and the peak moves by that much (σ² the
    profile smoothing plus the image's own blur)."""
    if len(at) == 0:
        return np.zeros(0)
    d = np.array([-_RAMP_FAR_PX, -_RAMP_NEAR_PX, _RAMP_NEAR_PX, _RAMP_FAR_PX])
    pos = at[:, None, :] + d[None, :, None] * normal[:, None, :]
    prof = cv2.remap(view.image, pos[..., 0].astype(np.float32), pos[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    span = _RAMP_FAR_PX - _RAMP_NEAR_PX
    s_in = (prof[:, 1] - prof[:, 0]) / span
    s_out = (prof[:, 3] - prof[:, 2]) / span
    h = (prof[:, 2] - s_out * _RAMP_NEAR_PX) - (prof[:, 1] + s_in * _RAMP_NEAR_PX)  # the step at the edge
    var = s.profile_sigma_px**2 + s.image_blur_px**2
    with np.errstate(divide="ignore", invalid="ignore"):
        shift = np.where(np.abs(h) > 1e-6, -var * (s_out - s_in) / h, 0.0)
    return np.asarray(np.clip(shift, -_MAX_RAMP_SHIFT_PX, _MAX_RAMP_SHIFT_PX), dtype=np.float64)


# --- the fit ---------------------------------------------------------------------------------------------------------


def _check_inputs(cameras: Sequence[Camera], images: Sequence[NDArray[np.uint8]], q_eb_nominal: NDArray[np.float64],
                  p_e_nominal_m: NDArray[np.float64]) -> tuple[list[U8Array], FloatArray, FloatArray]:
    if len(cameras) == 0:
        raise RegistrationError("model registration: no cameras given")
    if len(images) != len(cameras):
        raise RegistrationError(f"model registration: expected one image per camera ({len(cameras)}), got "
                                f"{len(images)}")
    out: list[U8Array] = []
    for cam, im in zip(cameras, images, strict=True):
        a = np.asarray(im)
        if a.ndim != 2 or a.shape != (cam.height, cam.width) or a.dtype != np.uint8:
            raise RegistrationError(
                f"model registration: camera {cam.name!r} image is {a.dtype} of shape {a.shape}, expected uint8 "
                f"grey ({cam.height}, {cam.width}) (the camera's height × width)")
        out.append(np.ascontiguousarray(a))
    q = np.asarray(q_eb_nominal, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
        raise RegistrationError(f"model registration: q_eb_nominal must be a finite unit quaternion (4,) "
                                f"[w, x, y, z], got {q.tolist()}")
    p = np.asarray(p_e_nominal_m, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise RegistrationError(f"model registration: p_e_nominal_m must be 3 finite numbers (m), got {p.tolist()}")
    return out, matrix_from_quaternion(quaternion_normalize(q)), p.copy()


def _coarse_fit(cameras: Sequence[Camera], edges: _Edges, levels: Sequence[_ChamferLevel], R: FloatArray,
                p: FloatArray, s: RegistrationSettings) -> tuple[FloatArray, FloatArray]:
    """Directional-chamfer refinement of the pose on one pyramid level (all views)."""
    scale = 2.0 ** -levels[0].level
    step = s.sample_step_px / scale
    for _ in range(s.coarse_iterations):
        samples = [_silhouette_samples(cam, edges, R, p, step) for cam in cameras]
        bins = [_orientation_bin(sm.normal, s.orientation_bins) for sm in samples]
        if sum(len(sm.X_b) for sm in samples) < 6:
            return R, p
        R0, p0 = R, p

        def fun(x: FloatArray, R0: FloatArray = R0, p0: FloatArray = p0, samples: list[_Samples] = samples,
                bins: list[NDArray[np.int64]] = bins) -> FloatArray:
            Rx, px = _apply(R0, p0, x)
            out = []
            for cam, sm, b, lv in zip(cameras, samples, bins, levels, strict=True):
                uv, _, _ = _project(cam, sm.X_b, Rx, px, with_jacobian=False)
                val, _ = _bilinear(lv.dt, b, uv * scale)
                out.append(val)
            return np.concatenate(out)

        def jac(x: FloatArray, R0: FloatArray = R0, p0: FloatArray = p0, samples: list[_Samples] = samples,
                bins: list[NDArray[np.int64]] = bins) -> FloatArray:
            Rx, px = _apply(R0, p0, x)
            out = []
            for cam, sm, b, lv in zip(cameras, samples, bins, levels, strict=True):
                uv, J, _ = _project(cam, sm.X_b, Rx, px, with_jacobian=True)
                assert J is not None
                _, g = _bilinear(lv.dt, b, uv * scale)
                # perturbation about the current x: exp(x + dx) ≈ exp(dx) exp(x) to first order at small x
                out.append(np.einsum("ni,nij->nj", g * scale, J))
            return np.concatenate(out)

        sol = least_squares(fun, np.zeros(6), jac=jac, loss="soft_l1", f_scale=s.chamfer_scale_px,
                            x_scale=np.full(6, 1e-2), max_nfev=30, method="trf")
        R, p = _apply(R0, p0, np.asarray(sol.x, dtype=np.float64))
        moved_px = (np.linalg.norm(sol.x[:3]) * 0.5 + np.linalg.norm(sol.x[3:])) * 1e3 * scale
        if moved_px < 0.2:
            break
    return R, p


@dataclass(frozen=True)
class _FineResult:
    R: FloatArray
    p: FloatArray
    residual: list[FloatArray]  # per view (N_v,) signed distances at the solution (px), NaN where no edge
    jacobian: list[FloatArray]  # per view (N_v, 6 + V): pose, then the views' outline offsets
    samples: list[_Samples]
    settled: bool
    last_step_deg: float
    last_step_m: float
    offset_px: FloatArray  # (V,) outline offset per view (pixels)


def _fine_fit(cameras: Sequence[Camera], edges: _Edges, views: Sequence[_FineView], R: FloatArray, p: FloatArray,
              s: RegistrationSettings) -> _FineResult:
    settled = False
    step_deg = step_m = float("inf")
    nv = len(cameras)
    # per-view outline offset (pixels, + = the image outline lies inside the mesh's): the edge detector's bias
    # from blur, anti-aliasing and the shading of surfaces seen edge-on — a nuisance parameter of the fit
    offset_px = np.zeros(nv)
    samples: list[_Samples] = []
    targets: list[FloatArray] = []
    found: list[BoolArray] = []
    occluding = False
    for it in range(s.fine_iterations):
        # the search narrows as the pose converges (a wide window lets associations flip between neighbours)
        search = max(_MIN_SEARCH_PX, s.search_px / 2.0**it)
        # occluding contours join once the outer silhouette has settled (or half-way), with the narrow search:
        # their edges are model against model, and from afar they would latch onto painted lines
        if not occluding and (settled or it >= s.fine_iterations // 2):
            occluding, settled = True, False
        if occluding:
            search = _MIN_SEARCH_PX
        samples = [_silhouette_samples(cam, edges, R, p, s.sample_step_px, occluding=occluding) for cam in cameras]
        targets, found = [], []
        for view, sm in zip(views, samples, strict=True):
            off, ok = _find_edges(view, sm.uv_px, sm.normal, search, s)
            targets.append(sm.uv_px + off[:, None] * sm.normal)
            found.append(ok)
        if sum(int(f.sum()) for f in found) < 6:
            break
        R0, p0 = R, p

        def fun(x: FloatArray, R0: FloatArray = R0, p0: FloatArray = p0, samples: list[_Samples] = samples,
                targets: list[FloatArray] = targets, found: list[BoolArray] = found) -> FloatArray:
            Rx, px = _apply(R0, p0, x[:6])
            out = []
            for v, (cam, sm, tg, ok) in enumerate(zip(cameras, samples, targets, found, strict=True)):
                uv, _, _ = _project(cam, sm.X_b[ok], Rx, px, with_jacobian=False)
                out.append(np.einsum("ni,ni->n", uv - tg[ok], sm.normal[ok]) + x[6 + v])
            return np.concatenate(out)

        def jac(x: FloatArray, R0: FloatArray = R0, p0: FloatArray = p0, samples: list[_Samples] = samples,
                found: list[BoolArray] = found) -> FloatArray:
            Rx, px = _apply(R0, p0, x[:6])
            out = []
            for v, (cam, sm, ok) in enumerate(zip(cameras, samples, found, strict=True)):
                _, J, _ = _project(cam, sm.X_b[ok], Rx, px, with_jacobian=True)
                assert J is not None
                Jv = np.zeros((int(ok.sum()), 6 + nv))
                Jv[:, :6] = np.einsum("ni,nij->nj", sm.normal[ok], J)
                Jv[:, 6 + v] = 1.0
                out.append(Jv)
            return np.concatenate(out)

        x0 = np.concatenate([np.zeros(6), offset_px])
        sol = least_squares(fun, x0, jac=jac, loss="huber", f_scale=s.huber_px,
                            x_scale=np.concatenate([np.full(6, 1e-3), np.full(nv, 0.1)]), max_nfev=30, method="trf")
        x = np.asarray(sol.x, dtype=np.float64)
        offset_px = x[6:].copy()
        R, p = _apply(R0, p0, x[:6])
        step_deg = math.degrees(float(np.linalg.norm(x[:3])))
        step_m = float(np.linalg.norm(x[3:6]))
        if step_deg < s.settle_deg and step_m < s.settle_m:
            settled = True
            if occluding:
                break
    residual: list[FloatArray] = []
    jacobian: list[FloatArray] = []
    for v, (cam, sm, tg, ok) in enumerate(zip(cameras, samples, targets, found, strict=True)):
        uv, J, _ = _project(cam, sm.X_b, R, p, with_jacobian=True)
        assert J is not None
        r = np.einsum("ni,ni->n", uv - tg, sm.normal) + offset_px[v]
        residual.append(np.where(ok, r, np.nan))
        Jv = np.zeros((len(r), 6 + nv))
        Jv[:, :6] = np.einsum("ni,nij->nj", sm.normal, J)
        Jv[:, 6 + v] = 1.0
        jacobian.append(Jv)
    return _FineResult(R, p, residual, jacobian, samples, settled, step_deg, step_m, offset_px)


_SHADING_BINS = 8
"""The outline's samples fall into this many groups per view by the direction of their outward normal (over
360°) and by outer / occluding contour: the shading bias of the edges is shared within a group."""
_MIN_GROUP = 10
"""Groups with fewer inlier samples do not enter the estimate of the shared bias's variance."""


def _covariance(cameras: Sequence[Camera], fine: _FineResult, s: RegistrationSettings) -> FloatArray | None:
    """Parameter covariance (6, 6) (δ earth rad, δp m), or None: per parameter the larger of

    * the residual-scaled Gauss–Newton covariance plus a **shared edge bias**: the shading of the surfaces
      seen edge-on shifts the edges of one side of the outline alike (the light falls on one flank), so
      samples of one view whose outward normals point the same way (``_SHADING_BINS`` directions, outer and
      occluding contours apart) share a random offset; its variance is the between-group variance of the
      groups' mean residuals, and it enters as ``H⁻¹ (Σ_g σ_b² a_g a_gᵀ) H⁻¹`` with ``a_g = Σ_{i∈g} J_i``;
    * the cluster-robust (sandwich) covariance over ``cluster_px`` image cells;

    returned with the correlations of the first, scaled to those variances."""
    Js, rs, cl, grp = [], [], [], []
    for vi, (sm, r, J) in enumerate(zip(fine.samples, fine.residual, fine.jacobian, strict=True)):
        inl = np.isfinite(r) & (np.abs(np.nan_to_num(r, nan=1e9)) <= s.inlier_px)
        Js.append(J[inl])
        rs.append(r[inl])
        cell = np.floor(sm.uv_px[inl] / s.cluster_px).astype(np.int64)
        cl.append((cell[:, 0] * 100_003 + cell[:, 1]) * len(cameras) + vi)
        ang = np.mod(np.arctan2(sm.normal[inl, 1], sm.normal[inl, 0]), 2 * np.pi)
        b = np.minimum((ang / (2 * np.pi / _SHADING_BINS)).astype(np.int64), _SHADING_BINS - 1)
        grp.append((vi * 2 + (~sm.outer[inl]).astype(np.int64)) * _SHADING_BINS + b)
    J_all = np.concatenate(Js)
    r_all = np.concatenate(rs)
    n = len(r_all)
    if n <= 12:
        return None
    k = J_all.shape[1]
    H = J_all.T @ J_all
    try:
        H_inv = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None
    s2 = float(r_all @ r_all) / (n - k)
    C_gn = s2 * H_inv
    # the shared edge bias: between-group variance of the mean residuals (each mean's own noise s²/n_g removed)
    g_all = np.concatenate(grp)
    A, var_b = [], []
    for g in np.unique(g_all):
        sel = g_all == g
        n_g = int(sel.sum())
        if n_g >= _MIN_GROUP:
            var_b.append(float(np.mean(r_all[sel])) ** 2 - s2 / n_g)
            A.append(J_all[sel].sum(axis=0))
    sigma_b2 = max(float(np.mean(var_b)), 0.0) if var_b else 0.0
    C_re = C_gn
    if A:
        Am = np.asarray(A)
        C_re = C_gn + sigma_b2 * (H_inv @ (Am.T @ Am) @ H_inv)
    C = _widened(C_re, _cluster_sandwich(J_all, r_all, np.concatenate(cl), H_inv))
    return np.asarray(C[:6, :6], dtype=np.float64)


def _cluster_sandwich(J: FloatArray, r: FloatArray, clusters: NDArray[np.int64],
                      H_inv: NDArray[np.floating[Any]]) -> FloatArray | None:
    """Cluster-robust (sandwich) covariance of a least-squares fit with Jacobian J (n, k), residuals r (n,) and
    (JᵀJ)⁻¹ ``H_inv``, the rows grouped by the labels ``clusters`` (n,): ``H⁻¹ (Σ_g s_g s_gᵀ) H⁻¹ · g/(g−1)`` with
    ``s_g`` the sum of the group's ``J_i r_i``. None with fewer than two groups."""
    _, ids = np.unique(clusters, return_inverse=True)
    ng = int(ids.max()) + 1
    if ng < 2:
        return None
    S = np.zeros((ng, J.shape[1]))
    np.add.at(S, ids.reshape(-1), J * r[:, None])
    return np.asarray(H_inv @ (S.T @ S) @ H_inv * (ng / (ng - 1.0)), dtype=np.float64)


def _widened(C: NDArray[np.floating[Any]], C_other: FloatArray | None) -> FloatArray:
    """``C`` with each parameter's 1σ raised to ``C_other``'s where that is larger, keeping ``C``'s
    correlations (``C`` itself if there is no ``C_other``)."""
    if C_other is None:
        return np.asarray(C, dtype=np.float64)
    d_c = np.sqrt(np.diag(C))
    d = np.maximum(d_c, np.sqrt(np.diag(C_other)))
    return np.asarray(C / np.outer(d_c, d_c) * np.outer(d, d), dtype=np.float64)


# --- photometric stage: textured patches against the model's predicted appearance ----------------------------------

AppearancePredictor = Callable[[FloatArray, FloatArray], Sequence[NDArray[np.uint8]]]
"""``predict(R_eb (3, 3), p_e_m (3,))`` → per camera (H, W) uint8: the model's albedo (texture or vertex albedo,
unlit) as each camera sees it at that pose, background 0."""

_PATCH_MAX_SHIFT_PX = 3.0
"""A patch found farther than this from its predicted position did not find itself."""
_PATCH_SMOOTH_COS = math.cos(math.radians(30.0))
_PATCH_PLANE_M = 0.003
"""A patch's corners must hit faces within 30° of its centre's and within this (m) of the centre's tangent plane:
no occluding edge or crease inside the patch (its sides would be lit differently)."""
_MIN_PATCHES = 20
"""Fewer textured patches on smooth surface in a view: the photometric stage does not run."""
_PHOTO_RELAX = 0.7
"""Fraction of each photometric step after the first that is applied."""
_PHOTO_HUBER_PX = 0.1
"""Huber scale of the patch reprojection residuals (pixels)."""


@contextmanager
def rendered_appearance(model: AircraftModel, cameras: Sequence[Camera]) -> Iterator[AppearancePredictor]:
    """The model's appearance predicted by rendering its texture unlit (ambient 1, no key or fill light, no
    noise, no background) through the cameras (:class:`vision.sim.render.Renderer`: OpenGL, the texture
    integrated over each pixel). Raises :class:`vision.sim.render.RenderError` without an OpenGL context."""
    from fusion.conventions import quaternion_from_matrix as _q
    from vision.sim.render import Renderer, RenderSettings

    settings = RenderSettings(read_noise_dn=0.0, shot_noise_gain=0.0, ambient=1.0, key_light=0.0, fill_light=0.0,
                              background="none")
    with Renderer(model, cameras, settings) as r:
        yield lambda R_eb, p_e_m: r.render(_q(R_eb), p_e_m, seed=0)


@dataclass(frozen=True)
class _PhotoResult:
    R: FloatArray
    p: FloatArray
    cov: FloatArray | None  # (6, 6) δ earth rad, δp m
    rms_px: tuple[float, ...]
    n_patches: tuple[int, ...]
    fraction: tuple[float, ...]
    settled: bool
    last_step_deg: float
    last_step_m: float
    problem: str  # "" = fitted


def _patch_half(cam: Camera, s: RegistrationSettings) -> int:
    """Patch half-size (pixels) in ``cam``: ``patch_half_px`` at 1024 px image height, scaled, at least 3."""
    return max(3, round(s.patch_half_px * cam.height / 1024))


def _patch_centres(cam: Camera, synth: NDArray[np.uint8], tri_e: FloatArray, half: int,
                   s: RegistrationSettings) -> FloatArray:
    """Integer pixels (N, 2) of the strongest corners of the predicted appearance, at least a patch inside the
    model's silhouette."""
    mask = mesh_mask(cam, tri_e)
    k = 2 * half + 5
    inner = cv2.erode(mask, np.ones((k, k), np.uint8))
    corners = cv2.goodFeaturesToTrack(synth, maxCorners=s.max_patches_per_view, qualityLevel=s.patch_quality,
                                      minDistance=half + 1, mask=inner)
    if corners is None:
        return np.zeros((0, 2))
    return np.rint(np.asarray(corners, dtype=np.float64).reshape(-1, 2))


def _patch_points(cam: Camera, centres: FloatArray, tri_e: FloatArray, half: int) -> tuple[FloatArray, BoolArray]:
    """Earth points (N, 3) the patch centres see, and whether each patch lies on one smooth surface (N,)."""
    n = len(centres)
    offs = np.array([[0, 0], [-half, -half], [half, -half], [-half, half], [half, half]], dtype=np.float64)
    pts = (centres[:, None, :] + offs[None]).reshape(-1, 2)
    tri_uv = project_pinhole(cam, tri_e.reshape(-1, 3)).reshape(-1, 3, 2)
    hit, face = cast_pixels(cam, pts, tri_e, tri_uv)
    hit, face = hit.reshape(n, 5, 3), face.reshape(n, 5)
    nf = np.cross(tri_e[:, 1] - tri_e[:, 0], tri_e[:, 2] - tri_e[:, 0])
    nf /= np.maximum(np.linalg.norm(nf, axis=1, keepdims=True), 1e-15)
    ok = np.all(face >= 0, axis=1)
    fc = np.where(ok[:, None], face, 0)
    n0 = nf[fc[:, 0]]
    ok &= np.all(np.abs(np.einsum("nkj,nj->nk", nf[fc], n0)) >= _PATCH_SMOOTH_COS, axis=1)
    dist = np.einsum("nkj,nj->nk", np.nan_to_num(hit - hit[:, :1], nan=1.0), n0)
    ok &= np.all(np.abs(dist) < _PATCH_PLANE_M, axis=1)
    return hit[:, 0], ok


def _photo_covariance(J: FloatArray, r: FloatArray, cells: NDArray[np.int64], view: NDArray[np.int64],
                      bias_px: float) -> FloatArray | None:
    """Covariance (6, 6) of the photometric stage from its Jacobian (2N, 6) and residuals (2N,) (u, v per patch):
    per parameter the larger of the residual-scaled Gauss–Newton and the cluster-robust (sandwich, over ``cells``
    (N,) of the patches) covariance, with the former's correlations; plus a **shared shift** of all patches of
    one view (``view`` (N,)) along u and along v, of 1σ ``bias_px``: ``H⁻¹ (Σ b² a aᵀ) H⁻¹``, ``a`` the sum of
    that view's u (or v) Jacobian rows."""
    n = len(r)
    if n <= 12:
        return None
    H = J.T @ J
    try:
        H_inv = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None
    C_gn = float(r @ r) / (n - 6) * H_inv
    C = _widened(C_gn, _cluster_sandwich(J, r, np.repeat(cells, 2), H_inv))
    rows_view = np.repeat(view, 2)
    rows_axis = np.tile(np.array([0, 1]), len(view))
    A = np.array([J[(rows_view == v) & (rows_axis == ax)].sum(axis=0) for v in np.unique(view) for ax in (0, 1)])
    C = C + bias_px**2 * (H_inv @ (A.T @ A) @ H_inv)
    return np.asarray(C, dtype=np.float64)


def _photometric_fit(cameras: Sequence[Camera], model: AircraftModel, images: Sequence[U8Array],
                     predict: AppearancePredictor, R: FloatArray, p: FloatArray,
                     s: RegistrationSettings) -> _PhotoResult:
    """Refine the pose by aligning textured patches of the predicted appearance to the images (module docstring,
    stage 6)."""
    from vision.estimators.surface.align import align_templates, sample_templates, template_products

    halves = [_patch_half(cam, s) for cam in cameras]
    V, F = model.vertices_b_m, np.asarray(model.faces, dtype=np.int64)
    imgs = [np.asarray(im, dtype=np.float32) for im in images]
    nv = len(cameras)
    centres: list[FloatArray] = []
    settled = False
    step_deg = step_m = float("inf")
    X_b: list[FloatArray] = [np.zeros((0, 3))] * nv
    found: list[FloatArray] = [np.zeros((0, 2))] * nv
    cells: list[NDArray[np.int64]] = [np.zeros(0, dtype=np.int64)] * nv
    weights: list[FloatArray] = [np.zeros((0, 2, 2))] * nv
    counts: list[int] = [0] * nv
    fraction: list[float] = [0.0] * nv

    def fail(problem: str) -> _PhotoResult:
        return _PhotoResult(R, p, None, (), tuple(counts), tuple(fraction), False, step_deg, step_m, problem)

    for it in range(s.photometric_iterations):
        synth = predict(R, p)
        tri_e = V[F] @ R.T + p
        if it == 0:
            centres = [_patch_centres(cam, np.asarray(im, dtype=np.uint8), tri_e, h, s)
                       for cam, im, h in zip(cameras, synth, halves, strict=True)]
        for v, (cam, sy, img) in enumerate(zip(cameras, synth, imgs, strict=True)):
            half = halves[v]
            X_e, smooth = _patch_points(cam, centres[v], tri_e, half)
            c = centres[v][smooth]
            if len(c) < _MIN_PATCHES:
                counts[v], fraction[v] = 0, 0.0
                return fail(f"{cam.name}: {len(c)} textured patches in the predicted appearance")
            tmpl, grad = sample_templates(np.asarray(sy, dtype=np.float32), c, half)
            eye = np.broadcast_to(np.eye(2), (len(c), 2, 2)).copy()
            pos, ncc = align_templates(img, c, eye, tmpl.astype(np.float32), grad.astype(np.float32), half, 30)
            good = (ncc >= s.min_ncc) & (np.linalg.norm(pos - c, axis=1) < _PATCH_MAX_SHIFT_PX)
            counts[v], fraction[v] = int(good.sum()), float(good.mean())
            if fraction[v] < s.min_patch_fraction:
                return fail(f"{cam.name}: {100 * fraction[v]:.0f} % of {len(c)} patches match the predicted "
                            f"appearance (< {100 * s.min_patch_fraction:.0f} %)")
            X_b[v] = (X_e[smooth][good] - p) @ R
            found[v] = pos[good]
            # each patch's residual weighted by its alignment's information (the 2 × 2 Gauss–Newton matrix of its
            # gradients off the photometric span, normalised to the median patch): a patch along one painted line
            # locates it across the line only
            _, gram = template_products(tmpl[good].astype(np.float32), grad[good].astype(np.float32), half)
            Hp = np.stack([np.stack([gram[:, 0], gram[:, 1]], -1), np.stack([gram[:, 1], gram[:, 2]], -1)], -2)
            Hp /= max(float(np.median(gram[:, 0] + gram[:, 2])) / 2.0, 1e-12)
            Hp += 1e-6 * np.eye(2)
            weights[v] = np.transpose(np.linalg.cholesky(Hp), (0, 2, 1))  # whitened residual Lᵀ r, H = L Lᵀ
            cell = np.floor(c[good] / s.photometric_cluster_px).astype(np.int64)
            cells[v] = (cell[:, 0] * 100_003 + cell[:, 1]) * nv + v
        R0, p0 = R, p

        def fun(x: FloatArray, R0: FloatArray = R0, p0: FloatArray = p0) -> FloatArray:
            Rx, px = _apply(R0, p0, x)
            return np.concatenate([np.einsum("nij,nj->ni", weights[v], _project(cam, X_b[v], Rx, px,
                                                                                with_jacobian=False)[0] - found[v])
                                   .ravel() for v, cam in enumerate(cameras)])

        def jac(x: FloatArray, R0: FloatArray = R0, p0: FloatArray = p0) -> FloatArray:
            Rx, px = _apply(R0, p0, x)
            out = []
            for v, cam in enumerate(cameras):
                J = _project(cam, X_b[v], Rx, px, with_jacobian=True)[1]
                assert J is not None
                out.append(np.einsum("nij,njk->nik", weights[v], J).reshape(-1, 6))
            return np.concatenate(out)

        sol = least_squares(fun, np.zeros(6), jac=jac, loss="huber", f_scale=_PHOTO_HUBER_PX,
                            x_scale=np.full(6, 1e-4), max_nfev=50, method="trf")
        x = np.asarray(sol.x, dtype=np.float64)
        if it > 0:
            # re-rendered at the new pose, the patches' shifts overshoot (the steps alternate in sign, each about
            # half the last): damped, the iteration settles in a few renders
            x = _PHOTO_RELAX * x
        R, p = _apply(R0, p0, x)
        step_deg = math.degrees(float(np.linalg.norm(x[:3])))
        step_m = float(np.linalg.norm(x[3:]))
        if step_deg < s.photometric_settle_deg and step_m < s.photometric_settle_m:
            settled = True
            break
    r_all, J_all, rms = [], [], []
    for v, cam in enumerate(cameras):
        uv, J, _ = _project(cam, X_b[v], R, p, with_jacobian=True)
        assert J is not None
        r = np.einsum("nij,nj->ni", weights[v], uv - found[v])
        J = np.einsum("nij,njk->nik", weights[v], J)
        inl = np.linalg.norm(r, axis=1) <= 10 * _PHOTO_HUBER_PX
        rms.append(float(np.sqrt(np.mean(np.sum(r[inl] ** 2, axis=1)))) if np.any(inl) else float("nan"))
        r_all.append(r[inl].ravel())
        J_all.append(J[inl].reshape(-1, 6))
        cells[v] = cells[v][inl]
    view_ids = np.concatenate([np.full(len(c_), v, dtype=np.int64) for v, c_ in enumerate(cells)])
    cov = _photo_covariance(np.concatenate(J_all), np.concatenate(r_all), np.concatenate(cells), view_ids,
                            s.patch_bias_px)
    return _PhotoResult(R, p, cov, tuple(rms), tuple(counts), tuple(fraction), settled, step_deg, step_m, "")


def register_model(
    cameras: Sequence[Camera],
    model: AircraftModel,
    images: Sequence[NDArray[np.uint8]],
    q_eb_nominal: NDArray[np.float64],
    p_e_nominal_m: NDArray[np.float64],
    settings: RegistrationSettings | None = None,
    appearance: AppearancePredictor | None = None,
) -> Registration:
    """Refine the model's pose in one frame pair from a nominal pose a few degrees and millimetres off.

    Args:
        cameras: the calibrated cameras (earth NED → OpenCV), one per image.
        model: the mesh in body FRD metres; its texture (or vertex albedo) only in the photometric stage.
        images: (H, W) uint8 grey per camera, of the camera's size, showing the model at the pose sought.
        q_eb_nominal: (4,) [w, x, y, z] body → earth, the nominal attitude.
        p_e_nominal_m: (3,) earth NED (m), the nominal position of the model's body origin.
        settings: :class:`RegistrationSettings` (defaults if None).
        appearance: the photometric stage's appearance prediction (default: :func:`rendered_appearance` of
            ``model``, opened for this call).

    Returns:
        The :class:`Registration`; ``converged=False`` (with the reason) when the fit is not trustworthy.

    Raises:
        RegistrationError: unusable input (see the module docstring).
    """
    s = settings if settings is not None else RegistrationSettings()
    imgs, R_nom, p_nom = _check_inputs(cameras, images, q_eb_nominal, p_e_nominal_m)
    edges = _mesh_edges(model)
    start = [_silhouette_samples(cam, edges, R_nom, p_nom, s.sample_step_px) for cam in cameras]
    if all(len(sm.X_b) < _MIN_SAMPLES_PER_VIEW for sm in start):
        raise RegistrationError(
            f"model registration: at the nominal pose the model's outline is in no camera's view "
            f"({', '.join(f'{c.name}: {len(sm.X_b)} samples' for c, sm in zip(cameras, start, strict=True))}); "
            "check the cameras and the nominal pose")
    R, p = R_nom, p_nom
    for level in s.coarse_levels:
        R, p = _coarse_fit(cameras, edges, [_chamfer_level(im, level, s) for im in imgs], R, p, s)
    fine = _fine_fit(cameras, edges, [_fine_view(im, s) for im in imgs], R, p, s)
    R, p = fine.R, fine.p

    q = quaternion_from_matrix(R)
    rms, frac, counts = [], [], []
    for r, sm in zip(fine.residual, fine.samples, strict=True):
        inl = np.isfinite(r) & (np.abs(np.nan_to_num(r, nan=1e9)) <= s.inlier_px)
        n_outer = int(sm.outer.sum())
        counts.append(n_outer)
        # the outer silhouette must match; occluding contours inside it may lack contrast (same paint both sides)
        frac.append(float((inl & sm.outer).sum()) / max(n_outer, 1))
        rms.append(float(np.sqrt(np.mean(r[inl] ** 2))) if np.any(inl) else float("nan"))
    C = _covariance(cameras, fine, s)
    if C is not None:
        C_rot_b = R.T @ C[:3, :3] @ R  # δ_body = R_ebᵀ δ_earth
        sig_rot = np.degrees(np.sqrt(np.maximum(np.diag(C_rot_b), 0.0)))
        sig_pos = np.sqrt(np.maximum(np.diag(C[3:, 3:]), 0.0))
    else:
        sig_rot = np.full(3, np.inf)
        sig_pos = np.full(3, np.inf)
    moved_deg = math.degrees(float(np.linalg.norm(cv2.Rodrigues(R @ R_nom.T)[0])))
    moved_m = float(np.linalg.norm(p - p_nom))

    problems: list[str] = []
    for cam, n_v, f_v, r_v in zip(cameras, counts, frac, rms, strict=True):
        if n_v < _MIN_SAMPLES_PER_VIEW:
            problems.append(f"{cam.name}: only {n_v} silhouette samples in view")
        elif f_v < s.min_inlier_fraction:
            problems.append(f"{cam.name}: {100 * f_v:.0f} % of the outline matches an image edge "
                            f"(< {100 * s.min_inlier_fraction:.0f} %)")
        elif not r_v <= s.max_rms_px:
            problems.append(f"{cam.name}: residual RMS {r_v:.2f} px > {s.max_rms_px:g} px")
    if moved_deg > s.max_correction_deg or moved_m > s.max_correction_m:
        problems.append(f"the fit moved {moved_deg:.2f}° / {1e3 * moved_m:.1f} mm from the nominal pose (more than "
                        f"{s.max_correction_deg:g}° / {1e3 * s.max_correction_m:g} mm)")
    if not fine.settled:
        problems.append(f"the fine alignment did not settle in {s.fine_iterations} iterations (last step "
                        f"{fine.last_step_deg:.4f}° / {1e3 * fine.last_step_m:.3f} mm)")
    if C is None:
        problems.append("too few matched outline samples for a covariance")
    views = ", ".join(f"{cam.name} {r_v:.2f} px ({100 * f_v:.0f} % of {n_v})"
                      for cam, n_v, f_v, r_v in zip(cameras, counts, frac, rms, strict=True))
    method = "outline"
    patch_rms: tuple[float, ...] = ()
    n_patches: tuple[int, ...] = ()
    photo_note = ""
    if problems:
        message = ("not converged (is the nominal pose within a few degrees and centimetres, and does every "
                   f"image show the model?): {'; '.join(problems)}. Outline residuals: {views}")
    else:
        outline = (f"outline stage moved {moved_deg:.3f}° / {1e3 * moved_m:.2f} mm from the nominal pose, 1σ "
                   f"{', '.join(f'{v:.4f}' for v in sig_rot)}° / {', '.join(f'{1e3 * v:.3f}' for v in sig_pos)} mm, "
                   f"residuals {views}")
        if s.photometric:
            photo = _photometric_stage(cameras, model, imgs, R, p, sig_rot, sig_pos, s, appearance)
            if isinstance(photo, str):
                photo_note = f"; photometric stage not used ({photo}): the outline pose is kept"
            else:
                method = "photometric"
                R, p, sig_rot, sig_pos, patch_rms, n_patches, photo_note = photo
                q = quaternion_from_matrix(R)
        sig_txt = (f"1σ {', '.join(f'{v:.4f}' for v in sig_rot)}° (body x, y, z), "
                   f"{', '.join(f'{1e3 * v:.3f}' for v in sig_pos)} mm (N, E, D)")
        message = f"converged ({method}): {sig_txt}; {outline}{photo_note}"
    return Registration(
        q_eb=q, p_e_m=np.asarray(p, dtype=np.float64), sigma_rot_deg=np.asarray(sig_rot, dtype=np.float64),
        sigma_pos_m=np.asarray(sig_pos, dtype=np.float64), residual_px=tuple(rms), converged=not problems,
        message=message, n_samples=tuple(counts), inlier_fraction=tuple(frac), method=method,
        patch_residual_px=patch_rms, n_patches=n_patches,
    )


def _photometric_stage(cameras: Sequence[Camera], model: AircraftModel, imgs: Sequence[U8Array], R: FloatArray,
                       p: FloatArray, sig_rot_deg: FloatArray, sig_pos_m: FloatArray, s: RegistrationSettings,
                       appearance: AppearancePredictor | None
                       ) -> str | tuple[FloatArray, FloatArray, FloatArray, FloatArray, tuple[float, ...],
                                        tuple[int, ...], str]:
    """The photometric stage from the outline pose: its (R, p, 1σ rotation deg, 1σ position m, patch RMS per
    view, patches per view, note), or why it is not used (a string)."""
    if model.texture is None and model.vertex_albedo is None:
        return "the model has no texture or vertex albedo"
    if appearance is None:
        from vision.sim.render import RenderError

        try:
            with rendered_appearance(model, cameras) as predict:
                return _photometric_stage(cameras, model, imgs, R, p, sig_rot_deg, sig_pos_m, s, predict)
        except RenderError as exc:
            return f"cannot render the appearance model: {exc}"
    ph = _photometric_fit(cameras, model, imgs, appearance, R, p, s)
    if ph.problem:
        return ph.problem
    problems = []
    if not ph.settled:
        problems.append(f"did not settle in {s.photometric_iterations} renders (last step {ph.last_step_deg:.4f}° / "
                        f"{1e3 * ph.last_step_m:.4f} mm)")
    for cam, r_v in zip(cameras, ph.rms_px, strict=True):
        if not r_v <= s.max_patch_rms_px:
            problems.append(f"{cam.name}: patch residual RMS {r_v:.3f} px > {s.max_patch_rms_px:g} px")
    if ph.cov is None:
        problems.append("too few patches for a covariance")
    d_rot_b = np.degrees(cv2.Rodrigues(R.T @ ph.R)[0].reshape(3))  # right-multiplied: body axes
    d_pos = ph.p - p
    z = np.concatenate([np.abs(d_rot_b) / np.maximum(sig_rot_deg, 1e-12), np.abs(d_pos) / np.maximum(sig_pos_m,
                                                                                                      1e-15)])
    if not np.all(z <= s.photometric_gate_sigma):
        problems.append(f"it moved {', '.join(f'{v:+.4f}' for v in d_rot_b)}° / "
                        f"{', '.join(f'{1e3 * v:+.3f}' for v in d_pos)} mm from the outline pose, up to "
                        f"{float(z.max()):.1f} of its 1σ (> {s.photometric_gate_sigma:g})")
    patches = ", ".join(f"{cam.name} {r_v:.3f} px ({n_v} patches, {100 * f_v:.0f} % matched)"
                        for cam, r_v, n_v, f_v in zip(cameras, ph.rms_px, ph.n_patches, ph.fraction, strict=True))
    if problems:
        return f"{'; '.join(problems)}; patch residuals {patches}"
    assert ph.cov is not None
    C_rot_b = ph.R.T @ ph.cov[:3, :3] @ ph.R
    sig_r = np.degrees(np.sqrt(np.maximum(np.diag(C_rot_b), 0.0)))
    sig_p = np.sqrt(np.maximum(np.diag(ph.cov[3:, 3:]), 0.0))
    note = (f"; photometric stage moved {', '.join(f'{v:+.4f}' for v in d_rot_b)}° / "
            f"{', '.join(f'{1e3 * v:+.3f}' for v in d_pos)} mm from it, patch residuals {patches}")
    return ph.R, ph.p, sig_r, sig_p, ph.rms_px, ph.n_patches, note
