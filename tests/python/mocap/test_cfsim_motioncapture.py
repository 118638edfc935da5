"""Real-peer test: libmotioncapture's Python bindings (`motioncapture` on PyPI) read the
simulated fleet's poses from `cfsim --natnet/--vrpn`.

cfsim streams every vehicle's mocap pose (the world's mocap model: true pose, noise,
latency, dropouts) as rigid bodies cf1..cfN in the z-up convention (x forward, y left, z up).
The vehicles sit on the floor on cfsim's grid (spacing 0.5 m; vehicle i at NED
(row * 0.5, col * 0.5, 0) with two columns for three vehicles), which in z up is
(row * 0.5, -col * 0.5, 0), level, yaw 0.

As in test_motioncapture_peer.py, libmotioncapture's calls block without a timeout, so the
client runs in a child Python process under a hard timeout, and everything is on 127.0.0.1.
NatNet is unicast (cfsim sends frames to <client ip>:<data port from SERVERINFO>, where
libmotioncapture binds its data socket).
"""

import pytest

pytest.importorskip("motioncapture", reason="pip install -r tests/requirements.txt")
from peers import (  # noqa: E402
    LoggedProcess,
    free_port,
    free_port_pair,
    free_udp_base,
    run_motioncapture,
)

COUNT = 3
SPACING_M = 0.5
COLUMNS = 2  # ceil(sqrt(COUNT)): the world's grid
# cfsim's mocap noise is 0.5 mm and 0.2 deg sigma: 1 cm and 0.05 rad are far outside it.
POS_TOL_M = 0.01
READY_TIMEOUT_S = 30


def expected_zup(i):
    row, col = divmod(i, COLUMNS)
    return (row * SPACING_M, -col * SPACING_M, 0.0)


def start_cfsim(exe, args):
    return LoggedProcess(
        [exe, "--count", COUNT, "--spacing", SPACING_M, "--base-port", free_udp_base(COUNT),
         *args],
        "cfsim: ready",
        READY_TIMEOUT_S,
        "cfsim",
    )


def run_client(kind, cfg, sim):
    return run_motioncapture(kind, cfg, sim, want=COUNT, seconds=15, min_frames=20)


def check_fleet(result):
    seen = result["bodies"]
    assert set(seen) == {f"cf{i + 1}" for i in range(COUNT)}, seen
    assert result["frames"] >= 20, result
    for i in range(COUNT):
        got = seen[f"cf{i + 1}"]
        assert got["pos"] == pytest.approx(expected_zup(i), abs=POS_TOL_M), (i, got)
        # Level, yaw 0: the identity rotation (q and -q are the same).
        w = abs(got["quat"][3])
        assert w == pytest.approx(1.0, abs=1e-3), (i, got)


def test_natnet(cfsim_exe):
    cmd, data = free_port_pair()
    sim = start_cfsim(cfsim_exe, ["--natnet", f"127.0.0.1:{cmd}", "--natnet-data-port", str(data)])
    try:
        result = run_client(
            "optitrack",
            {"hostname": "127.0.0.1", "port_command": str(cmd), "interface_ip": "127.0.0.1"},
            sim,
        )
        check_fleet(result)
        assert "cfsim: natnet client 127.0.0.1" in sim.log()
        # The real client's own packets (NAT_CONNECT, NAT_REQUEST_MODELDEF) all decoded.
        assert "bad command" not in sim.log(), sim.log()
    finally:
        sim.stop()


@pytest.mark.parametrize(
    "style,prefix,log_line",
    [
        ("udp-then-tcp-callback", "", "cfsim: vrpn: called back"),
        ("tcp-only", "tcp://", "cfsim: vrpn: accepted"),
    ],
)
def test_vrpn(cfsim_exe, style, prefix, log_line):
    port = free_port()
    sim = start_cfsim(cfsim_exe, ["--vrpn", f"127.0.0.1:{port}"])
    try:
        result = run_client("vrpn", {"hostname": f"{prefix}127.0.0.1:{port}"}, sim)
        check_fleet(result)
        assert log_line in sim.log(), f"{style}: connection style not used\n{sim.log()}"
        assert "cookie ok" in sim.log(), sim.log()
    finally:
        sim.stop()
