//! Between the API's types and radiod's: frames, states, targets, errors.
//!
//! # Frames
//! The API speaks the mocap world frame, z up (common.proto); radiod's internals and the
//! thesis firmware speak NED. With the default `zup_to_ned` transform the two differ by a
//! half turn about x: `(x, y, z)_ned = (x, −y, −z)_world`, and yaw changes sign. Nothing else
//! in the server converts frames.

use std::collections::BTreeSet;
use std::future::Future;

use radiod_api::v1 as pb;
use tonic::Status;

use crate::fleet::{SessionError, SessionHandle, SessionState};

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

/// The largest yaw (or yaw offset) accepted, in magnitude: two turns. Any heading is within
/// one turn of zero either way; beyond two, the number is a units mistake (degrees for
/// radians) or garbage, and wrapping it would fly an arbitrary heading.
pub const MAX_YAW_RAD: f64 = 2.0 * std::f64::consts::TAU;
/// The largest acceleration component accepted in a full-state setpoint: 5 g, well past
/// what a Crazyflie can follow.
pub const MAX_ACCEL_MPS2: f64 = 50.0;
/// The largest angular rate (yaw rates, full-state body rates): the gyro's ±2000 °/s.
pub const MAX_RATE_RPS: f64 = 35.0;
/// Client-given names are quoted in error messages up to this many characters (a 1 MB name
/// would make a 1 MB status trailer).
pub const MAX_NAME_SHOWN: usize = 64;

/// `name` as an error message quotes it: Debug-quoted, cut to [`MAX_NAME_SHOWN`] characters
/// with its full length said.
pub fn shown(name: &str) -> String {
    let n = name.chars().count();
    if n <= MAX_NAME_SHOWN {
        format!("{name:?}")
    } else {
        let head: String = name.chars().take(MAX_NAME_SHOWN).collect();
        format!("{head:?}… ({n} characters)")
    }
}

/// True for a number radiod can pass on: finite, and finite once narrowed to the f32 the
/// firmware and the setpoint packets carry.
fn fits_f32(v: f64) -> bool {
    v.is_finite() && v.abs() <= f64::from(f32::MAX)
}

pub fn finite_vector(v: Option<&pb::Vector3>, field: &str) -> Result<[f64; 3], Status> {
    let v = v.ok_or_else(|| Status::invalid_argument(format!("{field} is required")))?;
    let a = [v.x, v.y, v.z];
    if a.iter().all(|c| fits_f32(*c)) {
        Ok(a)
    } else {
        Err(Status::invalid_argument(format!(
            "{field} must be finite (as an f32), got ({}, {}, {})",
            v.x, v.y, v.z
        )))
    }
}

pub fn finite(v: f64, field: &str) -> Result<f64, Status> {
    if fits_f32(v) {
        Ok(v)
    } else {
        Err(Status::invalid_argument(format!(
            "{field} must be finite (as an f32), got {v}"
        )))
    }
}

/// A finite `v` of magnitude at most `max` (`unit` for the message).
pub fn within(v: f64, field: &str, max: f64, unit: &str) -> Result<f64, Status> {
    let v = finite(v, field)?;
    if v.abs() <= max {
        Ok(v)
    } else {
        Err(Status::invalid_argument(format!(
            "{field} {v} {unit} is outside -{max}..{max} {unit}"
        )))
    }
}

/// A required vector whose every component is finite and of magnitude at most `max`.
pub fn within_vector(
    v: Option<&pb::Vector3>,
    field: &str,
    max: f64,
    unit: &str,
) -> Result<[f64; 3], Status> {
    let a = finite_vector(v, field)?;
    if a.iter().all(|c| c.abs() <= max) {
        Ok(a)
    } else {
        Err(Status::invalid_argument(format!(
            "{field} ({}, {}, {}) {unit}: each component must be within -{max}..{max} {unit}",
            a[0], a[1], a[2]
        )))
    }
}

/// A heading or heading offset: finite and within ±[`MAX_YAW_RAD`].
pub fn yaw(v: f64, field: &str) -> Result<f64, Status> {
    within(v, field, MAX_YAW_RAD, "rad")
}

/// An angular rate: finite and within ±[`MAX_RATE_RPS`].
pub fn rate(v: f64, field: &str) -> Result<f64, Status> {
    within(v, field, MAX_RATE_RPS, "rad/s")
}

/// A `google.protobuf.Duration` as the proto defines it: nanos within ±999 999 999 and of
/// the seconds' sign, and not negative. A nanos field of 2e9 is not "2 s more": it is a
/// malformed message, INVALID_ARGUMENT.
pub fn duration(d: &prost_types::Duration, field: &str) -> Result<std::time::Duration, Status> {
    if !(-999_999_999..=999_999_999).contains(&d.nanos) {
        return Err(Status::invalid_argument(format!(
            "{field}: nanos {} is outside -999999999..999999999",
            d.nanos
        )));
    }
    if (d.seconds > 0 && d.nanos < 0) || (d.seconds < 0 && d.nanos > 0) {
        return Err(Status::invalid_argument(format!(
            "{field}: seconds {} and nanos {} have different signs",
            d.seconds, d.nanos
        )));
    }
    if d.seconds < 0 || d.nanos < 0 {
        return Err(Status::invalid_argument(format!(
            "{field} must not be negative"
        )));
    }
    // Both non-negative and nanos below one second: exact.
    Ok(std::time::Duration::new(
        d.seconds.unsigned_abs(),
        d.nanos.unsigned_abs(),
    ))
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
        SessionError::NotFound(m) => Status::not_found(format!("no Crazyflie named {}", shown(&m))),
        SessionError::InvalidArgument(m) => Status::invalid_argument(m),
        SessionError::FailedPrecondition(m) => Status::failed_precondition(m),
        SessionError::Unavailable(m) => Status::unavailable(m),
    }
}

/// A request's `cf` field, which must name a Crazyflie: INVALID_ARGUMENT when it is empty.
pub fn required_cf(name: &str) -> Result<(), Status> {
    if name.is_empty() {
        Err(Status::invalid_argument("cf: a Crazyflie name is required"))
    } else {
        Ok(())
    }
}

/// A session's error as a status that names its Crazyflie.
pub fn named(e: SessionError, name: &str) -> Status {
    partial(e, name, &[], "")
}

/// A session's refusal for `name` after a command had already reached the Crazyflies in
/// `done`: the status says which (`verb` is what happened to them: "commanded", "written").
pub fn partial(e: SessionError, name: &str, done: &[String], verb: &str) -> Status {
    let s = session_status(e);
    let already = if done.is_empty() {
        String::new()
    } else {
        format!(" (already {verb}: {})", done.join(", "))
    };
    Status::new(s.code(), format!("{name}: {}{already}", s.message()))
}

/// One step of a multi-Crazyflie command: the session it goes to, perhaps with what was
/// worked out for that Crazyflie while the plan was checked.
pub trait Planned {
    fn session(&self) -> &SessionHandle;
}

impl Planned for SessionHandle {
    fn session(&self) -> &SessionHandle {
        self
    }
}

impl Planned for &SessionHandle {
    fn session(&self) -> &SessionHandle {
        self
    }
}

impl<T> Planned for (SessionHandle, T) {
    fn session(&self) -> &SessionHandle {
        &self.0
    }
}

impl<T> Planned for (&SessionHandle, T) {
    fn session(&self) -> &SessionHandle {
        self.0
    }
}

/// Runs `op` on each step of a plan in turn, once every target has been checked. The first
/// refusal stops the rest, and its status names the Crazyflies already `verb` ([`partial`]).
/// Returns the names reached, in the plan's order.
pub async fn in_turn<P, F, Fut>(
    plan: impl IntoIterator<Item = P>,
    verb: &str,
    mut op: F,
) -> Result<Vec<String>, Status>
where
    P: Planned,
    F: FnMut(P) -> Fut,
    Fut: Future<Output = Result<(), SessionError>>,
{
    let mut done = Vec::new();
    for step in plan {
        let name = step.session().name().to_owned();
        op(step).await.map_err(|e| partial(e, &name, &done, verb))?;
        done.push(name);
    }
    Ok(done)
}

/// What a Target resolves against: every Crazyflie's name and groups.
pub trait Roster {
    fn names(&self) -> Vec<String>;
    fn groups_of(&self, name: &str) -> Vec<String>;
    /// The refusal for a name that is not here but another federated host flies.
    fn remote_refusal(&self, _name: &str) -> Option<Status> {
        None
    }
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
                    if let Some(refusal) = roster.remote_refusal(name) {
                        return Err(refusal);
                    }
                    return Err(Status::not_found(format!(
                        "no Crazyflie named {}",
                        shown(name)
                    )));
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
                Err(Status::not_found(format!(
                    "no Crazyflie in group {}",
                    shown(g)
                )))
            } else {
                Ok(out)
            }
        }
    }
}

/// The part of a target this host flies, and the names it gives that this host does not.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Split {
    /// Sorted.
    pub here: Vec<String>,
    /// Names (of a `names` target) that are not here, sorted.
    pub elsewhere: Vec<String>,
}

/// [`resolve`] for a command that every federated host carries out on its own part (the
/// emergency stop): the same checks of the target's form, but names not here and a group with
/// no member here are not errors; the caller decides what they are.
pub fn split(roster: &impl Roster, target: Option<&pb::Target>) -> Result<Split, Status> {
    use pb::target::Selector;
    let names = roster.names();
    match target.and_then(|t| t.selector.as_ref()) {
        None => Err(Status::invalid_argument(
            "target: set one of names, group or all",
        )),
        Some(Selector::All(false)) => Err(Status::invalid_argument(
            "target.all must be true when it is the selector",
        )),
        Some(Selector::All(true)) => Ok(Split {
            here: names,
            elsewhere: Vec::new(),
        }),
        Some(Selector::Names(n)) if n.names.is_empty() => {
            Err(Status::invalid_argument("target.names is empty"))
        }
        Some(Selector::Names(n)) => {
            let asked: BTreeSet<&String> = n.names.iter().collect();
            let (here, elsewhere): (Vec<&String>, Vec<&String>) =
                asked.into_iter().partition(|a| names.contains(a));
            Ok(Split {
                here: here.into_iter().cloned().collect(),
                elsewhere: elsewhere.into_iter().cloned().collect(),
            })
        }
        Some(Selector::Group(g)) => Ok(Split {
            here: names
                .into_iter()
                .filter(|n| roster.groups_of(n).iter().any(|x| x == g))
                .collect(),
            elsewhere: Vec::new(),
        }),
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
    fn a_split_keeps_this_hosts_part_and_the_names_it_does_not_fly() {
        assert_eq!(
            split(&R, Some(&names(&["cf9", "cf2", "cf9", "cf1"]))).unwrap(),
            Split {
                here: vec!["cf1".into(), "cf2".into()],
                elsewhere: vec!["cf9".into()],
            }
        );
        let all = pb::Target {
            selector: Some(pb::target::Selector::All(true)),
        };
        assert_eq!(split(&R, Some(&all)).unwrap().here.len(), 3);
        // A group with no member here is this host's empty part, not NOT_FOUND.
        let g = pb::Target {
            selector: Some(pb::target::Selector::Group("west".into())),
        };
        assert_eq!(split(&R, Some(&g)).unwrap(), Split::default());
        // The target's form is checked as resolve checks it.
        for bad in [
            None,
            Some(names(&[])),
            Some(pb::Target {
                selector: Some(pb::target::Selector::All(false)),
            }),
        ] {
            assert_eq!(
                split(&R, bad.as_ref()).unwrap_err().code(),
                tonic::Code::InvalidArgument,
                "{bad:?}"
            );
        }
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

    #[test]
    fn values_finite_in_f64_but_not_in_f32_are_invalid() {
        for v in [1e300, -1e39, f64::NAN, f64::INFINITY] {
            let e = finite(v, "x").unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{v}");
        }
        assert_eq!(finite(3.0e38, "x").unwrap(), 3.0e38);
        let big = pb::Vector3 {
            x: 0.0,
            y: 1e300,
            z: 0.0,
        };
        assert!(finite_vector(Some(&big), "v").is_err());
    }

    #[test]
    fn yaw_and_rates_outside_their_range_are_invalid() {
        assert!(yaw(1e300, "yaw").is_err());
        assert!(yaw(-13.0, "yaw").is_err());
        assert_eq!(yaw(-12.0, "yaw").unwrap(), -12.0);
        assert!(rate(36.0, "r").is_err());
        let a = pb::Vector3 {
            x: 0.0,
            y: 0.0,
            z: 1e300,
        };
        let e = within_vector(Some(&a), "acc", MAX_ACCEL_MPS2, "m/s^2").unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
    }

    #[test]
    fn durations_are_taken_only_in_their_normal_form() {
        let d = |seconds, nanos| prost_types::Duration { seconds, nanos };
        assert_eq!(
            duration(&d(1, 500_000_000), "d").unwrap(),
            std::time::Duration::from_millis(1500)
        );
        // 2e9 nanos used to be taken as 2 s more.
        for bad in [
            d(1, 2_000_000_000),
            d(0, -1_000_000_000),
            d(1, -1),
            d(-1, 0),
        ] {
            let e = duration(&bad, "d").unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{bad:?}");
        }
    }

    #[test]
    fn long_names_are_cut_in_messages() {
        let long = "x".repeat(1 << 20);
        let e = resolve(&R, Some(&names(&[long.as_str()])), false).unwrap_err();
        assert_eq!(e.code(), tonic::Code::NotFound);
        assert!(e.message().len() < 200, "{} bytes", e.message().len());
        assert!(
            e.message().contains("1048576 characters"),
            "{}",
            e.message()
        );
        assert_eq!(shown("cf1"), "\"cf1\"");
    }
}
