//! `crazyctl crtp`: decode hex to readable packets, and encode packets from fields.
//!
//! Both directions go through the `crtp` crate's serde form of [`crtp::Message`]:
//! `{"service": "...", "kind": "...", <fields>}`. Field names end in their unit
//! (`x_m`, `yaw_deg`, `period_ms`); the inspector splits that suffix off for display.

use std::io::{BufRead, Write};

use anyhow::{anyhow, Context};
use clap::{Args, Subcommand, ValueEnum};
use crtp::log::Log;
use crtp::param::Param;
use crtp::value::{decode_log_values, LogType, ParamKind, ParamValue};
use crtp::{Direction, Message};
use serde_json::{Map, Value};

use crate::CliError;

#[derive(Debug, Subcommand)]
pub(crate) enum CrtpCommand {
    /// Decode packets given as hex (header byte first), one argument per packet.
    Decode(DecodeArgs),
    /// Encode one packet from its kind and fields, and print it as hex.
    ///
    /// KIND is `service.kind`, e.g. `generic_setpoint.position`, followed by `--field value`
    /// pairs: `crazyctl crtp encode generic_setpoint.position --x_m 1 --y_m 0 --z_m 0.5
    /// --yaw_deg 0`. Values are JSON literals where they parse as one (numbers, true/false,
    /// arrays, objects), otherwise strings; quote a hex string that looks like a number
    /// (`--payload '"1234"'`). Dotted names set nested fields (`--items.0.id 7`).
    /// With KIND `-`, reads one JSON message per line from standard input (the `message`
    /// object that `decode --json` prints) and prints one hex line for each.
    Encode(EncodeArgs),
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum Dir {
    /// Ground station to Crazyflie.
    Up,
    /// Crazyflie to ground station.
    Down,
}

impl From<Dir> for Direction {
    fn from(d: Dir) -> Direction {
        match d {
            Dir::Up => Direction::Uplink,
            Dir::Down => Direction::Downlink,
        }
    }
}

#[derive(Debug, Args)]
pub(crate) struct DecodeArgs {
    /// Packets as hex; spaces, `:` and a `0x` prefix are allowed inside one argument.
    #[arg(required = true)]
    hex: Vec<String>,
    /// Which way the packets travel: requests and replies share channels.
    #[arg(long, short = 'd', value_enum, default_value = "up")]
    direction: Dir,
    /// Print one JSON object per packet instead of text: crazyctl's global `--json`.
    #[arg(skip)]
    json: bool,
    /// Variable types of a log block (comma-separated: u8,u16,u32,i8,i16,i32,f32,fp16), to
    /// decode log data packets into typed values.
    #[arg(long, value_delimiter = ',')]
    log_types: Vec<String>,
    /// Type of the parameter in param read/write packets (u8..u64, i8..i64, fp16, f32, f64),
    /// to decode their value bytes.
    #[arg(long)]
    param_type: Option<String>,
}

#[derive(Debug, Args)]
pub(crate) struct EncodeArgs {
    /// `service.kind`, or `-` to read JSON messages from standard input.
    kind: String,
    /// `--field value` pairs.
    #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
    fields: Vec<String>,
}

pub(crate) fn run(cmd: CrtpCommand, json: bool) -> Result<(), CliError> {
    match cmd {
        CrtpCommand::Decode(mut args) => {
            args.json = json;
            decode(args)
        }
        CrtpCommand::Encode(args) => encode(args),
    }
}

fn decode(args: DecodeArgs) -> Result<(), CliError> {
    let log_types = args
        .log_types
        .iter()
        .map(|t| parse_named::<LogType>(t, "log type"))
        .collect::<anyhow::Result<Vec<_>>>()
        .map_err(CliError::usage)?;
    let param_kind = args
        .param_type
        .as_deref()
        .map(|t| parse_named::<ParamKind>(t, "param type"))
        .transpose()
        .map_err(CliError::usage)?;
    let mut out = std::io::stdout().lock();
    for text in &args.hex {
        let bytes = parse_hex(text).map_err(CliError::usage)?;
        let msg = Message::decode(args.direction.into(), &bytes)
            .map_err(|e| CliError::usage(anyhow!("invalid packet {}: {e}", to_hex(&bytes))))?;
        let mut view = PacketView::new(&bytes, &msg).map_err(CliError::usage)?;
        view.add_typed_values(&msg, &log_types, param_kind)
            .map_err(|e| CliError::usage(anyhow!("packet {}: {e}", to_hex(&bytes))))?;
        let line = if args.json {
            view.to_json().to_string()
        } else {
            view.to_text()
        };
        writeln!(out, "{line}").map_err(CliError::io)?;
    }
    Ok(())
}

fn encode(args: EncodeArgs) -> Result<(), CliError> {
    let mut out = std::io::stdout().lock();
    if args.kind == "-" {
        if !args.fields.is_empty() {
            return Err(CliError::usage(anyhow!(
                "`encode -` reads messages from standard input and takes no fields"
            )));
        }
        for (n, line) in std::io::stdin().lock().lines().enumerate() {
            let line = line.map_err(CliError::io)?;
            if line.trim().is_empty() {
                continue;
            }
            let value: Value = serde_json::from_str(&line)
                .with_context(|| format!("line {}: not JSON", n + 1))
                .map_err(CliError::usage)?;
            let hex = encode_value(value)
                .with_context(|| format!("line {}", n + 1))
                .map_err(CliError::usage)?;
            writeln!(out, "{hex}").map_err(CliError::io)?;
        }
        return Ok(());
    }
    let value = build_message(&args.kind, &args.fields).map_err(CliError::usage)?;
    let hex = encode_value(value).map_err(CliError::usage)?;
    writeln!(out, "{hex}").map_err(CliError::io)
}

fn encode_value(value: Value) -> anyhow::Result<String> {
    let msg: Message = serde_json::from_value(value).map_err(|e| anyhow!("{e}"))?;
    let bytes = msg.to_bytes().map_err(|e| anyhow!("cannot encode: {e}"))?;
    Ok(to_hex(&bytes))
}

/// Turn `service.kind` and `--field value` pairs into the serde form of a message.
fn build_message(kind: &str, fields: &[String]) -> anyhow::Result<Value> {
    let (service, kind) = match kind.split_once('.') {
        Some((s, k)) => (s, Some(k)),
        None => (kind, None),
    };
    let mut root = Map::new();
    root.insert("service".into(), Value::String(service.into()));
    if let Some(k) = kind {
        root.insert("kind".into(), Value::String(k.into()));
    }
    let mut root = Value::Object(root);
    let mut it = fields.iter();
    while let Some(arg) = it.next() {
        let name = arg
            .strip_prefix("--")
            .ok_or_else(|| anyhow!("expected `--field value`, got `{arg}`"))?;
        let (name, raw) = match name.split_once('=') {
            Some((n, v)) => (n, v.to_string()),
            None => {
                let v = it
                    .next()
                    .ok_or_else(|| anyhow!("field `--{name}` has no value"))?;
                (name, v.clone())
            }
        };
        if name.is_empty() {
            return Err(anyhow!("empty field name"));
        }
        let value = serde_json::from_str(&raw).unwrap_or(Value::String(raw));
        set_path(&mut root, name, value)?;
    }
    Ok(root)
}

/// Set `a.0.b = value`, creating objects and arrays on the way.
fn set_path(root: &mut Value, path: &str, value: Value) -> anyhow::Result<()> {
    let mut cur = root;
    let mut parts = path.split('.').peekable();
    while let Some(part) = parts.next() {
        let last = parts.peek().is_none();
        let next_is_index = parts.peek().is_some_and(|p| p.parse::<usize>().is_ok());
        let fresh = || {
            if next_is_index {
                Value::Array(Vec::new())
            } else {
                Value::Object(Map::new())
            }
        };
        cur = match cur {
            Value::Object(map) => {
                if last {
                    map.insert(part.to_string(), value);
                    return Ok(());
                }
                map.entry(part.to_string()).or_insert_with(fresh)
            }
            Value::Array(items) => {
                let i: usize = part
                    .parse()
                    .map_err(|_| anyhow!("`{part}` in `{path}` should be an index"))?;
                if i > items.len() {
                    return Err(anyhow!(
                        "`{path}`: index {i} skips elements; give them in order"
                    ));
                }
                if i == items.len() {
                    items.push(if last { Value::Null } else { fresh() });
                }
                let slot = items
                    .get_mut(i)
                    .ok_or_else(|| anyhow!("`{path}`: bad index"))?;
                if last {
                    *slot = value;
                    return Ok(());
                }
                slot
            }
            _ => return Err(anyhow!("`{path}`: `{part}` is not a container")),
        };
    }
    Ok(())
}

/// A decoded packet, ready to print.
struct PacketView {
    hex: String,
    port: u8,
    channel: u8,
    service: String,
    kind: Option<String>,
    fields: Vec<Field>,
    message: Value,
}

struct Field {
    name: String,
    value: Value,
    unit: Option<&'static str>,
}

impl PacketView {
    fn new(bytes: &[u8], msg: &Message) -> anyhow::Result<PacketView> {
        let (port, channel) = msg.port_channel();
        let message = serde_json::to_value(msg).context("serializing the message")?;
        let mut service = String::new();
        let mut kind = None;
        let mut fields = Vec::new();
        if let Value::Object(map) = &message {
            for (k, v) in map {
                match k.as_str() {
                    "service" => service = v.as_str().unwrap_or_default().to_string(),
                    "kind" => kind = v.as_str().map(str::to_string),
                    _ => flatten(k, v, &mut fields),
                }
            }
        }
        Ok(PacketView {
            hex: to_hex(bytes),
            port: port.get(),
            channel: channel.get(),
            service,
            kind,
            fields,
            message,
        })
    }

    /// Log data and param values are bytes until the TOC says their types; with the types
    /// given on the command line, show them as typed values too.
    fn add_typed_values(
        &mut self,
        msg: &Message,
        log_types: &[LogType],
        param_kind: Option<ParamKind>,
    ) -> anyhow::Result<()> {
        match msg {
            Message::Log(Log::Data { values, .. }) if !log_types.is_empty() => {
                let decoded = decode_log_values(log_types, values).map_err(|e| anyhow!("{e}"))?;
                for (i, v) in decoded.iter().enumerate() {
                    self.fields.push(Field {
                        name: format!("value.{i}.{}", json_name(&v.log_type())),
                        value: inner_value(v),
                        unit: None,
                    });
                }
            }
            Message::Param(
                Param::ReadReply { value, .. }
                | Param::Write { value, .. }
                | Param::WriteReply { value, .. }
                | Param::ValueUpdated { value, .. },
            ) => {
                if let Some(kind) = param_kind {
                    let v = ParamValue::decode(kind, value).map_err(|e| anyhow!("{e}"))?;
                    self.fields.push(Field {
                        name: format!("value.{}", json_name(&kind)),
                        value: inner_value(&v),
                        unit: None,
                    });
                }
            }
            _ => {}
        }
        Ok(())
    }

    fn to_json(&self) -> Value {
        let fields: Vec<Value> = self
            .fields
            .iter()
            .map(|f| {
                serde_json::json!({
                    "name": f.name,
                    "value": f.value,
                    "unit": f.unit,
                })
            })
            .collect();
        serde_json::json!({
            "hex": self.hex,
            "port": self.port,
            "channel": self.channel,
            "service": self.service,
            "kind": self.kind,
            "fields": fields,
            "message": self.message,
        })
    }

    fn to_text(&self) -> String {
        let mut s = format!(
            "{}  port {} ch {}  {}",
            self.hex, self.port, self.channel, self.service
        );
        if let Some(k) = &self.kind {
            s.push('.');
            s.push_str(k);
        }
        for f in &self.fields {
            let v = match &f.value {
                Value::String(t) => format!("{t:?}"),
                Value::Number(n) if n.is_f64() => short_float(n.as_f64().unwrap_or(f64::NAN)),
                other => other.to_string(),
            };
            s.push_str(&format!("\n  {}: {v}", f.name));
            if let Some(u) = f.unit {
                s.push(' ');
                s.push_str(u);
            }
        }
        s
    }
}

/// Flatten nested objects and arrays into dotted names, leaf by leaf.
fn flatten(name: &str, v: &Value, out: &mut Vec<Field>) {
    match v {
        Value::Object(map) if !map.is_empty() => {
            for (k, inner) in map {
                flatten(&format!("{name}.{k}"), inner, out);
            }
        }
        Value::Array(items) if !items.is_empty() && items.iter().any(Value::is_object) => {
            for (i, inner) in items.iter().enumerate() {
                flatten(&format!("{name}.{i}"), inner, out);
            }
        }
        _ => {
            let (base, unit) = split_unit(name);
            out.push(Field {
                name: base.to_string(),
                value: v.clone(),
                unit,
            });
        }
    }
}

/// Unit suffixes used by the `crtp` crate's field names, and how to print them.
const UNITS: &[(&str, &str)] = &[
    ("_mps2", "m/s²"),
    ("_mmps2", "mm/s²"),
    ("_mmps", "mm/s"),
    ("_mradps", "mrad/s"),
    ("_radps", "rad/s"),
    ("_mps", "m/s"),
    ("_dps", "deg/s"),
    ("_deg", "deg"),
    ("_rad", "rad"),
    ("_mm", "mm"),
    ("_m", "m"),
    ("_ms", "ms"),
    ("_us", "µs"),
    ("_s", "s"),
    ("_hz", "Hz"),
    ("_mv", "mV"),
    ("_v", "V"),
    ("_dbm", "dBm"),
    ("_pct", "%"),
    ("_bytes", "bytes"),
];

fn split_unit(name: &str) -> (&str, Option<&'static str>) {
    let leaf_start = name.rfind('.').map_or(0, |i| i + 1);
    let leaf = name.get(leaf_start..).unwrap_or(name);
    for (suffix, unit) in UNITS {
        if let Some(stem) = leaf.strip_suffix(suffix) {
            if !stem.is_empty() {
                let cut = name.len() - suffix.len();
                return (name.get(..cut).unwrap_or(name), Some(unit));
            }
        }
    }
    (name, None)
}

/// Most wire floats are f32: print them at f32 precision (0.3, not 0.30000001192092896).
fn short_float(x: f64) -> String {
    let narrow = x as f32;
    if f64::from(narrow) == x {
        format!("{narrow:?}")
    } else {
        format!("{x:?}")
    }
}

/// Parse a type name through its serde form (`"f32"`, `"u16"`, …).
fn parse_named<T: serde::de::DeserializeOwned>(name: &str, what: &str) -> anyhow::Result<T> {
    serde_json::from_value(Value::String(name.trim().to_string()))
        .map_err(|_| anyhow!("unknown {what} `{name}`"))
}

/// The number inside a typed value's serde form (`{"type": "f32", "value": 0.1}` or
/// `{"f32": 0.1}`), so f32 values print at f32 precision.
fn inner_value<T: serde::Serialize>(v: &T) -> Value {
    match serde_json::to_value(v) {
        Ok(Value::Object(map)) => match map.get("value") {
            Some(inner) => inner.clone(),
            None => map.values().next().cloned().unwrap_or(Value::Null),
        },
        Ok(other) => other,
        Err(_) => Value::Null,
    }
}

/// The serde name of a unit-like enum value.
fn json_name<T: serde::Serialize>(v: &T) -> String {
    match serde_json::to_value(v) {
        Ok(Value::String(s)) => s,
        _ => String::from("?"),
    }
}

fn parse_hex(text: &str) -> anyhow::Result<Vec<u8>> {
    let t = text.trim();
    let t = t
        .strip_prefix("0x")
        .or_else(|| t.strip_prefix("0X"))
        .unwrap_or(t);
    let digits: String = t
        .chars()
        .filter(|c| !c.is_whitespace() && *c != ':')
        .collect();
    if digits.is_empty() {
        return Err(anyhow!("invalid hex `{text}`: no digits"));
    }
    if !digits.len().is_multiple_of(2) {
        return Err(anyhow!(
            "invalid hex `{text}`: odd number of digits ({})",
            digits.len()
        ));
    }
    let mut out = Vec::with_capacity(digits.len() / 2);
    for i in (0..digits.len()).step_by(2) {
        let pair = digits.get(i..i + 2).unwrap_or_default();
        let b = u8::from_str_radix(pair, 16)
            .map_err(|_| anyhow!("invalid hex `{text}`: `{pair}` is not a hex byte"))?;
        out.push(b);
    }
    Ok(out)
}

fn to_hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hex_parsing() {
        assert_eq!(parse_hex("0x3c 01:02").unwrap(), vec![0x3c, 1, 2]);
        assert!(parse_hex("3").is_err());
        assert!(parse_hex("zz").is_err());
        assert!(parse_hex("").is_err());
    }

    #[test]
    fn unit_suffixes() {
        assert_eq!(split_unit("x_m"), ("x", Some("m")));
        assert_eq!(split_unit("period_ms"), ("period", Some("ms")));
        assert_eq!(split_unit("items.0.x_mm"), ("items.0.x", Some("mm")));
        assert_eq!(split_unit("block_id"), ("block_id", None));
        assert_eq!(split_unit("_m"), ("_m", None));
    }

    #[test]
    fn dotted_fields_build_nested_values() {
        let v = build_message(
            "a.b",
            &[
                "--items.0.id".into(),
                "7".into(),
                "--items.1.id=8".into(),
                "--name".into(),
                "x".into(),
            ],
        )
        .unwrap();
        assert_eq!(
            v,
            serde_json::json!({"service":"a","kind":"b","items":[{"id":7},{"id":8}],"name":"x"})
        );
        assert!(build_message("a", &["--items.1.id".into(), "1".into()]).is_err());
        assert!(build_message("a", &["items".into()]).is_err());
        assert!(build_message("a", &["--x".into()]).is_err());
    }
}
