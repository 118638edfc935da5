//! [`FleetAir`]: the [`Air`] behind a [`crate::radio::sim::SimRadio`] when the Crazyflies are
//! the simulated fleet.
//!
//! Each radio gets its own `FleetAir` over the one [`SharedWorld`]. The air never steps the
//! world: its one owner, the [`super::SimFleetDriver`], advances it to the clock the radios
//! charge their air time on, every physics step, so a packet meets its vehicle as the world
//! stands at the radio's time (at most one step earlier; see [`super::world`]).
//!
//! The radio awaits [`Air::ready`] before each call, so the call's blocking [`lock`] finds
//! the world's lock free unless somebody took it in the few instructions between the two
//! (the window [`super::world::released`] leaves; then it blocks as before).
//!
//! The air honours addresses, channels and rates: an uplink reaches the vehicle whose address
//! it is sent to only if the vehicle listens on that channel and rate; otherwise nobody acks
//! (`None`). A broadcast reaches every vehicle on the channel and rate that the radio's loss
//! model lets it reach.
//!
//! Faults (`sim::fault`, held by the world): a radio-loss fault loses an uplink before the
//! vehicle sees it, or the ack after it did (`downlink`: acks that carry a packet; `ack`:
//! every ack), and a broadcast per vehicle; a USB fault (unplugged, timeout, pipe, no
//! device) fails the radio's transfers ([`Air::usb_fault`]).

use std::time::Duration;

use crtp::safelink::Frame;
use crtp::uri::{Address, DataRate, RadioChannel};

use super::world::{held, lock, released, SharedWorld};
use crate::radio::sim::{Air, AirReady};
use crate::radio::RadioError;
use sim::fault::{LossDirection, UsbErrorKind, UsbFault};

/// One radio's view of the shared world.
#[derive(Debug, Clone)]
pub struct FleetAir {
    world: SharedWorld,
}

impl FleetAir {
    pub fn new(world: SharedWorld) -> FleetAir {
        FleetAir { world }
    }

    pub fn world(&self) -> &SharedWorld {
        &self.world
    }
}

impl Air for FleetAir {
    /// The world's lock is free (its owner is not stepping): the radio's task waits here,
    /// not on its worker's thread, while the owner steps (`super::world`, "The lock").
    fn ready(&self) -> AirReady<'_> {
        // Free now (the usual case): a ready future, which as a zero-sized one allocates nothing.
        if !held(&self.world) {
            return Box::pin(std::future::ready(()));
        }
        Box::pin(released(&self.world))
    }

    fn uplink(
        &mut self,
        _now: Duration,
        address: Address,
        channel: RadioChannel,
        rate: DataRate,
        bytes: &[u8],
    ) -> Option<Frame> {
        // A stopped world's vehicles still answer (their CRTP side works), they just no longer
        // move.
        let mut w = lock(&self.world);
        let Some(i) = w.vehicle_at(address) else {
            w.note_unanswered();
            return None;
        };
        let listens = w
            .air()
            .get(i)
            .is_some_and(|a| a.channel == channel && a.rate == rate);
        if !listens {
            w.note_unanswered();
            return None;
        }
        let t = w.sim_now();
        if w.faults_mut().drop_packet(t, i, LossDirection::Uplink) {
            w.note_fault_loss();
            return None;
        }
        let ack = match w.fleet_mut().exchange(i, bytes) {
            // `None` is an empty ack: acked, nothing carried.
            Ok(a) => a.payload.unwrap_or_default(),
            Err(_) => return None,
        };
        // An ack carries a packet unless it is a bare null header (port 15, channel 3).
        let carries = ack.len() > 1 || ack.first().is_some_and(|h| h & 0xF3 != 0xF3);
        let direction = if carries {
            LossDirection::Downlink
        } else {
            LossDirection::Ack
        };
        if w.faults_mut().drop_packet(t, i, direction) {
            w.note_fault_loss();
            return None;
        }
        Some(ack)
    }

    fn broadcast(
        &mut self,
        _now: Duration,
        channel: RadioChannel,
        rate: DataRate,
        bytes: &[u8],
        reaches: &mut dyn FnMut(Address) -> bool,
    ) {
        lock(&self.world).deliver_broadcast(channel, rate, bytes, reaches);
    }

    fn usb_fault(&mut self) -> Option<RadioError> {
        let w = lock(&self.world);
        Some(match w.faults().usb(w.sim_now())? {
            UsbFault::Unplugged | UsbFault::Error(UsbErrorKind::NoDevice) => {
                RadioError::Disconnected
            }
            UsbFault::Error(UsbErrorKind::Timeout) => RadioError::Timeout,
            UsbFault::Error(UsbErrorKind::Pipe) => RadioError::Usb(rusb::Error::Pipe),
        })
    }
}
