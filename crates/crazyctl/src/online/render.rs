//! Human tables and the JSON form of radiod's messages.
//!
//! JSON uses the proto field names, enum values by their full proto names
//! (`FLIGHT_STATE_READY`), timestamps as RFC 3339 UTC strings and durations as seconds, so
//! that a script can read it without the proto.

use radiod_api::v1 as pb;
use serde_json::{json, Value};

/// A plain text table: a header row and left-aligned columns separated by two spaces.
#[derive(Debug)]
pub(crate) struct Table {
    rows: Vec<Vec<String>>,
}

impl Table {
    pub(crate) fn new(header: &[&str]) -> Table {
        Table {
            rows: vec![header.iter().map(|s| (*s).to_owned()).collect()],
        }
    }

    pub(crate) fn row(&mut self, cells: Vec<String>) {
        self.rows.push(cells);
    }

    pub(crate) fn render(&self) -> String {
        let cols = self.rows.iter().map(Vec::len).max().unwrap_or(0);
        let mut widths = vec![0usize; cols];
        for r in &self.rows {
            for (w, c) in widths.iter_mut().zip(r) {
                *w = (*w).max(c.chars().count());
            }
        }
        let mut out = String::new();
        for r in &self.rows {
            let mut line = String::new();
            for (i, c) in r.iter().enumerate() {
                let w = widths.get(i).copied().unwrap_or(0);
                if i + 1 == r.len() {
                    line.push_str(c);
                } else {
                    line.push_str(&format!("{c:<w$}  "));
                }
            }
            out.push_str(line.trim_end());
            out.push('\n');
        }
        out
    }
}

/// An enum's name without its type prefix, lower case: `FLIGHT_STATE_TAKING_OFF` → `taking-off`.
pub(crate) fn short(full: &str, prefix: &str) -> String {
    full.strip_prefix(prefix)
        .unwrap_or(full)
        .to_ascii_lowercase()
        .replace('_', "-")
}

pub(crate) fn state(s: pb::FlightState) -> String {
    short(s.as_str_name(), "FLIGHT_STATE_")
}

pub(crate) fn health_status(s: pb::HealthStatus) -> String {
    match s {
        pb::HealthStatus::Unspecified => "-".to_owned(),
        other => short(other.as_str_name(), "HEALTH_STATUS_"),
    }
}

pub(crate) fn issues(cf: &pb::Cf) -> String {
    let issues = cf.health.as_ref().map(|h| h.issues.join("; "));
    match issues {
        Some(s) if !s.is_empty() => s,
        _ => "no issues reported".to_owned(),
    }
}

pub(crate) fn dur_s(d: Option<&prost_types::Duration>) -> Option<f64> {
    d.map(|d| d.seconds as f64 + f64::from(d.nanos) * 1e-9)
}

/// RFC 3339, UTC, millisecond precision.
pub(crate) fn time(t: Option<&prost_types::Timestamp>) -> Value {
    match t {
        None => Value::Null,
        Some(t) => Value::String(rfc3339(t.seconds, t.nanos)),
    }
}

pub(crate) fn rfc3339(seconds: i64, nanos: i32) -> String {
    let days = seconds.div_euclid(86_400);
    let sod = seconds.rem_euclid(86_400);
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{:03}Z",
        sod / 3600,
        (sod / 60) % 60,
        sod % 60,
        nanos / 1_000_000
    )
}

pub(crate) fn vec3(v: Option<&pb::Vector3>) -> Value {
    match v {
        None => Value::Null,
        Some(v) => json!({"x": v.x, "y": v.y, "z": v.z}),
    }
}

pub(crate) fn cf(c: &pb::Cf) -> Value {
    let h = c.health.clone().unwrap_or_default();
    let link = h.link.unwrap_or_default();
    json!({
        "name": c.name,
        "uri": c.uri,
        "rigid_body": c.rigid_body,
        "groups": c.groups,
        "state": c.state().as_str_name(),
        "state_time": time(c.state_time.as_ref()),
        "health": {
            "status": h.status().as_str_name(),
            "issues": h.issues,
            "link": {
                "ack_rate": link.ack_rate,
                "retries_per_packet": link.retries_per_packet,
                "rssi_dbm": link.rssi_dbm,
                "downlink_rate_hz": link.downlink_rate_hz,
                "latency_s": dur_s(link.latency.as_ref()),
                "mocap_age_s": dur_s(link.mocap_age.as_ref()),
            },
            "battery": h.battery.as_ref().map(|b| json!({
                "voltage": b.voltage, "level": b.level, "charging": b.charging, "low": b.low,
            })),
        },
        "lease_holder": c.lease_holder,
        "agent": c.agent,
        "state_reason": c.state_reason,
        "reboots": c.reboots,
        "report_losses": c.report_losses,
        "gateway_uri": c.gateway_uri,
        "gateway": c.gateway.as_ref().map(gateway_stats),
        "federation": c.federation.as_ref().map(|f| json!({
            "host": f.host, "remote": f.remote, "reachable": f.reachable,
            "claimed_by": f.claimed_by, "state_age_s": dur_s(f.state_age.as_ref()),
        })),
    })
}

/// The gateway's counters of one Crazyflie, as JSON (field names as in the proto).
pub(crate) fn gateway_stats(g: &pb::GatewayStats) -> Value {
    json!({
        "clients": g.clients,
        "datagrams_in": g.datagrams_in,
        "not_allowed": g.not_allowed,
        "clients_refused": g.clients_refused,
        "refused": g.refused,
        "params_refused": g.params_refused,
        "requests_dropped": g.requests_dropped,
        "request_failures": g.request_failures,
        "sent": g.sent,
        "sent_dropped": g.sent_dropped,
        "events_lagged": g.events_lagged,
        "orphan_log_data": g.orphan_log_data,
    })
}

pub(crate) const GATEWAY_HEADER: &[&str] = &[
    "NAME",
    "GATEWAY",
    "CLIENTS",
    "IN",
    "SENT",
    "REFUSED",
    "PARAMS REFUSED",
    "NOT ALLOWED",
    "CLIENTS REFUSED",
    "REQ DROPPED",
    "REQ FAILED",
    "SENT DROPPED",
    "EVENTS LOST",
    "ORPHAN LOG",
];

/// `crazyctl gateway`: each Crazyflie's gateway port and counters; `-` where it has none.
pub(crate) fn gateway_table(cfs: &[pb::Cf]) -> String {
    let mut t = Table::new(GATEWAY_HEADER);
    for c in cfs {
        let mut row = vec![c.name.clone()];
        match (&c.gateway, c.gateway_uri.is_empty()) {
            (Some(g), false) => {
                row.push(c.gateway_uri.clone());
                row.extend(
                    [
                        u64::from(g.clients),
                        g.datagrams_in,
                        g.sent,
                        g.refused,
                        g.params_refused,
                        g.not_allowed,
                        g.clients_refused,
                        g.requests_dropped,
                        g.request_failures,
                        g.sent_dropped,
                        g.events_lagged,
                        g.orphan_log_data,
                    ]
                    .map(|v| v.to_string()),
                );
            }
            _ => row.extend((1..GATEWAY_HEADER.len()).map(|_| "-".to_owned())),
        }
        t.row(row);
    }
    t.render()
}

/// The status table's columns for one Crazyflie.
pub(crate) fn cf_row(c: &pb::Cf) -> Vec<String> {
    let h = c.health.clone().unwrap_or_default();
    let link = h.link.unwrap_or_default();
    let battery = h
        .battery
        .as_ref()
        .map_or("-".to_owned(), |b| format!("{:.2} V", b.voltage));
    let ack = if h.link.is_some() {
        format!("{:.0}%", link.ack_rate * 100.0)
    } else {
        "-".to_owned()
    };
    let mocap = dur_s(link.mocap_age.as_ref()).map_or("-".to_owned(), |a| format!("{a:.2} s"));
    let lease = if c.lease_holder.is_empty() {
        "-".to_owned()
    } else {
        c.lease_holder.clone()
    };
    let issues = if h.issues.is_empty() {
        String::new()
    } else {
        h.issues.join("; ")
    };
    vec![
        c.name.clone(),
        state(c.state()),
        health_status(h.status()),
        battery,
        ack,
        mocap,
        lease,
        c.reboots.to_string(),
        // Another federated host's vehicle has no URI here: where it is flown from instead.
        match &c.federation {
            Some(f) if f.remote => format!("remote: host {}", f.host),
            _ => c.uri.clone(),
        },
        if c.gateway_uri.is_empty() {
            "-".to_owned()
        } else {
            c.gateway_uri.clone()
        },
        issues,
    ]
}

pub(crate) const CF_HEADER: &[&str] = &[
    "NAME",
    "STATE",
    "HEALTH",
    "BATTERY",
    "ACK",
    "MOCAP AGE",
    "LEASE",
    "REBOOTS",
    "URI",
    "GATEWAY",
    "ISSUES",
];

pub(crate) fn cf_table(cfs: &[pb::Cf]) -> String {
    let mut t = Table::new(CF_HEADER);
    for c in cfs {
        t.row(cf_row(c));
    }
    t.render()
}

pub(crate) fn recording(r: &pb::RecordingInfo) -> Value {
    json!({
        "active": r.active,
        "path": r.path,
        "files": r.files,
        "start_time": time(r.start_time.as_ref()),
        "duration_s": dur_s(r.duration.as_ref()),
        "size_bytes": r.size_bytes,
        "messages": r.messages,
        "marks": r.marks,
        "stop_reason": r.stop_reason().as_str_name(),
        "error": r.error,
    })
}

/// `crazyctl record status`'s lines for the live view: the totals, then one line per viewer.
pub(crate) fn live_view(v: &pb::LiveViewInfo) -> String {
    let mut out = format!(
        "live view: {}\n  viewers {}, {} messages published, {} events dropped, \
         {} frames dropped for slow viewers, {} refused, {} disconnected\n",
        v.url, v.clients, v.published, v.dropped, v.viewer_dropped, v.refused, v.disconnected_slow
    );
    for w in &v.viewers {
        out.push_str(&format!(
            "  {}: {} subscriptions, {} sent, {} dropped\n",
            w.addr, w.subscriptions, w.sent, w.dropped
        ));
    }
    out
}

pub(crate) fn link_model(m: &pb::LinkModel) -> Value {
    json!({
        "delay_s": dur_s(m.delay.as_ref()),
        "jitter_s": dur_s(m.jitter.as_ref()),
        "loss": m.loss,
        "burst": m.burst.as_ref().map(|b| json!({
            "p_good_to_bad": b.p_good_to_bad, "p_bad_to_good": b.p_bad_to_good,
            "loss_good": b.loss_good, "loss_bad": b.loss_bad,
        })),
        "duplicate": m.duplicate,
        "bandwidth_bps": m.bandwidth_bps,
        "queue_packets": m.queue_packets,
    })
}

pub(crate) fn names(v: &[String]) -> String {
    if v.is_empty() {
        "(none)".to_owned()
    } else {
        v.join(", ")
    }
}

#[cfg(test)]
mod tests {

    #[test]
    fn the_live_view_shows_each_viewers_drops() {
        let v = pb::LiveViewInfo {
            url: "ws://127.0.0.1:8765".into(),
            clients: 2,
            published: 100,
            dropped: 1,
            viewer_dropped: 40,
            refused: 3,
            disconnected_slow: 0,
            viewers: vec![
                pb::LiveViewer {
                    addr: "127.0.0.1:5000".into(),
                    subscriptions: 4,
                    sent: 60,
                    dropped: 40,
                },
                pb::LiveViewer {
                    addr: "127.0.0.1:5001".into(),
                    subscriptions: 1,
                    sent: 100,
                    dropped: 0,
                },
            ],
        };
        let text = live_view(&v);
        assert!(
            text.contains("40 frames dropped for slow viewers, 3 refused"),
            "{text}"
        );
        assert!(
            text.contains("127.0.0.1:5000: 4 subscriptions, 60 sent, 40 dropped"),
            "{text}"
        );
        assert_eq!(text.lines().count(), 4, "{text}");
    }
    use super::*;

    #[test]
    fn rfc3339_known_instants() {
        assert_eq!(rfc3339(0, 0), "1970-01-01T00:00:00.000Z");
        assert_eq!(rfc3339(951_782_400, 5_000_000), "2000-02-29T00:00:00.005Z");
        assert_eq!(
            rfc3339(1_798_761_599, 999_999_999),
            "2026-12-31T23:59:59.999Z"
        );
    }

    #[test]
    fn short_names() {
        assert_eq!(state(pb::FlightState::TakingOff), "taking-off");
        assert_eq!(health_status(pb::HealthStatus::Unspecified), "-");
    }

    #[test]
    fn a_crazyflies_reboots_are_in_its_row_and_its_json() {
        let c = pb::Cf {
            name: "cf1".into(),
            reboots: 2,
            report_losses: 3,
            ..Default::default()
        };
        let row = cf_row(&c);
        let at = CF_HEADER
            .iter()
            .position(|h| *h == "REBOOTS")
            .expect("a REBOOTS column");
        assert_eq!(row.len(), CF_HEADER.len());
        assert_eq!(row[at], "2");
        let v = cf(&c);
        assert_eq!(
            (v["reboots"].as_u64(), v["report_losses"].as_u64()),
            (Some(2), Some(3))
        );
    }

    #[test]
    fn a_remote_crazyflie_shows_its_host_for_a_uri_and_in_the_json() {
        let mut c = pb::Cf {
            name: "cf5".into(),
            uri: "sim://1".into(),
            ..Default::default()
        };
        let at = CF_HEADER
            .iter()
            .position(|h| *h == "URI")
            .expect("a URI column");
        assert_eq!(cf_row(&c)[at], "sim://1");
        assert!(cf(&c)["federation"].is_null());
        c.uri.clear();
        c.federation = Some(pb::FederationInfo {
            host: "ground-c".into(),
            remote: true,
            reachable: false,
            ..Default::default()
        });
        assert_eq!(cf_row(&c)[at], "remote: host ground-c");
        let f = &cf(&c)["federation"];
        assert_eq!(
            (&f["host"], &f["reachable"]),
            (&json!("ground-c"), &json!(false))
        );
    }

    #[test]
    fn the_gateway_uri_is_a_column_and_in_the_json() {
        let mut c = pb::Cf {
            name: "cf1".into(),
            ..Default::default()
        };
        let at = CF_HEADER
            .iter()
            .position(|h| *h == "GATEWAY")
            .expect("a GATEWAY column");
        assert_eq!(cf_row(&c)[at], "-");
        c.gateway_uri = "udp://127.0.0.1:19850".into();
        assert_eq!(cf_row(&c)[at], "udp://127.0.0.1:19850");
        assert_eq!(cf(&c)["gateway_uri"], "udp://127.0.0.1:19850");
    }

    #[test]
    fn the_gateway_counters_are_a_table_and_in_the_json() {
        let mut c = pb::Cf {
            name: "cf1".into(),
            ..Default::default()
        };
        let none = gateway_table(std::slice::from_ref(&c));
        let row: Vec<&str> = none.lines().nth(1).unwrap().split_whitespace().collect();
        assert_eq!(row.len(), GATEWAY_HEADER.len(), "{none}");
        assert!(row[1..].iter().all(|c| *c == "-"), "{none}");
        assert!(cf(&c)["gateway"].is_null());
        c.gateway_uri = "udp://127.0.0.1:19850".into();
        c.gateway = Some(pb::GatewayStats {
            clients: 2,
            params_refused: 7,
            ..Default::default()
        });
        let text = gateway_table(std::slice::from_ref(&c));
        let row: Vec<&str> = text.lines().nth(1).unwrap().split_whitespace().collect();
        assert_eq!(row.len(), GATEWAY_HEADER.len(), "{text}");
        assert_eq!(
            (row[1], row[2], row[6]),
            ("udp://127.0.0.1:19850", "2", "7")
        );
        assert_eq!(cf(&c)["gateway"]["params_refused"], 7);
    }

    #[test]
    fn table_aligns_columns() {
        let mut t = Table::new(&["A", "LONG"]);
        t.row(vec!["xyz".into(), "1".into()]);
        assert_eq!(t.render(), "A    LONG\nxyz  1\n");
    }
}
