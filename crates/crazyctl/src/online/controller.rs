//! `controller show|pid|sgsf|select|thrust`: the thesis controllers on port 10.

use std::path::PathBuf;

use clap::{Args, Subcommand, ValueEnum};
use radiod_api::v1 as pb;
use serde_json::json;

use super::{leased_change, names, print_json, print_text, render, rpc, Conn, LeaseArgs};
use crate::CliError;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum Kind {
    Bypass,
    Pid,
    Sgsf,
}

impl From<Kind> for pb::ControllerType {
    fn from(k: Kind) -> Self {
        match k {
            Kind::Bypass => pb::ControllerType::Bypass,
            Kind::Pid => pb::ControllerType::Pid,
            Kind::Sgsf => pb::ControllerType::Sgsf,
        }
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum Loop {
    X,
    Y,
    Z,
    Roll,
    Pitch,
    Yaw,
    RollRate,
    PitchRate,
    YawRate,
}

impl From<Loop> for pb::PidLoop {
    fn from(l: Loop) -> Self {
        match l {
            Loop::X => pb::PidLoop::X,
            Loop::Y => pb::PidLoop::Y,
            Loop::Z => pb::PidLoop::Z,
            Loop::Roll => pb::PidLoop::Roll,
            Loop::Pitch => pb::PidLoop::Pitch,
            Loop::Yaw => pb::PidLoop::Yaw,
            Loop::RollRate => pb::PidLoop::RollRate,
            Loop::PitchRate => pb::PidLoop::PitchRate,
            Loop::YawRate => pb::PidLoop::YawRate,
        }
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum OnOff {
    On,
    Off,
}

#[derive(Debug, Subcommand)]
pub(crate) enum ControllerCommand {
    /// Which controller each Crazyflie runs (a fresh port-10 query; with `--json`, one object
    /// per Crazyflie and line).
    Show {
        /// Crazyflies: names, `@GROUP` or `all`.
        #[arg(value_name = "TARGET", required = true, num_args = 1..)]
        target: Vec<String>,
    },
    /// Write one PID loop's gains (firmware units, see controller.proto).
    Pid(PidArgs),
    /// Write the 4x24 SGSF matrix from a file of 96 numbers (row-major; spaces, commas or
    /// newlines between them).
    Sgsf(SgsfArgs),
    /// Switch the active controller (bumpless).
    Select {
        /// The controller.
        #[arg(value_enum)]
        kind: Kind,
        /// Crazyflies: names, `@GROUP` or `all`.
        #[arg(required = true, num_args = 1..)]
        target: Vec<String>,
        #[command(flatten)]
        lease: LeaseArgs,
    },
    /// Turn the thrust controller on or off.
    Thrust {
        #[arg(value_enum)]
        state: OnOff,
        /// Crazyflies: names, `@GROUP` or `all`.
        #[arg(required = true, num_args = 1..)]
        target: Vec<String>,
        #[command(flatten)]
        lease: LeaseArgs,
    },
}

#[derive(Debug, Args)]
#[command(allow_negative_numbers = true)]
pub(crate) struct PidArgs {
    /// Crazyflies: names, `@GROUP` or `all`.
    #[arg(required = true, num_args = 1..)]
    target: Vec<String>,
    /// Which loop.
    #[arg(long = "loop", value_enum)]
    pid_loop: Loop,
    #[arg(long)]
    kp: f64,
    #[arg(long)]
    ki: f64,
    #[arg(long)]
    kd: f64,
    /// Bound on the integral term (≥ 0).
    #[arg(long, default_value_t = 0.0)]
    i_limit: f64,
    /// Write even though PID is not the active controller (to load gains before a switch).
    #[arg(long)]
    preload: bool,
    #[command(flatten)]
    lease: LeaseArgs,
}

#[derive(Debug, Args)]
pub(crate) struct SgsfArgs {
    /// Crazyflies: names, `@GROUP` or `all`.
    #[arg(required = true, num_args = 1..)]
    target: Vec<String>,
    /// The matrix file: `sysid lqr`'s gain file (TOML with `k_s`, `k_i`: 4 rows of 12), or
    /// 96 numbers, row-major, separated by whitespace or commas.
    #[arg(long)]
    file: PathBuf,
    /// Write even though SGSF is not the active controller.
    #[arg(long)]
    preload: bool,
    #[command(flatten)]
    lease: LeaseArgs,
}

/// The gain file `sysid lqr` writes, and the table radiod's config takes as
/// `[crazyflie.controller.sgsf]`: `k_s` and `k_i`, 4 rows of 12 each.
#[derive(Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct GainTables {
    k_s: Vec<Vec<f64>>,
    k_i: Vec<Vec<f64>>,
}

/// The 96 values `K[row][col]`, row-major, from either form of the file: TOML with `k_s` and
/// `k_i` (4 × 12 each; `#` comments allowed), or 96 numbers separated by whitespace or commas.
fn read_matrix(text: &str) -> Result<Vec<f64>, CliError> {
    let is_toml = text
        .lines()
        .map(str::trim)
        .any(|l| l.starts_with("k_s") || l.starts_with("k_i"));
    if is_toml {
        let t: GainTables = toml::from_str(text)
            .map_err(|e| CliError::usage(anyhow::anyhow!("the SGSF gain file: {e}")))?;
        for (name, table) in [("k_s", &t.k_s), ("k_i", &t.k_i)] {
            if table.len() != 4 {
                return Err(CliError::usage(anyhow::anyhow!(
                    "{name} has {} rows; the SGSF needs 4 (u_T u_A u_E u_R)",
                    table.len()
                )));
            }
            if let Some((i, r)) = table.iter().enumerate().find(|(_, r)| r.len() != 12) {
                return Err(CliError::usage(anyhow::anyhow!(
                    "{name} row {i} has {} values; each row has 12",
                    r.len()
                )));
            }
        }
        return Ok(t
            .k_s
            .iter()
            .zip(&t.k_i)
            .flat_map(|(s, i)| s.iter().chain(i).copied())
            .collect());
    }
    let k = text
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<f64>()
                .map_err(|_| CliError::usage(anyhow::anyhow!("{s:?} is not a number")))
        })
        .collect::<Result<Vec<f64>, CliError>>()?;
    if k.len() != 96 {
        return Err(CliError::usage(anyhow::anyhow!(
            "the SGSF matrix has 4x24 = 96 values; the file has {}",
            k.len()
        )));
    }
    Ok(k)
}

pub(crate) async fn run(conn: &Conn, cmd: ControllerCommand) -> Result<(), CliError> {
    match cmd {
        ControllerCommand::Show { target } => {
            for cf in names(conn, &target).await? {
                show(conn, &cf).await?;
            }
            Ok(())
        }
        ControllerCommand::Pid(a) => {
            leased_change(
                conn,
                &a.target,
                &a.lease,
                "gains written",
                async |t, lease_id| {
                    conn.controller()
                        .set_pid_gains(pb::SetPidGainsRequest {
                            target: Some(t),
                            lease_id,
                            gains: vec![pb::PidGains {
                                r#loop: pb::PidLoop::from(a.pid_loop) as i32,
                                kp: a.kp,
                                ki: a.ki,
                                kd: a.kd,
                                i_limit: a.i_limit,
                            }],
                            preload: a.preload,
                        })
                        .await
                        .map_err(rpc("SetPidGains"))
                        .map(|r| r.into_inner().names)
                },
            )
            .await
        }
        ControllerCommand::Sgsf(a) => {
            let text = std::fs::read_to_string(&a.file).map_err(|e| {
                CliError::io(anyhow::anyhow!("cannot read {}: {e}", a.file.display()))
            })?;
            let k = read_matrix(&text)?;
            leased_change(
                conn,
                &a.target,
                &a.lease,
                "matrix written",
                async |t, lease_id| {
                    conn.controller()
                        .set_sgsf_gains(pb::SetSgsfGainsRequest {
                            target: Some(t),
                            lease_id,
                            matrix: Some(pb::SgsfMatrix { k }),
                            preload: a.preload,
                        })
                        .await
                        .map_err(rpc("SetSgsfGains"))
                        .map(|r| r.into_inner().names)
                },
            )
            .await
        }
        ControllerCommand::Select {
            kind,
            target: words,
            lease,
        } => {
            leased_change(conn, &words, &lease, "switched", async |t, lease_id| {
                conn.controller()
                    .select_controller(pb::SelectControllerRequest {
                        target: Some(t),
                        lease_id,
                        r#type: pb::ControllerType::from(kind) as i32,
                    })
                    .await
                    .map_err(rpc("SelectController"))
                    .map(|r| r.into_inner().names)
            })
            .await
        }
        ControllerCommand::Thrust {
            state,
            target: words,
            lease,
        } => {
            leased_change(
                conn,
                &words,
                &lease,
                "thrust controller changed",
                async |t, lease_id| {
                    conn.controller()
                        .set_thrust_controller(pb::SetThrustControllerRequest {
                            target: Some(t),
                            lease_id,
                            enabled: matches!(state, OnOff::On),
                        })
                        .await
                        .map_err(rpc("SetThrustController"))
                        .map(|r| r.into_inner().names)
                },
            )
            .await
        }
    }
}

/// One Crazyflie's controller (`controller show`).
async fn show(conn: &Conn, cf: &str) -> Result<(), CliError> {
    let cf = cf.to_owned();
    let r = conn
        .controller()
        .get_controller(pb::GetControllerRequest { cf: cf.clone() })
        .await
        .map_err(rpc("GetController"))?
        .into_inner();
    if conn.json {
        return print_json(&json!({
            "cf": cf,
            "active": r.active().as_str_name(),
            "thrust_controller_enabled": r.thrust_controller_enabled,
        }));
    }
    let thrust = match r.thrust_controller_enabled {
        Some(true) => "on",
        Some(false) => "off",
        None => "not set since connecting",
    };
    print_text(&format!(
        "{cf}: controller {}, thrust controller {thrust}\n",
        render::short(r.active().as_str_name(), "CONTROLLER_TYPE_")
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrix_needs_96_numbers() {
        let ok: String = (0..96).map(|i| format!("{i}, ")).collect();
        assert_eq!(read_matrix(&ok).unwrap().len(), 96);
        assert!(read_matrix("1 2 3").is_err());
        assert!(read_matrix(&format!("{ok} x")).is_err());
    }

    #[test]
    fn a_gain_file_is_k_s_then_k_i_per_row() {
        // The form `sysid lqr` writes: comments, then k_s and k_i, 4 rows of 12.
        let row = |base: usize| -> String {
            let cells: Vec<String> = (0..12).map(|c| format!("{}.5", base + c)).collect();
            format!("  [{}],\n", cells.join(", "))
        };
        let mut text = String::from("# from sysid lqr\nk_s = [\n");
        for r in 0..4 {
            text += &row(r * 24);
        }
        text += "]\nk_i = [\n";
        for r in 0..4 {
            text += &row(r * 24 + 12);
        }
        text += "]\n";
        let k = read_matrix(&text).unwrap();
        let want: Vec<f64> = (0..96).map(|i| i as f64 + 0.5).collect();
        assert_eq!(k, want);
        // A short row, a missing table and an unknown key are refused with what is wrong.
        let short = text.replacen("0.5, 1.5, ", "", 1);
        let e = read_matrix(&short).unwrap_err();
        assert!(format!("{e:?}").contains("k_s row 0 has 10"), "{e:?}");
        let e = read_matrix(&text[..text.find("k_i").unwrap()]).unwrap_err();
        assert!(format!("{e:?}").contains("k_i"), "{e:?}");
        assert!(read_matrix(&format!("{text}extra = 1\n")).is_err());
    }
}
