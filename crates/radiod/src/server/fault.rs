//! `radiod.v1.Fault`: inject, list and clear faults in the simulated air (`sim::fault`).
//!
//! Sim only: without the simulated world (real radios, or a build without the `sim` feature)
//! every call is FAILED_PRECONDITION, so no fault ever reaches the USB backend. A spec's time
//! is counted from the call; the injector holds absolute simulated time, which `ListFaults`
//! shows. Injection is all or nothing: every spec is parsed and its target checked before
//! any is held.

use radiod_api::v1 as pb;
use radiod_api::v1::fault_server;
use tonic::{Request, Response, Status};

use super::Api;

/// Most specs one InjectFaults takes.
pub const MAX_SPECS: usize = 64;
/// Longest spec, bytes.
pub const MAX_SPEC_LEN: usize = 256;

#[derive(Debug, Clone)]
pub struct FaultService {
    api: Api,
}

impl FaultService {
    pub fn new(api: Api) -> FaultService {
        FaultService { api }
    }
}

#[cfg(feature = "sim")]
fn not_sim() -> Status {
    Status::failed_precondition(
        "faults are injected only into the simulated air (radiod --sim N, or radios of kind \
         sim); this daemon drives real radios",
    )
}

#[cfg(feature = "sim")]
mod imp {
    use std::time::Duration;

    use sim::fault::{FaultError, FaultKind, HeldFault, ScheduledFault};

    use super::*;
    use crate::server::fleet::duration;
    use crate::sim_fleet::world::{lock_async, SharedWorld};

    pub(super) fn world(api: &Api) -> Result<&SharedWorld, Status> {
        api.daemon.sim_world().ok_or_else(not_sim)
    }

    pub(super) fn held(h: &HeldFault) -> pb::InjectedFault {
        pb::InjectedFault {
            id: h.id,
            spec: h.fault.to_spec(),
            kind: h.fault.fault.kind().name().to_owned(),
            target: h.fault.fault.target().unwrap_or_default().to_owned(),
            start: Some(duration(Duration::from_nanos(h.fault.at.as_nanos()))),
            duration: Some(duration(Duration::from_nanos(h.fault.duration_ns))),
            active: h.active,
        }
    }

    fn status(e: FaultError) -> Status {
        match e {
            FaultError::TooMany { .. } => Status::resource_exhausted(e.to_string()),
            _ => Status::invalid_argument(e.to_string()),
        }
    }

    pub(super) async fn inject(
        api: &Api,
        specs: &[String],
    ) -> Result<Vec<pb::InjectedFault>, Status> {
        let world = world(api)?;
        if specs.is_empty() {
            return Err(Status::invalid_argument("specs: give at least one fault"));
        }
        if specs.len() > MAX_SPECS {
            return Err(Status::invalid_argument(format!(
                "specs: at most {MAX_SPECS} per call, not {}",
                specs.len()
            )));
        }
        let mut parsed = Vec::with_capacity(specs.len());
        for (i, s) in specs.iter().enumerate() {
            if s.len() > MAX_SPEC_LEN {
                return Err(Status::invalid_argument(format!(
                    "specs[{i}]: at most {MAX_SPEC_LEN} bytes, not {}",
                    s.len()
                )));
            }
            let f = ScheduledFault::parse_spec(s)
                .map_err(|e| Status::invalid_argument(format!("specs[{i}]: {e}")))?;
            if f.fault.kind() == FaultKind::ClientVanish {
                return Err(Status::invalid_argument(format!(
                    "specs[{i}]: client-vanish is a client's action (the chaos runner drops its \
                     own connection), not a fault of the simulated air"
                )));
            }
            parsed.push(f);
        }
        let mut w = lock_async(world).await;
        let now = w.sim_now();
        let count = w.faults().list(now).len();
        if count + parsed.len() > sim::fault::MAX_FAULTS {
            return Err(status(FaultError::TooMany {
                max: sim::fault::MAX_FAULTS,
            }));
        }
        // Check every target before holding any (all or nothing).
        for (i, f) in parsed.iter().enumerate() {
            if let Some(t) = f.fault.target() {
                if w.faults().vehicle_of(t).is_none() {
                    return Err(Status::invalid_argument(format!(
                        "specs[{i}]: {}",
                        FaultError::UnknownTarget {
                            kind: f.fault.kind(),
                            target: t.chars().take(64).collect(),
                        }
                    )));
                }
            }
        }
        let mut ids = Vec::with_capacity(parsed.len());
        for mut f in parsed {
            f.at = now.saturating_add_nanos(f.at.as_nanos());
            ids.push(w.faults_mut().inject(f).map_err(status)?);
        }
        let list = w.faults().list(now);
        Ok(ids
            .iter()
            .filter_map(|id| list.iter().find(|h| h.id == *id).map(held))
            .collect())
    }
}

#[tonic::async_trait]
impl fault_server::Fault for FaultService {
    async fn inject_faults(
        &self,
        request: Request<pb::InjectFaultsRequest>,
    ) -> Result<Response<pb::InjectFaultsResponse>, Status> {
        #[cfg(feature = "sim")]
        {
            let faults = imp::inject(&self.api, &request.get_ref().specs).await?;
            for f in &faults {
                tracing::info!(id = f.id, spec = %f.spec, "fault injected through the API");
            }
            Ok(Response::new(pb::InjectFaultsResponse { faults }))
        }
        #[cfg(not(feature = "sim"))]
        {
            let _ = (request, &self.api);
            Err(no_simulator())
        }
    }

    async fn list_faults(
        &self,
        _request: Request<pb::ListFaultsRequest>,
    ) -> Result<Response<pb::ListFaultsResponse>, Status> {
        #[cfg(feature = "sim")]
        {
            let world = imp::world(&self.api)?;
            let w = crate::sim_fleet::world::lock_async(world).await;
            let now = w.sim_now();
            let faults = w.faults().list(now).iter().map(imp::held).collect();
            Ok(Response::new(pb::ListFaultsResponse {
                faults,
                sim_time: Some(super::fleet::duration(std::time::Duration::from_nanos(
                    now.as_nanos(),
                ))),
            }))
        }
        #[cfg(not(feature = "sim"))]
        {
            let _ = &self.api;
            Err(no_simulator())
        }
    }

    async fn clear_faults(
        &self,
        _request: Request<pb::ClearFaultsRequest>,
    ) -> Result<Response<pb::ClearFaultsResponse>, Status> {
        #[cfg(feature = "sim")]
        {
            let world = imp::world(&self.api)?;
            let n = crate::sim_fleet::world::lock_async(world)
                .await
                .faults_mut()
                .clear();
            tracing::info!(cleared = n, "faults cleared through the API");
            Ok(Response::new(pb::ClearFaultsResponse {
                cleared: u32::try_from(n).unwrap_or(u32::MAX),
            }))
        }
        #[cfg(not(feature = "sim"))]
        {
            let _ = &self.api;
            Err(no_simulator())
        }
    }
}

#[cfg(not(feature = "sim"))]
fn no_simulator() -> Status {
    Status::failed_precondition(
        "faults are injected only into the simulated air, and this radiod was built without \
         the simulator (cargo feature `sim`)",
    )
}
