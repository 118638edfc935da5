//! `radiod --sim N --profile FILE`: a profile file (what `sysid profile` writes) stands in for a
//! built-in name, and a bad one stops radiod with the file's path and the field.
#![cfg(feature = "sim")]

use sim::params::THESIS_380MAH;
use sim::profile_file::ProfileFile;
use std::process::{Command, Output};

fn radiod(args: &[&str], dir: &std::path::Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_radiod"))
        .args(args)
        .env_remove("RADIOD_LOG")
        .current_dir(dir)
        .output()
        .expect("radiod runs")
}

#[test]
fn a_profile_file_is_the_profile_it_holds_and_a_bad_one_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let text = ProfileFile::from_sim(&THESIS_380MAH, "lab")
        .unwrap()
        .to_toml()
        .unwrap();
    std::fs::write(dir.path().join("lab.toml"), &text).unwrap();

    // The embedded config's takeoff is trimmed for the profile's hover: the file gives the
    // same config as the built-in profile it was written from, and not the default's.
    let config = |profile: &str| {
        let out = radiod(
            &["--sim", "2", "--profile", profile, "--print-config"],
            dir.path(),
        );
        assert!(out.status.success(), "{out:?}");
        String::from_utf8(out.stdout).unwrap()
    };
    let from_file = config("lab.toml");
    assert_eq!(from_file, config("thesis-380mah"));
    assert_ne!(from_file, config("thesis-240mah"));
    // `--sim-profile` is the same flag under the name the simulator's other flags share.
    let out = radiod(
        &["--sim", "2", "--sim-profile", "lab.toml", "--print-config"],
        dir.path(),
    );
    assert!(out.status.success(), "{out:?}");
    assert_eq!(String::from_utf8(out.stdout).unwrap(), from_file);

    // A value of the wrong type: exit 2, the path and the field on stderr.
    let broken = text.replace("capacity_mah = 380.0", "capacity_mah = \"big\"");
    assert_ne!(broken, text);
    std::fs::write(dir.path().join("bad.toml"), broken).unwrap();
    let out = radiod(
        &["--sim", "1", "--profile", "bad.toml", "--print-config"],
        dir.path(),
    );
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("profile file bad.toml") && err.contains("field power.capacity_mah"),
        "{err}"
    );

    // A file the sim refuses (a negative mass): the field, from the sim's own validation.
    let heavy = text.replace("mass_kg = 0.0317", "mass_kg = -0.0317");
    assert_ne!(heavy, text);
    std::fs::write(dir.path().join("neg.toml"), heavy).unwrap();
    let out = radiod(
        &["--sim", "1", "--profile", "neg.toml", "--print-config"],
        dir.path(),
    );
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("neg.toml") && err.contains("mass_kg"), "{err}");
}
