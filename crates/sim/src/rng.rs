//! The world's randomness: the workspace's one seeded PRNG (`seedrng`: xoshiro256** seeded
//! through SplitMix64) and the names of a vehicle's streams.
//!
//! Every random stream in a [`World`](crate::World) is derived from the world seed by
//! [`derive_seed`] along a path such as `[vehicle index, Stream::Imu]`. A stream therefore depends
//! only on the world seed and its own path: adding a vehicle, or turning a sensor on, never shifts
//! another vehicle's or sensor's numbers. Nothing here reads OS randomness.

pub use seedrng::{derive_seed, mix64, SplitMix64, Xoshiro256StarStar as Rng};

/// Named random streams of one vehicle. The discriminant is part of the derivation path, so
/// these values must never be renumbered (that would change every recorded run).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    Imu = 1,
    Mocap = 2,
    Uwb = 3,
    /// The per-motor spread of a profile with `motor_variation` (drawn once, at creation).
    Motors = 4,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vehicle_streams_are_independent_of_each_other() {
        let a = derive_seed(7, &[1, Stream::Imu as u64]);
        let b = derive_seed(7, &[2, Stream::Imu as u64]);
        let c = derive_seed(7, &[1, Stream::Mocap as u64]);
        let d = derive_seed(8, &[1, Stream::Imu as u64]);
        assert!(a != b && a != c && a != d && b != c);
        assert_eq!(a, derive_seed(7, &[1, Stream::Imu as u64]));
    }

    #[test]
    fn world_streams_keep_their_golden_values() {
        // The world's sensor streams as every recorded run and state hash has them.
        assert_eq!(Rng::from_seed(42).next_u64(), 1_546_998_764_402_558_742);
        let mut imu = Rng::derived(42, &[0, Stream::Imu as u64]);
        let mut again = Rng::from_seed(derive_seed(42, &[0, Stream::Imu as u64]));
        assert_eq!(imu.next_u64(), again.next_u64());
    }
}
