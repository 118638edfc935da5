//! [`Scenario`]: a [`World`] whose vehicles fly the C firmware, with a ground station in the
//! loop that does what radiod does for the thesis commander (port 12):
//! - every mocap frame, as soon as its latency has elapsed, becomes one port 12 ch 0 position
//!   packet `[x, y, z, yaw]` (f32, NED metres and radians; the sim's mocap is already NED);
//! - a setpoint goes up on port 12 ch 1 `[x, y, z, yaw, base_thrust u16, flags u8]` once, on the
//!   step after it is set (thesis 4.1.4.1: "the setpoints are not repeated");
//! - what a vehicle sends on port 11 ch 1 (computation data) is forwarded unchanged to every
//!   other vehicle, like the ground station's network forwarding with all-to-all neighbours;
//!   other replies are kept as the vehicle's last reply.
//!
//! The link is ideal: packets arrive in the same step, none is lost.

use super::ThrustCompensation;
use super::{FirmwareConfig, FirmwareController, FirmwareError, FirmwareLog, Payload};
use crate::math::Vec3;
use crate::params::{PowerSource, Profile};
use crate::powertrain::Powertrain;
use crate::rigid_body::RigidBodyState;
use crate::time::SimTime;
use crate::world::{ConfigError, World, WorldConfig, WorldError, MAX_STEPS_PER_CALL};
use thiserror::Error;

/// A position setpoint as the ground station sends it (port 12 ch 1).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Port12Setpoint {
    /// NED (m): "up" is negative z.
    pub position_ned_m: [f32; 3],
    pub yaw_rad: f32,
    /// Base thrust (motor-command units); 0 means "on the ground", motors off.
    pub base_thrust: u16,
    /// Bit 0: reset every controller; bit 1: arm (a takeoff: only a setpoint with it arms
    /// a disarmed vehicle, `crtp::thesis::FLAG_ARM`).
    pub flags: u8,
}

impl Port12Setpoint {
    /// Port 12 ch 1 payload.
    pub fn encode(&self) -> Payload {
        let mut p = Payload::new();
        for v in self
            .position_ned_m
            .iter()
            .chain(core::iter::once(&self.yaw_rad))
        {
            let _ = p.try_extend_from_slice(&v.to_le_bytes());
        }
        let _ = p.try_extend_from_slice(&self.base_thrust.to_le_bytes());
        let _ = p.try_push(self.flags);
        p
    }
}

/// Port 12 ch 0 payload: `[x, y, z, yaw]`, f32 little-endian.
pub fn encode_position(position_ned_m: [f32; 3], yaw_rad: f32) -> Payload {
    let mut p = Payload::new();
    for v in position_ned_m.iter().chain(core::iter::once(&yaw_rad)) {
        let _ = p.try_extend_from_slice(&v.to_le_bytes());
    }
    p
}

/// A scenario that cannot be built or run.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ScenarioError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Firmware(#[from] FirmwareError),
    #[error(transparent)]
    World(#[from] WorldError),
}

#[derive(Clone, Debug, Default)]
struct Link {
    pending_setpoint: Option<Port12Setpoint>,
    feed_positions: bool,
    last_reply: Option<crtp::RawPacket>,
    positions_sent: u64,
    /// This step's port 11 ch 1 packets, forwarded at the step boundary. At most the
    /// controller's TX queue per step (the drain empties it), so it never grows past that.
    to_forward: Vec<crtp::RawPacket>,
}

/// See the module docs.
#[derive(Debug)]
pub struct Scenario {
    world: World,
    links: Vec<Link>,
    profile: Profile,
}

fn raw(port: crtp::Port, channel: crtp::Channel, payload: &[u8]) -> crtp::RawPacket {
    let mut p = crtp::RawPacket {
        header: crtp::Header::new(port, channel),
        payload: arrayvec::ArrayVec::new(),
    };
    // Callers pass at most 30 bytes (Payload-sized); a longer slice is truncated, which the
    // firmware then rejects by length like any malformed packet.
    let n = payload.len().min(p.payload.capacity());
    let _ = p
        .payload
        .try_extend_from_slice(payload.get(..n).unwrap_or_default());
    p
}

fn is_computation_data(p: &crtp::RawPacket) -> bool {
    p.header.port == crtp::Port::COMPUTATION && p.header.channel == crtp::Channel::C1
}

impl Scenario {
    /// A world with one firmware per vehicle; `firmware(i)` gives vehicle `i`'s configuration.
    /// Position feeding starts on.
    pub fn new(
        world: WorldConfig,
        mut firmware: impl FnMut(usize) -> FirmwareConfig,
    ) -> Result<Scenario, ScenarioError> {
        let mut w = World::new(world)?;
        for i in 0..w.vehicle_count() {
            w.attach_controller(i, Box::new(FirmwareController::new(firmware(i))?))?;
        }
        let links = vec![
            Link {
                feed_positions: true,
                ..Link::default()
            };
            w.vehicle_count()
        ];
        Ok(Scenario {
            world: w,
            links,
            profile: world.profile,
        })
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    pub fn world_mut(&mut self) -> &mut World {
        &mut self.world
    }

    pub fn now(&self) -> SimTime {
        self.world.now()
    }

    fn link(&mut self, index: usize) -> Result<&mut Link, WorldError> {
        let count = self.links.len();
        self.links
            .get_mut(index)
            .ok_or(WorldError::NoSuchVehicle { index, count })
    }

    /// Queues a setpoint for vehicle `index`, sent on the next step.
    pub fn set_setpoint(&mut self, index: usize, sp: Port12Setpoint) -> Result<(), WorldError> {
        self.link(index)?.pending_setpoint = Some(sp);
        Ok(())
    }

    /// Turns the mocap → port 12 feed of vehicle `index` on or off (off simulates the vehicle
    /// leaving the camera volume; the firmware's watchdog takes over).
    pub fn set_position_feed(&mut self, index: usize, on: bool) -> Result<(), WorldError> {
        self.link(index)?.feed_positions = on;
        Ok(())
    }

    /// Sends one packet to vehicle `index` now (e.g. port 10 controller commands) and returns
    /// the reply it produced, if any.
    pub fn send(
        &mut self,
        index: usize,
        port: crtp::Port,
        channel: crtp::Channel,
        payload: &[u8],
    ) -> Result<Option<crtp::RawPacket>, WorldError> {
        self.link(index)?.last_reply = None;
        self.world
            .handle_packet(index, &raw(port, channel, payload))?;
        self.drain(index)?;
        Ok(self.link(index)?.last_reply.clone())
    }

    /// The firmware of vehicle `index`.
    pub fn controller(&mut self, index: usize) -> Option<&mut FirmwareController> {
        self.world.controller_as::<FirmwareController>(index)
    }

    /// A snapshot of vehicle `index`'s firmware internals.
    pub fn log(&mut self, index: usize) -> Option<FirmwareLog> {
        self.controller(index).map(|c| c.log())
    }

    /// Position packets sent to vehicle `index` so far.
    pub fn positions_sent(&self, index: usize) -> u64 {
        self.links.get(index).map_or(0, |l| l.positions_sent)
    }

    fn drain(&mut self, index: usize) -> Result<(), WorldError> {
        while let Some(p) = self.world.poll_packet(index)? {
            if is_computation_data(&p) {
                for j in (0..self.links.len()).filter(|&j| j != index) {
                    let fwd = raw(p.header.port, p.header.channel, &p.payload);
                    self.world.handle_packet(j, &fwd)?;
                }
            } else {
                self.link(index)?.last_reply = Some(p);
            }
        }
        Ok(())
    }

    /// One world step with the ground station's work for every vehicle, done beside it on the
    /// thread that steps the vehicle ([`World::step_each`]); then, at the step boundary and in
    /// vehicle order, the computation packets each vehicle sent go to every other vehicle.
    pub fn step(&mut self) -> Result<SimTime, ScenarioError> {
        self.step_n(1)
    }

    /// `steps` calls of [`Scenario::step`] (1..=[`MAX_STEPS_PER_CALL`]) as one
    /// [`World::step_each_n`]: the same run bit for bit as long as no vehicle sends a
    /// computation packet before the last of them, which [`Scenario::run_until`] makes sure of
    /// ([`World::quiet_until`]). A packet sent earlier is forwarded late, at the end.
    fn step_n(&mut self, steps: u32) -> Result<SimTime, ScenarioError> {
        let stepped = self.world.step_each_n(steps, &mut self.links, |v, link| {
            while let Some(f) = v.poll_mocap() {
                if link.feed_positions {
                    let p = f.position_ned_m;
                    let payload =
                        encode_position([p.x as f32, p.y as f32, p.z as f32], f.yaw_rad as f32);
                    v.handle_packet(&raw(
                        crtp::Port::THESIS_COMMANDER,
                        crtp::Channel::C0,
                        &payload,
                    ))?;
                    link.positions_sent += 1;
                }
            }
            if let Some(sp) = link.pending_setpoint.take() {
                v.handle_packet(&raw(
                    crtp::Port::THESIS_COMMANDER,
                    crtp::Channel::C1,
                    &sp.encode(),
                ))?;
            }
            while let Some(p) = v.poll_packet()? {
                if is_computation_data(&p) {
                    link.to_forward.push(p);
                } else {
                    link.last_reply = Some(p);
                }
            }
            Ok(())
        });
        let forwarded = self.forward_computation();
        let now = stepped?;
        forwarded?;
        Ok(now)
    }

    /// Delivers every vehicle's packets of this step to every other vehicle, sources in index
    /// order (the cross-vehicle part of a step, so it runs on one thread).
    fn forward_computation(&mut self) -> Result<(), WorldError> {
        for i in 0..self.links.len() {
            let mut packets = core::mem::take(&mut self.link(i)?.to_forward);
            for p in &packets {
                let fwd = raw(p.header.port, p.header.channel, &p.payload);
                for j in (0..self.links.len()).filter(|&j| j != i) {
                    self.world.handle_packet(j, &fwd)?;
                }
            }
            // Keep the buffer's capacity for the next step.
            packets.clear();
            self.link(i)?.to_forward = packets;
        }
        Ok(())
    }

    /// The terminal voltage vehicle `index` will show once it hovers (V): the open-circuit
    /// voltage minus the internal-resistance sag of the hover current (a fixed point, which
    /// converges in a few iterations because the current changes little with the voltage).
    pub fn hover_voltage_v(&self, index: usize) -> Result<f64, WorldError> {
        let t = self.world.truth(index)?;
        let pt = Powertrain::new(&self.profile);
        let r = match self.profile.power {
            PowerSource::Lipo(l) => l.internal_resistance_ohm,
            PowerSource::Bench { .. } => 0.0,
        };
        let mut v = t.battery_open_circuit_v;
        for _ in 0..4 {
            let Some(cmd) = pt.hover_command(self.profile.mass_kg, v) else {
                break;
            };
            let w = pt.steady_state_speed_rad_s(cmd, v);
            v = t.battery_open_circuit_v - r * pt.battery_current_a(&[w; 4], &[cmd; 4], v);
        }
        Ok(v)
    }

    /// The base thrust that hovers vehicle `index` at the hover voltage, as a ground station
    /// would have trimmed it: the motor command of equal-speed hover, divided by eq 5.2's scale
    /// when the firmware applies it.
    pub fn hover_base_thrust(&mut self, index: usize) -> Result<u16, WorldError> {
        let v = self.hover_voltage_v(index)?;
        let cmd = Powertrain::new(&self.profile)
            .hover_command(self.profile.mass_kg, v)
            .unwrap_or(u16::MAX);
        let comp = self
            .controller(index)
            .map(|c| c.config().thrust_compensation);
        Ok(match comp {
            Some(ThrustCompensation::Scale) => {
                (f64::from(cmd) / (1.0 + (3.7 - v) / 3.7)).round() as u16
            }
            // The stock remap is monotonic: bisect for the command it maps onto `cmd`.
            Some(ThrustCompensation::Stock) => {
                let (mut lo, mut hi) = (0u32, u32::from(u16::MAX));
                while lo < hi {
                    let mid = (lo + hi) / 2;
                    let m = crate::powertrain::stock_thrust_remap(mid as u16, v);
                    if m < cmd {
                        lo = mid + 1;
                    } else {
                        hi = mid;
                    }
                }
                lo as u16
            }
            _ => cmd,
        })
    }

    /// Puts vehicle `index` in the air at `position_ned_m` (yaw 0), rotors at hover speed, and
    /// queues a setpoint there with [`Scenario::hover_base_thrust`] and the reset and arm flags. Returns
    /// the base thrust. The first position packet arrives after the mocap latency; until then
    /// the firmware keeps the motors off (its watchdog), which costs a few millimetres.
    pub fn start_hovering(
        &mut self,
        index: usize,
        position_ned_m: Vec3,
    ) -> Result<u16, WorldError> {
        self.world
            .place_vehicle(index, RigidBodyState::at_rest(position_ned_m, 0.0))?;
        let v = self.hover_voltage_v(index)?;
        let pt = Powertrain::new(&self.profile);
        if let Some(cmd) = pt.hover_command(self.profile.mass_kg, v) {
            self.world
                .set_rotor_speeds(index, [pt.steady_state_speed_rad_s(cmd, v); 4])?;
        }
        let base = self.hover_base_thrust(index)?;
        let p = position_ned_m;
        self.set_setpoint(
            index,
            Port12Setpoint {
                position_ned_m: [p.x as f32, p.y as f32, p.z as f32],
                yaw_rad: 0.0,
                base_thrust: base,
                flags: crtp::thesis::FLAG_RESET_CONTROLLERS | crtp::thesis::FLAG_ARM,
            },
        )?;
        Ok(base)
    }

    /// Steps until `until`: the same run as [`Scenario::step`] until then, taken in as few
    /// hand-overs to the world's threads as the vehicles' computation packets allow. Between
    /// two of them no vehicle can send one ([`World::quiet_until`]: the C core's computation
    /// task is the only thing that sends unasked), so nothing has to cross between vehicles
    /// before the last step of each, which may be the one a computation sends on. On an
    /// error the world has stepped to the end of the hand-over that found it (at most
    /// [`MAX_STEPS_PER_CALL`] steps on; the error carries its own time).
    pub fn run_until(&mut self, until: SimTime) -> Result<SimTime, ScenarioError> {
        let dt = self.world.dt_ns().max(1);
        while self.world.now() < until {
            let now = self.world.now().as_nanos();
            let left = (until.as_nanos() - now).div_ceil(dt);
            // Steps until the first one that ends at or after the earliest quiet_until.
            let quiet = self
                .world
                .quiet_until()
                .map_or(u64::MAX, |q| q.as_nanos().saturating_sub(now).div_ceil(dt));
            let steps = left.min(quiet).clamp(1, u64::from(MAX_STEPS_PER_CALL));
            self.step_n(u32::try_from(steps).unwrap_or(1))?;
        }
        Ok(self.world.now())
    }
}
