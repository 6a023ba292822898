"""Recordings and viewers: ``rig record``, ``rig replay``, ``rig convert``, ``rig export``, ``rig view``, and
``rig service ros2`` (the fused attitude in rmw_zenoh's wire format)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from fusion.errors import RigInputError
from services.cli.net import ConfigOpt, ConnectOpt, ListenOpt, ModeOpt, RigOpt, ZenohConfigOpt, node_setup

__all__ = ["register"]


def _service_app(app: typer.Typer) -> typer.Typer:
    for group in app.registered_groups:
        if group.name == "service" and group.typer_instance is not None:
            return group.typer_instance
    raise RuntimeError("the `service` command group must be registered before services.cli.record")


def register(app: typer.Typer) -> None:
    """Add the recording, replay, view and ROS 2 commands."""

    @app.command("record")
    def record_cmd(
        out: Annotated[Path, typer.Argument(help="Recording to write: OUT.mcap (MCAP), or OUT.jsonl (JSON lines).")],
        keys: Annotated[str | None, typer.Option(help="Key expression to record (default rig/<rig>/**).")] = None,
        duration: Annotated[float | None, typer.Option(help="Stop after this many seconds (default: Ctrl-C).")] = None,
        images: Annotated[
            Path | None,
            typer.Option(help="Run directory whose camera frames go into the MCAP as foxglove.CompressedImage."),
        ] = None,
        image_rate: Annotated[float, typer.Option(help="Camera frames per second kept with --images.")] = 5.0,
        config: ConfigOpt = None,
        rig: RigOpt = None,
        connect: ConnectOpt = None,
        listen: ListenOpt = None,
        mode: ModeOpt = None,
        zenoh_config: ZenohConfigOpt = None,
    ) -> None:
        """Record zenoh traffic: one MCAP channel per key (JSON, schema rig.<Type>, log time = arrival), plus
        foxglove.FrameTransform / SceneUpdate channels for viewers."""
        from services.io.record import run_record

        if images is not None and not images.is_dir():
            raise RigInputError(f"--images {str(images)!r}: not a directory")
        _, ns = node_setup("record", config, rig, connect, listen, mode, zenoh_config)
        n = run_record(ns, out, keys or f"rig/{ns.rig}/**", duration_s=duration, images=images,
                       image_rate_hz=image_rate)
        typer.echo(f"{n} samples recorded to {out}", err=True)

    @app.command("replay")
    def replay_cmd(
        recording: Annotated[Path, typer.Argument(help="A recording (MCAP or JSON lines) of rig record / rig demo.")],
        speed: Annotated[float, typer.Option(help="Playback speed factor (2 = twice as fast).")] = 1.0,
        to_rig: Annotated[str | None, typer.Option(help="Publish under rig/<to-rig>/... instead.")] = None,
        topics: Annotated[
            list[str] | None,
            typer.Option(
                "--topics",
                help="Keys to replay (repeatable): a suffix such as imu/raw, or a key expression. "
                "Default: imu/raw, vision/attitude, attitude/fused, truth.",
            ),
        ] = None,
        fused: Annotated[bool, typer.Option(help="Also replay attitude/fused (off: a live fusion redoes it).")] = True,
        config: ConfigOpt = None,
        rig: RigOpt = None,
        connect: ConnectOpt = None,
        listen: ListenOpt = None,
        mode: ModeOpt = None,
        zenoh_config: ZenohConfigOpt = None,
    ) -> None:
        """Republish a recording with its recorded timing (arrival spacing ÷ --speed)."""
        from services.io.record import DEFAULT_REPLAY_TOPICS, replay

        if not recording.is_file():
            raise RigInputError(f"recording {str(recording)!r} does not exist")
        _, ns = node_setup("replay", config, rig, connect, listen, mode, zenoh_config)
        include = tuple(topics) if topics else DEFAULT_REPLAY_TOPICS
        if not fused:
            include = tuple(t for t in include if t != "attitude/fused")
        n = replay(ns, recording, speed=speed, rig=to_rig, include=include)
        typer.echo(f"{n} samples replayed from {recording}", err=True)

    @app.command("convert")
    def convert_cmd(
        recording: Annotated[Path, typer.Argument(help="A JSON-lines recording (.jsonl) of an earlier `rig record`.")],
        out: Annotated[Path, typer.Argument(help="MCAP file to write.")],
        rig: RigOpt = None,
    ) -> None:
        """Convert a JSON-lines recording to MCAP (same channels as `rig record OUT.mcap`)."""
        from services.io.mcap_record import read_samples, write_mcap

        samples = list(read_samples(recording))
        name = rig or (samples[0].key.split("/")[1] if samples and samples[0].key.startswith("rig/") else "demo")
        n = write_mcap(out, name, samples)
        typer.echo(f"{n} samples converted to {out}", err=True)

    @app.command("export")
    def export_cmd(
        recording: Annotated[Path, typer.Argument(help="A recording (MCAP or JSON lines).")],
        rosbag2: Annotated[Path, typer.Option("--rosbag2", help="rosbag2 directory to write (MCAP storage, CDR).")],
        ros_prefix: Annotated[str | None, typer.Option(help="ROS topic prefix (default /<rig>).")] = None,
    ) -> None:
        """Export a recording as a rosbag2 (sensor_msgs/msg/Imu, geometry_msgs/msg/QuaternionStamped of the fused
        attitude, the same for vision and truth)."""
        from services.nodes.ros2 import export_rosbag2

        counts = export_rosbag2(recording, rosbag2, ros_prefix=ros_prefix)
        typer.echo(f"rosbag2 {rosbag2}: " + ", ".join(f"{t} {n}" for t, n in counts.items()), err=True)

    @app.command("view")
    def view_cmd(
        recording: Annotated[
            Path | None, typer.Argument(help="Play this MCAP recording instead of the live topics (seek, pause).")
        ] = None,
        port: Annotated[int, typer.Option(help="Foxglove WebSocket port (ws://HOST:PORT; 0 = any free port).")] = 8765,
        host: Annotated[str, typer.Option(help="Address to serve on (0.0.0.0 for the LAN).")] = "127.0.0.1",
        images: Annotated[
            Path | None, typer.Option(help="Live: a run directory whose camera frames are shown at --image-rate.")
        ] = None,
        image_rate: Annotated[float, typer.Option(help="Camera frames per second with --images.")] = 5.0,
        config: ConfigOpt = None,
        rig: RigOpt = None,
        connect: ConnectOpt = None,
        listen: ListenOpt = None,
        mode: ModeOpt = None,
        zenoh_config: ZenohConfigOpt = None,
    ) -> None:
        """Serve a Foxglove WebSocket (open ws://127.0.0.1:8765 in Foxglove or Lichtblick; layout in
        docs/foxglove-layout.json): the live rig topics, or a recording with seek and pause."""
        from services.io.mcap_view import ViewSettings, run_view

        settings = ViewSettings(host=host, port=port, images=images, image_rate_hz=image_rate)
        if recording is not None:
            if not recording.is_file():
                raise RigInputError(f"recording {str(recording)!r} does not exist")
            run_view(None, settings, recording=recording)
        else:
            _, ns = node_setup("view", config, rig, connect, listen, mode, zenoh_config)
            run_view(ns, settings)

    service_app = _service_app(app)

    @service_app.command("ros2")
    def service_ros2(
        domain: Annotated[int, typer.Option(help="ROS_DOMAIN_ID.")] = 0,
        ros_prefix: Annotated[str | None, typer.Option(help="ROS topic prefix (default /<rig>).")] = None,
        node_name: Annotated[str, typer.Option(help="ROS node name.")] = "attitude_rig",
        config: ConfigOpt = None,
        rig: RigOpt = None,
        connect: ConnectOpt = None,
        listen: ListenOpt = None,
        mode: ModeOpt = None,
        zenoh_config: ZenohConfigOpt = None,
    ) -> None:
        """Publish the fused attitude to ROS 2 over rmw_zenoh (no ROS install needed): sensor_msgs/msg/Imu on
        <prefix>/imu and geometry_msgs/msg/QuaternionStamped on <prefix>/attitude (ENU/FLU, REP 103)."""
        from services.nodes.ros2 import Ros2Settings, run_ros2_service

        _, ns = node_setup("ros2", config, rig, connect, listen, mode, zenoh_config)
        run_ros2_service(ns, Ros2Settings(domain_id=domain, prefix=ros_prefix, node_name=node_name))
