"""`sysid lqr` against python-control: the same A, B, Q, R give the same K.

The sysid binary writes the augmented system it solved (the hover model with its integrator
states), its weights and its gain with every digit (`--json`); python-control's `lqr` is run on
the matrices read back, and the gains must agree to 1e-9 relative to the largest entry.

`control.lqr` is asked for its SLICOT backend (slycot: sb02md, the Schur method with
balancing). Its SciPy backend (`solve_continuous_are`) is less accurate on these badly scaled
matrices (B ~ 1e-4, R ~ 1e-8): on the second case below its X leaves a relative Riccati
residual of 1.4e-10 against sysid's 2.5e-17, and its K differs from both sysid's and SLICOT's
by 1.7e-9; one Newton step on SciPy's X brings it to 1e-16 of sysid's. SLICOT agrees with
sysid to about 5e-12. The firmware's 4x24 form
is checked against the same K with its columns put in place, and the gain file against the
JSON.
"""

import json
import os
import subprocess
import tomllib
from pathlib import Path

import control
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]

# The SGSF's state columns; integrators sit at 12 + the state's column.
STATES = ["u", "v", "w", "p", "q", "r", "x", "y", "z", "phi", "theta", "psi"]


def _sysid():
    path = os.environ.get("SYSID_BIN")
    if path:
        return path
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    subprocess.run(
        ["cargo", "build", "-q", "-p", "sysid", "--bin", "sysid"], cwd=ROOT, check=True
    )
    return str(target / "debug" / "sysid")


@pytest.fixture(scope="module")
def sysid():
    exe = _sysid()
    assert Path(exe).exists(), exe
    return exe


def run_lqr(sysid, tmp_path, *args):
    out = tmp_path / "gains.toml"
    js = tmp_path / "design.json"
    r = subprocess.run(
        [sysid, "lqr", *args, "--out", str(out), "--json", str(js)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    with open(js) as f:
        report = json.load(f)
    with open(out, "rb") as f:
        gains = tomllib.load(f)
    return report, gains


def check_against_python_control(report, gains):
    a = np.array(report["a"])
    b = np.array(report["b"])
    q = np.array(report["q"])
    r = np.array(report["r"])
    k_ours = np.array(report["k"])
    n = len(report["states"])
    assert a.shape == (n, n) and b.shape == (n, 4) and k_ours.shape == (4, n)

    k_pc, x_pc, e_pc = control.lqr(a, b, q, r, method="slycot")
    k_pc = np.asarray(k_pc)
    scale = np.abs(k_pc).max()
    err = np.abs(k_ours - k_pc).max() / scale
    assert err <= 1e-9, f"max |K - K_python-control| / max |K| = {err:.3e}"
    x_ours = np.array(report["x"])
    x_err = np.abs(x_ours - np.asarray(x_pc)).max() / np.abs(x_pc).max()
    assert x_err <= 1e-9, f"X differs by {x_err:.3e}"
    # Both closed loops strictly stable, with the same poles.
    assert np.all(np.real(e_pc) < 0)
    ours = np.array([complex(re, im) for re, im in report["closed_loop_eigenvalues"]])
    assert np.allclose(np.sort_complex(ours), np.sort_complex(np.asarray(e_pc)), rtol=1e-7, atol=1e-9)

    # The firmware's 4x24: K's state columns, then each integrator at 12 + its state.
    k_sgsf = np.zeros((4, 24))
    k_sgsf[:, :12] = k_pc[:, :12]
    for j, name in enumerate(report["states"][12:]):
        assert name.startswith("int_")
        k_sgsf[:, 12 + STATES.index(name[4:])] = k_pc[:, 12 + j]
    file_k = np.hstack([np.array(gains["k_s"]), np.array(gains["k_i"])])
    assert file_k.shape == (4, 24)
    # The file zeroes the rounding noise below 1e-12 of the largest entry.
    assert np.abs(file_k - k_sgsf).max() / scale <= 1e-9
    assert np.array_equal(file_k, np.array(report["k_sgsf"]))
    return err


def test_default_design_on_the_thesis_profile_matches_python_control(sysid, tmp_path):
    report, gains = run_lqr(sysid, tmp_path, "--profile", "thesis-240mah")
    assert report["states"][12:] == ["int_x", "int_y", "int_z", "int_psi"]
    check_against_python_control(report, gains)


def test_other_weights_profile_and_voltage_match_python_control(sysid, tmp_path):
    # A heavier vehicle at another voltage without compensation, other weights, fewer
    # integrators: nothing here is the default.
    report, gains = run_lqr(
        sysid,
        tmp_path,
        "--profile",
        "thesis-380mah",
        "--battery-v",
        "3.95",
        "--compensation",
        "none",
        "--q",
        "u=1,v=2,w=3,p=0.1,q=0.2,r=0.05,x=40,y=30,z=200,phi=5,theta=4,psi=2,int_z=50",
        "--r",
        "u_t=2e-8,u_a=5e-9,u_e=7e-9,u_r=3e-8",
    )
    assert report["states"][12:] == ["int_z"]
    check_against_python_control(report, gains)


def test_the_drag_aware_design_on_cf2_realistic_matches_python_control(sysid, tmp_path):
    # cf2-realistic's rotor drag is a damping on u, v, w in A (0.26 /s sideways, 0.29 /s
    # vertically at hover); the rest of the model is thesis-240mah's.
    report, gains = run_lqr(sysid, tmp_path, "--profile", "cf2-realistic")
    drag = report["hover"]["drag_per_s"]
    a_s = np.array(report["a_s"])
    assert np.allclose(np.diag(a_s)[:3], drag, rtol=0, atol=0)
    assert abs(drag[0] + 0.2583) < 1e-4 and drag[0] == drag[1]
    assert abs(drag[2] + 0.2901) < 1e-4
    check_against_python_control(report, gains)


def test_a_profile_file_matches_python_control(sysid, tmp_path):
    # A profile file as `sysid profile` writes it, from the cf2x-free thesis base with a
    # bench supply.
    prof = tmp_path / "p.toml"
    r = subprocess.run(
        [sysid, "profile", "--base", "thesis-none", "--name", "bench", "--out", str(prof)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    report, gains = run_lqr(sysid, tmp_path, "--profile", str(prof))
    assert report["operating_point"]["battery_v"] == 3.7
    check_against_python_control(report, gains)


def test_an_integrator_the_inputs_cannot_reach_is_refused(sysid, tmp_path):
    r = subprocess.run(
        [sysid, "lqr", "--profile", "thesis-240mah", "--q", "x=1,y=1,z=1,psi=1,int_phi=1"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2, r.stdout + r.stderr
    assert "int_phi" in r.stderr
