//! Sans-IO wire codecs for motion-capture input to the swarm ground station: OptiTrack
//! **NatNet** (3.x and 4.x) and **VRPN** trackers, for both the receiving side (radiod's mocap
//! source) and the emitting side (the simulator streams its vehicles' poses so that radiod's
//! clients are tested end to end against the same layouts).
//!
//! - [`natnet`]: message types, a version-aware codec, a client state machine (connect, model
//!   definitions, keep-alive; unicast or multicast) and an emitter.
//! - [`vrpn`]: the VRPN connection protocol (cookie, name tables, framing) as a byte-stream
//!   state machine ([`vrpn::VrpnSession`]) for client and server roles, plus the UDP
//!   "call me back" packet of the default connection style, and tracker messages.
//! - [`mapping`]: rigid body → vehicle by name, yaw, a frame transform expressed as data, and a
//!   per-body rate/age monitor.
//!
//! # Invariants
//! - No IO, no async, no clock, no randomness: sockets belong to the caller, time is passed in
//!   as `now` (a [`std::time::Duration`] since any fixed origin).
//! - Decoders never panic. Malformed, truncated or hostile input becomes a typed error
//!   ([`natnet::NatNetError`], [`vrpn::VrpnError`]); unknown message ids are errors, unknown
//!   VRPN message types are skipped and counted.
//! - Every buffer is bounded: NatNet datagrams by [`natnet::MAX_PACKET`] and per-list
//!   [`natnet::Limits`]; VRPN messages by a maximum length, name tables by entry count and
//!   name length, and the TCP reassembly buffer by a cap. Every queue drops oldest when full
//!   and says so where it is defined.
//! - A tracked pose with a NaN or infinite component is an error, never an output.
#![cfg_attr(
    not(test),
    deny(
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic,
        clippy::indexing_slicing
    )
)]

pub mod mapping;
pub mod natnet;
pub mod vrpn;
mod wire;
