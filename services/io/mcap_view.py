"""``rig view``: a Foxglove WebSocket server (Foxglove, Lichtblick) of the live rig topics or of a recording.

Live: every zenoh sample under ``rig/<rig>/**`` goes through :class:`~services.io.mcap_channels.RigChannels` into
the server's context — the same channels, schemas and derived transforms / scene / error as an MCAP
recording. With ``images``: a run directory's camera frames, placed on the rig clock by the truth
(``t_ns − t_s``), shown as their sensor time passes.

Recording: the rig samples of an MCAP (or JSON-lines) recording are played at their recorded arrival
times with the SDK's playback control (play, pause, speed, seek; the app's timeline shows the
recording's range). Derived channels are recomputed from the rig samples while playing.
"""

from __future__ import annotations

import bisect
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import foxglove
from foxglove.websocket import Capability, PlaybackCommand, PlaybackState, PlaybackStatus, WebSocketServer

from fusion.errors import RigInputError
from services.io.mcap_channels import RigChannels
from services.io.mcap_record import default_mesh, read_samples, run_images
from services.io.record import RecordedSample
from services.runtime.messages import PayloadError, Truth, decode
from services.runtime.node import Node, NodeSettings

__all__ = ["Player", "ViewSettings", "run_view"]

SERVER_NAME: Final = "attitude-rig"
_TICK_S: Final = 0.01
"""Playback loop period: messages due within a tick are logged together, time is broadcast once per tick."""


@dataclass(frozen=True)
class ViewSettings:
    """``rig view``: server address and port, optional live camera frames (run directory, frames per second)."""

    host: str = "127.0.0.1"
    port: int = 8765
    images: Path | None = None
    image_rate_hz: float = 5.0

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise RigInputError(f"--port {self.port}: must be 0..65535")
        if self.images is not None and not self.images.is_dir():
            raise RigInputError(f"--images {str(self.images)!r}: not a directory")


class _Listener(foxglove.websocket.ServerListener):
    """Re-logs the model scene whenever a client subscribes to it (it is logged once, not streamed); hands
    playback control requests to the player."""

    def __init__(self) -> None:
        self.channels: RigChannels | None = None
        self.player: Player | None = None

    def on_subscribe(self, client: Any, channel: Any) -> None:
        if self.channels is not None and channel.topic == self.channels.scene_topic:
            self.channels.log_scene_now()

    def on_playback_control_request(self, playback_control_request: Any) -> PlaybackState | None:
        return self.player.control(playback_control_request) if self.player is not None else None


def _start(settings: ViewSettings, context: foxglove.Context, listener: _Listener,
           **kw: Any) -> WebSocketServer:
    try:
        return foxglove.start_server(name=SERVER_NAME, host=settings.host, port=settings.port, context=context,
                                     server_listener=listener, **kw)
    except RuntimeError as exc:
        raise RigInputError(f"rig view: cannot serve on {settings.host}:{settings.port} ({exc})") from None


# ------------------------------------------------------------------------------------------------ playback
class Player:
    """Plays recorded samples through :class:`RigChannels` at their arrival times; play / pause / speed / seek.

    Thread-safe: :meth:`control` runs on the server's thread, :meth:`step` on the playback loop's."""

    def __init__(self, samples: list[RecordedSample], channels: RigChannels) -> None:
        if not samples:
            raise RigInputError("rig view: the recording has no rig samples")
        self.samples = sorted(samples, key=lambda s: s.arrival_ns)
        self._times = [s.arrival_ns for s in self.samples]
        self.channels = channels
        self.start_ns = self._times[0]
        self.end_ns = self._times[-1]
        self._lock = threading.Lock()
        self.status = PlaybackStatus.Playing
        self.speed = 1.0
        self.current_ns = self.start_ns
        self._index = 0
        self._mono = time.monotonic()
        self.did_seek = False

    def control(self, request: Any) -> PlaybackState:
        """Apply a playback control request (command, speed, optional seek time ns); returns the new state."""
        with self._lock:
            self._advance_clock()
            if request.playback_speed and request.playback_speed > 0:
                self.speed = float(request.playback_speed)
            if request.seek_time is not None:
                self.current_ns = min(max(int(request.seek_time), self.start_ns), self.end_ns)
                self._index = bisect.bisect_left(self._times, self.current_ns)
                self.did_seek = True
            if request.playback_command == PlaybackCommand.Pause:
                self.status = PlaybackStatus.Paused
            elif request.playback_command == PlaybackCommand.Play:
                if self._index >= len(self.samples):  # play after the end: from the start
                    self.current_ns, self._index = self.start_ns, 0
                self.status = PlaybackStatus.Playing
            return self._state(request.request_id)

    def state_now(self) -> PlaybackState:
        """The current playback state (to broadcast when it changes on its own, e.g. at the end)."""
        with self._lock:
            return self._state()

    def _state(self, request_id: str | None = None) -> PlaybackState:
        state = PlaybackState(status=self.status, current_time=self.current_ns, playback_speed=self.speed,
                              did_seek=self.did_seek, request_id=request_id)
        self.did_seek = False
        return state

    def _advance_clock(self) -> None:
        now = time.monotonic()
        if self.status == PlaybackStatus.Playing:
            self.current_ns = min(self.end_ns, self.current_ns + round((now - self._mono) * 1e9 * self.speed))
        self._mono = now

    def step(self) -> int:
        """Log every sample due by the playback clock; returns how many (0 when paused or ended)."""
        with self._lock:
            self._advance_clock()
            if self.status != PlaybackStatus.Playing:
                return 0
            n = 0
            while self._index < len(self.samples) and self._times[self._index] <= self.current_ns:
                s = self.samples[self._index]
                self.channels.log(s.key, s.payload, s.arrival_ns)
                self._index += 1
                n += 1
            if self._index >= len(self.samples):
                self.status = PlaybackStatus.Ended
            return n


def _play(recording: Path, settings: ViewSettings, stop: threading.Event | None) -> None:
    import signal

    if stop is None:
        stop = threading.Event()
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, lambda _sig, _frame: stop.set())
    samples = list(read_samples(recording))
    context = foxglove.Context()
    rig = samples[0].key.split("/")[1] if samples and samples[0].key.startswith("rig/") else "demo"
    channels = RigChannels(context, rig, mesh=default_mesh())
    player = Player(samples, channels)
    listener = _Listener()
    listener.channels, listener.player = channels, player
    server = _start(settings, context, listener, capabilities=[Capability.PlaybackControl, Capability.Time],
                    playback_time_range=(player.start_ns, player.end_ns))
    print(f"rig view: {recording} on ws://{settings.host}:{server.port} (open it in Foxglove or Lichtblick)",
          file=sys.stderr, flush=True)
    last_status = player.status
    try:
        while not stop.is_set():
            player.step()
            server.broadcast_time(player.current_ns)
            if player.status != last_status:
                server.broadcast_playback_state(player.state_now())
                last_status = player.status
            time.sleep(_TICK_S)
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()


# ------------------------------------------------------------------------------------------------ live
def _live_images(settings: ViewSettings, start_ns: int) -> Iterator[tuple[str, int, bytes]]:
    assert settings.images is not None
    return run_images(settings.images, start_ns, settings.image_rate_hz)


def _live(node_settings: NodeSettings, settings: ViewSettings) -> None:
    context = foxglove.Context()
    channels = RigChannels(context, node_settings.rig, mesh=default_mesh())
    listener = _Listener()
    listener.channels = channels
    server = _start(settings, context, listener)
    clock: dict[str, int] = {}
    latest = {"t_ns": 0}

    def on_sample(key: str, payload: bytes, arrival_ns: int) -> None:
        channels.log(key, payload, arrival_ns)
        if key.endswith("/truth"):
            try:
                tr = decode(payload, Truth)
            except PayloadError:
                return
            clock.setdefault("start_ns", tr.t_ns - round(tr.t_s * 1e9))
            latest["t_ns"] = tr.t_ns

    with Node(node_settings) as node:
        node.subscribe_raw(f"rig/{node_settings.rig}/**", on_sample)
        print(f"rig view: live rig/{node_settings.rig}/** on ws://{settings.host}:{server.port} "
              "(open it in Foxglove or Lichtblick)", file=sys.stderr, flush=True)
        frames: Iterator[tuple[str, int, bytes]] | None = None
        pending: tuple[str, int, bytes] | None = None
        try:
            while node.running:
                node.poll(0.05)
                if settings.images is None or "start_ns" not in clock:
                    continue
                if frames is None:
                    frames = _live_images(settings, clock["start_ns"])
                while True:  # frames whose sensor time has passed (by the truth clock)
                    if pending is None:
                        pending = next(frames, None)
                        if pending is None:
                            break
                    if pending[1] > latest["t_ns"]:
                        break
                    channels.log_image(pending[0], pending[1], pending[2], time.time_ns())
                    pending = None
        finally:
            server.stop()


def run_view(node_settings: NodeSettings | None, settings: ViewSettings, *, recording: Path | None = None,
             stop: threading.Event | None = None) -> None:
    """Serve the live rig (``node_settings``) or play ``recording``, until Ctrl-C / SIGTERM (or ``stop``)."""
    if recording is not None:
        _play(recording, settings, stop)
    elif node_settings is not None:
        _live(node_settings, settings)
    else:
        raise RigInputError("rig view: give a recording or zenoh settings")
