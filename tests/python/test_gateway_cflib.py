"""Stock cflib 0.1.34 through radiod's gateway (`radiod --sim 4 --gateway`, docs/gateway.md).

cflib is the peer nobody here wrote: its `udp://` driver, TOC fetcher and cache, log and param
code talk to radiod's gateway as they would to a Crazyflie, while radiod keeps flying its own
sessions (its log blocks, positions) and a gRPC client watches the same vehicles.

One radiod for the module. Needs the radiod binary (`cargo build -p radiod --bin radiod`, or
`$RADIOD_BIN`). Run alone: `.venv/bin/python -m pytest -q tests/python/test_gateway_cflib.py`.
"""

import tempfile
import threading
import time

import pytest

import cflib.crtp
from cflib.crazyflie import Crazyflie
from cflib.crazyflie.log import LogConfig
from cflib.crazyflie.syncCrazyflie import SyncCrazyflie
from cflib.crtp.crtpstack import CRTPPort

from peers import free_udp_base
from radiod_client import Fleet
from radiod_client._proto.radiod.v1 import common_pb2, log_pb2, log_pb2_grpc, params_pb2, params_pb2_grpc
from radiod_client.testing import find_radiod, spawn_radiod

pytestmark = pytest.mark.skipif(
    find_radiod() is None, reason="radiod is not built (cargo build -p radiod --bin radiod)"
)

N = 4


@pytest.fixture(scope="module")
def gw():
    base = free_udp_base(N)
    args = ["--gateway", "--gateway-base-port", str(base)]
    with spawn_radiod(N, record=False, extra_args=args) as d:
        fleet = Fleet.connect(d.addr)
        fleet.wait_ready(timeout=60)
        cflib.crtp.init_drivers()
        d.base = base
        d.fleet = fleet
        yield d
        fleet.close()


def uri(gw, index):
    return f"udp://127.0.0.1:{gw.base + index}"


def connect(gw, index, cache=None):
    cf = Crazyflie(rw_cache=cache or tempfile.mkdtemp(prefix="cflib-cache-"))
    return SyncCrazyflie(uri(gw, index), cf=cf)


def test_the_ports_are_printed_at_start(gw):
    lines = [ln for ln in gw.log().splitlines() if ln.startswith("gateway ")]
    assert lines == [f"gateway cf{i + 1} {uri(gw, i)}" for i in range(N)], lines
    # ... and the Fleet service lists them (crazyctl status shows them).
    assert [gw.fleet.cf(f"cf{i + 1}").info().gateway_uri for i in range(N)] == [
        uri(gw, i) for i in range(N)
    ]


def test_connect_gets_both_tocs_as_grpc_sees_them(gw):
    import grpc

    with grpc.insecure_channel(gw.addr) as ch:
        log_toc = log_pb2_grpc.LogStub(ch).GetLogToc(log_pb2.GetLogTocRequest(cf="cf1"))
        param_toc = params_pb2_grpc.ParamsStub(ch).GetParamToc(
            params_pb2.GetParamTocRequest(cf="cf1")
        )
    cache = tempfile.mkdtemp(prefix="cflib-cache-")
    # Twice: the second connect takes cflib's own cache (keyed by the CRCs radiod serves).
    for _ in range(2):
        with connect(gw, 0, cache) as scf:
            scf.wait_for_params()
            cf = scf.cf
            logs = {f"{g}.{n}" for g, names in cf.log.toc.toc.items() for n in names}
            params = {f"{g}.{n}" for g, names in cf.param.toc.toc.items() for n in names}
            assert logs == {v.name for v in log_toc.variables}
            assert params == {p.name for p in param_toc.params}
            # Values came from the vehicle (a parameter read each, through the scheduler).
            assert float(cf.param.get_value("hlCommander.vtoff")) == pytest.approx(0.5)


def test_a_100_hz_log_block_beside_radiods_own(gw):
    before = gw.fleet.cf("cf2").info()
    samples = []
    with connect(gw, 1) as scf:
        lc = LogConfig("fast", period_in_ms=10)
        lc.add_variable("stateEstimate.z", "float")
        lc.add_variable("pm.vbat", "float")
        lc.data_received_cb.add_callback(lambda ts, data, _lc: samples.append((ts, data)))
        scf.cf.log.add_config(lc)
        lc.start()
        # radiod's own blocks keep coming: its telemetry stream of the same vehicle.
        telemetry = gw.fleet.cf("cf2").telemetry(rate_hz=10).take(10, timeout=5)
        wait_for(lambda: len(samples) >= 100)
        lc.stop()
    assert len(telemetry) == 10
    assert all(t.states[0].battery.voltage > 3.0 for t in telemetry)
    assert len(samples) >= 100, len(samples)
    # The firmware's own clock says 10 ms between samples (the block's period).
    steps = [b[0] - a[0] for a, b in zip(samples, samples[1:])]
    assert sorted(steps)[len(steps) // 2] == 10, steps
    assert all(3.0 < d["pm.vbat"] < 4.3 for _, d in samples)
    # radiod's session never lost its own health block meanwhile.
    after = gw.fleet.cf("cf2").info()
    assert after.state == before.state
    assert after.report_losses == before.report_losses


def test_a_param_write_is_seen_over_grpc(gw):
    with connect(gw, 2) as scf:
        scf.wait_for_params()
        scf.cf.param.set_value("hlCommander.vland", 0.25)
        deadline = time.time() + 3
        while time.time() < deadline:
            if abs(gw.fleet.cf("cf3").get_param("hlCommander.vland") - 0.25) < 1e-6:
                break
            time.sleep(0.05)
        assert gw.fleet.cf("cf3").get_param("hlCommander.vland") == pytest.approx(0.25)
        scf.cf.param.set_value("hlCommander.vland", 0.5)


def test_a_write_of_a_param_radiod_owns_is_refused_and_counted(gw):
    """rfw.ctrlType is radiod's (startup selects the controller over port 10): cflib's write
    is answered with the value the vehicle still has, so set_value returns and cflib's copy
    stays the vehicle's; the client is told why on its console, and the Fleet service counts
    it (Cf.gateway.params_refused)."""
    cf3 = gw.fleet.cf("cf3")
    before = cf3.info().gateway
    was = cf3.get_param("rfw.ctrlType")
    with connect(gw, 2) as scf:
        scf.wait_for_params()
        text = console_text(scf)
        updated = []
        scf.cf.param.add_update_callback(
            group="rfw", name="ctrlType", cb=lambda name, value: updated.append(value)
        )
        new = 0 if was else 1
        scf.cf.param.set_value("rfw.ctrlType", new)
        wait_for(lambda: updated and "not written" in "".join(text), 3)
        assert updated and float(updated[-1]) == was, updated
        assert "rfw.ctrlType is radiod's own: not written" in "".join(text), text
    assert cf3.get_param("rfw.ctrlType") == was
    after = cf3.info().gateway
    assert after.params_refused == before.params_refused + 1, (before, after)
    assert after.datagrams_in > before.datagrams_in
    assert after.sent > before.sent


def wait_for(done, timeout_s=5.0):
    """Poll until `done()` or the deadline (the caller asserts what it needed)."""
    deadline = time.time() + timeout_s
    while not done() and time.time() < deadline:
        time.sleep(0.02)


def console_text(scf):
    text = []
    scf.cf.console.receivedChar.add_callback(text.append)
    return text


def test_a_moving_packet_takes_the_lease_a_reader_needs_none_and_it_ends(gw):
    cf4 = gw.fleet.cf("cf4")
    with connect(gw, 3) as driver, connect(gw, 3) as reader:
        # A disarm request moves nothing, but it is a packet that needs the lease.
        driver.cf.supervisor.send_arming_request(False)
        deadline = time.time() + 3
        while not cf4.info().lease_holder and time.time() < deadline:
            time.sleep(0.05)
        assert cf4.info().lease_holder.startswith("gateway udp client 127.0.0.1:")
        # gRPC cannot take it while the cflib client holds it.
        with pytest.raises(Exception, match="already leased"):
            gw.fleet.lease("cf4", ttl=2.0)
        # A second cflib client reads logs meanwhile, without a lease.
        got = []
        lc = LogConfig("reader", period_in_ms=20)
        lc.add_variable("stateEstimate.z", "float")
        lc.data_received_cb.add_callback(lambda ts, d, _lc: got.append(d))
        reader.cf.log.add_config(lc)
        lc.start()
        # ... and its own moving packets are refused, told on its console.
        text = console_text(reader)
        reader.cf.high_level_commander.takeoff(0.5, 2.0)
        wait_for(lambda: len(got) >= 10)
        lc.stop()
        assert len(got) >= 10, len(got)
        assert "another gateway client flies this Crazyflie" in "".join(text), text
        assert all(d["stateEstimate.z"] < 0.05 for d in got), got
    # Both gone: after the idle timeout (2 s), the lease ends.
    deadline = time.time() + 5
    while cf4.info().lease_holder and time.time() < deadline:
        time.sleep(0.1)
    assert cf4.info().lease_holder == ""


def test_a_cflib_hlc_flight_beside_grpc_telemetry_and_a_second_reader(gw):
    """A stock cflib high-level-commander takeoff, go-to and land through the gateway, while a
    gRPC client streams the same vehicle's telemetry and a second cflib client reads its logs.
    The takeoff holds 0.5 m (it used to climb on to 2.5 m: radiod's startup leaves the thesis
    thrust controller off, and the pilot's flight now turns it on), and radiod reports the
    flight as it is: FLYING at the height, then LANDED."""
    cf3 = gw.fleet.cf("cf3")
    seen = []  # (state, pose x, pose z) from the gRPC telemetry stream
    stop = threading.Event()

    def watch():
        with cf3.telemetry(rate_hz=20) as stream:
            for t in stream:
                s = t.states[0]
                seen.append((s.state, s.pose.position.x, s.pose.position.z))
                if stop.is_set():
                    return

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    read = []
    with connect(gw, 2) as driver, connect(gw, 2) as reader:
        # The high-level commander's results (port 8) go to the client that asked only.
        results = {"driver": [], "reader": []}
        for who, scf in (("driver", driver), ("reader", reader)):
            scf.cf.add_port_callback(
                CRTPPort.SETPOINT_HL, lambda pk, who=who: results[who].append(bytes(pk.data))
            )
        lc = LogConfig("reader", period_in_ms=50)
        lc.add_variable("stateEstimate.z", "float")
        lc.data_received_cb.add_callback(lambda ts, d, _lc: read.append(d["stateEstimate.z"]))
        reader.cf.log.add_config(lc)
        lc.start()
        wait_for(lambda: len(seen) > 5)
        x0 = seen[-1][1]
        hl = driver.cf.high_level_commander
        hl.takeoff(0.5, 2.0)
        wait_for(lambda: cf3.state == common_pb2.FLIGHT_STATE_FLYING, 8)
        assert cf3.state == common_pb2.FLIGHT_STATE_FLYING, seen[-5:]
        # The takeoff's result (command 7, TAKEOFF_2: [command, two request bytes, result 0]).
        assert any(r[0] == 7 and r[3] == 0 for r in results["driver"]), results
        assert results["reader"] == [], results
        # It holds the height: no climb past it over the next second and a half.
        mark = len(seen)
        time.sleep(1.5)
        held = [z for _, _, z in seen[mark:]]
        assert held and all(0.4 < z < 0.6 for z in held), held
        hl.go_to(0.3, 0.0, 0.0, 0.0, 2.0, relative=True)
        time.sleep(2.5)
        assert seen[-1][1] == pytest.approx(x0 + 0.3, abs=0.08), seen[-3:]
        assert seen[-1][2] == pytest.approx(0.5, abs=0.08), seen[-3:]
        hl.land(0.0, 2.0)
        wait_for(lambda: cf3.state in (common_pb2.FLIGHT_STATE_LANDED, common_pb2.FLIGHT_STATE_READY), 8)
        assert cf3.state in (common_pb2.FLIGHT_STATE_LANDED, common_pb2.FLIGHT_STATE_READY), seen[-5:]
        lc.stop()
    stop.set()
    watcher.join(timeout=3)
    states = [s for s, _, _ in seen]
    assert common_pb2.FLIGHT_STATE_FLYING in states
    assert seen[-1][2] < 0.05, seen[-3:]
    assert max(z for _, _, z in seen) < 0.65, "no climb past the takeoff height"
    # The reader saw the same flight, with no lease of its own.
    assert len(read) > 50 and 0.4 < max(read) < 0.65, read
    # Both gone: the lease ends (idle timeout, 2 s) and the vehicle is down.
    deadline = time.time() + 5
    while cf3.info().lease_holder and time.time() < deadline:
        time.sleep(0.1)
    assert cf3.info().lease_holder == ""


def test_a_flight_is_refused_while_grpc_holds_the_lease(gw):
    cf1 = gw.fleet.cf("cf1")
    refused = cf1.info().gateway.refused
    with gw.fleet.lease("cf1", ttl=10.0, holder_name="grpc-pilot"):
        with connect(gw, 0) as scf:
            text = console_text(scf)
            z = []
            lc = LogConfig("z", period_in_ms=20)
            lc.add_variable("stateEstimate.z", "float")
            lc.data_received_cb.add_callback(lambda ts, d, _lc: z.append(d["stateEstimate.z"]))
            scf.cf.log.add_config(lc)
            lc.start()
            scf.cf.high_level_commander.takeoff(0.5, 1.0)
            time.sleep(1.5)
            lc.stop()
        assert "not flown" in "".join(text) and "grpc-pilot" in "".join(text), text
        assert z and max(z) < 0.05, z
        assert cf1.info().lease_holder == "grpc-pilot"
        # The Fleet service counted the refused takeoff (Cf.gateway.refused).
        assert cf1.info().gateway.refused > refused


def test_the_emergency_stop_works_for_any_client(gw):
    """Even while another (gRPC) client holds the lease, and from a client that never flew."""
    cf2 = gw.fleet.cf("cf2")
    with gw.fleet.lease("cf2", ttl=10.0, holder_name="grpc-pilot"):
        with connect(gw, 1) as scf:
            scf.cf.supervisor.send_emergency_stop()
            deadline = time.time() + 3
            while cf2.state != common_pb2.FLIGHT_STATE_EMERGENCY and time.time() < deadline:
                time.sleep(0.05)
    assert cf2.state == common_pb2.FLIGHT_STATE_EMERGENCY


def test_a_stop_of_radiod_lands_a_gateway_flight(gw):
    """Last in the file: it stops the module's radiod. SIGTERM lands what is in the air before
    radiod lets go of the radios (`server::LAND_ON_STOP`), a gateway client's flight too:
    radiod takes it over and lands it, and reports it LANDING, then LANDED."""
    cf4 = gw.fleet.cf("cf4")
    flying = common_pb2.FLIGHT_STATE_FLYING
    with connect(gw, 3) as driver:
        # An earlier test here disarmed it.
        driver.cf.supervisor.send_arming_request(True)
        time.sleep(0.2)
        driver.cf.high_level_commander.takeoff(0.5, 2.0)
        wait_for(lambda: cf4.state == flying, 8)
        assert cf4.state == flying
        codes = []
        stopper = threading.Thread(target=lambda: codes.append(gw.stop()), daemon=True)
        stopper.start()
        states = []
        holders = []
        refusals = []
        while stopper.is_alive():
            try:
                info = cf4.info()
                states.append(info.state)
                holders.append(info.lease_holder)
                if info.lease_holder.startswith("radiod:") and not refusals:
                    # radiod holds the lease while it lands the flight it took over: no
                    # client can take it, preempting or not, and the refusal says why.
                    try:
                        gw.fleet.lease("cf4", ttl=2.0, preempt=True)
                        refusals.append("granted")
                    except Exception as e:  # noqa: BLE001 - the refusal is what we test
                        refusals.append(str(e))
            except Exception:  # radiod has gone
                break
            time.sleep(0.05)
        stopper.join(timeout=25)
    assert codes == [0], gw.log()[-2000:]
    assert common_pb2.FLIGHT_STATE_LANDING in states, states
    taken = [h for h in holders if h.startswith("radiod: landing after gateway take-over")]
    assert taken, holders
    assert "radiod was asked to land it" in taken[0], taken[0]
    assert refusals and "radiod took over a gateway client's flight" in refusals[0], refusals
    assert states[-1] in (common_pb2.FLIGHT_STATE_LANDED, common_pb2.FLIGHT_STATE_LANDING), states
    log = gw.log()
    assert "landing before the stop" in log
    assert "not down when radiod stopped" not in log, log[-2000:]
