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
//! - Layouts are exact where the protocol allows it: a NatNet frame or model definition with
//!   bytes missing or left over is refused (see [`natnet::decode`] for the two tolerances).
//!
//! # Checked against real peers
//! - `tests/natnet_peer.rs`: the `natnet` crate (an independent Rust implementation) decodes
//!   our frames, SERVERINFO and MODELDEF for 3.0–4.1, and we decode its synthetic frames.
//! - `tests/python/mocap/test_motioncapture_peer.py`: libmotioncapture's Python bindings
//!   (`motioncapture` on PyPI, with VRPN 07.38 inside) read cf1/cf2 from the `emit` example over
//!   NatNet 3.0/3.1/4.0/4.1 unicast and over VRPN in both connection styles.
//!
//! # Libraries
//! `natnet` (crates.io) is used as a test peer only, not as the decoder: this crate needs one
//! sans-IO shape for NatNet and VRPN, client and emitter, with its own bounds and error types,
//! and `natnet` requires Rust 1.92 (above the workspace's declared 1.85; fine for tests on the
//! pinned toolchain). For VRPN there is no crate to take: the VRPN project's own Rust port
//! (vrpn-rs) is experimental, built around tokio, and not served by crates.io here. The
//! protocol facts come from VRPN's public `vrpn_Connection.C` and are re-implemented here.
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
