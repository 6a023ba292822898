"""Make a rendered board image look like a photograph: defocus and motion blur, uneven light and vignetting,
sensor noise, JPEG compression. Used to test calibration on photo-like images (the perspective and the lens
distortion come from the renderer).

Order, as in a camera: optics (defocus, motion blur, vignetting and the light's gradient multiply the scene),
then the sensor (shot + read noise, 8-bit quantisation), then the JPEG encoder.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from fusion.errors import RigInputError

__all__ = ["PhotoSettings", "realistic_photo"]

U8Array = NDArray[np.uint8]


@dataclass(frozen=True)
class PhotoSettings:
    """How a photo departs from the clean render.

    Attributes:
        defocus_sigma_px: Gaussian defocus blur, 1σ in px (0 = sharp).
        motion_blur_px: length of a linear motion blur, px (0 = none).
        motion_angle_deg: its direction in the image, degrees from image x.
        vignetting: relative brightness lost at the image corners (cos⁴-like radial falloff), 0..0.9.
        light_gradient: uneven light: relative brightness change across the image (linear ramp), 0..0.9.
        light_angle_deg: direction of the ramp, degrees from image x.
        read_noise_dn: sensor read noise, 1σ in 8-bit DN.
        shot_noise_gain: photon noise variance per DN of signal.
        jpeg_quality: JPEG quality 1..100 (0 = no JPEG).
    """

    defocus_sigma_px: float = 0.8
    motion_blur_px: float = 0.0
    motion_angle_deg: float = 0.0
    vignetting: float = 0.35
    light_gradient: float = 0.25
    light_angle_deg: float = 30.0
    read_noise_dn: float = 2.0
    shot_noise_gain: float = 0.05
    jpeg_quality: int = 85

    def __post_init__(self) -> None:
        for name in ("defocus_sigma_px", "motion_blur_px", "read_noise_dn", "shot_noise_gain"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise RigInputError(f"photo {name}: expected a finite number >= 0, got {v!r}")
        for name in ("vignetting", "light_gradient"):
            v = getattr(self, name)
            if not 0.0 <= v <= 0.9:
                raise RigInputError(f"photo {name}: expected 0..0.9, got {v!r}")
        if not isinstance(self.jpeg_quality, int) or not 0 <= self.jpeg_quality <= 100:
            raise RigInputError(f"photo jpeg_quality: expected an integer 0..100, got {self.jpeg_quality!r}")


def realistic_photo(image: U8Array, settings: PhotoSettings, seed: int) -> U8Array:
    """A photo-like (H, W) uint8 copy of the grey ``image`` (seeded noise), decoded back from JPEG."""
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 2:
        raise RigInputError(f"realistic_photo: expected a grey (H, W) image, got shape {img.shape}")
    h, w = img.shape
    if settings.defocus_sigma_px > 0:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), settings.defocus_sigma_px), dtype=np.float64)
    if settings.motion_blur_px > 0:
        n = max(3, math.ceil(settings.motion_blur_px) | 1)
        kernel = np.zeros((n, n))
        a = math.radians(settings.motion_angle_deg)
        c = (n - 1) / 2
        for t in np.linspace(-settings.motion_blur_px / 2, settings.motion_blur_px / 2, 8 * n):
            kernel[round(c + t * math.sin(a)), round(c + t * math.cos(a))] += 1.0
        img = np.asarray(cv2.filter2D(img, -1, kernel / kernel.sum()), dtype=np.float64)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    # cos⁴ falloff with the angle chosen so that the corners (r = 1) lose `vignetting`
    tan2 = (1.0 - settings.vignetting) ** -0.5 - 1.0
    gain = 1.0 / (1.0 + tan2 * r2) ** 2
    la = math.radians(settings.light_angle_deg)
    ramp = ((xx / max(1, w - 1) - 0.5) * math.cos(la) + (yy / max(1, h - 1) - 0.5) * math.sin(la))
    gain = gain * (1.0 + settings.light_gradient * ramp)
    img = img * gain
    rng = np.random.default_rng(seed)
    sigma = np.sqrt(settings.read_noise_dn ** 2 + settings.shot_noise_gain * np.clip(img, 0, None))
    img = img + rng.standard_normal(img.shape) * sigma
    out: U8Array = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    if settings.jpeg_quality > 0:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, settings.jpeg_quality])
        if not ok:  # pragma: no cover - OpenCV always encodes a grey uint8 image
            raise RigInputError("realistic_photo: JPEG encoding failed")
        out = np.asarray(cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE), dtype=np.uint8)
    return out
