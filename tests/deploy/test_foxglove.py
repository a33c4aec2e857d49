"""The Foxglove view: a real WebSocket client subscribes and gets bridge state as JSON and clouds as PointCloud."""

from __future__ import annotations

import json
import struct
import time

import numpy as np
import pytest

pytest.importorskip("foxglove", reason="foxglove-sdk is not installed")
websockets_sync = pytest.importorskip("websockets.sync.client", reason="websockets is not installed (test extra)")

from deploy.foxglove_view import FoxgloveView, object_schema  # noqa: E402
from shared import messages as m  # noqa: E402
from shared.config import load_rig  # noqa: E402
from shared.keys import Keys  # noqa: E402

RIG = load_rig()
KEYS = Keys(RIG.name)


def _state(i: int) -> m.BridgeState:
    return m.BridgeState(seq=i, stamp_ns=i, mono_ns=i, mode="active", measured_kpa=[1.5, 2.0, 0.5, 0.0],
                         setpoint_kpa=[2.0, 2.0, 0.0, 0.0], duty=[0.1, 0.0, 0.0, 0.0])


def test_object_schemas():
    assert object_schema(m.BridgeState)["type"] == "object"
    assert "measured_kpa" in object_schema(m.BridgeState)["properties"]
    assert object_schema(m.OptimizerUpdate)["type"] == "object"


def test_a_client_receives_state_and_clouds():
    pts = np.random.default_rng(3).normal(size=(64, 3)).astype(np.float32)
    cloud = m.encode(m.CloudFrame(seq=1, stamp_ns=5, frame_id="mannequin", source="t", points=m.NDArray.from_numpy(pts)))
    view = FoxgloveView(RIG, port=0)
    try:
        with websockets_sync.connect(f"ws://127.0.0.1:{view.port}",
                                     subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:
            channels = {}
            deadline = time.monotonic() + 20
            while len(channels) < 6 and time.monotonic() < deadline:
                msg = ws.recv(timeout=5)
                if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                    channels.update({c["topic"]: c for c in json.loads(msg)["channels"]})
            assert channels[KEYS.scanner_cloud]["schemaName"] == "foxglove.PointCloud"
            assert channels[KEYS.bridge_state]["encoding"] == "json"
            subs = {1: KEYS.bridge_state, 2: KEYS.scanner_cloud}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": sid, "channelId": channels[topic]["id"]} for sid, topic in subs.items()]}))
            got: dict[str, bytes] = {}
            i = 0
            while len(got) < 2 and time.monotonic() < deadline:  # send until the subscription has taken
                view.feed(KEYS.bridge_state, m.encode(_state(i)), time.time_ns())
                view.feed(KEYS.scanner_cloud, cloud, time.time_ns())
                view.feed(KEYS.bridge_state, b"\xc1 junk", time.time_ns())  # counted, not sent
                i += 1
                try:
                    frame = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                if isinstance(frame, bytes) and frame[0] == 0x01:  # message data
                    sid, _ts = struct.unpack_from("<IQ", frame, 1)
                    got[subs[sid]] = frame[13:]
    finally:
        view.close()
    state = json.loads(got[KEYS.bridge_state])
    assert state["measured_kpa"] == [1.5, 2.0, 0.5, 0.0] and state["mode"] == "active"
    assert pts.tobytes() in got[KEYS.scanner_cloud]  # the packed xyz travel as they are
    assert view.bad_payloads >= 1
