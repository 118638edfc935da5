//! The profile file: a vehicle's parameters as TOML, in the form of [`Profile`]. `sysid
//! profile` writes one from bench recordings (`docs/sysid.md`); `cfsim --profile FILE` and
//! `radiod --profile FILE` fly it.
//!
//! [`ProfileFile::load`] parses and checks a file (unknown keys refused, every number through
//! [`Profile::validate`]); a parse error carries its line, column and, where the text shows
//! it, the field (`rotor.thrust_coeff_n_per_rad2_s2`). [`profile_from_arg`] is what the
//! binaries' `--profile` does with its argument: a built-in name, else a file, read by the
//! caller (this crate does no IO).
//!
//! An optional `[aero]` table ([`AeroFile`]) carries the terms beyond the thesis model (rotor
//! drag, ground effect, motor spread; `cf2-realistic`'s); a file without it is the thesis model,
//! and `sysid profile` identifies none of them (it copies its base profile's, if any).

use crate::math::Vec3;
use crate::params::{
    AeroParams, CommandLimits, DcMotorParams, Geometry, GroundEffectParams, InvalidProfile,
    LipoParams, MotorModel, MotorVariationParams, PowerSource, Profile, RotorDragParams,
    RotorParams, UnknownProfile,
};
use serde::{Deserialize, Serialize};
use std::path::Path;
use thiserror::Error;

/// The name every profile converted from a file carries in the sim (the sim's profile names are
/// static); the file's own name stays in [`ProfileFile::name`].
pub const PROFILE_NAME: &str = "sysid";

/// The largest profile file the binaries read (a real one is under 2 kB).
pub const MAX_FILE_BYTES: u64 = 1 << 20;

/// Why a profile file cannot be read as a vehicle.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ProfileFileError {
    /// Not TOML, or not this schema: a missing, unknown or mistyped key.
    #[error("{}line {line}, column {column}: {message}", field.as_deref().map(|f| format!("field {f}, ")).unwrap_or_default())]
    Parse {
        /// The field, `table.key`, where the error or its text names one.
        field: Option<String>,
        line: usize,
        column: usize,
        message: String,
    },
    /// Well-formed, but a number the sim refuses (`field` names it).
    #[error("the sim refuses this profile: {0}")]
    Invalid(#[from] InvalidProfile),
    /// [`ProfileFile::from_sim`] of a profile whose motor the file form cannot hold.
    #[error("profile {0:?} has no DC motor model; the file holds the thesis's DC motor")]
    NotDcMotor(String),
    #[error("encoding the profile: {0}")]
    Encode(String),
}

/// A value with its standard error.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Estimate {
    pub value: f64,
    pub standard_error: f64,
}

/// How J_r follows from the measured τ.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RotorInertiaRule {
    /// J_r = τ/(R_m·K_v·K_Q), drag neglected (thesis §6.4.4, table 6.2a).
    Thesis,
    /// The J_r with which the sim's DC motor reproduces the recorded step's τ.
    #[default]
    Step,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InertiaFile {
    pub xx_kg_m2: f64,
    pub yy_kg_m2: f64,
    pub zz_kg_m2: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeometryFile {
    pub hub_offset_x_m: f64,
    pub hub_offset_y_m: f64,
    pub hub_offset_z_m: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RotorFile {
    pub thrust_coeff_n_per_rad2_s2: f64,
    pub drag_coeff_nm_per_rad2_s2: f64,
    pub inertia_kg_m2: f64,
}

/// The motor model; only the thesis's DC motor (§3.3.2) so far.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "snake_case", deny_unknown_fields)]
pub enum MotorFile {
    Dc {
        kv_rad_per_v_s: f64,
        kq_a_per_nm: f64,
        winding_resistance_ohm: f64,
        no_load_current_a: f64,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandsFile {
    pub min_to_spin: u16,
    pub min: u16,
    pub full_scale: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum PowerFile {
    Bench {
        voltage_v: f64,
    },
    Lipo {
        capacity_mah: f64,
        internal_resistance_ohm: f64,
    },
}

/// The terms beyond the thesis model ([`AeroParams`]), all optional: a file without an
/// `[aero]` table, or a part left out of it, is the thesis model there. Rotor drag needs all
/// three K_aero entries, ground effect its radius (the lowest z/R defaults to 0.5), the motor
/// spread either σ (the other defaults to 0).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AeroFile {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotor_drag_x_kg_per_rad: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotor_drag_y_kg_per_rad: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotor_drag_z_kg_per_rad: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground_effect_rotor_radius_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground_effect_min_height_over_radius: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub thrust_coeff_rel_std: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_constant_rel_std: Option<f64>,
}

/// The default lowest z/R of ground effect in a file that gives only the radius.
pub const DEFAULT_GROUND_EFFECT_MIN_HEIGHT_OVER_RADIUS: f64 = 0.5;

/// A file field that needs another one beside it.
fn incomplete(field: &'static str, expected: &'static str) -> InvalidProfile {
    InvalidProfile {
        field,
        value: f64::NAN,
        expected,
    }
}

impl AeroFile {
    fn from_sim(a: &AeroParams) -> AeroFile {
        let d = a.rotor_drag.map(|d| d.k_aero_kg_per_rad);
        AeroFile {
            rotor_drag_x_kg_per_rad: d.map(|k| k.x),
            rotor_drag_y_kg_per_rad: d.map(|k| k.y),
            rotor_drag_z_kg_per_rad: d.map(|k| k.z),
            ground_effect_rotor_radius_m: a.ground_effect.map(|g| g.rotor_radius_m),
            ground_effect_min_height_over_radius: a.ground_effect.map(|g| g.min_height_over_radius),
            thrust_coeff_rel_std: a.motor_variation.map(|m| m.thrust_coeff_rel_std),
            time_constant_rel_std: a.motor_variation.map(|m| m.time_constant_rel_std),
        }
    }

    fn to_sim(self) -> Result<AeroParams, InvalidProfile> {
        let rotor_drag = match (
            self.rotor_drag_x_kg_per_rad,
            self.rotor_drag_y_kg_per_rad,
            self.rotor_drag_z_kg_per_rad,
        ) {
            (None, None, None) => None,
            (Some(x), Some(y), Some(z)) => Some(RotorDragParams {
                k_aero_kg_per_rad: Vec3::new(x, y, z),
            }),
            _ => {
                return Err(incomplete(
                    "aero.rotor_drag_x_kg_per_rad",
                    "rotor drag needs all of rotor_drag_x/y/z_kg_per_rad",
                ))
            }
        };
        let ground_effect = match (
            self.ground_effect_rotor_radius_m,
            self.ground_effect_min_height_over_radius,
        ) {
            (None, None) => None,
            (Some(rotor_radius_m), h) => Some(GroundEffectParams {
                rotor_radius_m,
                min_height_over_radius: h.unwrap_or(DEFAULT_GROUND_EFFECT_MIN_HEIGHT_OVER_RADIUS),
            }),
            (None, Some(_)) => {
                return Err(incomplete(
                    "aero.ground_effect_rotor_radius_m",
                    "ground effect needs ground_effect_rotor_radius_m",
                ))
            }
        };
        let motor_variation = match (self.thrust_coeff_rel_std, self.time_constant_rel_std) {
            (None, None) => None,
            (k, t) => Some(MotorVariationParams {
                thrust_coeff_rel_std: k.unwrap_or(0.0),
                time_constant_rel_std: t.unwrap_or(0.0),
            }),
        };
        let a = AeroParams {
            rotor_drag,
            ground_effect,
            motor_variation,
        };
        a.validate()?;
        Ok(a)
    }
}

/// What was identified, with standard errors: a record for the reader; the sim uses only the
/// values above it.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Identified {
    pub inertia_xx_kg_m2: Option<Estimate>,
    pub inertia_yy_kg_m2: Option<Estimate>,
    pub inertia_zz_kg_m2: Option<Estimate>,
    pub thrust_coeff_n_per_rad2_s2: Option<Estimate>,
    pub drag_coeff_nm_per_rad2_s2: Option<Estimate>,
    pub motor_time_constant_s: Option<Estimate>,
    pub rotor_inertia_rule: Option<RotorInertiaRule>,
    /// The base profile the rest came from.
    pub base: Option<String>,
}

/// A profile file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProfileFile {
    pub name: String,
    pub mass_kg: f64,
    pub inertia: InertiaFile,
    pub geometry: GeometryFile,
    pub rotor: RotorFile,
    pub motor: MotorFile,
    pub commands: CommandsFile,
    pub power: PowerFile,
    /// Absent for the thesis model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aero: Option<AeroFile>,
    #[serde(default)]
    pub identified: Identified,
}

impl ProfileFile {
    /// Parses and checks a profile file (its numbers through the sim's validation).
    pub fn load(text: &str) -> Result<ProfileFile, ProfileFileError> {
        let f: ProfileFile = toml::from_str(text).map_err(|e| parse_error(text, &e))?;
        f.to_sim()?;
        Ok(f)
    }

    pub fn to_toml(&self) -> Result<String, ProfileFileError> {
        toml::to_string(self).map_err(|e| ProfileFileError::Encode(e.to_string()))
    }

    /// A built-in sim profile as a file (DC-motor profiles only).
    pub fn from_sim(p: &Profile, name: &str) -> Result<ProfileFile, ProfileFileError> {
        let MotorModel::DcMotor(m) = p.motor else {
            return Err(ProfileFileError::NotDcMotor(p.name.to_owned()));
        };
        Ok(ProfileFile {
            name: name.to_owned(),
            mass_kg: p.mass_kg,
            inertia: InertiaFile {
                xx_kg_m2: p.inertia_kg_m2.x,
                yy_kg_m2: p.inertia_kg_m2.y,
                zz_kg_m2: p.inertia_kg_m2.z,
            },
            geometry: GeometryFile {
                hub_offset_x_m: p.geometry.hub_offset_x_m,
                hub_offset_y_m: p.geometry.hub_offset_y_m,
                hub_offset_z_m: p.geometry.hub_offset_z_m,
            },
            rotor: RotorFile {
                thrust_coeff_n_per_rad2_s2: p.rotor.thrust_coeff_n_per_rad2_s2,
                drag_coeff_nm_per_rad2_s2: p.rotor.drag_coeff_nm_per_rad2_s2,
                inertia_kg_m2: p.rotor.inertia_kg_m2,
            },
            motor: MotorFile::Dc {
                kv_rad_per_v_s: m.kv_rad_per_v_s,
                kq_a_per_nm: m.kq_a_per_nm,
                winding_resistance_ohm: m.winding_resistance_ohm,
                no_load_current_a: m.no_load_current_a,
            },
            commands: CommandsFile {
                min_to_spin: p.commands.min_to_spin,
                min: p.commands.min,
                full_scale: p.commands.full_scale,
            },
            power: match p.power {
                PowerSource::Bench { voltage_v } => PowerFile::Bench { voltage_v },
                PowerSource::Lipo(l) => PowerFile::Lipo {
                    capacity_mah: l.capacity_mah,
                    internal_resistance_ohm: l.internal_resistance_ohm,
                },
            },
            aero: p.aero.as_ref().map(AeroFile::from_sim),
            identified: Identified::default(),
        })
    }

    /// The sim's parameter struct, named [`PROFILE_NAME`], checked by `Profile::validate`.
    pub fn to_sim(&self) -> Result<Profile, InvalidProfile> {
        let MotorFile::Dc {
            kv_rad_per_v_s,
            kq_a_per_nm,
            winding_resistance_ohm,
            no_load_current_a,
        } = self.motor;
        let p = Profile {
            name: PROFILE_NAME,
            mass_kg: self.mass_kg,
            inertia_kg_m2: Vec3::new(
                self.inertia.xx_kg_m2,
                self.inertia.yy_kg_m2,
                self.inertia.zz_kg_m2,
            ),
            geometry: Geometry {
                hub_offset_x_m: self.geometry.hub_offset_x_m,
                hub_offset_y_m: self.geometry.hub_offset_y_m,
                hub_offset_z_m: self.geometry.hub_offset_z_m,
            },
            rotor: RotorParams {
                thrust_coeff_n_per_rad2_s2: self.rotor.thrust_coeff_n_per_rad2_s2,
                drag_coeff_nm_per_rad2_s2: self.rotor.drag_coeff_nm_per_rad2_s2,
                inertia_kg_m2: self.rotor.inertia_kg_m2,
            },
            motor: MotorModel::DcMotor(DcMotorParams {
                kv_rad_per_v_s,
                kq_a_per_nm,
                winding_resistance_ohm,
                no_load_current_a,
            }),
            commands: CommandLimits {
                min_to_spin: self.commands.min_to_spin,
                min: self.commands.min,
                full_scale: self.commands.full_scale,
            },
            power: match self.power {
                PowerFile::Bench { voltage_v } => PowerSource::Bench { voltage_v },
                PowerFile::Lipo {
                    capacity_mah,
                    internal_resistance_ohm,
                } => PowerSource::Lipo(LipoParams {
                    capacity_mah,
                    internal_resistance_ohm,
                }),
            },
            aero: self.aero.map(AeroFile::to_sim).transpose()?,
        };
        p.validate()?;
        Ok(p)
    }
}

/// The line and column (1-based) of a byte offset.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let before = text.get(..offset).unwrap_or(text);
    let line = before.matches('\n').count() + 1;
    let column = before
        .rfind('\n')
        .map_or(before.len(), |i| before.len() - i - 1)
        + 1;
    (line, column)
}

/// The table a byte offset is in: the last `[header]` line at or before it.
fn table_at(text: &str, offset: usize) -> Option<String> {
    let before = text.get(..offset.min(text.len()))?;
    let end = before.len() + text.get(before.len()..)?.find('\n').unwrap_or(0);
    text.get(..end)?
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('[') && !l.starts_with("[["))
        .and_then(|l| l.strip_prefix('['))
        .and_then(|l| l.split(']').next())
        .map(|t| t.trim().to_owned())
}

/// A serde/TOML error with its position and, where it can be told, the field.
fn parse_error(text: &str, e: &toml::de::Error) -> ProfileFileError {
    let message = e.message().trim().to_owned();
    let offset = e.span().map_or(0, |s| s.start);
    let (line, column) = line_column(text, offset);
    let table = table_at(text, offset);
    let qualify = |key: &str| match &table {
        Some(t) if !key.contains('.') => format!("{t}.{key}"),
        _ => key.to_owned(),
    };
    // "missing field `x`" / "unknown field `x`, expected …": the message names it.
    let named = ["missing field `", "unknown field `", "duplicate field `"]
        .iter()
        .find_map(|p| message.split_once(p))
        .and_then(|(_, rest)| rest.split('`').next())
        .map(qualify);
    // Otherwise the key on the line the span starts on (`key = value`).
    let on_line = || {
        let l = text.lines().nth(line - 1)?.trim();
        if l.starts_with('[') || l.starts_with('#') {
            return None;
        }
        let (key, _) = l.split_once('=')?;
        let key = key.trim().trim_matches('"');
        (!key.is_empty()).then(|| qualify(key))
    };
    // A tagged table (`[motor]`, `[power]`) is read whole before its fields, so a mistyped
    // value there is reported at the table's header: find the key whose value the message
    // quotes (`invalid type: string "big", expected f64`).
    let in_table = || {
        let quoted = message.strip_prefix("invalid type: ")?;
        let value = quoted
            .split_once(' ')?
            .1
            .split(", expected")
            .next()?
            .trim()
            .trim_matches('`');
        let t = table.as_deref()?;
        let mut inside = false;
        for l in text.lines().map(str::trim) {
            if l.starts_with('[') {
                inside = l.trim_start_matches('[').split(']').next().map(str::trim) == Some(t);
                continue;
            }
            if let (true, Some((k, v))) = (inside, l.split_once('=')) {
                if v.trim() == value {
                    return Some(qualify(k.trim()));
                }
            }
        }
        None
    };
    ProfileFileError::Parse {
        field: named.or_else(on_line).or_else(in_table).or(table.clone()),
        line,
        column,
        message,
    }
}

/// What `--profile ARG` names: a built-in profile, or a profile file.
#[derive(Debug, Error)]
pub enum ProfileArgError {
    /// Not a built-in name, and no file could be read there.
    #[error("{unknown}; and {path}: {reason}")]
    Unknown {
        unknown: UnknownProfile,
        path: String,
        reason: String,
    },
    /// A file that is not a valid profile.
    #[error("profile file {path}: {error}")]
    File {
        path: String,
        error: ProfileFileError,
    },
}

/// A built-in profile by name, else the profile file at `arg`, whose text `read` returns (the
/// binaries read it, at most [`MAX_FILE_BYTES`]). A name is looked up first, so a file
/// named like a built-in profile needs a path (`./thesis-240mah`).
pub fn profile_from_arg<E: std::fmt::Display>(
    arg: &str,
    read: impl FnOnce(&Path) -> Result<String, E>,
) -> Result<Profile, ProfileArgError> {
    let unknown = match Profile::by_name(arg) {
        Ok(p) => return Ok(p),
        Err(e) => e,
    };
    let text = read(Path::new(arg)).map_err(|e| ProfileArgError::Unknown {
        unknown,
        path: arg.to_owned(),
        reason: e.to_string(),
    })?;
    let file = |error| ProfileArgError::File {
        path: arg.to_owned(),
        error,
    };
    let f = ProfileFile::load(&text).map_err(file)?;
    f.to_sim().map_err(|e| file(e.into()))
}

#[cfg(test)]
mod tests;
