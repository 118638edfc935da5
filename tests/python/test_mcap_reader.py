"""Recordings written by radiod's recorder, read back with the Python `mcap` package.

`mcap` and `mcap-protobuf-support` (Foxglove's own readers, from PyPI) are peers nobody here
wrote. The Rust example `record_demo` writes a synthetic three-CF run and prints the message
count per topic; these tests check the file's summary, schemas and messages against it and
decode messages through the schemas embedded in the file (nothing generated from our .proto).

Run alone: `.venv/bin/python -m pytest -q tests/python/test_mcap_reader.py`.
"""

import math
import os
import subprocess
from pathlib import Path

import pytest
from google.protobuf import descriptor_pb2
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

ROOT = Path(__file__).resolve().parents[2]
CFS = ["cf1", "cf2", "cf3"]
CF_CHANNELS = {
    "pose": "foxglove.PoseInFrame",
    "setpoint": "radiod.record.v1.Setpoint",
    "setpoint_pose": "foxglove.PoseInFrame",
    "log": "radiod.record.v1.LogSample",
    "console": "foxglove.Log",
    "controller": "radiod.record.v1.ControllerChange",
    "state": "radiod.record.v1.StateTransition",
    "radio": "radiod.record.v1.RadioHealth",
}
GLOBAL_CHANNELS = {
    "/tf": "foxglove.FrameTransforms",
    "/computation": "radiod.record.v1.ComputationPacket",
    "/marks": "radiod.record.v1.Mark",
    "/tf_static": "foxglove.FrameTransforms",
    "/geofence": "foxglove.SceneUpdate",
    "/network": "foxglove.SceneUpdate",
}


def _expected_schemas():
    out = dict(GLOBAL_CHANNELS)
    for cf in CFS:
        for leaf, schema in CF_CHANNELS.items():
            out[f"/cf/{cf}/{leaf}"] = schema
    return out


def _record_demo(out, *flags):
    """Runs the demo writer; returns ([files], {topic: count printed by the writer})."""
    exe = os.environ.get("RECORD_DEMO")
    cmd = [exe] if exe else ["cargo", "run", "-q", "-p", "radiod", "--example", "record_demo", "--"]
    done = subprocess.run(
        cmd + [*flags, str(out)], cwd=ROOT, check=True, capture_output=True, text=True
    )
    counts, files = {}, []
    for line in done.stdout.splitlines():
        key, value = line.split("\t")
        if key == "@file":
            files.append(Path(value))
        else:
            counts[key] = int(value)
    return files, counts


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """Writes the demo recording; returns (path, {topic: count printed by the writer})."""
    out = tmp_path_factory.mktemp("record") / "demo.mcap"
    files, counts = _record_demo(out)
    assert files == [out]
    return out, counts


@pytest.fixture(scope="module")
def split_demo(tmp_path_factory):
    """The same run written as a split recording: a new file every 500 ms of its 2 s."""
    out = tmp_path_factory.mktemp("record-split") / "split.mcap"
    return _record_demo(out, "--split-after-ms", "500")


def test_summary_has_every_channel_with_its_schema(demo):
    path, counts = demo
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {c.topic: c for c in summary.channels.values()}
    expected = _expected_schemas()
    assert set(topics) == set(expected)
    for topic, channel in topics.items():
        schema = summary.schemas[channel.schema_id]
        assert schema.name == expected[topic]
        assert schema.encoding == "protobuf"
        assert channel.message_encoding == "protobuf"
        # Self-describing: the schema data is a FileDescriptorSet that defines the message.
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
        package, _, message = schema.name.rpartition(".")
        last = fds.file[-1]
        assert last.package == package
        assert message in [m.name for m in last.message_type]

    stats = summary.statistics
    by_topic = {topics[t].id: n for t, n in counts.items()}
    assert dict(stats.channel_message_counts) == by_topic
    assert stats.message_count == sum(counts.values())
    assert len(summary.chunk_indexes) > 1


def test_streamed_messages_match_the_writer_counts(demo):
    path, counts = demo
    seen = {}
    with open(path, "rb") as f:
        for _schema, channel, _message in make_reader(f).iter_messages():
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
    assert seen == counts
    assert counts["/tf"] == sum(counts[f"/cf/{cf}/pose"] for cf in CFS)


def test_poses_and_transforms_decode_with_the_embedded_schemas(demo):
    path, _ = demo
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = list(reader.iter_decoded_messages(topics=["/cf/cf2/pose", "/tf"]))
    poses = [m for _, c, _, m in decoded if c.topic == "/cf/cf2/pose"]
    tfs = [m for _, c, _, m in decoded if c.topic == "/tf"]

    first = poses[0]
    assert first.frame_id == "world"
    # cf2 starts a third of the circle round: (cos 2π/3, sin 2π/3, 1).
    p = first.pose.position
    assert math.isclose(p.x, math.cos(2 * math.pi / 3))
    assert math.isclose(p.y, math.sin(2 * math.pi / 3))
    assert p.z == 1.0
    q = first.pose.orientation
    assert math.isclose(q.x**2 + q.y**2 + q.z**2 + q.w**2, 1.0)
    assert first.timestamp.seconds == 1_704_067_200

    children = {t.child_frame_id for m in tfs for t in m.transforms}
    assert children == set(CFS)
    assert {t.parent_frame_id for m in tfs for t in m.transforms} == {"world"}


def test_a_z_up_map_frame_and_the_scenes_decode(demo):
    path, counts = demo
    assert counts["/tf_static"] == 1
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = list(
            reader.iter_decoded_messages(
                topics=["/tf_static", "/geofence", "/network"], log_time_order=False
            )
        )
    by_topic = {}
    for _, c, m, d in decoded:
        by_topic.setdefault(c.topic, []).append((m, d))
    # One fixed transform, before (and stamped as) the file's first message: `map` is z up,
    # `world` (NED) under it by a half turn about x.
    ((message, static),) = by_topic["/tf_static"]
    assert message.sequence == 0 and message.log_time == 1_704_067_200 * 10**9
    (t,) = static.transforms
    assert (t.parent_frame_id, t.child_frame_id) == ("map", "world")
    assert (t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w) == (1, 0, 0, 0)
    # The geofence and the network once a recorded second (the demo runs 2 s).
    assert counts["/geofence"] == counts["/network"] == 2
    _, fence = by_topic["/geofence"][0]
    assert fence.entities[0].id == "geofence"
    assert fence.entities[0].cubes[0].pose.position.z == -1.25
    _, network = by_topic["/network"][0]
    (edge,) = network.entities
    assert edge.id == "edge/0-1"
    assert {kv.key: kv.value for kv in edge.metadata}["delivery_rate"] == "0.900"


def test_radiod_schemas_decode_too(demo):
    path, _ = demo
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        by_topic = {}
        for _, channel, _, msg in reader.iter_decoded_messages(
            topics=["/cf/cf1/log", "/cf/cf1/console", "/computation", "/marks"]
        ):
            by_topic.setdefault(channel.topic, []).append(msg)
    log = by_topic["/cf/cf1/log"][1]
    assert list(log.names) == ["stateEstimate.x", "pm.vbat"]
    assert log.firmware_timestamp_ms == 20
    console = by_topic["/cf/cf1/console"][0]
    assert (console.name, console.message) == ("cf1", "tick 0")
    comp = by_topic["/computation"][1]
    assert comp.source_agent == 1
    assert list(comp.destination_agents) == [0, 2]
    assert [m.label for m in by_topic["/marks"]] == ["takeoff", "land"]


def test_a_split_recording_is_files_that_each_read_alone(split_demo):
    files, counts = split_demo
    # The first file has the name asked for, the next ones a four-digit suffix beside it.
    assert len(files) >= 3, files
    assert [f.name for f in files] == ["split.mcap"] + [
        f"split_{i:04}.mcap" for i in range(1, len(files))
    ]
    assert sorted(p.name for p in files[0].parent.iterdir()) == [f.name for f in files]
    expected = _expected_schemas()
    seen, sequences, last_time = {}, {}, 0
    for path in files:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            # Finished with its own summary, footer and chunk index.
            assert summary is not None, path
            assert summary.chunk_indexes, path
            assert summary.statistics.message_count > 0, path
            # Self-describing: every channel it uses has its schema in this file.
            for channel in summary.channels.values():
                assert summary.schemas[channel.schema_id].name == expected[channel.topic]
            in_file = 0
            for _schema, channel, message, decoded in reader.iter_decoded_messages(
                log_time_order=False
            ):
                # Each file opens with its own `map` -> `world` transform.
                assert (in_file == 0) == (channel.topic == "/tf_static"), (path, channel.topic)
                in_file += 1
                seen[channel.topic] = seen.get(channel.topic, 0) + 1
                # Sequence numbers go on from file to file, and time never goes back.
                assert message.sequence == sequences.get(channel.topic, 0), (path, channel.topic)
                sequences[channel.topic] = message.sequence + 1
                assert message.log_time >= last_time
                last_time = message.log_time
                if channel.topic == "/cf/cf1/pose":
                    assert decoded.frame_id == "world"
            assert in_file == summary.statistics.message_count, path
        with open(path, "rb") as f:
            metadata = [(m.name, dict(m.metadata)) for m in make_reader(f).iter_metadata()]
        assert metadata == [
            ("experiment", {"description": "record_demo: three CFs flying circles"})
        ], path
    # Together they hold the whole run, nothing twice.
    assert seen == counts
