//! The `sysid` binary on small CSVs written to a temporary directory: each step, then the
//! profile file they make, read back by `sysid check` and by the library as the sim's struct.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn sysid(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sysid"))
        .args(args)
        .output()
        .expect("run sysid")
}

fn ok(args: &[&str]) -> String {
    let out = sysid(args);
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "sysid {args:?}: {}\n{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn p(dir: &Path, name: &str) -> PathBuf {
    dir.join(name)
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

#[test]
fn every_step_then_a_profile_the_sim_accepts() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();

    // A small-angle swing (linear model exact enough) of period 2.4 s: 30 s at 50 Hz.
    let mut swing = String::from("# bifilar swing about x\nt_s,angle_rad\n");
    let w = 2.0 * std::f64::consts::PI / 2.4;
    for i in 0..1500 {
        let t = f64::from(i) * 0.02;
        writeln!(swing, "{t},{}", 0.05 * (-0.01 * t).exp() * (w * t).cos()).unwrap();
    }
    std::fs::write(p(d, "swing.csv"), swing).unwrap();
    let out = ok(&[
        "inertia",
        "--csv",
        s(&p(d, "swing.csv")),
        "--mass-kg",
        "0.0317",
        "--wire-separation-m",
        "0.0635",
        "--wire-length-m",
        "2.2225",
        "--out",
        s(&p(d, "ix.toml")),
    ]);
    // I = m g D² T² / (16 π² h) with T = 2π/ω_n, ω_n² = ω_d² + σ².
    let wn2 = w * w + 0.01 * 0.01;
    let expect = 0.0317 * 9.81 * 0.0635f64.powi(2) / (4.0 * 2.2225 * wn2);
    assert!(out.contains("inertia"), "{out}");
    let written = std::fs::read_to_string(p(d, "ix.toml")).unwrap();
    let i: f64 = written
        .lines()
        .find_map(|l| l.strip_prefix("inertia_kg_m2 = "))
        .unwrap()
        .parse()
        .unwrap();
    assert!((i / expect - 1.0).abs() < 1e-3, "{i:e} vs {expect:e}");

    // A thrust stand with exact K_t = 2e-8, K_d from eq 6.4 at table 6.1's constants.
    let mut stand = String::from(
        "command,vbat_v,omega1_rad_s,omega2_rad_s,omega3_rad_s,omega4_rad_s,thrust_n,current_a\n",
    );
    for (k, w) in [800.0, 1200.0, 1600.0, 2000.0, 2400.0].iter().enumerate() {
        let kd = 1.7e-10;
        let rk = 1.1 * 1466.1;
        let uv = rk * (kd * w * w + 0.0182 / 1466.1) + w / 1466.1;
        let v = 3.7 + 0.1 * k as f64;
        let cmd = uv / v * 65536.0;
        let wobble = [1.0, 0.999, 1.001, 1.0];
        let ws: Vec<f64> = wobble.iter().map(|f| w * f).collect();
        let thrust: f64 = ws.iter().map(|w| 2e-8 * w * w).sum::<f64>() + 1e-4 * (k as f64 - 2.0);
        writeln!(
            stand,
            "{cmd},{v},{},{},{},{},{thrust},0.5",
            ws[0], ws[1], ws[2], ws[3]
        )
        .unwrap();
    }
    std::fs::write(p(d, "stand.csv"), stand).unwrap();
    let out = ok(&[
        "thrust",
        "--csv",
        s(&p(d, "stand.csv")),
        "--out",
        s(&p(d, "thrust.toml")),
    ]);
    assert!(out.contains("K_t = 2.0"), "{out}");

    // A motor step, τ = 50 ms, with its command.
    let mut step = String::from("t_s,omega_rad_s,command\n");
    for i in 0..400 {
        let t = f64::from(i) * 0.001;
        let (c, w) = if t < 0.1 {
            (8000, 500.0)
        } else {
            (60000, 500.0 + 1800.0 * (1.0 - (-(t - 0.1) / 0.05).exp()))
        };
        writeln!(step, "{t},{w},{c}").unwrap();
    }
    std::fs::write(p(d, "step.csv"), step).unwrap();
    let out = ok(&[
        "motor",
        "--csv",
        s(&p(d, "step.csv")),
        "--out",
        s(&p(d, "motor.toml")),
    ]);
    assert!(out.contains("tau = 0.05000"), "{out}");

    let out = ok(&[
        "profile",
        "--base",
        "thesis-380mah",
        "--name",
        "lab-cf7",
        "--inertia-x",
        s(&p(d, "ix.toml")),
        "--thrust",
        s(&p(d, "thrust.toml")),
        "--motor",
        s(&p(d, "motor.toml")),
        "--out",
        s(&p(d, "lab.toml")),
    ]);
    assert!(out.contains("base thesis-380mah"), "{out}");
    let out = ok(&["check", s(&p(d, "lab.toml"))]);
    assert!(out.contains("\"lab-cf7\""), "{out}");
    let file =
        sysid::profile::ProfileFile::load(&std::fs::read_to_string(p(d, "lab.toml")).unwrap())
            .unwrap();
    let prof = file.to_sim().unwrap();
    assert!((prof.inertia_kg_m2.x / expect - 1.0).abs() < 1e-3);
    assert_eq!(
        prof.inertia_kg_m2.y,
        sim::params::THESIS_380MAH.inertia_kg_m2.y
    );
    assert!((prof.rotor.thrust_coeff_n_per_rad2_s2 / 2e-8 - 1.0).abs() < 1e-3);
    assert!((prof.rotor.drag_coeff_nm_per_rad2_s2 / 1.7e-10 - 1.0).abs() < 1e-3);
    assert_eq!(file.identified.base.as_deref(), Some("thesis-380mah"));
}

#[test]
fn bad_input_exits_2_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("bad.csv");
    std::fs::write(&csv, "t_s,omega_rad_s\n0,1\nzero,2\n").unwrap();
    let out = sysid(&["motor", "--csv", s(&csv), "--step-at-s", "0"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("line 3") && err.contains("zero"), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    let out = sysid(&["check", s(&dir.path().join("missing.toml"))]);
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn lqr_writes_a_gain_file_radiod_and_crazyctl_read() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // A profile file from `sysid profile`, designed for by path.
    ok(&[
        "profile",
        "--base",
        "thesis-380mah",
        "--out",
        s(&p(d, "p.toml")),
    ]);
    let out = ok(&[
        "lqr",
        "--profile",
        s(&p(d, "p.toml")),
        "--out",
        s(&p(d, "gains.toml")),
        "--json",
        s(&p(d, "design.json")),
    ]);
    assert!(out.contains("closed loop: slowest decay -"), "{out}");
    let text = std::fs::read_to_string(p(d, "gains.toml")).unwrap();
    let f: sysid::lqr::GainFile = toml::from_str(&text).unwrap();
    let k = f.to_matrix().expect("4 rows of 12 in k_s and k_i");
    // The same design through the library.
    let profile =
        sysid::profile::ProfileFile::load(&std::fs::read_to_string(p(d, "p.toml")).unwrap())
            .unwrap()
            .to_sim()
            .unwrap();
    let op = sysid::lqr::OperatingPoint::for_profile(&profile);
    let model = sysid::lqr::linearise(&profile, &op).unwrap();
    let w = sysid::lqr::weights_from_text(sysid::lqr::DEFAULT_Q, sysid::lqr::DEFAULT_R).unwrap();
    assert_eq!(k, sysid::lqr::design(&model, &w).unwrap().gain);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p(d, "design.json")).unwrap()).unwrap();
    assert_eq!(json["k"].as_array().unwrap().len(), 4);
    assert_eq!(json["a"].as_array().unwrap().len(), 16);

    // Bad weights and an unreachable integrator: status 2, one line naming the culprit.
    for (q, what) in [
        ("x=1,bogus=1", "bogus"),
        ("x=1,y=1,z=1,psi=1,int_theta=1", "int_theta"),
    ] {
        let out = sysid(&["lqr", "--profile", "thesis-240mah", "--q", q]);
        assert_eq!(out.status.code(), Some(2));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(what) && err.lines().count() == 1, "{err}");
    }
    let out = sysid(&["lqr", "--profile", s(&p(d, "missing.toml"))]);
    assert_eq!(out.status.code(), Some(2));
}
