"""Byte compatibility of the Rust CRTP codec with cflib, the Python Crazyflie library.

cflib is a peer nobody here wrote. For every packet kind cflib can produce, its own packers
(Commander, HighLevelCommander, Localization, Supervisor, PlatformService, Param, Log,
TocFetcher, Memory) make the bytes, and we check both directions:

- our decoder turns cflib's bytes into exactly the values cflib was given;
- our encoder turns those values into exactly cflib's bytes.

For packets only a Crazyflie sends (TOC replies, log data, param values, protocol version,
console text), our encoder makes the bytes and cflib's own parsers must read back the values.
"""

import copy
import math
import struct
import threading
import warnings

import pytest
from cflib.crazyflie.commander import Commander
from cflib.crazyflie.high_level_commander import HighLevelCommander
from cflib.crazyflie.localization import Localization
from cflib.crazyflie.log import LogConfig, LogTocElement
from cflib.crazyflie.param import Param, ParamTocElement, _ParamUpdater
from cflib.crazyflie.platformservice import PlatformService
from cflib.crazyflie.supervisor import Supervisor
from cflib.crazyflie.toc import Toc, TocFetcher
from cflib.crazyflie.toccache import TocCache
from cflib.crtp.crtpstack import CRTPPacket
from cflib.utils.encoding import compress_quaternion

from conftest import Recorder

warnings.simplefilter("ignore", DeprecationWarning)


def f32(x):
    return struct.unpack("<f", struct.pack("<f", x))[0]


def normalize(v):
    """Round floats to f32 so that values given to cflib compare with decoded ones."""
    if isinstance(v, float):
        return f32(v)
    if isinstance(v, dict):
        return {k: normalize(x) for k, x in v.items()}
    if isinstance(v, list):
        return [normalize(x) for x in v]
    return v


def check_uplink(codec, packets, expected):
    """cflib's bytes decode to `expected`, and `expected` encodes to cflib's bytes."""
    assert len(packets) == len(expected), [p.hex() for p in packets]
    decoded = codec.decode(packets, "up")
    for pkt, view, want in zip(packets, decoded, expected):
        assert normalize(view["message"]) == normalize(want), pkt.hex()
    encoded = codec.encode(expected)
    for pkt, ours, want in zip(packets, encoded, expected):
        assert ours.hex() == pkt.hex(), want


def gs(kind, **fields):
    return {"service": "generic_setpoint", "kind": kind, **fields}


def hl(kind, **fields):
    return {"service": "high_level", "kind": kind, **fields}


def packet(raw):
    """A CRTPPacket as cflib's receive path builds it from radio bytes."""
    return CRTPPacket(raw[0], raw[1:])


# --- Commander (port 3) and generic setpoints (port 7) ----------------------------------------


@pytest.mark.parametrize("protocol", [12, 8])
def test_commander_setpoints(codec, protocol):
    r = Recorder(protocol)
    c = Commander(r)
    c.send_setpoint(1.5, -2.25, 10.0, 42000)
    c.send_notify_setpoint_stop(250)
    c.send_stop_setpoint()
    c.send_velocity_world_setpoint(0.1, -0.2, 0.3, 15.0)
    c.send_zdistance_setpoint(1.0, 2.0, 3.0, 0.4)
    c.send_hover_setpoint(0.1, 0.2, 30.0, 0.5)
    c.send_position_setpoint(1.0, -2.0, 0.75, 90.0)
    c.send_setpoint_manual(1.0, 2.0, 3.0, 50.0, True)
    c.send_setpoint_manual(-4.0, 0.5, -3.0, 0.0, False)
    legacy = protocol <= 8
    # cflib negates the yaw rate for the legacy types; the wire value is what we compare.
    sign = -1.0 if legacy else 1.0
    expected = [
        # cflib sends -pitch on the wire.
        {"service": "commander", "kind": "rpyt", "roll_deg": 1.5, "pitch_deg": 2.25,
         "yawrate_dps": 10.0, "thrust": 42000},
        gs("notify_setpoints_stop", remain_valid_ms=250),
        gs("stop"),
        gs("velocity_world_legacy" if legacy else "velocity_world",
           vx_mps=0.1, vy_mps=-0.2, vz_mps=0.3, yawrate_dps=sign * 15.0),
        gs("z_distance_legacy" if legacy else "z_distance",
           roll_deg=1.0, pitch_deg=2.0, yawrate_dps=sign * 3.0, z_m=0.4),
        gs("hover_legacy" if legacy else "hover",
           vx_mps=0.1, vy_mps=0.2, yawrate_dps=sign * 30.0, z_m=0.5),
        gs("position", x_m=1.0, y_m=-2.0, z_m=0.75, yaw_deg=90.0),
        gs("manual", roll_deg=1.0, pitch_deg=-2.0, yawrate_dps=3.0,
           thrust=int(10001 + 0.5 * (60000 - 10001)), rate=True),
        gs("manual", roll_deg=-4.0, pitch_deg=-0.5, yawrate_dps=-3.0, thrust=10001, rate=False),
    ]
    check_uplink(codec, r.take(), expected)


def test_full_state_setpoint(codec):
    r = Recorder()
    c = Commander(r)
    quats = [[0, 0, 0.7071, 0.7071], [0.1, -0.2, 0.3, 0.927], [0.0, 0.0, 0.0, -1.0]]
    expected = []
    for i, q in enumerate(quats):
        pos = [1.25, -2.0, 0.5 + i]
        vel = [0.1, 0.0, -0.3]
        acc = [0.0, 0.0, 9.81]
        c.send_full_state_setpoint(pos, vel, acc, q, 10.0, -20.0, 30.0)
        mm = [int(v * 1000) for v in pos + vel + acc]
        expected.append(gs(
            "full_state",
            x_mm=mm[0], y_mm=mm[1], z_mm=mm[2],
            vx_mmps=mm[3], vy_mmps=mm[4], vz_mmps=mm[5],
            ax_mmps2=mm[6], ay_mmps2=mm[7], az_mmps2=mm[8],
            quat_compressed=int(compress_quaternion(q)),
            # cflib multiplies its rate arguments by 1000; the firmware reads mrad/s.
            rollrate_mradps=10000, pitchrate_mradps=-20000, yawrate_mradps=30000,
        ))
    check_uplink(codec, r.take(), expected)


# --- High-level commander (port 8) ------------------------------------------------------------


@pytest.mark.parametrize("protocol", [12, 9, 7])
def test_high_level_commander(codec, protocol):
    r = Recorder(protocol)
    h = HighLevelCommander(r)
    h.set_group_mask(3)
    h.takeoff(0.5, 2.0, group_mask=1, yaw=None)
    h.takeoff(1.0, 2.5, yaw=0.25)
    h.land(0.0, 3.0, yaw=1.0, group_mask=6)
    h.stop(group_mask=2)
    h.go_to(1.0, 2.0, 3.0, 0.5, 4.0, relative=True, linear=True, group_mask=4)
    h.spiral(3.14, 1.0, 0.5, 0.2, 5.0, sideways=True, clockwise=True, group_mask=1)
    h.start_trajectory(3, 1.5, relative_position=True, relative_yaw=True, reversed=True,
                       group_mask=8)
    h.define_trajectory(3, 128, 5)
    h.define_trajectory(7, 0, 31, type=HighLevelCommander.TRAJECTORY_TYPE_POLY4D_COMPRESSED)
    expected = [
        hl("set_group_mask", group_mask=3),
        hl("takeoff2", group_mask=1, height_m=0.5, yaw_rad=0.0, use_current_yaw=True,
           duration_s=2.0),
        hl("takeoff2", group_mask=0, height_m=1.0, yaw_rad=0.25, use_current_yaw=False,
           duration_s=2.5),
        hl("land2", group_mask=6, height_m=0.0, yaw_rad=1.0, use_current_yaw=False,
           duration_s=3.0),
        hl("stop", group_mask=2),
    ]
    if protocol >= 8:
        expected.append(hl("go_to2", group_mask=4, relative=True, linear=True, x_m=1.0,
                           y_m=2.0, z_m=3.0, yaw_rad=0.5, duration_s=4.0))
    else:
        expected.append(hl("go_to", group_mask=4, relative=True, x_m=1.0, y_m=2.0, z_m=3.0,
                           yaw_rad=0.5, duration_s=4.0))
    if protocol >= 8:  # cflib sends no spiral to older firmware
        expected.append(hl("spiral", group_mask=1, sideways=True, clockwise=True, phi_rad=3.14,
                           r0_m=1.0, rf_m=0.5, dz_m=0.2, duration_s=5.0))
    if protocol >= 10:
        expected.append(hl("start_trajectory2", group_mask=8, relative_position=True,
                           relative_yaw=True, reversed=True, trajectory_id=3, time_scale=1.5))
    else:
        expected.append(hl("start_trajectory", group_mask=8, relative=True, reversed=True,
                           trajectory_id=3, time_scale=1.5))
    expected += [
        hl("define_trajectory", trajectory_id=3, location="mem", trajectory_type="poly4d",
           offset=128, n_pieces=5),
        hl("define_trajectory", trajectory_id=7, location="mem",
           trajectory_type="poly4d_compressed", offset=0, n_pieces=31),
    ]
    check_uplink(codec, r.take(), expected)


# --- Localization (port 6), supervisor (port 9), platform (port 13) ---------------------------


@pytest.mark.parametrize("protocol", [12, 11])
def test_localization_and_emergency_stop(codec, protocol):
    r = Recorder(protocol)
    r.supervisor = Supervisor(r)
    loc = Localization(r)
    loc.send_extpos([1.0, -2.5, 0.25])
    loc.send_extpose([1.0, 2.0, 3.0], [0.0, 0.0, 0.38268343, 0.9238795])
    loc.send_short_lpp_packet(5, b"\x01\x02\xff")
    loc.send_lh_persist_data_packet([0, 1], [1])
    loc.send_emergency_stop()
    loc.send_emergency_stop_watchdog()
    expected = [
        {"service": "localization", "kind": "ext_position", "x_m": 1.0, "y_m": -2.5,
         "z_m": 0.25},
        {"service": "localization", "kind": "ext_pose", "x_m": 1.0, "y_m": 2.0, "z_m": 3.0,
         "qx": 0.0, "qy": 0.0, "qz": 0.38268343, "qw": 0.9238795},
        {"service": "localization", "kind": "lpp_short", "dest": 5, "data": "0102ff"},
        {"service": "localization", "kind": "lh_persist_data", "geo_mask": 3, "calib_mask": 2},
    ]
    if protocol >= 12:
        expected += [{"service": "supervisor", "kind": "emergency_stop"},
                     {"service": "supervisor", "kind": "emergency_stop_watchdog"}]
    else:
        expected += [{"service": "localization", "kind": "emergency_stop"},
                     {"service": "localization", "kind": "emergency_stop_watchdog"}]
    check_uplink(codec, r.take(), expected)


@pytest.mark.parametrize("protocol", [12, 11])
def test_arming_and_recovery(codec, protocol):
    r = Recorder(protocol)
    sup = Supervisor(r)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sup.send_arming_request(True)
        sup.send_arming_request(False)
        sup.send_crash_recovery_request()
    if protocol >= 12:
        service, recover = "supervisor", "recover"
    else:
        service, recover = "platform", "crash_recovery"
    expected = [
        {"service": service, "kind": "arm", "arm": True},
        {"service": service, "kind": "arm", "arm": False},
        {"service": service, "kind": recover},
    ]
    check_uplink(codec, r.take(), expected)


def test_supervisor_bitfield_request_and_reply(codec):
    r = Recorder(12)
    sup = Supervisor(r)
    sup._fetch_bitfield(timeout=0.01)
    check_uplink(codec, r.take(),
                 [{"service": "supervisor", "kind": "info_query", "info": "state_bitfield"}])
    # Our reply, read by cflib's supervisor callback.
    reply = codec.encode_one({"service": "supervisor", "kind": "state_bitfield",
                              "bitfield": 0b101_0000_0110})
    sup._supervisor_callback(packet(reply))
    assert sup._bitfield == 0b101_0000_0110


def test_platform_commands_and_version_handshake(codec):
    r = Recorder(12)
    ps = PlatformService(r)
    ps.set_continous_wave(True)
    ps.send_user_notification(True)
    check_uplink(codec, r.take(), [
        {"service": "platform", "kind": "continuous_wave", "enable": True},
        {"service": "platform", "kind": "user_notification", "success": True},
    ])
    # cflib's connect sequence: it reads our link-source reply, then asks for the protocol
    # version, then reads our version reply.
    source = codec.encode_one({"service": "link", "kind": "source_reply",
                               "data": b"Bitcraze Crazyflie".ljust(30, b"\0").hex()})
    ps._callback = lambda: None
    ps._crt_service_callback(packet(source))
    check_uplink(codec, r.take(),
                 [{"service": "platform", "kind": "protocol_version_query"}])
    version = codec.encode_one({"service": "platform", "kind": "protocol_version",
                                "protocol_version": 12, "short_form": False})
    ps._platform_callback(packet(version))
    assert ps.get_protocol_version() == 12


def test_link_source_and_echo(codec):
    r = Recorder()
    PlatformService(r).fetch_platform_informations = None
    pk = CRTPPacket()
    pk.set_header(15, 1)
    pk.data = (0,)
    r.send_packet(pk)
    pk = CRTPPacket()
    pk.set_header(15, 0)
    pk.data = b"ping"
    r.send_packet(pk)
    check_uplink(codec, r.take(), [
        {"service": "link", "kind": "source_request", "data": "00"},
        {"service": "link", "kind": "echo", "data": b"ping".hex()},
    ])


def test_headers_match_crtpstack(codec):
    """cflib's header byte for every port and channel: port << 4 | 0b11 << 2 | channel."""
    raws = []
    expected = []
    for port in (1, 14):  # unallocated ports: kept raw by our decoder
        for ch in range(4):
            pk = CRTPPacket()
            pk.set_header(port, ch)
            pk.data = b"\x42"
            raws.append(bytes([pk.header]) + bytes(pk.data))
            expected.append({"service": "raw", "port": port, "channel": ch, "payload": "42"})
    check_uplink(codec, raws, expected)


# --- TOCs (log and param, port 5 and 2, channel 0) --------------------------------------------


LOG_TOC = [
    ("stateEstimate", "x", "f32", 7),
    ("stateEstimate", "y", "f32", 7),
    ("stabilizer", "thrust", "u16", 2),
    ("pm", "vbat", "fp16", 8),
    ("radio", "rssi", "u8", 1),
    ("motor", "m1", "u32", 3),
    ("thesis", "err", "i8", 4),
    ("thesis", "dx", "i16", 5),
    ("thesis", "cnt", "i32", 6),
]

PARAM_TOC = [
    # group, name, our param type, cflib type byte
    ("pid_rate", "roll_kp", {"kind": "f32"}, 0x06),
    ("ctrl", "mode", {"kind": "u8"}, 0x08),
    ("ctrl", "count", {"kind": "u16", "read_only": True}, 0x49),
    ("deck", "bcLoco", {"kind": "u8", "read_only": True, "core": True}, 0x68),
    ("ring", "effect", {"kind": "u32", "extended": True}, 0x1A),
    ("loc", "offset", {"kind": "i16"}, 0x01),
    ("loc", "big", {"kind": "i64"}, 0x03),
    ("loc", "half", {"kind": "fp16"}, 0x05),
    ("loc", "precise", {"kind": "f64"}, 0x07),
]


class TocPeer:
    """The Crazyflie side of a TOC download, answering with our encoder."""

    def __init__(self, codec, service, entries, crc):
        self.codec = codec
        self.service = service
        self.entries = entries
        self.crc = crc

    def reply(self, request):
        msg = self.codec.decode_one(request, "up")["message"]
        assert msg["service"] == self.service
        if msg["kind"] == "toc_get_info_v2":
            info = {"service": self.service, "kind": "toc_get_info_v2_reply",
                    "count": len(self.entries), "crc": self.crc}
            if self.service == "log":
                info.update(max_blocks=16, max_ops=128)
            return self.codec.encode_one(info)
        assert msg["kind"] == "toc_get_item_v2", msg
        group, name, ty = self.entries[msg["id"]]
        item = {"service": self.service, "kind": "toc_get_item_v2_reply", "id": msg["id"],
                "group": group, "name": name}
        item["log_type" if self.service == "log" else "param_type"] = ty
        return self.codec.encode_one(item)


def run_toc_fetch(codec, port, service, element_class, entries, crc):
    """Drive cflib's TocFetcher against our encoded replies until it finishes."""
    r = Recorder(12)
    r.remove_port_callback = lambda port, cb: None
    toc = Toc()
    done = []
    fetcher = TocFetcher(r, element_class, port, toc, lambda: done.append(True), TocCache())
    peer = TocPeer(codec, service, entries, crc)
    fetcher.start()
    for _ in range(len(entries) + 2):
        sent = r.take()
        if not sent:
            break
        assert len(sent) == 1
        fetcher._new_packet_cb(packet(peer.reply(sent[0])))
    assert done, "cflib's TocFetcher did not finish"
    return toc, fetcher


def test_log_toc_download(codec):
    entries = [(g, n, t) for g, n, t, _ in LOG_TOC]
    toc, fetcher = run_toc_fetch(codec, 5, "log", LogTocElement, entries, 0xDEADBEEF)
    assert fetcher._crc == 0xDEADBEEF
    for ident, (group, name, _, code) in enumerate(LOG_TOC):
        el = toc.get_element(group, name)
        assert el.ident == ident
        assert el.ctype == LogTocElement.get_cstring_from_id(code)


def test_param_toc_download(codec):
    entries = [(g, n, t) for g, n, t, _ in PARAM_TOC]
    toc, fetcher = run_toc_fetch(codec, 2, "param", ParamTocElement, entries, 0x01234567)
    assert fetcher._crc == 0x01234567
    for ident, (group, name, ty, byte) in enumerate(PARAM_TOC):
        el = toc.get_element(group, name)
        assert el.ident == ident
        assert el.ctype == ParamTocElement.types[byte & 0x0F][0]
        assert el.access == (ParamTocElement.RO_ACCESS if ty.get("read_only")
                             else ParamTocElement.RW_ACCESS)
        assert el.is_extended() == bool(ty.get("extended"))


# --- Log blocks (port 5, channels 1 and 2) ----------------------------------------------------


def log_cf(codec):
    """A Crazyflie stand-in whose log TOC cflib downloaded from our encoder."""
    entries = [(g, n, t) for g, n, t, _ in LOG_TOC]
    toc, _ = run_toc_fetch(codec, 5, "log", LogTocElement, entries, 1)
    r = Recorder(12)
    r.log = type("LogStub", (), {})()
    r.log.toc = toc
    r.log.log_blocks = []
    r.link = object()
    return r


def test_log_block_lifecycle(codec):
    r = log_cf(codec)
    # 12 variables: more than fit in one create packet (9), so cflib appends.
    conf = LogConfig("big", 100)
    names = [f"{g}.{n}" for g, n, _, _ in LOG_TOC] + ["stateEstimate.x", "pm.vbat", "radio.rssi"]
    fetch = ["float", "float", "uint16_t", "FP16", "uint8_t", "uint32_t", "int8_t", "int16_t",
             "int32_t", "FP16", "uint16_t", "uint8_t"]
    for n, t in zip(names, fetch):
        conf.add_variable(n, t)
    conf.cf = r
    conf.id = 4
    conf.useV2 = True
    conf.create()
    conf._added = True
    conf.start()
    conf.stop()
    conf.delete()
    code = {"float": "f32", "uint16_t": "u16", "FP16": "fp16", "uint8_t": "u8",
            "uint32_t": "u32", "int8_t": "i8", "int16_t": "i16", "int32_t": "i32"}
    ids = [r.log.toc.get_element_id(n) for n in names]

    def var(i):
        # cflib puts the storage type (= fetch type here) in the high nibble.
        return {"source": "toc", "var_id": ids[i], "fetch_type": code[fetch[i]],
                "storage_type": code[fetch[i]]}

    expected = [
        # cflib appends the 10th variable's type byte before it finds that the id does not fit,
        # and sends it anyway: the firmware ignores the fragment, we keep it as `trailing`.
        {"service": "log", "kind": "create_block_v2", "block_id": 4,
         "variables": [var(i) for i in range(9)], "trailing": "88"},
        {"service": "log", "kind": "append_block_v2", "block_id": 4,
         "variables": [var(i) for i in range(9, 12)]},
        {"service": "log", "kind": "start_block", "block_id": 4, "period_ms": 100},
        {"service": "log", "kind": "stop_block", "block_id": 4},
        {"service": "log", "kind": "delete_block", "block_id": 4},
    ]
    check_uplink(codec, r.take(), expected)


def test_log_reset(codec):
    pk = CRTPPacket()
    pk.set_header(5, 1)
    pk.data = (5,)
    check_uplink(codec, [bytes([pk.header]) + bytes(pk.data)],
                 [{"service": "log", "kind": "reset"}])


def test_log_data_values_match_cflib_unpacking(codec):
    """A data packet as the firmware builds it: our typed decoding equals cflib's."""
    conf = LogConfig("all", 10)
    types = ["float", "uint16_t", "FP16", "uint8_t", "int8_t", "int16_t", "int32_t", "uint32_t"]
    for i, t in enumerate(types):
        conf.add_variable(f"g.v{i}", t)
    values = [1.25, 65535, -2.5, 200, -100, -30000, -2_000_000_000, 4_000_000_000]
    fmts = ["<f", "<H", "<e", "<B", "<b", "<h", "<i", "<I"]
    data = b"".join(struct.pack(f, v) for f, v in zip(fmts, values))
    raw = bytes([0x52, 7]) + (123456).to_bytes(3, "little") + data

    got = {}
    conf.data_received_cb.add_callback(lambda ts, d, c: got.update(ts=ts, data=d))
    conf.unpack_log_data(raw[5:], 123456)

    ours = codec.decode([raw], "down")[0]
    assert ours["message"]["block_id"] == 7
    assert ours["message"]["timestamp_ms"] == 123456
    args = [codec.exe, "crtp", "decode", "--json", "-d", "down", "--log-types",
            "f32,u16,fp16,u8,i8,i16,i32,u32", raw.hex()]
    import json
    import subprocess
    out = subprocess.run(args, capture_output=True, text=True, check=True)
    fields = json.loads(out.stdout)["fields"]
    typed = [f["value"] for f in fields if f["name"].startswith("value.")]
    assert typed == [got["data"][f"g.v{i}"] for i in range(len(types))]


# --- Params (port 2) --------------------------------------------------------------------------


class Queue:
    """Stands in for cflib's _ParamUpdater queue: forwards each packet to the recorder."""

    def __init__(self, recorder):
        self.recorder = recorder

    def put(self, pk):
        if pk is not None:
            self.recorder.send_packet(pk)


def param_object(codec):
    entries = [(g, n, t) for g, n, t, _ in PARAM_TOC]
    toc, _ = run_toc_fetch(codec, 2, "param", ParamTocElement, entries, 2)
    r = Recorder(12)
    p = object.__new__(Param)
    p.cf = r
    p.toc = toc
    p._useV2 = True
    p._initialized = threading.Event()
    p._initialized.set()
    p.values = {}
    p.param_update_callbacks = {}
    p.group_update_callbacks = {}
    p.all_update_callback = type("C", (), {"call": lambda *a: None})()
    updater = object.__new__(_ParamUpdater)
    updater.cf = r
    updater._useV2 = True
    updater.updated_callback = p._param_updated
    updater.request_queue = Queue(r)
    updater._lock_pattern = None
    updater.wait_lock = threading.Lock()
    p.param_updater = updater
    return p, r


def test_param_write_read_and_set_by_name(codec):
    p, r = param_object(codec)
    p.set_value("pid_rate.roll_kp", 250.5)
    p.set_value("ctrl.mode", 3)
    p.set_value("ring.effect", 4_000_000_000)
    p.set_value("loc.offset", -1234)
    p.set_value("loc.big", -(2**40))
    p.set_value("loc.half", 0.333)
    p.set_value("loc.precise", math.pi)
    p.param_updater.request_param_update(0)
    p.param_updater.request_param_update(8)
    p.set_value_raw("ctrl.mode", 0x08, 7)
    p.set_value_raw("pid_rate.roll_kp", 0x06, -1.5)

    def w(ident, fmt, value):
        return {"service": "param", "kind": "write", "id": ident,
                "value": struct.pack(fmt, value).hex()}

    expected = [
        w(0, "<f", 250.5), w(1, "<B", 3), w(4, "<L", 4_000_000_000), w(5, "<h", -1234),
        w(6, "<q", -(2**40)), w(7, "<e", 0.333), w(8, "<d", math.pi),
        {"service": "param", "kind": "read", "id": 0},
        {"service": "param", "kind": "read", "id": 8},
        {"service": "param", "kind": "set_by_name", "group": "ctrl", "name": "mode",
         "param_type": {"kind": "u8", "extended": False, "core": False, "read_only": False},
         "value": {"type": "u8", "value": 7}},
        {"service": "param", "kind": "set_by_name", "group": "pid_rate", "name": "roll_kp",
         "param_type": {"kind": "f32", "extended": False, "core": False, "read_only": False},
         "value": {"type": "f32", "value": -1.5}},
    ]
    check_uplink(codec, r.take(), expected)


def test_param_values_read_by_cflib(codec):
    """Our read replies and value-updated packets, parsed by cflib's param updater."""
    p, _ = param_object(codec)
    cases = [(0, "<f", 1.5, "pid_rate", "roll_kp"), (2, "<H", 512, "ctrl", "count"),
             (6, "<q", -(2**40), "loc", "big"), (8, "<d", math.e, "loc", "precise")]
    for ident, fmt, value, group, name in cases:
        reply = codec.encode_one({"service": "param", "kind": "read_reply", "id": ident,
                                  "status": "ok", "value": struct.pack(fmt, value).hex()})
        updater = p.param_updater
        updater._lock_pattern = reply[1:3]
        updater.wait_lock.acquire(blocking=False)
        updater._new_packet_cb(packet(reply))
        assert p.values[group][name] == str(value)
    updated = codec.encode_one({"service": "param", "kind": "value_updated", "id": 1,
                                "value": "09"})
    p.param_updater._new_packet_cb(packet(updated))
    assert p.values["ctrl"]["mode"] == "9"


def test_param_persistent_commands(codec):
    p, r = param_object(codec)
    for name in ("ctrl.mode", "pid_rate.roll_kp"):
        p.toc.get_element_by_complete_name(name).mark_persistent()
    p.persistent_store("ctrl.mode", lambda *a: None)
    p.persistent_clear("ctrl.mode", lambda *a: None)
    p.persistent_get_state("pid_rate.roll_kp", lambda *a: None)
    check_uplink(codec, r.take(), [
        {"service": "param", "kind": "persistent_store", "id": 1},
        {"service": "param", "kind": "persistent_clear", "id": 1},
        {"service": "param", "kind": "persistent_get_state", "id": 0},
    ])


# --- Console (port 0) -------------------------------------------------------------------------


def test_console_text_read_by_cflib(codec):
    from cflib.crazyflie.console import Console

    r = Recorder()
    console = Console(r)
    got = []
    console.receivedChar.add_callback(got.append)
    raw = codec.encode_one({"service": "console", "kind": "text",
                            "text": "SYS: Crazyflie 2.1 is up\n"})
    assert raw[0] >> 4 == 0
    console._incoming(packet(raw))
    assert "".join(got) == "SYS: Crazyflie 2.1 is up\n"


# --- Bad input through the CLI ----------------------------------------------------------------


@pytest.mark.parametrize("raw", [
    "7c07000080",                     # truncated position setpoint
    "7c07" + "00" * 30,               # too long
    "7c63",                           # unknown generic setpoint type
    "7c07" + "0000c07f" * 4,          # NaN position
    "3c" + "00" * 31,                 # more than 30 payload bytes
])
def test_invalid_packets_exit_2(codec, raw):
    code, err = codec.decode_error(bytes.fromhex(raw))
    assert code == 2
    assert err.startswith("crazyctl: invalid packet"), err
    assert len(err.strip().splitlines()) == 1


# --- Memory (port 4) --------------------------------------------------------------------------


def test_memory_read_write_requests(codec):
    from cflib.crazyflie.mem import _ReadRequest, _WriteRequest

    r = Recorder()
    mem = type("Mem", (), {"id": 3})()
    _ReadRequest(mem, 0x1000, 40, r).start()          # first chunk: 24 bytes
    data = bytes(range(30))
    _WriteRequest(mem, 0x20, data, r).start()          # first chunk: 24 bytes
    check_uplink(codec, r.take(), [
        {"service": "mem", "kind": "read", "mem_id": 3, "address": 0x1000, "len": 24},
        {"service": "mem", "kind": "write", "mem_id": 3, "address": 0x20,
         "data": data[:24].hex()},
    ])


def test_memory_info_read_by_cflib(codec):
    """cflib's memory discovery, answered by our encoder: count, then each memory's info."""
    from cflib.crazyflie.mem import Memory

    r = Recorder()
    m = Memory(r)
    m._getting_count = False
    m._fetch_id = 0
    count = codec.encode_one({"service": "mem", "kind": "get_nbr_reply", "count": 2})
    m._new_packet_cb(packet(count))
    check_uplink(codec, r.take(), [{"service": "mem", "kind": "get_info", "mem_id": 0}])
    info = codec.encode_one({"service": "mem", "kind": "get_info_reply", "mem_id": 0,
                             "mem_type": "trajectory", "size_bytes": 4096,
                             "serial": "0102030405060708"})
    m._new_packet_cb(packet(info))
    assert [(x.id, x.type, x.size) for x in m.mems] == [(0, 0x12, 4096)]
    check_uplink(codec, r.take(), [{"service": "mem", "kind": "get_info", "mem_id": 1}])
