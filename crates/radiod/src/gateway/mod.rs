//! The cflib gateway (`[gateway]`, `docs/gateway.md`): every Crazyflie as a CRTP-over-UDP
//! endpoint in the protocol of cflib's `udp://` driver (one CRTP packet per datagram, no
//! handshake, a bare `0xFF` as the scan probe), so stock cflib scripts and cfclient reach a
//! vehicle while radiod owns the radios.
//!
//! - [`core`]: the sans-IO part, one [`GatewayCore`] per Crazyflie: classification, block-id
//!   renumbering, the TOCs from the startup report, who needs the lease, idle clients.
//! - [`task`]: one UDP socket and one task per Crazyflie, port `base_port + index` in config
//!   order; what goes to the vehicle goes through its scheduler (requests, the send-only FIFO,
//!   the emergency stop), under the scheduler's priorities.
//!
//! # Invariants
//! - Packets that move a vehicle go out only under a control lease the gateway holds for the
//!   client that sent them ([`crate::server::lease`]); the emergency stop needs none.
//! - Nothing waits on a client: sends are `try_send_to`, dropped and counted when the socket
//!   is full.
//! - radiod's own traffic (positions, its setpoints, ports 10-12, its log blocks) is never a
//!   client's to touch: ports 10-12 are refused and log block ids are renumbered into
//!   [`core::BLOCK_IDS`].

pub mod core;
pub mod task;

pub use self::core::GatewayCore;
pub use self::task::{add, remove, start, Gateway, GatewayError, GatewayPort, GatewayStats};
