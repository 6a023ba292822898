"""Minimal fused-attitude subscriber in plain zenoh-python (no import of attitude-rig).

    pip install eclipse-zenoh
    python examples/subscriber.py                              # rig PC's router on this machine
    python examples/subscriber.py --connect tcp/192.168.1.10:7447 --rig demo

Each sample on ``rig/<rig>/attitude/fused`` is one JSON object; angles in degrees, rates in deg/s or rad/s as
named, ``t_ns`` = sensor time (UNIX ns), ``seq`` +1 per message. Ctrl-C to stop.
"""

import argparse
import json
import time

import zenoh


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447", help="zenoh router endpoint")
    ap.add_argument("--rig", default="demo", help="rig name (key prefix rig/<rig>/)")
    ap.add_argument("--count", type=int, default=0, help="stop after this many samples (0 = run until Ctrl-C)")
    args = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")

    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(f"rig/{args.rig}/attitude/fused", zenoh.handlers.RingChannel(256))
        n, last_seq = 0, None
        try:
            for sample in sub:  # blocks; RingChannel keeps the newest 256 if we fall behind
                msg = json.loads(sample.payload.to_bytes())
                if msg.get("v") != 1:
                    continue  # another schema version
                gap = "" if last_seq is None or msg["seq"] == last_seq + 1 else f"  (gap {msg['seq'] - last_seq - 1})"
                last_seq = msg["seq"]
                lag_ms = (time.time_ns() - msg["t_ns"]) / 1e6
                print(
                    f"t_ns={msg['t_ns']} roll={msg['roll_deg']:+8.3f} pitch={msg['pitch_deg']:+8.3f} "
                    f"yaw={msg['yaw_deg']:+8.3f} deg  q=[{msg['qw']:+.4f} {msg['qx']:+.4f} {msg['qy']:+.4f} "
                    f"{msg['qz']:+.4f}]  mode={msg['mode']} imu_lost={msg['imu_lost']} lag={lag_ms:.1f} ms{gap}",
                    flush=True,
                )
                n += 1
                if args.count and n >= args.count:
                    break
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
