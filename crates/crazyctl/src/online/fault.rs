//! `fault inject|list|clear`: faults in the simulated air (radiod.v1.Fault; a daemon on real
//! radios refuses them with FAILED_PRECONDITION).

use clap::Subcommand;
use radiod_api::v1 as pb;
use serde_json::{json, Value};

use super::{print_json, print_text, render, rpc, Conn};
use crate::CliError;

#[derive(Debug, Subcommand)]
pub(crate) enum FaultCommand {
    /// Inject faults, each `KIND[:TARGET]@AT[+DURATION][,KEY=VALUE]...` (docs/faults.md),
    /// AT counted from now: e.g. `mocap-cut:cf2@0s+2s`, `radio-loss@1s+3s,direction=uplink,p=0.3`.
    /// All or nothing.
    Inject {
        #[arg(required = true, value_name = "SPEC")]
        specs: Vec<String>,
    },
    /// The faults the simulated air holds, pending or active.
    List,
    /// Drop every fault: cuts, losses and sags end at once.
    Clear,
}

fn fault_json(f: &pb::InjectedFault) -> Value {
    json!({
        "id": f.id,
        "spec": f.spec,
        "kind": f.kind,
        "target": f.target,
        "start_s": render::dur_s(f.start.as_ref()),
        "duration_s": render::dur_s(f.duration.as_ref()),
        "active": f.active,
    })
}

fn fault_line(f: &pb::InjectedFault) -> String {
    format!(
        "{:>4}  {:<7} {}\n",
        f.id,
        if f.active { "active" } else { "pending" },
        f.spec
    )
}

pub(crate) async fn run(conn: &Conn, cmd: FaultCommand) -> Result<(), CliError> {
    match cmd {
        FaultCommand::Inject { specs } => {
            let r = conn
                .fault()
                .inject_faults(pb::InjectFaultsRequest { specs })
                .await
                .map_err(rpc("InjectFaults"))?
                .into_inner();
            if conn.json {
                return print_json(
                    &json!({"faults": r.faults.iter().map(fault_json).collect::<Vec<_>>()}),
                );
            }
            print_text(&r.faults.iter().map(fault_line).collect::<String>())
        }
        FaultCommand::List => {
            let r = conn
                .fault()
                .list_faults(pb::ListFaultsRequest {})
                .await
                .map_err(rpc("ListFaults"))?
                .into_inner();
            if conn.json {
                return print_json(&json!({
                    "sim_time_s": render::dur_s(r.sim_time.as_ref()),
                    "faults": r.faults.iter().map(fault_json).collect::<Vec<_>>(),
                }));
            }
            let mut text = format!(
                "simulated time {:.3} s, {} fault(s)\n",
                render::dur_s(r.sim_time.as_ref()).unwrap_or(0.0),
                r.faults.len()
            );
            text.extend(r.faults.iter().map(fault_line));
            print_text(&text)
        }
        FaultCommand::Clear => {
            let r = conn
                .fault()
                .clear_faults(pb::ClearFaultsRequest {})
                .await
                .map_err(rpc("ClearFaults"))?
                .into_inner();
            if conn.json {
                return print_json(&json!({"cleared": r.cleared}));
            }
            print_text(&format!("cleared {} fault(s)\n", r.cleared))
        }
    }
}
