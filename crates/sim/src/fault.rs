//! Faults you can inject into the simulated fleet, scheduled in simulated time.
//!
//! A [`FaultPlan`] is a list of [`ScheduledFault`]s: what goes wrong ([`Fault`]), when
//! ([`ScheduledFault::at`], simulated time) and for how long. Plans come from a TOML or JSON
//! file ([`FaultPlan::parse`]), from the short form of a command line
//! ([`ScheduledFault::parse_spec`], e.g. `mocap-cut:cf2@5s+2s`), or from a seed
//! ([`FaultPlan::random`]). A [`FaultInjector`] holds a plan while a run goes on: the code that
//! owns each simulated part asks it, at the simulated time it is at, whether a fault applies
//! (`mocap_cut`, `mocap_garbage`, `drop_packet`, `usb`, `battery_sag_v`) and takes the
//! one-shot faults (a reboot, a client that vanishes) from [`FaultInjector::poll_due`].
//! The grammar and what each fault does are in `docs/faults.md`.
//!
//! # Invariants
//! - Sans-IO: no clock (time is passed in), no IO, no OS randomness. Every draw comes from a
//!   `seedrng` stream derived from the injector's seed and the fault's id, the vehicle and
//!   the direction, so the same seed, plan and sequence of queries give the same run, and a
//!   fault's draws do not depend on any other fault's.
//! - Bounded: at most [`MAX_FAULTS`] faults are held (an injection past that is
//!   [`FaultError::TooMany`]); a fault that has ended and been reported is dropped by
//!   [`FaultInjector::poll_due`]; durations are at most [`MAX_DURATION_MS`].
//! - Bad input is a typed [`FaultError`] naming the field, never a panic.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::rng::{derive_seed, Rng};
use crate::sensors::MocapFrame;
use crate::time::SimTime;

pub use netemu::GilbertElliott;

/// Most faults a plan or an injector holds.
pub const MAX_FAULTS: usize = 1024;
/// Longest fault (ms): one day.
pub const MAX_DURATION_MS: u64 = 24 * 3600 * 1000;
/// Latest start (ms): one year of simulated time.
pub const MAX_AT_MS: u64 = 365 * 24 * 3600 * 1000;
/// Longest target name (bytes).
pub const MAX_TARGET_LEN: usize = 64;
/// How old a [`Garbage::Stale`] frame claims to be (ns).
pub const STALE_BY_NS: u64 = 2_000_000_000;
/// How far before the previous frame a [`Garbage::OutOfOrder`] frame claims to be (ns).
pub const OUT_OF_ORDER_BY_NS: u64 = 50_000_000;
/// Where the twin of a [`Garbage::DuplicateName`] pose is, from the real one (m, along x).
pub const DUPLICATE_OFFSET_M: f64 = 1.0;
/// Largest battery sag (V): a full cell's voltage.
pub const MAX_DROP_V: f64 = 4.2;

/// The kinds of fault, as the file's `kind` and the short form's first word spell them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FaultKind {
    MocapCut,
    MocapGarbage,
    RadioLoss,
    DongleUnplug,
    UsbError,
    Reboot,
    BatterySag,
    ClientVanish,
}

impl FaultKind {
    pub const ALL: [FaultKind; 8] = [
        FaultKind::MocapCut,
        FaultKind::MocapGarbage,
        FaultKind::RadioLoss,
        FaultKind::DongleUnplug,
        FaultKind::UsbError,
        FaultKind::Reboot,
        FaultKind::BatterySag,
        FaultKind::ClientVanish,
    ];

    pub fn name(self) -> &'static str {
        match self {
            FaultKind::MocapCut => "mocap-cut",
            FaultKind::MocapGarbage => "mocap-garbage",
            FaultKind::RadioLoss => "radio-loss",
            FaultKind::DongleUnplug => "dongle-unplug",
            FaultKind::UsbError => "usb-error",
            FaultKind::Reboot => "reboot",
            FaultKind::BatterySag => "battery-sag",
            FaultKind::ClientVanish => "client-vanish",
        }
    }

    /// A one-shot fault has no duration: it happens at its time, once.
    pub fn is_one_shot(self) -> bool {
        matches!(self, FaultKind::Reboot | FaultKind::ClientVanish)
    }

    /// Whether it names a vehicle (`target`); the others apply to every radio or client.
    fn takes_target(self) -> bool {
        !matches!(
            self,
            FaultKind::DongleUnplug | FaultKind::UsbError | FaultKind::ClientVanish
        )
    }
}

impl core::fmt::Display for FaultKind {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// What is wrong with the mocap frames of a [`Fault::MocapGarbage`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Garbage {
    /// The position is NaN.
    Nan,
    /// The body's name is not one anybody tracks ([`wrong_name`]).
    WrongName,
    /// A second body with the same name, [`DUPLICATE_OFFSET_M`] away.
    DuplicateName,
    /// The capture time is before the previous frame's.
    OutOfOrder,
    /// The capture time is [`STALE_BY_NS`] old.
    Stale,
}

impl Garbage {
    /// Garbles `frame` for the kinds that change the frame itself (NaN, out-of-order, stale);
    /// `previous` is the capture time of the last frame delivered for this body. The name
    /// kinds are the caller's ([`wrong_name`], [`duplicate_of`]); for them this does nothing.
    pub fn garble(self, frame: &mut MocapFrame, previous: Option<SimTime>) {
        match self {
            Garbage::Nan => {
                frame.position_ned_m.x = f64::NAN;
                frame.position_ned_m.y = f64::NAN;
                frame.position_ned_m.z = f64::NAN;
            }
            Garbage::OutOfOrder => {
                let before = previous.unwrap_or(frame.captured_at).min(frame.captured_at);
                frame.captured_at = SimTime(before.0.saturating_sub(OUT_OF_ORDER_BY_NS));
            }
            Garbage::Stale => {
                frame.captured_at = SimTime(frame.captured_at.0.saturating_sub(STALE_BY_NS));
            }
            Garbage::WrongName | Garbage::DuplicateName => {}
        }
    }
}

/// The name a [`Garbage::WrongName`] pose carries instead of `body`'s.
pub fn wrong_name(body: &str) -> String {
    format!("{body}-unknown")
}

/// The twin a [`Garbage::DuplicateName`] adds: the same name, [`DUPLICATE_OFFSET_M`] away.
pub fn duplicate_of(frame: &MocapFrame) -> MocapFrame {
    let mut twin = *frame;
    twin.position_ned_m.x += DUPLICATE_OFFSET_M;
    twin
}

/// Which packets a [`Fault::RadioLoss`] loses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LossDirection {
    /// Host → Crazyflie: the vehicle never sees the packet (no ack; a broadcast unheard).
    Uplink,
    /// Crazyflie → host: an ack that carries a downlink packet is lost (the vehicle saw the
    /// uplink; the dongle sees no ack). Over UDP, a datagram from the vehicle.
    Downlink,
    /// Every ack, empty ones too. Over UDP, the same as `downlink`.
    Ack,
}

impl LossDirection {
    fn index(self) -> u64 {
        match self {
            LossDirection::Uplink => 1,
            LossDirection::Downlink => 2,
            LossDirection::Ack => 3,
        }
    }
}

/// How a [`Fault::RadioLoss`] decides each packet.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LossModel {
    /// Each packet lost with probability `p`, independently.
    Bernoulli { p: f64 },
    /// Bursts: netemu's two-state chain, stepped once per packet.
    GilbertElliott(GilbertElliott),
}

/// A USB error a [`Fault::UsbError`] makes every transfer fail with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum UsbErrorKind {
    Timeout,
    Pipe,
    NoDevice,
}

/// What the simulated dongles do while a USB fault is active ([`FaultInjector::usb`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum UsbFault {
    /// Unplugged: no device until the fault ends (plugged back).
    Unplugged,
    Error(UsbErrorKind),
}

/// One fault. `target` is a vehicle's name in the world (`cf1`..`cfN`); `None` is every one.
#[derive(Clone, Debug, PartialEq)]
pub enum Fault {
    /// No mocap frames for the body.
    MocapCut { target: Option<String> },
    /// Frames arrive, wrong.
    MocapGarbage {
        target: Option<String>,
        garbage: Garbage,
    },
    RadioLoss {
        target: Option<String>,
        direction: LossDirection,
        model: LossModel,
    },
    /// Every simulated dongle is unplugged, and plugged back when the fault ends.
    DongleUnplug,
    /// Every transfer of every simulated dongle fails with `error`.
    UsbError { error: UsbErrorKind },
    /// The vehicle power-cycles (one shot): log blocks, Safelink state, params and watchdogs
    /// are gone.
    Reboot { target: String },
    /// The battery's terminal voltage drops by `drop_v` (a brown-out when deep enough).
    BatterySag { target: Option<String>, drop_v: f64 },
    /// A gRPC client holding a lease disappears without a word (one shot; a client-side action
    /// the chaos runner performs; the simulated air ignores it).
    ClientVanish,
}

impl Fault {
    pub fn kind(&self) -> FaultKind {
        match self {
            Fault::MocapCut { .. } => FaultKind::MocapCut,
            Fault::MocapGarbage { .. } => FaultKind::MocapGarbage,
            Fault::RadioLoss { .. } => FaultKind::RadioLoss,
            Fault::DongleUnplug => FaultKind::DongleUnplug,
            Fault::UsbError { .. } => FaultKind::UsbError,
            Fault::Reboot { .. } => FaultKind::Reboot,
            Fault::BatterySag { .. } => FaultKind::BatterySag,
            Fault::ClientVanish => FaultKind::ClientVanish,
        }
    }

    /// The vehicle it names, if any.
    pub fn target(&self) -> Option<&str> {
        match self {
            Fault::MocapCut { target }
            | Fault::MocapGarbage { target, .. }
            | Fault::RadioLoss { target, .. }
            | Fault::BatterySag { target, .. } => target.as_deref(),
            Fault::Reboot { target } => Some(target),
            Fault::DongleUnplug | Fault::UsbError { .. } | Fault::ClientVanish => None,
        }
    }
}

/// A fault, when it starts, and how long it lasts (0 for the one-shot kinds).
///
/// In a file it is a table of `kind`, `at_ms`, `duration_ms` and the kind's own fields
/// (`target`, `garbage`, `direction`, `p` or `gilbert_elliott`, `error`, `drop_v`); unknown
/// fields and fields of another kind are refused.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawFault", into = "RawFault")]
pub struct ScheduledFault {
    pub at: SimTime,
    pub duration_ns: u64,
    pub fault: Fault,
}

impl ScheduledFault {
    /// When it ends (for a one-shot fault, its start).
    pub fn end(&self) -> SimTime {
        self.at.saturating_add_nanos(self.duration_ns)
    }

    /// Whether it applies at `now`: from `at` (inclusive) to its end (exclusive).
    pub fn is_active(&self, now: SimTime) -> bool {
        self.at <= now && now < self.end()
    }

    /// The short form (see `docs/faults.md`):
    /// `KIND[:TARGET]@AT[+DURATION][,KEY=VALUE]...`, times as `5s`, `1.5s` or `250ms`, the
    /// keys those of the file (`garbage`, `direction`, `p`, `error`, `drop_v`) and
    /// `ge=P_GOOD_TO_BAD/P_BAD_TO_GOOD[/LOSS_GOOD/LOSS_BAD]` for a Gilbert–Elliott loss.
    ///
    /// ```
    /// use sim::fault::{Fault, ScheduledFault};
    /// let f = ScheduledFault::parse_spec("mocap-cut:cf2@5s+2s")?;
    /// assert_eq!(f.fault, Fault::MocapCut { target: Some("cf2".into()) });
    /// assert_eq!((f.at.as_nanos(), f.duration_ns), (5_000_000_000, 2_000_000_000));
    /// # Ok::<(), sim::fault::FaultError>(())
    /// ```
    pub fn parse_spec(spec: &str) -> Result<ScheduledFault, FaultError> {
        parse_spec(spec).map_err(|what| FaultError::Spec {
            spec: clip(spec),
            what,
        })
    }

    /// The short form of this fault, which [`ScheduledFault::parse_spec`] reads back.
    pub fn to_spec(&self) -> String {
        let raw = RawFault::from(self.clone());
        let mut s = raw.kind.name().to_owned();
        if let Some(t) = &raw.target {
            s.push(':');
            s.push_str(t);
        }
        s.push_str(&format!("@{}ms", raw.at_ms));
        if let Some(d) = raw.duration_ms {
            s.push_str(&format!("+{d}ms"));
        }
        if let Some(g) = raw.garbage {
            s.push_str(&format!(",garbage={}", enum_name(&g)));
        }
        if let Some(d) = raw.direction {
            s.push_str(&format!(",direction={}", enum_name(&d)));
        }
        if let Some(p) = raw.p {
            s.push_str(&format!(",p={p}"));
        }
        if let Some(ge) = raw.gilbert_elliott {
            s.push_str(&format!(
                ",ge={}/{}/{}/{}",
                ge.p_good_to_bad, ge.p_bad_to_good, ge.loss_good, ge.loss_bad
            ));
        }
        if let Some(e) = raw.error {
            s.push_str(&format!(",error={}", enum_name(&e)));
        }
        if let Some(v) = raw.drop_v {
            s.push_str(&format!(",drop_v={v}"));
        }
        s
    }
}

fn enum_name<T: Serialize>(v: &T) -> String {
    match serde_json::to_value(v) {
        Ok(serde_json::Value::String(s)) => s,
        _ => String::new(),
    }
}

/// Why a plan, a fault or an injection was refused.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum FaultError {
    #[error("fault plan (TOML): {0}")]
    Toml(String),
    #[error("fault plan (JSON): {0}")]
    Json(String),
    #[error("fault spec {spec:?}: {what}")]
    Spec { spec: String, what: String },
    #[error("{kind}: {what}")]
    Invalid { kind: FaultKind, what: String },
    #[error("at most {max} faults are held")]
    TooMany { max: usize },
    #[error("{kind}: no vehicle named {target:?} in the simulated world")]
    UnknownTarget { kind: FaultKind, target: String },
}

/// A name cut to a bounded length for an error message.
fn clip(s: &str) -> String {
    const MAX: usize = 80;
    if s.len() <= MAX {
        return s.to_owned();
    }
    let mut end = MAX;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}…", s.get(..end).unwrap_or_default())
}

/// The file form of one fault (see [`ScheduledFault`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFault {
    kind: FaultKind,
    at_ms: u64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    duration_ms: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    target: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    garbage: Option<Garbage>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    direction: Option<LossDirection>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    p: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    gilbert_elliott: Option<GilbertElliott>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    error: Option<UsbErrorKind>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    drop_v: Option<f64>,
}

impl RawFault {
    fn new(kind: FaultKind, at_ms: u64) -> RawFault {
        RawFault {
            kind,
            at_ms,
            duration_ms: None,
            target: None,
            garbage: None,
            direction: None,
            p: None,
            gilbert_elliott: None,
            error: None,
            drop_v: None,
        }
    }
}

fn probability(name: &str, p: f64) -> Result<f64, String> {
    if p.is_finite() && (0.0..=1.0).contains(&p) {
        Ok(p)
    } else {
        Err(format!("`{name}` must be in [0, 1], not {p}"))
    }
}

impl TryFrom<RawFault> for ScheduledFault {
    type Error = FaultError;

    fn try_from(r: RawFault) -> Result<ScheduledFault, FaultError> {
        let kind = r.kind;
        let bad = |what: String| FaultError::Invalid { kind, what };
        let refuse = |field: &str, present: bool| -> Result<(), FaultError> {
            if present {
                Err(bad(format!("`{field}` does not apply to {kind}")))
            } else {
                Ok(())
            }
        };
        if r.at_ms > MAX_AT_MS {
            return Err(bad(format!("`at_ms` must be at most {MAX_AT_MS}")));
        }
        let duration_ms = if kind.is_one_shot() {
            refuse("duration_ms", r.duration_ms.is_some())?;
            0
        } else {
            match r.duration_ms {
                None => return Err(bad("`duration_ms` is required".into())),
                Some(0) => return Err(bad("`duration_ms` must be at least 1".into())),
                Some(d) if d > MAX_DURATION_MS => {
                    return Err(bad(format!(
                        "`duration_ms` must be at most {MAX_DURATION_MS}"
                    )))
                }
                Some(d) => d,
            }
        };
        if let Some(t) = &r.target {
            if !kind.takes_target() {
                return Err(bad(format!(
                    "`target` does not apply to {kind} (it applies to every radio or client)"
                )));
            }
            if t.is_empty() || t.len() > MAX_TARGET_LEN || t.chars().any(char::is_control) {
                return Err(bad(format!(
                    "`target` must be 1 to {MAX_TARGET_LEN} printable bytes, not {:?}",
                    clip(t)
                )));
            }
        }
        refuse(
            "garbage",
            r.garbage.is_some() && kind != FaultKind::MocapGarbage,
        )?;
        let loss = kind == FaultKind::RadioLoss;
        refuse("direction", r.direction.is_some() && !loss)?;
        refuse("p", r.p.is_some() && !loss)?;
        refuse("gilbert_elliott", r.gilbert_elliott.is_some() && !loss)?;
        refuse("error", r.error.is_some() && kind != FaultKind::UsbError)?;
        refuse(
            "drop_v",
            r.drop_v.is_some() && kind != FaultKind::BatterySag,
        )?;
        let target = r.target;
        let fault = match kind {
            FaultKind::MocapCut => Fault::MocapCut { target },
            FaultKind::MocapGarbage => Fault::MocapGarbage {
                target,
                garbage: r.garbage.ok_or_else(|| {
                    bad("`garbage` is required (nan, wrong-name, duplicate-name, out-of-order or stale)".into())
                })?,
            },
            FaultKind::RadioLoss => {
                let direction = r.direction.ok_or_else(|| {
                    bad("`direction` is required (uplink, downlink or ack)".into())
                })?;
                let model = match (r.p, r.gilbert_elliott) {
                    (Some(p), None) => LossModel::Bernoulli {
                        p: probability("p", p).map_err(bad)?,
                    },
                    (None, Some(ge)) => {
                        for (name, v) in [
                            ("gilbert_elliott.p_good_to_bad", ge.p_good_to_bad),
                            ("gilbert_elliott.p_bad_to_good", ge.p_bad_to_good),
                            ("gilbert_elliott.loss_good", ge.loss_good),
                            ("gilbert_elliott.loss_bad", ge.loss_bad),
                        ] {
                            probability(name, v).map_err(bad)?;
                        }
                        LossModel::GilbertElliott(ge)
                    }
                    _ => {
                        return Err(bad(
                            "exactly one of `p` (Bernoulli) and `gilbert_elliott` is required"
                                .into(),
                        ))
                    }
                };
                Fault::RadioLoss {
                    target,
                    direction,
                    model,
                }
            }
            FaultKind::DongleUnplug => Fault::DongleUnplug,
            FaultKind::UsbError => Fault::UsbError {
                error: r.error.ok_or_else(|| {
                    bad("`error` is required (timeout, pipe or no-device)".into())
                })?,
            },
            FaultKind::Reboot => Fault::Reboot {
                target: target.ok_or_else(|| bad("`target` (a vehicle) is required".into()))?,
            },
            FaultKind::BatterySag => {
                let v = r
                    .drop_v
                    .ok_or_else(|| bad("`drop_v` is required (volts)".into()))?;
                if !(v.is_finite() && v > 0.0 && v <= MAX_DROP_V) {
                    return Err(bad(format!(
                        "`drop_v` must be in (0, {MAX_DROP_V}] V, not {v}"
                    )));
                }
                Fault::BatterySag { target, drop_v: v }
            }
            FaultKind::ClientVanish => Fault::ClientVanish,
        };
        Ok(ScheduledFault {
            at: SimTime::from_millis(r.at_ms),
            duration_ns: duration_ms * 1_000_000,
            fault,
        })
    }
}

impl From<ScheduledFault> for RawFault {
    fn from(f: ScheduledFault) -> RawFault {
        let mut r = RawFault::new(f.fault.kind(), f.at.as_nanos() / 1_000_000);
        if !f.fault.kind().is_one_shot() {
            r.duration_ms = Some(f.duration_ns / 1_000_000);
        }
        match f.fault {
            Fault::MocapCut { target } => r.target = target,
            Fault::MocapGarbage { target, garbage } => {
                r.target = target;
                r.garbage = Some(garbage);
            }
            Fault::RadioLoss {
                target,
                direction,
                model,
            } => {
                r.target = target;
                r.direction = Some(direction);
                match model {
                    LossModel::Bernoulli { p } => r.p = Some(p),
                    LossModel::GilbertElliott(ge) => r.gilbert_elliott = Some(ge),
                }
            }
            Fault::DongleUnplug | Fault::ClientVanish => {}
            Fault::UsbError { error } => r.error = Some(error),
            Fault::Reboot { target } => r.target = Some(target),
            Fault::BatterySag { target, drop_v } => {
                r.target = target;
                r.drop_v = Some(drop_v);
            }
        }
        r
    }
}

/// A time of the short form in ms: `5s`, `1.5s`, `250ms` (at most ms precision).
fn parse_ms(s: &str) -> Result<u64, String> {
    let (num, scale) = if let Some(n) = s.strip_suffix("ms") {
        (n, 1u64)
    } else if let Some(n) = s.strip_suffix('s') {
        (n, 1000u64)
    } else {
        return Err(format!(
            "time {s:?} needs a unit: ms or s (e.g. 250ms, 1.5s)"
        ));
    };
    let (int, frac) = num.split_once('.').unwrap_or((num, ""));
    let digits = |d: &str| !d.is_empty() && d.bytes().all(|b| b.is_ascii_digit());
    if !digits(int) || (!frac.is_empty() && !digits(frac)) || (num.contains('.') && frac.is_empty())
    {
        return Err(format!("time {s:?} is not a number with a unit"));
    }
    let whole: u64 = int
        .parse()
        .map_err(|_| format!("time {s:?} is too large"))?;
    let frac_digits = if scale == 1000 { 3 } else { 0 };
    if frac.len() > frac_digits {
        return Err(format!("time {s:?} is finer than a millisecond"));
    }
    let mut frac_ms: u64 = 0;
    if !frac.is_empty() {
        frac_ms = frac.parse().map_err(|_| format!("time {s:?}"))?;
        for _ in frac.len()..frac_digits {
            frac_ms *= 10;
        }
    }
    whole
        .checked_mul(scale)
        .and_then(|ms| ms.checked_add(frac_ms))
        .ok_or_else(|| format!("time {s:?} is too large"))
}

fn parse_enum<T: serde::de::DeserializeOwned>(key: &str, v: &str) -> Result<T, String> {
    serde_json::from_value(serde_json::Value::String(v.to_owned()))
        .map_err(|_| format!("`{key}={v}` is not a known value"))
}

fn parse_f64(key: &str, v: &str) -> Result<f64, String> {
    v.parse::<f64>()
        .map_err(|_| format!("`{key}={v}` is not a number"))
}

fn parse_spec(spec: &str) -> Result<ScheduledFault, String> {
    let mut parts = spec.trim().split(',');
    let head = parts.next().unwrap_or_default();
    let (what, when) = head
        .split_once('@')
        .ok_or("expected KIND[:TARGET]@AT[+DURATION], e.g. mocap-cut:cf2@5s+2s")?;
    let (kind, target) = match what.split_once(':') {
        Some((k, t)) => (k, Some(t.to_owned())),
        None => (what, None),
    };
    let kind: FaultKind = parse_enum("kind", kind).map_err(|_| {
        let names: Vec<&str> = FaultKind::ALL.iter().map(|k| k.name()).collect();
        format!("unknown fault {kind:?} (one of {})", names.join(", "))
    })?;
    let (at, duration) = match when.split_once('+') {
        Some((a, d)) => (a, Some(d)),
        None => (when, None),
    };
    let mut raw = RawFault::new(kind, parse_ms(at)?);
    raw.duration_ms = duration.map(parse_ms).transpose()?;
    raw.target = target;
    for kv in parts {
        let (k, v) = kv
            .split_once('=')
            .ok_or_else(|| format!("expected KEY=VALUE, not {kv:?}"))?;
        let dup = || format!("`{k}` given twice");
        match k {
            "garbage" if raw.garbage.is_none() => raw.garbage = Some(parse_enum(k, v)?),
            "direction" if raw.direction.is_none() => raw.direction = Some(parse_enum(k, v)?),
            "error" if raw.error.is_none() => raw.error = Some(parse_enum(k, v)?),
            "p" if raw.p.is_none() => raw.p = Some(parse_f64(k, v)?),
            "drop_v" if raw.drop_v.is_none() => raw.drop_v = Some(parse_f64(k, v)?),
            "ge" if raw.gilbert_elliott.is_none() => {
                let n: Vec<f64> = v
                    .split('/')
                    .map(|x| parse_f64(k, x))
                    .collect::<Result<_, _>>()?;
                raw.gilbert_elliott = Some(match n.as_slice() {
                    [a, b] => GilbertElliott {
                        p_good_to_bad: *a,
                        p_bad_to_good: *b,
                        loss_good: 0.0,
                        loss_bad: 1.0,
                    },
                    [a, b, c, d] => GilbertElliott {
                        p_good_to_bad: *a,
                        p_bad_to_good: *b,
                        loss_good: *c,
                        loss_bad: *d,
                    },
                    _ => {
                        return Err(
                            "`ge` is P_GOOD_TO_BAD/P_BAD_TO_GOOD[/LOSS_GOOD/LOSS_BAD]".into()
                        )
                    }
                });
            }
            "garbage" | "direction" | "error" | "p" | "drop_v" | "ge" => return Err(dup()),
            _ => return Err(format!("unknown key `{k}`")),
        }
    }
    ScheduledFault::try_from(raw).map_err(|e| e.to_string())
}

/// A list of faults. In a file: `[[fault]]` tables (TOML) or `{"fault": [...]}` (JSON).
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultPlan {
    #[serde(default, rename = "fault")]
    pub faults: Vec<ScheduledFault>,
}

impl FaultPlan {
    /// A plan from a file's text: JSON if it starts with `{`, TOML otherwise.
    pub fn parse(text: &str) -> Result<FaultPlan, FaultError> {
        let plan: FaultPlan = if text.trim_start().starts_with('{') {
            serde_json::from_str(text).map_err(|e| FaultError::Json(e.to_string()))?
        } else {
            toml::from_str(text).map_err(|e| FaultError::Toml(e.to_string()))?
        };
        if plan.faults.len() > MAX_FAULTS {
            return Err(FaultError::TooMany { max: MAX_FAULTS });
        }
        Ok(plan)
    }

    /// The plan as a TOML file [`FaultPlan::parse`] reads back (what the chaos runner prints).
    pub fn to_toml(&self) -> String {
        // Every field is a string, an integer, a float or a table of floats: always encodable.
        toml::to_string(self).unwrap_or_default()
    }

    /// A seeded random plan over `duration_ms` for `vehicles` vehicles named `cf1`..`cfN`,
    /// with faults of the given `classes` only: 1 to 4 faults, each starting in the first
    /// 70 % of the run (after its first 10 %), with kind-dependent durations and strengths
    /// (see `docs/faults.md`). The same arguments give the same plan. Vehicle-only kinds are
    /// skipped without vehicles.
    pub fn random(
        seed: u64,
        duration_ms: u64,
        classes: &[FaultKind],
        vehicles: usize,
    ) -> FaultPlan {
        let mut rng = Rng::derived(seed, &[FAULT_STREAM, 0]);
        let usable: Vec<FaultKind> = classes
            .iter()
            .copied()
            .filter(|k| vehicles > 0 || !matches!(k, FaultKind::Reboot))
            .collect();
        let mut faults = Vec::new();
        if usable.is_empty() || duration_ms < 10 {
            return FaultPlan { faults };
        }
        let pick =
            |rng: &mut Rng, lo: u64, hi: u64| lo + rng.below_inclusive(hi.saturating_sub(lo));
        let count = 1 + rng.below_inclusive(3);
        for _ in 0..count {
            let kind = usable
                .get(pick(&mut rng, 0, usable.len() as u64 - 1) as usize)
                .copied()
                .unwrap_or(FaultKind::MocapCut);
            let at_ms = pick(&mut rng, duration_ms / 10, duration_ms * 7 / 10);
            let vehicle = |rng: &mut Rng| {
                format!("cf{}", 1 + rng.below_inclusive(vehicles.max(1) as u64 - 1))
            };
            // One fault in four hits every vehicle.
            let target = |rng: &mut Rng| {
                if vehicles == 0 || rng.below_inclusive(3) == 0 {
                    None
                } else {
                    Some(vehicle(rng))
                }
            };
            let mut r = RawFault::new(kind, at_ms);
            match kind {
                FaultKind::MocapCut => {
                    r.target = target(&mut rng);
                    r.duration_ms = Some(pick(&mut rng, 100, 3000));
                }
                FaultKind::MocapGarbage => {
                    const G: [Garbage; 5] = [
                        Garbage::Nan,
                        Garbage::WrongName,
                        Garbage::DuplicateName,
                        Garbage::OutOfOrder,
                        Garbage::Stale,
                    ];
                    r.target = target(&mut rng);
                    r.garbage = G.get(pick(&mut rng, 0, 4) as usize).copied();
                    r.duration_ms = Some(pick(&mut rng, 100, 1000));
                }
                FaultKind::RadioLoss => {
                    const D: [LossDirection; 3] = [
                        LossDirection::Uplink,
                        LossDirection::Downlink,
                        LossDirection::Ack,
                    ];
                    r.target = target(&mut rng);
                    r.direction = D.get(pick(&mut rng, 0, 2) as usize).copied();
                    r.duration_ms = Some(pick(&mut rng, 200, 3000));
                    if rng.below_inclusive(1) == 0 {
                        r.p = Some(pick(&mut rng, 10, 60) as f64 / 100.0);
                    } else {
                        r.gilbert_elliott = Some(GilbertElliott {
                            p_good_to_bad: pick(&mut rng, 2, 20) as f64 / 100.0,
                            p_bad_to_good: pick(&mut rng, 10, 50) as f64 / 100.0,
                            loss_good: 0.0,
                            loss_bad: 1.0,
                        });
                    }
                }
                FaultKind::DongleUnplug => r.duration_ms = Some(pick(&mut rng, 100, 2000)),
                FaultKind::UsbError => {
                    const E: [UsbErrorKind; 3] = [
                        UsbErrorKind::Timeout,
                        UsbErrorKind::Pipe,
                        UsbErrorKind::NoDevice,
                    ];
                    r.error = E.get(pick(&mut rng, 0, 2) as usize).copied();
                    r.duration_ms = Some(pick(&mut rng, 10, 200));
                }
                FaultKind::Reboot => r.target = Some(vehicle(&mut rng)),
                FaultKind::BatterySag => {
                    r.target = target(&mut rng);
                    r.duration_ms = Some(pick(&mut rng, 1000, 5000));
                    r.drop_v = Some(pick(&mut rng, 30, 120) as f64 / 100.0);
                }
                FaultKind::ClientVanish => {}
            }
            if let Ok(f) = ScheduledFault::try_from(r) {
                faults.push(f);
            }
        }
        faults.sort_by_key(|f| f.at);
        FaultPlan { faults }
    }
}

/// The derivation path's first word for every fault stream (distinct from the world's
/// per-vehicle paths, which start with a vehicle index below the vehicle count).
const FAULT_STREAM: u64 = 0xFA17_0000_0000_0000;

/// One held fault.
#[derive(Clone, Debug)]
struct Entry {
    id: u64,
    fault: ScheduledFault,
    /// The target's vehicle index (`None`: every vehicle, or not a vehicle fault).
    vehicle: Option<usize>,
    reported: bool,
}

/// One loss stream: its draws and, for Gilbert–Elliott, the chain's state.
#[derive(Clone, Debug)]
struct LossStream {
    rng: Rng,
    bad: bool,
}

/// A fault as [`FaultInjector::list`] shows it.
#[derive(Clone, Debug, PartialEq)]
pub struct HeldFault {
    pub id: u64,
    pub fault: ScheduledFault,
    pub active: bool,
}

/// A plan while a run goes on (module docs). Time is the world's [`SimTime`], passed in.
#[derive(Clone, Debug)]
pub struct FaultInjector {
    seed: u64,
    vehicles: Vec<String>,
    faults: Vec<Entry>,
    next_id: u64,
    loss: BTreeMap<(u64, usize, u64), LossStream>,
}

impl FaultInjector {
    /// No faults yet, over a world whose vehicles are named `vehicles` (in index order).
    pub fn new(seed: u64, vehicles: Vec<String>) -> FaultInjector {
        FaultInjector {
            seed,
            vehicles,
            faults: Vec::new(),
            next_id: 1,
            loss: BTreeMap::new(),
        }
    }

    /// [`FaultInjector::new`] with every fault of `plan` injected.
    pub fn with_plan(
        seed: u64,
        vehicles: Vec<String>,
        plan: &FaultPlan,
    ) -> Result<FaultInjector, FaultError> {
        let mut inj = FaultInjector::new(seed, vehicles);
        for f in &plan.faults {
            inj.inject(f.clone())?;
        }
        Ok(inj)
    }

    /// Holds `fault`; returns its id (1, 2, … in injection order, the stable name of its
    /// random streams). A fault whose time has passed applies from the next query on, for
    /// what is left of its duration (a one-shot one at the next [`FaultInjector::poll_due`]).
    pub fn inject(&mut self, fault: ScheduledFault) -> Result<u64, FaultError> {
        if self.faults.len() >= MAX_FAULTS {
            return Err(FaultError::TooMany { max: MAX_FAULTS });
        }
        let vehicle = match fault.fault.target() {
            None => None,
            Some(t) => Some(self.vehicles.iter().position(|v| v == t).ok_or_else(|| {
                FaultError::UnknownTarget {
                    kind: fault.fault.kind(),
                    target: clip(t),
                }
            })?),
        };
        let id = self.next_id;
        self.next_id += 1;
        self.faults.push(Entry {
            id,
            fault,
            vehicle,
            reported: false,
        });
        Ok(id)
    }

    /// Drops every fault, active or not; returns how many. Sags and cuts end at once.
    pub fn clear(&mut self) -> usize {
        let n = self.faults.len();
        self.faults.clear();
        self.loss.clear();
        n
    }

    /// Every fault held, in injection order, and whether it is active at `now`.
    pub fn list(&self, now: SimTime) -> Vec<HeldFault> {
        self.faults
            .iter()
            .map(|e| HeldFault {
                id: e.id,
                fault: e.fault.clone(),
                active: e.fault.is_active(now),
            })
            .collect()
    }

    pub fn is_empty(&self) -> bool {
        self.faults.is_empty()
    }

    /// The next fault that has started by `now` and was not yet returned, earliest first
    /// (ties in injection order): the one-shot faults are acted on here (a reboot, a client
    /// that vanishes); the others are returned too, for logs. Faults that have ended and been
    /// returned are dropped.
    pub fn poll_due(&mut self, now: SimTime) -> Option<(u64, ScheduledFault)> {
        let loss = &mut self.loss;
        self.faults.retain(|e| {
            let keep = !e.reported || now < e.fault.end();
            if !keep {
                loss.retain(|k, _| k.0 != e.id);
            }
            keep
        });
        let next = self
            .faults
            .iter_mut()
            .filter(|e| !e.reported && e.fault.at <= now)
            .min_by_key(|e| (e.fault.at, e.id))?;
        next.reported = true;
        Some((next.id, next.fault.clone()))
    }

    fn active(&self, now: SimTime, vehicle: usize) -> impl Iterator<Item = &Entry> {
        self.faults
            .iter()
            .filter(move |e| e.fault.is_active(now) && e.vehicle.is_none_or(|v| v == vehicle))
    }

    /// Whether vehicle `vehicle`'s mocap is cut at `now`.
    pub fn mocap_cut(&self, now: SimTime, vehicle: usize) -> bool {
        self.active(now, vehicle)
            .any(|e| matches!(e.fault.fault, Fault::MocapCut { .. }))
    }

    /// The garbage in vehicle `vehicle`'s mocap at `now`, if any (the earliest-injected).
    pub fn mocap_garbage(&self, now: SimTime, vehicle: usize) -> Option<Garbage> {
        self.active(now, vehicle).find_map(|e| match e.fault.fault {
            Fault::MocapGarbage { garbage, .. } => Some(garbage),
            _ => None,
        })
    }

    /// Whether one packet to or from `vehicle` in `direction` at `now` is lost. Every active
    /// loss fault on that vehicle and direction draws (each from its own stream); the packet
    /// is lost if any of them loses it. A downlink packet is also lost by an `ack` fault.
    pub fn drop_packet(&mut self, now: SimTime, vehicle: usize, direction: LossDirection) -> bool {
        let seed = self.seed;
        let mut lost = false;
        for e in self
            .faults
            .iter()
            .filter(|e| e.fault.is_active(now) && e.vehicle.is_none_or(|v| v == vehicle))
        {
            let Fault::RadioLoss {
                direction: d,
                model,
                ..
            } = e.fault.fault
            else {
                continue;
            };
            let applies =
                d == direction || (d == LossDirection::Ack && direction == LossDirection::Downlink);
            if !applies {
                continue;
            }
            let s = self
                .loss
                .entry((e.id, vehicle, direction.index()))
                .or_insert_with(|| LossStream {
                    rng: Rng::derived(
                        seed,
                        &[FAULT_STREAM, e.id, vehicle as u64, direction.index()],
                    ),
                    bad: false,
                });
            lost |= match model {
                LossModel::Bernoulli { p } => s.rng.bernoulli(p),
                LossModel::GilbertElliott(ge) => {
                    let flip = if s.bad {
                        ge.p_bad_to_good
                    } else {
                        ge.p_good_to_bad
                    };
                    if s.rng.bernoulli(flip) {
                        s.bad = !s.bad;
                    }
                    s.rng
                        .bernoulli(if s.bad { ge.loss_bad } else { ge.loss_good })
                }
            };
        }
        lost
    }

    /// What the simulated dongles suffer at `now`: unplugged wins over a USB error.
    pub fn usb(&self, now: SimTime) -> Option<UsbFault> {
        let mut error = None;
        for e in self.faults.iter().filter(|e| e.fault.is_active(now)) {
            match e.fault.fault {
                Fault::DongleUnplug => return Some(UsbFault::Unplugged),
                Fault::UsbError { error: k } => {
                    error.get_or_insert(UsbFault::Error(k));
                }
                _ => {}
            }
        }
        error
    }

    /// The total battery sag on `vehicle` at `now` (V; 0 without one).
    pub fn battery_sag_v(&self, now: SimTime, vehicle: usize) -> f64 {
        self.active(now, vehicle)
            .map(|e| match e.fault.fault {
                Fault::BatterySag { drop_v, .. } => drop_v,
                _ => 0.0,
            })
            .sum()
    }

    /// The index of a one-shot fault's vehicle (a reboot's), as resolved at injection.
    pub fn vehicle_of(&self, name: &str) -> Option<usize> {
        self.vehicles.iter().position(|v| v == name)
    }
}

/// Derive a per-run seed for faults from a world seed (so that a run's faults and its sensors
/// draw from unrelated streams even when one seed is given for both).
pub fn injector_seed(world_seed: u64) -> u64 {
    derive_seed(world_seed, &[FAULT_STREAM])
}

#[cfg(test)]
mod tests;
