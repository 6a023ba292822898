"""`rig view`: a real `rig view` process and a real WebSocket client speaking the `foxglove.sdk.v1` subprotocol
(advertise, subscribe, binary message data decoded with the advertised schemas); the player's pause/seek/speed."""

from __future__ import annotations

import asyncio
import json
import re
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import foxglove
import msgspec
import pytest
import websockets
import zenoh
from test_record_mcap import _fused, _samples, _truth
from test_services_helpers import router, spawn, stop, wait_until

from services.io.mcap_channels import RigChannels
from services.io.mcap_record import write_mcap
from services.io.mcap_view import Player
from services.runtime.messages import FusedAttitude, encode
from services.runtime.zenoh_config import ZenohSettings

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01


def _served_port(log: Path) -> int:
    """The port a `rig view` process announced on stderr (it was started with --port 0: any free port)."""
    def port() -> int | None:
        m = re.search(r"ws://127\.0\.0\.1:(\d+)", log.read_text()) if log.exists() else None
        return int(m.group(1)) if m else None

    found: int = wait_until(port, 30.0, "rig view's announcement of its port")
    return found


def _message_data(frame: bytes) -> tuple[int, int, bytes]:
    """(subscription id, log time ns, payload) of a binary Message Data frame."""
    assert frame[0] == OP_MESSAGE_DATA
    sub_id, log_ns = struct.unpack_from("<IQ", frame, 1)
    return sub_id, log_ns, frame[13:]


async def _client(port: int, want: dict[str, int], timeout_s: float,
                  on_advertised: Any = None) -> tuple[dict[str, Any], dict[str, dict[str, Any]], dict[str, list]]:
    """Connect, subscribe to the topics of ``want`` as they are advertised, collect ``want[topic]`` messages of each."""
    want_topics = set(want)
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
                                  max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        info: dict[str, Any] = {}
        channels: dict[str, dict[str, Any]] = {}
        subs: dict[int, str] = {}
        got: dict[str, list[tuple[int, bytes]]] = {t: [] for t in want_topics}
        deadline = time.monotonic() + timeout_s
        while any(len(v) < want[k] for k, v in got.items()):
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"timed out: got {({k: len(v) for k, v in got.items()})}, advertised {list(channels)}"
            frame = await asyncio.wait_for(ws.recv(), remaining)
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "serverInfo":
                    info = msg
                elif msg["op"] == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        channels[ch["topic"]] = ch
                        if ch["topic"] in want_topics:
                            sub_id = len(subs) + 1
                            subs[sub_id] = ch["topic"]
                            new.append({"id": sub_id, "channelId": ch["id"]})
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                    if on_advertised is not None:
                        on_advertised(set(channels))
            elif frame[0] == OP_MESSAGE_DATA:
                sub_id, log_ns, payload = _message_data(frame)
                got[subs[sub_id]].append((log_ns, payload))
        return info, channels, got


@pytest.mark.slow
def test_view_live_over_foxglove_websocket(tmp_path: Path) -> None:
    rig = "viewtest"
    with router(tmp_path) as endpoint:
        view = spawn(["view", "--rig", rig, "--connect", endpoint, "--port", "0"], tmp_path / "view.log")
        stop_pub = threading.Event()
        try:
            port = _served_port(tmp_path / "view.log")
            with zenoh.open(ZenohSettings(connect=(endpoint,)).to_config()) as session:
                fused_pub = session.declare_publisher(f"rig/{rig}/attitude/fused")
                truth_pub = session.declare_publisher(f"rig/{rig}/truth")
                sent: dict[int, FusedAttitude] = {}

                def pump() -> None:
                    i = 0
                    while not stop_pub.is_set():
                        t_ns = time.time_ns()
                        truth_pub.put(encode(_truth(i, t_ns)))
                        f = _fused(i, t_ns)
                        sent[t_ns] = f
                        fused_pub.put(encode(f))
                        i += 1
                        stop_pub.wait(0.02)

                th = threading.Thread(target=pump, daemon=True)
                th.start()
                want = {f"rig/{rig}/attitude/fused": 3, f"/rig/{rig}/tf/fused": 3, f"/rig/{rig}/scene": 1,
                        f"/rig/{rig}/error": 3}
                info, channels, got = asyncio.run(_client(port, want, 30.0))
                stop_pub.set()
                th.join()
        finally:
            stop_pub.set()
            assert stop(view) == 0, (tmp_path / "view.log").read_text()
    assert info["name"] == "attitude-rig"
    fused_ch = channels[f"rig/{rig}/attitude/fused"]
    assert fused_ch["encoding"] == "json" and fused_ch["schemaName"] == "rig.FusedAttitude"
    assert fused_ch["schemaEncoding"] == "jsonschema"
    expected = msgspec.json.schema(FusedAttitude)
    expected["title"] = "rig.FusedAttitude"
    assert json.loads(fused_ch["schema"]) == expected
    for _log_ns, payload in got[f"rig/{rig}/attitude/fused"]:
        f = msgspec.json.decode(payload, type=FusedAttitude)
        assert sent[f.t_ns] == f  # the published message, unchanged
    assert channels[f"/rig/{rig}/tf/fused"]["schemaName"] == "foxglove.FrameTransform"
    assert channels[f"/rig/{rig}/tf/fused"]["encoding"] == "protobuf"
    scene = got[f"/rig/{rig}/scene"][0][1]
    assert len(scene) > 50 * 9000  # the model's STL is in it (re-logged when we subscribed)
    err = json.loads(got[f"/rig/{rig}/error"][0][1])
    assert err["roll_err_deg"] == pytest.approx(0.5, abs=1e-6)


@pytest.mark.slow
def test_view_recording_over_foxglove_websocket(tmp_path: Path) -> None:
    rig = "mcaptest"
    samples = _samples(time.time_ns(), 100)  # 1 s of truth + fused at 100 Hz
    rec = tmp_path / "rec.mcap"
    write_mcap(rec, rig, samples)
    view = spawn(["view", str(rec), "--port", "0"], tmp_path / "view.log")
    try:
        port = _served_port(tmp_path / "view.log")
        info, _channels, got = asyncio.run(_client(port, {f"rig/{rig}/attitude/fused": 20}, 30.0))
    finally:
        assert stop(view) == 0, (tmp_path / "view.log").read_text()
    assert "playbackControl" in info["capabilities"] and "time" in info["capabilities"]
    recorded = {s.arrival_ns: s.payload for s in samples if s.key.endswith("fused")}
    log_times = [t for t, _ in got[f"rig/{rig}/attitude/fused"]]
    assert log_times == sorted(log_times)
    for t, payload in got[f"rig/{rig}/attitude/fused"]:
        assert recorded[t] == payload  # played at its recorded arrival time, bytes unchanged


@dataclass
class _Request:
    """What the SDK hands the listener (foxglove.websocket.PlaybackControlRequest's attributes)."""

    playback_command: Any
    playback_speed: float
    seek_time: int | None
    request_id: str


def test_player_pause_seek_speed() -> None:
    from foxglove.websocket import PlaybackCommand, PlaybackStatus

    samples = _samples(1_800_000_000_000_000_000, 100)
    logged: list[int] = []

    class Sink(RigChannels):
        def log(self, key: str, payload: bytes, arrival_ns: int) -> None:
            logged.append(arrival_ns)

    player = Player(samples, Sink(foxglove.Context(), "mcaptest"))
    st = player.control(_Request(PlaybackCommand.Pause, 1.0, None, "a"))
    assert st.status == PlaybackStatus.Paused and st.request_id == "a"
    assert player.step() == 0
    mid = samples[100].arrival_ns
    st = player.control(_Request(PlaybackCommand.Play, 1000.0, mid, "b"))
    assert st.did_seek and st.current_time == mid and st.playback_speed == 1000.0
    assert player.step() >= 1
    assert logged[0] == mid  # playback resumed at the seek point
    deadline = time.monotonic() + 5.0
    while player.status != PlaybackStatus.Ended and time.monotonic() < deadline:
        player.step()
    assert logged == [s.arrival_ns for s in samples[100:]]
