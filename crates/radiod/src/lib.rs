//! radiod: the ground-station daemon for a Crazyflie swarm.
//!
//! This library is the daemon; the `radiod` binary (`main.rs`) only parses flags, sets up
//! tracing and signals, and calls [`server::run`]. It holds the configuration
//! ([`config::Config`]: the TOML file, its validation, and the embedded `--sim N` fleet); the
//! radio layer ([`radio::Radio`], the trait a per-radio scheduler drives, with the real
//! Crazyradio backend [`radio::Crazyradio`] over rusb, owned by a [`radio::RadioThread`], and a
//! simulated radio in virtual time, [`radio::sim`]); the per-radio scheduler ([`scheduler`]: a
//! sans-IO core that decides every radio's air time, and the tokio task and handle around it);
//! the fleet ([`fleet`]: one session per Crazyflie, a sans-IO state machine driven by a tokio
//! task); the run recorder ([`record`]); the mocap sources ([`mocap`]: NatNet, VRPN, and the
//! simulated one); the computation network ([`network`]); the daemon that wires them together
//! ([`daemon`], with one module per air backend in [`daemon::air`]); the day-one hardware
//! check `radiod --check-hardware` ([`doctor`]); the live Foxglove view ([`live`]);
//! federation with other radiod hosts over Zenoh ([`federation`]); and the gRPC server
//! ([`server`]).
//!
//! # Features
//! - `sim` (default): the in-process simulated air ([`sim_fleet`]: `sim::crazyflie::Fleet`
//!   with the C core behind simulated radios) and the simulated mocap source. Without it the
//!   daemon, the server and the binary build with real Crazyradios and udp:// Crazyflies only.
//! - `federation` (default): [`federation::session`], the Zenoh side of `[federation]`
//!   (several hosts sharing one fleet view). Without it the section parses and
//!   `enabled = true` is refused at start.
//! - `test-util`: the test doubles (`radio::fake`, a fake dongle; `radio::fake_air`, fake
//!   Crazyflies), for this crate's own tests and benches.
//!
//! # Invariants
//! - Only radiod links tokio and rusb; `crtp` stays sans-IO, and all Crazyradio framing comes
//!   from `crtp::usb` (nothing here builds a transfer by hand).
//! - No unbounded queue anywhere. Every flow documents, where its queue is built, what happens
//!   when it is full (for radio commands: the caller waits; a command is never dropped).
//! - One OS thread owns each blocking USB handle; async code reaches it only through a
//!   [`radio::RadioHandle`] (a bounded command channel with oneshot replies).
//! - Bad input from any edge (the air, USB, a config file, a client) becomes a typed error, not
//!   a panic: outside tests this crate denies `unwrap`, `expect`, `panic!` and slice indexing.
#![cfg_attr(
    not(test),
    deny(
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic,
        clippy::indexing_slicing
    )
)]

#[cfg(feature = "sim")]
pub mod chaos;
pub mod config;
pub mod daemon;
pub mod doctor;
pub mod federation;
pub mod fleet;
pub mod gateway;
pub mod live;
pub mod mocap;
pub mod network;
pub mod radio;
pub mod record;
pub mod scheduler;
pub mod server;
#[cfg(feature = "sim")]
pub mod sim_fleet;
