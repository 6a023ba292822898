"""Vision accuracy against image size: the same attitude sweep through the ``surface`` method at several sizes.

    .venv/bin/python bench/resolution.py [--scenario paper-pitch] [--sizes 1280x1024,640x512] [--seed 5]
        [--duration 4] [--rate 25] [--psf SIGMA_PX] [--texture-filter pixel|centre] [--no-noise]
        [--set key=value ...] [--render key=value ...]

Per size: renders the scenario in memory with the default cameras for that size (``vision.camera.default_cameras``,
intrinsics scaled with the image), runs ``surface`` from the scenario's first pose and prints the points tracked
per view, the RMS error per axis and the least-squares slope of each axis's error against each moving truth axis
(°/°, with R² and its chance level p): an error that is noise has no slope. A finite run of coloured noise has one
all the same; p is the fraction of ``NULL_SHIFTS`` stand-in regressors — the same truth axis taken from other
stretches of the scenario (same spectrum, no relation to this run's error) — whose |slope| is at least as large:
p ≲ 0.05 is structure, p ≈ 0.5 is what this error's RMS and spectrum give by chance. See docs/vision.md, "Accuracy
and image size".
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fusion.conventions import wrap_angle_rad  # noqa: E402
from fusion.motion import make_scenario  # noqa: E402
from vision.aircraft import default_aircraft  # noqa: E402
from vision.camera import default_cameras  # noqa: E402
from vision.estimators.base import VisionSettings  # noqa: E402
from vision.pipeline import make_estimator  # noqa: E402
from vision.sim.render import Renderer, RenderSettings, frame_seed  # noqa: E402

AXES = ("roll", "pitch", "yaw")
MOVING_DEG = 1.0
"""A truth axis whose range is below this (degrees) is not used as a regressor."""
NULL_SHIFTS_S = 10.0 + 3.7 * np.arange(100)
"""Time shifts (s) of the stand-in regressors of the slopes' chance level (the scenarios do not repeat)."""


def _size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def _overrides(items: list[str]) -> dict[str, Any]:
    types = {f.name: type(getattr(VisionSettings(), f.name)) for f in fields(VisionSettings)}
    out: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition("=")
        if key not in types:
            raise SystemExit(f"--set {item}: no VisionSettings field {key!r}")
        kind = types[key]
        out[key] = (value.lower() in ("1", "true", "yes")) if kind is bool else kind(value)
    return out


def _render_overrides(items: list[str]) -> dict[str, Any]:
    types = {f.name: type(getattr(RenderSettings(), f.name)) for f in fields(RenderSettings)}
    out: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition("=")
        if key not in types:
            raise SystemExit(f"--render {item}: no RenderSettings field {key!r}")
        out[key] = types[key](value)
    return out


def sweep(scenario: str, width: int, height: int, *, seed: int, duration_s: float, rate_hz: float,
          render: RenderSettings, overrides: dict[str, Any]) -> str:
    """One size: a line with points per view, RMS per axis (°) and the attitude-correlated error terms."""
    scen = make_scenario(scenario)
    t = np.arange(round(duration_s * rate_hz)) / rate_hz
    truth = scen.sample(t)
    z = scen.sample(np.linspace(0.0, duration_s, int(duration_s * 200) + 2)).position_e_m[:, 2]
    cameras = default_cameras(width, height, heave_range_e_m=(float(z.min()), float(z.max())))
    model = default_aircraft()
    e0, p0 = np.degrees(truth.euler_rad[0]), truth.position_e_m[0]
    settings = VisionSettings(reference_euler_deg=(float(e0[0]), float(e0[1]), float(e0[2])),
                              reference_position_m=(float(p0[0]), float(p0[1]), float(p0[2])), **overrides)
    est = make_estimator("surface", cameras, model, settings)
    ok, err = [], []
    with Renderer(model, cameras, render) as r:
        for i in range(len(t)):
            m = est.process(float(t[i]), r.render(truth.q_eb[i], truth.position_e_m[i], seed=frame_seed(seed, i, 0)))
            ok.append(m.ok)
            err.append(np.degrees(wrap_angle_rad(m.euler_rad - truth.euler_rad[i])))
    sel = np.array(ok)
    e = np.array(err)[sel]
    tr = np.degrees(truth.euler_rad)[sel]
    null_tr = [np.degrees(scen.sample(t + shift).euler_rad)[sel] for shift in NULL_SHIFTS_S]
    rms = np.sqrt(np.mean(e**2, axis=0))
    views = getattr(est, "views", [])
    pts = " + ".join(str(int(np.sum(v.alive))) for v in views) or "-"
    line = (f"{scenario} {width}x{height}: ok {int(sel.sum())}/{len(sel)}, points {pts}, RMS "
            + " / ".join(f"{x:.4f}" for x in rms) + " deg")
    for j, name in enumerate(AXES):
        for k, reg in enumerate(AXES):
            if np.ptp(tr[:, k]) < MOVING_DEG:
                continue
            A = np.column_stack([tr[:, k], np.ones(len(tr))])
            coef, *_ = np.linalg.lstsq(A, e[:, j], rcond=None)
            var = float(np.var(e[:, j]))
            r2 = 1.0 - float(np.var(e[:, j] - A @ coef)) / var if var > 0 else 0.0
            null = np.array([abs(np.polyfit(nt[:, k], e[:, j], 1)[0]) for nt in null_tr])
            p = float(np.mean(null >= abs(coef[0])))
            line += f" | {name} err vs {reg}: {coef[0]:+.5f} deg/deg (R2 {r2:.2f}, p {p:.2f})"
    return line


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="paper-pitch")
    ap.add_argument("--sizes", default="1280x1024,640x512", help="comma-separated WxH")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--duration", type=float, default=4.0, help="s")
    ap.add_argument("--rate", type=float, default=25.0, help="camera rate, Hz")
    ap.add_argument("--psf", type=float, default=0.0, help="RenderSettings.psf_sigma_px")
    ap.add_argument("--texture-filter", default="pixel", help="RenderSettings.texture_filter (pixel, centre)")
    ap.add_argument("--no-noise", action="store_true", help="no sensor noise")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a VisionSettings field")
    ap.add_argument("--render", action="append", default=[], metavar="KEY=VALUE",
                    help="a RenderSettings field (e.g. key_light=0 fill_light=0 ambient=1: no shading)")
    a = ap.parse_args(argv)
    noise = {"read_noise_dn": 0.0, "shot_noise_gain": 0.0} if a.no_noise else {}
    render = RenderSettings(**{"psf_sigma_px": a.psf, "texture_filter": a.texture_filter, **noise,
                               **_render_overrides(a.render)})
    overrides = _overrides(a.set)
    for text in a.sizes.split(","):
        w, h = _size(text)
        print(sweep(a.scenario, w, h, seed=a.seed, duration_s=a.duration, rate_hz=a.rate, render=render,
                    overrides=overrides), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
