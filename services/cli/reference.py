"""`rig reference`: capture, show and check the rig's stored reference (vision.reference) — the directory
named by rig.toml's ``[reference]`` that every vision process measures absolute attitude against."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from numpy.typing import NDArray

from fusion.errors import RigInputError

__all__ = ["add_reference_table", "capture", "register"]

_DEFAULT_DIR = "reference"


def _triplet(text: str, what: str) -> NDArray[np.float64]:
    parts = [p.strip() for p in text.split(",")]
    try:
        vals = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise RigInputError(f"{what}: expected three comma-separated numbers, got {text!r}") from None
    if vals.shape != (3,) or not np.all(np.isfinite(vals)):
        raise RigInputError(f"{what}: expected three finite comma-separated numbers, got {text!r}")
    return vals


def _frame_pair(rigfile: Any, run: Path | None, frame: int, images: Sequence[Path] | None) -> tuple[
        list[NDArray[np.uint8]], str]:
    import cv2

    names = [c.name for c in rigfile.cameras]
    if images:
        if run is not None:
            raise RigInputError("give --run (with --frame) or --image per camera, not both")
        if len(images) != len(names):
            raise RigInputError(f"--image: expected {len(names)} images ({', '.join(names)} in that order), got "
                                f"{len(images)}")
        paths = list(images)
        source = ", ".join(str(p) for p in paths)
    else:
        run_dir = run if run is not None else rigfile.run_dir
        if run_dir is None:
            raise RigInputError("give --run DIR (a run or recording directory) or --image per camera")
        from services.io.frames import read_frames_csv

        rows = read_frames_csv(run_dir, names)
        if not 0 <= frame < len(rows):
            raise RigInputError(f"--frame {frame}: {run_dir}/frames.csv has frames 0..{len(rows) - 1}")
        paths = list(rows[frame][2])
        source = f"{run_dir} frame {frame} (t = {rows[frame][1]:g} s)"
    out: list[NDArray[np.uint8]] = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) if Path(p).is_file() else None
        if img is None:
            raise RigInputError(f"{p}: image missing or unreadable")
        out.append(np.asarray(img, dtype=np.uint8))
    return out, source


def add_reference_table(rig_path: Path, reference_path: str) -> bool:
    """Append ``[reference] path = ...`` to the rig file if it has no ``[reference]`` yet (the rest of the
    file untouched). Returns True if the file was changed."""
    import tomllib

    text = rig_path.read_text(encoding="utf-8")
    if "reference" in tomllib.loads(text):
        return False
    sep = "" if text.endswith("\n") or not text else "\n"
    rig_path.write_text(f'{text}{sep}\n[reference]\npath = "{reference_path}"\n', encoding="utf-8")
    return True


def capture(*, rig: Path, attitude_deg: NDArray[np.float64], position_m: NDArray[np.float64],
            run: Path | None = None, frame: int = 0, images: Sequence[Path] | None = None,
            out: Path | None = None, register_pose: bool = True, photometric: bool = True) -> tuple[Path, Any]:
    """Implementation of `rig reference capture`: (reference.json path, the reference)."""
    from fusion.conventions import quaternion_from_euler
    from services.rigfile import load_rig
    from vision.reference import capture_reference, save_reference

    rigfile = load_rig(rig)
    imgs, source = _frame_pair(rigfile, run, frame, images)
    q_nominal = quaternion_from_euler(np.radians(attitude_deg))
    q, p = q_nominal, position_m
    registration: dict[str, Any] = {"registered": False, "message": "not run (--no-register)"}
    if register_pose:
        from vision.registration import RegistrationSettings, register_model

        reg = register_model(rigfile.cameras, rigfile.model, imgs, q_nominal, position_m,
                             RegistrationSettings(photometric=photometric))
        if not reg.converged:
            raise RigInputError(f"model registration did not converge: {reg.message} (check the attitude and "
                                f"position given, or capture with --no-register)")
        q, p = np.asarray(reg.q_eb, dtype=np.float64), np.asarray(reg.p_e_m, dtype=np.float64)
        registration = {"registered": True, "sigma_rot_deg": np.asarray(reg.sigma_rot_deg).tolist(),
                        "sigma_pos_m": np.asarray(reg.sigma_pos_m).tolist(),
                        "residual_px": np.asarray(reg.residual_px).tolist(), "method": reg.method,
                        "patch_residual_px": list(reg.patch_residual_px), "n_patches": list(reg.n_patches),
                        "message": str(reg.message)}
    ref = capture_reference(rigfile.cameras, rigfile.model, imgs, q, p, given_attitude_deg=attitude_deg,
                            registration=registration, source=source)
    if out is not None:
        ref_dir = out.resolve()
    elif rigfile.reference_dir is not None:
        ref_dir = rigfile.reference_dir
    else:
        ref_dir = (rig.resolve().parent / _DEFAULT_DIR).resolve()
    path = save_reference(ref, ref_dir)
    if rigfile.reference_path is None:
        try:
            rel = str(ref_dir.relative_to(rig.resolve().parent))
        except ValueError:
            rel = str(ref_dir)
        add_reference_table(rig, rel)
    return path, ref


def _show(ref: Any, ref_dir: Path) -> None:
    print(f"rig reference {ref_dir}")
    print(f"  source            {ref.source or '-'}")
    print(f"  attitude given    roll {ref.given_attitude_deg[0]:+.4f}°  pitch {ref.given_attitude_deg[1]:+.4f}°  "
          f"yaw {ref.given_attitude_deg[2]:+.4f}°")
    e = ref.euler_deg
    print(f"  model pose        roll {e[0]:+.4f}°  pitch {e[1]:+.4f}°  yaw {e[2]:+.4f}°  centre "
          f"{', '.join(f'{x:+.4f}' for x in ref.p_e_m)} m (NED)")
    reg = ref.registration
    if reg.get("registered"):
        print(f"  registration      {reg.get('method', 'outline')}: 1σ rotation {reg.get('sigma_rot_deg')} deg, "
              f"position {reg.get('sigma_pos_m')} m, outline residual {reg.get('residual_px')} px"
              + (f", patch residual {reg.get('patch_residual_px')} px" if reg.get("patch_residual_px") else ""))
        if reg.get("method") != "photometric" and "photometric stage not used" in str(reg.get("message", "")):
            print(f"                    {reg['message'].split('; photometric stage not used ', 1)[1]}")
    else:
        print(f"  registration      none ({reg.get('message', 'pose as given')})")
    for name, (X, _), (d, _) in zip(ref.camera_names, ref.points, ref.keyframe, strict=True):
        print(f"  {name:<6}            {len(X)} surface points, {len(d)} keyframe features")


def register(app: typer.Typer) -> None:
    """Add `rig reference capture|show|check`."""
    ref_app = typer.Typer(help="The rig's stored reference (rig.toml \\[reference]): what vision measures "
                               "absolute attitude against, at any start.", no_args_is_help=True)
    app.add_typer(ref_app, name="reference")

    @ref_app.command("capture")
    def capture_cmd(
        rig: Annotated[Path, typer.Option(help="Rig file (cameras, model); gets a \\[reference] table if it "
                                               "has none.")],
        attitude: Annotated[str, typer.Option(help="The model's attitude in the frame pair: 'ROLL,PITCH,YAW' "
                                                   "degrees (e.g. level on the sting by inclinometer).")],
        position: Annotated[str, typer.Option(help="Centre of rotation: 'N,E,D' earth metres.")] = "0,0,0",
        run: Annotated[Path | None, typer.Option(help="Run or recording directory with frames.csv (default: "
                                                      "the rig file's directory).")] = None,
        frame: Annotated[int, typer.Option(help="Frame index in the run's frames.csv.")] = 0,
        image: Annotated[list[Path] | None, typer.Option(help="Instead of --run: one image per camera, top "
                                                              "then side (give twice).")] = None,
        out: Annotated[Path | None, typer.Option(help="Reference directory (default: \\[reference] path, "
                                                      "else 'reference' next to the rig file).")] = None,
        register_pose: Annotated[bool, typer.Option(
            "--register/--no-register", help="Refine the model's 6-DOF pose by registering the mesh's outline "
                                             "to both views (docs/vision.md, Model registration).")] = True,
        photometric: Annotated[bool, typer.Option(
            "--photometric/--outline-only", help="After the outline, refine the pose against the model's "
                                                 "textured appearance (kept only where it fits the images).")] = True,
    ) -> None:
        """Capture the rig reference from one frame pair at a known attitude: reference images, model pose,
        surface points with body coordinates, re-acquisition keyframe."""
        path, ref = capture(rig=rig, attitude_deg=_triplet(attitude, "--attitude"),
                            position_m=_triplet(position, "--position"), run=run, frame=frame, images=image,
                            out=out, register_pose=register_pose, photometric=photometric)
        _show(ref, path.parent)

    @ref_app.command("show")
    def show_cmd(rig: Annotated[Path, typer.Option(help="Rig file with a \\[reference] table.")]) -> None:
        """Print the stored reference of a rig file."""
        from services.rigfile import load_rig
        from vision.reference import load_reference

        rigfile = load_rig(rig)
        if rigfile.reference_dir is None:
            raise RigInputError(f"{rig}: no [reference] table (capture one with `rig reference capture`)")
        _show(load_reference(rigfile.reference_dir), rigfile.reference_dir)

    @ref_app.command("check")
    def check_cmd(
        rig: Annotated[Path, typer.Option(help="Rig file with a \\[reference] table.")],
        run: Annotated[Path | None, typer.Option(help="Also measure this run's frame (default: the reference's "
                                                      "own frame pair).")] = None,
        frame: Annotated[int, typer.Option(help="Frame index in the run's frames.csv.")] = 0,
    ) -> None:
        """Check the stored reference against the rig file (same model and cameras) and measure one frame pair
        against it by re-acquisition (exit 1 if the measurement is withheld)."""
        from services.rigfile import load_rig
        from vision.reference import load_reference, referenced_estimator

        rigfile = load_rig(rig)
        if rigfile.reference_dir is None:
            raise RigInputError(f"{rig}: no [reference] table (capture one with `rig reference capture`)")
        ref = load_reference(rigfile.reference_dir)
        ref.check_against(rigfile.cameras, rigfile.model, str(rigfile.reference_dir))
        imgs = list(ref.images) if run is None else _frame_pair(rigfile, run, frame, None)[0]
        m = referenced_estimator(rigfile.cameras, rigfile.model, ref).process(1.0, imgs)
        e = np.degrees(m.euler_rad)
        s = np.degrees(m.sigma_rad)
        print(f"rig reference check: {'ok' if m.ok else 'WITHHELD'}  roll {e[0]:+.4f}±{s[0]:.4f}°  pitch "
              f"{e[1]:+.4f}±{s[1]:.4f}°  yaw {e[2]:+.4f}±{s[2]:.4f}°  ({m.n_points} points, "
              f"rms {m.rms_px:.3f} px; flags {', '.join(m.flags) or '-'})")
        if not m.ok:
            sys.exit(1)
