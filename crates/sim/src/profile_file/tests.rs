use super::*;
use crate::params::{CF2X, THESIS_240MAH, THESIS_380MAH};

fn good() -> String {
    ProfileFile::from_sim(&THESIS_380MAH, "lab")
        .unwrap()
        .to_toml()
        .unwrap()
}

/// `text` with the first `key = …` line's value replaced (or the line dropped for `None`).
fn set(text: &str, key: &str, value: Option<&str>) -> String {
    let mut done = false;
    let mut out = String::new();
    for l in text.lines() {
        if !done && l.trim_start().starts_with(&format!("{key} =")) {
            done = true;
            if let Some(v) = value {
                out += &format!("{key} = {v}\n");
            }
        } else {
            out += l;
            out.push('\n');
        }
    }
    assert!(done, "no {key} in\n{text}");
    out
}

fn parse_field(text: &str) -> (Option<String>, usize) {
    match ProfileFile::load(text).unwrap_err() {
        ProfileFileError::Parse { field, line, .. } => (field, line),
        e => panic!("not a parse error: {e:?}"),
    }
}

#[test]
fn a_built_in_profile_survives_the_file() {
    let back = ProfileFile::load(&good()).unwrap().to_sim().unwrap();
    assert_eq!(
        back,
        Profile {
            name: PROFILE_NAME,
            ..THESIS_380MAH
        }
    );
    assert!(matches!(
        ProfileFile::from_sim(&CF2X, "x"),
        Err(ProfileFileError::NotDcMotor(_))
    ));
}

#[test]
fn parse_errors_name_the_field_and_line() {
    let text = good();
    let line_of = |needle: &str| text.lines().position(|l| l.contains(needle)).unwrap() + 1;

    // A mistyped value: the key on the line, qualified by its table.
    let bad = set(&text, "thrust_coeff_n_per_rad2_s2", Some("\"strong\""));
    let (field, line) = parse_field(&bad);
    assert_eq!(
        field.as_deref(),
        Some("rotor.thrust_coeff_n_per_rad2_s2"),
        "{bad}"
    );
    assert_eq!(line, line_of("thrust_coeff_n_per_rad2_s2"));

    // An unknown key (a typo), named by the message.
    let (field, _) = parse_field(&text.replace("winding_resistance_ohm =", "winding_ohm ="));
    assert_eq!(field.as_deref(), Some("motor.winding_ohm"));

    // A missing key at the top level.
    let (field, _) = parse_field(&set(&text, "mass_kg", None));
    assert_eq!(field.as_deref(), Some("mass_kg"));

    // A mistyped value in a tagged table (reported at its header by the parser).
    let (field, _) = parse_field(&set(&text, "capacity_mah", Some("\"big\"")));
    assert_eq!(field.as_deref(), Some("power.capacity_mah"));
    let (field, _) = parse_field(&set(&text, "kv_rad_per_v_s", Some("true")));
    assert_eq!(field.as_deref(), Some("motor.kv_rad_per_v_s"));

    // Not TOML at all: a position, maybe no field.
    assert!(matches!(
        ProfileFile::load("mass_kg = = 1").unwrap_err(),
        ProfileFileError::Parse { line: 1, .. }
    ));

    // The message says where.
    let e = ProfileFile::load(&bad).unwrap_err().to_string();
    assert!(
        e.starts_with("field rotor.thrust_coeff_n_per_rad2_s2, line "),
        "{e}"
    );
}

#[test]
fn a_number_the_sim_refuses_names_its_field() {
    let bad = set(&good(), "mass_kg", Some("-1.0"));
    let e = ProfileFile::load(&bad).unwrap_err();
    assert!(
        matches!(
            e,
            ProfileFileError::Invalid(InvalidProfile {
                field: "mass_kg",
                ..
            })
        ),
        "{e:?}"
    );
}

#[test]
fn the_argument_is_a_name_first_then_a_file() {
    // A built-in name never reads a file.
    let p = profile_from_arg("thesis-240mah", |_| -> Result<String, String> {
        panic!("no file for a built-in name")
    })
    .unwrap();
    assert_eq!(p, THESIS_240MAH);

    // A path is read through the caller's reader.
    let text = good();
    let p = profile_from_arg("lab/cf7.toml", |path| -> Result<String, String> {
        assert_eq!(path, Path::new("lab/cf7.toml"));
        Ok(text.clone())
    })
    .unwrap();
    assert_eq!(p.mass_kg, THESIS_380MAH.mass_kg);
    assert_eq!(p.name, PROFILE_NAME);

    // Neither: both reasons, the known names among them.
    let e = profile_from_arg("cf3", |_| Err("no such file")).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("thesis-240mah") && msg.contains("cf3: no such file"),
        "{msg}"
    );

    // A bad file: its path and the field.
    let bad = set(&text, "capacity_mah", Some("0.0"));
    let e =
        profile_from_arg("p.toml", |_| -> Result<String, String> { Ok(bad.clone()) }).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.starts_with("profile file p.toml: ") && msg.contains("power.capacity_mah"),
        "{msg}"
    );
}

#[test]
fn the_aero_terms_survive_the_file_and_are_absent_for_the_thesis_profiles() {
    use crate::params::CF2_REALISTIC;
    let text = ProfileFile::from_sim(&CF2_REALISTIC, "real")
        .unwrap()
        .to_toml()
        .unwrap();
    assert!(text.contains("[aero]"), "{text}");
    let back = ProfileFile::load(&text).unwrap().to_sim().unwrap();
    assert_eq!(
        back,
        Profile {
            name: PROFILE_NAME,
            ..CF2_REALISTIC
        }
    );
    // A thesis profile writes no [aero] table, and a file without one is the thesis model.
    assert!(!good().contains("aero"), "{}", good());
    assert_eq!(
        ProfileFile::load(&good()).unwrap().to_sim().unwrap().aero,
        None
    );
}

#[test]
fn a_partial_aero_table_turns_on_only_what_it_names() {
    let text = good() + "\n[aero]\nground_effect_rotor_radius_m = 0.023\n";
    // `identified` may follow in `good()`; appending a table at the end is valid TOML either way.
    let p = ProfileFile::load(&text).unwrap().to_sim().unwrap();
    let a = p.aero.unwrap();
    assert_eq!(a.rotor_drag, None);
    assert_eq!(a.motor_variation, None);
    let g = a.ground_effect.unwrap();
    assert_eq!(g.rotor_radius_m, 0.023);
    assert_eq!(
        g.min_height_over_radius,
        DEFAULT_GROUND_EFFECT_MIN_HEIGHT_OVER_RADIUS
    );
    let text = good() + "\n[aero]\nthrust_coeff_rel_std = 0.03\n";
    let m = ProfileFile::load(&text)
        .unwrap()
        .to_sim()
        .unwrap()
        .aero
        .unwrap();
    let v = m.motor_variation.unwrap();
    assert_eq!(
        (v.thrust_coeff_rel_std, v.time_constant_rel_std),
        (0.03, 0.0)
    );
}

#[test]
fn bad_aero_values_are_refused_by_field() {
    let invalid = |extra: &str| match ProfileFile::load(&(good() + "\n[aero]\n" + extra)) {
        Err(ProfileFileError::Invalid(e)) => e.field,
        other => panic!("{extra}: {other:?}"),
    };
    // Drag that pushes along the motion.
    let drag = "rotor_drag_x_kg_per_rad = 1e-7\nrotor_drag_y_kg_per_rad = -1e-7\nrotor_drag_z_kg_per_rad = -1e-7\n";
    assert_eq!(invalid(drag), "aero.rotor_drag_x_kg_per_rad");
    // Drag on one axis only: all three or none.
    assert_eq!(
        invalid("rotor_drag_z_kg_per_rad = -1e-7\n"),
        "aero.rotor_drag_x_kg_per_rad"
    );
    assert_eq!(
        invalid("ground_effect_min_height_over_radius = 0.5\n"),
        "aero.ground_effect_rotor_radius_m"
    );
    assert_eq!(
        invalid("ground_effect_rotor_radius_m = -0.02\n"),
        "aero.ground_effect_rotor_radius_m"
    );
    assert_eq!(
        invalid("time_constant_rel_std = 0.9\n"),
        "aero.time_constant_rel_std"
    );
    let e = ProfileFile::load(&(good() + "\n[aero]\nrotor_drag_x_kg_per_rad = 1e-7\nrotor_drag_y_kg_per_rad = -1e-7\nrotor_drag_z_kg_per_rad = -1e-7\n"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("aero.rotor_drag_x_kg_per_rad") && e.contains("<= 0"),
        "{e}"
    );
    // A typo is a parse error naming the key.
    let (field, _) = parse_field(&(good() + "\n[aero]\nground_efect_rotor_radius_m = 0.02\n"));
    assert_eq!(field.as_deref(), Some("aero.ground_efect_rotor_radius_m"));
}

#[test]
fn the_profile_argument_names_the_realistic_profile() {
    // What `cfsim --profile` and `radiod --profile` do with their argument.
    let p = profile_from_arg("cf2-realistic", |_| Err::<String, _>("no file read")).unwrap();
    assert_eq!(p, crate::params::CF2_REALISTIC);
}
