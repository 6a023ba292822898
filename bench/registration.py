"""Model registration on rendered frames: accuracy from a nominal pose 3° / 10 mm off, refusals, and the vision RMS
of runs referenced to the registered pose against the true one.

    .venv/bin/python bench/registration.py [--cases 12] [--seed 0] [--width 1280 --height 1024] [--no-vision]
                                           [--method both|photometric|outline] [--vision-duration 8]
                                           [--vision-seeds 0,1,2] [--vision-null 2]

The vision comparison registers the first frame pair of each sensor-noise seed's run and reports, per axis, the
RMS ratio registered / true reference beside two references: the true-reference output turned by the registration
error (what that error alone does: a constant rotation) and runs with the true reference turned 1e-4° (the
estimator's own run-to-run spread, which any change of the reference may show). Ratios are pooled over the seeds
(RMS of the seeds' RMS) with their per-seed range; ``--cases 0`` runs the comparison alone.

``--method both`` (default) registers every case twice, with the outline stages only and with the photometric
stage after them, from the same nominal pose, and runs the vision comparison with both.

Frames are rendered by vision.sim.render (tunnel background, sensor noise) through the default top/side cameras;
the nominal pose is the truth rotated 3° about a random axis and moved 10 mm in a random direction.
"""

from __future__ import annotations

import argparse
import functools
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusion.conventions import (
    attitude_error_rotvec,
    euler_from_quaternion,
    quaternion_from_euler,
    quaternion_from_rotvec,
    quaternion_multiply,
    wrap_angle_rad,
)
from fusion.motion import make_scenario
from vision.aircraft import AircraftModel, default_aircraft, load_aircraft
from vision.camera import Camera, default_cameras
from vision.pipeline import VisionSettings, estimate_run
from vision.registration import (
    AppearancePredictor,
    Registration,
    RegistrationSettings,
    register_model,
    rendered_appearance,
)
from vision.sim.render import Renderer, frame_seed

FloatArray = NDArray[np.float64]

TRUE_POSES: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = (
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ((2.0, 20.0, 5.0), (0.003, -0.002, 0.004)),
    ((-10.0, -8.0, 40.0), (0.0, 0.01, -0.005)),
    ((15.0, 10.0, -120.0), (-0.004, 0.0, 0.002)),
)
"""True (roll, pitch, yaw) deg and NED position (m) of the rendered reference pairs."""


def user_mesh(out_dir: Path) -> AircraftModel:
    """A second model, unlike the default jet: a trimesh-built high-wing monoplane (cylinder fuselage, box wing,
    tailplane and fin), written as STL + skeleton TOML and loaded as a user mesh (generic texture)."""
    import trimesh

    parts = [
        trimesh.creation.cylinder(radius=0.05, height=0.9, sections=32,
                                  transform=trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0])),
        trimesh.creation.box(extents=(0.16, 0.8, 0.02), transform=trimesh.transformations.translation_matrix(
            [0.05, 0.0, 0.05])),
        trimesh.creation.box(extents=(0.08, 0.3, 0.012), transform=trimesh.transformations.translation_matrix(
            [-0.4, 0.0, 0.0])),
        trimesh.creation.box(extents=(0.1, 0.012, 0.14), transform=trimesh.transformations.translation_matrix(
            [-0.4, 0.0, 0.09])),
    ]
    mesh = trimesh.util.concatenate(parts)  # mesh axes FLU, metres
    out_dir.mkdir(parents=True, exist_ok=True)
    stl = out_dir / "monoplane.stl"
    mesh.export(stl)
    toml = out_dir / "monoplane.toml"
    toml.write_text('units = "m"\naxes = ["x", "-y", "-z"]\n[skeleton]\nnose = [0.45, 0.0, 0.0]\n'
                    "left_wing_tip = [0.05, 0.4, 0.05]\nright_wing_tip = [0.05, -0.4, 0.05]\n"
                    "hs_mid = [-0.4, 0.0, 0.0]\nfin_tip = [-0.4, 0.0, 0.16]\ntail = [-0.45, 0.0, 0.0]\n")
    return load_aircraft(stl, toml)


def render_pairs(model: AircraftModel, cameras: tuple[Camera, Camera],
                 poses: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...],
                 seed: int) -> list[list[NDArray[np.uint8]]]:
    """One (top, side) image pair per true pose."""
    with Renderer(model, cameras) as r:
        return [r.render(quaternion_from_euler(np.radians(e)), p, seed=frame_seed(seed, i, 0))
                for i, (e, p) in enumerate(poses)]


def perturbed(q_eb: FloatArray, p_e_m: FloatArray, rng: np.random.Generator, angle_deg: float,
              shift_m: float) -> tuple[FloatArray, FloatArray]:
    """The pose rotated by ``angle_deg`` about a random axis and moved ``shift_m`` in a random direction."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    return quaternion_multiply(quaternion_from_rotvec(np.radians(angle_deg) * axis), q_eb), p_e_m + shift_m * d


def errors(reg: Registration, q_true: FloatArray, p_true: FloatArray) -> tuple[float, float]:
    """(attitude error deg, position error mm) of a registration."""
    return (float(np.degrees(np.linalg.norm(attitude_error_rotvec(reg.q_eb, q_true)))),
            float(1e3 * np.linalg.norm(reg.p_e_m - p_true)))


def accuracy(model: AircraftModel, cameras: tuple[Camera, Camera], n_cases: int, seed: int, label: str,
             settings: RegistrationSettings, predict: AppearancePredictor | None) -> None:
    pairs = render_pairs(model, cameras, TRUE_POSES, seed)
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(n_cases):
        i = k % len(TRUE_POSES)
        e, p = TRUE_POSES[i]
        q_true, p_true = quaternion_from_euler(np.radians(e)), np.asarray(p, dtype=np.float64)
        q_nom, p_nom = perturbed(q_true, p_true, rng, 3.0, 0.010)
        t0 = time.perf_counter()
        reg = register_model(cameras, model, pairs[i], q_nom, p_nom, settings, appearance=predict)
        dt = time.perf_counter() - t0
        err_deg, err_mm = errors(reg, q_true, p_true)
        axis_err = np.degrees(attitude_error_rotvec(reg.q_eb, q_true))
        z = np.abs(axis_err) / np.maximum(reg.sigma_rot_deg, 1e-12)
        zp = np.abs(reg.p_e_m - p_true) / np.maximum(reg.sigma_pos_m, 1e-15)
        rows.append((err_deg, err_mm, dt, reg.converged, float(z.max()), float(zp.max())))
        note = "" if reg.method == "photometric" or not settings.photometric else f" [{reg.message}]"
        print(f"{label} case {k:2d} pose {i}: {'ok ' if reg.converged else 'REF'} {reg.method:<11} "
              f"attitude error {err_deg:.4f}° "
              f"(body {', '.join(f'{v:+.4f}' for v in axis_err)}), position {err_mm:.3f} mm, 1σ "
              f"{', '.join(f'{v:.4f}' for v in reg.sigma_rot_deg)}° / "
              f"{', '.join(f'{1e3 * v:.3f}' for v in reg.sigma_pos_m)} mm, residual "
              f"{', '.join(f'{v:.2f}' for v in reg.residual_px)} px, {dt:.1f} s{note}")
    a = np.array([r[0] for r in rows])
    b = np.array([r[1] for r in rows])
    t = np.array([r[2] for r in rows])
    conv = sum(r[3] for r in rows)
    zmax = np.array([r[4] for r in rows])
    zpmax = np.array([r[5] for r in rows])
    print(f"{label}: {conv}/{len(rows)} converged; attitude error median {np.median(a):.4f}°, max {a.max():.4f}°, "
          f"within 0.05°: {int((a <= 0.05).sum())}/{len(a)}; position error median {np.median(b):.3f} mm, max "
          f"{b.max():.3f} mm, within 0.5 mm: {int((b <= 0.5).sum())}/{len(b)}; max |error|/1σ per axis "
          f"attitude median {np.median(zmax):.1f} (max {zmax.max():.1f}), position median {np.median(zpmax):.1f} "
          f"(max {zpmax.max():.1f}); time per registration median {np.median(t):.1f} s")


def refusals(model: AircraftModel, cameras: tuple[Camera, Camera], seed: int) -> None:
    pairs = render_pairs(model, cameras, TRUE_POSES[:2], seed)
    rng = np.random.default_rng(seed + 1)
    for k in range(4):
        i = k % 2
        e, p = TRUE_POSES[i]
        q_true, p_true = quaternion_from_euler(np.radians(e)), np.asarray(p, dtype=np.float64)
        q_nom, p_nom = perturbed(q_true, p_true, rng, 30.0, 0.010)
        reg = register_model(cameras, model, pairs[i], q_nom, p_nom)
        err_deg, err_mm = errors(reg, q_true, p_true)
        print(f"30° off, case {k}: converged={reg.converged} (error {err_deg:.2f}° / {err_mm:.1f} mm): {reg.message}")
    # images without the model: the empty tunnel
    with Renderer(model, cameras) as r:
        empty = r.render(quaternion_from_euler(np.radians([0.0, 0.0, 0.0])), (0.0, 0.0, 30.0), seed=seed)
    q_true = quaternion_from_euler(np.zeros(3))
    q_nom, p_nom = perturbed(q_true, np.zeros(3), rng, 3.0, 0.010)
    reg = register_model(cameras, model, empty, q_nom, p_nom)
    print(f"no model in the images: converged={reg.converged}: {reg.message}")


NULL_ANGLE_DEG = 1e-4
"""The null perturbations of the vision comparison: the true reference rotated by this much about random axes. A
run's RMS moves under them as much as the estimator's own threshold decisions (re-detection, self-checks) let it:
the spread a registered reference's ratio must be judged against."""


def _encoded(frames: list[list[NDArray[np.uint8]]]) -> list[list[bytes]]:
    import cv2

    return [[cv2.imencode(".png", im)[1].tobytes() for im in pair] for pair in frames]


def _decoded(t: FloatArray, encoded: list[list[bytes]]) -> Iterator[tuple[float, list[NDArray[np.uint8]]]]:
    import cv2

    for ti, pair in zip(t, encoded, strict=True):
        yield float(ti), [np.asarray(cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_GRAYSCALE)) for b in pair]


def _rms(err_deg: FloatArray) -> FloatArray:
    return np.asarray(np.sqrt(np.mean(err_deg**2, axis=0)), dtype=np.float64)


def _fmt(v: FloatArray, digits: int = 4) -> str:
    return ", ".join(f"{x:.{digits}f}" for x in v)


def _run(cameras: tuple[Camera, Camera], model: AircraftModel, t: FloatArray, frames: list[list[bytes]],
         truth_euler_rad: FloatArray, q_ref: FloatArray,
         p_ref: FloatArray) -> tuple[FloatArray, FloatArray, NDArray[np.int64]]:
    """A ``surface`` run over ``frames`` with the estimator's reference pose (q_ref, p_ref): (Euler errors deg (K, 3),
    output attitudes (K, 4), frame indices (K,)) of its ok frames."""
    e = np.degrees(euler_from_quaternion(q_ref))
    s = VisionSettings(reference_euler_deg=(float(e[0]), float(e[1]), float(e[2])),
                       reference_position_m=(float(p_ref[0]), float(p_ref[1]), float(p_ref[2])))
    table = estimate_run(cameras, model, _decoded(t, frames), settings=s)
    idx = np.searchsorted(t, table.t_s)
    err = np.degrees(wrap_angle_rad(table.euler_rad - truth_euler_rad[idx]))
    assert table.q_eb is not None
    return err, table.q_eb, idx


def vision_rms(model: AircraftModel, cameras: tuple[Camera, Camera], seeds: list[int], duration_s: float,
               rate_hz: float, scenario: str, methods: list[tuple[str, RegistrationSettings]],
               predict: AppearancePredictor | None, n_null: int) -> None:
    """Vision RMS of a scenario with the estimator's reference pose = the registered one vs the true one, per
    sensor-noise seed, beside what the registration's error alone costs (the true-reference run's output turned by
    that error: a constant rotation, what a reference error should do) and beside ``n_null`` runs whose reference
    is the true one turned by ``NULL_ANGLE_DEG`` (the run-to-run spread of the estimator: any change of the
    reference, however small, may flip its threshold decisions)."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    truth = make_scenario(scenario).sample(t)
    ratios: dict[str, list[FloatArray]] = {}
    sums: dict[str, FloatArray] = {}

    def add(key: str, rms: FloatArray, rms_true: FloatArray) -> FloatArray:
        ratio = rms / np.maximum(rms_true, 1e-12)
        ratios.setdefault(key, []).append(ratio)
        sums[key] = sums.get(key, np.zeros(3)) + rms**2
        return ratio

    for seed in seeds:
        with Renderer(model, cameras) as r:
            frames = _encoded([r.render(truth.q_eb[i], truth.position_e_m[i], seed=frame_seed(seed, i, 0))
                               for i in range(len(t))])
        rng = np.random.default_rng(seed + 2)
        q0, p0 = truth.q_eb[0], truth.position_e_m[0]
        q_nom, p_nom = perturbed(q0, p0, rng, 3.0, 0.010)
        first = next(_decoded(t[:1], frames[:1]))[1]
        regs = []
        for name, settings in methods:
            t0 = time.perf_counter()
            reg = register_model(cameras, model, first, q_nom, p_nom, settings, appearance=predict)
            dt = time.perf_counter() - t0
            err_deg, err_mm = errors(reg, q0, p0)
            print(f"{scenario} seed {seed} reference ({name}): registration "
                  f"{'converged' if reg.converged else 'REFUSED'} ({reg.method}) in {dt:.1f} s, error {err_deg:.4f}° "
                  f"(body {', '.join(f'{v:+.4f}' for v in np.degrees(attitude_error_rotvec(reg.q_eb, q0)))}) / "
                  f"{err_mm:.3f} mm" + ("" if reg.method == "photometric" or not settings.photometric
                                          else f" [{reg.message}]"))
            regs.append((name, reg))

        run = functools.partial(_run, cameras, model, t, frames, truth.euler_rad)
        err_true, q_out, idx_true = run(q0, p0)
        rms_true = _rms(err_true)
        sums["true"] = sums.get("true", np.zeros(3)) + rms_true**2
        print(f"{scenario} seed {seed}, {duration_s:g} s at {rate_hz:g} Hz, vision RMS roll/pitch/yaw: true reference "
              f"{_fmt(rms_true)}° ({len(idx_true)}/{len(t)} frames ok)")
        for k in range(n_null):
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            err, _, idx = run(quaternion_multiply(q0, quaternion_from_rotvec(np.radians(NULL_ANGLE_DEG) * axis)), p0)
            ratio = add("null", _rms(err), rms_true)
            print(f"  true reference turned {NULL_ANGLE_DEG:g}° ({k + 1}/{n_null}) {_fmt(_rms(err))}° (ratio "
                  f"{_fmt(ratio, 2)}; {len(idx)} ok)")
        for name, reg in regs:
            # what the registration's error alone does: the true-reference output turned by it (body axes)
            delta = attitude_error_rotvec(reg.q_eb, q0)
            q_turned = quaternion_multiply(q_out, quaternion_from_rotvec(delta))
            err_own = np.degrees(wrap_angle_rad(euler_from_quaternion(q_turned) - truth.euler_rad[idx_true]))
            own = add(f"{name} own", _rms(err_own), rms_true)
            err, _, idx = run(reg.q_eb, reg.p_e_m)
            ratio = add(name, _rms(err), rms_true)
            print(f"  registered reference ({name}) {_fmt(_rms(err))}° (ratio {_fmt(ratio, 2)}; {len(idx)} ok); its "
                  f"error alone {_fmt(_rms(err_own))}° (ratio {_fmt(own, 2)})")
    n = len(seeds)
    print(f"{scenario}, {n} seed{'s' if n > 1 else ''} × {duration_s:g} s, RMS ratio to the true reference per axis "
          f"(roll, pitch, yaw): pooled [min–max over seeds]")
    for key in ["null"] + [k for name, _ in methods for k in (f"{name} own", name)]:
        if key not in ratios:
            continue
        v = np.array(ratios[key])
        pooled = np.sqrt(sums[key] / (len(v) / n)) / np.sqrt(sums["true"])
        label = {"null": f"true turned {NULL_ANGLE_DEG:g}° (spread)"}.get(key, key.replace(" own", ": its error alone")
                                                                          if key.endswith(" own")
                                                                          else f"{key}-registered")
        print(f"  {label:<34} " + ", ".join(f"{pooled[a]:.2f} [{v[:, a].min():.2f}–{v[:, a].max():.2f}]"
                                               for a in range(3)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=1024)
    ap.add_argument("--no-vision", action="store_true", help="skip the vision comparison")
    ap.add_argument("--vision-duration", type=float, default=8.0)
    ap.add_argument("--vision-seeds", default="0,1,2", help="sensor-noise seeds of the vision comparison")
    ap.add_argument("--vision-null", type=int, default=2,
                    help=f"runs per seed with the true reference turned {NULL_ANGLE_DEG:g}° (the estimator's spread)")
    ap.add_argument("--vision-rate", type=float, default=25.0)
    ap.add_argument("--scenarios", default="paper-pitch,rig-3dof", help="scenarios of the vision comparison")
    ap.add_argument("--method", choices=("both", "photometric", "outline"), default="both")
    ap.add_argument("--no-monoplane", action="store_true")
    args = ap.parse_args()
    cameras = default_cameras(args.width, args.height)
    jet = default_aircraft()
    methods = [(m, RegistrationSettings(photometric=m == "photometric"))
               for m in (("outline", "photometric") if args.method == "both" else (args.method,))]
    with rendered_appearance(jet, cameras) as predict:
        for name, settings in methods:
            if args.cases > 0:
                accuracy(jet, cameras, args.cases, args.seed, f"jet/{name}", settings, predict)
        if args.cases > 0:
            refusals(jet, cameras, args.seed)
        if not args.no_vision:
            for sc in args.scenarios.split(","):
                vision_rms(jet, cameras, [int(x) for x in args.vision_seeds.split(",")], args.vision_duration,
                           args.vision_rate, sc, methods, predict, args.vision_null)
    if not args.no_monoplane and args.cases > 0:
        with tempfile.TemporaryDirectory() as tmp:
            mono = user_mesh(Path(tmp))
            with rendered_appearance(mono, cameras) as predict:
                for name, settings in methods:
                    accuracy(mono, cameras, max(4, args.cases // 2), args.seed + 10, f"monoplane/{name}", settings,
                             predict)


if __name__ == "__main__":
    main()
