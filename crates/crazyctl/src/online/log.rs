//! `log`: subscribe to log variables and print them, or write CSV.

use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use clap::Args;
use radiod_api::v1 as pb;
use serde_json::json;
use tokio_stream::StreamExt;

use super::{print_json, print_text, render, rpc, status_error, target, Conn};
use crate::CliError;

#[derive(Debug, Args)]
pub(crate) struct LogArgs {
    /// Crazyflies: names, `@GROUP` or `all`.
    #[arg(value_name = "TARGET", num_args = 1..)]
    target: Vec<String>,
    /// Variables, "group.name" (repeat, or separate with commas); 26 bytes' worth at most.
    #[arg(long = "var", short = 'v', value_delimiter = ',')]
    vars: Vec<String>,
    /// Samples per second, 1 to 100.
    #[arg(long, default_value_t = 10)]
    rate: u32,
    /// Write CSV to this file (`-` for standard output) instead of a table.
    #[arg(long, value_name = "FILE")]
    csv: Option<PathBuf>,
    /// Stop after this many samples.
    #[arg(long)]
    count: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    duration: Option<f64>,
    /// Print the first Crazyflie's log TOC instead of subscribing.
    #[arg(long)]
    list: bool,
}

pub(crate) async fn run(conn: &Conn, args: LogArgs) -> Result<(), CliError> {
    if args.list {
        let cf = args.target.first().cloned().unwrap_or_default();
        let toc = conn
            .log()
            .get_log_toc(pb::GetLogTocRequest { cf })
            .await
            .map_err(rpc("GetLogToc"))?
            .into_inner();
        if conn.json {
            return print_json(&json!({
                "crc": toc.crc,
                "variables": toc.variables.iter().map(|v| json!({
                    "name": v.name, "id": v.id, "type": v.r#type().as_str_name(),
                })).collect::<Vec<_>>(),
            }));
        }
        let mut t = render::Table::new(&["ID", "NAME", "TYPE"]);
        for v in &toc.variables {
            t.row(vec![
                v.id.to_string(),
                v.name.clone(),
                render::short(v.r#type().as_str_name(), "LOG_TYPE_"),
            ]);
        }
        return print_text(&t.render());
    }
    if args.vars.is_empty() {
        return Err(CliError::usage(anyhow::anyhow!(
            "give at least one variable with --var group.name (crazyctl log --list CF lists them)"
        )));
    }
    let t = target(&args.target)?;
    let mut stream = conn
        .log()
        .subscribe_log(pb::SubscribeLogRequest {
            target: Some(t),
            variables: args.vars.clone(),
            rate_hz: args.rate,
        })
        .await
        .map_err(rpc("SubscribeLog"))?
        .into_inner();
    let mut csv: Option<Box<dyn Write>> = match &args.csv {
        None => None,
        Some(p) if p.as_os_str() == "-" => Some(Box::new(std::io::stdout())),
        Some(p) => Some(Box::new(std::io::BufWriter::new(
            std::fs::File::create(p)
                .map_err(|e| CliError::io(anyhow::anyhow!("cannot create {}: {e}", p.display())))?,
        ))),
    };
    if let Some(w) = csv.as_mut() {
        writeln!(
            w,
            "cf,firmware_time_ms,receive_time,{}",
            args.vars.join(",")
        )
        .map_err(CliError::io)?;
    }
    let end = args
        .duration
        .map(|d| tokio::time::Instant::now() + Duration::from_secs_f64(d.max(0.0)));
    let mut n = 0u64;
    let mut dropped = 0u64;
    loop {
        if args.count.is_some_and(|c| n >= c) {
            break;
        }
        let next = match end {
            Some(e) => match tokio::time::timeout_at(e, stream.next()).await {
                Ok(x) => x,
                Err(_) => break,
            },
            None => stream.next().await,
        };
        let s = match next {
            None => break,
            Some(Err(s)) => return Err(status_error("SubscribeLog", &s)),
            Some(Ok(s)) => s,
        };
        n += 1;
        dropped = s.dropped;
        let row: Vec<String> = args
            .vars
            .iter()
            .map(|v| s.values.get(v).map_or(String::new(), |x| x.to_string()))
            .collect();
        let time = render::time(s.receive_time.as_ref());
        let time = time.as_str().unwrap_or("");
        if let Some(w) = csv.as_mut() {
            writeln!(
                w,
                "{},{},{},{}",
                s.cf,
                s.firmware_time_ms,
                time,
                row.join(",")
            )
            .map_err(CliError::io)?;
        } else if conn.json {
            print_json(&json!({
                "cf": s.cf, "firmware_time_ms": s.firmware_time_ms, "receive_time": time,
                "values": s.values, "rate_hz": s.rate_hz, "dropped": s.dropped,
            }))?;
        } else {
            let pairs: Vec<String> = args
                .vars
                .iter()
                .zip(&row)
                .map(|(k, v)| format!("{k}={v}"))
                .collect();
            print_text(&format!(
                "{} {:>10} ms  {}\n",
                s.cf,
                s.firmware_time_ms,
                pairs.join("  ")
            ))?;
        }
    }
    if let Some(w) = csv.as_mut() {
        w.flush().map_err(CliError::io)?;
    }
    if dropped > 0 {
        eprintln!("crazyctl: radiod dropped {dropped} samples (read too slowly)");
    }
    Ok(())
}
