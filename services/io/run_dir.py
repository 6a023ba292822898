"""``rig simulate`` core: write a simulated run directory (README: File formats).

Contents of ``OUT/``::

    rig.toml      the rig used (services.rigfile): scenario, IMU, cameras, model, render and run settings
    truth.csv     truth attitude at every camera frame time t_i = i / camera_rate_hz (also with --no-images):
                  t_s, roll/pitch/yaw_deg, Euler rates, qw..qz, p/q/r_rad_s, z_m (heave of the centre of
                  rotation, NED m) — the same rows as frames.csv, so ``rig evaluate --truth`` can be used on
                  vision (frame times) and, by its cubic-spline interpolation, on fused output at IMU times
    imu.csv       the simulated IMU (imu.simulator.simulate_imu) over [0, duration_s) at imu.rate_hz
    frames.csv    index, t_s, top, side (image paths relative to OUT)        (not with --no-images)
    top/, side/   000000.png, ... 8-bit grayscale PNGs                        (not with --no-images)
    profile.csv   the user CSV profile, copied (only for a CSV scenario; [scenario] path points to it)
    reference/    the run's stored rig reference (vision.reference): the first frame pair at its known
                  attitude, so that vision measures absolute attitude without truth; rig.toml's [reference]
                  names it                                                      (not with --no-images)

Deterministic: the IMU uses ``[imu] seed``, the camera noise of frame ``i`` the seed
``vision.sim.render.frame_seed(run.seed, i, 0)`` (the renderer derives one per camera), so the same rig gives
identical bytes. Rendering is the slow part: the GL thread renders while a small thread pool encodes and
writes the PNGs (:mod:`services.io.png`, whose compressor releases the GIL), with a bounded queue.
"""

from __future__ import annotations

import math
import shutil
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fusion.errors import RigInputError
from fusion.formats import AttitudeTable, ImuTable, write_attitude_csv, write_imu_csv
from fusion.motion import CsvProfile, Scenario, make_scenario, scenario_from_csv
from services.io.frames import frame_paths
from services.rigfile import (
    CAMERA_NAMES,
    DEFAULT_CAMERA_RATE_HZ,
    DEFAULT_IMU_PRESET,
    DEFAULT_IMU_RATE_HZ,
    ImuConfig,
    ModelConfig,
    RigConfig,
    RunConfig,
    checked,
    dump_rig,
)
from vision.camera import default_cameras
from vision.sim.render import RenderSettings

__all__ = ["PNG_COMPRESSION", "Progress", "SimulateResult", "build_rig", "frame_times_s", "png_params",
           "simulate_run"]

PNG_COMPRESSION = 1
"""zlib level of OpenCV-written PNGs (the calibration photos, :func:`png_params`): with Huffman-only coding and
the AVG row filter a noisy 1280×1024 frame encodes in about a third of the time of OpenCV's default (level 3).
The run's frames use the faster writer of :mod:`services.io.png`."""
_PNG_WRITERS = 2
"""Threads encoding/writing PNGs while the GL thread renders."""
_MAX_PENDING = 8
"""Frames (pairs) rendered but not yet written: bounds memory."""
_OWNED = ("rig.toml", "truth.csv", "imu.csv", "frames.csv", "profile.csv")

Progress = Callable[[str, int, int], None]
"""progress(stage, done, total): stage is "imu" or "frames"."""


@dataclass(frozen=True)
class SimulateResult:
    """What :func:`simulate_run` wrote and how long it took."""

    out_dir: Path
    n_frames: int
    n_imu: int
    images: bool
    wall_s: float
    """Whole run, s (model + renderer setup included)."""
    render_s: float
    """Time spent in the frame loop (render + waiting for writes), s."""
    render_cpu_s: float = 0.0
    """CPU time of this process (all threads) in the frame loop, s."""

    @property
    def frames_per_s(self) -> float:
        """Frame pairs per second of the frame loop (each pair = one top + one side image)."""
        return self.n_frames / self.render_s if self.render_s > 0 else math.inf


def frame_times_s(run: RunConfig) -> np.ndarray:
    """Camera frame times (N,) s: t_i = i / camera_rate_hz for t_i < duration_s."""
    return np.arange(run.n_frames, dtype=np.float64) / run.camera_rate_hz


def _heave_range(scenario: Scenario, duration_s: float) -> tuple[float, float]:
    t = np.linspace(0.0, duration_s, max(2, min(20_001, int(duration_s * 200) + 2)))
    z = scenario.sample(t).position_e_m[:, 2]
    return float(z.min()), float(z.max())


def build_rig(
    *,
    scenario: str | Scenario = "paper-pitch",
    duration_s: float,
    seed: int = 1,
    imu_preset: str = DEFAULT_IMU_PRESET,
    imu_rate_hz: float | None = None,
    lever_arm_b_m: Sequence[float] = (0.0, 0.0, 0.0),
    imu_faults: Sequence[dict[str, Any]] = (),
    camera_rate_hz: float = DEFAULT_CAMERA_RATE_HZ,
    width: int = 1280,
    height: int = 1024,
    mesh: str | Path | None = None,
    skeleton: str | Path | None = None,
    images: bool = True,
    render: RenderSettings | None = None,
    name: str = "demo",
) -> RigConfig:
    """The rig of a ``rig simulate`` call: default top/side cameras (raised/widened for the scenario's heave),
    the procedural Hawk or a user mesh, the IMU preset. RigInputError on any bad value."""
    scen = make_scenario(scenario) if isinstance(scenario, str) else scenario
    run = checked(RunConfig, {"camera_rate_hz": camera_rate_hz, "duration_s": duration_s, "seed": seed,
                              "images": images, "width": width, "height": height}, "rig")
    if (mesh is None) != (skeleton is None):
        raise RigInputError("--mesh and --skeleton go together (a user mesh needs its skeleton TOML)")
    if mesh is not None and skeleton is not None:
        for label, p in (("--mesh", Path(mesh)), ("--skeleton", Path(skeleton))):
            if not p.is_file():
                raise RigInputError(f"{label} {p}: file not found")
        model = ModelConfig.user(mesh, skeleton)
    else:
        model = ModelConfig()
    rate_hz = DEFAULT_IMU_RATE_HZ if imu_rate_hz is None else imu_rate_hz
    imu = checked(ImuConfig, {"preset": imu_preset, "rate_hz": rate_hz,
                              "lever_arm_b_m": [float(c) for c in lever_arm_b_m], "seed": seed,
                              "faults": [dict(f) for f in imu_faults]}, "rig")
    cams = default_cameras(width, height, heave_range_e_m=_heave_range(scen, duration_s))
    return RigConfig(name=name, scenario=scen, imu=imu, cameras=cams, model_config=model,
                     render=render if render is not None else RenderSettings(), run=run)


def _prepare_out(out: Path, force: bool) -> None:
    """Refuse a non-empty directory that is not a previous run (no rig.toml) unless ``force``; clear the files
    a previous run wrote (so no stale frames remain)."""
    if out.exists() and not out.is_dir():
        raise RigInputError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not force and not (out / "rig.toml").is_file():
            raise RigInputError(f"--out {out}: directory is not empty and not a previous run (use --force)")
        for name in _OWNED:
            (out / name).unlink(missing_ok=True)
        for cam in CAMERA_NAMES:
            d = out / cam
            if d.is_dir():
                for png in d.glob("*.png"):
                    png.unlink()
    out.mkdir(parents=True, exist_ok=True)


def _truth_table(scenario: Scenario, t_s: np.ndarray) -> AttitudeTable:
    st = scenario.sample(t_s)
    return AttitudeTable(
        t_s=st.t_s, euler_rad=st.euler_rad, euler_rate_rad_s=st.euler_rate_rad_s, q_eb=st.q_eb,
        body_rate_rad_s=st.omega_b_rad_s, extra={"z_m": st.position_e_m[:, 2].copy()},
    )


def png_params() -> list[int]:
    """cv2.imwrite parameters of the run PNGs (lossless; fast on noisy grey images)."""
    import cv2

    params = [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION, cv2.IMWRITE_PNG_STRATEGY,
              cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
    if hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV >= 4.10
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_AVG]
    return params


def _write_png(path: Path, image: np.ndarray) -> None:
    from services.io.png import write_png_gray

    write_png_gray(path, image)


def simulate_run(
    cfg: RigConfig,
    out_dir: str | Path,
    *,
    force: bool = False,
    progress: Progress | None = None,
) -> SimulateResult:
    """Write the run directory of ``cfg`` (see the module docstring) into ``out_dir``.

    ``cfg.scenario`` must be set. A CSV-profile scenario is copied into the run directory as ``profile.csv``.
    """
    t_start = time.perf_counter()
    if cfg.scenario is None:
        raise RigInputError("simulate: the rig has no [scenario]")
    out = Path(out_dir)
    _prepare_out(out, force)
    scenario = cfg.scenario
    if isinstance(scenario, CsvProfile):
        src = Path(scenario.path).resolve()
        dst = (out / "profile.csv").resolve()
        if src != dst:
            shutil.copyfile(src, dst)
        scenario = scenario_from_csv(dst)
        cfg = _replace_scenario(cfg, scenario)
    run = cfg.run
    if run.images:
        cfg = _replace_reference(cfg, REFERENCE_DIR)
    dump_rig(cfg, out / "rig.toml")

    t_frames = frame_times_s(run)
    comment = (f"rig simulate: scenario {scenario.name}, truth at the camera frame times "
               f"({run.camera_rate_hz:g} Hz)")
    write_attitude_csv(out / "truth.csv", _truth_table(scenario, t_frames), comments=(comment,))

    imu_table = _simulate_imu(cfg, scenario, progress)
    write_imu_csv(out / "imu.csv", imu_table, comments=(
        f"rig simulate: preset {cfg.imu.preset}, {cfg.imu.rate_hz:g} Hz, lever arm {list(cfg.imu.lever_arm_b_m)} m, "
        f"seed {cfg.imu.seed}",))

    render_s = render_cpu_s = 0.0
    if run.images:
        render_s, render_cpu_s = _render_frames(cfg, scenario, t_frames, out, progress)
        _write_frames_csv(out / "frames.csv", t_frames)
        if not _write_reference(cfg, scenario, float(t_frames[0]), out):
            dump_rig(_replace_reference(cfg, None), out / "rig.toml")
    return SimulateResult(out_dir=out, n_frames=len(t_frames) if run.images else 0, n_imu=len(imu_table),
                          images=run.images, wall_s=time.perf_counter() - t_start, render_s=render_s,
                          render_cpu_s=render_cpu_s)


REFERENCE_DIR = "reference"
"""The run directory's stored rig reference (rig.toml ``[reference] path``)."""


def _replace_reference(cfg: RigConfig, path: str | None) -> RigConfig:
    from dataclasses import replace

    new = replace(cfg, reference_path=path)
    if "model" in cfg.__dict__:  # keep an already built model
        new.__dict__["model"] = cfg.__dict__["model"]
    return new


def _write_reference(cfg: RigConfig, scenario: Scenario, t0_s: float, out: Path) -> bool:
    """The run's reference: the first frame pair at the scenario's pose then (the simulator knows its truth;
    a lab gives the attitude by inclinometer). False if the frames leave the surface estimator too little to
    work with (e.g. tiny images): the run then has no reference."""
    import cv2

    from vision.reference import capture_reference, save_reference

    st = scenario.sample(np.array([t0_s]))
    images = [cv2.imread(str(out / path), cv2.IMREAD_GRAYSCALE) for path in frame_paths(0)]
    if any(im is None for im in images):
        return False
    try:
        ref = capture_reference(cfg.cameras, cfg.model, [np.asarray(im, dtype=np.uint8) for im in images],
                                st.q_eb[0], st.position_e_m[0], source=f"rig simulate: frame 0 (t = {t0_s:g} s)",
                                given_attitude_deg=np.degrees(st.euler_rad[0]))
    except RigInputError:
        return False
    save_reference(ref, out / REFERENCE_DIR)
    return True


IMU_CHUNK_S = 20.0
"""Sensor time simulated per progress step (the stream is identical to one call over the whole run)."""


def _simulate_imu(cfg: RigConfig, scenario: Scenario, progress: Progress | None) -> ImuTable:
    from imu.faults import faults_from_sequence
    from imu.presets import get_preset
    from imu.simulator import ImuSimulator

    imu = cfg.imu
    sim = ImuSimulator(scenario, get_preset(imu.preset), imu.rate_hz, imu.lever_arm_b_m, imu.seed,
                       faults_from_sequence(imu.faults))
    duration = cfg.run.duration_s
    steps = max(1, math.ceil(duration / IMU_CHUNK_S))
    parts = []
    for k in range(steps):
        if progress:
            progress("imu", k, steps)
        parts.append(sim.next_samples(duration if k == steps - 1 else (k + 1) * IMU_CHUNK_S))
    if progress:
        progress("imu", steps, steps)
    temps = [p.temp_c for p in parts]
    return ImuTable(
        t_s=np.concatenate([p.t_s for p in parts]),
        gyro_rad_s=np.concatenate([p.gyro_rad_s for p in parts]),
        accel_m_s2=np.concatenate([p.accel_m_s2 for p in parts]),
        temp_c=None if any(t is None for t in temps) else np.concatenate(temps),  # type: ignore[arg-type]
    )


def _replace_scenario(cfg: RigConfig, scenario: Scenario) -> RigConfig:
    from dataclasses import replace

    new = replace(cfg, scenario=scenario)
    if "model" in cfg.__dict__:  # keep an already built model
        new.__dict__["model"] = cfg.__dict__["model"]
    return new


def _write_frames_csv(path: Path, t_frames: np.ndarray) -> None:
    with path.open("w", encoding="utf-8", newline="\n") as fh:
        fh.write("index,t_s,top,side\n")
        for i, t in enumerate(t_frames.tolist()):
            top, side = frame_paths(i)
            fh.write(f"{i},{t:.6f},{top},{side}\n")


def _render_frames(cfg: RigConfig, scenario: Scenario, t_frames: np.ndarray, out: Path,
                   progress: Progress | None) -> tuple[float, float]:
    """Render and write every frame; returns (wall s, process CPU s) of the frame loop."""
    from vision.sim.render import Renderer, frame_seed

    for cam in CAMERA_NAMES:
        (out / cam).mkdir(exist_ok=True)
    offsets = cfg.render.subframe_offsets_s()
    n, s = len(t_frames), len(offsets)
    # every sub-frame pose of the run at once (the scenario is vectorised)
    st = scenario.sample((t_frames[:, None] + offsets[None, :]).reshape(-1))
    q = st.q_eb.reshape(n, s, 4)
    p = st.position_e_m.reshape(n, s, 3)
    model = cfg.model
    if progress:
        progress("frames", 0, n)
    with Renderer(model, cfg.cameras, cfg.render) as renderer, ThreadPoolExecutor(_PNG_WRITERS) as pool:
        t0, c0 = time.perf_counter(), time.process_time()
        pending: deque[Future[None]] = deque()
        done = 0
        for i in range(n):
            images = renderer.render(q[i] if s > 1 else q[i, 0], p[i] if s > 1 else p[i, 0],
                                     seed=frame_seed(cfg.run.seed, i, 0))
            for rel, image in zip(frame_paths(i), images, strict=True):
                pending.append(pool.submit(_write_png, out / rel, image))
            while len(pending) > 2 * _MAX_PENDING:
                pending.popleft().result()
                done += 1
                if progress and done % 2 == 0:
                    progress("frames", done // 2, n)
        while pending:
            pending.popleft().result()
            done += 1
        if progress:
            progress("frames", n, n)
        return time.perf_counter() - t0, time.process_time() - c0
