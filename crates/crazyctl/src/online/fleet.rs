//! `status`, `watch` and `scan`: the fleet as radiod sees it.

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::time::Duration;

use clap::Args;
use radiod_api::v1 as pb;
use serde_json::json;
use tokio_stream::StreamExt;

use super::{
    apply_fleet_event, fleet_stream_closed, print_json, print_text, render, rpc, status_error,
    target, wait_for, Conn,
};
use crate::CliError;

#[derive(Debug, Args)]
pub(crate) struct StatusArgs {
    /// Crazyflies: names, `@GROUP` or `all` (the default).
    #[arg(value_name = "TARGET")]
    target: Vec<String>,
    /// First wait until every one is connected and initialised (READY or further), showing a
    /// progress bar on a terminal.
    #[arg(long)]
    wait: bool,
    /// How long `--wait` waits, seconds.
    #[arg(long, default_value_t = 60.0)]
    timeout: f64,
}

pub(crate) async fn status(conn: &Conn, args: StatusArgs) -> Result<(), CliError> {
    let t = target(&args.target)?;
    if args.wait {
        use pb::FlightState as S;
        wait_for(
            conn,
            &t,
            &[S::Ready, S::TakingOff, S::Flying, S::Landing, S::Landed],
            &[],
            Duration::from_secs_f64(args.timeout.max(0.0)),
            "connecting",
        )
        .await?;
    }
    let cfs = conn.list_cfs(Some(t)).await?;
    if conn.json {
        print_json(&json!({"cfs": cfs.iter().map(render::cf).collect::<Vec<_>>()}))
    } else {
        print_text(&render::cf_table(&cfs))
    }
}

#[derive(Debug, Args)]
pub(crate) struct GatewayArgs {
    /// Crazyflies: names, `@GROUP` or `all` (the default).
    #[arg(value_name = "TARGET")]
    target: Vec<String>,
}

/// The cflib gateway: each Crazyflie's port and its counters (`Cf.gateway`).
pub(crate) async fn gateway(conn: &Conn, args: GatewayArgs) -> Result<(), CliError> {
    let t = target(&args.target)?;
    let cfs = conn.list_cfs(Some(t)).await?;
    if conn.json {
        print_json(&json!({"cfs": cfs.iter().map(|c| json!({
            "name": c.name,
            "gateway_uri": c.gateway_uri,
            "gateway": c.gateway.as_ref().map(render::gateway_stats),
        })).collect::<Vec<_>>()}))
    } else {
        print_text(&render::gateway_table(&cfs))
    }
}

#[derive(Debug, Args)]
pub(crate) struct WatchArgs {
    /// Crazyflies: names, `@GROUP` or `all` (the default).
    #[arg(value_name = "TARGET")]
    target: Vec<String>,
    /// Stop after this many seconds (default: run until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
    /// Redraw at most this often, seconds.
    #[arg(long, default_value_t = 0.25)]
    interval: f64,
}

/// A live table of the fleet, redrawn as WatchFleet events arrive. With `--json`, one line per
/// event instead. Without a terminal, each redraw is printed below the last one.
pub(crate) async fn watch(conn: &Conn, args: WatchArgs) -> Result<(), CliError> {
    let t = target(&args.target)?;
    let mut stream = conn
        .fleet()
        .watch_fleet(pb::WatchFleetRequest { target: Some(t) })
        .await
        .map_err(rpc("WatchFleet"))?
        .into_inner();
    let end = args
        .duration
        .map(|d| tokio::time::Instant::now() + Duration::from_secs_f64(d.max(0.0)));
    let interval = Duration::from_secs_f64(args.interval.clamp(0.02, 10.0));
    let tty = std::io::stdout().is_terminal();
    let mut cfs: BTreeMap<String, pb::Cf> = BTreeMap::new();
    let mut dropped = 0u64;
    let mut dirty = false;
    let mut tick = tokio::time::interval(interval);
    let ctrl_c = tokio::signal::ctrl_c();
    tokio::pin!(ctrl_c);
    loop {
        let sleep_end = async {
            match end {
                Some(e) => tokio::time::sleep_until(e).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            _ = &mut ctrl_c => break,
            _ = sleep_end => break,
            _ = tick.tick() => {
                if dirty && !conn.json {
                    draw(&cfs, dropped, tty)?;
                    dirty = false;
                }
            }
            ev = stream.next() => match ev {
                None => return Err(fleet_stream_closed()),
                Some(Err(s)) => return Err(status_error("WatchFleet", &s)),
                Some(Ok(ev)) => {
                    dropped = ev.dropped;
                    if conn.json {
                        print_json(&json!({
                            "kind": ev.kind().as_str_name(),
                            "time": render::time(ev.time.as_ref()),
                            "cf": ev.cf.as_ref().map(render::cf),
                            "dropped": ev.dropped,
                        }))?;
                    }
                    apply_fleet_event(&mut cfs, ev);
                    dirty = true;
                }
            }
        }
    }
    if dirty && !conn.json {
        draw(&cfs, dropped, tty)?;
    }
    Ok(())
}

fn draw(cfs: &BTreeMap<String, pb::Cf>, dropped: u64, tty: bool) -> Result<(), CliError> {
    let list: Vec<pb::Cf> = cfs.values().cloned().collect();
    let mut text = String::new();
    if tty {
        // Home the cursor and clear the screen: the table is redrawn in place.
        text.push_str("\x1b[H\x1b[2J");
    }
    text.push_str(&render::cf_table(&list));
    if dropped > 0 {
        text.push_str(&format!(
            "({dropped} events dropped: this terminal read too slowly)\n"
        ));
    }
    if !tty {
        text.push('\n');
    }
    let mut out = std::io::stdout().lock();
    out.write_all(text.as_bytes()).map_err(CliError::io)?;
    out.flush().map_err(CliError::io)
}

#[derive(Debug, Args)]
pub(crate) struct ScanArgs {}

/// radiod.v1 has no scan RPC (radiod owns the radios and connects to the configured fleet
/// itself), so `scan` lists the radios and Crazyflies radiod serves, from Fleet.ListCfs.
pub(crate) async fn scan(conn: &Conn, _args: ScanArgs) -> Result<(), CliError> {
    let cfs = conn.list_cfs(None).await?;
    // Radio URI: radio://<dongle>/<channel>/<rate>/<address>.
    let mut radios: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for c in &cfs {
        let key = match c.uri.strip_prefix("radio://") {
            Some(rest) => match rest.split('/').collect::<Vec<_>>().as_slice() {
                [dongle, channel, rate, ..] => {
                    format!("radio {dongle}, channel {channel}, {rate}")
                }
                _ => c.uri.clone(),
            },
            // `sim://N` and any other scheme: the scheme names the backend.
            None => match c.uri.split_once("://") {
                Some((scheme, _)) => format!("{scheme} (simulated or non-radio link)"),
                None => c.uri.clone(),
            },
        };
        radios.entry(key).or_default().push(c.name.clone());
    }
    if conn.json {
        return print_json(&json!({
            "note": "radiod has no scan RPC; this is the fleet radiod serves (Fleet.ListCfs)",
            "radios": radios.iter().map(|(r, n)| json!({"radio": r, "cfs": n})).collect::<Vec<_>>(),
            "cfs": cfs.iter().map(render::cf).collect::<Vec<_>>(),
        }));
    }
    eprintln!(
        "note: radiod.v1 has no scan RPC (radiod owns the radios); listing the fleet it serves"
    );
    let mut t = render::Table::new(&["RADIO", "CRAZYFLIES"]);
    for (r, n) in &radios {
        t.row(vec![r.clone(), n.join(" ")]);
    }
    let mut text = t.render();
    text.push('\n');
    text.push_str(&render::cf_table(&cfs));
    print_text(&text)
}
