"""A recording survives `kill -9` of the daemon, read back with the Python `mcap` package.

radiod builds every chunk in memory and writes it whole at each flush (at least once a
second), followed by a provisional end (DataEnd, a footer without a summary, the magic) that
the next write overwrites. A killed daemon leaves a complete MCAP without a summary: every
message up to the last flush is readable by `mcap.reader.make_reader`. Its
Rust twin is `radiod_killed_mid_flight_leaves_every_flushed_message_readable` in
`crates/radiod/tests/record.rs`.

Needs the radiod binary (`cargo build -p radiod --bin radiod`, or `$RADIOD_BIN`).
Run alone: `.venv/bin/python -m pytest -q tests/python/test_mcap_crash.py`.
"""

import time

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from radiod_client import Fleet
from radiod_client.testing import find_radiod, spawn_radiod

pytestmark = pytest.mark.skipif(
    find_radiod() is None, reason="radiod is not built (cargo build -p radiod --bin radiod)"
)


def _messages(path):
    """(topic, decoded message) for every message in the file."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(c.topic, m) for _s, c, _m, m in reader.iter_decoded_messages()]


def test_a_recording_killed_mid_flight_reads_back_up_to_the_last_flush():
    with spawn_radiod(sim=1) as daemon:
        with Fleet.connect(daemon.addr) as fleet:
            fleet.wait_ready(timeout=60)
            lease = fleet.lease("cf1", ttl=30.0, holder_name="crash test")
            fleet.takeoff("cf1", height=0.5, lease=lease)
            time.sleep(4.0)
            before = fleet.recording()
            assert before is not None and before.active and before.messages > 0
            # Everything written by now is flushed within the 1 s flush interval.
            time.sleep(2.5)
            daemon.process.kill()  # SIGKILL: no signal handler runs, no summary is written
            daemon.process.wait()
        path = daemon.recording_dir / before.path
        # A footer without a summary: the reader falls back to reading the data linearly.
        with open(path, "rb") as f:
            assert make_reader(f).get_summary() is None

        messages = _messages(path)
        assert len(messages) >= before.messages, (len(messages), before.messages)
        topics = {t for t, _ in messages}
        assert "/cf/cf1/pose" in topics
        states = [m.to for t, m in messages if t == "/cf/cf1/state"]
        assert any(s.lower() == "flying" for s in states), states
