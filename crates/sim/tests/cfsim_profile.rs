//! `cfsim --profile FILE`: a profile file flies, a bad one stops cfsim before it binds a socket
//! with the file's path and the field.

use sim::params::THESIS_380MAH;
use sim::profile_file::ProfileFile;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

fn cfsim() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cfsim"))
}

#[test]
fn a_profile_file_flies_and_a_bad_one_names_its_path_and_field() {
    let dir = tempfile_dir();
    let good = dir.join("lab.toml");
    let text = ProfileFile::from_sim(&THESIS_380MAH, "lab")
        .unwrap()
        .to_toml()
        .unwrap();
    std::fs::write(&good, &text).unwrap();

    // Port 0: the OS picks one, so parallel runs do not collide.
    let mut child = cfsim()
        .args(["--profile", good.to_str().unwrap(), "--base-port", "0"])
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let mut seen = Vec::new();
    for line in lines.by_ref() {
        let line = line.unwrap();
        seen.push(line.clone());
        if line == "cfsim: ready" || seen.len() > 50 {
            break;
        }
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let profile_line = seen
        .iter()
        .find(|l| l.starts_with("cfsim: profile "))
        .unwrap_or_else(|| panic!("{seen:?}"));
    // The file's mass (the 380 mAh vehicle), and its hover.
    assert!(
        profile_line.contains(&format!("{} kg", THESIS_380MAH.mass_kg)),
        "{profile_line}"
    );
    assert!(seen.iter().any(|l| l == "cfsim: ready"), "{seen:?}");

    // A bad value: the path and the field, and no socket.
    let bad = dir.join("bad.toml");
    let broken: String = text
        .lines()
        .map(|l| {
            if l.starts_with("inertia_kg_m2 =") {
                "inertia_kg_m2 = \"heavy\"".to_owned()
            } else {
                l.to_owned()
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    assert_ne!(broken, text.trim_end());
    std::fs::write(&bad, broken).unwrap();
    let out = cfsim()
        .args(["--profile", bad.to_str().unwrap(), "--base-port", "0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("profile file {}", bad.display()))
            && err.contains("field rotor.inertia_kg_m2"),
        "{err}"
    );

    // Neither a name nor a file.
    let out = cfsim().args(["--profile", "cf3"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("thesis-240mah") && err.contains("cf3"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A fresh directory under the target's temp dir (sim has no tempfile dependency).
fn tempfile_dir() -> std::path::PathBuf {
    let d = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("cfsim-profile-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}
