"""A Foxglove WebSocket client independent of our code (the `websockets` package), for the
live-view tests: connects with the protocol's subprotocol, reads the server's channel
advertisements, subscribes to every channel, decodes the binary message frames and prints
one JSON line per event on stdout:

    {"advertise": [channel, ...]}                    every channel the server advertised
    {"topic": T, "log_time": NS, "message": {...}}   every message received
    {"closed": REASON}                               the end

and first, before it connects, {"ready": true}: the test starts the run only then, so a slow
Python start-up on a loaded machine cannot make the client miss a short run.

Usage: foxglove_client.py URL [--stall SECONDS] [--timeout SECONDS]

--stall: subscribe, then read nothing for that long (a viewer that cannot keep up).
The client leaves after an /events message of kind end_of_run, when the server closes the
connection, or after --timeout seconds.
"""

import argparse
import json
import struct
import sys
import time

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOL = "foxglove.sdk.v1"
# Binary opcode of a server's message data: opcode u8, subscription id u32, log time u64.
MESSAGE_DATA = 0x01


def emit(record):
    print(json.dumps(record), flush=True)


def open_connection(url, deadline):
    """Connects, retrying while the server is not up yet."""
    while True:
        try:
            return connect(url, subprotocols=[SUBPROTOCOL], open_timeout=5, max_size=None)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("url")
    parser.add_argument("--stall", type=float, default=0.0)
    parser.add_argument("--timeout", type=float, default=60.0)
    parser.add_argument("--topics", type=int, default=5, help="channels to wait for")
    args = parser.parse_args()
    deadline = time.monotonic() + args.timeout
    emit({"ready": True})
    with open_connection(args.url, deadline) as ws:
        serve(ws, args, deadline)


def serve(ws, args, deadline):
    """Reads the advertisements, subscribes, and prints what arrives."""
    if ws.subprotocol != SUBPROTOCOL:
        sys.exit(f"server chose subprotocol {ws.subprotocol!r}, not {SUBPROTOCOL!r}")
    channels = {}
    subscriptions = {}
    try:
        # Text frames until every channel is advertised, then subscribe to all of them.
        while len(channels) < args.topics:
            frame = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(frame, bytes):
                continue
            message = json.loads(frame)
            if message.get("op") == "advertise":
                for channel in message["channels"]:
                    channels[channel["id"]] = channel
        emit({"advertise": list(channels.values())})
        for sub_id, channel_id in enumerate(sorted(channels), start=1):
            subscriptions[sub_id] = channels[channel_id]["topic"]
        ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [
                        {"id": sub_id, "channelId": channel_id}
                        for sub_id, channel_id in enumerate(sorted(channels), start=1)
                    ],
                }
            )
        )
        if args.stall > 0:
            time.sleep(args.stall)
        while time.monotonic() < deadline:
            try:
                frame = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(frame, str):
                continue
            if frame[0] != MESSAGE_DATA:
                continue
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            topic = subscriptions.get(sub_id)
            if topic is None:
                sys.exit(f"message for unknown subscription {sub_id}")
            message = json.loads(frame[13:])
            emit({"topic": topic, "log_time": log_time, "message": message})
            if topic == "/events" and message.get("kind") == "end_of_run":
                emit({"closed": "end_of_run"})
                return
        emit({"closed": "timeout"})
    except ConnectionClosed as closed:
        emit({"closed": f"connection closed: {closed}"})


if __name__ == "__main__":
    main()
