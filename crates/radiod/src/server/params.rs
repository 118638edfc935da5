//! `radiod.v1.Params`: the parameter TOC (from the session's startup report, never a fresh
//! download), reads and writes (CRTP port 2 channels 1 and 2).
//!
//! Every read and write is one request through the Crazyflie's scheduler
//! ([`crate::scheduler::SchedulerHandle::request`]) with [`PARAM_REQUEST`]'s timeout and
//! retries, so a call ends within about half a second even on a dead link. Values are checked
//! against the TOC type before anything is sent: an integer out of range, a fraction for an
//! integer, a non-finite float and a read-only parameter are INVALID_ARGUMENT (a read-only
//! write would get no reply from the firmware at all).

use std::sync::Arc;
use std::time::Duration;

use crtp::message::{Message, Service};
use crtp::param::Param;
use crtp::value::{ParamKind, ParamType, ParamValue};
use crtp::Direction;
use radiod_api::v1 as pb;
use radiod_api::v1::params_server::Params;
use tonic::{Request, Response, Status};

use super::convert::{required_cf, resolve};
use super::Api;
use crate::federation::forward::forward_or_return;
use crate::fleet::{InitReport, SessionHandle, SessionState};
use crate::scheduler::{ReplyMatcher, RequestError, RequestOptions};

/// Timeout and retries of one parameter read or write: a reply can wait behind a full
/// downlink queue of log data, so more patient than startup's; a dead link still ends the
/// call within about 1.3 s.
pub const PARAM_REQUEST: RequestOptions = RequestOptions {
    timeout: Duration::from_millis(250),
    retries: 4,
};

/// The most writes one SetParams may carry.
pub const MAX_ASSIGNMENTS: usize = 256;

#[derive(Debug, Clone)]
pub struct ParamsService {
    api: Api,
}

impl ParamsService {
    pub fn new(api: Api) -> ParamsService {
        ParamsService { api }
    }
}

/// The session of `name` and its startup report, if the TOCs are known; else the status the
/// protos give (NOT_FOUND, FAILED_PRECONDITION while connecting, UNAVAILABLE when lost).
pub fn ready_session(api: &Api, name: &str) -> Result<(SessionHandle, Arc<InitReport>), Status> {
    required_cf(name)?;
    let h = api
        .daemon
        .session(name)
        .map_err(super::convert::session_status)?;
    match h.state() {
        SessionState::Connecting | SessionState::Initializing => {
            return Err(Status::failed_precondition(format!(
                "{name} is still connecting: its TOCs are not known yet"
            )))
        }
        SessionState::Lost => {
            return Err(Status::unavailable(format!("{name}: the link is lost")));
        }
        _ => {}
    }
    let report = h.init_report().ok_or_else(|| {
        Status::failed_precondition(format!("{name} has not finished its startup"))
    })?;
    Ok((h, report))
}

/// A scheduler request's failure as a status.
pub fn request_status(name: &str, what: &str, e: RequestError) -> Status {
    match e {
        // A Crazyflie queues its replies behind its log and computation packets (one FIFO):
        // on a saturated link, that backlog is the usual reason.
        RequestError::Timeout { .. } => Status::unavailable(format!(
            "{name}: {what}: {e} (replies wait behind the Crazyflie's log and computation \
             data: if this repeats, lower their rates or use fewer Crazyflies per radio)"
        )),
        RequestError::LinkLost
        | RequestError::Removed
        | RequestError::Shutdown
        | RequestError::UnknownCf
        | RequestError::Busy => Status::unavailable(format!("{name}: {what}: {e}")),
        RequestError::Invalid(_) => Status::internal(format!("{name}: {what}: {e}")),
    }
}

pub fn type_to_pb(kind: ParamKind) -> pb::ParamType {
    match kind {
        ParamKind::U8 => pb::ParamType::Uint8,
        ParamKind::U16 => pb::ParamType::Uint16,
        ParamKind::U32 => pb::ParamType::Uint32,
        ParamKind::U64 => pb::ParamType::Uint64,
        ParamKind::I8 => pb::ParamType::Int8,
        ParamKind::I16 => pb::ParamType::Int16,
        ParamKind::I32 => pb::ParamType::Int32,
        ParamKind::I64 => pb::ParamType::Int64,
        ParamKind::Fp16 => pb::ParamType::Fp16,
        ParamKind::F32 => pb::ParamType::Float,
        ParamKind::F64 => pb::ParamType::Double,
    }
}

/// A firmware value as the API carries it.
pub fn value_to_pb(v: ParamValue) -> pb::ParamValue {
    use pb::param_value::Kind;
    let kind = match v {
        ParamValue::U8(x) => Kind::Integer(i64::from(x)),
        ParamValue::U16(x) => Kind::Integer(i64::from(x)),
        ParamValue::U32(x) => Kind::Integer(i64::from(x)),
        ParamValue::U64(x) => Kind::Unsigned(x),
        ParamValue::I8(x) => Kind::Integer(i64::from(x)),
        ParamValue::I16(x) => Kind::Integer(i64::from(x)),
        ParamValue::I32(x) => Kind::Integer(i64::from(x)),
        ParamValue::I64(x) => Kind::Integer(x),
        ParamValue::Fp16(x) | ParamValue::F32(x) => Kind::Real(f64::from(x)),
        ParamValue::F64(x) => Kind::Real(x),
    };
    pb::ParamValue { kind: Some(kind) }
}

/// An API value for a parameter of `kind`, checked (module docs).
#[allow(clippy::cast_precision_loss)]
pub fn value_from_pb(
    name: &str,
    kind: ParamKind,
    v: Option<&pb::ParamValue>,
) -> Result<ParamValue, Status> {
    use pb::param_value::Kind;
    let bad = |why: String| Status::invalid_argument(format!("{name}: {why}"));
    let range = |v: &dyn std::fmt::Display| {
        bad(format!(
            "{v} does not fit a {}",
            type_to_pb(kind).as_str_name()
        ))
    };
    let v = v
        .and_then(|v| v.kind)
        .ok_or_else(|| bad("a value is required".into()))?;
    macro_rules! int {
        ($x:expr, $variant:ident, $t:ty) => {
            <$t>::try_from($x)
                .map(ParamValue::$variant)
                .map_err(|_| range(&$x))
        };
    }
    match (v, kind.is_float()) {
        (Kind::Real(x), true) => {
            ParamValue::from_f64(kind, x).map_err(|e| bad(format!("{x}: {e}")))
        }
        (Kind::Integer(x), true) => ParamValue::from_f64(kind, x as f64).map_err(|_| range(&x)),
        (Kind::Unsigned(x), true) => ParamValue::from_f64(kind, x as f64).map_err(|_| range(&x)),
        (Kind::Real(x), false) => Err(bad(format!(
            "{x} is a float; this is an integer parameter ({})",
            type_to_pb(kind).as_str_name()
        ))),
        (Kind::Integer(x), false) => match kind {
            ParamKind::U8 => int!(x, U8, u8),
            ParamKind::U16 => int!(x, U16, u16),
            ParamKind::U32 => int!(x, U32, u32),
            ParamKind::U64 => int!(x, U64, u64),
            ParamKind::I8 => int!(x, I8, i8),
            ParamKind::I16 => int!(x, I16, i16),
            ParamKind::I32 => int!(x, I32, i32),
            _ => Ok(ParamValue::I64(x)),
        },
        (Kind::Unsigned(x), false) => match kind {
            ParamKind::U8 => int!(x, U8, u8),
            ParamKind::U16 => int!(x, U16, u16),
            ParamKind::U32 => int!(x, U32, u32),
            ParamKind::U64 => Ok(ParamValue::U64(x)),
            ParamKind::I8 => int!(x, I8, i8),
            ParamKind::I16 => int!(x, I16, i16),
            ParamKind::I32 => int!(x, I32, i32),
            _ => int!(x, I64, i64),
        },
    }
}

/// A parameter of the TOC by name: its id and type, or INVALID_ARGUMENT naming it.
fn lookup(cf: &str, report: &InitReport, name: &str) -> Result<(u16, ParamType), Status> {
    if name.is_empty() {
        return Err(Status::invalid_argument(
            "name: a parameter name is required",
        ));
    }
    report
        .param_toc
        .find(name)
        .map(|e| (e.id, e.ty))
        .ok_or_else(|| {
            Status::invalid_argument(format!("{cf} has no parameter {name:?} in its TOC"))
        })
}

/// A write checked against the TOC.
#[derive(Debug, Clone)]
struct Write {
    name: String,
    id: u16,
    value: ParamValue,
}

fn check_write(cf: &str, report: &InitReport, a: &pb::ParamAssignment) -> Result<Write, Status> {
    let (id, ty) = lookup(cf, report, &a.name)?;
    if ty.read_only {
        return Err(Status::invalid_argument(format!(
            "{}: read-only parameter",
            a.name
        )));
    }
    let value = value_from_pb(&a.name, ty.kind, a.value.as_ref())?;
    Ok(Write {
        name: a.name.clone(),
        id,
        value,
    })
}

fn packet(p: &Param) -> Result<Vec<u8>, Status> {
    p.to_raw()
        .map(|r| r.to_bytes().to_vec())
        .map_err(|e| Status::internal(format!("encoding a param packet: {e}")))
}

/// A fresh read of `id`.
async fn read(h: &SessionHandle, name: &str, id: u16, ty: ParamType) -> Result<ParamValue, Status> {
    let pkt = packet(&Param::Read { id })?;
    let m = ReplyMatcher::echo_prefix(&pkt, 2)
        .ok_or_else(|| Status::internal("empty param read packet"))?;
    let reply = h
        .scheduler()
        .request(h.id(), &pkt, m, PARAM_REQUEST)
        .await
        .map_err(|e| request_status(h.name(), &format!("reading {name}"), e))?;
    match Message::decode(Direction::Downlink, &reply) {
        Ok(Message::Param(
            p @ Param::ReadReply {
                status: crtp::value::Errno::Ok,
                ..
            },
        )) => match p.value(ty) {
            Some(Ok(v)) => Ok(v),
            _ => Err(Status::internal(format!(
                "{}: {name}: the read reply does not hold a {}",
                h.name(),
                type_to_pb(ty.kind).as_str_name()
            ))),
        },
        Ok(Message::Param(Param::ReadReply { status, .. })) => {
            Err(Status::invalid_argument(format!(
                "{}: reading {name}: the firmware answered {status:?}",
                h.name()
            )))
        }
        _ => Err(Status::internal(format!(
            "{}: reading {name}: unexpected reply {:02x?}",
            h.name(),
            reply.to_vec()
        ))),
    }
}

/// Write and return the firmware's echo.
async fn write(h: &SessionHandle, w: &Write, ty: ParamType) -> Result<ParamValue, Status> {
    let pkt = packet(&Param::write(w.id, &w.value))?;
    let m = ReplyMatcher::echo_prefix(&pkt, 2)
        .ok_or_else(|| Status::internal("empty param write packet"))?;
    let reply = h
        .scheduler()
        .request(h.id(), &pkt, m, PARAM_REQUEST)
        .await
        .map_err(|e| request_status(h.name(), &format!("writing {}", w.name), e))?;
    match Message::decode(Direction::Downlink, &reply) {
        Ok(Message::Param(p @ Param::WriteReply { .. })) => match p.value(ty) {
            Some(Ok(v)) => Ok(v),
            _ => Err(Status::internal(format!(
                "{}: writing {}: the firmware's echo does not hold a {}",
                h.name(),
                w.name,
                type_to_pb(ty.kind).as_str_name()
            ))),
        },
        _ => Err(Status::internal(format!(
            "{}: writing {}: unexpected reply {:02x?}",
            h.name(),
            w.name,
            reply.to_vec()
        ))),
    }
}

#[tonic::async_trait]
impl Params for ParamsService {
    async fn get_param_toc(
        &self,
        request: Request<pb::GetParamTocRequest>,
    ) -> Result<Response<pb::GetParamTocResponse>, Status> {
        forward_or_return!(self.api, request, cf, GetParamToc);
        let (_, report) = ready_session(&self.api, &request.get_ref().cf)?;
        let toc = &report.param_toc;
        let params = toc
            .iter()
            .map(|e| pb::ParamInfo {
                name: format!("{}.{}", e.group.as_str(), e.name.as_str()),
                id: u32::from(e.id),
                r#type: type_to_pb(e.ty.kind) as i32,
                read_only: e.ty.read_only,
                // The extended-type bit: the only extended type the firmware has is
                // "persistent".
                persistent: e.ty.extended,
            })
            .collect();
        Ok(Response::new(pb::GetParamTocResponse {
            params,
            crc: toc.info.crc,
        }))
    }

    async fn get_param(
        &self,
        request: Request<pb::GetParamRequest>,
    ) -> Result<Response<pb::GetParamResponse>, Status> {
        forward_or_return!(self.api, request, cf, GetParam);
        let r = request.into_inner();
        let (h, report) = ready_session(&self.api, &r.cf)?;
        let (id, ty) = lookup(&r.cf, &report, &r.name)?;
        let v = read(&h, &r.name, id, ty).await?;
        Ok(Response::new(pb::GetParamResponse {
            value: Some(value_to_pb(v)),
            r#type: type_to_pb(ty.kind) as i32,
        }))
    }

    async fn set_param(
        &self,
        request: Request<pb::SetParamRequest>,
    ) -> Result<Response<pb::SetParamResponse>, Status> {
        forward_or_return!(self.api, request, cf, SetParam);
        let r = request.into_inner();
        let (h, report) = ready_session(&self.api, &r.cf)?;
        self.api
            .check_lease(&r.lease_id, std::slice::from_ref(&r.cf))?;
        let a = r
            .assignment
            .ok_or_else(|| Status::invalid_argument("assignment is required"))?;
        let w = check_write(&r.cf, &report, &a)?;
        let (_, ty) = lookup(&r.cf, &report, &a.name)?;
        let v = write(&h, &w, ty).await?;
        Ok(Response::new(pb::SetParamResponse {
            value: Some(value_to_pb(v)),
        }))
    }

    async fn set_params(
        &self,
        request: Request<pb::SetParamsRequest>,
    ) -> Result<Response<pb::SetParamsResponse>, Status> {
        forward_or_return!(self.api, request, target, SetParams);
        let r = request.into_inner();
        let names = resolve(&self.api, r.target.as_ref(), false)?;
        if r.assignments.is_empty() || r.assignments.len() > MAX_ASSIGNMENTS {
            return Err(Status::invalid_argument(format!(
                "assignments: 1 to {MAX_ASSIGNMENTS}, got {}",
                r.assignments.len()
            )));
        }
        self.api.check_lease(&r.lease_id, &names)?;
        // Everything is checked on every Crazyflie before anything is written.
        let mut plan = Vec::with_capacity(names.len());
        for n in &names {
            let (h, report) = ready_session(&self.api, n)?;
            let writes = r
                .assignments
                .iter()
                .map(|a| {
                    let w = check_write(n, &report, a)?;
                    let (_, ty) = lookup(n, &report, &a.name)?;
                    Ok((w, ty))
                })
                .collect::<Result<Vec<_>, Status>>()?;
            plan.push((n.clone(), h, writes));
        }
        let mut done: Vec<String> = Vec::new();
        for (n, h, writes) in &plan {
            for (w, ty) in writes {
                if let Err(e) = write(h, w, *ty).await {
                    let so_far = if done.is_empty() {
                        "nothing was written".to_owned()
                    } else {
                        format!("written before it: {}", done.join(", "))
                    };
                    return Err(Status::new(e.code(), format!("{}; {so_far}", e.message())));
                }
                done.push(format!("{n}:{}", w.name));
            }
        }
        Ok(Response::new(pb::SetParamsResponse { names }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pb::param_value::Kind;

    #[test]
    fn a_request_timeout_says_what_usually_causes_it() {
        let s = request_status(
            "cf1",
            "set stabilizer.estimator",
            RequestError::Timeout { attempts: 3 },
        );
        assert_eq!(s.code(), tonic::Code::Unavailable);
        assert!(s
            .message()
            .starts_with("cf1: set stabilizer.estimator: no reply after 3"));
        assert!(s.message().contains("lower their rates"), "{}", s.message());
        let lost = request_status("cf1", "get", RequestError::LinkLost);
        assert_eq!(lost.code(), tonic::Code::Unavailable);
        assert!(!lost.message().contains("rates"));
    }

    fn v(k: Kind) -> Option<pb::ParamValue> {
        Some(pb::ParamValue { kind: Some(k) })
    }

    #[test]
    fn values_are_checked_against_the_type() {
        let ok = |kind, k| value_from_pb("g.p", kind, v(k).as_ref()).unwrap();
        let bad = |kind, k| {
            value_from_pb("g.p", kind, v(k).as_ref())
                .unwrap_err()
                .code()
        };
        assert_eq!(ok(ParamKind::U8, Kind::Integer(255)), ParamValue::U8(255));
        assert_eq!(
            bad(ParamKind::U8, Kind::Integer(300)),
            tonic::Code::InvalidArgument
        );
        assert_eq!(
            bad(ParamKind::I8, Kind::Integer(-129)),
            tonic::Code::InvalidArgument
        );
        assert_eq!(
            bad(ParamKind::U16, Kind::Real(1.5)),
            tonic::Code::InvalidArgument
        );
        assert_eq!(
            bad(ParamKind::U16, Kind::Real(2.0)),
            tonic::Code::InvalidArgument
        );
        assert_eq!(
            bad(ParamKind::F32, Kind::Real(f64::NAN)),
            tonic::Code::InvalidArgument
        );
        assert_eq!(
            bad(ParamKind::F32, Kind::Real(f64::INFINITY)),
            tonic::Code::InvalidArgument
        );
        assert_eq!(ok(ParamKind::F32, Kind::Integer(2)), ParamValue::F32(2.0));
        assert_eq!(
            ok(ParamKind::U64, Kind::Unsigned(u64::MAX)),
            ParamValue::U64(u64::MAX)
        );
        assert_eq!(
            bad(ParamKind::I64, Kind::Unsigned(u64::MAX)),
            tonic::Code::InvalidArgument
        );
        assert_eq!(
            value_from_pb("g.p", ParamKind::U8, None)
                .unwrap_err()
                .code(),
            tonic::Code::InvalidArgument
        );
        assert_eq!(
            value_to_pb(ParamValue::U64(7)).kind,
            Some(Kind::Unsigned(7))
        );
        assert_eq!(
            value_to_pb(ParamValue::I8(-3)).kind,
            Some(Kind::Integer(-3))
        );
    }
}
