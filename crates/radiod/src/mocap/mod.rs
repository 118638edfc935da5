//! Motion-capture sources: tasks that turn rigid-body poses into [`crate::scheduler::Position`]s
//! in each Crazyflie's firmware frame and put them in the schedulers' latest-wins slots.
//!
//! Today only the simulated source ([`sim`], behind the `sim` feature) exists; the NatNet and
//! VRPN tasks (decoding with the `mocap` crate) come later and follow the same shape: one task,
//! a name → Crazyflie map, one `SchedulerHandle::set_positions` call per frame and radio.

#[cfg(feature = "sim")]
pub mod sim;
