"""The multi-machine recipe, as far as loopback allows: two linked routers ("rig PC" and "lab PC", on different
ports), services spread over them — one a zenoh *peer* with its own listen endpoint, one taking its endpoint
from a rig file's ``[zenoh]`` table — and a plain zenoh-python client on the second router that sees the
fused attitude and truth produced on the first.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import pytest
import zenoh
from test_services_helpers import free_port, spawn, stop, wait_port, wait_until

pytestmark = pytest.mark.slow  # real service processes over zenoh: make test, not make check

RIG = "multi"
FLOW_TIMEOUT_S = 45.0
FUSED_MIN_RATE_HZ = 150.0  # imu at 400 Hz; the far client must see the bulk of it
IMU_RATE_HZ = 400


def test_services_over_two_linked_routers_peer_and_rigfile_endpoint(tmp_path: Path) -> None:
    port_a, port_b, port_peer = free_port(), free_port(), free_port()
    ep_a, ep_b, ep_peer = (f"tcp/127.0.0.1:{p}" for p in (port_a, port_b, port_peer))
    rigfile = tmp_path / "rig.toml"
    rigfile.write_text(f'[rig]\nname = "{RIG}"\n\n[zenoh]\nmode = "client"\nconnect = ["{ep_b}"]\n')
    procs = {"router_a": spawn(["router", "--listen", ep_a], tmp_path / "router_a.log")}
    try:
        wait_port(port_a)
        procs["router_b"] = spawn(["router", "--listen", ep_b, "--connect", ep_a], tmp_path / "router_b.log")
        wait_port(port_b)
        # "rig PC" (router A): sim as a peer listening on its own port, the imu as a client
        procs["sim"] = spawn(
            ["service", "sim", "--rig", RIG, "--mode", "peer", "--connect", ep_a, "--listen", ep_peer],
            tmp_path / "sim.log",
        )
        procs["imu"] = spawn(
            ["service", "imu", "--rig", RIG, "--connect", ep_a, "--rate", str(IMU_RATE_HZ)], tmp_path / "imu.log"
        )
        # "lab PC" (router B): fusion, its endpoint and rig name from the rig file's [zenoh] / [rig] tables
        procs["fusion"] = spawn(["service", "fusion", "--config", str(rigfile)], tmp_path / "fusion.log")

        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("client"))
        conf.insert_json5("connect/endpoints", json.dumps([ep_b]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        lock = threading.Lock()
        got: dict[str, list[dict[str, Any]]] = {"fused": [], "truth": []}

        def on(kind: str) -> Any:
            def cb(sample: zenoh.Sample) -> None:
                with lock:
                    got[kind].append(json.loads(sample.payload.to_bytes()))

            return cb

        with zenoh.open(conf) as session:
            session.declare_subscriber(f"rig/{RIG}/attitude/fused", on("fused"))
            session.declare_subscriber(f"rig/{RIG}/truth", on("truth"))
            def n_fused() -> int:
                for name, p in procs.items():
                    assert p.poll() is None, f"{name} exited: {(tmp_path / f'{name}.log').read_text()[-2000:]}"
                with lock:
                    return len(got["fused"])

            wait_until(n_fused, FLOW_TIMEOUT_S, "fused attitude at the client on the second router")
            n0 = n_fused()
            # the rate at the far router: more than FUSED_MIN_RATE_HZ messages within 1 s
            wait_until(lambda: n_fused() - n0 > FUSED_MIN_RATE_HZ, 1.0,
                       f"more than {FUSED_MIN_RATE_HZ} fused messages within 1 s at the far router")
            with lock:
                fused = got["fused"][n0:]
                truth = list(got["truth"])
            alive = [str(r.ok.key_expr) for r in session.liveliness().get(f"rig/{RIG}/alive/*") if r.ok is not None]
        assert len(fused) > FUSED_MIN_RATE_HZ, f"{len(fused)} fused messages in 1 s at the far router"
        seqs = [m["seq"] for m in fused]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "fused sequence has gaps across the routers"
        assert truth and all(m["v"] == 1 for m in truth)
        assert {f"rig/{RIG}/alive/{n}" for n in ("sim", "imu", "fusion")} <= set(alive), alive
        assert "mode=peer" in (tmp_path / "sim.log").read_text()
        assert f"connect={ep_b}" in (tmp_path / "fusion.log").read_text()
    finally:
        rcs = {name: stop(p) for name, p in reversed(list(procs.items()))}
    assert all(rc == 0 for rc in rcs.values()), rcs
