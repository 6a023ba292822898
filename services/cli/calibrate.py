"""`rig calibrate`: print a board, calibrate a camera's intrinsics, the pose of one camera relative to another,
and place a camera in the rig frame; each writes ``[cameras.NAME]`` of a rig file.

The command line parses and prints; detection and estimation are :mod:`vision.calibration`, the rig-file
writer :mod:`services.io.calibration`.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from fusion.errors import RigInputError

__all__ = ["app", "register"]

app = typer.Typer(name="calibrate", no_args_is_help=True, add_completion=False,
                  help="Camera calibration: print a board; intrinsics, relative pose and placement of the rig "
                       "cameras from board photos; writes \\[cameras.NAME] of the rig file.")

_BOARD_HELP = ("Board: chessboard:COLSxROWS:SQUARE_M (inner corners), charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT"
               "[:legacy] (squares), or a board .toml file.")


def _warn(msg: str) -> None:
    print(f"rig calibrate: {msg}", file=sys.stderr)


def _detect_files(board: Any, paths: Sequence[Path], what: str) -> list[tuple[str, Any, tuple[int, int]]]:
    """(file label, detection, image size) of every file, in order (an unreadable file gets a failed detection,
    so that simultaneous pairs stay paired); skipped files reported on stderr."""
    from services.io.calibration import read_gray
    from vision.calibration.detect import detect_board, failed_detection

    out = []
    for p in paths:
        img = read_gray(p)
        if img is None:
            det = failed_detection("not an image file OpenCV can read")
            size = (0, 0)
        else:
            det = detect_board(board, img)
            size = (img.shape[1], img.shape[0])
        if not det.ok:
            _warn(f"{what}: skipped {p}: {det.reason}")
        out.append((str(p), det, size))
    return out


def _camera_intrinsics(rig: Path, name: str) -> tuple[np.ndarray, np.ndarray, tuple[int, int], dict[str, Any]]:
    from services.io.calibration import rig_camera

    table = rig_camera(rig, name)
    lacking = [k for k in ("K", "dist", "width", "height") if k not in table]
    if lacking:
        raise RigInputError(f"{rig} [cameras.{name}]: no intrinsics yet ({', '.join(lacking)} missing); run "
                            f"`rig calibrate intrinsics --camera {name}` first")
    try:
        K = np.asarray(table["K"], dtype=np.float64).reshape(3, 3)
        dist = np.asarray(table["dist"], dtype=np.float64).reshape(5)
    except (TypeError, ValueError):
        raise RigInputError(f"{rig} [cameras.{name}]: K must be 3×3 and dist 5 numbers") from None
    return K, dist, (int(table["width"]), int(table["height"])), table


def _report_update(upd: Any, name: str, keys: str) -> None:
    verb = "created" if upd.created else "updated"
    print(f"rig calibrate: {verb} {upd.path} [cameras.{name}] ({keys})")
    if upd.incomplete:
        print(f"rig calibrate: the rig file is not complete yet: {upd.incomplete}")


def _parse_pose(text: str) -> tuple[np.ndarray, np.ndarray]:
    from fusion.conventions import matrix_from_euler

    parts = text.split(",")
    try:
        vals = [float(v) for v in parts]
    except ValueError:
        vals = []
    if len(vals) != 6 or not all(math.isfinite(v) for v in vals):
        raise RigInputError(f"--board-pose {text!r}: expected ROLL,PITCH,YAW,N,E,D (degrees, metres)")
    R_eb = matrix_from_euler(np.radians(vals[:3]))
    return np.asarray(R_eb, dtype=np.float64), np.asarray(vals[3:], dtype=np.float64)


def _split_camera_glob(text: str, option: str) -> tuple[str, str]:
    name, sep, pattern = text.partition(":")
    if not sep or not name or not pattern:
        raise RigInputError(f"{option} {text!r}: expected NAME:GLOB, e.g. top:shared/top/*.png")
    return name, pattern


@app.command("board")
def board_cmd(
    board: Annotated[str, typer.Option(help=_BOARD_HELP)],
    out: Annotated[Path, typer.Option(help="PNG file to write (print it at 100 % scale).")],
    dpi: Annotated[int, typer.Option(help="Printer resolution, dots per inch.")] = 300,
) -> None:
    """Write a printable board image at the given resolution (the PNG carries the DPI, so a print at 100 %
    scale has the board's square size)."""
    from PIL import Image

    from vision.calibration.boards import board_image, load_board

    b = load_board(board)
    if not 72 <= dpi <= 2400:
        raise RigInputError(f"--dpi {dpi}: expected 72..2400")
    px = round(b.square_m / 0.0254 * dpi)
    if px < 8:
        raise RigInputError(f"--dpi {dpi}: a {b.square_m * 1000:g} mm square would be {px} px; raise --dpi")
    img, _ = board_image(b, px, margin_squares=0.5)
    if out.suffix.lower() != ".png":
        raise RigInputError(f"--out {out}: expected a .png file")
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).save(out, dpi=(dpi, dpi))
    w_mm, h_mm = img.shape[1] / dpi * 25.4, img.shape[0] / dpi * 25.4
    print(f"rig calibrate: {b.spec} → {out}: {img.shape[1]}×{img.shape[0]} px at {dpi} dpi = {w_mm:.1f} × "
          f"{h_mm:.1f} mm; print at 100 % and check one square measures {px / dpi * 25.4:.2f} mm "
          f"(use the measured size in the board spec)")


@app.command("intrinsics")
def intrinsics_cmd(
    images: Annotated[list[str], typer.Argument(help="Board photos of this camera (files or glob patterns).")],
    rig: Annotated[Path, typer.Option(help="Rig file to write \\[cameras.NAME] into (created if absent).")],
    camera: Annotated[str, typer.Option(help="Camera name (top or side).")],
    board: Annotated[str, typer.Option(help=_BOARD_HELP)],
    fix_k3: Annotated[bool, typer.Option(help="Estimate k1, k2, p1, p2 only (k3 = 0).")] = False,
    coverage: Annotated[Path | None, typer.Option(
        help="Write the coverage picture here (default: next to the rig file when the coverage is poor).")] = None,
    corners: Annotated[Path | None, typer.Option(
        help="Directory to write each view with its detected corners marked.")] = None,
) -> None:
    """Calibrate one camera's intrinsics (K, dist = k1, k2, p1, p2, k3) from photos of the board; writes K,
    dist, width, height into \\[cameras.NAME]. Views without a usable board and outlier views are skipped with
    a message naming the file."""
    import cv2

    from services.io.calibration import check_camera_name, expand_images, update_rig_camera
    from services.io.calibration import read_gray as _read
    from vision.calibration.boards import load_board
    from vision.calibration.intrinsics import (
        PARAM_NAMES,
        IntrinsicsSettings,
        calibrate_intrinsics,
        corners_image,
        coverage_image,
    )

    check_camera_name(camera)
    b = load_board(board)
    paths = expand_images(images, "intrinsics")
    found = _detect_files(b, paths, "intrinsics")
    res = calibrate_intrinsics([(label, d) for label, d, _ in found], IntrinsicsSettings(fix_k3=fix_k3))
    for v in res.dropped:
        _warn(f"intrinsics: dropped outlier view {v.label}: reprojection RMS {v.rms_px:.2f} px")
    n_ok = sum(1 for _, d, _ in found if d.ok)
    print(f"rig calibrate: camera {camera}: {len(res.views)} views used of {len(paths)} images "
          f"({len(paths) - n_ok} without a usable board, {len(res.dropped)} outliers), "
          f"{sum(v.n_corners for v in res.views)} corners, reprojection RMS {res.rms_px:.3f} px")
    print("  view RMS px: " + ", ".join(f"{Path(v.label).name} {v.rms_px:.3f}" for v in res.views))
    sig = res.sigma_by_name
    vals = {"fx": res.K[0, 0], "fy": res.K[1, 1], "cx": res.K[0, 2], "cy": res.K[1, 2],
            **{n: float(res.dist[i]) for i, n in enumerate(PARAM_NAMES[4:])}}
    for n in PARAM_NAMES:
        unit = " px" if n in ("fx", "fy", "cx", "cy") else ""
        print(f"  {n:>2} = {vals[n]:12.6g}{unit} ± {sig[n]:.3g}{unit} (1σ)")
    cov_path = coverage
    if not res.coverage_ok:
        cov_path = coverage or rig.with_name(f"coverage_{camera}.png")
        _warn(f"intrinsics: warning: the corners cover only {100 * res.coverage:.0f}% of the image; the lens "
              f"distortion near the edges is extrapolated — add views with the board near the edges and corners "
              f"(coverage picture: {cov_path})")
    else:
        print(f"  coverage {100 * res.coverage:.0f}% of the image cells")
    kept = {v.label for v in res.views}
    if cov_path is not None:
        cov_path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(cov_path), coverage_image([d for lbl, d, _ in found if lbl in kept], res.width, res.height))
        print(f"  coverage picture → {cov_path}")
    if corners is not None:
        corners.mkdir(parents=True, exist_ok=True)
        for label, d, _ in found:
            if d.ok:
                img = _read(Path(label))
                if img is not None:
                    cv2.imwrite(str(corners / f"{Path(label).stem}_corners.png"), corners_image(img, d))
        print(f"  detected corners drawn → {corners}/")
    upd = update_rig_camera(rig, camera, {"width": res.width, "height": res.height, "K": res.K.tolist(),
                                          "dist": [float(v) for v in res.dist]})
    _report_update(upd, camera, "K, dist, width, height")


@app.command("relative")
def relative_cmd(
    rig: Annotated[Path, typer.Option(help="Rig file with both cameras' intrinsics.")],
    board: Annotated[str, typer.Option(help=_BOARD_HELP)],
    from_: Annotated[str, typer.Option("--from", help="Reference camera and its photos: NAME:GLOB.")],
    to: Annotated[str, typer.Option(help="Camera to place and its simultaneous photos: NAME:GLOB.")],
) -> None:
    """The pose of camera `to` relative to camera `from` from simultaneous photos (paired in sorted order;
    pairs where either view misses the board are skipped), intrinsics fixed. Keeps `from`'s pose in the rig
    frame and writes `to`'s R_ce, t_ce_m."""
    from services.io.calibration import check_camera_name, expand_images, update_rig_camera
    from vision.calibration.boards import load_board
    from vision.calibration.extrinsics import chain_pose, relative_pose, rotation_angle_deg

    b = load_board(board)
    if not b.pose_unique:
        raise RigInputError(f"--board {b.spec}: a chessboard's corner order is ambiguous under a half turn, so two "
                            "cameras may number its corners differently; use a ChArUco board for relative poses")
    name_f, pat_f = _split_camera_glob(from_, "--from")
    name_t, pat_t = _split_camera_glob(to, "--to")
    check_camera_name(name_f, "--from")
    check_camera_name(name_t, "--to")
    if name_f == name_t:
        raise RigInputError(f"--from and --to name the same camera {name_f!r}")
    K_f, d_f, size_f, table_f = _camera_intrinsics(rig, name_f)
    K_t, d_t, _, _ = _camera_intrinsics(rig, name_t)
    if "R_ce" not in table_f or "t_ce_m" not in table_f:
        raise RigInputError(f"{rig} [cameras.{name_f}]: no pose yet (R_ce, t_ce_m); place it first with "
                            f"`rig calibrate place --camera {name_f}`")
    files_f = expand_images([pat_f], "--from")
    files_t = expand_images([pat_t], "--to")
    if len(files_f) != len(files_t):
        raise RigInputError(f"--from matches {len(files_f)} image(s), --to {len(files_t)}: the photos must be "
                            "simultaneous pairs (paired in sorted order)")
    det_f = _detect_files(b, files_f, f"relative {name_f}")
    det_t = _detect_files(b, files_t, f"relative {name_t}")
    pairs = []
    for (lf, df, _), (lt, dt, _) in zip(det_f, det_t, strict=False):
        if df.ok and dt.ok:
            pairs.append((f"{Path(lf).name}+{Path(lt).name}", df, dt))
        else:
            _warn(f"relative: skipped pair {lf} + {lt}: the board is not usable in "
                  f"{'both views' if not (df.ok or dt.ok) else (lf if not df.ok else lt)}")
    res = relative_pose(K_f, d_f, K_t, d_t, pairs, size_f)
    for label, rms in res.dropped:
        _warn(f"relative: dropped outlier pair {label}: reprojection RMS {rms:.2f} px")
    R_f = np.asarray(table_f["R_ce"], dtype=np.float64)
    t_f = np.asarray(table_f["t_ce_m"], dtype=np.float64)
    R_t, t_t = chain_pose(R_f, t_f, res.R_tf, res.t_tf_m)
    print(f"rig calibrate: {name_t} relative to {name_f}: {len(res.pairs)} pairs, reprojection RMS "
          f"{res.rms_px:.3f} px")
    print(f"  rotation {rotation_angle_deg(res.R_tf):.4f}° ± {res.sigma_rotation_deg:.4f}° (1σ), baseline "
          f"{res.baseline_m * 1000:.2f} mm ± {res.sigma_baseline_m * 1000:.2f} mm (1σ)")
    centre = -R_t.T @ t_t
    print(f"  {name_t} centre in the rig frame (N, E, D): {', '.join(f'{v:.4f}' for v in centre)} m")
    upd = update_rig_camera(rig, name_t, {"R_ce": R_t.tolist(), "t_ce_m": [float(v) for v in t_t]})
    _report_update(upd, name_t, "R_ce, t_ce_m")


@app.command("place")
def place_cmd(
    image: Annotated[Path, typer.Argument(help="One photo of the board at the known pose.")],
    rig: Annotated[Path, typer.Option(help="Rig file with the camera's intrinsics.")],
    board: Annotated[str, typer.Option(help=_BOARD_HELP)],
    board_pose: Annotated[str, typer.Option(
        help="Board pose in the rig frame (NED at the centre of rotation): ROLL,PITCH,YAW (degrees, z-y-x, board "
             "→ rig) and N,E,D of the board origin (m).")],
    camera: Annotated[str, typer.Option(help="Camera name (top or side).")],
) -> None:
    """Place a camera in the rig frame from one photo of a board at a known pose (e.g. fixed to the model
    mount); writes its R_ce, t_ce_m. Place the other camera the same way or with `rig calibrate relative`."""
    from services.io.calibration import check_camera_name, read_gray, update_rig_camera
    from vision.calibration.boards import load_board
    from vision.calibration.detect import detect_board
    from vision.calibration.extrinsics import place_camera

    b = load_board(board)
    if not b.pose_unique:
        raise RigInputError(f"--board {b.spec}: a chessboard's corner order is ambiguous under a half turn, so it "
                            "cannot give a camera's pose; use a ChArUco board")
    check_camera_name(camera)
    R_eb, p_e = _parse_pose(board_pose)
    K, dist, size, _ = _camera_intrinsics(rig, camera)
    if not image.is_file():
        raise RigInputError(f"{image}: image file not found")
    img = read_gray(image)
    if img is None:
        raise RigInputError(f"{image}: not an image file OpenCV can read")
    if (img.shape[1], img.shape[0]) != size:
        raise RigInputError(f"{image}: {img.shape[1]}×{img.shape[0]} px, but camera {camera} is calibrated at "
                            f"{size[0]}×{size[1]}")
    det = detect_board(b, img)
    if not det.ok:
        raise RigInputError(f"{image}: {det.reason}")
    res = place_camera(K, dist, det, R_eb, p_e)
    print(f"rig calibrate: camera {camera} placed from {image} ({res.n_corners} corners, reprojection RMS "
          f"{res.rms_px:.3f} px)")
    print(f"  centre in the rig frame (N, E, D): {', '.join(f'{v:.4f}' for v in res.center_e_m)} m "
          f"± {res.sigma_position_m * 1000:.2f} mm, rotation ± {res.sigma_rotation_deg:.4f}° (1σ)")
    upd = update_rig_camera(rig, camera, {"R_ce": res.R_ce.tolist(), "t_ce_m": [float(v) for v in res.t_ce_m]})
    _report_update(upd, camera, "R_ce, t_ce_m")


def register(parent: typer.Typer) -> None:
    """Add `rig calibrate ...`."""
    parent.add_typer(app, name="calibrate")
