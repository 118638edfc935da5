"""A real Zenoh peer against a federated ``radiod --sim 2`` (docs/federation.md): the Python
``eclipse-zenoh`` package reads the host's liveliness tokens and subscribes to its state keys,
decoding each sample with the client's own stubs (``radiod.v1.CfState``), and stops a vehicle
through the host's emergency-stop queryable with a stub-built ``radiod.v1.EmergencyStopRequest``;
it leases and commands a vehicle, and reads a parameter, through the command queryable. Over
TLS (a CA and certificates made with the ``openssl`` commands of docs/federation.md), a peer
with a certificate of the lab's CA decodes the states, and one without is refused."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, cast

import pytest

from radiod_client.testing import RadiodProcess, find_radiod, free_port, spawn_radiod
from radiod_client.v1 import (
    common_pb2,
    flight_pb2,
    forward_pb2,
    lease_pb2,
    params_pb2,
    telemetry_pb2,
)

if TYPE_CHECKING:
    # The module as mypy sees it (eclipse-zenoh ships its stubs); at run time it comes from
    # importorskip below, which mypy types as a plain module.
    import zenoh as zenoh_t

zenoh = pytest.importorskip(
    "zenoh", reason="skipped: the eclipse-zenoh package is not installed (scripts/bootstrap.sh)"
)

LAB = "pytest"


@pytest.fixture(scope="module")
def host() -> Iterator[tuple[RadiodProcess, str]]:
    if find_radiod() is None:
        pytest.skip(
            "radiod is not built (cargo build -p radiod --bin radiod, or set RADIOD_BIN)"
        )
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = ["--federation-host", "ground-a", "--federation-lab", LAB]
    args += ["--federation-listen", endpoint, "--sim-threads", "1"]
    with spawn_radiod(sim=2, record=False, extra_args=args) as daemon:
        yield daemon, endpoint


def session(endpoint: str) -> zenoh_t.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return cast("zenoh_t.Session", zenoh.open(conf))


def test_a_zenoh_peer_decodes_the_hosts_states_with_the_stubs(
    host: tuple[RadiodProcess, str],
) -> None:
    daemon, endpoint = host
    seen: dict[str, telemetry_pb2.CfState] = {}
    publishers: set[str] = set()
    lock = threading.Lock()

    def on_state(sample: zenoh_t.Sample) -> None:
        state = telemetry_pb2.CfState.FromString(sample.payload.to_bytes())
        key = str(sample.key_expr)
        assert key == f"radiod/{LAB}/cf/{state.cf}/state"
        with lock:
            seen[state.cf] = state
            if sample.attachment is not None:
                publishers.add(sample.attachment.to_string())

    with session(endpoint) as s:
        sub = s.declare_subscriber(f"radiod/{LAB}/cf/*/state", on_state)
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            with lock:
                ready = [
                    n for n, st in seen.items() if st.state == common_pb2.FLIGHT_STATE_READY
                ]
            if sorted(ready) == ["cf1", "cf2"]:
                break
            time.sleep(0.1)
        sub.undeclare()  # type: ignore[no-untyped-call]  # eclipse-zenoh 1.10's stub has no types here
        with lock:
            assert sorted(seen) == ["cf1", "cf2"], (seen, daemon.log())
            assert all(st.state == common_pb2.FLIGHT_STATE_READY for st in seen.values()), seen
            assert publishers == {"ground-a"}
            # A state is the telemetry API's: the simulated vehicle sits on the floor, z up.
            z = seen["cf1"].pose.position.z
            assert abs(z) < 0.2, seen["cf1"]

        tokens = sorted(str(r.ok.key_expr) for r in s.liveliness().get(f"radiod/{LAB}/host/**") if r.ok)
        assert tokens == [
            f"radiod/{LAB}/host/ground-a",
            f"radiod/{LAB}/host/ground-a/cf/cf1",
            f"radiod/{LAB}/host/ground-a/cf/cf2",
            # It publishes its simulated mocap's room, a room of its own: sim-<host>.
            f"radiod/{LAB}/host/ground-a/mocap/sim-ground-a",
            f"radiod/{LAB}/host/ground-a/radio/sim0",
        ], tokens


def test_a_zenoh_peer_stops_a_vehicle_through_the_estop_queryable(
    host: tuple[RadiodProcess, str],
) -> None:
    """Runs after the test above (same host): cf1 and cf2 are READY."""
    daemon, endpoint = host
    selector = f"radiod/{LAB}/estop/*?from=pytest-peer"
    request = flight_pb2.EmergencyStopRequest(
        target=common_pb2.Target(names=common_pb2.CfNames(names=["cf2", "cf9"])),
        reason="a Python zenoh peer",
    )
    with session(endpoint) as s:
        replies = list(s.get(selector, payload=request.SerializeToString(), timeout=10.0))
        oks = [r.ok for r in replies if r.ok is not None]
        assert [str(o.key_expr) for o in oks] == [f"radiod/{LAB}/estop/ground-a"], replies
        answer = flight_pb2.EmergencyStopResponse.FromString(oks[0].payload.to_bytes())
        # The host stops its own part of the target; cf9 is nobody's here.
        assert list(answer.names) == ["cf2"], answer
        assert list(answer.unreachable) == [], answer

        # Bytes that are not a request get an error reply, and nothing stops.
        bad = list(s.get(selector, payload=b"\xff\xff\xff", timeout=10.0))
        errs = [r.err for r in bad if r.err is not None]
        assert len(errs) == 1 and not [r for r in bad if r.ok is not None], bad
        assert "EmergencyStopRequest" in errs[0].payload.to_string(), errs[0].payload.to_string()

        # The states the host publishes show it: cf2 stopped, cf1 as it was.
        states: dict[str, int] = {}
        lock = threading.Lock()

        def on_state(sample: zenoh_t.Sample) -> None:
            state = telemetry_pb2.CfState.FromString(sample.payload.to_bytes())
            with lock:
                states[state.cf] = state.state

        sub = s.declare_subscriber(f"radiod/{LAB}/cf/*/state", on_state)
        want = {"cf1": common_pb2.FLIGHT_STATE_READY, "cf2": common_pb2.FLIGHT_STATE_EMERGENCY}
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with lock:
                if states == want:
                    break
            time.sleep(0.1)
        sub.undeclare()  # type: ignore[no-untyped-call]  # as above
        with lock:
            assert states == want, (states, daemon.log())
    # The host's log names who asked (colour codes aside).
    log = re.sub(r"\x1b\[[0-9;]*m", "", daemon.log())
    lines = log.splitlines()
    assert any("emergency stop" in ln and "from=pytest-peer" in ln for ln in lines), log


def test_a_zenoh_peer_sends_commands_through_the_command_queryable(
    host: tuple[RadiodProcess, str],
) -> None:
    """A lease and commands as forwarded commands (docs/federation.md, "Commands and leases
    across hosts"): the payloads are the gRPC requests, the replies the responses or a
    ``radiod.v1.ForwardError``. Runs after the tests above: cf1 is READY."""
    daemon, endpoint = host
    cmd = f"radiod/{LAB}/cmd/ground-a"
    cf1 = common_pb2.Target(names=common_pb2.CfNames(names=["cf1"]))

    def ask(s: zenoh_t.Session, method: str, payload: bytes) -> zenoh_t.Reply:
        replies = list(s.get(f"{cmd}/{method}?from=pytest-peer", payload=payload, timeout=10.0))
        assert len(replies) == 1, replies
        return replies[0]

    with session(endpoint) as s:
        acquire = lease_pb2.AcquireLeaseRequest(target=cf1, holder="pytest-peer")
        r = ask(s, "Lease/AcquireLease", acquire.SerializeToString())
        assert r.ok is not None, r.err.payload.to_bytes() if r.err else r
        lease = lease_pb2.AcquireLeaseResponse.FromString(r.ok.payload.to_bytes()).lease
        assert list(lease.names) == ["cf1"] and lease.holder == "pytest-peer", lease

        # The owner checks the lease: a wrong one is PERMISSION_DENIED, as a ForwardError.
        takeoff = flight_pb2.TakeoffRequest(target=cf1, lease_id="not-a-lease")
        r = ask(s, "Flight/Takeoff", takeoff.SerializeToString())
        assert r.err is not None, r
        err = forward_pb2.ForwardError.FromString(r.err.payload.to_bytes())
        assert err.code == 7 and err.host == "ground-a", err
        assert "not-a-lease" in err.message, err

        # A second acquire is refused (FAILED_PRECONDITION) naming the holder.
        r = ask(s, "Lease/AcquireLease", acquire.SerializeToString())
        assert r.err is not None, r
        err = forward_pb2.ForwardError.FromString(r.err.payload.to_bytes())
        assert err.code == 9 and "pytest-peer" in err.message, err

        # A parameter read is forwarded like any unary command: the firmware's default.
        get = params_pb2.GetParamRequest(cf="cf1", name="hlCommander.vtoff")
        r = ask(s, "Params/GetParam", get.SerializeToString())
        assert r.ok is not None, r.err.payload.to_bytes() if r.err else r
        got = params_pb2.GetParamResponse.FromString(r.ok.payload.to_bytes())
        assert got.type == params_pb2.PARAM_TYPE_FLOAT, got
        assert abs(got.value.real - 0.5) < 1e-6, got

        release = lease_pb2.ReleaseLeaseRequest(lease_id=lease.lease_id)
        r = ask(s, "Lease/ReleaseLease", release.SerializeToString())
        assert r.ok is not None, r
        ended = lease_pb2.ReleaseLeaseResponse.FromString(r.ok.payload.to_bytes()).lease
        assert ended.end_reason == lease_pb2.LEASE_END_REASON_RELEASED, (ended, daemon.log())


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_pki(d: Path) -> None:
    """The lab's CA and two certificates it signs (``ground-t`` for the host, ``peer`` for the
    Python peer), by docs/federation.md's commands ("Making the lab's certificates")."""
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    ca = ["-subj", "/CN=pytest federation CA", "-keyout", "lab-ca.key", "-out", "lab-ca.pem"]
    ca += ["-addext", "basicConstraints=critical,CA:TRUE"]
    ca += ["-addext", "keyUsage=critical,keyCertSign,cRLSign"]
    openssl("req", "-x509", *ec, "-days", "2", *ca, cwd=d)
    for name in ["ground-t", "peer"]:
        (d / f"{name}.ext").write_text(
            "subjectAltName = DNS:localhost, IP:127.0.0.1\n"
            "extendedKeyUsage = serverAuth, clientAuth\n"
            "basicConstraints = critical, CA:FALSE\n"
        )
        out = ["-keyout", f"{name}.key", "-out", f"{name}.csr"]
        openssl("req", *ec, "-subj", f"/CN={name}", *out, cwd=d)
        sign = ["-CA", "lab-ca.pem", "-CAkey", "lab-ca.key", "-CAcreateserial", "-days", "2"]
        sign += ["-extfile", f"{name}.ext", "-out", f"{name}.pem"]
        openssl("x509", "-req", "-in", f"{name}.csr", *sign, cwd=d)


@pytest.fixture(scope="module")
def tls_host(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[RadiodProcess, str, Path]]:
    if find_radiod() is None:
        pytest.skip(
            "radiod is not built (cargo build -p radiod --bin radiod, or set RADIOD_BIN)"
        )
    if shutil.which("openssl") is None:
        pytest.skip("skipped: the openssl command is not installed (scripts/bootstrap.sh)")
    d = tmp_path_factory.mktemp("pki")
    make_pki(d)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    args = ["--federation-host", "ground-t", "--federation-lab", LAB]
    args += ["--federation-listen", endpoint, "--sim-threads", "1"]
    args += ["--federation-tls-ca", str(d / "lab-ca.pem")]
    args += ["--federation-tls-cert", str(d / "ground-t.pem")]
    args += ["--federation-tls-key", str(d / "ground-t.key")]
    with spawn_radiod(sim=1, record=False, extra_args=args) as daemon:
        yield daemon, endpoint, d


def tls_session(endpoint: str, d: Path, *, certificate: bool) -> zenoh_t.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    tls = "transport/link/tls"
    conf.insert_json5(f"{tls}/root_ca_certificate", json.dumps(str(d / "lab-ca.pem")))
    if certificate:
        conf.insert_json5(f"{tls}/enable_mtls", "true")
        conf.insert_json5(f"{tls}/connect_certificate", json.dumps(str(d / "peer.pem")))
        conf.insert_json5(f"{tls}/connect_private_key", json.dumps(str(d / "peer.key")))
    return cast("zenoh_t.Session", zenoh.open(conf))


def test_a_zenoh_peer_with_the_labs_certificate_decodes_states_over_tls(
    tls_host: tuple[RadiodProcess, str, Path],
) -> None:
    daemon, endpoint, d = tls_host
    seen: list[telemetry_pb2.CfState] = []
    got = threading.Event()

    def on_state(sample: zenoh_t.Sample) -> None:
        seen.append(telemetry_pb2.CfState.FromString(sample.payload.to_bytes()))
        got.set()

    with tls_session(endpoint, d, certificate=True) as s:
        sub = s.declare_subscriber(f"radiod/{LAB}/cf/*/state", on_state)
        assert got.wait(60), daemon.log()
        sub.undeclare()  # type: ignore[no-untyped-call]  # as above
    assert seen[0].cf == "cf1", seen[0]
    assert "federation: mutual TLS" in daemon.log(), daemon.log()


def test_a_zenoh_peer_without_a_certificate_is_refused(
    tls_host: tuple[RadiodProcess, str, Path],
) -> None:
    """The host requires a certificate of the lab's CA (tls_client_auth, on by default): a
    client that trusts the CA but presents none cannot open its session (a client's one
    connection attempt fails), and the host logs the refused handshake."""
    daemon, endpoint, d = tls_host
    with pytest.raises(zenoh.ZError), tls_session(endpoint, d, certificate=False):
        pass
    deadline = time.monotonic() + 10
    while "zenoh_link_tls" not in daemon.log() and time.monotonic() < deadline:
        time.sleep(0.1)
    log = re.sub(r"\x1b\[[0-9;]*m", "", daemon.log())
    assert any("WARN zenoh_link_tls" in ln for ln in log.splitlines()), log
