"""Channels Foxglove decodes, written beside our native ones in an MCAP file (``record --foxglove``, ``export``).

Foxglove reads JSON, Protobuf, ROS 1 and CDR, not our msgpack payloads. For every native message we
know, this adds one message on topic ``/foxglove/<key>``: bridge state, job progress and events as
JSON with their JSON Schema (plot ``measured_kpa[0]`` etc.), scanner clouds as ``foxglove.PointCloud``
and the simulated skin as a ``foxglove.SceneUpdate`` triangle mesh (both Protobuf, with the schemas
the Foxglove SDK ships), all in the ``mannequin`` frame. Pure file I/O: no Zenoh here.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import msgspec
import numpy as np
from foxglove.messages import (Color, Point3, Pose, Quaternion, SceneEntity, SceneUpdate, Timestamp,
                               TriangleListPrimitive, Vector3)
from foxglove.messages import PointCloud as FoxglovePointCloud
from mcap.writer import CompressionType, Writer

from deploy.foxglove_view import object_schema, point_cloud
from deploy.recording import LIVELINESS_ENCODING, MESSAGE_ENCODING, PROFILE, McapRecorder, Record, message_types, \
    read_records, recorded_rig, schema_name
from shared import messages as m
from shared.errors import MannequinError, PayloadError
from shared.keys import Keys

TOPIC_PREFIX = "/foxglove/"  # a leading slash: Foxglove message paths need no quoting
FOXGLOVE_ENCODINGS = {"json", "protobuf"}  # of the channels written here
_IDENTITY = Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
_SKIN = Color(r=0.85, g=0.62, b=0.5, a=0.9)


def foxglove_topic(key: str) -> str:
    return TOPIC_PREFIX + key


def _stamp(ns: int) -> Timestamp:
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def skin_scene(surface: m.SimSurface) -> SceneUpdate:
    """The simulated skin as one triangle-list entity (vertices repeated per triangle are indexed)."""
    v = surface.mesh.vertices.to_numpy().astype(np.float64)
    t = surface.mesh.triangles.to_numpy().astype(np.int64).reshape(-1)
    tri = TriangleListPrimitive(pose=_IDENTITY, points=[Point3(x=x, y=y, z=z) for x, y, z in v], color=_SKIN,
                                indices=[int(i) for i in t])
    return SceneUpdate(entities=[SceneEntity(timestamp=_stamp(surface.stamp_ns), frame_id="mannequin", id="skin",
                                             frame_locked=True, triangles=[tri])])


class FoxgloveChannels:
    """Adds the Foxglove-readable copy of each known message to an open ``mcap.writer.Writer``."""

    def __init__(self, writer: Writer, keys: Keys):
        self.writer = writer
        self.keys = keys
        self._types = message_types(keys)
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.count = 0
        self.skipped = 0  # payloads that did not decode

    def _channel(self, key: str, type_) -> int:
        ch = self._channels.get(key)
        if ch is not None:
            return ch
        if type_ is m.CloudFrame or type_ is m.SimSurface:
            proto = FoxglovePointCloud if type_ is m.CloudFrame else SceneUpdate
            s = proto.get_schema()
            sid = self.writer.register_schema(name=s.name, encoding=s.encoding, data=s.data)
            encoding = "protobuf"
        else:
            sid = self.writer.register_schema(name=schema_name(type_), encoding="jsonschema",
                                              data=msgspec.json.encode(object_schema(type_)))
            encoding = "json"
        ch = self.writer.register_channel(topic=foxglove_topic(key), message_encoding=encoding, schema_id=sid,
                                          metadata={"source_topic": key})
        self._channels[key] = ch
        return ch

    def add(self, rec: Record) -> bool:
        """Write the Foxglove copy of one native record; False if it is not one we know or does not decode."""
        type_ = self._types.get(rec.key)
        if type_ is None or rec.encoding != MESSAGE_ENCODING:
            return False
        try:
            msg = m.decode(rec.payload, type_)
        except PayloadError:
            self.skipped += 1
            return False
        if isinstance(msg, m.CloudFrame):
            data = point_cloud(msg).encode()
        elif isinstance(msg, m.SimSurface):
            data = skin_scene(msg).encode()
        else:
            data = msgspec.json.encode(msgspec.to_builtins(msg))
        ch = self._channel(rec.key, type_)
        seq = self._seq.get(ch, 0)
        self._seq[ch] = seq + 1
        self.writer.add_message(channel_id=ch, log_time=rec.log_time_ns, data=data, publish_time=rec.log_time_ns,
                                sequence=seq)
        self.count += 1
        return True


def export(src: str | Path, dst: str | Path, keys_for=Keys) -> tuple[int, int]:
    """Copy a recording with the Foxglove channels added; returns (native messages, Foxglove messages)."""
    records = list(read_records(src))
    if not records:
        raise MannequinError(f"{src}: holds no messages")
    rig = recorded_rig(records)
    with open(dst, "wb") as f:
        rec = McapRecorder(f, keys_for(rig), foxglove=True)
        for r, _schema in records:
            if r.encoding in (MESSAGE_ENCODING, LIVELINESS_ENCODING):
                rec.add(r)
        rec.finish()
    return rec.count, rec.foxglove.count


def export_main(argv: list[str] | None = None) -> int:
    from shared.cli import unwritable

    prog = "mannequin export"
    p = argparse.ArgumentParser(prog=prog, description="Copy an MCAP recording of `mannequin record` with "
                                "channels Foxglove decodes added beside the native ones (JSON state, progress "
                                "and events; point clouds; the simulated skin). Open it with "
                                "deploy/foxglove-layout.json.")
    p.add_argument("recording", metavar="IN.mcap", help="a recording of mannequin record")
    p.add_argument("out", metavar="OUT.mcap", help="file to write (replaced if it exists)")
    args = p.parse_args(argv)
    if not Path(args.recording).is_file():
        print(f"{prog}: IN.mcap {args.recording}: no such file", file=sys.stderr)
        return 2
    if why := unwritable(args.out):
        print(f"{prog}: OUT.mcap {args.out}: {why}", file=sys.stderr)
        return 2
    if Path(args.out).resolve() == Path(args.recording).resolve():
        print(f"{prog}: OUT.mcap must not be IN.mcap", file=sys.stderr)
        return 2
    try:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        native, fox = export(args.recording, args.out)
    except MannequinError as exc:
        print(f"{prog}: IN.mcap: {exc}", file=sys.stderr)
        return 2
    print(f"{prog}: wrote {native} native and {fox} Foxglove message(s) to {args.out}")
    return 0


__all__ = ["FoxgloveChannels", "export", "export_main", "foxglove_topic", "skin_scene", "PROFILE"]
