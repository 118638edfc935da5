//! The param service (port 2): a TOC v2, reads with a status byte, writes echoed (and, for a
//! read-only param, answered with nothing, as the firmware does), and SET_BY_NAME.
//!
//! Params that belong to the thesis core (controller gains, controller type, thrust
//! controller, computation settings) are forwarded to it as the port-10/11 packets a ground
//! station would send, so the core stays the single owner of its configuration: a write here
//! and a gain upload on port 10 end in the same core state.

use crtp::param::{Param, ParamBytes};
use crtp::toc::{TocCrc, TocName};
use crtp::value::{Errno, ParamKind, ParamType, ParamValue};

/// What a write to a param must also do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Effect {
    None,
    /// PID gain of wire index `.0`: re-send that PID's four gains on port 10 channel 1.
    Pid(u8),
    /// Port 10 channel 0 select.
    ControllerType,
    /// Port 10 channel 2.
    ThrustControl,
    /// Port 11 channel 2 opcode 0.
    ComputationEnable,
    /// Port 11 channel 2 opcode 2.
    ComputationRate,
    /// Port 11 channel 2 opcode 1 (the whole localization parameter set).
    Localization,
}

#[derive(Clone, Copy, Debug)]
pub struct ParamDef {
    pub group: &'static str,
    pub name: &'static str,
    pub kind: ParamKind,
    pub read_only: bool,
    pub default: f64,
    pub effect: Effect,
}

const fn p(
    group: &'static str,
    name: &'static str,
    kind: ParamKind,
    default: f64,
    effect: Effect,
) -> ParamDef {
    ParamDef {
        group,
        name,
        kind,
        read_only: false,
        default,
        effect,
    }
}

const fn ro(group: &'static str, name: &'static str, kind: ParamKind, default: f64) -> ParamDef {
    ParamDef {
        group,
        name,
        kind,
        read_only: true,
        default,
        effect: Effect::None,
    }
}

use Effect as E;
use ParamKind as K;

macro_rules! pid {
    ($g:literal, $i:literal, $kp:expr, $ki:expr, $kd:expr, $il:expr) => {
        [
            p($g, "kp", K::F32, $kp, E::Pid($i)),
            p($g, "ki", K::F32, $ki, E::Pid($i)),
            p($g, "kd", K::F32, $kd, E::Pid($i)),
            p($g, "iLimit", K::F32, $il, E::Pid($i)),
        ]
    };
}

const PID: [[ParamDef; 4]; 9] = [
    // Table 7.1 (the C core's defaults), in wire index order.
    pid!("pid_x", 0, -20.0, -1.0, -22.0, 40.0),
    pid!("pid_y", 1, 20.0, 1.0, 22.0, 40.0),
    pid!("pid_z", 2, -10000.0, -2000.0, -15000.0, 10000.0),
    pid!("pid_roll", 3, 6.0, 1.0, 0.0, 20.0),
    pid!("pid_pitch", 4, 6.0, 1.0, 0.0, 20.0),
    pid!("pid_yaw", 5, 6.0, 0.0, 0.35, 360.0),
    pid!("pid_rollRate", 6, 250.0, 500.0, 2.5, 33.3),
    pid!("pid_pitchRate", 7, 250.0, 500.0, 2.5, 33.3),
    pid!("pid_yawRate", 8, 70.0, 16.7, 0.0, 166.7),
];

/// Stock names lab scripts set. Those without an [`Effect`] are accepted and stored only:
/// the estimator and controller are the thesis core's, whatever these say.
const STOCK: [ParamDef; 15] = [
    p("commander", "enHighLevel", K::U8, 1.0, E::None),
    p("crtpsrv", "echoDelay", K::U16, 0.0, E::None),
    p("hlCommander", "groupmask", K::U8, 0.0, E::None),
    p("hlCommander", "vtoff", K::F32, 0.5, E::None),
    p("hlCommander", "vland", K::F32, 0.5, E::None),
    p("kalman", "resetEstimation", K::U8, 0.0, E::None),
    p("locSrv", "extPosStdDev", K::F32, 0.01, E::None),
    p("locSrv", "extQuatStdDev", K::F32, 0.01, E::None),
    p("stabilizer", "estimator", K::U8, 2.0, E::None),
    p("stabilizer", "controller", K::U8, 1.0, E::None),
    // Read each tick by the commander: non-zero keeps the motors off.
    p("stabilizer", "stop", K::U8, 0.0, E::None),
    ro("firmware", "revision0", K::U32, 0.0),
    ro("firmware", "modified", K::U8, 0.0),
    ro("system", "selftestPassed", K::U8, 1.0),
    ro("cpu", "flash", K::U16, 1024.0),
];

/// The thesis core's own settings, forwarded to it on ports 10 and 11.
const THESIS: [ParamDef; 11] = [
    p("rfw", "ctrlType", K::U8, 1.0, E::ControllerType),
    p("rfw", "thrustCtrl", K::U8, 1.0, E::ThrustControl),
    ro("rfw", "hoverThrust", K::U16, 0.0),
    p("comp", "enable", K::U8, 0.0, E::ComputationEnable),
    p("comp", "rate", K::U16, 100.0, E::ComputationRate),
    p("comp", "stepH", K::F32, 0.01, E::Localization),
    p("comp", "k1", K::F32, 1.0, E::Localization),
    p("comp", "k2", K::F32, 1.0, E::Localization),
    p("comp", "k3", K::F32, 1.0, E::Localization),
    p("comp", "agent", K::U8, 0.0, E::Localization),
    p("comp", "tdmaSlot", K::U8, 0.0, E::Localization),
];

/// The whole table in TOC order (ids are indices); groups are contiguous.
pub fn table() -> Vec<ParamDef> {
    let mut t: Vec<ParamDef> = STOCK.to_vec();
    t.extend(PID.iter().flatten().copied());
    t.extend(THESIS);
    t
}

fn type_of(d: &ParamDef) -> ParamType {
    ParamType {
        kind: d.kind,
        extended: false,
        core: false,
        read_only: d.read_only,
    }
}

fn name(s: &str) -> TocName {
    TocName::from(s).unwrap_or_default()
}

/// A write that changed a param with an [`Effect`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Changed {
    pub id: u16,
    pub effect: Effect,
}

/// Param storage of one vehicle.
#[derive(Clone, Debug)]
pub struct ParamService {
    defs: Vec<ParamDef>,
    values: Vec<ParamValue>,
    crc: u32,
    known: KnownIds,
}

/// The ids of the params the emulation itself reads while it flies (`stabilizer.stop` on
/// every 500 Hz tick, the others per high-level command), resolved once when the service is
/// built: [`ParamService::id`] scans the TOC comparing names, which cost more than the rest
/// of a tick's commander. `None` for a param the table does not have (read as 0, as
/// [`ParamService::get`] reads it).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KnownIds {
    pub stabilizer_stop: Option<u16>,
    pub hl_group_mask: Option<u16>,
    pub commander_en_high_level: Option<u16>,
    pub hl_vland: Option<u16>,
    pub hl_vtoff: Option<u16>,
}

impl Default for ParamService {
    fn default() -> Self {
        Self::new()
    }
}

impl ParamService {
    pub fn new() -> Self {
        let defs = table();
        let values = defs
            .iter()
            .map(|d| ParamValue::from_f64(d.kind, d.default).unwrap_or(ParamValue::U8(0)))
            .collect();
        let mut crc = TocCrc::new();
        let mut open: Option<&str> = None;
        for d in &defs {
            if open != Some(d.group) {
                if let Some(g) = open {
                    crc.group_stop(g.as_bytes());
                }
                crc.group_start(d.group.as_bytes());
                open = Some(d.group);
            }
            crc.entry(type_of(d).to_byte(), d.name.as_bytes());
        }
        if let Some(g) = open {
            crc.group_stop(g.as_bytes());
        }
        let mut service = Self {
            defs,
            values,
            crc: crc.finish(),
            known: KnownIds {
                stabilizer_stop: None,
                hl_group_mask: None,
                commander_en_high_level: None,
                hl_vland: None,
                hl_vtoff: None,
            },
        };
        service.known = KnownIds {
            stabilizer_stop: service.id("stabilizer.stop"),
            hl_group_mask: service.id("hlCommander.groupmask"),
            commander_en_high_level: service.id("commander.enHighLevel"),
            hl_vland: service.id("hlCommander.vland"),
            hl_vtoff: service.id("hlCommander.vtoff"),
        };
        service
    }

    /// The ids [`KnownIds`] resolved when this service was built.
    pub fn known(&self) -> KnownIds {
        self.known
    }

    /// The value of the param with id `id` as f64, 0 for `None` or no such param: a known
    /// id's [`ParamService::get`] without the lookup by name.
    pub fn get_known(&self, id: Option<u16>) -> f64 {
        id.map_or(0.0, |id| self.get_id(id))
    }

    pub fn crc(&self) -> u32 {
        self.crc
    }

    pub fn defs(&self) -> &[ParamDef] {
        &self.defs
    }

    pub fn id(&self, full_name: &str) -> Option<u16> {
        let (g, n) = full_name.split_once('.')?;
        self.defs
            .iter()
            .position(|d| d.group == g && d.name == n)
            .and_then(|i| u16::try_from(i).ok())
    }

    /// The value of `group.name` as f64 (0 if there is no such param).
    pub fn get(&self, full_name: &str) -> f64 {
        self.id(full_name)
            .and_then(|id| self.values.get(usize::from(id)))
            .map_or(0.0, ParamValue::to_f64)
    }

    pub fn get_id(&self, id: u16) -> f64 {
        self.values
            .get(usize::from(id))
            .map_or(0.0, ParamValue::to_f64)
    }

    /// Sets a param from on-board code (read-only ones too), e.g. `rfw.hoverThrust`.
    pub fn set_internal(&mut self, full_name: &str, v: f64) {
        if let Some(id) = self.id(full_name) {
            if let (Some(d), Some(slot)) = (
                self.defs.get(usize::from(id)),
                self.values.get_mut(usize::from(id)),
            ) {
                if let Ok(pv) = ParamValue::from_f64(d.kind, v) {
                    *slot = pv;
                }
            }
        }
    }

    /// Handles one uplink param message: the reply (if the firmware sends one) and the param
    /// that changed (if its write has an effect).
    pub fn handle(&mut self, msg: &Param) -> (Option<Param>, Option<Changed>) {
        match msg {
            Param::TocGetInfoV2 {} => (
                Some(Param::TocGetInfoV2Reply {
                    count: self.defs.len() as u16,
                    crc: self.crc,
                }),
                None,
            ),
            Param::TocGetItemV2 { id } => (
                Some(match self.defs.get(usize::from(*id)) {
                    Some(d) => Param::TocGetItemV2Reply {
                        id: *id,
                        param_type: type_of(d),
                        group: name(d.group),
                        name: name(d.name),
                    },
                    None => Param::TocGetItemV2OutOfRange {},
                }),
                None,
            ),
            Param::Read { id } => (
                Some(match self.values.get(usize::from(*id)) {
                    Some(v) => Param::ReadReply {
                        id: *id,
                        status: Errno::Ok,
                        value: v.to_bytes(),
                    },
                    None => Param::ReadReply {
                        id: *id,
                        status: Errno::Enoent,
                        value: ParamBytes::new(),
                    },
                }),
                None,
            ),
            Param::Write { id, value } => {
                let Some(d) = self.defs.get(usize::from(*id)).copied() else {
                    let mut v = ParamBytes::new();
                    v.push(Errno::Enoent.code());
                    return (Some(Param::WriteReply { id: *id, value: v }), None);
                };
                if d.read_only {
                    return (None, None);
                }
                let Ok(pv) = ParamValue::decode(d.kind, value) else {
                    // Wrong size: the firmware copies what the type needs; here it is dropped.
                    return (None, None);
                };
                let changed = self.store(*id, &d, pv);
                (
                    Some(Param::WriteReply {
                        id: *id,
                        value: value.clone(),
                    }),
                    changed,
                )
            }
            Param::SetByName {
                group,
                name: n,
                param_type,
                value,
            } => {
                let full = format!("{}.{}", group.as_str(), n.as_str());
                let reply = |result| Param::SetByNameReply {
                    group: *group,
                    name: *n,
                    result,
                };
                let Some(id) = self.id(&full) else {
                    return (Some(reply(Errno::Enoent)), None);
                };
                let Some(d) = self.defs.get(usize::from(id)).copied() else {
                    return (Some(reply(Errno::Enoent)), None);
                };
                if param_type.kind != d.kind {
                    return (Some(reply(Errno::Einval)), None);
                }
                if d.read_only {
                    return (Some(reply(Errno::Eacces)), None);
                }
                let changed = self.store(id, &d, *value);
                (Some(reply(Errno::Ok)), changed)
            }
            Param::GetExtendedTypeV2 { id } => (
                Some(Param::GetExtendedTypeV2Reply {
                    id: *id,
                    result: if usize::from(*id) < self.defs.len() {
                        Errno::Ok
                    } else {
                        Errno::Enoent
                    },
                    ext: (usize::from(*id) < self.defs.len()).then_some(0),
                }),
                None,
            ),
            Param::GetDefaultValueV2 { id } => (
                Some(match self.defs.get(usize::from(*id)) {
                    Some(d) => Param::GetDefaultValueV2Reply {
                        id: *id,
                        result: Errno::Ok,
                        value: ParamValue::from_f64(d.kind, d.default)
                            .map(|v| v.to_bytes())
                            .unwrap_or_default(),
                    },
                    None => Param::GetDefaultValueV2Reply {
                        id: *id,
                        result: Errno::Enoent,
                        value: ParamBytes::new(),
                    },
                }),
                None,
            ),
            // No persistent storage in the sim (no EEPROM): the store has nothing to hold it.
            Param::PersistentStore { id } => (
                Some(Param::PersistentStoreReply {
                    id: *id,
                    result: Errno::Enoent,
                }),
                None,
            ),
            Param::PersistentClear { id } => (
                Some(Param::PersistentClearReply {
                    id: *id,
                    result: Errno::Enoent,
                }),
                None,
            ),
            _ => (None, None),
        }
    }

    fn store(&mut self, id: u16, d: &ParamDef, v: ParamValue) -> Option<Changed> {
        let slot = self.values.get_mut(usize::from(id))?;
        *slot = v;
        (d.effect != Effect::None).then_some(Changed {
            id,
            effect: d.effect,
        })
    }

    /// The four gains of PID `index`, in `kp, ki, kd, iLimit` order.
    pub fn pid_gains(&self, index: u8) -> [f32; 4] {
        let base = PID
            .get(usize::from(index))
            .map(|g| g[0].group)
            .unwrap_or("");
        ["kp", "ki", "kd", "iLimit"].map(|n| self.get(&format!("{base}.{n}")) as f32)
    }
}
