//! `radiod.v1.Controller`: the thesis's on-board controllers over port 10.
//!
//! Setters validate every value, then every targeted Crazyflie (lease, firmware, state, and
//! the controller the firmware reports as active, asked fresh), and only then write; a write
//! that still fails names the Crazyflies already written. Every accepted change is recorded
//! on the running recording (`/cf/<name>/controller`).

use radiod_api::v1 as pb;
use radiod_api::v1::controller_server::Controller;
use tonic::{Request, Response, Status};

use super::convert::{in_turn, named, required_cf, resolve, session_status};
use super::flight::check_state;
use super::Api;
use crate::config::{ControllerKind, FirmwareKind, PidGains};
use crate::federation::forward::forward_or_return;
use crate::fleet::session::SgsfMatrix;
use crate::fleet::{SessionHandle, SessionState};
use crate::record::event::{ControllerChange, PidGain, SgsfRow};
use crtp::thesis::{ControllerType, PidIndex, SGSF_COLS, SGSF_ROWS};

/// `radiod.v1.Controller`.
#[derive(Debug, Clone)]
pub struct ControllerService {
    api: Api,
}

impl ControllerService {
    pub fn new(api: Api) -> ControllerService {
        ControllerService { api }
    }
}

pub fn type_to_pb(t: ControllerType) -> pb::ControllerType {
    match t {
        ControllerType::Bypass => pb::ControllerType::Bypass,
        ControllerType::Pid => pb::ControllerType::Pid,
        ControllerType::Sgsf => pb::ControllerType::Sgsf,
        ControllerType::Other(_) => pb::ControllerType::Unspecified,
    }
}

fn kind_from_pb(v: i32) -> Result<ControllerKind, Status> {
    match pb::ControllerType::try_from(v) {
        Ok(pb::ControllerType::Bypass) => Ok(ControllerKind::Bypass),
        Ok(pb::ControllerType::Pid) => Ok(ControllerKind::Pid),
        Ok(pb::ControllerType::Sgsf) => Ok(ControllerKind::Sgsf),
        Ok(pb::ControllerType::Unspecified) => Err(Status::invalid_argument(
            "type: CONTROLLER_TYPE_UNSPECIFIED is not a controller",
        )),
        Err(_) => Err(Status::invalid_argument(format!(
            "type {v} is not a controller type"
        ))),
    }
}

/// The nine loops' gains from a request, validated.
fn pid_gains(gains: &[pb::PidGains]) -> Result<Vec<(PidIndex, PidGains)>, Status> {
    if gains.is_empty() || gains.len() > 9 {
        return Err(Status::invalid_argument(format!(
            "gains: give one to nine loops, got {}",
            gains.len()
        )));
    }
    let mut out: Vec<(PidIndex, PidGains)> = Vec::new();
    for g in gains {
        let index = u8::try_from(g.r#loop - 1)
            .ok()
            .and_then(PidIndex::new)
            .ok_or_else(|| {
                Status::invalid_argument(format!(
                    "gains.loop {} is not a PID loop (PID_LOOP_UNSPECIFIED or unknown)",
                    g.r#loop
                ))
            })?;
        if out.iter().any(|(i, _)| *i == index) {
            return Err(Status::invalid_argument(format!(
                "gains: loop {index:?} is given twice"
            )));
        }
        for (v, f) in [
            (g.kp, "kp"),
            (g.ki, "ki"),
            (g.kd, "kd"),
            (g.i_limit, "i_limit"),
        ] {
            super::convert::finite(v, &format!("gains {index:?}: {f}"))?;
        }
        if g.i_limit < 0.0 {
            return Err(Status::invalid_argument(format!(
                "gains {index:?}: i_limit must be at least 0, got {}",
                g.i_limit
            )));
        }
        out.push((
            index,
            PidGains {
                kp: g.kp,
                ki: g.ki,
                kd: g.kd,
                i_limit: g.i_limit,
            },
        ));
    }
    Ok(out)
}

fn sgsf_matrix(m: Option<&pb::SgsfMatrix>) -> Result<SgsfMatrix, Status> {
    let k = m.map(|m| m.k.as_slice()).unwrap_or(&[]);
    let want = usize::from(SGSF_ROWS) * usize::from(SGSF_COLS);
    if k.len() != want {
        return Err(Status::invalid_argument(format!(
            "matrix.k: exactly {want} values (4 rows of 24), got {}",
            k.len()
        )));
    }
    let mut out: SgsfMatrix = [[0.0; SGSF_COLS as usize]; SGSF_ROWS as usize];
    for (i, v) in k.iter().enumerate() {
        super::convert::finite(*v, &format!("matrix.k[{i}]"))?;
        let (row, col) = (i / usize::from(SGSF_COLS), i % usize::from(SGSF_COLS));
        if let Some(c) = out.get_mut(row).and_then(|r| r.get_mut(col)) {
            *c = *v as f32;
        }
    }
    Ok(out)
}

/// The session, if its firmware has the thesis's `port` (10 or 11) and its session has
/// started: CONNECTING and INITIALIZING are FAILED_PRECONDITION, LOST is UNAVAILABLE.
pub fn thesis_session(api: &Api, name: &str, port: u8) -> Result<SessionHandle, Status> {
    use SessionState as S;
    let h = api.session(name)?;
    let firmware = api
        .daemon
        .fleet()
        .crazyflie_config(name)
        .map_err(session_status)?
        .firmware;
    if firmware != FirmwareKind::Thesis {
        return Err(Status::failed_precondition(format!(
            "{name}: port {port} needs the thesis firmware"
        )));
    }
    check_state(
        name,
        h.state(),
        &[S::Ready, S::TakingOff, S::Flying, S::Landing, S::Landed],
        &format!("port {port} can be used once the session has started"),
    )?;
    Ok(h)
}

/// The record of a change to `h`'s controller, with nothing else changed.
fn change(h: &SessionHandle, controller: ControllerType) -> ControllerChange {
    ControllerChange {
        cf: h.name().to_owned(),
        controller,
        pid_gains: Vec::new(),
        sgsf_rows: Vec::new(),
        thrust_controller_enabled: None,
    }
}

impl ControllerService {
    fn ready(&self, name: &str) -> Result<SessionHandle, Status> {
        thesis_session(&self.api, name, 10)
    }

    async fn active(&self, h: &SessionHandle) -> Result<ControllerType, Status> {
        h.query_controller().await.map_err(|e| named(e, h.name()))
    }

    /// The active controller of each of `hs`, in order. Gains for `want` (called `label`)
    /// would not take effect under another, so that is refused unless the request preloads
    /// them.
    async fn active_for_gains(
        &self,
        hs: &[SessionHandle],
        (want, label): (ControllerType, &str),
        preload: bool,
    ) -> Result<Vec<ControllerType>, Status> {
        let mut active = Vec::with_capacity(hs.len());
        for h in hs {
            let a = self.active(h).await?;
            if a != want && !preload {
                return Err(Status::failed_precondition(format!(
                    "{}: {a:?} is the active controller, so {label} gains would not take \
                     effect (select {label} first, or set preload to load them before a \
                     switch)",
                    h.name()
                )));
            }
            active.push(a);
        }
        Ok(active)
    }

    fn record(&self, change: ControllerChange) {
        // False when nothing is recording: the change is still in force, only not recorded.
        let _ = self.api.daemon.recording().record(change);
    }

    /// Resolve, check the lease, and check every Crazyflie is ready.
    fn targets(
        &self,
        target: Option<&pb::Target>,
        lease_id: &str,
    ) -> Result<Vec<SessionHandle>, Status> {
        let names = resolve(&self.api, target, false)?;
        self.api.check_lease(lease_id, &names)?;
        names.iter().map(|n| self.ready(n)).collect()
    }
}

#[tonic::async_trait]
impl Controller for ControllerService {
    async fn get_controller(
        &self,
        request: Request<pb::GetControllerRequest>,
    ) -> Result<Response<pb::GetControllerResponse>, Status> {
        forward_or_return!(self.api, request, cf, GetController);
        let name = &request.get_ref().cf;
        required_cf(name)?;
        let h = self.ready(name)?;
        let active = self.active(&h).await?;
        let thrust = h.status().borrow().configured.thrust_controller;
        Ok(Response::new(pb::GetControllerResponse {
            active: type_to_pb(active) as i32,
            thrust_controller_enabled: thrust,
        }))
    }

    async fn set_pid_gains(
        &self,
        request: Request<pb::SetPidGainsRequest>,
    ) -> Result<Response<pb::SetPidGainsResponse>, Status> {
        forward_or_return!(self.api, request, target, SetPidGains);
        let r = request.into_inner();
        let gains = pid_gains(&r.gains)?;
        let hs = self.targets(r.target.as_ref(), &r.lease_id)?;
        let active = self
            .active_for_gains(&hs, (ControllerType::Pid, "PID"), r.preload)
            .await?;
        let gains = &gains;
        let names = in_turn(hs.iter().zip(active), "written", |(h, a)| async move {
            for (index, g) in gains {
                h.set_pid_gains(*index, *g).await?;
            }
            self.record(ControllerChange {
                pid_gains: gains
                    .iter()
                    .map(|(i, g)| PidGain {
                        index: i.get(),
                        kp: g.kp,
                        ki: g.ki,
                        kd: g.kd,
                        i_limit: g.i_limit,
                    })
                    .collect(),
                ..change(h, a)
            });
            Ok(())
        })
        .await?;
        Ok(Response::new(pb::SetPidGainsResponse { names }))
    }

    async fn set_sgsf_gains(
        &self,
        request: Request<pb::SetSgsfGainsRequest>,
    ) -> Result<Response<pb::SetSgsfGainsResponse>, Status> {
        forward_or_return!(self.api, request, target, SetSgsfGains);
        let r = request.into_inner();
        let k = sgsf_matrix(r.matrix.as_ref())?;
        let hs = self.targets(r.target.as_ref(), &r.lease_id)?;
        let active = self
            .active_for_gains(&hs, (ControllerType::Sgsf, "SGSF"), r.preload)
            .await?;
        let names = in_turn(hs.iter().zip(active), "written", |(h, a)| async move {
            h.set_sgsf_gains(k).await?;
            self.record(ControllerChange {
                sgsf_rows: k
                    .iter()
                    .enumerate()
                    .map(|(row, values)| SgsfRow {
                        row: u8::try_from(row).unwrap_or(u8::MAX),
                        col: 0,
                        values: values.iter().map(|v| f64::from(*v)).collect(),
                    })
                    .collect(),
                ..change(h, a)
            });
            Ok(())
        })
        .await?;
        Ok(Response::new(pb::SetSgsfGainsResponse { names }))
    }

    async fn select_controller(
        &self,
        request: Request<pb::SelectControllerRequest>,
    ) -> Result<Response<pb::SelectControllerResponse>, Status> {
        forward_or_return!(self.api, request, target, SelectController);
        let r = request.into_inner();
        let kind = kind_from_pb(r.r#type)?;
        let hs = self.targets(r.target.as_ref(), &r.lease_id)?;
        if kind == ControllerKind::Bypass {
            if let Some(h) = hs.iter().find(|h| h.state().is_airborne()) {
                return Err(Status::failed_precondition(format!(
                    "{} is {:?}: BYPASS while airborne would drop it",
                    h.name(),
                    h.state()
                )));
            }
        }
        let names = in_turn(&hs, "written", |h| async move {
            h.select_controller(kind).await?;
            self.record(change(h, kind.into()));
            Ok(())
        })
        .await?;
        Ok(Response::new(pb::SelectControllerResponse { names }))
    }

    async fn set_thrust_controller(
        &self,
        request: Request<pb::SetThrustControllerRequest>,
    ) -> Result<Response<pb::SetThrustControllerResponse>, Status> {
        forward_or_return!(self.api, request, target, SetThrustController);
        let r = request.into_inner();
        let hs = self.targets(r.target.as_ref(), &r.lease_id)?;
        if !r.enabled {
            if let Some(h) = hs.iter().find(|h| h.state() == SessionState::Flying) {
                return Err(Status::failed_precondition(format!(
                    "{} is FLYING: without the thrust controller nothing holds its height",
                    h.name()
                )));
            }
        }
        let enabled = r.enabled;
        let names = in_turn(&hs, "written", |h| async move {
            h.set_thrust_controller(enabled).await?;
            let controller = h
                .status()
                .borrow()
                .configured
                .controller
                .map_or(ControllerType::Other(u8::MAX), ControllerType::from);
            self.record(ControllerChange {
                thrust_controller_enabled: Some(enabled),
                ..change(h, controller)
            });
            Ok(())
        })
        .await?;
        Ok(Response::new(pb::SetThrustControllerResponse { names }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn g(l: pb::PidLoop, kp: f64, i_limit: f64) -> pb::PidGains {
        pb::PidGains {
            r#loop: l as i32,
            kp,
            ki: 0.0,
            kd: 0.0,
            i_limit,
        }
    }

    #[test]
    fn pid_gains_are_validated() {
        let ok = pid_gains(&[g(pb::PidLoop::Z, 2.0, 1.0), g(pb::PidLoop::X, 1.0, 0.0)]).unwrap();
        assert_eq!(ok.first().map(|(i, _)| *i), Some(PidIndex::Z));
        for bad in [
            vec![],
            vec![g(pb::PidLoop::Unspecified, 1.0, 0.0)],
            vec![g(pb::PidLoop::X, 1.0, 0.0), g(pb::PidLoop::X, 2.0, 0.0)],
            vec![g(pb::PidLoop::X, f64::NAN, 0.0)],
            vec![g(pb::PidLoop::X, 1.0, -1.0)],
        ] {
            assert_eq!(
                pid_gains(&bad).unwrap_err().code(),
                tonic::Code::InvalidArgument,
                "{bad:?}"
            );
        }
    }

    #[test]
    fn the_sgsf_matrix_needs_96_finite_values() {
        let m = |k: Vec<f64>| pb::SgsfMatrix { k };
        let k = sgsf_matrix(Some(&m((0..96).map(f64::from).collect()))).unwrap();
        assert_eq!(k[1][0], 24.0);
        assert_eq!(k[3][23], 95.0);
        assert!(sgsf_matrix(Some(&m(vec![0.0; 95]))).is_err());
        let mut nan = vec![0.0; 96];
        nan[7] = f64::INFINITY;
        assert!(sgsf_matrix(Some(&m(nan))).is_err());
        assert!(sgsf_matrix(None).is_err());
    }
}
