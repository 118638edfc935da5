//! `radiod.v1.Computation`: the on-board computation framework over port 11, and a stream of
//! the computation packets the agents send.
//!
//! Setters are all-or-nothing over their Target, like the Controller calls: values, then every
//! Crazyflie (lease, firmware, state, and the installed computation, asked fresh), then the
//! writes.
//!
//! # StreamComputation
//! One task per stream subscribes to the event bus of every Crazyflie it watches (a Target of
//! names is resolved once; a group or `all` again every [`FOLLOW_EVERY`], so a Crazyflie added
//! at run time joins) and forwards each computation packet (port 11 channel 1), decoded with
//! `crtp::thesis` where it can be, into one bounded drop-oldest buffer of
//! [`STREAM_CAPACITY`]. A slow client loses the oldest and sees `dropped` grow; so does one
//! that falls behind a session's event bus (its lag is counted too). Neither slows a radio.
//! Only SENT events exist until the emulated network is wired into the daemon: then
//! `include_network` adds its DELIVERED and DROPPED events.

use std::collections::BTreeSet;
use std::time::{Duration, SystemTime};

use radiod_api::v1 as pb;
use radiod_api::v1::computation_server::Computation;
use tokio::sync::broadcast::error::RecvError;
use tonic::{Request, Response, Status};

use super::controller::thesis_session;
use super::convert::{in_turn, named, required_cf, resolve};
use super::fleet::timestamp;
use super::stream::{self, DropOldest, DropOldestStream};
use super::Api;
use crate::config::{BiasRequest, BiasSetting, LocalizationParams};
use crate::federation::forward::forward_or_return;
use crate::fleet::{CfEvent, SessionHandle};
use crtp::message::Message;
use crtp::thesis::{BiasMode, ComputationType, StateEncoding};

/// Messages buffered per StreamComputation stream: about half a second of four agents at
/// the thesis's 100 Hz, plus what HTTP/2 itself buffers.
pub const STREAM_CAPACITY: usize = 256;
/// How often a group or `all` stream looks for Crazyflies that joined.
pub const FOLLOW_EVERY: Duration = Duration::from_millis(500);

/// `radiod.v1.Computation`.
#[derive(Debug, Clone)]
pub struct ComputationService {
    api: Api,
}

impl ComputationService {
    pub fn new(api: Api) -> ComputationService {
        ComputationService { api }
    }
}

pub fn type_to_pb(t: ComputationType) -> pb::ComputationType {
    match t {
        ComputationType::None => pb::ComputationType::None,
        ComputationType::Localization => pb::ComputationType::Localization,
        ComputationType::Other(_) => pb::ComputationType::Unspecified,
    }
}

fn localization_to_pb(agent: u8, p: &LocalizationParams) -> pb::LocalizationParams {
    pb::LocalizationParams {
        step_h: p.step_h,
        k1: p.k1,
        k2: p.k2,
        k3: p.k3,
        agent: u32::from(agent),
        tdma_slot: u32::from(p.tdma_slot.unwrap_or(agent)),
    }
}

/// The parameters of a request, validated: (agent, parameters with their slot).
/// The API's form of a state encoding: the enum and the exponent (0 unless i16).
pub fn encoding_to_pb(e: StateEncoding) -> (pb::StateEncoding, i32) {
    match e {
        StateEncoding::F32 => (pb::StateEncoding::F32, 0),
        StateEncoding::F16 => (pb::StateEncoding::F16, 0),
        StateEncoding::I16 { scale_exp } => (pb::StateEncoding::I16, i32::from(scale_exp)),
    }
}

/// The bias fields of a GetComputationResponse (the others default): what radiod last wrote, or
/// UNSPECIFIED and zeros when it has written none.
pub fn bias_to_pb(b: Option<&BiasSetting>) -> pb::GetComputationResponse {
    let Some(b) = b else {
        return pb::GetComputationResponse {
            bias_mode: pb::BiasMode::Unspecified as i32,
            ..Default::default()
        };
    };
    let mode = match b.mode {
        BiasMode::Off => pb::BiasMode::Off,
        BiasMode::Own => pb::BiasMode::Own,
        BiasMode::Shared => pb::BiasMode::Shared,
    };
    pb::GetComputationResponse {
        bias_mode: mode as i32,
        bias_gain: f64::from(b.gain),
        bias_hold_s: f64::from(b.hold_s),
        bias_gate_speed_m_s: f64::from(b.gate.speed_m_s),
        bias_gate_residual_m: f64::from(b.gate.residual_m),
        ..Default::default()
    }
}

/// A request's bias setting, checked by the rules the config uses.
fn bias_from_pb(r: &pb::SetBiasEstimationRequest) -> Result<BiasSetting, Status> {
    let mode = r.mode;
    let mode = match pb::BiasMode::try_from(mode).unwrap_or(pb::BiasMode::Unspecified) {
        pb::BiasMode::Unspecified => {
            return Err(Status::invalid_argument(format!(
                "mode {mode}: set BIAS_MODE_OFF, _OWN or _SHARED"
            )))
        }
        pb::BiasMode::Off => BiasMode::Off,
        pb::BiasMode::Own => BiasMode::Own,
        pb::BiasMode::Shared => BiasMode::Shared,
    };
    // An f64 beyond f32's range becomes infinite, which the check refuses.
    let narrow = |v: Option<f64>| v.map(|v| v as f32);
    BiasSetting::new(
        mode,
        BiasRequest {
            gain: narrow(r.gain),
            hold_s: narrow(r.hold_s),
            gate_speed_m_s: narrow(r.gate_speed_m_s),
            gate_residual_m: narrow(r.gate_residual_m),
        },
    )
    .map_err(|e| Status::invalid_argument(e.to_string()))
}

/// A request's encoding, checked: the enum set, and an exponent in range for i16 only.
fn encoding_from_pb(encoding: i32, scale_exp: Option<i32>) -> Result<StateEncoding, Status> {
    let kind = pb::StateEncoding::try_from(encoding).unwrap_or(pb::StateEncoding::Unspecified);
    match (kind, scale_exp) {
        (pb::StateEncoding::Unspecified, _) => Err(Status::invalid_argument(format!(
            "encoding {encoding}: set STATE_ENCODING_F32, _F16 or _I16"
        ))),
        (pb::StateEncoding::F32 | pb::StateEncoding::F16, Some(_)) => Err(
            Status::invalid_argument("scale_exp is for STATE_ENCODING_I16 only"),
        ),
        (pb::StateEncoding::F32, None) => Ok(StateEncoding::F32),
        (pb::StateEncoding::F16, None) => Ok(StateEncoding::F16),
        (pb::StateEncoding::I16, e) => {
            let e = e.unwrap_or(i32::from(crate::config::DEFAULT_SCALE_EXP));
            i8::try_from(e)
                .ok()
                .filter(|e| crtp::thesis::SCALE_EXP.contains(e))
                .map(|scale_exp| StateEncoding::I16 { scale_exp })
                .ok_or_else(|| {
                    Status::invalid_argument(format!("scale_exp {e} is outside -24 to 8"))
                })
        }
    }
}

fn localization_from_pb(p: &pb::LocalizationParams) -> Result<(u8, LocalizationParams), Status> {
    // The firmware takes them as f32.
    if super::convert::finite(p.step_h, "localization.step_h")? <= 0.0 {
        return Err(Status::invalid_argument(format!(
            "localization.step_h must be above 0, got {}",
            p.step_h
        )));
    }
    for (v, f) in [(p.k1, "k1"), (p.k2, "k2"), (p.k3, "k3")] {
        if super::convert::finite(v, &format!("localization.{f}"))? < 0.0 {
            return Err(Status::invalid_argument(format!(
                "localization.{f} must be at least 0, got {v}"
            )));
        }
    }
    let agent = u8::try_from(p.agent)
        .ok()
        .filter(|a| *a < crtp::thesis::MAX_AGENTS)
        .ok_or_else(|| {
            Status::invalid_argument(format!("localization.agent {} is outside 0-15", p.agent))
        })?;
    let slot = u8::try_from(p.tdma_slot)
        .ok()
        .filter(|s| *s < crtp::thesis::MAX_TDMA_SLOTS)
        .ok_or_else(|| {
            Status::invalid_argument(format!(
                "localization.tdma_slot {} is outside 0-15",
                p.tdma_slot
            ))
        })?;
    Ok((
        agent,
        LocalizationParams {
            step_h: p.step_h,
            k1: p.k1,
            k2: p.k2,
            k3: p.k3,
            tdma_slot: Some(slot),
        },
    ))
}

impl ComputationService {
    fn ready(&self, name: &str) -> Result<SessionHandle, Status> {
        thesis_session(&self.api, name, 11)
    }

    fn targets(
        &self,
        target: Option<&pb::Target>,
        lease_id: &str,
    ) -> Result<Vec<SessionHandle>, Status> {
        let names = resolve(&self.api, target, false)?;
        self.api.check_lease(lease_id, &names)?;
        names.iter().map(|n| self.ready(n)).collect()
    }

    async fn installed(&self, h: &SessionHandle) -> Result<(ComputationType, bool, u16), Status> {
        h.query_computation().await.map_err(|e| named(e, h.name()))
    }

    /// Refuses unless every vehicle of `hs` has the localization installed, the one
    /// computation that has `what`.
    async fn require_localization(&self, hs: &[SessionHandle], what: &str) -> Result<(), Status> {
        for h in hs {
            let (kind, _, _) = self.installed(h).await?;
            if kind != ComputationType::Localization {
                return Err(Status::failed_precondition(format!(
                    "{}: the installed computation is {kind:?}; only the localization has {what}",
                    h.name()
                )));
            }
        }
        Ok(())
    }

    /// The agent number `name` runs as: the one radiod last wrote, else its config's.
    fn agent_of(&self, name: &str) -> Option<u8> {
        let written = self
            .api
            .daemon
            .session(name)
            .ok()
            .and_then(|h| h.status().borrow().configured.localization.map(|(a, _)| a));
        written.or_else(|| {
            self.api
                .daemon
                .fleet()
                .crazyflie_config(name)
                .ok()
                .and_then(|c| c.agent)
        })
    }
}

#[tonic::async_trait]
impl Computation for ComputationService {
    async fn get_computation(
        &self,
        request: Request<pb::GetComputationRequest>,
    ) -> Result<Response<pb::GetComputationResponse>, Status> {
        forward_or_return!(self.api, request, cf, GetComputation);
        let name = &request.get_ref().cf;
        required_cf(name)?;
        let h = self.ready(name)?;
        let (kind, enabled, rate_hz) = self.installed(&h).await?;
        let localization = h
            .status()
            .borrow()
            .configured
            .localization
            .map(|(a, p)| localization_to_pb(a, &p));
        let written = h.status().borrow().configured.computation_encoding;
        let (encoding, scale_exp) =
            written.map_or((pb::StateEncoding::Unspecified, 0), encoding_to_pb);
        let bias = h.status().borrow().configured.bias;
        Ok(Response::new(pb::GetComputationResponse {
            r#type: type_to_pb(kind) as i32,
            enabled,
            rate_hz: u32::from(rate_hz),
            localization,
            encoding: encoding as i32,
            scale_exp,
            ..bias_to_pb(bias.as_ref())
        }))
    }

    async fn set_computation_enabled(
        &self,
        request: Request<pb::SetComputationEnabledRequest>,
    ) -> Result<Response<pb::SetComputationEnabledResponse>, Status> {
        forward_or_return!(self.api, request, target, SetComputationEnabled);
        let r = request.into_inner();
        let hs = self.targets(r.target.as_ref(), &r.lease_id)?;
        if r.enabled {
            for h in &hs {
                if self.installed(h).await?.0 == ComputationType::None {
                    return Err(Status::failed_precondition(format!(
                        "{}: no computation is installed (COMPUTATION_TYPE_NONE)",
                        h.name()
                    )));
                }
            }
        }
        let names = in_turn(&hs, "written", |h| h.set_computation_enabled(r.enabled)).await?;
        Ok(Response::new(pb::SetComputationEnabledResponse { names }))
    }

    async fn set_computation_rate(
        &self,
        request: Request<pb::SetComputationRateRequest>,
    ) -> Result<Response<pb::SetComputationRateResponse>, Status> {
        forward_or_return!(self.api, request, target, SetComputationRate);
        let r = request.into_inner();
        let rate = u16::try_from(r.rate_hz)
            .ok()
            .filter(|hz| crtp::thesis::RATE_HZ.contains(hz))
            .ok_or_else(|| {
                Status::invalid_argument(format!("rate_hz {} is outside 1-1000", r.rate_hz))
            })?;
        let hs = self.targets(r.target.as_ref(), &r.lease_id)?;
        let names = in_turn(&hs, "written", |h| h.set_computation_rate(rate)).await?;
        Ok(Response::new(pb::SetComputationRateResponse { names }))
    }

    async fn set_computation_encoding(
        &self,
        request: Request<pb::SetComputationEncodingRequest>,
    ) -> Result<Response<pb::SetComputationEncodingResponse>, Status> {
        forward_or_return!(self.api, request, target, SetComputationEncoding);
        let r = request.into_inner();
        let encoding = encoding_from_pb(r.encoding, r.scale_exp)?;
        let hs = self.targets(r.target.as_ref(), &r.lease_id)?;
        self.require_localization(&hs, "a state encoding").await?;
        let names = in_turn(&hs, "written", |h| h.set_computation_encoding(encoding)).await?;
        Ok(Response::new(pb::SetComputationEncodingResponse { names }))
    }

    async fn set_bias_estimation(
        &self,
        request: Request<pb::SetBiasEstimationRequest>,
    ) -> Result<Response<pb::SetBiasEstimationResponse>, Status> {
        forward_or_return!(self.api, request, target, SetBiasEstimation);
        let r = request.into_inner();
        let bias = bias_from_pb(&r)?;
        let hs = self.targets(r.target.as_ref(), &r.lease_id)?;
        self.require_localization(&hs, "a range bias").await?;
        let names = in_turn(&hs, "written", |h| h.set_bias_estimation(bias)).await?;
        Ok(Response::new(pb::SetBiasEstimationResponse { names }))
    }

    async fn set_computation_params(
        &self,
        request: Request<pb::SetComputationParamsRequest>,
    ) -> Result<Response<pb::SetComputationParamsResponse>, Status> {
        forward_or_return!(self.api, request, cf, SetComputationParams);
        use pb::set_computation_params_request::Params;
        let r = request.into_inner();
        let Some(Params::Localization(p)) = r.params.as_ref() else {
            return Err(Status::invalid_argument(
                "params: set one kind of parameters (localization)",
            ));
        };
        let (agent, params) = localization_from_pb(p)?;
        required_cf(&r.cf)?;
        self.api.session(&r.cf)?;
        self.api
            .check_lease(&r.lease_id, std::slice::from_ref(&r.cf))?;
        let h = self.ready(&r.cf)?;
        if let Some(other) = self
            .api
            .daemon
            .fleet()
            .names()
            .into_iter()
            .filter(|n| *n != r.cf)
            .find(|n| self.agent_of(n) == Some(agent))
        {
            return Err(Status::invalid_argument(format!(
                "localization.agent {agent} is already {other}'s: agent numbers are unique"
            )));
        }
        let (kind, _, _) = self.installed(&h).await?;
        if kind != ComputationType::Localization {
            return Err(Status::failed_precondition(format!(
                "{}: the installed computation is {kind:?}, not localization",
                r.cf
            )));
        }
        h.set_localization(agent, params)
            .await
            .map_err(|e| named(e, &r.cf))?;
        Ok(Response::new(pb::SetComputationParamsResponse {}))
    }

    type StreamComputationStream = DropOldestStream<pb::StreamComputationResponse>;

    async fn stream_computation(
        &self,
        request: Request<pb::StreamComputationRequest>,
    ) -> Result<Response<Self::StreamComputationStream>, Status> {
        // Counted first: a full server starts nothing (docs/api.md, "Limits").
        let permit = self.api.streams.acquire(request.remote_addr())?;
        let r = request.into_inner();
        let follow = !matches!(
            r.target.as_ref().and_then(|t| t.selector.as_ref()),
            Some(pb::target::Selector::Names(_))
        );
        let names = resolve(&self.api, r.target.as_ref(), true)?;
        let (tx, rx) = stream::channel(STREAM_CAPACITY, stamp);
        tokio::spawn(stream_task(self.api.clone(), r.target, follow, names, tx));
        Ok(Response::new(rx.holding(permit)))
    }
}

fn stamp(m: &mut pb::StreamComputationResponse, d: u64) {
    m.dropped = d;
}

/// A computation packet (header byte first) as the API shows it, if it is one.
pub fn computation_message(src: &str, packet: &[u8]) -> Option<pb::StreamComputationResponse> {
    use crtp::thesis::Computation as C;
    use pb::stream_computation_response::Data;
    let m = match Message::decode(crtp::Direction::Downlink, packet).ok()? {
        // A compact state (port 11 channel 3) shows as the same localization data, its values
        // as the 16-bit encoding carried them.
        Message::Computation(C::LocalizationCompact { state, range_m, .. }) => {
            Message::Computation(C::LocalizationData {
                src_agent: state.src_agent,
                x_hat_m: state.x_hat_m,
                y_hat_m: state.y_hat_m,
                z_hat_m: state.z_hat_m,
                alpha: state.alpha,
                beta: state.beta,
                gamma: state.gamma,
                range_m,
            })
        }
        m => m,
    };
    let data = match m {
        Message::Computation(C::LocalizationData {
            src_agent,
            x_hat_m,
            y_hat_m,
            z_hat_m,
            alpha,
            beta,
            gamma,
            range_m,
        }) => Data::Localization(pb::LocalizationData {
            src_agent: u32::from(src_agent),
            // NED to the world frame (z up): (x, −y, −z), for the estimate and the duals alike.
            estimate: Some(pb::Vector3 {
                x: f64::from(x_hat_m),
                y: -f64::from(y_hat_m),
                z: -f64::from(z_hat_m),
            }),
            dual: Some(pb::Vector3 {
                x: f64::from(alpha),
                y: -f64::from(beta),
                z: -f64::from(gamma),
            }),
            range: f64::from(range_m),
        }),
        Message::Computation(C::Data {
            computation,
            src_agent,
            data,
        }) => Data::Raw(pb::RawComputationData {
            r#type: u32::from(u8::from(computation)),
            src_agent: u32::from(src_agent),
            data: data.to_vec(),
        }),
        _ => return None,
    };
    Some(pb::StreamComputationResponse {
        kind: pb::ComputationEventKind::Sent as i32,
        time: Some(timestamp(SystemTime::now())),
        src: src.to_owned(),
        dst: String::new(),
        data: Some(data),
        drop_reason: 0,
        dropped: 0,
    })
}

/// Forward one Crazyflie's computation packets until the client goes or the session ends.
async fn forward(
    name: String,
    mut events: tokio::sync::broadcast::Receiver<CfEvent>,
    tx: DropOldest<pb::StreamComputationResponse>,
) {
    loop {
        match events.recv().await {
            Ok(CfEvent::Computation { packet, .. }) => {
                if let Some(m) = computation_message(&name, &packet) {
                    if !tx.send(m) {
                        return;
                    }
                }
            }
            Ok(_) => {}
            Err(RecvError::Lagged(n)) => tx.count_dropped(n),
            Err(RecvError::Closed) => return,
        }
    }
}

async fn stream_task(
    api: Api,
    target: Option<pb::Target>,
    follow: bool,
    names: Vec<String>,
    tx: DropOldest<pb::StreamComputationResponse>,
) {
    let mut watched = BTreeSet::new();
    let mut forwards = Vec::new();
    let mut tick = tokio::time::interval(FOLLOW_EVERY);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let shutdown = api.daemon.shutdown_token().clone();
    let mut current = names;
    loop {
        for n in &current {
            if watched.contains(n) {
                continue;
            }
            if let Ok(h) = api.daemon.session(n) {
                watched.insert(n.clone());
                forwards.push(tokio::spawn(forward(n.clone(), h.subscribe(), tx.clone())));
            }
        }
        tokio::select! {
            () = shutdown.cancelled() => {
                tx.fail(Status::unavailable("radiod is shutting down"));
                break;
            }
            _ = tick.tick() => {}
        }
        if tx.is_cancelled() {
            break;
        }
        if follow {
            current = resolve(&api, target.as_ref(), true).unwrap_or_default();
        }
    }
    for f in forwards {
        f.abort();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crtp::message::Service;

    #[test]
    fn localization_packets_come_out_in_the_world_frame() {
        let m = crtp::thesis::Computation::LocalizationData {
            src_agent: 2,
            x_hat_m: 1.0,
            y_hat_m: 2.0,
            z_hat_m: -0.5,
            alpha: 0.1,
            beta: 0.2,
            gamma: 0.3,
            range_m: 1.5,
        };
        let bytes: Vec<u8> = m.to_raw().unwrap().to_bytes().iter().copied().collect();
        let out = computation_message("cf3", &bytes).unwrap();
        assert_eq!(out.src, "cf3");
        assert_eq!(out.kind, pb::ComputationEventKind::Sent as i32);
        let Some(pb::stream_computation_response::Data::Localization(l)) = out.data else {
            panic!("not localization: {:?}", out.data);
        };
        assert_eq!(l.src_agent, 2);
        let e = l.estimate.unwrap();
        assert_eq!((e.x, e.y, e.z), (1.0, -2.0, 0.5));
        assert_eq!(l.range, 1.5);
        assert!(computation_message("cf3", &[0x00]).is_none());
    }

    #[test]
    fn localization_params_are_validated() {
        let ok = pb::LocalizationParams {
            step_h: 0.01,
            k1: 1.0,
            k2: 1.0,
            k3: 1.0,
            agent: 3,
            tdma_slot: 3,
        };
        assert_eq!(localization_from_pb(&ok).unwrap().0, 3);
        for bad in [
            pb::LocalizationParams { step_h: 0.0, ..ok },
            pb::LocalizationParams { k2: -1.0, ..ok },
            pb::LocalizationParams { k1: f64::NAN, ..ok },
            pb::LocalizationParams { agent: 16, ..ok },
            pb::LocalizationParams {
                tdma_slot: 16,
                ..ok
            },
        ] {
            assert_eq!(
                localization_from_pb(&bad).unwrap_err().code(),
                tonic::Code::InvalidArgument,
                "{bad:?}"
            );
        }
    }

    #[test]
    fn bias_requests_are_validated_and_written_back_as_sent() {
        let req = pb::SetBiasEstimationRequest {
            mode: pb::BiasMode::Shared as i32,
            gain: Some(0.25),
            gate_speed_m_s: Some(1.5),
            gate_residual_m: Some(0.0),
            ..Default::default()
        };
        let b = bias_from_pb(&req).unwrap();
        assert_eq!(
            b.gate,
            crtp::thesis::BiasGate {
                speed_m_s: 1.5,
                residual_m: 0.0
            }
        );
        let r = bias_to_pb(Some(&b));
        assert_eq!(
            (
                r.bias_mode(),
                r.bias_gain,
                r.bias_hold_s,
                r.bias_gate_speed_m_s,
                r.bias_gate_residual_m
            ),
            (pb::BiasMode::Shared, 0.25, 0.0, 1.5, 0.0)
        );
        // One half given, the other is the default's.
        let half = pb::SetBiasEstimationRequest {
            gate_speed_m_s: None,
            ..req.clone()
        };
        assert_eq!(
            bias_from_pb(&half).unwrap().gate,
            crtp::thesis::BiasGate {
                speed_m_s: crate::config::DEFAULT_BIAS_GATE.speed_m_s,
                residual_m: 0.0
            }
        );
        assert_eq!(
            bias_to_pb(None).bias_mode(),
            pb::BiasMode::Unspecified,
            "nothing written"
        );
        for (bad, why) in [
            (
                pb::SetBiasEstimationRequest {
                    gate_speed_m_s: Some(10.5),
                    ..req.clone()
                },
                "gate speed",
            ),
            (
                pb::SetBiasEstimationRequest {
                    gate_residual_m: Some(-0.1),
                    ..req.clone()
                },
                "gate residual",
            ),
            (
                pb::SetBiasEstimationRequest {
                    gate_residual_m: Some(f64::NAN),
                    ..req.clone()
                },
                "gate residual",
            ),
            (
                pb::SetBiasEstimationRequest {
                    gate_residual_m: Some(1e300),
                    ..req.clone()
                },
                "gate residual",
            ),
            (
                pb::SetBiasEstimationRequest {
                    mode: pb::BiasMode::Off as i32,
                    gain: None,
                    gate_speed_m_s: None,
                    ..req.clone()
                },
                "mode off",
            ),
        ] {
            let e = bias_from_pb(&bad).unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{bad:?}");
            assert!(e.message().contains(why), "{bad:?}: {}", e.message());
        }
    }
}
