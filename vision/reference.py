"""The rig's stored reference: what vision measures absolute attitude against, without any truth.

A lab knows the model's attitude at one moment (level on the sting, by inclinometer). A reference is
captured from one frame pair at that moment: the frame pair itself, the model's (registered) pose, the surface
points that the ``surface`` estimator finds there (body coordinates, reference pixels) and the re-acquisition
keyframe (SIFT descriptors with the body points under them). Every vision process, whenever it starts, anchors
its estimator to the reference (:func:`referenced_estimator`) and re-acquires the current pose against it, so
it reports absolute attitude from its first measurement on, whatever the model's attitude then.

Directory layout (``[reference] path`` of rig.toml)::

    reference.json         pose (q_eb, p_e_m), given attitude, registration, fingerprint of model and cameras
    <camera>.png           the reference image of each camera (8-bit grayscale)
    points_<camera>.npz    X_b_m (N, 3) body FRD m, px (N, 2) reference pixels
    keyframe_<camera>.npz  descriptors (K, 128) float32, X_b_m (K, 3) body FRD m

A reference records a fingerprint of the model mesh and the cameras it was captured with: loading it for
another model or other cameras is an error (recapture it), never a silently wrong attitude.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from fusion.conventions import euler_from_quaternion, matrix_from_quaternion
from fusion.errors import RigInputError
from vision.camera import Camera
from vision.estimators.base import ModelLike, VisionSettings
from vision.estimators.surface import SurfaceEstimator
from vision.estimators.surface.selfcheck import SelfCheckSettings

__all__ = [
    "REFERENCE_FILE",
    "RigReference",
    "capture_reference",
    "fingerprint",
    "load_reference",
    "referenced_estimator",
    "save_reference",
]

FloatArray = NDArray[np.float64]
REFERENCE_FILE: Final = "reference.json"
FORMAT_VERSION: Final = 1


def fingerprint(cameras: Sequence[Camera], model: ModelLike) -> dict[str, str]:
    """Short hashes of the model mesh (vertices, faces) and of the cameras (intrinsics, extrinsics)."""
    h_model = hashlib.sha256()
    h_model.update(np.ascontiguousarray(np.round(np.asarray(model.vertices_b_m, dtype=np.float64), 9)).tobytes())
    h_model.update(np.ascontiguousarray(np.asarray(model.faces, dtype=np.int64)).tobytes())
    h_cams = hashlib.sha256(json.dumps([c.to_dict() for c in cameras], sort_keys=True, default=str).encode())
    return {"model": h_model.hexdigest()[:16], "cameras": h_cams.hexdigest()[:16]}


@dataclass(frozen=True)
class RigReference:
    """A stored rig reference.

    Attributes:
        camera_names: the cameras, in view order.
        images: per camera the reference image (H, W) uint8.
        q_eb: (4,) the model's attitude at the reference, body → earth [w, x, y, z] (registered if
            ``registration`` says so, else as given).
        p_e_m: (3,) the centre of rotation at the reference, earth NED m.
        given_attitude_deg: (3,) roll, pitch, yaw (deg) as given at capture (e.g. by inclinometer).
        points: per camera (body points (N, 3) m, reference pixels (N, 2)).
        keyframe: per camera (SIFT descriptors (K, 128) float32, body points (K, 3) m).
        registration: what the model registration reported (``registered``, ``sigma_rot_deg``, ``sigma_pos_m``,
            ``residual_px``, ``message``), or ``{"registered": False, ...}`` if it was not run.
        fingerprint: :func:`fingerprint` of the model and cameras at capture.
        source: where the frame pair came from (free text).
    """

    camera_names: tuple[str, ...]
    images: tuple[NDArray[np.uint8], ...]
    q_eb: FloatArray
    p_e_m: FloatArray
    given_attitude_deg: FloatArray
    points: tuple[tuple[FloatArray, FloatArray], ...]
    keyframe: tuple[tuple[NDArray[np.float32], FloatArray], ...]
    registration: dict[str, Any] = field(default_factory=dict)
    fingerprint: dict[str, str] = field(default_factory=dict)
    source: str = ""

    @property
    def euler_deg(self) -> FloatArray:
        """(3,) roll, pitch, yaw (deg) of :attr:`q_eb`."""
        return np.degrees(euler_from_quaternion(self.q_eb))

    def pose_covariance_b(self) -> FloatArray | None:
        """(6, 6) covariance of the reference pose as registered — rotation (rad², body axes x, y, z), then
        position (m², body axes) — from the registration's 1σ (taken as uncorrelated); None if not registered."""
        reg = self.registration
        if not reg.get("registered"):
            return None
        try:
            sig_rot = np.radians(np.asarray(reg["sigma_rot_deg"], dtype=np.float64).reshape(3))
            sig_pos = np.asarray(reg["sigma_pos_m"], dtype=np.float64).reshape(3)
        except (KeyError, TypeError, ValueError) as exc:
            raise RigInputError(f"reference: registration sigma_rot_deg / sigma_pos_m must be 3 numbers each "
                                f"({exc})") from exc
        if not (np.all(np.isfinite(sig_rot)) and np.all(np.isfinite(sig_pos))):
            raise RigInputError(f"reference: registration 1σ not finite ({reg['sigma_rot_deg']}, "
                                f"{reg['sigma_pos_m']}): recapture the reference")
        R_eb = matrix_from_quaternion(self.q_eb)
        cov = np.zeros((6, 6))
        cov[:3, :3] = np.diag(sig_rot**2)
        cov[3:, 3:] = R_eb.T @ np.diag(sig_pos**2) @ R_eb  # NED → body axes
        return cov

    def check_against(self, cameras: Sequence[Camera], model: ModelLike, where: str) -> None:
        """Raise :class:`RigInputError` if this reference was captured for other cameras or another model."""
        names = tuple(c.name for c in cameras)
        if names != self.camera_names:
            raise RigInputError(f"{where}: reference cameras {self.camera_names} but the rig has {names}")
        for cam, img in zip(cameras, self.images, strict=True):
            if img.shape != (cam.height, cam.width):
                raise RigInputError(f"{where}: reference image {cam.name} is {img.shape[1]}×{img.shape[0]}, the "
                                    f"camera {cam.width}×{cam.height}: recapture the reference")
        now = fingerprint(cameras, model)
        for key in ("model", "cameras"):
            if self.fingerprint.get(key) not in (None, now[key]):
                raise RigInputError(f"{where}: the reference was captured with another {key} than the rig file's "
                                    f"(fingerprint {self.fingerprint.get(key)} ≠ {now[key]}): recapture it with "
                                    f"`rig reference capture`")


def _settings_at(settings: VisionSettings, q_eb: FloatArray, p_e_m: FloatArray) -> VisionSettings:
    e = np.degrees(euler_from_quaternion(q_eb))
    return replace(settings, reference_euler_deg=(float(e[0]), float(e[1]), float(e[2])),
                   reference_position_m=(float(p_e_m[0]), float(p_e_m[1]), float(p_e_m[2])))


def capture_reference(cameras: Sequence[Camera], model: ModelLike, images: Sequence[NDArray[np.uint8]],
                      q_eb: FloatArray, p_e_m: FloatArray, *, given_attitude_deg: FloatArray | None = None,
                      registration: dict[str, Any] | None = None, settings: VisionSettings | None = None,
                      source: str = "") -> RigReference:
    """The reference of the frame pair ``images`` (camera order, (H, W) uint8) with the model at attitude
    ``q_eb`` (4,) and centre ``p_e_m`` (3,) earth NED m: its surface points and keyframe as the ``surface``
    estimator finds them. A frame pair that does not fit the model at that pose is an error."""
    q = np.asarray(q_eb, dtype=np.float64)
    q = q / np.linalg.norm(q)
    p = np.asarray(p_e_m, dtype=np.float64).reshape(3)
    imgs = tuple(np.ascontiguousarray(im, dtype=np.uint8) for im in images)
    est = SurfaceEstimator(cameras, model, _settings_at(settings or VisionSettings(), q, p))
    est.start_from_reference(imgs)
    points, keyframe = est.reference_state()
    given = np.degrees(euler_from_quaternion(q)) if given_attitude_deg is None else np.asarray(given_attitude_deg)
    return RigReference(
        camera_names=tuple(c.name for c in cameras), images=imgs, q_eb=q, p_e_m=p,
        given_attitude_deg=np.asarray(given, dtype=np.float64), points=tuple(points), keyframe=tuple(keyframe),
        registration=dict(registration) if registration is not None else {"registered": False},
        fingerprint=fingerprint(cameras, model), source=source,
    )


def referenced_estimator(cameras: Sequence[Camera], model: ModelLike, reference: RigReference,
                         settings: VisionSettings | None = None,
                         self_check: SelfCheckSettings | None = None) -> SurfaceEstimator:
    """A ``surface`` estimator anchored to ``reference``: it re-acquires every frame pair it starts on against
    the reference and reports absolute attitude (no assumption about the pose in its first frame)."""
    est = SurfaceEstimator(cameras, model, _settings_at(settings or VisionSettings(), reference.q_eb,
                                                        reference.p_e_m), self_check=self_check)
    est.start_from_reference(reference.images, reference.keyframe, reference.pose_covariance_b())
    return est


def save_reference(reference: RigReference, directory: str | Path) -> Path:
    """Write ``reference`` into ``directory`` (created; existing reference files replaced). Returns the
    path of ``reference.json``."""
    import cv2

    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RigInputError(f"{d}: cannot create the reference directory: {exc}") from None
    for name, img, (X, px), (desc, X_k) in zip(reference.camera_names, reference.images, reference.points,
                                               reference.keyframe, strict=True):
        if not cv2.imwrite(str(d / f"{name}.png"), img):
            raise RigInputError(f"{d / f'{name}.png'}: cannot write the reference image")
        np.savez_compressed(d / f"points_{name}.npz", X_b_m=X, px=px)
        np.savez_compressed(d / f"keyframe_{name}.npz", descriptors=desc, X_b_m=X_k)
    meta = {
        "format": FORMAT_VERSION,
        "cameras": list(reference.camera_names),
        "q_eb": [float(x) for x in reference.q_eb],
        "p_e_m": [float(x) for x in reference.p_e_m],
        "euler_deg": [round(float(x), 9) for x in reference.euler_deg],
        "given_attitude_deg": [float(x) for x in reference.given_attitude_deg],
        "registration": reference.registration,
        "fingerprint": reference.fingerprint,
        "points": {n: len(X) for n, (X, _) in zip(reference.camera_names, reference.points, strict=True)},
        "keyframe_features": {n: len(d_) for n, (d_, _) in zip(reference.camera_names, reference.keyframe,
                                                               strict=True)},
        "source": reference.source,
    }
    path = d / REFERENCE_FILE
    path.write_text(json.dumps(meta, indent=2, default=_json_default) + "\n", encoding="utf-8")
    return path


def _json_default(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def _vector(meta: dict[str, Any], key: str, n: int, where: str) -> FloatArray:
    try:
        v = np.asarray(meta[key], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise RigInputError(f"{where}: {key}: expected {n} numbers") from None
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise RigInputError(f"{where}: {key}: expected {n} finite numbers, got {meta.get(key)!r}")
    return v


def load_reference(directory: str | Path) -> RigReference:
    """Read the reference in ``directory``; a missing or damaged file is one :class:`RigInputError` naming it."""
    import cv2

    d = Path(directory)
    path = d / REFERENCE_FILE
    if not path.is_file():
        raise RigInputError(f"{d}: no stored rig reference ({REFERENCE_FILE} missing): capture one with "
                            f"`rig reference capture`")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise RigInputError(f"{path}: not a readable reference file: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_VERSION:
        raise RigInputError(f"{path}: not a reference file of format {FORMAT_VERSION}")
    names = meta.get("cameras")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise RigInputError(f"{path}: cameras: expected a list of camera names")
    q = _vector(meta, "q_eb", 4, str(path))
    if abs(np.linalg.norm(q) - 1.0) > 1e-6:
        raise RigInputError(f"{path}: q_eb is not a unit quaternion: {q.tolist()}")
    images: list[NDArray[np.uint8]] = []
    points: list[tuple[FloatArray, FloatArray]] = []
    keyframe: list[tuple[NDArray[np.float32], FloatArray]] = []
    for name in names:
        img_path = d / f"{name}.png"
        img = cv2.imread(str(img_path), cv2.IMREAD_GRAYSCALE) if img_path.is_file() else None
        if img is None:
            raise RigInputError(f"{img_path}: reference image missing or unreadable")
        images.append(np.asarray(img, dtype=np.uint8))
        for fname, keys in ((f"points_{name}.npz", ("X_b_m", "px")), (f"keyframe_{name}.npz",
                                                                       ("descriptors", "X_b_m"))):
            try:
                with np.load(d / fname) as z:
                    a, b = np.asarray(z[keys[0]]), np.asarray(z[keys[1]])
            except (OSError, KeyError, ValueError) as exc:
                raise RigInputError(f"{d / fname}: missing or damaged: {exc}") from None
            if fname.startswith("points"):
                points.append((a.astype(np.float64), b.astype(np.float64)))
            else:
                keyframe.append((a.astype(np.float32), b.astype(np.float64)))
    reg = meta.get("registration", {})
    fp = meta.get("fingerprint", {})
    return RigReference(
        camera_names=tuple(names), images=tuple(images), q_eb=q, p_e_m=_vector(meta, "p_e_m", 3, str(path)),
        given_attitude_deg=_vector(meta, "given_attitude_deg", 3, str(path)), points=tuple(points),
        keyframe=tuple(keyframe), registration=reg if isinstance(reg, dict) else {},
        fingerprint={str(k): str(v) for k, v in fp.items()} if isinstance(fp, dict) else {},
        source=str(meta.get("source", "")),
    )
