"""``rig.toml``: the rig, its scenario, IMU, cameras, aircraft model, renderer and run settings.

One file describes a (simulated or real) rig run; ``rig simulate`` writes it into every run directory and
``rig vision`` / the services read it back. Tables (units in the key names; see /work/notes/readme-sim.md)::

    [rig]        name                                       the zenoh rig name (rig/<name>/...)
    [scenario]   Scenario.to_dict()                         fusion.motion; kind = "multisine" | "csv"
                                                            (csv: path relative to this file)
    [imu]        preset, rate_hz, lever_arm_b_m, seed, faults   (services.service_imu.sim_spec_from_body)
    [cameras.top], [cameras.side]   Camera.to_dict()        name, width, height, K, dist, R_ce, t_ce_m
    [model]      kind = "default"  |  mesh = "...", skeleton = "..."   (paths relative to this file)
    [render]     RenderSettings.to_dict()                   vision.render
    [run]        camera_rate_hz, duration_s, seed, images, width, height
    [zenoh], [services]   owned by services.node.load_rig_file: accepted and written back untouched.

Every table is optional (defaults: paper-pitch, mpu6050 at 400 Hz, the default 1280×1024 top/side cameras,
the procedural Hawk, default render settings). Unknown tables or keys raise :class:`RigInputError` naming
the file and the key.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from functools import cached_property
from pathlib import Path
from typing import Any

from fusion.errors import RigInputError
from fusion.motion import Scenario, make_scenario, scenario_from_dict
from vision.aircraft import AircraftModel
from vision.camera import Camera, default_cameras
from vision.render import RenderSettings

__all__ = [
    "CAMERA_NAMES",
    "DEFAULT_CAMERA_RATE_HZ",
    "DEFAULT_IMU_PRESET",
    "DEFAULT_IMU_RATE_HZ",
    "ImuConfig",
    "ModelConfig",
    "RigConfig",
    "RunConfig",
    "default_rig",
    "dump_rig",
    "load_rig",
    "rig_parts",
    "rig_to_dict",
    "rig_toml_text",
]

CAMERA_NAMES = ("top", "side")
"""The rig's cameras, in the order of :attr:`RigConfig.cameras` and of ``frames.csv`` columns."""
DEFAULT_IMU_PRESET = "mpu6050"
DEFAULT_IMU_RATE_HZ = 400.0
DEFAULT_CAMERA_RATE_HZ = 100.0

_TABLES = ("rig", "scenario", "imu", "cameras", "model", "render", "run")
_PASSTHROUGH = ("zenoh", "services")
"""Tables owned by services.node; kept verbatim."""


def _num(value: Any, where: str, *, lo: float | None = None, hi: float | None = None, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise RigInputError(f"{where}: expected a finite number, got {value!r}")
    v = float(value)
    if positive and v <= 0:
        raise RigInputError(f"{where}: expected > 0, got {value!r}")
    if lo is not None and v < lo:
        raise RigInputError(f"{where}: expected >= {lo:g}, got {value!r}")
    if hi is not None and v > hi:
        raise RigInputError(f"{where}: expected <= {hi:g}, got {value!r}")
    return v


def _int(value: Any, where: str, *, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise RigInputError(f"{where}: expected an integer, got {value!r}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise RigInputError(f"{where}: expected an integer in {lo}..{hi}, got {value!r}")
    return int(value)


def _check_keys(table: Any, allowed: Sequence[str], where: str) -> Mapping[str, Any]:
    if not isinstance(table, Mapping):
        raise RigInputError(f"{where}: expected a table, got {type(table).__name__}")
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise RigInputError(f"{where}: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(allowed)})")
    return table


# --- [imu] ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImuConfig:
    """``[imu]``: the simulated IMU (preset from :mod:`imu.presets`)."""

    preset: str = DEFAULT_IMU_PRESET
    rate_hz: float = DEFAULT_IMU_RATE_HZ
    """Sample rate, Hz."""
    lever_arm_b_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """IMU position from the centre of rotation, body FRD, m."""
    seed: int = 1
    """Device and noise seed of the IMU simulator."""
    faults: tuple[dict[str, Any], ...] = ()
    """Scripted faults as plain tables (:func:`imu.faults.fault_to_dict` form)."""

    def __post_init__(self) -> None:
        from imu.faults import faults_from_sequence
        from imu.presets import get_preset

        get_preset(self.preset)  # RigInputError naming the preset
        _num(self.rate_hz, "imu.rate_hz", lo=1.0, hi=100_000.0)
        if len(self.lever_arm_b_m) != 3:
            raise RigInputError(f"imu.lever_arm_b_m: expected [x, y, z] m, got {self.lever_arm_b_m!r}")
        for i, c in enumerate(self.lever_arm_b_m):
            _num(c, f"imu.lever_arm_b_m[{i}]", lo=-10.0, hi=10.0)
        _int(self.seed, "imu.seed", lo=0, hi=2**63 - 1)
        faults_from_sequence(self.faults)

    def to_dict(self) -> dict[str, Any]:
        return {
            "preset": self.preset,
            "rate_hz": float(self.rate_hz),
            "lever_arm_b_m": [float(c) for c in self.lever_arm_b_m],
            "seed": self.seed,
            "faults": [dict(f) for f in self.faults],
        }

    @classmethod
    def from_dict(cls, d: Any, where: str) -> ImuConfig:
        t = _check_keys(d, [f.name for f in fields(cls)], where)
        kw: dict[str, Any] = {}
        try:
            if "preset" in t:
                if not isinstance(t["preset"], str):
                    raise RigInputError(f"preset: expected a string, got {t['preset']!r}")
                kw["preset"] = t["preset"]
            if "rate_hz" in t:
                kw["rate_hz"] = _num(t["rate_hz"], "rate_hz")
            if "lever_arm_b_m" in t:
                arm = t["lever_arm_b_m"]
                if not isinstance(arm, list) or len(arm) != 3:
                    raise RigInputError(f"lever_arm_b_m: expected [x, y, z] m, got {arm!r}")
                kw["lever_arm_b_m"] = tuple(_num(c, "lever_arm_b_m") for c in arm)
            if "seed" in t:
                kw["seed"] = _int(t["seed"], "seed", lo=0)
            if "faults" in t:
                faults = t["faults"]
                if not isinstance(faults, list) or not all(isinstance(f, Mapping) for f in faults):
                    raise RigInputError(f"faults: expected an array of tables, got {faults!r}")
                kw["faults"] = tuple(dict(f) for f in faults)
            return cls(**kw)
        except RigInputError as exc:
            raise RigInputError(f"{where}: {exc}") from None


# --- [model] ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelConfig:
    """``[model]``: the procedural Hawk (``kind = "default"``) or a user mesh + skeleton TOML.

    ``mesh`` and ``skeleton`` are held as absolute paths; :func:`dump_rig` writes them relative to the rig file.
    """

    kind: str = "default"
    mesh: Path | None = None
    skeleton: Path | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("default", "mesh"):
            raise RigInputError(f"model.kind: expected 'default' or 'mesh', got {self.kind!r}")
        if self.kind == "mesh" and (self.mesh is None or self.skeleton is None):
            raise RigInputError("model: a user mesh needs both mesh = \"FILE\" and skeleton = \"FILE.toml\"")
        if self.kind == "default" and (self.mesh is not None or self.skeleton is not None):
            raise RigInputError("model: kind = 'default' takes no mesh/skeleton (omit kind to use a mesh)")

    @classmethod
    def user(cls, mesh: str | Path, skeleton: str | Path) -> ModelConfig:
        return cls("mesh", Path(mesh).resolve(), Path(skeleton).resolve())

    def load(self) -> AircraftModel:
        """The :class:`AircraftModel` (building the procedural Hawk takes ~3 s)."""
        from vision.aircraft import default_aircraft, load_aircraft

        if self.kind == "default":
            return default_aircraft()
        assert self.mesh is not None
        assert self.skeleton is not None
        return load_aircraft(self.mesh, self.skeleton)

    def to_dict(self, base: Path) -> dict[str, Any]:
        if self.kind == "default":
            return {"kind": "default"}
        assert self.mesh is not None
        assert self.skeleton is not None
        return {"mesh": _rel(self.mesh, base), "skeleton": _rel(self.skeleton, base)}

    @classmethod
    def from_dict(cls, d: Any, where: str, base: Path) -> ModelConfig:
        t = _check_keys(d, ("kind", "mesh", "skeleton"), where)
        for key in ("kind", "mesh", "skeleton"):
            if key in t and not isinstance(t[key], str):
                raise RigInputError(f"{where}: {key}: expected a string, got {t[key]!r}")
        if "mesh" in t or "skeleton" in t:
            if t.get("kind", "mesh") != "mesh":
                raise RigInputError(f"{where}: kind = {t['kind']!r} with mesh/skeleton "
                                    "(use kind = \"mesh\" or omit it)")
            if "mesh" not in t or "skeleton" not in t:
                raise RigInputError(f"{where}: a user mesh needs both mesh = \"FILE\" and skeleton = \"FILE.toml\"")
            mesh, skel = (base / t["mesh"]).resolve(), (base / t["skeleton"]).resolve()
            for key, p in (("mesh", mesh), ("skeleton", skel)):
                if not p.is_file():
                    raise RigInputError(f"{where}: {key} = {t[key]!r}: file {p} not found")
            return cls("mesh", mesh, skel)
        try:
            return cls(str(t.get("kind", "default")))
        except RigInputError as exc:
            raise RigInputError(f"{where}: {exc}") from None


def _rel(p: Path, base: Path) -> str:
    """``p`` relative to directory ``base`` (POSIX separators), absolute if on another drive."""
    try:
        return Path(os.path.relpath(p, base)).as_posix()
    except ValueError:
        return p.as_posix()


# --- [run] ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunConfig:
    """``[run]``: what ``rig simulate`` produced (or is to produce)."""

    camera_rate_hz: float = DEFAULT_CAMERA_RATE_HZ
    """Frame rate of both cameras, Hz (frames at t = i / camera_rate_hz, i = 0, 1, ...)."""
    duration_s: float = 2.0
    """Simulated time, s."""
    seed: int = 1
    """Run seed: camera noise seeds are vision.render.frame_seed(seed, frame, camera)."""
    images: bool = True
    """False for a ``--no-images`` run (truth and IMU only; no frames.csv, top/, side/)."""
    width: int = 1280
    """Image width, px (both cameras)."""
    height: int = 1024
    """Image height, px (both cameras)."""

    def __post_init__(self) -> None:
        _num(self.camera_rate_hz, "run.camera_rate_hz", lo=0.1, hi=10_000.0)
        _num(self.duration_s, "run.duration_s", positive=True, hi=7 * 24 * 3600.0)
        _int(self.seed, "run.seed", lo=0, hi=2**63 - 1)
        if not isinstance(self.images, bool):
            raise RigInputError(f"run.images: expected true or false, got {self.images!r}")
        _int(self.width, "run.width", lo=8, hi=16384)
        _int(self.height, "run.height", lo=8, hi=16384)

    @property
    def n_frames(self) -> int:
        """Frames in ``[0, duration_s)``: t_i = i / camera_rate_hz."""
        return max(1, math.ceil(self.duration_s * self.camera_rate_hz - 1e-9))

    def to_dict(self) -> dict[str, Any]:
        return {
            "camera_rate_hz": float(self.camera_rate_hz),
            "duration_s": float(self.duration_s),
            "seed": self.seed,
            "images": self.images,
            "width": self.width,
            "height": self.height,
        }

    @classmethod
    def from_dict(cls, d: Any, where: str) -> RunConfig:
        t = _check_keys(d, [f.name for f in fields(cls)], where)
        kw: dict[str, Any] = {}
        try:
            for key in ("camera_rate_hz", "duration_s"):
                if key in t:
                    kw[key] = _num(t[key], key)
            for key in ("seed", "width", "height"):
                if key in t:
                    kw[key] = _int(t[key], key)
            if "images" in t:
                if not isinstance(t["images"], bool):
                    raise RigInputError(f"images: expected true or false, got {t['images']!r}")
                kw["images"] = t["images"]
            return cls(**kw)
        except RigInputError as exc:
            raise RigInputError(f"{where}: {exc}") from None


# --- the whole file ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RigConfig:
    """A parsed ``rig.toml``. ``model`` is built on first access (the procedural Hawk takes a few seconds)."""

    name: str = "demo"
    scenario: Scenario | None = None
    """Truth motion, or None if the file has no ``[scenario]`` (a real rig)."""
    imu: ImuConfig = field(default_factory=ImuConfig)
    cameras: tuple[Camera, ...] = field(default_factory=default_cameras)
    """(top, side)."""
    model_config: ModelConfig = field(default_factory=ModelConfig)
    render: RenderSettings = field(default_factory=RenderSettings)
    run: RunConfig = field(default_factory=RunConfig)
    extra_tables: dict[str, Any] = field(default_factory=dict)
    """``[zenoh]`` / ``[services]`` as read (written back untouched)."""
    path: Path | None = None
    """The file this was read from (None if built in code)."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise RigInputError(f"rig.name: expected a non-empty string, got {self.name!r}")
        names = tuple(c.name for c in self.cameras)
        if names != CAMERA_NAMES:
            raise RigInputError(f"rig cameras: expected {', '.join(CAMERA_NAMES)} in that order, got {names}")
        bad = set(self.extra_tables) - set(_PASSTHROUGH)
        if bad:
            raise RigInputError(f"rig: unknown table(s) {', '.join(sorted(bad))}")

    @cached_property
    def model(self) -> AircraftModel:
        """The aircraft model (loaded on first access, then kept)."""
        return self.model_config.load()

    def with_model(self, model: AircraftModel) -> RigConfig:
        """A copy whose ``model`` is the given, already built, model (same ``model_config``)."""
        cfg = replace(self)
        cfg.__dict__["model"] = model
        return cfg


def _scenario_from_table(table: Any, where: str, base: Path) -> Scenario:
    if not isinstance(table, Mapping):
        raise RigInputError(f"{where}: expected a table, got {type(table).__name__}")
    data = dict(table)
    if data.get("kind") == "csv":
        _check_keys(data, ("name", "kind", "path"), where)
        path = data.get("path")
        if not isinstance(path, str):
            raise RigInputError(f"{where}: a csv profile needs path = \"FILE.csv\" (relative to the rig file)")
        resolved = (base / path).resolve()
        if not resolved.is_file():
            raise RigInputError(f"{where}: path = {path!r}: file {resolved} not found")
        data["path"] = str(resolved)
    try:
        return scenario_from_dict(data)
    except RigInputError as exc:
        raise RigInputError(f"{where}: {exc}") from None


def load_rig(path: str | Path) -> RigConfig:
    """Read and validate a ``rig.toml``. Errors name the file and the table/key."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise RigInputError(f"rig file {str(p)!r} does not exist") from None
    except IsADirectoryError:
        raise RigInputError(f"rig file {str(p)!r} is a directory") from None
    except tomllib.TOMLDecodeError as exc:
        raise RigInputError(f"{p}: not valid TOML: {exc}") from None
    base = p.resolve().parent
    unknown = sorted(set(data) - set(_TABLES) - set(_PASSTHROUGH))
    if unknown:
        raise RigInputError(f"{p}: unknown table(s)/key(s) {', '.join(unknown)} "
                            f"(allowed: {', '.join(_TABLES + _PASSTHROUGH)})")

    rig_t = _check_keys(data.get("rig", {}), ("name",), f"{p} [rig]")
    name = rig_t.get("name", "demo")
    if not isinstance(name, str) or not name:
        raise RigInputError(f"{p} [rig]: name: expected a non-empty string, got {name!r}")

    scenario = _scenario_from_table(data["scenario"], f"{p} [scenario]", base) if "scenario" in data else None
    imu = ImuConfig.from_dict(data.get("imu", {}), f"{p} [imu]")
    run = RunConfig.from_dict(data.get("run", {}), f"{p} [run]")
    model = ModelConfig.from_dict(data.get("model", {}), f"{p} [model]", base)

    render_t = _check_keys(data.get("render", {}), list(RenderSettings.__dataclass_fields__), f"{p} [render]")
    try:
        render = RenderSettings(**render_t)
    except RigInputError as exc:
        raise RigInputError(f"{p} [render]: {exc}") from None
    except TypeError as exc:  # pragma: no cover - keys are checked above
        raise RigInputError(f"{p} [render]: {exc}") from None

    cams_t = data.get("cameras")
    if cams_t is None:
        cameras = default_cameras(run.width, run.height)
    else:
        _check_keys(cams_t, CAMERA_NAMES, f"{p} [cameras]")
        missing = [c for c in CAMERA_NAMES if c not in cams_t]
        if missing:
            raise RigInputError(f"{p} [cameras]: missing table(s) {', '.join(f'[cameras.{m}]' for m in missing)}")
        cams = []
        for cname in CAMERA_NAMES:
            where = f"{p} [cameras.{cname}]"
            table = cams_t[cname]
            if isinstance(table, Mapping) and "name" in table and table["name"] != cname:
                raise RigInputError(f"{where}: name = {table['name']!r} must be {cname!r}")
            if isinstance(table, Mapping) and "name" not in table:
                table = {"name": cname, **table}
            cams.append(Camera.from_dict(table, where=where))
        cameras = (cams[0], cams[1])
    extra = {k: data[k] for k in _PASSTHROUGH if k in data}
    return RigConfig(name=name, scenario=scenario, imu=imu, cameras=tuple(cameras), model_config=model,
                     render=render, run=run, extra_tables=extra, path=p)


def rig_to_dict(cfg: RigConfig, base: Path) -> dict[str, Any]:
    """Plain-data (TOML-ready) form of ``cfg``; file paths relative to the directory ``base``."""
    out: dict[str, Any] = {"rig": {"name": cfg.name}}
    if cfg.scenario is not None:
        scen = cfg.scenario.to_dict()
        if scen.get("kind") == "csv":
            scen = {**scen, "path": _rel(Path(scen["path"]).resolve(), base)}
        out["scenario"] = scen
    out["imu"] = cfg.imu.to_dict()
    out["cameras"] = {c.name: c.to_dict() for c in cfg.cameras}
    out["model"] = cfg.model_config.to_dict(base)
    out["render"] = cfg.render.to_dict()
    out["run"] = cfg.run.to_dict()
    for key in _PASSTHROUGH:
        if key in cfg.extra_tables:
            out[key] = cfg.extra_tables[key]
    return out


def _toml_value(v: Any, where: str) -> str:
    """A TOML value on one line (arrays and inline tables recurse)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x, where) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x, where)}" for k, x in v.items()) + "}"
    raise RigInputError(f"{where}: cannot write {type(v).__name__} value {v!r} to TOML")


def _toml_key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "-_" for c in k) else json.dumps(k)


def _toml_table(lines: list[str], header: str, table: Mapping[str, Any]) -> None:
    """Append ``[header]`` with its plain keys first, then its sub-tables."""
    plain = {k: v for k, v in table.items() if not isinstance(v, Mapping)}
    subs = {k: v for k, v in table.items() if isinstance(v, Mapping)}
    if plain or not subs:
        lines.append(f"[{header}]")
        lines.extend(f"{_toml_key(k)} = {_toml_value(v, header)}" for k, v in plain.items())
        lines.append("")
    for k, v in subs.items():
        _toml_table(lines, f"{header}.{_toml_key(k)}", v)


def rig_toml_text(cfg: RigConfig, base: Path) -> str:
    """``cfg`` as TOML text (one line per key, arrays inline); paths relative to the directory ``base``."""
    lines = ["# attitude-rig rig file (services/rigfile.py): units in the key names, paths relative to this file", ""]
    for name, table in rig_to_dict(cfg, base).items():
        _toml_table(lines, _toml_key(name), table)
    return "\n".join(lines)


def dump_rig(cfg: RigConfig, path: str | Path) -> None:
    """Write ``cfg`` as TOML to ``path`` (load_rig(path) gives an equal configuration back)."""
    p = Path(path)
    text = rig_toml_text(cfg, p.resolve().parent)
    tomllib.loads(text)  # our writer's output must parse (guards the hand-written emitter)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text, encoding="utf-8")


def default_rig(**run: Any) -> RigConfig:
    """The default rig (paper-pitch, default cameras and model) with ``[run]`` values from ``run``."""
    rc = RunConfig(**run)
    return RigConfig(scenario=make_scenario("paper-pitch"), cameras=default_cameras(rc.width, rc.height), run=rc)


def rig_parts(path: str | Path) -> tuple[tuple[Camera, ...], AircraftModel, Scenario | None]:
    """(cameras top then side, aircraft model, scenario or None) of the rig file ``path``."""
    cfg = load_rig(path)
    return cfg.cameras, cfg.model, cfg.scenario
