"""``rig.toml``: the one reader and writer of the rig file, with one validated schema.

One file describes a (simulated or real) rig run; ``rig simulate`` writes it into every run directory and
``rig vision``, ``rig fuse`` and the services read it back (docs/simulator.md describes every key). Tables,
units in the key names::

    [rig]        name                                       the zenoh rig name (rig/<name>/...)
    [scenario]   Scenario.to_dict()                         fusion.motion; kind = "multisine" | "csv"
                                                            (csv: path relative to this file)
    [imu]        preset, rate_hz, lever_arm_b_m, seed, faults   (:class:`ImuConfig`)
    [cameras.top], [cameras.side]   Camera.to_dict()        name, width, height, K, dist, R_ce, t_ce_m
    [model]      kind = "default"  |  mesh = "...", skeleton = "..."   (paths relative to this file)
    [render]     RenderSettings.to_dict()                   vision.sim.render
    [run]        camera_rate_hz, duration_s, seed, images, width, height   (:class:`RunConfig`)
    [reference]  path                                       the rig's stored reference directory (relative to
                                                            this file; ``rig reference capture`` writes it)
    [zenoh]      mode, connect, listen, config, multicast_scouting   (services.runtime.zenoh_config)
    [zenoh.security]  certs, tls, mtls, auth, acl, identity, viewers, operators, log_denied
                                                            (:class:`SecurityTable`, services.runtime.security)
    [services]   run, router, restart_backoff_s, restart_backoff_max_s, and one [services.<name>] table per
                 service (sim, imu, vision, fusion; each validated by that service's settings)

The file's shape is :class:`RigFileSchema`: msgspec structs with the types and ranges of every key and
``forbid_unknown_fields``, so a wrong type, a value out of range or an unknown table or key is one
:class:`RigInputError` naming the file and the key path (``rig.toml [imu] rate_hz: ...``). Every table is
optional (defaults: no scenario, mpu6050 at 400 Hz, the default 1280×1024 top/side cameras, the procedural
Hawk, default render settings). ``[zenoh]`` and ``[services]`` are written back as read.
"""

from __future__ import annotations

import os
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar, get_args, get_origin, get_type_hints

import msgspec
import tomli_w

from fusion.errors import RigInputError
from fusion.motion import Scenario, make_scenario, scenario_from_dict
from services.runtime.messages import topics
from services.runtime.security import security_from_table
from services.runtime.zenoh_config import ZenohSettings, zenoh_settings_from_table
from vision.aircraft import AircraftModel
from vision.camera import Camera, default_cameras
from vision.sim.render import RenderSettings

__all__ = [
    "CAMERA_NAMES",
    "DEFAULT_CAMERA_RATE_HZ",
    "DEFAULT_IMU_PRESET",
    "DEFAULT_IMU_RATE_HZ",
    "ImuConfig",
    "ModelConfig",
    "RigConfig",
    "RigFileSchema",
    "RunConfig",
    "SecurityTable",
    "checked",
    "default_rig",
    "dump_rig",
    "load_rig",
    "rig_parts",
    "rig_to_dict",
    "rig_toml_text",
    "validation_error",
]

CAMERA_NAMES = ("top", "side")
"""The rig's cameras, in the order of :attr:`RigConfig.cameras` and of ``frames.csv`` columns."""
DEFAULT_IMU_PRESET = "mpu6050"
DEFAULT_IMU_RATE_HZ = 400.0
DEFAULT_CAMERA_RATE_HZ = 100.0

_PASSTHROUGH = ("zenoh", "services")
"""Tables kept as read (and written back untouched); their keys are still checked by the schema."""

_Lever = Annotated[float, msgspec.Meta(ge=-10.0, le=10.0)]
_Seed = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
_Pixels = Annotated[int, msgspec.Meta(ge=8, le=16384)]


class _Table(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    """A TOML table: unknown keys are errors."""


# --- [rig] ------------------------------------------------------------------------------------------------


class RigTable(_Table, frozen=True):
    """``[rig]``."""

    name: Annotated[str, msgspec.Meta(min_length=1)] = "demo"
    """The zenoh rig name (topics ``rig/<name>/...``)."""


# --- [imu] ------------------------------------------------------------------------------------------------


class ImuConfig(_Table, frozen=True):
    """``[imu]``: the simulated IMU (preset from :mod:`imu.presets`)."""

    preset: str = DEFAULT_IMU_PRESET
    rate_hz: Annotated[float, msgspec.Meta(ge=1.0, le=100_000.0)] = DEFAULT_IMU_RATE_HZ
    """Sample rate, Hz."""
    lever_arm_b_m: tuple[_Lever, _Lever, _Lever] = (0.0, 0.0, 0.0)
    """IMU position from the centre of rotation, body FRD, m."""
    seed: _Seed = 1
    """Device and noise seed of the IMU simulator."""
    faults: tuple[dict[str, Any], ...] = ()
    """Scripted faults as plain tables (:func:`imu.faults.fault_to_dict` form)."""

    def __post_init__(self) -> None:
        from imu.faults import faults_from_sequence
        from imu.presets import get_preset

        get_preset(self.preset)  # RigInputError naming the preset
        faults_from_sequence(self.faults)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = msgspec.to_builtins(self)
        d["faults"] = [dict(f) for f in self.faults]
        return d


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


def _rel(p: Path, base: Path) -> str:
    """``p`` relative to directory ``base`` (POSIX separators), absolute if on another drive."""
    try:
        return Path(os.path.relpath(p, base)).as_posix()
    except ValueError:
        return p.as_posix()


# --- [run] ------------------------------------------------------------------------------------------------


class RunConfig(_Table, frozen=True):
    """``[run]``: what ``rig simulate`` produced (or is to produce)."""

    camera_rate_hz: Annotated[float, msgspec.Meta(ge=0.1, le=10_000.0)] = DEFAULT_CAMERA_RATE_HZ
    """Frame rate of both cameras, Hz (frames at t = i / camera_rate_hz, i = 0, 1, ...)."""
    duration_s: Annotated[float, msgspec.Meta(gt=0.0, le=7 * 24 * 3600.0)] = 2.0
    """Simulated time, s."""
    seed: _Seed = 1
    """Run seed: camera noise seeds are vision.sim.render.frame_seed(seed, frame, camera)."""
    images: bool = True
    """False for a ``--no-images`` run (truth and IMU only; no frames.csv, top/, side/)."""
    width: _Pixels = 1280
    """Image width, px (both cameras)."""
    height: _Pixels = 1024
    """Image height, px (both cameras)."""

    @property
    def n_frames(self) -> int:
        """Frames in ``[0, duration_s)``: t_i = i / camera_rate_hz."""
        import math

        return max(1, math.ceil(self.duration_s * self.camera_rate_hz - 1e-9))

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = msgspec.to_builtins(self)
        return d


# --- the file's shape -------------------------------------------------------------------------------------


class ModelTable(_Table, frozen=True):
    """``[model]`` as written: ``kind = "default"``, or a user ``mesh`` and ``skeleton`` (paths relative to the
    rig file); :class:`ModelConfig` is the resolved form."""

    kind: Literal["default", "mesh"] | None = None
    mesh: str | None = None
    skeleton: str | None = None


class CamerasTable(_Table, frozen=True):
    """``[cameras]``: both cameras, each a :meth:`vision.camera.Camera.from_dict` table."""

    top: dict[str, Any]
    side: dict[str, Any]


class ServicesTable(_Table, frozen=True):
    """``[services]``: what ``rig up`` starts, its restart backoff, and one table per service (validated by that
    service's settings when it starts: ``services.nodes.*``)."""

    run: tuple[str, ...] | None = None
    router: bool | None = None
    restart_backoff_s: Annotated[float, msgspec.Meta(gt=0.0)] | None = None
    restart_backoff_max_s: Annotated[float, msgspec.Meta(gt=0.0)] | None = None
    sim: dict[str, Any] = {}
    imu: dict[str, Any] = {}
    vision: dict[str, Any] = {}
    fusion: dict[str, Any] = {}


class ReferenceTable(_Table, frozen=True):
    """``[reference]``: where the rig's stored reference lives (``rig reference``; vision loads it at start)."""

    path: str = "reference"
    """The reference directory, relative to the rig file."""


class SecurityTable(_Table, frozen=True):
    """``[zenoh.security]``: TLS, credentials and access control of the rig network (README: "Securing the rig
    network"). ``certs`` is a directory made by ``rig certs init`` (relative to the rig file)."""

    certs: Annotated[str, msgspec.Meta(min_length=1)]
    tls: bool = True
    mtls: bool = False
    auth: bool = True
    acl: bool = True
    identity: str | None = None
    viewers: tuple[str, ...] = ("viewer",)
    operators: tuple[str, ...] = ("operator",)
    log_denied: bool = True


class RigFileSchema(_Table, frozen=True):
    """The whole ``rig.toml``: every table optional, unknown tables rejected."""

    rig: RigTable = msgspec.field(default_factory=RigTable)
    scenario: dict[str, Any] | None = None
    imu: ImuConfig = msgspec.field(default_factory=ImuConfig)
    cameras: CamerasTable | None = None
    model: ModelTable = msgspec.field(default_factory=ModelTable)
    render: dict[str, Any] = {}
    run: RunConfig = msgspec.field(default_factory=RunConfig)
    reference: ReferenceTable | None = None
    zenoh: dict[str, Any] = {}
    services: ServicesTable = msgspec.field(default_factory=ServicesTable)


_STRUCT_TABLES: dict[str, type[msgspec.Struct]] = {
    "rig": RigTable, "imu": ImuConfig, "cameras": CamerasTable, "model": ModelTable, "run": RunConfig,
    "services": ServicesTable, "reference": ReferenceTable, "zenoh.security": SecurityTable,
}
_AT = re.compile(r"^(?P<msg>.*?)(?: - at `\$(?P<path>[^`]*)`)?$", re.DOTALL)
_PATH_PART = re.compile(r"\.([^.\[]+)|\[(\d+)\]")
_S = TypeVar("_S", bound=msgspec.Struct)


def _lookup(data: Any, parts: Sequence[str | int]) -> tuple[bool, Any]:
    for part in parts:
        try:
            data = data[part]
        except (KeyError, IndexError, TypeError):
            return False, None
    return True, data


def _literal_choices(cls: type[msgspec.Struct], name: str) -> list[Any]:
    """The values of the ``Literal`` in the annotation of field ``name`` of ``cls``."""
    def flat(tp: Any) -> list[Any]:
        if get_origin(tp) is Literal:
            return list(get_args(tp))
        return [c for arg in get_args(tp) for c in flat(arg)]

    return flat(get_type_hints(cls).get(name))


def validation_error(exc: msgspec.ValidationError, where: str, data: Any, prefix: Sequence[str] = ()) -> RigInputError:
    """msgspec's ``Expected `float` >= 1.0 - at `$.imu.rate_hz``` as ``<where> [imu] rate_hz: expected ...``:
    the table in brackets, then the key (with ``[i]`` for an array element), and the value found."""
    m = _AT.match(str(exc))
    msg, path = (m["msg"], m["path"] or "") if m else (str(exc), "")
    parts: list[str | int] = [*prefix]
    for name, index in _PATH_PART.findall(path):
        parts.append(int(index) if index else name)
    keys = [p for p in parts if isinstance(p, str)]
    unknown = re.match(r"Object contains unknown field `(.+)`$", msg)
    missing = re.match(r"Object missing required field `(.+)`$", msg)
    if unknown or missing:
        table = ".".join(keys)
        if missing:
            return RigInputError(f"{where} [{table}]: missing table [{table}.{missing[1]}]")
        assert unknown is not None
        schema = _STRUCT_TABLES.get(table) if table else RigFileSchema
        allowed = f" (allowed: {', '.join(schema.__struct_fields__)})" if schema is not None else ""
        if not table:
            return RigInputError(f"{where}: unknown table(s)/key(s) {unknown[1]}{allowed}")
        return RigInputError(f"{where} [{table}]: unknown key(s) {unknown[1]}{allowed}")
    text = msg[:1].lower() + msg[1:]
    found, value = _lookup(data, parts)
    if msg.startswith("Invalid enum value") and len(keys) == 2 and keys[0] in _STRUCT_TABLES:
        choices = _literal_choices(_STRUCT_TABLES[keys[0]], keys[1])
        text = f"expected one of {', '.join(repr(c) for c in choices)}, got {value!r}"
    if found and ", got" not in text and not isinstance(value, Mapping):
        text += f", got {value!r}"
    if not parts:
        return RigInputError(f"{where}: {text}")
    table, key = keys[0], "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in parts[1:]).lstrip(".")
    return RigInputError(f"{where} [{table}]{' ' + key if key else ''}: {text}")


def checked(cls: type[_S], values: Mapping[str, Any], where: str) -> _S:
    """``cls`` (a table of the schema) from plain values, with the schema's type and range checks (building a
    struct directly does not check them)."""
    try:
        return msgspec.convert(dict(values), cls)
    except msgspec.ValidationError as exc:
        table = next((k for k, v in _STRUCT_TABLES.items() if v is cls), cls.__name__)
        raise validation_error(exc, where, {table: dict(values)}, prefix=(table,)) from None


# --- the whole file ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RigConfig:
    """A parsed ``rig.toml``. ``model`` is built on first access (the procedural Hawk takes a few seconds)."""

    name: str = "demo"
    """The zenoh rig name."""
    scenario: Scenario | None = None
    """Truth motion, or None if the file has no ``[scenario]`` (a real rig)."""
    imu: ImuConfig = field(default_factory=ImuConfig)
    cameras: tuple[Camera, ...] = field(default_factory=default_cameras)
    """(top, side)."""
    model_config: ModelConfig = field(default_factory=ModelConfig)
    render: RenderSettings = field(default_factory=RenderSettings)
    run: RunConfig = field(default_factory=RunConfig)
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    """``[zenoh]``, parsed."""
    extra_tables: dict[str, Any] = field(default_factory=dict)
    """``[zenoh]`` / ``[services]`` as read (written back untouched)."""
    path: Path | None = None
    """The file this was read from (None if built in code)."""
    reference_path: str | None = None
    """``[reference] path`` as written (relative to the rig file), or None: the rig has no stored reference."""
    given_tables: frozenset[str] = frozenset()
    """The tables the file has (the others are defaults): e.g. the fusion service tunes its filter to the
    ``[imu]`` preset only when the file has an ``[imu]`` table."""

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

    @property
    def services(self) -> Mapping[str, Any]:
        """``[services]`` as read (empty if absent)."""
        table: Mapping[str, Any] = self.extra_tables.get("services", {})
        return table

    def service_table(self, name: str) -> Mapping[str, Any]:
        """``[services.<name>]`` (empty if absent)."""
        table: Mapping[str, Any] = self.services.get(name, {})
        return table

    @property
    def where(self) -> str:
        """The file, for error messages."""
        return str(self.path) if self.path is not None else "<defaults>"

    @property
    def reference_dir(self) -> Path | None:
        """The stored reference directory (``[reference] path`` resolved against the rig file), or None."""
        if self.reference_path is None:
            return None
        base = self.path.resolve().parent if self.path is not None else Path.cwd()
        return (base / self.reference_path).resolve()

    @property
    def run_dir(self) -> Path | None:
        """The directory of the rig file (a simulated run directory holds its rig.toml)."""
        return self.path.parent if self.path is not None else None


def _scenario_from_table(table: Any, where: str, base: Path) -> Scenario:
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


def _check_keys(table: Mapping[str, Any], allowed: Sequence[str], where: str) -> Mapping[str, Any]:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise RigInputError(f"{where}: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(allowed)})")
    return table


def _model_config(t: ModelTable, where: str, base: Path) -> ModelConfig:
    if t.mesh is not None or t.skeleton is not None:
        if t.kind not in (None, "mesh"):
            raise RigInputError(f"{where}: kind = {t.kind!r} with mesh/skeleton (use kind = \"mesh\" or omit it)")
        if t.mesh is None or t.skeleton is None:
            raise RigInputError(f"{where}: a user mesh needs both mesh = \"FILE\" and skeleton = \"FILE.toml\"")
        mesh, skel = (base / t.mesh).resolve(), (base / t.skeleton).resolve()
        for key, rel, p in (("mesh", t.mesh, mesh), ("skeleton", t.skeleton, skel)):
            if not p.is_file():
                raise RigInputError(f"{where}: {key} = {rel!r}: file {p} not found")
        return ModelConfig("mesh", mesh, skel)
    try:
        return ModelConfig(t.kind or "default")
    except RigInputError as exc:
        raise RigInputError(f"{where}: {exc}") from None


def load_rig(path: str | Path | None) -> RigConfig:
    """Read and validate a ``rig.toml`` (None: the defaults, as for a command given no ``--config``).
    Errors name the file and the table/key."""
    if path is None:
        return RigConfig()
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
    try:
        doc = msgspec.convert(data, RigFileSchema)
    except msgspec.ValidationError as exc:
        raise validation_error(exc, str(p), data) from None
    base = p.resolve().parent
    name = doc.rig.name
    try:
        topics(name)
    except RigInputError as exc:
        raise RigInputError(f"{p} [rig] name: {exc}") from None
    scenario = _scenario_from_table(doc.scenario, f"{p} [scenario]", base) if doc.scenario is not None else None
    model = _model_config(doc.model, f"{p} [model]", base)
    render_t = _check_keys(doc.render, list(RenderSettings.__dataclass_fields__), f"{p} [render]")
    try:
        render = RenderSettings(**render_t)
    except (RigInputError, TypeError) as exc:
        raise RigInputError(f"{p} [render]: {exc}") from None
    if doc.cameras is None:
        cameras = default_cameras(doc.run.width, doc.run.height)
    else:
        cams = []
        for cname in CAMERA_NAMES:
            where = f"{p} [cameras.{cname}]"
            table: Mapping[str, Any] = getattr(doc.cameras, cname)
            if "name" in table and table["name"] != cname:
                raise RigInputError(f"{where}: name = {table['name']!r} must be {cname!r}")
            if "name" not in table:
                table = {"name": cname, **table}
            cams.append(Camera.from_dict(table, where=where))
        cameras = (cams[0], cams[1])
    zenoh_table = dict(doc.zenoh)
    security = None
    if "security" in zenoh_table:
        raw = zenoh_table.pop("security")
        if not isinstance(raw, Mapping):
            raise RigInputError(f"{p} [zenoh] security: expected a table [zenoh.security], got {raw!r}")
        try:
            sec_table = msgspec.convert(raw, SecurityTable)
        except msgspec.ValidationError as exc:
            raise validation_error(exc, str(p), {"zenoh.security": raw}, prefix=("zenoh.security",)) from None
        security = security_from_table(msgspec.structs.asdict(sec_table), base, f"{p} [zenoh.security]")
    zenoh = zenoh_settings_from_table(zenoh_table, f"{p} [zenoh]", security=security)
    extra = {k: data[k] for k in _PASSTHROUGH if k in data}
    return RigConfig(name=name, scenario=scenario, imu=doc.imu, cameras=tuple(cameras), model_config=model,
                     render=render, run=doc.run, zenoh=zenoh, extra_tables=extra, path=p,
                     given_tables=frozenset(data),
                     reference_path=doc.reference.path if doc.reference is not None else None)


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
    if cfg.reference_path is not None:
        out["reference"] = {"path": cfg.reference_path}
    for key in _PASSTHROUGH:
        if key in cfg.extra_tables:
            out[key] = cfg.extra_tables[key]
    return out


_HEADER = "# attitude-rig rig file (docs/simulator.md): units in the key names, paths relative to this file\n\n"


def rig_toml_text(cfg: RigConfig, base: Path) -> str:
    """``cfg`` as TOML text (tomli-w); paths relative to the directory ``base``."""
    try:
        return _HEADER + tomli_w.dumps(rig_to_dict(cfg, base))
    except TypeError as exc:
        raise RigInputError(f"rig file: cannot write to TOML: {exc}") from None


def dump_rig(cfg: RigConfig, path: str | Path) -> None:
    """Write ``cfg`` as TOML to ``path`` (load_rig(path) gives an equal configuration back)."""
    p = Path(path)
    text = rig_toml_text(cfg, p.resolve().parent)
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
