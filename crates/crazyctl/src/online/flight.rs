//! `takeoff`, `land`, `goto`, `estop`.

use std::time::Duration;

use clap::{Args, ValueEnum};
use radiod_api::v1 as pb;
use serde_json::json;

use super::{
    print_json, print_text, render, rpc, secs, target, wait_for, CmdLease, Conn, LeaseArgs,
    TargetArgs,
};
use crate::CliError;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum Routine {
    /// The server's choice (TABLE on the thesis controllers).
    Default,
    /// The thesis's table-driven routine.
    Table,
    /// The firmware's high-level commander.
    HighLevel,
}

impl From<Routine> for pb::FlightRoutine {
    fn from(r: Routine) -> Self {
        match r {
            Routine::Default => pb::FlightRoutine::Unspecified,
            Routine::Table => pb::FlightRoutine::Table,
            Routine::HighLevel => pb::FlightRoutine::HighLevel,
        }
    }
}

#[derive(Debug, Args)]
pub(crate) struct TakeoffArgs {
    #[command(flatten)]
    target: TargetArgs,
    /// Height to climb to, metres above where each vehicle stands.
    #[arg(long, default_value_t = 1.0)]
    height: f64,
    /// Climb time, seconds (default: height / 0.5 m/s).
    #[arg(long)]
    duration: Option<f64>,
    /// How to fly it.
    #[arg(long, value_enum, default_value = "default")]
    routine: Routine,
    /// How long to wait for every vehicle to be FLYING, seconds.
    #[arg(long, default_value_t = 60.0)]
    timeout: f64,
    #[command(flatten)]
    lease: LeaseArgs,
}

pub(crate) async fn takeoff(conn: &Conn, args: TakeoffArgs) -> Result<(), CliError> {
    let t = target(&args.target.target)?;
    let duration = args.duration.map(|d| secs(d, "--duration")).transpose()?;
    let lease = CmdLease::take(conn, &args.lease, &t).await?;
    let names = conn
        .flight()
        .takeoff(pb::TakeoffRequest {
            target: Some(t.clone()),
            lease_id: lease.id.clone(),
            height: args.height,
            duration,
            routine: pb::FlightRoutine::from(args.routine) as i32,
        })
        .await
        .map_err(rpc("Takeoff"))
        .map(|r| r.into_inner().names);
    let goal = Goal {
        // Not READY: the first snapshot may predate the routine's start.
        states: &[pb::FlightState::Flying],
        doing: "taking off",
        reached: "flying",
    };
    settle(conn, &t, lease, names, goal, args.timeout).await
}

#[derive(Debug, Args)]
pub(crate) struct LandArgs {
    #[command(flatten)]
    target: TargetArgs,
    /// Descent time, seconds (default: height / 0.3 m/s).
    #[arg(long)]
    duration: Option<f64>,
    /// How to fly it.
    #[arg(long, value_enum, default_value = "default")]
    routine: Routine,
    /// How long to wait for every vehicle to be on the ground, seconds.
    #[arg(long, default_value_t = 60.0)]
    timeout: f64,
    #[command(flatten)]
    lease: LeaseArgs,
}

pub(crate) async fn land(conn: &Conn, args: LandArgs) -> Result<(), CliError> {
    let t = target(&args.target.target)?;
    let duration = args.duration.map(|d| secs(d, "--duration")).transpose()?;
    let lease = CmdLease::take(conn, &args.lease, &t).await?;
    let names = conn
        .flight()
        .land(pb::LandRequest {
            target: Some(t.clone()),
            lease_id: lease.id.clone(),
            duration,
            routine: pb::FlightRoutine::from(args.routine) as i32,
        })
        .await
        .map_err(rpc("Land"))
        .map(|r| r.into_inner().names);
    let goal = Goal {
        states: &[pb::FlightState::Landed, pb::FlightState::Ready],
        doing: "landing",
        reached: "landed",
    };
    settle(conn, &t, lease, names, goal, args.timeout).await
}

/// Where a takeoff or a landing ends, and how the report words it.
struct Goal {
    states: &'static [pb::FlightState],
    /// Under way (also the report when the lease was not ours, so nothing waited).
    doing: &'static str,
    reached: &'static str,
}

/// After a takeoff or land request: refused, the lease goes back and the error is reported;
/// accepted under a lease of our own, waits (`timeout_s` at most) until every vehicle is in
/// one of `goal`'s states (EMERGENCY or LOST fail); then reports.
async fn settle(
    conn: &Conn,
    t: &pb::Target,
    lease: CmdLease,
    names: Result<Vec<String>, CliError>,
    goal: Goal,
    timeout_s: f64,
) -> Result<(), CliError> {
    let names = match names {
        Ok(names) => names,
        Err(e) => {
            // Nothing moved: give the lease back before reporting.
            let _ = lease.finish().await;
            return Err(e);
        }
    };
    if lease.owned() {
        use pb::FlightState as S;
        wait_for(
            conn,
            t,
            goal.states,
            &[S::Emergency, S::Lost],
            Duration::from_secs_f64(timeout_s.max(0.0)),
            goal.doing,
        )
        .await?;
    }
    let what = if lease.owned() {
        goal.reached
    } else {
        goal.doing
    };
    lease.finish().await?;
    done(conn, what, &names)
}

#[derive(Debug, Args)]
#[command(allow_negative_numbers = true)]
pub(crate) struct GotoArgs {
    /// The Crazyflie.
    cf: String,
    /// Goal x, metres (world frame, or the CF's local frame when on).
    x: f64,
    /// Goal y, metres.
    y: f64,
    /// Goal z, metres (z up).
    z: f64,
    /// Goal heading, radians about z.
    #[arg(long, default_value_t = 0.0)]
    yaw: f64,
    /// Flight time, seconds (0.1 to 60).
    #[arg(long, default_value_t = 2.0)]
    duration: f64,
    /// Offsets from where the vehicle is, instead of a goal.
    #[arg(long)]
    relative: bool,
    #[command(flatten)]
    lease: LeaseArgs,
}

pub(crate) async fn goto(conn: &Conn, args: GotoArgs) -> Result<(), CliError> {
    let t = target(std::slice::from_ref(&args.cf))?;
    let duration = secs(args.duration, "--duration")?;
    let lease = CmdLease::take(conn, &args.lease, &t).await?;
    let sent = conn
        .flight()
        .go_to(pb::GoToRequest {
            cf: args.cf.clone(),
            lease_id: lease.id.clone(),
            position: Some(pb::Vector3 {
                x: args.x,
                y: args.y,
                z: args.z,
            }),
            yaw: args.yaw,
            duration: Some(duration),
            relative: args.relative,
        })
        .await
        .map_err(rpc("GoTo"));
    if let Err(e) = sent {
        let _ = lease.finish().await;
        return Err(e);
    }
    if lease.owned() {
        // Releasing now would hold the vehicle where it is, mid-flight (module docs).
        tokio::time::sleep(Duration::from_secs_f64(args.duration.clamp(0.0, 60.0))).await;
    }
    let what = if lease.owned() { "arrived" } else { "going" };
    lease.finish().await?;
    done(conn, what, std::slice::from_ref(&args.cf))
}

#[derive(Debug, Args)]
pub(crate) struct EstopArgs {
    /// Crazyflies: names, `@GROUP`, or `all` (the default: no target stops every one).
    #[arg(value_name = "TARGET")]
    target: Vec<String>,
    /// Why, for the recording.
    #[arg(long, default_value = "")]
    reason: String,
}

/// Stop the motors now. Needs no lease. With no target, stops the whole fleet.
pub(crate) async fn estop(conn: &Conn, args: EstopArgs) -> Result<(), CliError> {
    let t = target(&args.target)?;
    let reason = if args.reason.is_empty() {
        super::holder()
    } else {
        args.reason
    };
    let r = conn
        .flight()
        .emergency_stop(pb::EmergencyStopRequest {
            target: Some(t),
            reason,
        })
        .await
        .map_err(rpc("EmergencyStop"))?
        .into_inner();
    if conn.json {
        return print_json(&json!({"names": r.names, "unreachable": r.unreachable}));
    }
    let mut text = format!("stopped: {}\n", render::names(&r.names));
    if !r.unreachable.is_empty() {
        text.push_str(&format!(
            "unreachable (stop sent when the link returns): {}\n",
            r.unreachable.join(", ")
        ));
    }
    print_text(&text)
}

fn done(conn: &Conn, what: &str, names: &[String]) -> Result<(), CliError> {
    if conn.json {
        print_json(&json!({ "names": names }))
    } else {
        print_text(&format!("{what}: {}\n", render::names(names)))
    }
}
