"""radiod's live view, read by a Foxglove WebSocket client written here from the protocol's
published spec (foxglove/ws-protocol: JSON `serverInfo`, `advertise`, `subscribe` text frames;
binary Message Data frames of opcode 0x01, u32 LE subscription id, u64 LE log time in ns, the
message) on the `websockets` package, decoding with Foxglove's own published schemas
(`foxglove-schemas-protobuf` from PyPI). Nothing here comes from the Foxglove SDK.

Against `radiod --sim 2 --live-view-listen 127.0.0.1:PORT`:
- cf1's pose channel is advertised with the schema the recordings carry (`foxglove.PoseInFrame`,
  a FileDescriptorSet defining it), its messages decode, and they move as cf1 takes off
  through gRPC; the geofence and the network's edges decode as `foxglove.SceneUpdate`s, the
  battery (radiod's own schema) through the schema its channel advertises; GetRecording counts
  the two viewers;
- a viewer that subscribes to everything and never reads does not stall the one that reads,
  nor gRPC telemetry, and what its queue drops is counted, for it and in total;
- `/tf_static` carries the z-up `map` -> `world` transform (a half turn about x), and the run's
  recording, read with the `mcap` package, has `/geofence`, `/network`, `/tf_static` and
  `/cf/cf1/setpoint_pose` with the schema names, encodings and schema data the live channels
  advertised.

Needs the radiod binary (`cargo build -p radiod --bin radiod`, or `$RADIOD_BIN`). Run alone:
`.venv/bin/python -m pytest -q tests/python/test_live_view.py`.
"""

import asyncio
import base64
import json
import socket
import struct
import subprocess

import pytest
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from websockets.asyncio.client import connect

from radiod_client import Fleet
from radiod_client.testing import find_radiod, free_port, spawn_radiod

pytestmark = pytest.mark.skipif(
    find_radiod() is None, reason="radiod is not built (cargo build -p radiod --bin radiod)"
)

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01


class Viewer:
    """A minimal Foxglove WebSocket client: tracks advertised channels, subscribes by topic."""

    def __init__(self, ws):
        self.ws = ws
        self.channels = {}  # topic -> the advertised channel (a dict)
        self.subscriptions = {}  # subscription id -> topic
        self.next_id = 1
        self.server_info = None

    @classmethod
    async def open(cls, url, stalled=False):
        if not stalled:
            ws = await connect(url, subprotocols=SUBPROTOCOLS, max_size=None, open_timeout=10)
            return cls(ws)
        # A viewer that stops reading soon: a small receive buffer and a one-frame queue, so
        # what it leaves unread backs up into radiod's queue for it within seconds.
        host, port = url.removeprefix("ws://").rsplit(":", 1)
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.connect((host, int(port)))
        ws = await connect(
            url, sock=sock, subprotocols=SUBPROTOCOLS, max_size=None, max_queue=1, open_timeout=10
        )
        return cls(ws)

    def _on_text(self, text):
        msg = json.loads(text)
        if msg["op"] == "serverInfo":
            self.server_info = msg
        elif msg["op"] == "advertise":
            for c in msg["channels"]:
                self.channels[c["topic"]] = c

    async def subscribe(self, topics):
        subs = []
        for topic in topics:
            sid = self.next_id
            self.next_id += 1
            self.subscriptions[sid] = topic
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def until_advertised(self, topics, timeout=20.0):
        """Reads until every topic in `topics` is advertised."""

        async def wait():
            while not set(topics) <= set(self.channels):
                frame = await self.ws.recv()
                if isinstance(frame, str):
                    self._on_text(frame)

        await asyncio.wait_for(wait(), timeout)

    async def messages(self, count, timeout=20.0):
        """The next `count` message data frames: [(topic, log_time_ns, payload)]."""
        out = []

        async def wait():
            while len(out) < count:
                frame = await self.ws.recv()
                if isinstance(frame, str):
                    self._on_text(frame)
                    continue
                assert frame[0] == MESSAGE_DATA, frame[:1]
                sid, log_time = struct.unpack_from("<IQ", frame, 1)
                out.append((self.subscriptions[sid], log_time, bytes(frame[13:])))

        await asyncio.wait_for(wait(), timeout)
        return out


def _message_class(channel):
    """The message class a channel's advertised protobuf schema (a FileDescriptorSet) defines."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


def _decode_pose(payload):
    m = PoseInFrame()
    m.ParseFromString(payload)
    return m


async def _flight(url, grpc_addr):
    viewer = await Viewer.open(url)
    assert viewer.ws.subprotocol in SUBPROTOCOLS
    await viewer.until_advertised(["/cf/cf1/pose", "/geofence"])
    assert viewer.server_info is not None and viewer.server_info["name"].startswith("radiod")

    # The channel is the recordings': the same schema name and a FileDescriptorSet defining it.
    pose_channel = viewer.channels["/cf/cf1/pose"]
    assert pose_channel["encoding"] == "protobuf"
    assert pose_channel["schemaName"] == "foxglove.PoseInFrame"
    assert pose_channel.get("schemaEncoding", "protobuf") == "protobuf"
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(pose_channel["schema"]))
    last = fds.file[-1]
    assert (last.package, [m.name for m in last.message_type]) == ("foxglove", ["PoseInFrame"])

    want = ["/cf/cf1/pose", "/geofence", "/network", "/cf/cf1/battery", "/tf_static"]
    await viewer.until_advertised(want)
    await viewer.subscribe(want)
    before = []
    while not set(want) <= {t for t, _, _ in before}:
        before += await viewer.messages(20)
    poses = [_decode_pose(p) for t, _, p in before if t == "/cf/cf1/pose"]
    assert all(p.frame_id == "world" for p in poses)
    z0 = poses[-1].pose.position.z

    # The geofence is the config's default box (world z-up [-2,-2,0]..[2,2,2.5]) in the
    # recordings' NED pose frame: centred at z = -1.25.
    fence = SceneUpdate.FromString(next(p for t, _, p in before if t == "/geofence"))
    (entity,) = fence.entities
    assert entity.id == "geofence" and entity.frame_id == "world"
    (cube,) = entity.cubes
    assert (cube.size.x, cube.size.y, cube.size.z) == (4.0, 4.0, 2.5)
    assert cube.pose.position.z == -1.25

    # Up is up: `map` is the room's z-up frame, `world` (NED) under it by a half turn about x.
    (static,) = FrameTransforms.FromString(
        next(p for t, _, p in before if t == "/tf_static")
    ).transforms
    assert (static.parent_frame_id, static.child_frame_id) == ("map", "world")
    q = static.rotation
    assert (q.x, q.y, q.z, q.w) == (1.0, 0.0, 0.0, 0.0)
    assert (static.translation.x, static.translation.y, static.translation.z) == (0, 0, 0)

    # A second viewer subscribes to everything and never reads a frame.
    stalled = await Viewer.open(url, stalled=True)
    await stalled.until_advertised(["/cf/cf1/pose", "/cf/cf2/pose", "/tf"])
    await stalled.subscribe(sorted(stalled.channels))

    # Take off through gRPC; the poses the first viewer gets climb (NED: z goes down).
    loop = asyncio.get_running_loop()

    def take_off():
        with Fleet.connect(grpc_addr) as fleet:
            fleet.wait_ready(["cf1"], timeout=30)
            with fleet.lease(["cf1"], end="land") as lease:
                lease.takeoff(height=0.5)
                fleet.wait_state(["cf1"], "flying", timeout=30)
                # gRPC telemetry keeps flowing while the stalled viewer's backlog is full.
                states = fleet.telemetry(["cf1"], rate_hz=20).take(10, timeout=10)
                # The view's counters, as the API (and `crazyctl record status`) shows them.
                live = fleet.live_view()
                return len(states), live

    flying = loop.run_in_executor(None, take_off)
    climbed = None
    seen = 0
    while climbed is None or not flying.done():
        batch = await viewer.messages(50, timeout=30)
        for topic, _, payload in batch:
            if topic != "/cf/cf1/pose":
                continue
            seen += 1
            z = _decode_pose(payload).pose.position.z
            if z < z0 - 0.3:
                climbed = z
        if seen > 20_000:
            break
    telemetry, live = await flying
    assert climbed is not None, f"cf1 did not climb in the view: z0={z0}"
    assert telemetry == 10
    assert live is not None and live.url == url
    assert live.clients == 2
    assert live.published > seen

    # The battery, radiod's own schema: decoded through the schema the channel advertises.
    battery_class = _message_class(viewer.channels["/cf/cf1/battery"])
    battery = battery_class.FromString(next(p for t, _, p in before if t == "/cf/cf1/battery"))
    assert 3.0 < battery.voltage_v < 4.3, battery

    # The computation network's edges (the sim's ring over agents 0 and 1), drawn between the
    # two vehicles with the share delivered over the last second.
    edges = {}
    for _ in range(40):
        for topic, _, payload in await viewer.messages(50):
            if topic == "/network":
                for e in SceneUpdate.FromString(payload).entities:
                    edges[e.id] = e
        if len(edges) == 2:
            break
    assert set(edges) == {"edge/0-1", "edge/1-0"}, set(edges)
    for e in edges.values():
        meta = {kv.key: kv.value for kv in e.metadata}
        assert int(meta["delivered"]) <= int(meta["offered"]) or meta["delivery_rate"] == "1.000"
        (line,) = e.lines
        assert len(line.points) == 2
        assert line.color.a > 0

    # The reading viewer still gets fresh poses with the stalled one connected.
    after = await viewer.messages(20)
    assert any(t == "/cf/cf1/pose" for t, _, _ in after)
    # The stalled viewer's socket is still open: the server dropped its oldest, not it.
    assert stalled.ws.state.name == "OPEN"

    # And what was dropped for it is counted: for it, and in the total, which is the sum of
    # the two viewers' own counts while both are connected.
    def counters():
        with Fleet.connect(grpc_addr) as fleet:
            return fleet.live_view()

    for _ in range(60):
        live = await loop.run_in_executor(None, counters)
        by_subs = sorted(live.viewers, key=lambda v: v.subscriptions)
        if len(by_subs) == 2 and by_subs[-1].dropped > 0:
            break
        await viewer.messages(50)
    assert len(live.viewers) == 2, live
    reader, stalled_stats = sorted(live.viewers, key=lambda v: v.subscriptions)
    assert stalled_stats.subscriptions == len(stalled.channels) > reader.subscriptions
    assert stalled_stats.dropped > 0, live
    assert live.viewer_dropped == reader.dropped + stalled_stats.dropped, live
    assert reader.sent > 0 and live.refused == 0, live
    await viewer.until_advertised(["/cf/cf1/setpoint_pose"])
    await stalled.ws.close()
    await viewer.ws.close()
    return viewer.channels


def _recorded_channels(path):
    """{topic: (schema name, schema encoding, schema data, message encoding)} of a recording."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None, path
    out = {}
    for c in summary.channels.values():
        schema = summary.schemas[c.schema_id]
        out[c.topic] = (schema.name, schema.encoding, schema.data, c.message_encoding)
    return out


def _live_channel(channel):
    return (
        channel["schemaName"],
        channel.get("schemaEncoding", "protobuf"),
        base64.b64decode(channel["schema"]),
        channel["encoding"],
    )


def test_a_viewer_sees_cf1_fly_and_a_stalled_viewer_stalls_nothing():
    port = free_port()
    with spawn_radiod(2, extra_args=["--live-view-listen", f"127.0.0.1:{port}"]) as radiod:
        assert f"ws://127.0.0.1:{port}" in radiod.log()
        live = asyncio.run(_flight(f"ws://127.0.0.1:{port}", radiod.addr))
        # SIGTERM finishes the recording (summary and footer).
        assert radiod.stop() == 0, radiod.log()
        (recording,) = radiod.recordings()
        recorded = _recorded_channels(recording)
    # What a layout made on the recording needs is there, as the view advertised it.
    for topic in ["/geofence", "/network", "/tf_static", "/cf/cf1/setpoint_pose"]:
        assert topic in recorded, sorted(recorded)
        assert recorded[topic] == _live_channel(live[topic]), topic
    # And so is everything else the view advertised.
    for topic, channel in live.items():
        assert recorded.get(topic) == _live_channel(channel), topic


def test_a_remote_live_view_needs_allow_remote():
    """The listen rule: off loopback is refused unless the file says `allow_remote = true`."""
    done = subprocess.run(
        [str(find_radiod()), "--sim", "1", "--live-view-listen", "0.0.0.0:8765", "--check-config"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode != 0
    assert "allow_remote" in done.stderr
