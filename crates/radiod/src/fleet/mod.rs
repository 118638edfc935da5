//! The fleet: one session per Crazyflie.
//!
//! - [`core`]: [`SessionCore`], the sans-IO state machine (takeoff table, landing, local
//!   frame, safety checks).

pub mod core;

pub use self::core::{
    Command, CoreStatus, Event, SessionCore, SessionCoreConfig, SessionError, SessionState,
    Setpoint,
};
