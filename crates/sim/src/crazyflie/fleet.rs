//! [`Fleet`]: a [`World`] whose vehicles each carry a [`Crazyflie`], stepped together.
//!
//! The world runs without attached [`crate::FlightController`]s: each step the fleet takes
//! every vehicle's IMU sample, mocap frames and UWB range from the world, runs the vehicle's
//! CRTP side and core, and writes the motor commands back, which apply from the next step (the
//! same one-step actuation delay as an attached controller). Still sans-IO: time is the
//! world's, packets come in through [`Fleet::exchange`] / [`Fleet::broadcast`] /
//! [`Fleet::handle_uplink`] and go out through acks or [`Fleet::poll_downlink`].

use super::{Ack, Crazyflie, CrazyflieConfig, OnboardCore};
use crate::firmware::FirmwareConfig;
use crate::params::{PowerSource, Profile};
use crate::powertrain::Powertrain;
use crate::sensors::MocapFrame;
use crate::time::SimTime;
use crate::world::{ConfigError, World, WorldConfig, WorldError};
use crtp::RawPacket;

/// How to build a fleet.
#[derive(Clone, Debug, PartialEq)]
pub struct FleetConfig {
    pub world: WorldConfig,
    /// Feed each vehicle's position data from the sim's mocap model (as a ground station
    /// forwarding mocap would). Off: positions must come in over port 6 (or 12).
    pub mocap_feed: bool,
    /// CF 2.x auto-arm.
    pub auto_arm: bool,
}

impl Default for FleetConfig {
    fn default() -> Self {
        Self {
            world: WorldConfig::default(),
            mocap_feed: true,
            auto_arm: true,
        }
    }
}

/// Radio address of vehicle `index`: the factory base `0xE7E7E7E7xx` with the low byte
/// `index + 1`, and past 255 vehicles the byte above it counting on from `0xE7`, so every
/// vehicle of a world (at most `sim::world::MAX_VEHICLES`, 4096) has its own address. The low byte stays
/// the vehicle's id in packed position packets (`firmware_config_of`), unique among the
/// vehicles one radio carries.
pub fn address_of(index: usize) -> u64 {
    let n = index as u64 + 1;
    let high = (0xE7 + (n >> 8)) & 0xFF;
    0x00E7_E7E7_0000 | (high << 8) | (n & 0xFF)
}

/// Localization agent number of vehicle `index` (the core allows 16).
pub fn agent_of(index: usize) -> u8 {
    (index % 16) as u8
}

/// TDMA slot of vehicle `index` (the core allows 8).
pub fn tdma_slot_of(index: usize) -> u8 {
    (index % 8) as u8
}

/// The C core's settings for vehicle `index` as [`Fleet::new`] wants them: address byte
/// `address_of(index) & 0xFF`, agent [`agent_of`] and slot [`tdma_slot_of`], everything else
/// the core's defaults.
pub fn firmware_config_of(index: usize) -> FirmwareConfig {
    FirmwareConfig {
        address_id: (address_of(index) & 0xFF) as u8,
        agent: agent_of(index),
        tdma_slot: tdma_slot_of(index),
        ..FirmwareConfig::default()
    }
}

/// The base thrust that hovers a `profile` vehicle whose battery rests at `ocv_v`, as a ground
/// station trims it for the thesis core: the equal-speed hover command at the voltage the
/// battery sags to under the hover current, divided by eq 5.2's scale (the core's default
/// thrust compensation multiplies it back). The core's z integrator absorbs what is left
/// (the battery draining over a flight).
pub fn hover_base_thrust(profile: &Profile, ocv_v: f64) -> u16 {
    let pt = Powertrain::new(profile);
    let r = match profile.power {
        PowerSource::Lipo(l) => l.internal_resistance_ohm,
        PowerSource::Bench { .. } => 0.0,
    };
    // A fixed point: the current changes little with the voltage, so a few rounds converge.
    let mut v = ocv_v;
    for _ in 0..4 {
        let Some(cmd) = pt.hover_command(profile.mass_kg, v) else {
            break;
        };
        let w = pt.steady_state_speed_rad_s(cmd, v);
        v = ocv_v - r * pt.battery_current_a(&[w; 4], &[cmd; 4], v);
    }
    let cmd = pt.hover_command(profile.mass_kg, v).unwrap_or(u16::MAX);
    (f64::from(cmd) / (1.0 + (3.7 - v) / 3.7))
        .round()
        .min(65_535.0) as u16
}

/// The simulated fleet with its CRTP sides. See the module docs.
#[derive(Debug)]
pub struct Fleet {
    world: World,
    cfs: Vec<Slot>,
    mocap_feed: bool,
}

/// A vehicle's CRTP side and the mocap frames it received in the last call's steps (for the
/// tap of [`Fleet::step_n_with_mocap`], called at the end of the call), each with the step's
/// end. A step delivers at most the frames in the mocap pipeline, and the world captures at
/// most one frame per step, so one call delivers at most `MOCAP_PIPELINE +
/// MAX_STEPS_PER_CALL` frames: `delivered` stays under that (cleared at each call, its
/// capacity kept, so a step allocates nothing once it has grown).
#[derive(Debug)]
struct Slot {
    cf: Crazyflie,
    delivered: Vec<(SimTime, MocapFrame)>,
    /// How many of `delivered` the tap has seen (while a call sorts them into step order).
    tapped: usize,
}
impl Fleet {
    /// A fleet whose vehicle `i` runs `make_core(i)`, which should configure the core as
    /// [`firmware_config_of`]`(i)` does (the vehicle's params report its agent and slot).
    pub fn new(
        cfg: FleetConfig,
        mut make_core: impl FnMut(usize) -> Box<dyn OnboardCore>,
    ) -> Result<Fleet, ConfigError> {
        let world = World::new(cfg.world)?;
        let cfs = (0..world.vehicle_count())
            .map(|i| {
                let hover = world
                    .truth(i)
                    .map(|t| hover_base_thrust(&cfg.world.profile, t.battery_open_circuit_v))
                    .unwrap_or(40_000);
                let cf = Crazyflie::new(
                    CrazyflieConfig {
                        address: address_of(i),
                        hover_thrust: hover,
                        auto_arm: cfg.auto_arm,
                        name: world.vehicle_name(i).unwrap_or("cf").to_string(),
                        agent: agent_of(i),
                        tdma_slot: tdma_slot_of(i),
                        ..CrazyflieConfig::default()
                    },
                    make_core(i),
                );
                Slot {
                    cf,
                    delivered: Vec::new(),
                    tapped: 0,
                }
            })
            .collect();
        Ok(Fleet {
            world,
            cfs,
            mocap_feed: cfg.mocap_feed,
        })
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    /// The world, e.g. to place vehicles; not for stepping (use [`Fleet::step`]).
    pub fn world_mut(&mut self) -> &mut World {
        &mut self.world
    }

    pub fn now(&self) -> SimTime {
        self.world.now()
    }

    pub fn len(&self) -> usize {
        self.cfs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cfs.is_empty()
    }

    fn no_such(&self, index: usize) -> WorldError {
        WorldError::NoSuchVehicle {
            index,
            count: self.cfs.len(),
        }
    }

    pub fn crazyflie(&self, index: usize) -> Result<&Crazyflie, WorldError> {
        self.cfs
            .get(index)
            .map(|s| &s.cf)
            .ok_or_else(|| self.no_such(index))
    }

    pub fn crazyflie_mut(&mut self, index: usize) -> Result<&mut Crazyflie, WorldError> {
        let e = self.no_such(index);
        self.cfs.get_mut(index).map(|s| &mut s.cf).ok_or(e)
    }

    /// One world step, then every vehicle's CRTP side and core.
    pub fn step(&mut self) -> Result<SimTime, WorldError> {
        self.step_with_mocap(|_, _| {})
    }

    /// [`Fleet::step`], also showing `tap` every mocap frame delivered this step (vehicle
    /// index, frame), as the vehicles receive it: what a mocap server would stream (`cfsim
    /// --natnet/--vrpn`). Each vehicle's CRTP side and core run beside its physics, on the
    /// thread that steps it ([`World::step_each`]); `tap` runs after the step, in vehicle
    /// order.
    pub fn step_with_mocap(
        &mut self,
        mut tap: impl FnMut(usize, &MocapFrame),
    ) -> Result<SimTime, WorldError> {
        self.step_n_with_mocap(1, |_, i, f| tap(i, f))
    }

    /// `steps` calls of [`Fleet::step_with_mocap`] (1..=[`MAX_STEPS_PER_CALL`](crate::world::MAX_STEPS_PER_CALL)) as one
    /// [`World::step_each_n`], for a driver that has nothing to send or receive between them
    /// (no uplink, broadcast or downlink poll due): the same run bit for bit, with the
    /// threads meeting once. `tap(delivered_at, vehicle, frame)` sees every frame after the
    /// last step, in (step, vehicle) order, `delivered_at` being the end of the step that
    /// delivered it.
    pub fn step_n_with_mocap(
        &mut self,
        steps: u32,
        mut tap: impl FnMut(SimTime, usize, &MocapFrame),
    ) -> Result<SimTime, WorldError> {
        let feed = self.mocap_feed;
        for slot in &mut self.cfs {
            slot.delivered.clear();
        }
        let stepped = self.world.step_each_n(steps, &mut self.cfs, |v, slot| {
            let now = v.now();
            let imu = v.poll_imu();
            while let Some(frame) = v.poll_mocap() {
                slot.delivered.push((now, frame));
                slot.cf.handle_mocap(now, &frame, feed);
            }
            if let Some(r) = v.poll_uwb() {
                slot.cf.set_range(now, r.range_m as f32);
            }
            let p = v.position_ned_m();
            slot.cf.set_truth_ned([p.x, p.y, p.z]);
            let vbat = v.battery_voltage_v() as f32;
            if let Some(m) = slot.cf.step(now, imu.as_ref(), vbat) {
                v.set_motor_commands(m);
            }
            Ok(())
        });
        if steps == 1 {
            for (i, slot) in self.cfs.iter().enumerate() {
                for (at, frame) in &slot.delivered {
                    tap(*at, i, frame);
                }
            }
        } else {
            // (step, vehicle) order: a cursor per vehicle into its time-ordered frames.
            let dt = self.world.dt_ns();
            let back = dt.saturating_mul(u64::from(steps - 1));
            let mut at = SimTime(self.world.now().as_nanos().saturating_sub(back));
            for slot in &mut self.cfs {
                slot.tapped = 0;
            }
            for _ in 0..steps {
                for (i, slot) in self.cfs.iter_mut().enumerate() {
                    while let Some((t, frame)) = slot.delivered.get(slot.tapped) {
                        if *t != at {
                            break;
                        }
                        tap(*t, i, frame);
                        slot.tapped += 1;
                    }
                }
                at = at.saturating_add_nanos(dt);
            }
        }
        stepped
    }

    /// Steps until `until`, up to [`MAX_STEPS_PER_CALL`](crate::world::MAX_STEPS_PER_CALL)
    /// steps per [`Fleet::step_n_with_mocap`]: nothing reaches the vehicles in between, so
    /// the run is that of one [`Fleet::step`] at a time. On an error the world is at the end
    /// of the call that found it.
    pub fn run_until(&mut self, until: SimTime) -> Result<SimTime, WorldError> {
        let dt = self.world.dt_ns().max(1);
        let most = u64::from(crate::world::MAX_STEPS_PER_CALL);
        while self.world.now() < until {
            let left = (until.as_nanos() - self.world.now().as_nanos()).div_ceil(dt);
            let steps = u32::try_from(left.clamp(1, most)).unwrap_or(1);
            self.step_n_with_mocap(steps, |_, _, _| {})?;
        }
        Ok(self.world.now())
    }

    /// One radio transaction with vehicle `index` (half duplex, see [`Crazyflie::exchange`]).
    pub fn exchange(&mut self, index: usize, uplink: &[u8]) -> Result<Ack, WorldError> {
        let now = self.world.now();
        Ok(self.crazyflie_mut(index)?.exchange(now, uplink))
    }

    /// A no-ack packet heard by every vehicle.
    pub fn broadcast(&mut self, bytes: &[u8]) {
        let now = self.world.now();
        for slot in &mut self.cfs {
            slot.cf.broadcast(now, bytes);
        }
    }

    /// Full duplex uplink (cfsim's UDP).
    pub fn handle_uplink(&mut self, index: usize, bytes: &[u8]) -> Result<(), WorldError> {
        let now = self.world.now();
        self.crazyflie_mut(index)?.handle_uplink(now, bytes);
        Ok(())
    }

    /// Full duplex downlink (cfsim's UDP).
    pub fn poll_downlink(&mut self, index: usize) -> Result<Option<RawPacket>, WorldError> {
        Ok(self.crazyflie_mut(index)?.poll_downlink())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_vehicle_of_the_largest_world_has_its_own_address() {
        // The first 255 keep the factory addresses the tests and configs use.
        assert_eq!(address_of(0), 0xE7_E7E7_E701);
        assert_eq!(address_of(254), 0xE7_E7E7_E7FF);
        assert_eq!(address_of(255), 0xE7_E7E7_E800);
        let all: std::collections::BTreeSet<u64> =
            (0..crate::world::MAX_VEHICLES).map(address_of).collect();
        assert_eq!(all.len(), crate::world::MAX_VEHICLES);
        // Five bytes, as the radio carries.
        assert!(all.iter().all(|a| *a < 1 << 40));
    }
}
