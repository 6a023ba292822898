"""Rendering speed of the simulator at 1280×1024 per view (target ≥ 30 frames/s per view on 2 cores).

    .venv/bin/python bench/render.py [--frames N] [--width W --height H] [--write-figures]
    .venv/bin/python bench/render.py --baseline DIR [--frames N] [--repeats R]   # beside another tree
    .venv/bin/python bench/render.py --stages [--frames N] [--scenario NAME]     # where a frame pair's CPU goes

With ``--baseline DIR`` (a source tree of this project, e.g. ``git archive <commit> | tar -x -C DIR``) it measures
only the ``rig simulate`` frame loop (render + PNG write into a temporary directory) of this tree and of DIR, each in
its own process, alternating ``--repeats`` times, and prints frames/s per view (wall and CPU-bound) and the ratio:
machines and their load differ, so a speed-up is a ratio measured in one run.

With ``--stages`` it renders the frames one stage at a time (the GL work finished after each: model pass = MSAA
clear + draw, MSAA resolve, sensor pass = background, composite and noise, readback; then the PNG encoding and the
file write of each image, on this thread) and prints the process CPU per frame pair of each stage: what the two
cores must do per frame pair whatever the overlap.

Measures, for the default rig (procedural Hawk, top + side cameras, tunnel background, 4× MSAA, noise) over
the ``paper-pitch`` scenario:

* **render only**, each view on its own renderer (frames/s per view) and both views together;
* **render + PNG write** through :func:`services.io.run_dir.simulate_run`'s frame loop (GL thread renders while
  a thread pool encodes the PNGs), frames/s per view;

and prints the figures; writes ``bench/out/render.md``. ``--write-figures`` also writes the README pictures
``docs/img/top.png`` and ``docs/img/side.png`` (paper-pitch at t = 0.5 s, pitch +20°, 1280×1024 rendered,
saved at 640×512).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fusion.motion import make_scenario  # noqa: E402
from vision.aircraft import default_aircraft  # noqa: E402
from vision.camera import default_cameras  # noqa: E402
from vision.sim.render import Renderer, RenderSettings, frame_seed  # noqa: E402

WARMUP_FRAMES = 5
"""Frames rendered before timing (shader compilation, first-touch of buffers)."""
FIGURE_T_S = 0.5
"""Frame time of the README figures: paper-pitch at its +20° peak."""
FIGURE_WIDTH_PX = 640


def _render_fps(model: object, cameras: tuple, settings: RenderSettings, n: int) -> tuple[float, float]:
    """(frames/s wall, CPU ms per frame of this process, all threads: llvmpipe's rasteriser threads too)."""
    scen = make_scenario("paper-pitch")
    st = scen.sample(np.arange(n + WARMUP_FRAMES) / 100.0)
    with Renderer(model, cameras, settings) as r:  # type: ignore[arg-type]
        for i in range(WARMUP_FRAMES):
            r.render(st.q_eb[i], st.position_e_m[i], seed=i)
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(WARMUP_FRAMES, WARMUP_FRAMES + n):
            r.render(st.q_eb[i], st.position_e_m[i], seed=frame_seed(1, i, 0))
        return n / (time.perf_counter() - t0), (time.process_time() - c0) / n * 1e3


def _simulate_fps(model: object, width: int, height: int, n: int) -> tuple[float, float, float]:
    """(frame pairs/s of simulate_run's frame loop, CPU ms per pair, MB per image)."""
    from services.io.run_dir import build_rig, simulate_run

    cfg = build_rig(scenario="paper-pitch", duration_s=n / 100.0, width=width, height=height)
    cfg = cfg.with_model(model)  # type: ignore[arg-type]
    with tempfile.TemporaryDirectory(prefix="bench-render-") as tmp:
        res = simulate_run(cfg, tmp, force=True)
        size = sum(p.stat().st_size for p in Path(tmp).glob("*/*.png")) / max(1, 2 * res.n_frames) / 1e6
    return res.frames_per_s, res.render_cpu_s / res.n_frames * 1e3, size


_LOOP_CHILD = """
import json, sys, tempfile
sys.path.insert(0, sys.argv[1])
from services.io.run_dir import build_rig, simulate_run
n, w, h = int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
cfg = build_rig(scenario="paper-pitch", duration_s=n / 100.0, width=w, height=h)
with tempfile.TemporaryDirectory(prefix="bench-render-") as tmp:
    res = simulate_run(cfg, tmp, force=True)
print(json.dumps({"pairs": res.n_frames, "wall_s": res.render_s, "cpu_s": res.render_cpu_s}))
"""


def _loop_in(tree: Path, n: int, width: int, height: int) -> tuple[float, float]:
    """(frame pairs/s wall, CPU s per pair) of ``simulate_run``'s frame loop of the source tree ``tree`` (a child
    process: the two trees' modules cannot share one)."""
    import json
    import subprocess

    out = subprocess.run([sys.executable, "-c", _LOOP_CHILD, str(tree), str(n), str(width), str(height)],
                         capture_output=True, text=True, check=True, cwd=tree).stdout
    r = json.loads(out.strip().splitlines()[-1])
    return r["pairs"] / r["wall_s"], r["cpu_s"] / r["pairs"]


def compare_trees(baseline: Path, n: int, width: int, height: int, repeats: int) -> str:
    """The frame loop of this tree beside ``baseline``'s, alternating; a markdown table with the ratio."""
    trees = {"baseline": baseline.resolve(), "this tree": ROOT}
    runs: dict[str, list[tuple[float, float]]] = {k: [] for k in trees}
    for _ in range(repeats):
        for name, tree in trees.items():
            runs[name].append(_loop_in(tree, n, width, height))
    cores = os.cpu_count() or 1
    best = {k: (max(w for w, _ in v), min(c for _, c in v)) for k, v in runs.items()}
    lines = [f"# `rig simulate` frame loop beside {baseline} ({width}×{height}, {n} frame pairs, best of {repeats})",
             "", "| tree | frames/s per view (wall) | CPU ms per frame pair | frames/s per view, CPU-bound |",
             "|---|---:|---:|---:|"]
    for name, (w, c) in best.items():
        lines.append(f"| {name} | {w:.1f} | {c * 1e3:.1f} | {cores / c:.1f} |")
    (wb, cb), (wn, cn) = best["baseline"], best["this tree"]
    lines += ["", f"Ratio this tree / baseline: wall {wn / wb:.2f}×, CPU-bound {cb / cn:.2f}×. Load average "
              f"{os.getloadavg()[0]:.1f} (wall figures fall when other processes share the {cores} cores).", ""]
    return "\n".join(lines)


def stage_profile(n: int, width: int, height: int, scenario: str, settings: RenderSettings) -> str:
    """CPU (all threads) and wall per frame pair of each stage of the ``rig simulate`` frame loop; markdown."""
    from services.io.png import encode_png_gray
    from services.io.run_dir import build_rig

    cfg = build_rig(scenario=scenario, duration_s=1.0, width=width, height=height, render=settings)
    st = make_scenario(scenario).sample(np.arange(n + WARMUP_FRAMES) / 100.0)
    cpu: dict[str, float] = {}
    wall: dict[str, float] = {}
    clock = [0.0, 0.0]

    def mark(stage: str) -> None:
        w, c = time.perf_counter(), time.process_time()
        cpu[stage] = cpu.get(stage, 0.0) + c - clock[1]
        wall[stage] = wall.get(stage, 0.0) + w - clock[0]
        clock[0], clock[1] = w, c

    load0 = os.getloadavg()[0]
    with Renderer(cfg.model, cfg.cameras, cfg.render) as r, tempfile.TemporaryDirectory(prefix="bench-stages-") as tmp:
        for i in range(n + WARMUP_FRAMES):
            if i == WARMUP_FRAMES:
                cpu.clear()
                wall.clear()
            clock[0], clock[1] = time.perf_counter(), time.process_time()
            images = r.render(st.q_eb[i], st.position_e_m[i], seed=frame_seed(1, i, 0), stage_done=mark)
            for ci, image in enumerate(images):
                clock[0], clock[1] = time.perf_counter(), time.process_time()
                data = encode_png_gray(image)
                mark("PNG encode")
                (Path(tmp) / f"{ci}.png").write_bytes(data)
                mark("file write")
    cores = os.cpu_count() or 1
    total = sum(cpu.values())
    lines = [f"# Where a frame pair's CPU goes ({width}×{height}, {scenario}, {n} frame pairs, stages one at a time, "
             f"{settings.samples}× MSAA, texture_filter {settings.texture_filter})",
             "", "| stage | CPU ms per frame pair | share | wall ms per frame pair |", "|---|---:|---:|---:|"]
    for stage, c in cpu.items():
        lines.append(f"| {stage} | {c / n * 1e3:.1f} | {c / total:.0%} | {wall[stage] / n * 1e3:.1f} |")
    lines += [f"| total | {total / n * 1e3:.1f} | | {sum(wall.values()) / n * 1e3:.1f} |", "",
              f"At most {cores * n / total:.1f} frames/s per view on {cores} idle cores ({cores} / CPU s per pair). "
              f"Load average {load0:.1f} → {os.getloadavg()[0]:.1f}.", ""]
    return "\n".join(lines)


def write_figures(model: object, out_dir: Path) -> list[Path]:
    """README pictures: one paper-pitch frame (t = FIGURE_T_S) per view, rendered at 1280×1024."""
    import cv2

    st = make_scenario("paper-pitch").sample(np.array([FIGURE_T_S]))
    cams = default_cameras(1280, 1024)
    with Renderer(model, cams, RenderSettings()) as r:  # type: ignore[arg-type]
        images = r.render(st.q_eb[0], st.position_e_m[0], seed=frame_seed(1, 50, 0))
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for cam, img in zip(cams, images, strict=True):
        h = round(img.shape[0] * FIGURE_WIDTH_PX / img.shape[1])
        small = cv2.resize(img, (FIGURE_WIDTH_PX, h), interpolation=cv2.INTER_AREA)
        p = out_dir / f"{cam.name}.png"
        cv2.imwrite(str(p), small, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        paths.append(p)
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60, help="timed frames per measurement (default 60)")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=1024)
    ap.add_argument("--write-figures", action="store_true", help="write docs/img/top.png and docs/img/side.png")
    ap.add_argument("--baseline", type=Path, help="another source tree: time both trees' frame loops, give the ratio")
    ap.add_argument("--repeats", type=int, default=2, help="alternations with --baseline (default 2; best kept)")
    ap.add_argument("--stages", action="store_true", help="CPU per frame pair of each stage of the frame loop")
    ap.add_argument("--scenario", default="paper-pitch", help="scenario of --stages (default paper-pitch)")
    ap.add_argument("--samples", type=int, default=RenderSettings.samples, help="MSAA samples of --stages")
    ap.add_argument("--texture-filter", default=RenderSettings.texture_filter, help="texture_filter of --stages")
    args = ap.parse_args()
    if args.stages:
        settings = RenderSettings(samples=args.samples, texture_filter=args.texture_filter)
        print(stage_profile(args.frames, args.width, args.height, args.scenario, settings))
        return
    if args.baseline is not None:
        print(compare_trees(args.baseline, args.frames, args.width, args.height, args.repeats))
        return

    t0 = time.perf_counter()
    model = default_aircraft()
    t_model = time.perf_counter() - t0
    cams = default_cameras(args.width, args.height)
    settings = RenderSettings()
    t0 = time.perf_counter()
    Renderer(model, cams, settings).close()
    t_setup = time.perf_counter() - t0

    load0 = os.getloadavg()[0]
    per_view = {c.name: _render_fps(model, (c,), settings, args.frames) for c in cams}
    both = _render_fps(model, cams, settings, args.frames)
    msaa1 = _render_fps(model, cams, RenderSettings(samples=1), args.frames)
    sim_pairs, sim_cpu, mb = _simulate_fps(model, args.width, args.height, args.frames)
    load1 = os.getloadavg()[0]

    with Renderer(model, cams[:1], settings) as r:
        gl = r.ctx.info.get("GL_RENDERER", "?")
    cores = os.cpu_count() or 1
    rows = [
        ("render only, top view alone", per_view["top"], per_view["top"][1], 1),
        ("render only, side view alone", per_view["side"], per_view["side"][1], 1),
        ("render only, both views (per view)", both, both[1], 2),
        ("render only, both views, 1× MSAA (per view)", msaa1, msaa1[1], 2),
        ("render + PNG write, `rig simulate` loop (per view)", (sim_pairs, sim_cpu), sim_cpu, 2),
    ]
    lines = [
        f"# Render speed ({args.width}×{args.height} per view, {args.frames} frames, paper-pitch)",
        "",
        f"Machine: {cores} cores, {platform.machine()}, GL: {gl}. Model build {t_model:.1f} s, renderer setup "
        f"{t_setup:.1f} s (once per run). Load average {load0:.1f} → {load1:.1f} during the measurement: wall "
        "figures are lower when other processes share the cores; the CPU-bound figure is "
        f"{cores} cores / (CPU s per frame), i.e. what the cores give with nothing else running (llvmpipe "
        "and the PNG threads use both cores).",
        "",
        "| measurement | frames/s per view (wall) | CPU ms per render call (1 or 2 images) "
        "| frames/s per view, CPU-bound |",
        "|---|---:|---:|---:|",
        *[f"| {a} | {w[0]:.1f} | {cpu:.1f} | {cores * 1e3 / cpu:.1f} |" for a, w, cpu, _ in rows],
        "",
        f"PNG size ≈ {mb:.2f} MB per image (lossless: Up filter, ISA-L level 1, services/io/png.py).",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    out = ROOT / "bench" / "out"
    out.mkdir(parents=True, exist_ok=True)
    (out / "render.md").write_text(text, encoding="utf-8")
    if args.write_figures:
        for p in write_figures(model, ROOT / "docs" / "img"):
            print(f"wrote {p.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
