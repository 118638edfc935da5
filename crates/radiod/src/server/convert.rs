//! Between the API's types and radiod's: frames, states, targets, errors.
//!
//! # Frames
//! The API speaks the mocap world frame, z up (common.proto); radiod's internals and the
//! thesis firmware speak NED. With the default `zup_to_ned` transform the two differ by a
//! half turn about x: `(x, y, z)_ned = (x, −y, −z)_world`, and yaw changes sign. Nothing else
//! in the server converts frames.

use std::collections::BTreeSet;

use radiod_api::v1 as pb;
use tonic::Status;

use crate::fleet::{SessionError, SessionState};

/// A world (z up) point in NED.
pub fn world_to_ned(v: [f64; 3]) -> [f32; 3] {
    [v[0] as f32, -(v[1] as f32), -(v[2] as f32)]
}

/// A NED point in the world frame (z up).
pub fn ned_to_world(v: [f32; 3]) -> pb::Vector3 {
    pb::Vector3 {
        x: f64::from(v[0]),
        y: -f64::from(v[1]),
        z: -f64::from(v[2]),
    }
}

/// Yaw about world z up ↔ yaw about NED z down.
pub fn yaw_flip(yaw: f64) -> f64 {
    -yaw
}

/// A vector from a request, which must be present and finite.
pub fn finite_vector(v: Option<&pb::Vector3>, field: &str) -> Result<[f64; 3], Status> {
    let v = v.ok_or_else(|| Status::invalid_argument(format!("{field} is required")))?;
    let a = [v.x, v.y, v.z];
    if a.iter().all(|c| c.is_finite()) {
        Ok(a)
    } else {
        Err(Status::invalid_argument(format!(
            "{field} must be finite, got ({}, {}, {})",
            v.x, v.y, v.z
        )))
    }
}

/// A scalar from a request, which must be finite.
pub fn finite(v: f64, field: &str) -> Result<f64, Status> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(Status::invalid_argument(format!(
            "{field} must be finite, got {v}"
        )))
    }
}

pub fn state_to_pb(s: SessionState) -> pb::FlightState {
    match s {
        SessionState::Connecting => pb::FlightState::Connecting,
        SessionState::Initializing => pb::FlightState::Initializing,
        SessionState::Ready => pb::FlightState::Ready,
        SessionState::TakingOff => pb::FlightState::TakingOff,
        SessionState::Flying => pb::FlightState::Flying,
        SessionState::Landing => pb::FlightState::Landing,
        SessionState::Landed => pb::FlightState::Landed,
        SessionState::Lost => pb::FlightState::Lost,
        SessionState::Emergency => pb::FlightState::Emergency,
    }
}

/// A session's error as a gRPC status (the codes the protos promise).
pub fn session_status(e: SessionError) -> Status {
    match e {
        SessionError::NotFound(m) => Status::not_found(format!("no Crazyflie named {m:?}")),
        SessionError::InvalidArgument(m) => Status::invalid_argument(m),
        SessionError::FailedPrecondition(m) => Status::failed_precondition(m),
        SessionError::Unavailable(m) => Status::unavailable(m),
    }
}

/// What a Target resolves against: every Crazyflie's name and groups.
pub trait Roster {
    fn names(&self) -> Vec<String>;
    fn groups_of(&self, name: &str) -> Vec<String>;
}

/// Resolve `target` to a sorted set of names. `None` is `default_all` (ListCfs, WatchFleet)
/// or INVALID_ARGUMENT; unknown names and empty groups are NOT_FOUND.
pub fn resolve(
    roster: &impl Roster,
    target: Option<&pb::Target>,
    default_all: bool,
) -> Result<Vec<String>, Status> {
    use pb::target::Selector;
    let names = roster.names();
    let selector = match target.and_then(|t| t.selector.as_ref()) {
        Some(s) => s,
        None if default_all => return Ok(names),
        None => {
            return Err(Status::invalid_argument(
                "target: set one of names, group or all",
            ))
        }
    };
    match selector {
        Selector::All(true) => Ok(names),
        Selector::All(false) => Err(Status::invalid_argument(
            "target.all must be true when it is the selector",
        )),
        Selector::Names(n) => {
            if n.names.is_empty() {
                return Err(Status::invalid_argument("target.names is empty"));
            }
            let mut out = BTreeSet::new();
            for name in &n.names {
                if !names.contains(name) {
                    return Err(Status::not_found(format!("no Crazyflie named {name:?}")));
                }
                out.insert(name.clone());
            }
            Ok(out.into_iter().collect())
        }
        Selector::Group(g) => {
            let out: Vec<String> = names
                .into_iter()
                .filter(|n| roster.groups_of(n).iter().any(|x| x == g))
                .collect();
            if out.is_empty() {
                Err(Status::not_found(format!("no Crazyflie in group {g:?}")))
            } else {
                Ok(out)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct R;
    impl Roster for R {
        fn names(&self) -> Vec<String> {
            vec!["cf1".into(), "cf2".into(), "cf3".into()]
        }
        fn groups_of(&self, name: &str) -> Vec<String> {
            if name == "cf3" {
                vec!["east".into()]
            } else {
                vec![]
            }
        }
    }

    fn names(n: &[&str]) -> pb::Target {
        pb::Target {
            selector: Some(pb::target::Selector::Names(pb::CfNames {
                names: n.iter().map(|s| (*s).to_owned()).collect(),
            })),
        }
    }

    #[test]
    fn targets_resolve_or_fail_with_the_right_code() {
        assert_eq!(resolve(&R, None, true).unwrap().len(), 3);
        assert_eq!(
            resolve(&R, None, false).unwrap_err().code(),
            tonic::Code::InvalidArgument
        );
        assert_eq!(
            resolve(&R, Some(&names(&["cf2", "cf1", "cf2"])), false).unwrap(),
            vec!["cf1", "cf2"]
        );
        assert_eq!(
            resolve(&R, Some(&names(&["cf9"])), false)
                .unwrap_err()
                .code(),
            tonic::Code::NotFound
        );
        let g = pb::Target {
            selector: Some(pb::target::Selector::Group("east".into())),
        };
        assert_eq!(resolve(&R, Some(&g), false).unwrap(), vec!["cf3"]);
        let g = pb::Target {
            selector: Some(pb::target::Selector::Group("west".into())),
        };
        assert_eq!(
            resolve(&R, Some(&g), false).unwrap_err().code(),
            tonic::Code::NotFound
        );
    }

    #[test]
    fn frames_round_trip_and_nan_is_refused() {
        let v = ned_to_world(world_to_ned([1.0, 2.0, 3.0]));
        assert_eq!((v.x, v.y, v.z), (1.0, 2.0, 3.0));
        assert_eq!(world_to_ned([0.0, 1.0, 0.5]), [0.0, -1.0, -0.5]);
        let bad = pb::Vector3 {
            x: f64::NAN,
            y: 0.0,
            z: 0.0,
        };
        assert_eq!(
            finite_vector(Some(&bad), "goal").unwrap_err().code(),
            tonic::Code::InvalidArgument
        );
    }
}
