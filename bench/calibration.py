"""Calibration loop at full size: simulate a paper-pitch run with board photos (`rig simulate --calibration`),
calibrate both cameras with `rig calibrate` into a copy of the run's rig file, then run `rig vision` with the
true and with the calibrated cameras and compare.

    .venv/bin/python bench/calibration.py [--out DIR] [--board SPEC] [--width W --height H] [--duration S]

Prints, per camera, the errors of fx, fy (%), cx, cy (px), rotation (deg) and camera centre (mm) against the
simulator's true cameras, and the vision RMS (deg, pitch and all axes) with true and calibrated cameras.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RIG = [sys.executable, "-c", "from services.cli import main; main()"]

TARGETS = {"fx_pct": 0.1, "fy_pct": 0.1, "cx_px": 0.5, "cy_px": 0.5, "rotation_deg": 0.02, "centre_mm": 1.0}


def rig(*args: str, cwd: Path) -> str:
    t0 = time.perf_counter()
    proc = subprocess.run([*RIG, *args], cwd=cwd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        sys.exit(f"rig {' '.join(args)} failed:\n{proc.stderr}")
    print(f"  rig {args[0]} {args[1] if len(args) > 1 else ''} ({time.perf_counter() - t0:.1f} s)", flush=True)
    return proc.stdout + proc.stderr


def camera_errors(cal_path: Path, truth_path: Path) -> dict[str, dict[str, float]]:
    sys.path.insert(0, str(ROOT))
    from services.rigfile import load_rig
    from vision.calibration.extrinsics import rotation_angle_deg
    from vision.camera import Camera

    cal = load_rig(cal_path)
    truth = tomllib.loads(truth_path.read_text())["cameras"]
    out = {}
    for c in cal.cameras:
        t = Camera.from_dict(truth[c.name])
        out[c.name] = {
            "fx_pct": 100 * (c.K[0, 0] / t.K[0, 0] - 1), "fy_pct": 100 * (c.K[1, 1] / t.K[1, 1] - 1),
            "cx_px": c.K[0, 2] - t.K[0, 2], "cy_px": c.K[1, 2] - t.K[1, 2],
            "rotation_deg": rotation_angle_deg(c.R_ce @ t.R_ce.T),
            "centre_mm": 1000 * float(np.linalg.norm(c.center_e_m - t.center_e_m)),
        }
    # the pose of side relative to top (what `rig calibrate relative` estimates): x_side = R x_top + t
    c_top, c_side = cal.cameras
    t_top, t_side = Camera.from_dict(truth["top"]), Camera.from_dict(truth["side"])
    R_est, R_true = c_side.R_ce @ c_top.R_ce.T, t_side.R_ce @ t_top.R_ce.T
    tr_est = c_side.t_ce_m - R_est @ c_top.t_ce_m
    tr_true = t_side.t_ce_m - R_true @ t_top.t_ce_m
    out["side_from_top"] = {"rotation_deg": rotation_angle_deg(R_est @ R_true.T),
                            "translation_mm": 1000 * float(np.linalg.norm(tr_est - tr_true)),
                            "baseline_mm": 1000 * float(np.linalg.norm(tr_est) - np.linalg.norm(tr_true))}
    return out


def picture(calib_dir: Path, board_spec: str, path: Path) -> None:
    """Detected corners on one top view (a full-resolution crop), the coverage of all top views, and of the
    first two only (red cells: no corner there: the distortion there is extrapolated)."""
    import cv2

    sys.path.insert(0, str(ROOT))
    from vision.calibration import corners_image, coverage_image, detect_board, load_board

    board = load_board(board_spec)
    files = sorted((calib_dir / "top").glob("*.png"))
    dets = [detect_board(board, cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)) for f in files]
    first = next(i for i, d in enumerate(dets) if d.ok)
    img = cv2.imread(str(files[first]), cv2.IMREAD_GRAYSCALE)
    marked = corners_image(img, dets[first])
    h, w = img.shape
    cx, cy = (int(v) for v in dets[first].image_points_px.mean(axis=0))
    x0, y0 = min(max(0, cx - w // 4), w // 2), min(max(0, cy - h // 4), h // 2)
    crop = marked[y0:y0 + h // 2, x0:x0 + w // 2]
    ok = [d for d in dets if d.ok]
    all_cov = coverage_image(ok, w, h)
    few_cov = coverage_image(ok[:2], w, h)
    tiles = [cv2.resize(t, (w // 2, h // 2), interpolation=cv2.INTER_AREA) for t in (crop, all_cov, few_cov)]
    path.parent.mkdir(parents=True, exist_ok=True)
    from PIL import Image

    rgb = cv2.cvtColor(cv2.hconcat(tiles), cv2.COLOR_BGR2RGB)
    Image.fromarray(rgb).quantize(colors=64).save(path, optimize=True)  # a 64-colour PNG: ~5× smaller
    print(f"  picture → {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("/tmp/rig-bench-calibration"))
    ap.add_argument("--board", default="charuco:16x12:0.045:0.034:DICT_5X5_250")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=1024)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--camera-rate", type=float, default=25.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--picture", type=Path, default=None,
                    help="Write the README picture (detected corners, coverage of all views and of too few views).")
    args = ap.parse_args()
    out: Path = args.out
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    b = args.board
    print(f"calibration loop: {args.width}×{args.height}, board {b}")
    rig("simulate", "--scenario", "paper-pitch", "--duration", str(args.duration), "--camera-rate",
        str(args.camera_rate), "--width", str(args.width), "--height", str(args.height), "--seed", str(args.seed),
        "--out", "run", "--calibration", b, "--quiet", cwd=out)
    run = out / "run"
    cal = out / "calibrated.toml"
    shutil.copyfile(run / "rig.toml", cal)  # the run's rig, cameras to be replaced by calibrated ones
    logs = []
    for cam in ("top", "side"):
        logs.append(rig("calibrate", "intrinsics", "--rig", str(cal), "--camera", cam, "--board", b,
                        "--coverage", str(out / f"coverage_{cam}.png"), "--corners", str(out / f"corners_{cam}"),
                        f"run/calibration/{cam}/*.png", cwd=out))
    truth = tomllib.loads((run / "calibration/truth.toml").read_text())
    pose = next(v["board_pose"] for v in truth["views"] if v["kind"] == "place")
    logs.append(rig("calibrate", "place", "--rig", str(cal), "--board", b, "--board-pose", pose, "--camera", "top",
                    "run/calibration/place/top.png", cwd=out))
    logs.append(rig("calibrate", "relative", "--rig", str(cal), "--board", b, "--from",
                    "top:run/calibration/shared/top/*.png", "--to", "side:run/calibration/shared/side/*.png",
                    cwd=out))
    (out / "calibrate.log").write_text("\n".join(logs))
    errs = camera_errors(cal, run / "calibration/truth.toml")
    if args.picture is not None:
        picture(run / "calibration", b, args.picture)
    rig("vision", "run", "--out", "vision_true.csv", "--quiet", cwd=out)
    rig("vision", "run", "--rig", str(cal), "--out", "vision_calibrated.csv", "--quiet", cwd=out)
    rms = {}
    for label in ("true", "calibrated"):
        proc = subprocess.run([*RIG, "evaluate", "--truth", "run/truth.csv", "--estimate", f"vision_{label}.csv",
                               "--json"], cwd=out, capture_output=True, text=True, check=True)
        rms[label] = json.loads(proc.stdout)
    print("\ncamera   fx %     fy %     cx px    cy px    rot deg   centre mm")
    rel = errs.pop("side_from_top")
    for cam, e in errs.items():
        print(f"{cam:6} " + " ".join(f"{e[k]:+8.4f}" for k in TARGETS) + "   " +
              ("ok" if all(abs(e[k]) <= TARGETS[k] for k in TARGETS) else "MISS"))
    print("target " + " ".join(f"{TARGETS[k]:8.4f}" for k in TARGETS))
    print(f"side relative to top: rotation {rel['rotation_deg']:.4f}°, translation {rel['translation_mm']:.3f} mm "
          f"(baseline {rel['baseline_mm']:+.3f} mm)")
    errs["side_from_top"] = rel
    (out / "figures.json").write_text(json.dumps({"cameras": errs, "vision": rms}, indent=1))
    print("\nvision RMS (deg)   " + "  ".join(f"{ax:>7}" for ax in ("roll", "pitch", "yaw", "total")))
    for label, rep in rms.items():
        vals = [rep["angle_deg"][ax]["rms"] for ax in ("roll", "pitch", "yaw")] + [rep["total_angle_deg"]["rms"]]
        print(f"{label + ' cameras':18} " + "  ".join(f"{v:7.4f}" for v in vals))
    ratio = rms["calibrated"]["total_angle_deg"]["rms"] / rms["true"]["total_angle_deg"]["rms"]
    print(f"calibrated / true: {ratio:.3f} (target <= 1.25)")


if __name__ == "__main__":
    main()
