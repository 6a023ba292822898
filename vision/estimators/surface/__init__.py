"""The ``surface`` method: many natural-texture points on the model surface, anchored to their reference appearance,
fitted jointly in both cameras.

Per camera:

1. **Detection** (first frame, and later whenever too few points survive): Shi–Tomasi corners inside the
   model's silhouette (mesh rasterised at the current pose, eroded away from the outline), sub-pixel refined;
   their spacing and the outline margin scale with the model's size in the image (a smaller image still yields
   well-spread points).
   The rays of a 5 × 5 sub-grid of each corner's patch are cast onto the mesh at the current pose
   (Möller–Trumbore, faces binned in an 8-px grid): the centre hit gives the point's **body coordinates**,
   all 25 hits the surface under the patch. Patches that are not on one smooth surface facing the camera
   (a miss, a hit seen edge-on, hits off the quadratic through them: an outline or a crease) are rejected.
   The patch is stored as the point's **reference appearance** (with its gradients).
2. **Prediction**, every frame: constant angular and linear velocity. Points whose normal faces away, that
   leave the image, or that the mesh occludes (checked every ``occlusion_check_every`` frames) sit out.
3. **Re-anchoring**: each point is found by aligning its *reference* patch to the current image, warped by
   the surface itself — the projections of its 25 body points at the predicted pose, fitted by a quadratic
   warp and carried through the lens (a tangent-plane affine warp biases oblique, curved patches by ~0.1 px)
   — inverse-compositional Gauss–Newton on translation with gain, offset and a linear intensity ramp
   (shading across a curved patch changes with attitude). The track cannot drift from the reference
   appearance; a patch that no longer matches (low NCC, large correction) is not used. KLT (pyramidal, with
   a forward–backward check) moves the points first only when too few align from the prediction.
4. **Pose**: robust joint reprojection fit over both cameras (:func:`vision.estimators.posefit.fit_pose`),
   warm-started at the prediction; gross outliers dropped and refitted. When the fit moved from the prediction,
   the patches are warped again at the fitted pose, re-aligned from where they were found and the pose refitted
   (a warp at the prediction, which misses the angular acceleration, biases where a patch aligns).
5. **1σ**: the larger of the fit covariance and its cluster-robust (sandwich) version over 10-cm surface
   regions (neighbouring points share shading/curvature errors), plus the **anchoring covariance**: points
   detected after the first frame inherit the pose error of the moment they were detected (their body
   coordinates came from that pose); each detection batch carries that covariance (in body axes) and passes
   on its share of the fit's information. Poor fits (high residual, high σ, too few points) are ``ok=False``,
   and so is a measurement that fails a self-check (:mod:`vision.estimators.surface.selfcheck`) or that only
   one camera supports while the last two-camera check failed (``one_view_unverified``).
6. **Re-acquisition** (loss of lock): a frame after a not-ok frame, a run of missing frames or a jump in time
   is *suspect*; if tracking from the prediction fails there (or needs the KLT fallback), the pose is found from
   that frame pair alone — SIFT descriptors matched (ratio test) to **keyframes** (the reference frame, and
   every well-tracked frame ≥ 30° from all others, each with its features' body points from a mesh ray cast at
   its pose), RANSAC PnP per view, the joint robust fit of every view's matches consistent with the best view's
   PnP pose — and the frame is tracked again from that pose: all points re-anchored to their reference
   appearance, no velocity, no KLT from before the loss; then again from each fit until a pass moves the
   attitude by at most its 1σ — a re-acquired pose that does not reproduce itself so (a PnP's mirrored
   solution can leave one pass 1–2° off) is withheld (``reacquire_unverified``). The next ``_SETTLE_FRAMES`` ok
   measurements carry the flag ``reacquired`` and a doubled 1σ; a failed attempt is flagged ``reacquire_failed``.
"""

from __future__ import annotations

from vision.estimators.surface.align import SurfaceWarp, align_templates, sample_templates
from vision.estimators.surface.estimator import SurfaceEstimator
from vision.estimators.surface.raycast import cast_pixels, mesh_mask
from vision.estimators.surface.reacquire import KeyframeStore

__all__ = [
    "KeyframeStore",
    "SurfaceEstimator",
    "SurfaceWarp",
    "align_templates",
    "cast_pixels",
    "mesh_mask",
    "sample_templates",
]
