"""The ergonomic client against a real ``radiod --sim 4`` (see conftest.py)."""

from __future__ import annotations

import asyncio
import math
import threading
import time

import grpc
import pytest

from conftest import skip_if_unimplemented
from radiod_client import AsyncFleet, Fleet, LeaseRequired, RadiodError
from radiod_client.testing import RadiodProcess
from radiod_client.v1 import common_pb2


def test_cfs_lists_the_sim_fleet(fleet: Fleet) -> None:
    cfs = fleet.cfs()
    assert [c.name for c in cfs] == ["cf1", "cf2", "cf3", "cf4"]
    assert all(c.state == common_pb2.FLIGHT_STATE_READY for c in cfs)
    assert [c.name for c in fleet.cfs(["cf3", "cf1"])] == ["cf1", "cf3"]
    assert fleet["cf2"].info().name == "cf2"


def test_the_state_encoding_is_set_and_read_back(fleet: Fleet) -> None:
    from radiod_client.v1 import computation_pb2

    with fleet.lease(["cf2"]) as lease:
        assert fleet.set_computation_encoding("cf2", "i16", scale_exp=-9, lease=lease) == ["cf2"]
        c = fleet["cf2"].computation()
        assert (c.encoding, c.scale_exp) == (computation_pb2.STATE_ENCODING_I16, -9)
        with pytest.raises(RadiodError) as e:
            fleet.set_computation_encoding("cf2", "f16", scale_exp=-9, lease=lease)
        assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
        fleet.set_computation_encoding("cf2", "f32", lease=lease)
        assert fleet["cf2"].computation().encoding == computation_pb2.STATE_ENCODING_F32


def test_the_bias_estimation_is_set_and_read_back(fleet: Fleet) -> None:
    from radiod_client.v1 import computation_pb2

    with fleet.lease(["cf2"]) as lease:
        assert fleet.set_bias_estimation("cf2", "shared", gain=0.5, hold_s=4.0, lease=lease) == [
            "cf2"
        ]
        c = fleet["cf2"].computation()
        assert (c.bias_mode, c.bias_gain, c.bias_hold_s) == (
            computation_pb2.BIAS_MODE_SHARED,
            0.5,
            4.0,
        )
        # With no gate given, radiod's default gate went out: no speed factor, 0.4 m.
        assert (c.bias_gate_speed_m_s, c.bias_gate_residual_m) == pytest.approx((0.0, 0.4))
        for gain, hold_s in [(0.0, None), (10.5, None), (None, -1.0)]:
            with pytest.raises(RadiodError) as e:
                fleet.set_bias_estimation("cf2", "own", gain=gain, hold_s=hold_s, lease=lease)
            assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT, (gain, hold_s)
        fleet.set_bias_estimation(
            "cf2", "shared", gate_speed_m_s=1.5, gate_residual_m=0.25, lease=lease
        )
        c = fleet["cf2"].computation()
        assert (c.bias_gate_speed_m_s, c.bias_gate_residual_m) == (1.5, 0.25)
        for speed, residual in [(10.5, None), (None, -0.1), (None, float("nan"))]:
            with pytest.raises(RadiodError) as e:
                fleet.set_bias_estimation(
                    "cf2", "own", gate_speed_m_s=speed, gate_residual_m=residual, lease=lease
                )
            assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT, (speed, residual)
            assert "gate" in e.value.details, e.value.details
        with pytest.raises(RadiodError) as e:
            fleet.set_bias_estimation("cf2", "off", gate_residual_m=0.4, lease=lease)
        assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
        # Nothing refused was written.
        c = fleet["cf2"].computation()
        assert (c.bias_mode, c.bias_gate_speed_m_s) == (computation_pb2.BIAS_MODE_SHARED, 1.5)
        fleet.set_bias_estimation("cf2", "off", lease=lease)
        assert fleet["cf2"].computation().bias_mode == computation_pb2.BIAS_MODE_OFF


def test_unknown_crazyflie_is_not_found(fleet: Fleet) -> None:
    with pytest.raises(RadiodError) as e:
        fleet["nope"].info()
    assert e.value.code == grpc.StatusCode.NOT_FOUND
    assert "nope" in e.value.details


def test_commanding_without_a_lease_is_refused_locally(fleet: Fleet) -> None:
    with pytest.raises(LeaseRequired):
        fleet["cf1"].goto(0.0, 0.0, 1.0)


def test_lease_keepalive_outlives_its_ttl_and_releases_on_exit(fleet: Fleet) -> None:
    with fleet.lease(["cf4"], ttl=1.0, end="hold") as lease:
        assert lease.names == ("cf4",)
        # Three TTLs with no call of ours: only the KeepAlive thread keeps it alive.
        time.sleep(3.0)
        assert not lease.ended
        assert lease.renew().lease_id == lease.id
        holders = [(tuple(i.names), i.holder) for i in fleet.leases()]
        assert any(names == ("cf4",) for names, _ in holders), holders
        assert fleet["cf4"].info().lease_holder == lease.info.holder
    assert lease.ended
    assert all("cf4" not in i.names for i in fleet.leases())
    assert fleet["cf4"].info().lease_holder == ""


def test_a_second_client_cannot_take_a_leased_crazyflie(
    fleet: Fleet, radiod: RadiodProcess
) -> None:
    with fleet.lease(["cf3"]):
        with Fleet.connect(radiod.addr) as other:
            with pytest.raises(RadiodError) as e:
                other.lease(["cf3"])
            assert e.value.code == grpc.StatusCode.FAILED_PRECONDITION
            # Watching needs no lease.
            assert other["cf3"].info().name == "cf3"


def test_fly_goto_telemetry_land(fleet: Fleet) -> None:
    with fleet.lease(["cf1"], end="land") as lease:
        try:
            lease.takeoff(height=0.5)
        except RadiodError as e:
            skip_if_unimplemented(e)
        fleet.wait_state("cf1", "flying", timeout=60)
        start = _pose(fleet, "cf1")
        lease["cf1"].goto(start[0] + 0.3, start[1], start[2], duration=1.5)
        time.sleep(3.0)
        end = _pose(fleet, "cf1")
        # The client's part: the go-to reached radiod and the vehicle moved along x. How
        # precisely it holds height is the flight service's and the sim's business.
        assert math.isclose(end[0] - start[0], 0.3, abs_tol=0.1), (start, end)
        lease.land()
        fleet.wait_state("cf1", ["landed", "ready"], timeout=60)


def _pose(fleet: Fleet, name: str) -> tuple[float, float, float]:
    try:
        batch = fleet.telemetry(name, rate_hz=20).take(1, timeout=10)
    except RadiodError as e:
        skip_if_unimplemented(e)
    assert batch, "no telemetry within 10 s"
    p = batch[0].states[0].pose.position
    return (p.x, p.y, p.z)


def test_closing_a_fleet_ends_its_readers_and_refuses_later_calls(radiod: RadiodProcess) -> None:
    fleet = Fleet.connect(radiod.addr)
    stream = fleet.watch()
    assert next(stream).cf.name  # the first snapshot
    outcome: list[BaseException | None] = []

    def drain() -> None:
        try:
            for _ in stream:
                pass
            outcome.append(None)
        except BaseException as e:  # noqa: BLE001 (the test inspects it)
            outcome.append(e)

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    fleet.close()
    reader.join(timeout=10)
    # The reader is not left blocked on a loop that no longer runs: its stream ended, or it
    # got a typed CANCELLED.
    assert not reader.is_alive()
    assert outcome[0] is None or (
        isinstance(outcome[0], RadiodError) and outcome[0].code == grpc.StatusCode.CANCELLED
    ), outcome
    with pytest.raises(RadiodError) as e:
        fleet.cfs()
    assert e.value.code == grpc.StatusCode.CANCELLED


def test_asyncio_api(radiod: RadiodProcess) -> None:
    async def main() -> None:
        async with await AsyncFleet.connect(radiod.addr) as fleet:
            await fleet.wait_ready(timeout=120)
            assert [c.name for c in await fleet.cfs()] == ["cf1", "cf2", "cf3", "cf4"]
            async with await fleet.lease(["cf2"], ttl=1.0) as lease:
                await asyncio.sleep(2.5)
                assert not lease.ended
                assert (await fleet["cf2"].info()).lease_holder == lease.info.holder
            assert (await fleet["cf2"].info()).lease_holder == ""
            with pytest.raises(RadiodError) as e:
                await fleet["nope"].info()
            assert e.value.code == grpc.StatusCode.NOT_FOUND

    asyncio.run(main())


def test_streams_telemetry_log_and_recording(fleet: Fleet) -> None:
    try:
        batches = fleet.telemetry("all", rate_hz=20).take(3, timeout=10)
        samples = fleet["cf2"].log(["stateEstimate.z", "pm.vbat"], rate_hz=20).take(3, timeout=10)
        rec = fleet.recording()
    except RadiodError as e:
        skip_if_unimplemented(e)
    assert len(batches) == 3
    assert [s.cf for s in batches[0].states] == ["cf1", "cf2", "cf3", "cf4"]
    assert len(samples) == 3
    assert all(s.cf == "cf2" and set(s.values) == {"stateEstimate.z", "pm.vbat"} for s in samples)
    assert all(3.0 < s.values["pm.vbat"] < 4.3 for s in samples)
    # radiod --sim records from the start; a mark goes into that file.
    assert rec is not None and rec.active and rec.path.endswith(".mcap")
    fleet.mark("test mark", "from test_client.py")
    after = fleet.recording()
    assert after is not None and after.marks == rec.marks + 1
    # The live Foxglove view is off unless asked for (`--live-view`).
    assert fleet.live_view() is None


def test_unknown_log_variable_is_invalid_argument(fleet: Fleet) -> None:
    stream = fleet["cf3"].log(["nope.nope"], rate_hz=10)
    with pytest.raises(RadiodError) as e:
        next(stream)
    if e.value.code == grpc.StatusCode.UNIMPLEMENTED:
        skip_if_unimplemented(e.value)
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert "nope.nope" in e.value.details


def test_faults_are_injected_listed_and_cleared(fleet: Fleet) -> None:
    injected = fleet.inject_faults("mocap-cut:cf3@0s+30s", "battery-sag:cf3@1s+2s,drop_v=0.5")
    assert [(f.kind, f.target) for f in injected] == [("mocap-cut", "cf3"), ("battery-sag", "cf3")]
    assert injected[0].duration.seconds == 30
    held = fleet.faults()
    assert [f.id for f in held] == [f.id for f in injected]
    assert held[0].spec.startswith("mocap-cut:cf3@")
    with pytest.raises(RadiodError) as e:
        fleet.inject_faults("mocap-cut:cf9@0s+1s")
    assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert "cf9" in e.value.details
    assert fleet.clear_faults() == 2
    assert fleet.faults() == []


def test_a_reboot_is_counted_in_the_crazyflies_info(fleet: Fleet) -> None:
    before = fleet["cf3"].info()
    assert (before.reboots, before.report_losses) == (0, 0)
    fleet.inject_faults("reboot:cf3@0s")
    # radiod notices within the report's silence limit (0.4 s), then reconnects.
    deadline = time.monotonic() + 20.0
    info = fleet["cf3"].info()
    while info.reboots == 0 and time.monotonic() < deadline:
        time.sleep(0.1)
        info = fleet["cf3"].info()
    assert info.reboots == 1, info
    assert info.report_losses >= 1, info
    assert "rebooted" in info.state_reason, info
    assert fleet["cf2"].info().reboots == 0


# Keep last: it leaves cf4 in EMERGENCY for the rest of the module's radiod.
def test_emergency_stop_from_a_second_client(fleet: Fleet, radiod: RadiodProcess) -> None:
    with fleet.lease(["cf4"]):
        with Fleet.connect(radiod.addr) as other:
            try:
                r = other["cf4"].estop("test: second client")
            except RadiodError as e:
                skip_if_unimplemented(e)
            assert list(r.names) + list(r.unreachable) == ["cf4"]
        fleet.wait_state("cf4", "emergency", timeout=10, fail=())


def test_a_named_recording_keeps_the_experiments_metadata(radiod: RadiodProcess) -> None:
    from mcap.reader import make_reader

    # Not the `fleet` fixture: recording needs no Crazyflie ready (cf4 is stopped by now).
    with Fleet.connect(radiod.addr) as fleet:
        _record_with_metadata(fleet)
    with open(radiod.recording_dir / "meta" / "run.mcap", "rb") as f:
        records = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    assert records["experiment"] == {"operator": "ada", "description": "square, 4 CFs"}
    assert "version" in records["radiod"]


def _record_with_metadata(fleet: Fleet) -> None:
    if (cur := fleet.recording()) is not None and cur.active:
        fleet.stop_recording()
    try:
        with pytest.raises(RadiodError) as bad:
            fleet.start_recording("meta-bad.mcap", {"": "no key"})
        assert bad.value.code == grpc.StatusCode.INVALID_ARGUMENT
        info = fleet.start_recording(
            "meta/run.mcap", {"operator": "ada", "description": "square, 4 CFs"}
        )
        assert info.active and info.path == "meta/run.mcap"
        fleet.mark("start")
        time.sleep(0.5)
        fleet.stop_recording()
    finally:
        fleet.start_recording()  # as radiod --sim left it: recording

