"""The zenoh side of ``rig``: demo, up, service NAME, listen [KEY], router (record, replay, view: cli.record)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from services.rigfile import RigConfig, load_rig
from services.runtime.messages import (
    Clock,
    FusedAttitude,
    Health,
    ImuSample,
    Message,
    PayloadError,
    Truth,
    VisionAttitude,
    decode_for_key,
    message_type_for_key,
)
from services.runtime.node import Node, NodeSettings
from services.runtime.zenoh_config import MODES, ZenohSettings, router_settings

__all__ = ["register"]

LISTEN_OPEN_TIMEOUT_S = 10.0
"""`rig listen` gives up after this long without a reachable router (services wait 30 s)."""

# ----------------------------------------------------------------------------- shared options
ConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--config", help="Rig file (TOML): \\[rig], \\[scenario], \\[imu], \\[cameras.*], \\[zenoh], \\[services.*]."
    ),
]
RigOpt = Annotated[
    str | None, typer.Option("--rig", help="Rig name: keys are rig/<rig>/... (default: \\[rig] name or 'demo').")
]
ConnectOpt = Annotated[
    list[str] | None,
    typer.Option("--connect", help="Zenoh endpoint to connect to (repeatable), default tcp/127.0.0.1:7447."),
]
ListenOpt = Annotated[list[str] | None, typer.Option("--listen", help="Zenoh endpoint to listen on (repeatable).")]
ModeOpt = Annotated[str | None, typer.Option("--mode", help=f"Zenoh mode: {', '.join(MODES)} (default client).")]
ZenohConfigOpt = Annotated[
    Path | None,
    typer.Option("--zenoh-config", help="A zenoh JSON5 config file (TLS, custom transports); flags override it."),
]
CertsOpt = Annotated[
    Path | None,
    typer.Option("--certs", help="Secure network: a directory from 'rig certs init' (TLS, user/password, access "
                 "control with the defaults; overrides \\[zenoh.security] certs)."),
]
IdentityOpt = Annotated[
    str | None,
    typer.Option("--identity", help="Who this process is on a secure network (default: the service name; "
                 "'viewer' for rig listen)."),
]


def _zenoh_from_flags(
    connect: list[str] | None, listen: list[str] | None, mode: str | None, zenoh_config: Path | None
) -> ZenohSettings:
    return ZenohSettings(
        mode=mode,
        connect=tuple(connect) if connect else None,
        listen=tuple(listen) if listen else None,
        config_file=zenoh_config,
    )


def node_setup(
    service: str,
    config: Path | None,
    rig: str | None,
    connect: list[str] | None,
    listen: list[str] | None,
    mode: str | None,
    zenoh_config: Path | None,
    *,
    announce: bool = True,
) -> tuple[RigConfig, NodeSettings]:
    """Rig file + node settings from the shared flags (flags override the file's [zenoh] table)."""
    rigfile = load_rig(config)
    zs = with_identity(rigfile.zenoh.merged(_zenoh_from_flags(connect, listen, mode, zenoh_config)), service)
    return rigfile, NodeSettings(service=service, rig=rig or rigfile.name, zenoh=zs, announce=announce)


def with_identity(zs: ZenohSettings, service: str, certs: Path | None = None, identity: str | None = None
                  ) -> ZenohSettings:
    """``zs`` with security from ``--certs`` / ``RIG_CERTS`` when the rig file has none, and this process's
    identity: ``--identity``, else ``RIG_IDENTITY``, else ``[zenoh.security] identity``, else the service name
    (``viewer`` for tools such as ``rig listen``)."""
    import dataclasses
    import os

    from services.runtime.node import SERVICE_NAMES
    from services.runtime.security import IDENTITY_ENV, SecuritySettings, security_from_env

    sec = zs.security
    if certs is not None:
        sec = dataclasses.replace(sec, certs_dir=certs) if sec is not None else SecuritySettings(certs_dir=certs)
    elif sec is None:
        sec = security_from_env()
    if sec is None:
        return zs
    who = identity or os.environ.get(IDENTITY_ENV, "").strip() or sec.identity
    if not who:
        who = service if service in SERVICE_NAMES else "viewer"
    return dataclasses.replace(zs, security=sec, identity=who)


# ----------------------------------------------------------------------------- live line formatting
def _fmt(x: float | None, width: int = 7, prec: int = 2) -> str:
    return " " * (width - 1) + "-" if x is None else f"{x:+{width}.{prec}f}"


def _sig(value: float | None) -> str:
    """An Euler 1σ for display ("-" where undefined: the gimbal band)."""
    return "-" if value is None else f"{value:.2f}"


def format_line(msg: Message, *, t0_ns: int | None = None, lag_ms: float | None = None) -> str:
    """One human line summarising ``msg`` (used by ``rig listen``)."""
    t = (msg.t_ns - t0_ns) / 1e9 if t0_ns is not None else msg.t_ns / 1e9
    head = f"t={t:10.3f}s seq={msg.seq:<7d}"
    tail = f" lag={lag_ms:6.1f}ms" if lag_ms is not None else ""
    if isinstance(msg, FusedAttitude):
        return (
            f"{head} roll={_fmt(msg.roll_deg)}° pitch={_fmt(msg.pitch_deg)}° yaw={_fmt(msg.yaw_deg)}° "
            f"σ=({_sig(msg.roll_sigma_deg)},{_sig(msg.pitch_sigma_deg)},{_sig(msg.yaw_sigma_deg)})° "
            f"q={_fmt(msg.q_rad_s, 6)}rad/s mode={msg.mode}{' IMU-LOST' if msg.imu_lost else ''}{tail}"
        )
    if isinstance(msg, VisionAttitude | Truth):
        extra = f" ok={msg.ok} n={msg.n_points}" if isinstance(msg, VisionAttitude) else ""
        return (
            f"{head} roll={_fmt(msg.roll_deg)}° pitch={_fmt(msg.pitch_deg)}° yaw={_fmt(msg.yaw_deg)}°{extra}{tail}"
        )
    if isinstance(msg, Clock):
        return f"{head} clock t_s={msg.t_s:.3f} start_ns={msg.start_ns}{tail}"
    if isinstance(msg, ImuSample):
        return (
            f"{head} g=({_fmt(msg.gx_rad_s, 7, 3)},{_fmt(msg.gy_rad_s, 7, 3)},{_fmt(msg.gz_rad_s, 7, 3)})rad/s "
            f"a=({_fmt(msg.ax_m_s2)},{_fmt(msg.ay_m_s2)},{_fmt(msg.az_m_s2)})m/s²{tail}"
        )
    ins = " ".join(
        f"[{i.key.rsplit('/', 2)[-2] + '/' + i.key.rsplit('/', 1)[-1]} {i.rate_hz:.0f}Hz gaps={i.seq_gaps} "
        f"bad={i.decode_errors} drops={i.queue_drops}]"
        for i in msg.inputs
    )
    return f"{msg.service}: {msg.status} up={msg.uptime_s:.0f}s {ins} {msg.message}"


def run_listen(
    node_settings: NodeSettings,
    key: str,
    *,
    as_json: bool,
    count: int | None,
    duration_s: float | None,
    out: Any = None,
) -> int:
    """Print samples of ``key``: one line updated in place (TTY) or JSON lines (``as_json``)."""
    stream = out or sys.stdout
    state: dict[str, Any] = {"n": 0, "last_print": 0.0, "t0": None}
    in_place = not as_json and stream.isatty() and message_type_for_key(key) is not Health

    def on_raw(k: str, payload: bytes, arrival_ns: int) -> None:
        if count is not None and state["n"] >= count:
            return  # samples already in flight when the count was reached
        if as_json:
            try:
                obj = json.loads(payload)
            except (json.JSONDecodeError, UnicodeDecodeError):
                obj = {"payload_text": payload.decode("utf-8", "replace")}
            if isinstance(obj, dict):
                obj = {"key": k, **obj}
            stream.write(json.dumps(obj) + "\n")
            stream.flush()
            state["n"] += 1
            return
        try:
            msg = decode_for_key(k, payload)
        except PayloadError as exc:
            stream.write(f"{k}: bad payload: {exc}\n")
            return
        state["n"] += 1
        if isinstance(msg, Truth) and state["t0"] is None:
            state["t0"] = msg.t_ns - round(msg.t_s * 1e9)
        now = time.monotonic()
        if in_place and now - state["last_print"] < 0.1 and (count is None or state["n"] < count):
            return
        state["last_print"] = now
        line = format_line(msg, lag_ms=(arrival_ns - msg.t_ns) / 1e6 if not isinstance(msg, Health) else None)
        if in_place:
            stream.write("\r\x1b[2K" + line[:200])
        else:
            stream.write(line + "\n")
        stream.flush()

    with Node(node_settings) as node:
        node.subscribe_raw(key, on_raw)
        deadline = None if duration_s is None else time.monotonic() + duration_s
        while node.running and (count is None or state["n"] < count):
            if deadline is not None and time.monotonic() >= deadline:
                break
            node.poll(0.1)
    if in_place:
        stream.write("\n")
    n: int = state["n"]
    return n


# ----------------------------------------------------------------------------- registration
def register(app: typer.Typer) -> None:
    """Add the zenoh commands."""
    service_app = typer.Typer(
        help="Run one service process (sim, imu, vision, fusion) connected to the zenoh network.",
        no_args_is_help=True,
    )
    app.add_typer(service_app, name="service")

    @app.command("router")
    def router_cmd(
        listen: ListenOpt = None,
        connect: Annotated[
            list[str] | None,
            typer.Option("--connect", help="Another router to link to (repeatable): one network over several sites."),
        ] = None,
        zenoh_config: ZenohConfigOpt = None,
        rig: RigOpt = None,
        config: ConfigOpt = None,
        certs: CertsOpt = None,
        service: Annotated[
            list[str] | None,
            typer.Option("--service", help="Services of the access policy (repeatable; default \\[services] run)."),
        ] = None,
    ) -> None:
        """Run a zenoh router (default listening on tcp/127.0.0.1:7447; use --listen tcp/0.0.0.0:7447 for a LAN).
        With \\[zenoh.security] (or --certs) it enforces TLS, credentials and the rig's access policy."""
        from services.runtime.supervisor import run_router, supervisor_settings_from_rigfile

        rigfile = load_rig(config)
        settings = router_settings(tuple(listen) if listen else None, zenoh_config)
        if connect:
            settings = settings.merged(ZenohSettings(connect=tuple(connect)))
        sec = with_identity(ZenohSettings(security=rigfile.zenoh.security), "router", certs).security
        if sec is not None:
            settings = settings.merged(ZenohSettings(security=sec))
        services = tuple(service) if service else supervisor_settings_from_rigfile(rigfile).run
        run_router(settings, rig=rig or rigfile.name, services=services)

    @service_app.command("sim")
    def service_sim(
        config: ConfigOpt = None,
        rig: RigOpt = None,
        connect: ConnectOpt = None,
        listen: ListenOpt = None,
        mode: ModeOpt = None,
        zenoh_config: ZenohConfigOpt = None,
        scenario: Annotated[
            str | None, typer.Option(help="Built-in scenario (default: the rig file's \\[scenario], else paper-pitch).")
        ] = None,
        rate: Annotated[float | None, typer.Option("--rate", help="Truth publication rate, Hz (default 100).")] = None,
        duration: Annotated[float | None, typer.Option(help="Stop after this much scenario time, s.")] = None,
        start_ns: Annotated[
            int | None, typer.Option(help="Rig-clock time of scenario t=0 (UNIX ns); default now + start delay.")
        ] = None,
        wait_for: Annotated[
            list[str] | None,
            typer.Option(help="Start the clock only once this service is alive (repeatable; rig up sets it)."),
        ] = None,
    ) -> None:
        """Publish ground truth of the scenario on rig/<rig>/truth (owns the scenario clock)."""
        from services.nodes.sim import SimServiceSettings, run_sim_service, scenario_for

        rigfile, ns = node_setup("sim", config, rig, connect, listen, mode, zenoh_config)
        settings = SimServiceSettings.from_table(
            rigfile.service_table("sim"),
            rate_hz=rate,
            duration_s=duration,
            start_ns=start_ns,
            wait_for=tuple(wait_for) if wait_for else None,
        )
        run_sim_service(ns, settings, scenario_for(rigfile, scenario))

    @app.command("listen")
    def listen_cmd(
        key: Annotated[
            str | None, typer.Argument(help="Key expression (default rig/<rig>/attitude/fused); wildcards allowed.")
        ] = None,
        as_json: Annotated[bool, typer.Option("--json", help="One JSON line per sample (adds key).")] = False,
        count: Annotated[int | None, typer.Option(help="Exit after this many samples.")] = None,
        duration: Annotated[float | None, typer.Option(help="Exit after this many seconds.")] = None,
        config: ConfigOpt = None,
        rig: RigOpt = None,
        connect: ConnectOpt = None,
        listen: ListenOpt = None,
        mode: ModeOpt = None,
        zenoh_config: ZenohConfigOpt = None,
        certs: CertsOpt = None,
        identity: IdentityOpt = None,
    ) -> None:
        """Show a topic live: one line updated in place (angles in degrees), or --json lines for scripts."""
        import dataclasses

        _, ns = node_setup("listen", config, rig, connect, listen, mode, zenoh_config, announce=False)
        ns = dataclasses.replace(ns, open_timeout_s=LISTEN_OPEN_TIMEOUT_S,
                                 zenoh=with_identity(ns.zenoh, "listen", certs, identity))
        from services.runtime.messages import topics

        run_listen(ns, key or topics(ns.rig).fused, as_json=as_json, count=count, duration_s=duration)

    _register_services(app, service_app)


def _register_services(app: typer.Typer, service_app: typer.Typer) -> None:
    """`rig service imu|vision|fusion`, `rig up`, `rig demo`."""

    @service_app.command("imu")
    def service_imu(
        config: ConfigOpt = None,
        rig: RigOpt = None,
        connect: ConnectOpt = None,
        listen: ListenOpt = None,
        mode: ModeOpt = None,
        zenoh_config: ZenohConfigOpt = None,
        source: Annotated[str | None, typer.Option(help="sim | csv | serial (default sim).")] = None,
        path: Annotated[
            Path | None, typer.Option(help="csv source: IMU CSV (default imu.csv next to --config).")
        ] = None,
        port: Annotated[str | None, typer.Option(help="serial source: port or pyserial URL (loop://).")] = None,
        protocol: Annotated[str | None, typer.Option(help="serial source: csvline | vectornav | witmotion.")] = None,
        baud: Annotated[int | None, typer.Option(help="serial source: baud rate, bit/s.")] = None,
        mounting: Annotated[str | None, typer.Option(
            help="serial source: sensor axes → body FRD (frd, flu, rfu, euler:R,P,Y, matrix:...; default: the "
            "protocol's usual axes).")] = None,
        calibration: Annotated[Path | None, typer.Option(
            help="IMU calibration TOML from 'rig imu calibrate'; its biases are subtracted from every sample.")]
        = None,
        clock: Annotated[
            str | None, typer.Option(help="Simulated sources: 'sim' (epoch from rig/<rig>/clock) or 'local'.")
        ] = None,
        start_ns: Annotated[int | None, typer.Option(help="Rig-clock time of scenario t=0, UNIX ns.")] = None,
        scenario: Annotated[str | None, typer.Option(help="sim source: built-in scenario (default: rig file).")] = None,
        preset: Annotated[str | None, typer.Option(help="sim source: IMU preset (default \\[imu] preset).")] = None,
        rate: Annotated[float | None, typer.Option("--rate", help="sim source: sample rate, Hz.")] = None,
        seed: Annotated[int | None, typer.Option(help="sim source: noise seed.")] = None,
    ) -> None:
        """Publish IMU samples (rad/s, m/s², body FRD) on rig/<rig>/imu/raw at their sensor times."""
        from services.nodes.imu import ImuServiceSettings, run_imu_service, sim_spec_from_rig
        from services.nodes.sim import scenario_for

        rigfile, ns = node_setup("imu", config, rig, connect, listen, mode, zenoh_config)
        settings = ImuServiceSettings.from_table(
            rigfile.service_table("imu"),
            source=source,
            path=str(path) if path else None,
            port=port,
            protocol=protocol,
            baud=baud,
            mounting=mounting,
            calibration=str(calibration) if calibration else None,
            clock=clock,
            start_ns=start_ns,
        )
        sim_spec = None
        csv_path = None
        if settings.source == "sim":
            sim_spec = sim_spec_from_rig(
                rigfile.imu,
                scenario_for(rigfile, scenario),
                preset=preset,
                rate_hz=rate,
                seed=seed,
            )
        elif settings.source == "csv":
            csv_path = Path(settings.path) if settings.path else (rigfile.run_dir or Path()) / "imu.csv"
        imu_preset = preset or (rigfile.imu.preset if "imu" in rigfile.given_tables else None)
        run_imu_service(ns, settings, sim_spec=sim_spec, csv_path=csv_path, preset=imu_preset)

    @service_app.command("fusion")
    def service_fusion(
        config: ConfigOpt = None,
        rig: RigOpt = None,
        connect: ConnectOpt = None,
        listen: ListenOpt = None,
        mode: ModeOpt = None,
        zenoh_config: ZenohConfigOpt = None,
        decimate: Annotated[int | None, typer.Option(help="Publish every n-th IMU-rate estimate (default 1).")] = None,
        imu_timeout_ms: Annotated[
            float | None, typer.Option(help="No IMU for this long → IMU lost, vision-only output (ms, default 100).")
        ] = None,
        imu_preset: Annotated[
            str | None, typer.Option(help="Filter noise model from this IMU preset (default \\[imu] preset).")
        ] = None,
        dispatch: Annotated[
            str | None, typer.Option(help="'callback' (lowest latency, default) or 'queue' (bounded inbox).")
        ] = None,
    ) -> None:
        """Fuse rig/<rig>/imu/raw and rig/<rig>/vision/attitude (EKF); publish rig/<rig>/attitude/fused."""
        from services.nodes.fusion import FusionServiceSettings, filter_settings_for, run_fusion_service

        rigfile, ns = node_setup("fusion", config, rig, connect, listen, mode, zenoh_config)
        settings = FusionServiceSettings.from_table(
            rigfile.service_table("fusion"),
            decimate=decimate,
            imu_timeout_ms=imu_timeout_ms,
            imu_preset=imu_preset,
            dispatch=dispatch,
        )
        filter_settings = filter_settings_for(settings, rigfile.imu if "imu" in rigfile.given_tables else None)
        from imu.limits import sensor_limits_for_preset

        preset = settings.imu_preset or (rigfile.imu.preset if "imu" in rigfile.given_tables else None)
        run_fusion_service(ns, settings, filter_settings, limits=sensor_limits_for_preset(preset))

    @service_app.command("vision")
    def service_vision(
        config: ConfigOpt = None,
        rig: RigOpt = None,
        connect: ConnectOpt = None,
        listen: ListenOpt = None,
        mode: ModeOpt = None,
        zenoh_config: ZenohConfigOpt = None,
        source: Annotated[str | None, typer.Option(help="run-dir | video | camera (default run-dir).")] = None,
        path: Annotated[
            Path | None, typer.Option(help="run-dir source: run directory (default: directory of --config).")
        ] = None,
        video: Annotated[
            list[Path] | None, typer.Option(help="video source: top then side video file (give twice).")
        ] = None,
        device: Annotated[
            list[str] | None, typer.Option(help="camera source: top then side device index or URL (give twice).")
        ] = None,
        fps: Annotated[float | None, typer.Option(help="video/camera frame rate, Hz.")] = None,
        method: Annotated[str | None, typer.Option(help="Vision method (default: the most accurate).")] = None,
        clock: Annotated[str | None, typer.Option(help="run-dir: 'sim' (epoch from the rig clock) or 'local'.")] = None,
        start_ns: Annotated[int | None, typer.Option(help="Rig-clock time of scenario t=0, UNIX ns.")] = None,
        max_lag_ms: Annotated[
            float | None, typer.Option(help="Skip to the newest frame when further behind than this, ms.")
        ] = None,
    ) -> None:
        """Estimate attitude from two cameras; publish rig/<rig>/vision/attitude stamped at capture time."""
        from services.nodes.vision import VisionServiceSettings, run_vision_service, vision_inputs

        rigfile, ns = node_setup("vision", config, rig, connect, listen, mode, zenoh_config)
        settings = VisionServiceSettings.from_table(
            rigfile.service_table("vision"),
            source=source,
            path=str(path) if path else None,
            videos=tuple(str(v) for v in video) if video else None,
            devices=tuple(int(d) if d.isdigit() else d for d in device) if device else None,
            fps=fps,
            method=method,
            clock=clock,
            start_ns=start_ns,
            max_lag_ms=max_lag_ms,
        )
        estimator, frames = vision_inputs(rigfile, settings)
        run_vision_service(ns, settings, estimator=estimator, frames=frames)


    @app.command("up")
    def up_cmd(
        config: ConfigOpt = None,
        rig: RigOpt = None,
        connect: ConnectOpt = None,
        mode: ModeOpt = None,
        zenoh_config: ZenohConfigOpt = None,
        only: Annotated[
            list[str] | None, typer.Option(help="Start only these services (repeatable; default \\[services] run).")
        ] = None,
        router: Annotated[
            bool | None, typer.Option("--router/--no-router", help="Also run the zenoh router (default yes).")
        ] = None,
        router_listen: Annotated[
            list[str] | None,
            typer.Option(help="Router listen endpoint (repeatable; default the services' connect endpoint)."),
        ] = None,
        keep_running: Annotated[
            bool, typer.Option("--keep-running", help="Stay up when a service finishes its input (end of frames).")
        ] = False,
        certs: CertsOpt = None,
    ) -> None:
        """Start the configured services (and a router) as child processes; restart crashed ones; Ctrl-C stops all."""
        import dataclasses

        from services.runtime.supervisor import (
            Supervisor,
            check_listen_free,
            supervisor_settings_from_rigfile,
            up_specs,
        )

        rigfile = load_rig(config)
        sup = supervisor_settings_from_rigfile(rigfile)
        rig_services = sup.run  # the access policy covers them all, wherever they run
        if only:
            sup = dataclasses.replace(sup, run=tuple(only))
        elif config is None:
            sup = dataclasses.replace(sup, run=tuple(n for n in sup.run if n != "vision"))
            typer.echo("rig up: no --config: starting sim, imu, fusion (vision needs a rig file)", err=True)
        if router is not None:
            sup = dataclasses.replace(sup, router=router)
        zs = rigfile.zenoh.merged(_zenoh_from_flags(connect, None, mode, zenoh_config))
        if certs is not None:
            import os

            from services.runtime.security import CERTS_ENV

            os.environ[CERTS_ENV] = str(certs.resolve())  # every child inherits it
        zs = with_identity(zs, "router", certs)
        if zs.security is not None:  # a missing certificate or password: one error before anything starts
            dataclasses.replace(zs, mode="router").security_items(rig=rig or rigfile.name, services=rig_services)
            for name in sup.run:
                dataclasses.replace(zs, identity=name).security_items()
            zs = dataclasses.replace(zs, identity=None)
        specs = up_specs(config, sup, zs, rig=rig, router_listen=router_listen, acl_services=rig_services)
        if sup.router:
            router_args = specs[0].args
            check_listen_free([router_args[i + 1] for i, a in enumerate(router_args[:-1]) if a == "--listen"]
                              or ["tcp/127.0.0.1:7447"])
        rc = Supervisor(specs, backoff_s=sup.restart_backoff_s, backoff_max_s=sup.restart_backoff_max_s,
                        stop_when_finished=not keep_running).run()
        if rc:
            raise typer.Exit(rc)


    @app.command("demo")
    def demo_cmd(
        duration: Annotated[float, typer.Option(help="Scenario length, s (real time).")] = 20.0,
        scenario: Annotated[str, typer.Option(help="Built-in scenario (paper-pitch, rig-3dof, heave, static).")] = (
            "paper-pitch"
        ),
        run_dir: Annotated[Path, typer.Option(help="Pre-rendered run directory (reused while settings match).")] = Path(
            "runs/demo"
        ),
        fresh: Annotated[bool, typer.Option(help="Render the simulated run again even if cached.")] = False,
        camera_rate: Annotated[float, typer.Option(help="Camera frame rate, Hz.")] = 25.0,
        imu_rate: Annotated[float, typer.Option(help="IMU sample rate, Hz.")] = 400.0,
        width: Annotated[int, typer.Option(help="Camera image width, px (1280 = full sensor; see README).")] = 640,
        height: Annotated[int, typer.Option(help="Camera image height, px.")] = 512,
        imu: Annotated[str, typer.Option(help="IMU preset of the simulated IMU (and filter noise model).")] = "mpu6050",
        seed: Annotated[int, typer.Option(help="Seed of the simulated run.")] = 1,
        method: Annotated[str | None, typer.Option(help="Vision method (default: the most accurate).")] = None,
        port: Annotated[int, typer.Option(help="Router port on 127.0.0.1 (services and your subscribers).")] = 7447,
        rig: Annotated[str, typer.Option(help="Rig name (keys rig/<rig>/...).")] = "demo",
        kill_imu_at: Annotated[
            float | None, typer.Option(help="Kill the imu process at this scenario time, s (shows IMU-loss handling).")
        ] = None,
        no_live: Annotated[bool, typer.Option("--no-live", help="No live line (summary only).")] = False,
        realtime: Annotated[
            bool,
            typer.Option(help="Router, imu and fusion at SCHED_FIFO 10 when permitted (root / CAP_SYS_NICE)."),
        ] = True,
    ) -> None:
        """Everything simulated on this machine over zenoh, in real time: live fused vs truth, then a summary
        (vision-only vs fused vs the paper, lags), plots and recordings under RUN_DIR/live-<time>/."""
        from services.runtime.demo import DemoSettings, run_demo

        run_demo(
            DemoSettings(
                scenario=scenario,
                duration_s=duration,
                camera_rate_hz=camera_rate,
                imu_rate_hz=imu_rate,
                width=width,
                height=height,
                imu_preset=imu,
                seed=seed,
                method=method,
                run_dir=run_dir,
                fresh=fresh,
                port=port,
                rig=rig,
                kill_imu_at_s=kill_imu_at,
                live=not no_live,
                rt_priority=10 if realtime else None,
            )
        )
