"""cflib against `cfsim`, as a lab user would drive a real Crazyflie.

cfsim serves each simulated vehicle on `udp://127.0.0.1:<port>` with cflib's UDP wire
protocol (one CRTP packet per datagram). cflib is the real peer: every byte here comes from
its own packers and parsers. Timeouts are bounded everywhere, so a broken simulator fails a
test instead of hanging the suite.
"""

import math
import socket
import struct
import subprocess
import time

import pytest

cflib = pytest.importorskip("cflib", reason="pip install -r tests/requirements.txt")
import cflib.crtp  # noqa: E402
from cflib.crazyflie import Crazyflie  # noqa: E402
from cflib.crazyflie.log import LogConfig  # noqa: E402
from cflib.crazyflie.syncCrazyflie import SyncCrazyflie  # noqa: E402
from cflib.crazyflie.syncLogger import SyncLogger  # noqa: E402
from cflib.crtp.crtpstack import CRTPPacket, CRTPPort  # noqa: E402
from peers import free_udp_base  # noqa: E402

cflib.crtp.init_drivers()


class Sim:
    def __init__(self, exe, *extra, count=1):
        self.port = free_udp_base(count)
        self.proc = subprocess.Popen(
            [exe, "--count", str(count), "--seed", "1", "--profile", "thesis-240mah",
             "--base-port", str(self.port), *extra],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        # Ready once cfN answers cflib's scan probe (a bare null packet).
        deadline = time.time() + 10
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(0.1)
            while True:
                assert self.proc.poll() is None, self.proc.stderr.read()
                try:
                    s.sendto(b"\xff", ("127.0.0.1", self.port + count - 1))
                    s.recv(64)
                    break
                except OSError:
                    assert time.time() < deadline, "cfsim did not come up"

    def uri(self, i=0):
        return f"udp://127.0.0.1:{self.port + i}"

    def stop(self):
        self.proc.terminate()
        try:
            _, err = self.proc.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate(timeout=5)
        return err


@pytest.fixture
def sim(cfsim_exe):
    s = Sim(cfsim_exe)
    yield s
    err = s.stop()
    assert s.proc.returncode == 0, err
    assert "stopped at" in err, "clean shutdown on SIGTERM"


@pytest.fixture
def sim_no_mocap(cfsim_exe):
    s = Sim(cfsim_exe, "--no-mocap-feed")
    yield s
    s.stop()


def connect(uri, cache=None):
    return SyncCrazyflie(uri, cf=Crazyflie(rw_cache=cache))


def read_one(scf, names, period_ms=10, timeout=3.0):
    lc = LogConfig("one", period_in_ms=period_ms)
    for n in names:
        lc.add_variable(n, "float")
    t0 = time.time()
    with SyncLogger(scf, lc) as logger:
        for _, data, _ in logger:
            return data
            assert time.time() - t0 < timeout


def wait_until(scf, pred, names, timeout):
    """Logs `names` until `pred(data)` holds; returns the last sample."""
    lc = LogConfig("wait", period_in_ms=20)
    for n in names:
        lc.add_variable(n, "float")
    t0 = time.time()
    data = None
    with SyncLogger(scf, lc) as logger:
        for _, data, _ in logger:
            if pred(data) or time.time() - t0 > timeout:
                break
    return data


POS = ["stateEstimate.x", "stateEstimate.y", "stateEstimate.z"]


def test_connect_fetches_log_and_param_tocs_and_caches_them(sim, tmp_path):
    with connect(sim.uri(), str(tmp_path)) as scf:
        cf = scf.cf
        assert cf.platform.get_protocol_version() == 12
        log = cf.log.toc
        for name in ["stateEstimate.x", "stateEstimate.z", "stabilizer.roll",
                     "stabilizer.thrust", "pm.vbat", "motor.m1", "motor.m4",
                     "radio.rssi", "rfw.pidZ", "rfw.spZ", "comp.xHat"]:
            group, var = name.split(".")
            assert log.get_element(group, var) is not None, name
        params = cf.param.toc
        for name in ["pid_z.kp", "pid_rollRate.ki", "hlCommander.groupmask", "comp.rate",
                     "system.selftestPassed"]:
            group, var = name.split(".")
            assert params.get_element(group, var) is not None, name
        assert float(cf.param.get_value("pid_z.kp")) == -10000.0
    # The CRC key: the second connection takes both TOCs from the cache.
    files = list(tmp_path.glob("*.json"))
    assert len(files) == 2, files
    t0 = time.time()
    with connect(sim.uri(), str(tmp_path)) as scf:
        assert scf.cf.log.toc.get_element("pm", "vbat") is not None
    assert time.time() - t0 < 3


def test_log_state_estimate_at_100_hz(sim):
    with connect(sim.uri()) as scf:
        lc = LogConfig("state", period_in_ms=10)
        for n in POS + ["pm.vbat"]:
            lc.add_variable(n, "float")
        stamps = []
        t0 = time.time()
        with SyncLogger(scf, lc) as logger:
            for ts, data, _ in logger:
                stamps.append(ts)
                if time.time() - t0 > 2.0:
                    break
        wall = time.time() - t0
        rate = len(stamps) / wall
        assert 90 < rate < 110, rate
        steps = {b - a for a, b in zip(stamps, stamps[1:])}
        assert steps == {10}, steps
        assert 3.5 < data["pm.vbat"] < 4.3
        assert abs(data["stateEstimate.z"]) < 0.05, "on the floor"


def test_params_read_write_read_only_and_set_by_name(sim):
    with connect(sim.uri()) as scf:
        cf = scf.cf
        got = {}

        def updated(name, value):
            got[name] = value

        cf.param.add_update_callback(group="hlCommander", name="groupmask", cb=updated)
        cf.param.set_value("hlCommander.groupmask", 6)
        deadline = time.time() + 3
        while got.get("hlCommander.groupmask") != "6" and time.time() < deadline:
            time.sleep(0.02)
        assert got.get("hlCommander.groupmask") == "6", ("write echoed", got)
        assert int(cf.param.get_value("hlCommander.groupmask")) == 6

        # A read-only param: cflib refuses client-side; the firmware, sent the write anyway,
        # answers nothing, as a real Crazyflie does.
        with pytest.raises(AttributeError):
            cf.param.set_value("system.selftestPassed", 0)
        elem = cf.param.toc.get_element("system", "selftestPassed")
        replies = []
        cb = lambda pk: replies.append(pk) if pk.channel == 2 else None  # noqa: E731
        cf.add_port_callback(CRTPPort.PARAM, cb)
        pk = CRTPPacket()
        pk.set_header(CRTPPort.PARAM, 2)
        pk.data = struct.pack("<HB", elem.ident, 0)
        cf.send_packet(pk)
        time.sleep(0.5)
        cf.remove_port_callback(CRTPPort.PARAM, cb)
        assert replies == [], "no reply to a read-only write"

        # Set by name (no TOC needed); reads back through a normal param read.
        misc = []
        mcb = lambda pk: misc.append(bytes(pk.data)) if pk.channel == 3 else None  # noqa: E731
        cf.add_port_callback(CRTPPort.PARAM, mcb)
        cf.param.set_value_raw("pid_z.kp", 0x06, -9000.0)
        deadline = time.time() + 2
        while not misc and time.time() < deadline:
            time.sleep(0.02)
        cf.remove_port_callback(CRTPPort.PARAM, mcb)
        assert misc and misc[0] == b"\x00pid_z\x00kp\x00\x00", misc
        cf.param.add_update_callback(group="pid_z", name="kp", cb=updated)
        cf.param.request_param_update("pid_z.kp")
        deadline = time.time() + 3
        while float(got.get("pid_z.kp", 0)) != -9000.0 and time.time() < deadline:
            time.sleep(0.02)
        assert float(got.get("pid_z.kp", 0)) == -9000.0, got


def distance(a, b):
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b)))


def test_arm_takeoff_go_to_land_with_the_high_level_commander(sim):
    with connect(sim.uri()) as scf:
        cf = scf.cf
        cf.supervisor.send_arming_request(True)
        time.sleep(0.1)
        start = read_one(scf, POS)
        hl = cf.high_level_commander
        hl.takeoff(0.8, 2.0)
        up = wait_until(scf, lambda d: d["stateEstimate.z"] > 0.75, POS, 5)
        assert up["stateEstimate.z"] > 0.75, up
        goal = (start["stateEstimate.x"] + 0.5, start["stateEstimate.y"] - 0.3, 1.0)
        hl.go_to(*goal, 0.0, 2.0)
        time.sleep(2.5)
        at = read_one(scf, POS)
        pos = (at["stateEstimate.x"], at["stateEstimate.y"], at["stateEstimate.z"])
        assert distance(pos, goal) < 0.10, (pos, goal)
        hl.land(0.0, 2.0)
        down = wait_until(scf, lambda d: d["stateEstimate.z"] < 0.03, POS + ["motor.m1"], 5)
        assert down["stateEstimate.z"] < 0.05, down
        time.sleep(0.3)
        assert read_one(scf, ["motor.m1"])["motor.m1"] == 0, "motors off after landing"


def test_streamed_position_setpoints_with_external_positions(sim_no_mocap):
    """`--no-mocap-feed`: positions come only from the script, through `send_extpos`, fed
    from the sim's ground truth (`sim.x/y/z`, standing in for the lab's mocap system)."""
    with connect(sim_no_mocap.uri()) as scf:
        cf = scf.cf
        # The estimate is exactly what was sent (ENU in, ENU logged, NED inside).
        cf.extpos.send_extpos(0.25, -0.5, 0.0)
        time.sleep(0.1)
        est = read_one(scf, POS)
        assert distance((est["stateEstimate.x"], est["stateEstimate.y"], est["stateEstimate.z"]),
                        (0.25, -0.5, 0.0)) < 1e-3, est

        lc = LogConfig("truth", period_in_ms=10)
        for n in ["sim.x", "sim.y", "sim.z"]:
            lc.add_variable(n, "float")
        truth = {}

        def forward(_ts, data, _lc):
            truth.update(data)
            cf.extpos.send_extpos(data["sim.x"], data["sim.y"], data["sim.z"])

        lc.data_received_cb.add_callback(forward)
        cf.log.add_config(lc)
        lc.start()
        time.sleep(0.2)
        x0, y0 = truth["sim.x"], truth["sim.y"]
        t0 = time.time()
        while time.time() - t0 < 4.0:
            cf.commander.send_position_setpoint(x0, y0 + 0.2, 0.5, 0.0)
            time.sleep(0.02)
        err = distance((truth["sim.x"], truth["sim.y"], truth["sim.z"]), (x0, y0 + 0.2, 0.5))
        assert err < 0.10, (truth, err)
        # Hand back and land as a script would: stop setpoint cuts the motors.
        cf.commander.send_stop_setpoint()
        cf.commander.send_notify_setpoint_stop()
        time.sleep(1.0)
        assert truth["sim.z"] < 0.05, "fell to the floor after stop"
        lc.stop()


def test_two_vehicles_group_masks_and_sigint(cfsim_exe):
    """Two vehicles on consecutive ports; a takeoff for group 1 sent to both only lifts the
    one whose `hlCommander.groupmask` has bit 0. SIGINT stops cfsim cleanly."""
    s = Sim(cfsim_exe, count=2)
    try:
        with connect(s.uri(0)) as a, connect(s.uri(1)) as b:
            for scf, mask in ((a, 1), (b, 2)):
                scf.cf.param.set_value("hlCommander.groupmask", mask)
            time.sleep(0.3)
            for scf in (a, b):
                scf.cf.high_level_commander.takeoff(0.5, 1.0, group_mask=1)
            time.sleep(2.0)
            za = read_one(a, POS)["stateEstimate.z"]
            zb = read_one(b, POS)["stateEstimate.z"]
            assert za > 0.4 and abs(zb) < 0.05, (za, zb)
            a.cf.high_level_commander.land(0.0, 1.0)
            time.sleep(0.2)
    finally:
        s.proc.send_signal(2)
        _, err = s.proc.communicate(timeout=5)
    assert s.proc.returncode == 0, err
    assert "cf2: rx" in err, err


def test_motion_commander_velocity_setpoints(sim):
    """cflib's MotionCommander (hover setpoints, velocity integrated on board), the way most
    lab scripts start."""
    from cflib.positioning.motion_commander import MotionCommander

    with connect(sim.uri()) as scf:
        start = read_one(scf, POS)
        mc = MotionCommander(scf)
        mc.take_off(0.5, velocity=0.5)
        time.sleep(0.5)
        mc.forward(0.5, velocity=0.5)
        time.sleep(1.0)
        at = read_one(scf, POS)
        dx = at["stateEstimate.x"] - start["stateEstimate.x"]
        dy = at["stateEstimate.y"] - start["stateEstimate.y"]
        assert abs(dx - 0.5) < 0.1 and abs(dy) < 0.1, at
        assert abs(at["stateEstimate.z"] - 0.5) < 0.1, at
        mc.land(velocity=0.5)
        time.sleep(0.5)
        assert read_one(scf, POS)["stateEstimate.z"] < 0.05, "landed"
