//! [`FleetAir`]: the [`SimAir`] behind a [`crate::radio::sim::SimRadio`] when the Crazyflies are
//! the simulated fleet.
//!
//! Each radio gets its own `FleetAir` over the one [`SharedWorld`]. The radio's times are since
//! the radio's creation; `offset` (the radio's creation on the world's clock) turns them into
//! world time. Before any packet meets a vehicle the world is advanced to that time, so the
//! vehicle sees the packet when the radio says it went out.
//!
//! The air honours addresses, channels and rates: an uplink reaches the vehicle whose address
//! it is sent to only if the vehicle listens on that channel and rate; otherwise nobody acks
//! (`None`). A broadcast reaches every vehicle on the channel and rate that the radio's loss
//! model lets it reach.

use std::time::Duration;

use crtp::safelink::Frame;
use crtp::uri::{Address, DataRate, RadioChannel};

use super::world::{lock, SharedWorld};
use crate::radio::sim::SimAir;

/// One radio's view of the shared world.
#[derive(Debug, Clone)]
pub struct FleetAir {
    world: SharedWorld,
    offset: Duration,
}

impl FleetAir {
    /// Call right before creating the radio it goes behind: the radio's clock starts at its
    /// creation, and this records that instant on the world's clock. (Under a paused clock the
    /// two are the same instant; in real time they are microseconds apart.)
    pub fn new(world: SharedWorld) -> FleetAir {
        let offset = lock(&world).elapsed();
        FleetAir { world, offset }
    }

    pub fn world(&self) -> &SharedWorld {
        &self.world
    }
}

impl SimAir for FleetAir {
    fn uplink(
        &mut self,
        now: Duration,
        address: Address,
        channel: RadioChannel,
        rate: DataRate,
        bytes: &[u8],
    ) -> Option<Frame> {
        let mut w = lock(&self.world);
        // A resync or a stopped world is logged where it happens; a stopped world's vehicles
        // still answer (their CRTP side works), they just no longer move.
        let _ = w.advance_to(self.offset + now);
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
        match w.fleet_mut().exchange(i, bytes) {
            // `None` is an empty ack: acked, nothing carried.
            Ok(a) => Some(a.payload.unwrap_or_default()),
            Err(_) => None,
        }
    }

    fn broadcast(
        &mut self,
        now: Duration,
        channel: RadioChannel,
        rate: DataRate,
        bytes: &[u8],
        reaches: &mut dyn FnMut(Address) -> bool,
    ) {
        let mut w = lock(&self.world);
        let _ = w.advance_to(self.offset + now);
        let t = w.fleet().now();
        for i in 0..w.air().len() {
            let Some(a) = w.air().get(i).copied() else {
                continue;
            };
            if a.channel != channel || a.rate != rate || !reaches(a.address) {
                continue;
            }
            if let Ok(cf) = w.fleet_mut().crazyflie_mut(i) {
                cf.broadcast(t, bytes);
            }
            w.note_broadcast_delivery();
        }
    }
}
