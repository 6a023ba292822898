"""Files of the calibration workflow: board images in, ``[cameras.NAME]`` of a rig file out, and the simulated
calibration image sets of ``rig simulate --calibration``.

The rig-file writer is deliberately independent of the rig file's reader: it loads the TOML as plain data
(``tomllib``), changes only the keys of ``[cameras.NAME]`` it is given (``K``, ``dist``, ``width``, ``height``;
``R_ce``, ``t_ce_m``; the names of :meth:`vision.camera.Camera.to_dict`), writes it back with ``tomli_w``
(other tables kept; comments are not) and then loads the result with :func:`services.rigfile.load_rig`
to check it. A file whose cameras are all complete must load, or it is left untouched and the loader's
message is the error; a file still being built (the other camera not calibrated yet, a pose not placed
yet) is written and what is missing is reported.
"""

from __future__ import annotations

import glob
import os
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fusion.errors import RigInputError

__all__ = ["CAMERA_KEYS", "CameraUpdate", "check_camera_name", "expand_images", "read_gray", "rig_camera",
           "update_rig_camera", "write_calibration_set"]

CAMERA_KEYS = ("name", "width", "height", "K", "dist", "R_ce", "t_ce_m")
"""Keys of a complete ``[cameras.NAME]`` table."""
_POSE_KEYS = ("R_ce", "t_ce_m")


@dataclass(frozen=True)
class CameraUpdate:
    """What :func:`update_rig_camera` did: the file, whether it was created, and what is still missing
    before ``rig vision`` can use it (empty if the file loads as a rig)."""

    path: Path
    created: bool
    incomplete: str


def _load_toml(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    if path.is_dir():
        raise RigInputError(f"--rig {path}: is a directory")
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise RigInputError(f"{path}: not valid TOML: {exc}") from None


def rig_camera(path: Path, name: str) -> dict[str, Any]:
    """The ``[cameras.NAME]`` table of the rig file ``path`` as plain data ({} if absent)."""
    data = _load_toml(path)
    cams = data.get("cameras", {})
    table = cams.get(name, {}) if isinstance(cams, Mapping) else {}
    return dict(table) if isinstance(table, Mapping) else {}


def check_camera_name(name: str, option: str = "--camera") -> None:
    """RigInputError unless the rig file has a camera ``name`` (checked before any photo is processed)."""
    from services.rigfile import CAMERA_NAMES

    if name not in CAMERA_NAMES:
        raise RigInputError(f"{option} {name!r}: the rig's cameras are {', '.join(CAMERA_NAMES)}")


def _check_camera_table(name: str, table: Mapping[str, Any], where: str) -> None:
    """Validate what is there of one camera table with :class:`vision.camera.Camera` (a missing pose is
    replaced by a placeholder for the check only)."""
    from vision.camera import Camera

    probe = {"name": name, "R_ce": np.eye(3).tolist(), "t_ce_m": [0.0, 0.0, 1.0], **dict(table)}
    if all(k in probe for k in CAMERA_KEYS):
        Camera.from_dict({k: probe[k] for k in CAMERA_KEYS}, where=where)


_NUMERIC_ARRAY_CHARS = set("0123456789.eE+-,[] infa")


def _compact_arrays(text: str) -> str:
    """tomli_w writes every array one element per line; put purely numeric arrays (K, dist, R_ce, ...) back on
    one line each, as the simulator's rig files have them. Returns ``text`` unchanged if the result would
    parse differently."""
    lines = text.split("\n")
    out: list[str] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.rstrip().endswith("= ["):
            j, depth, body = i + 1, 1, []
            while j < len(lines) and depth > 0:
                depth += lines[j].count("[") - lines[j].count("]")
                body.append(lines[j].strip())
                j += 1
            joined = "[" + "".join(body)
            if depth == 0 and set(joined) <= _NUMERIC_ARRAY_CHARS:
                joined = joined.replace(",]", "]").replace(",", ", ")
                out.append(line.rstrip()[:-1] + joined)
                i = j
                continue
        out.append(line)
        i += 1
    compact = "\n".join(out)
    try:
        same = tomllib.loads(compact) == tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        same = False
    return compact if same else text


def update_rig_camera(path: str | Path, name: str, values: Mapping[str, Any]) -> CameraUpdate:
    """Set ``values`` (plain TOML-able data) in ``[cameras.NAME]`` of the rig file ``path`` (created if absent).

    RigInputError (file untouched) if the camera name is not one the rig has, if the new table is not a valid
    camera, or if a rig file with every camera complete does not load.
    """
    import tomli_w

    from services.rigfile import CAMERA_NAMES, load_rig

    p = Path(path)
    check_camera_name(name)
    data = _load_toml(p)
    created = not p.exists()
    cams = data.setdefault("cameras", {})
    if not isinstance(cams, dict):
        raise RigInputError(f"{p}: [cameras] is not a table")
    table = cams.setdefault(name, {})
    if not isinstance(table, dict):
        raise RigInputError(f"{p}: [cameras.{name}] is not a table")
    table.update(dict(values))
    _check_camera_table(name, table, f"{p} [cameras.{name}]")
    missing_parts = []
    for cname in CAMERA_NAMES:
        t = cams.get(cname)
        if not isinstance(t, Mapping):
            missing_parts.append(f"[cameras.{cname}] not calibrated yet")
            continue
        lacking = [k for k in CAMERA_KEYS if k != "name" and k not in t]
        if lacking:
            hint = " (rig calibrate place/relative)" if set(lacking) <= set(_POSE_KEYS) else ""
            missing_parts.append(f"[cameras.{cname}] lacks {', '.join(lacking)}{hint}")
    text = _compact_arrays(tomli_w.dumps(data))
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    try:
        try:
            load_rig(tmp)
        except RigInputError as exc:
            if not missing_parts:
                msg = str(exc).replace(str(tmp), str(p))
                raise RigInputError(f"{msg} (rig file not changed)") from None
        os.replace(tmp, p)
    finally:
        tmp.unlink(missing_ok=True)
    return CameraUpdate(p, created, "; ".join(missing_parts))


def expand_images(patterns: Iterable[str], what: str) -> list[Path]:
    """Image paths of arguments that are files or glob patterns, sorted per pattern; RigInputError naming
    ``what`` if a pattern matches nothing."""
    out: list[Path] = []
    for pat in patterns:
        p = Path(pat)
        if p.is_file():
            out.append(p)
            continue
        matches = sorted(Path(m) for m in glob.glob(pat) if Path(m).is_file())
        if not matches:
            raise RigInputError(f"{what}: no image file matches {pat!r}")
        out.extend(matches)
    return out


def read_gray(path: Path) -> np.ndarray[Any, np.dtype[np.uint8]] | None:
    """An image file as 8-bit grey (colour converted; 16-bit scaled), or None if it cannot be decoded."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    if img.dtype == np.uint16:
        img = np.right_shift(img, 8).astype(np.uint8)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    return np.ascontiguousarray(img, dtype=np.uint8) if img.dtype == np.uint8 else None


def write_calibration_set(cameras: Any, board_text: str, out_dir: Path, *, seed: int, n_dedicated: int = 40,
                          n_shared: int = 16, render: Any = None,
                          progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Render and write a simulated calibration session for ``cameras`` into ``out_dir``::

        top/000.png ...            dedicated views of each camera (intrinsics)
        side/000.png ...
        shared/top/000.png ...     simultaneous views (relative pose), paired by name
        shared/side/000.png ...
        place/top.png              the board level at the centre of rotation (rig calibrate place)
        truth.toml                 board, true cameras, every view's board pose (evaluation only)

    Returns the truth as plain data (as written to truth.toml).
    """
    import cv2
    import tomli_w

    from services.io.run_dir import png_params
    from vision.calibration.boards import load_board
    from vision.sim.boards import calibration_views, render_views

    board = load_board(board_text)
    views = calibration_views(cameras, board, seed=seed, n_dedicated=n_dedicated, n_shared=n_shared)
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in [*out_dir.glob("*/*.png"), *out_dir.glob("shared/*/*.png")]:  # a previous session's photos
        stale.unlink()
    params = png_params()
    truth: dict[str, Any] = {
        "board": {"spec": board.spec},
        "cameras": {c.name: c.to_dict() for c in cameras},
        "views": [],
    }
    for k, (view, images) in enumerate(render_views(cameras, board, views, seed=seed, settings=render)):
        files = {}
        for name, image in images.items():
            if view.kind == "dedicated":
                rel = f"{name}/{view.index:03d}.png"
            elif view.kind == "shared":
                rel = f"shared/{name}/{view.index:03d}.png"
            else:
                rel = f"place/{name}.png"
            (out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(out_dir / rel), image, params):
                raise RigInputError(f"{out_dir / rel}: cannot write the image")
            files[name] = rel
        truth["views"].append({"kind": view.kind, "index": view.index, "files": files,
                               "board_pose": ",".join(f"{v:.6f}" for v in view.pose_deg_m)})
        if progress:
            progress(k + 1, len(views))
    (out_dir / "truth.toml").write_text(
        "# rig simulate --calibration: the true cameras and board poses (for evaluation only)\n"
        + tomli_w.dumps(truth), encoding="utf-8")
    return truth
