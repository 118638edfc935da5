//! `record start|stop|mark|status`: MCAP recordings.

use clap::Subcommand;
use radiod_api::v1 as pb;
use serde_json::json;

use super::{print_json, print_text, render, rpc, Conn};
use crate::CliError;

#[derive(Debug, Subcommand)]
pub(crate) enum RecordCommand {
    /// Start recording to a new file in radiod's recording directory.
    Start {
        /// File name ending in .mcap, relative to radiod's recording directory (default:
        /// radiod-YYYYMMDD-HHMMSS.mcap).
        path: Option<String>,
        /// Metadata stored in the file, KEY=VALUE (repeat).
        #[arg(long = "meta", value_name = "KEY=VALUE")]
        meta: Vec<String>,
    },
    /// Stop the recording and close the file.
    Stop,
    /// Add a named moment to the running recording.
    Mark {
        label: String,
        /// A longer note.
        #[arg(long, default_value = "")]
        note: String,
    },
    /// The current (or last) recording.
    Status,
}

fn show(conn: &Conn, r: Option<&pb::RecordingInfo>) -> Result<(), CliError> {
    if conn.json {
        return print_json(&json!({"recording": r.map(render::recording)}));
    }
    let Some(r) = r else {
        return print_text("no recording since radiod started\n");
    };
    let state = if r.active {
        "recording".to_owned()
    } else {
        format!(
            "stopped ({})",
            render::short(r.stop_reason().as_str_name(), "RECORDING_STOP_REASON_")
        )
    };
    let mut text = format!(
        "{state}: {}\n  {:.1} s, {} bytes, {} messages, {} marks\n",
        r.path,
        render::dur_s(r.duration.as_ref()).unwrap_or(0.0),
        r.size_bytes,
        r.messages,
        r.marks
    );
    // A long recording is split into files (radiod's `[daemon.recording]`).
    if r.files.len() > 1 {
        text.push_str(&format!("  {} files:\n", r.files.len()));
        for f in &r.files {
            text.push_str(&format!("    {f}\n"));
        }
    }
    if !r.error.is_empty() {
        text.push_str(&format!("  error: {}\n", r.error));
    }
    print_text(&text)
}

pub(crate) async fn run(conn: &Conn, cmd: RecordCommand) -> Result<(), CliError> {
    match cmd {
        RecordCommand::Start { path, meta } => {
            let mut metadata = std::collections::HashMap::new();
            for kv in meta {
                let (k, v) = kv.split_once('=').ok_or_else(|| {
                    CliError::usage(anyhow::anyhow!("--meta wants KEY=VALUE, got {kv:?}"))
                })?;
                metadata.insert(k.to_owned(), v.to_owned());
            }
            let r = conn
                .recording()
                .start_recording(pb::StartRecordingRequest {
                    path: path.unwrap_or_default(),
                    metadata,
                })
                .await
                .map_err(rpc("StartRecording"))?
                .into_inner();
            show(conn, r.recording.as_ref())
        }
        RecordCommand::Stop => {
            let r = conn
                .recording()
                .stop_recording(pb::StopRecordingRequest {})
                .await
                .map_err(rpc("StopRecording"))?
                .into_inner();
            show(conn, r.recording.as_ref())
        }
        RecordCommand::Mark { label, note } => {
            let r = conn
                .recording()
                .add_mark(pb::AddMarkRequest {
                    label: label.clone(),
                    note,
                })
                .await
                .map_err(rpc("AddMark"))?
                .into_inner();
            if conn.json {
                print_json(&json!({"label": label, "time": render::time(r.time.as_ref())}))
            } else {
                print_text(&format!(
                    "marked {label:?} at {}\n",
                    render::time(r.time.as_ref()).as_str().unwrap_or("?")
                ))
            }
        }
        RecordCommand::Status => {
            let r = conn
                .recording()
                .get_recording(pb::GetRecordingRequest {})
                .await
                .map_err(rpc("GetRecording"))?
                .into_inner();
            if conn.json {
                return print_json(&json!({
                    "recording": r.recording.as_ref().map(render::recording),
                    "live_view": r.live_view.as_ref().map(|v| json!({
                        "url": v.url,
                        "clients": v.clients,
                        "published": v.published,
                        "dropped": v.dropped,
                        "viewer_dropped": v.viewer_dropped,
                        "refused": v.refused,
                        "disconnected_slow": v.disconnected_slow,
                        "viewers": v.viewers.iter().map(|w| json!({
                            "addr": w.addr,
                            "subscriptions": w.subscriptions,
                            "sent": w.sent,
                            "dropped": w.dropped,
                        })).collect::<Vec<_>>(),
                    })),
                }));
            }
            show(conn, r.recording.as_ref())?;
            match &r.live_view {
                Some(v) => print_text(&render::live_view(v)),
                None => Ok(()),
            }
        }
    }
}
