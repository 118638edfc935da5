//! `param list|get|set`.

use clap::{Args, Subcommand};
use radiod_api::v1 as pb;
use serde_json::json;

use super::{print_json, print_text, render, rpc, target, CmdLease, Conn, LeaseArgs};
use crate::CliError;

#[derive(Debug, Subcommand)]
pub(crate) enum ParamCommand {
    /// Print a Crazyflie's parameter TOC.
    List {
        /// The Crazyflie.
        cf: String,
    },
    /// Read one parameter (a fresh read from the Crazyflie).
    Get {
        /// The Crazyflie.
        cf: String,
        /// "group.name".
        #[arg(value_parser = param_name)]
        name: String,
    },
    /// Write one parameter on one or more Crazyflies (needs a lease).
    Set(SetArgs),
}

#[derive(Debug, Args)]
#[command(allow_negative_numbers = true)]
pub(crate) struct SetArgs {
    /// "group.name".
    #[arg(value_parser = param_name)]
    name: String,
    /// The value: an integer for integer parameters, a number for float ones.
    value: String,
    /// Crazyflies: names, `@GROUP` or `all`.
    #[arg(required = true, num_args = 1..)]
    target: Vec<String>,
    #[command(flatten)]
    lease: LeaseArgs,
}

/// A parameter name is `group.name`. Checked before connecting, so that `param set cf1 x.y 1`
/// (the order of `param get`) is a usage error that says the order, not a NOT_FOUND about "1".
fn param_name(s: &str) -> Result<String, String> {
    match s.split_once('.') {
        Some((g, n)) if !g.is_empty() && !n.is_empty() => Ok(s.to_owned()),
        _ => Err(
            "not a parameter name (group.name, e.g. comp.k1); `param get` takes CF NAME, \
                  `param set` takes NAME VALUE TARGET..."
                .to_owned(),
        ),
    }
}

fn value_json(v: Option<&pb::ParamValue>) -> serde_json::Value {
    use pb::param_value::Kind;
    match v.and_then(|v| v.kind.as_ref()) {
        Some(Kind::Integer(i)) => json!(i),
        Some(Kind::Unsigned(u)) => json!(u),
        Some(Kind::Real(r)) => json!(r),
        None => serde_json::Value::Null,
    }
}

fn type_name(t: pb::ParamType) -> String {
    render::short(t.as_str_name(), "PARAM_TYPE_")
}

/// Parse `text` for a parameter of type `t`.
fn parse_value(t: pb::ParamType, text: &str) -> Result<pb::ParamValue, CliError> {
    use pb::param_value::Kind;
    use pb::ParamType as T;
    let bad = |what: &str| {
        CliError::usage(anyhow::anyhow!(
            "{text:?} is not {what} (the parameter is {})",
            type_name(t)
        ))
    };
    let kind = match t {
        T::Fp16 | T::Float | T::Double => {
            Kind::Real(text.parse::<f64>().map_err(|_| bad("a number"))?)
        }
        T::Uint64 => match text.parse::<i64>() {
            Ok(i) => Kind::Integer(i),
            Err(_) => Kind::Unsigned(text.parse::<u64>().map_err(|_| bad("an integer"))?),
        },
        _ => Kind::Integer(text.parse::<i64>().map_err(|_| bad("an integer"))?),
    };
    Ok(pb::ParamValue { kind: Some(kind) })
}

pub(crate) async fn run(conn: &Conn, cmd: ParamCommand) -> Result<(), CliError> {
    match cmd {
        ParamCommand::List { cf } => {
            let toc = conn
                .params()
                .get_param_toc(pb::GetParamTocRequest { cf })
                .await
                .map_err(rpc("GetParamToc"))?
                .into_inner();
            if conn.json {
                return print_json(&json!({
                    "crc": toc.crc,
                    "params": toc.params.iter().map(|p| json!({
                        "name": p.name, "id": p.id, "type": p.r#type().as_str_name(),
                        "read_only": p.read_only, "persistent": p.persistent,
                    })).collect::<Vec<_>>(),
                }));
            }
            let mut t = render::Table::new(&["ID", "NAME", "TYPE", "ACCESS"]);
            for p in &toc.params {
                t.row(vec![
                    p.id.to_string(),
                    p.name.clone(),
                    type_name(p.r#type()),
                    if p.read_only { "ro" } else { "rw" }.to_owned(),
                ]);
            }
            print_text(&t.render())
        }
        ParamCommand::Get { cf, name } => {
            let r = conn
                .params()
                .get_param(pb::GetParamRequest {
                    cf: cf.clone(),
                    name: name.clone(),
                })
                .await
                .map_err(rpc("GetParam"))?
                .into_inner();
            let v = value_json(r.value.as_ref());
            if conn.json {
                print_json(&json!({"cf": cf, "name": name, "value": v,
                    "type": r.r#type().as_str_name()}))
            } else {
                print_text(&format!("{v}\n"))
            }
        }
        ParamCommand::Set(a) => set(conn, a).await,
    }
}

async fn set(conn: &Conn, a: SetArgs) -> Result<(), CliError> {
    let t = target(&a.target)?;
    // The value's kind follows the parameter's type in the TOC (of the first Crazyflie:
    // radiod checks every one against its own TOC before writing).
    let first = conn
        .list_cfs(Some(t.clone()))
        .await?
        .into_iter()
        .next()
        .map(|c| c.name)
        .ok_or_else(|| CliError {
            code: 4,
            error: anyhow::anyhow!("the target names no Crazyflie"),
        })?;
    let toc = conn
        .params()
        .get_param_toc(pb::GetParamTocRequest { cf: first })
        .await
        .map_err(rpc("GetParamToc"))?
        .into_inner();
    let ty = toc
        .params
        .iter()
        .find(|p| p.name == a.name)
        .map(|p| p.r#type())
        .ok_or_else(|| CliError {
            code: 3,
            error: anyhow::anyhow!("no parameter named {:?}", a.name),
        })?;
    let value = parse_value(ty, &a.value)?;
    let lease = CmdLease::take(conn, &a.lease, &t).await?;
    let r = conn
        .params()
        .set_params(pb::SetParamsRequest {
            target: Some(t),
            lease_id: lease.id.clone(),
            assignments: vec![pb::ParamAssignment {
                name: a.name.clone(),
                value: Some(value),
            }],
        })
        .await
        .map_err(rpc("SetParams"));
    lease.finish().await?;
    let names = r?.into_inner().names;
    if conn.json {
        print_json(&json!({"names": names, "name": a.name}))
    } else {
        print_text(&format!("{} set on {}\n", a.name, render::names(&names)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_follow_the_type() {
        use pb::param_value::Kind;
        let v = parse_value(pb::ParamType::Float, "1").unwrap();
        assert_eq!(v.kind, Some(Kind::Real(1.0)));
        let v = parse_value(pb::ParamType::Uint8, "3").unwrap();
        assert_eq!(v.kind, Some(Kind::Integer(3)));
        assert!(parse_value(pb::ParamType::Uint8, "1.5").is_err());
        let v = parse_value(pb::ParamType::Uint64, "18446744073709551615").unwrap();
        assert_eq!(v.kind, Some(Kind::Unsigned(u64::MAX)));
    }
}
