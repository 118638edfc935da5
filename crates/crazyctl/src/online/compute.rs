//! `compute show|enable|disable|rate|encoding|bias|params|stream`: the on-board computation on port 11.

use std::time::Duration;

use clap::{Args, Subcommand, ValueEnum};
use radiod_api::v1 as pb;
use serde_json::json;
use tokio_stream::StreamExt;

use super::{
    changed, leased_change, names, print_json, print_text, render, rpc, status_error, target,
    CmdLease, Conn, LeaseArgs,
};
use crate::CliError;

#[derive(Debug, Subcommand)]
pub(crate) enum ComputeCommand {
    /// The installed computation, whether it runs, its rate and parameters (with `--json`, one
    /// object per Crazyflie and line).
    Show {
        /// Crazyflies: names, `@GROUP` or `all`.
        #[arg(value_name = "TARGET", required = true, num_args = 1..)]
        target: Vec<String>,
    },
    /// Start the computation.
    Enable {
        /// Crazyflies: names, `@GROUP` or `all`.
        #[arg(required = true, num_args = 1..)]
        target: Vec<String>,
        #[command(flatten)]
        lease: LeaseArgs,
    },
    /// Stop the computation.
    Disable {
        /// Crazyflies: names, `@GROUP` or `all`.
        #[arg(required = true, num_args = 1..)]
        target: Vec<String>,
        #[command(flatten)]
        lease: LeaseArgs,
    },
    /// Set the step rate, Hz (1 to 1000).
    Rate {
        hz: u32,
        /// Crazyflies: names, `@GROUP` or `all`.
        #[arg(required = true, num_args = 1..)]
        target: Vec<String>,
        #[command(flatten)]
        lease: LeaseArgs,
    },
    /// Set how the localization's state goes on the wire: `f32` (the thesis's, one packet per
    /// state), or `f16` / `i16`, 16-bit forms that carry both ring neighbours' states in one
    /// packet.
    Encoding {
        encoding: Encoding,
        /// Crazyflies: names, `@GROUP` or `all`.
        #[arg(required = true, num_args = 1..)]
        target: Vec<String>,
        /// With `i16`: the step is 2^EXP, -24 to 8 (default -12: 0.24 mm, up to 8 m).
        #[arg(long, value_name = "EXP", allow_negative_numbers = true)]
        scale_exp: Option<i32>,
        #[command(flatten)]
        lease: LeaseArgs,
    },
    /// Set the localization's on-board estimation of the ranges' constant bias: `off`, `own`
    /// (each agent its own) or `shared` (one for all; set it on every agent). Each vehicle
    /// logs its estimate as `comp.bias`.
    Bias {
        mode: BiasModeArg,
        /// Crazyflies: names, `@GROUP` or `all`.
        #[arg(required = true, num_args = 1..)]
        target: Vec<String>,
        /// The bias's gain, in (0, 10] (default: radiod's, docs/localization.md).
        #[arg(long)]
        gain: Option<f64>,
        /// The gain schedule's hold: the bias stays at 0 for this many seconds of the
        /// computation's own time after each enable, 0 to 60 (default: radiod's).
        #[arg(long, value_name = "SECONDS")]
        hold: Option<f64>,
        /// The gain's gate on the estimate's speed: v0 in m/s of the computation's own time,
        /// 0 to 10; 0 turns the speed factor off (default: radiod's, none).
        #[arg(long, value_name = "M_PER_S")]
        gate_speed: Option<f64>,
        /// The gain's gate on the range residual: e0 in m, 0 to 10; 0 turns the residual factor
        /// off, and with `--gate-speed 0` there is no gate (default: radiod's, 0.4 m).
        #[arg(long, value_name = "METRES")]
        gate_residual: Option<f64>,
        #[command(flatten)]
        lease: LeaseArgs,
    },
    /// Set one Crazyflie's localization parameters (thesis chapter 8).
    Params(ParamsArgs),
    /// Print computation traffic as it happens.
    Stream {
        /// Crazyflies: names, `@GROUP` or `all` (the default).
        target: Vec<String>,
        /// Also show what the emulated network delivers and drops.
        #[arg(long)]
        network: bool,
        /// Stop after this many events.
        #[arg(long)]
        count: Option<u64>,
        /// Stop after this many seconds.
        #[arg(long)]
        duration: Option<f64>,
    },
}

/// A state encoding on the command line.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum Encoding {
    F32,
    F16,
    I16,
}

impl From<Encoding> for pb::StateEncoding {
    fn from(e: Encoding) -> pb::StateEncoding {
        match e {
            Encoding::F32 => pb::StateEncoding::F32,
            Encoding::F16 => pb::StateEncoding::F16,
            Encoding::I16 => pb::StateEncoding::I16,
        }
    }
}

/// A bias-estimation mode on the command line.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum BiasModeArg {
    Off,
    Own,
    Shared,
}

impl From<BiasModeArg> for pb::BiasMode {
    fn from(m: BiasModeArg) -> pb::BiasMode {
        match m {
            BiasModeArg::Off => pb::BiasMode::Off,
            BiasModeArg::Own => pb::BiasMode::Own,
            BiasModeArg::Shared => pb::BiasMode::Shared,
        }
    }
}

#[derive(Debug, Args)]
pub(crate) struct ParamsArgs {
    /// The Crazyflie.
    cf: String,
    /// Integration step h, seconds.
    #[arg(long)]
    step_h: f64,
    #[arg(long)]
    k1: f64,
    #[arg(long)]
    k2: f64,
    #[arg(long)]
    k3: f64,
    /// Agent number, 0-15, unique in the fleet.
    #[arg(long)]
    agent: u32,
    /// TDMA slot, 0-7.
    #[arg(long, default_value_t = 0)]
    slot: u32,
    #[command(flatten)]
    lease: LeaseArgs,
}

async fn enable(
    conn: &Conn,
    words: &[String],
    lease: &LeaseArgs,
    on: bool,
) -> Result<(), CliError> {
    leased_change(
        conn,
        words,
        lease,
        if on { "enabled" } else { "disabled" },
        async |t, lease_id| {
            conn.computation()
                .set_computation_enabled(pb::SetComputationEnabledRequest {
                    target: Some(t),
                    lease_id,
                    enabled: on,
                })
                .await
                .map_err(rpc("SetComputationEnabled"))
                .map(|r| r.into_inner().names)
        },
    )
    .await
}

pub(crate) async fn run(conn: &Conn, cmd: ComputeCommand) -> Result<(), CliError> {
    match cmd {
        ComputeCommand::Show { target } => {
            for cf in names(conn, &target).await? {
                show(conn, &cf).await?;
            }
            Ok(())
        }
        ComputeCommand::Enable { target, lease } => enable(conn, &target, &lease, true).await,
        ComputeCommand::Disable { target, lease } => enable(conn, &target, &lease, false).await,
        ComputeCommand::Rate {
            hz,
            target: words,
            lease,
        } => {
            leased_change(
                conn,
                &words,
                &lease,
                &format!("rate {hz} Hz"),
                async |t, lease_id| {
                    conn.computation()
                        .set_computation_rate(pb::SetComputationRateRequest {
                            target: Some(t),
                            lease_id,
                            rate_hz: hz,
                        })
                        .await
                        .map_err(rpc("SetComputationRate"))
                        .map(|r| r.into_inner().names)
                },
            )
            .await
        }
        ComputeCommand::Encoding {
            encoding,
            target: words,
            scale_exp,
            lease,
        } => {
            let what = match scale_exp {
                Some(e) => format!("encoding {encoding:?} 2^{e}"),
                None => format!("encoding {encoding:?}"),
            };
            leased_change(conn, &words, &lease, &what, async |t, lease_id| {
                conn.computation()
                    .set_computation_encoding(pb::SetComputationEncodingRequest {
                        target: Some(t),
                        lease_id,
                        encoding: pb::StateEncoding::from(encoding) as i32,
                        scale_exp,
                    })
                    .await
                    .map_err(rpc("SetComputationEncoding"))
                    .map(|r| r.into_inner().names)
            })
            .await
        }
        ComputeCommand::Bias {
            mode,
            target: words,
            gain,
            hold,
            gate_speed,
            gate_residual,
            lease,
        } => {
            let mut what = format!("bias estimation {mode:?}");
            if let Some(g) = gain {
                what.push_str(&format!(" gain {g}"));
            }
            if let Some(h) = hold {
                what.push_str(&format!(" hold {h} s"));
            }
            if let Some(v) = gate_speed {
                what.push_str(&format!(" gate speed {v} m/s"));
            }
            if let Some(e) = gate_residual {
                what.push_str(&format!(" gate residual {e} m"));
            }
            leased_change(conn, &words, &lease, &what, async |t, lease_id| {
                conn.computation()
                    .set_bias_estimation(pb::SetBiasEstimationRequest {
                        target: Some(t),
                        lease_id,
                        mode: pb::BiasMode::from(mode) as i32,
                        gain,
                        hold_s: hold,
                        gate_speed_m_s: gate_speed,
                        gate_residual_m: gate_residual,
                    })
                    .await
                    .map_err(rpc("SetBiasEstimation"))
                    .map(|r| r.into_inner().names)
            })
            .await
        }
        ComputeCommand::Params(a) => {
            let t = target(std::slice::from_ref(&a.cf))?;
            let l = CmdLease::take(conn, &a.lease, &t).await?;
            let r = conn
                .computation()
                .set_computation_params(pb::SetComputationParamsRequest {
                    cf: a.cf.clone(),
                    lease_id: l.id.clone(),
                    params: Some(pb::set_computation_params_request::Params::Localization(
                        pb::LocalizationParams {
                            step_h: a.step_h,
                            k1: a.k1,
                            k2: a.k2,
                            k3: a.k3,
                            agent: a.agent,
                            tdma_slot: a.slot,
                        },
                    )),
                })
                .await
                .map_err(rpc("SetComputationParams"));
            l.finish().await?;
            r?;
            changed(conn, "parameters written", std::slice::from_ref(&a.cf))
        }
        ComputeCommand::Stream {
            target: words,
            network,
            count,
            duration,
        } => {
            let t = target(&words)?;
            let mut s = conn
                .computation()
                .stream_computation(pb::StreamComputationRequest {
                    target: Some(t),
                    include_network: network,
                })
                .await
                .map_err(rpc("StreamComputation"))?
                .into_inner();
            let end =
                duration.map(|d| tokio::time::Instant::now() + Duration::from_secs_f64(d.max(0.0)));
            let mut n = 0u64;
            while count.is_none_or(|c| n < c) {
                let next = match end {
                    Some(e) => match tokio::time::timeout_at(e, s.next()).await {
                        Ok(x) => x,
                        Err(_) => break,
                    },
                    None => s.next().await,
                };
                let ev = match next {
                    None => break,
                    Some(Err(st)) => return Err(status_error("StreamComputation", &st)),
                    Some(Ok(ev)) => ev,
                };
                n += 1;
                print_event(conn, &ev)?;
            }
            Ok(())
        }
    }
}

fn print_event(conn: &Conn, ev: &pb::StreamComputationResponse) -> Result<(), CliError> {
    use pb::stream_computation_response::Data;
    let data = match &ev.data {
        Some(Data::Localization(l)) => json!({"localization": {
            "src_agent": l.src_agent, "estimate": render::vec3(l.estimate.as_ref()),
            "dual": render::vec3(l.dual.as_ref()), "range": l.range,
        }}),
        Some(Data::Raw(r)) => json!({"raw": {"type": r.r#type, "src_agent": r.src_agent,
            "data_hex": r.data.iter().map(|b| format!("{b:02x}")).collect::<String>()}}),
        None => serde_json::Value::Null,
    };
    if conn.json {
        return print_json(&json!({
            "kind": ev.kind().as_str_name(), "time": render::time(ev.time.as_ref()),
            "src": ev.src, "dst": ev.dst, "data": data,
            "drop_reason": ev.drop_reason().as_str_name(), "dropped": ev.dropped,
        }));
    }
    let kind = render::short(ev.kind().as_str_name(), "COMPUTATION_EVENT_KIND_");
    let what = match &ev.data {
        Some(Data::Localization(l)) => {
            let e = l.estimate.unwrap_or_default();
            format!(
                "estimate ({:.3}, {:.3}, {:.3}) range {:.3}",
                e.x, e.y, e.z, l.range
            )
        }
        Some(Data::Raw(r)) => format!("type {} {} bytes", r.r#type, r.data.len()),
        None => String::new(),
    };
    let dst = if ev.dst.is_empty() {
        String::new()
    } else {
        format!(" -> {}", ev.dst)
    };
    print_text(&format!("{kind:<9} {}{dst}  {what}\n", ev.src))
}

/// One Crazyflie's computation (`compute show`).
async fn show(conn: &Conn, cf: &str) -> Result<(), CliError> {
    let cf = cf.to_owned();
    let r = conn
        .computation()
        .get_computation(pb::GetComputationRequest { cf: cf.clone() })
        .await
        .map_err(rpc("GetComputation"))?
        .into_inner();
    let loc = r.localization.as_ref().map(|p| {
        json!({"step_h": p.step_h, "k1": p.k1, "k2": p.k2, "k3": p.k3,
            "agent": p.agent, "tdma_slot": p.tdma_slot})
    });
    if conn.json {
        return print_json(&json!({
            "cf": cf, "type": r.r#type().as_str_name(), "enabled": r.enabled,
            "rate_hz": r.rate_hz, "localization": loc,
            "encoding": r.encoding().as_str_name(), "scale_exp": r.scale_exp,
            "bias_mode": r.bias_mode().as_str_name(), "bias_gain": r.bias_gain,
            "bias_hold_s": r.bias_hold_s, "bias_gate_speed_m_s": r.bias_gate_speed_m_s,
            "bias_gate_residual_m": r.bias_gate_residual_m,
        }));
    }
    let encoding = match r.encoding() {
        pb::StateEncoding::Unspecified => String::new(),
        pb::StateEncoding::I16 => format!(", i16 step 2^{}", r.scale_exp),
        e => format!(", {}", render::short(e.as_str_name(), "STATE_ENCODING_")),
    };
    let bias = match r.bias_mode() {
        pb::BiasMode::Unspecified => String::new(),
        pb::BiasMode::Off => ", bias estimation off".to_owned(),
        // The vehicle holds these as f32: print them so (0.15, not 0.15000000596046448).
        m => format!(
            ", {} bias gain {} hold {} s gate {} m/s {} m",
            render::short(m.as_str_name(), "BIAS_MODE_").to_lowercase(),
            r.bias_gain as f32,
            r.bias_hold_s as f32,
            r.bias_gate_speed_m_s as f32,
            r.bias_gate_residual_m as f32
        ),
    };
    let mut text = format!(
        "{cf}: {} {}, {} Hz{encoding}{bias}\n",
        render::short(r.r#type().as_str_name(), "COMPUTATION_TYPE_"),
        if r.enabled { "running" } else { "stopped" },
        r.rate_hz
    );
    if let Some(p) = &r.localization {
        text.push_str(&format!(
            "  h={} k1={} k2={} k3={} agent={} slot={}\n",
            p.step_h, p.k1, p.k2, p.k3, p.agent, p.tdma_slot
        ));
    }
    print_text(&text)
}
