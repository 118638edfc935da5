//! A tiny portable PRNG: xoshiro256** seeded through SplitMix64.
//!
//! Written here rather than pulled in because it is 30 lines, and because the exact output sequence
//! is part of this crate's contract (a seed replays a run bit for bit) and must not change with a
//! dependency upgrade. Only integer arithmetic is used, so the streams are identical on every
//! platform.

/// One SplitMix64 step: the standard way to expand a 64-bit seed into well-mixed state.
pub(crate) fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// xoshiro256** (Blackman and Vigna).
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Rng {
    s: [u64; 4],
}

impl Rng {
    pub(crate) fn seed_from_u64(seed: u64) -> Self {
        let mut sm = seed;
        let s = [
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
        ];
        // SplitMix64 never yields four zero words in a row, so the all-zero state (the one
        // xoshiro cannot leave) is unreachable.
        Rng { s }
    }

    /// The stream for one edge: a function of the master seed and the two ids only, so adding
    /// or removing another edge never shifts this edge's draws.
    pub(crate) fn for_edge(master: u64, src: u16, dst: u16) -> Self {
        let mut sm = master;
        let base = splitmix64(&mut sm);
        let mut sm2 = base ^ ((u64::from(src) << 16) | u64::from(dst)) ^ 0x6E65_7465_6D75_0000;
        Rng::seed_from_u64(splitmix64(&mut sm2))
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        let [s0, s1, s2, s3] = &mut self.s;
        let result = s1.wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = *s1 << 17;
        *s2 ^= *s0;
        *s3 ^= *s1;
        *s1 ^= *s2;
        *s0 ^= *s3;
        *s2 ^= t;
        *s3 = s3.rotate_left(45);
        result
    }

    /// Uniform in `0..=max` (Lemire's multiply-shift; the bias is below 2^-64 · max, far under
    /// anything a test could see, and it avoids a division).
    pub(crate) fn below_inclusive(&mut self, max: u64) -> u64 {
        if max == u64::MAX {
            return self.next_u64();
        }
        let span = u128::from(max) + 1;
        ((u128::from(self.next_u64()) * span) >> 64) as u64
    }

    /// True with the probability a [`Chance`] encodes.
    pub(crate) fn chance(&mut self, c: Chance) -> bool {
        match c.0 {
            0 => false,
            u64::MAX => true,
            t => self.next_u64() < t,
        }
    }
}

/// A probability turned into an integer threshold once, when a model is set, so the per-packet
/// test is one comparison and involves no floating point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub(crate) struct Chance(u64);

impl Chance {
    #[cfg(test)]
    pub(crate) const NEVER: Chance = Chance(0);

    /// `None` unless `p` is finite and in `[0, 1]`.
    pub(crate) fn new(p: f64) -> Option<Chance> {
        if !p.is_finite() || !(0.0..=1.0).contains(&p) {
            return None;
        }
        if p >= 1.0 {
            return Some(Chance(u64::MAX));
        }
        // 2^64 · p, exact enough: f64 has 53 bits and a p of 1e-16 is already "never".
        Some(Chance((p * 18_446_744_073_709_551_616.0) as u64))
    }

    pub(crate) fn is_never(self) -> bool {
        self.0 == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn xoshiro_reference_vector() {
        // First outputs of xoshiro256** for state [1, 2, 3, 4] (reference implementation).
        let mut r = Rng { s: [1, 2, 3, 4] };
        assert_eq!(r.next_u64(), 11520);
        assert_eq!(r.next_u64(), 0);
        assert_eq!(r.next_u64(), 1509978240);
        assert_eq!(r.next_u64(), 1215971899390074240);
    }

    #[test]
    fn splitmix_reference_vector() {
        let mut s = 1234567;
        assert_eq!(splitmix64(&mut s), 6457827717110365317);
        assert_eq!(splitmix64(&mut s), 3203168211198807973);
    }

    #[test]
    fn edge_streams_are_independent_of_each_other() {
        let a = Rng::for_edge(7, 1, 2).next_u64();
        let b = Rng::for_edge(7, 2, 1).next_u64();
        let c = Rng::for_edge(8, 1, 2).next_u64();
        assert_ne!(a, b);
        assert_ne!(a, c);
        assert_eq!(a, Rng::for_edge(7, 1, 2).next_u64());
    }

    #[test]
    fn chance_bounds() {
        assert_eq!(Chance::new(-0.1), None);
        assert_eq!(Chance::new(f64::NAN), None);
        assert_eq!(Chance::new(1.5), None);
        let mut r = Rng::seed_from_u64(1);
        assert!((0..1000).all(|_| r.chance(Chance::new(1.0).unwrap_or_default())));
        assert!((0..1000).all(|_| !r.chance(Chance::NEVER)));
    }

    #[test]
    fn below_inclusive_stays_in_range() {
        let mut r = Rng::seed_from_u64(3);
        let mut seen = [false; 4];
        for _ in 0..1000 {
            let v = r.below_inclusive(3);
            assert!(v <= 3);
            seen[v as usize] = true;
        }
        assert!(seen.iter().all(|s| *s));
        assert_eq!(r.below_inclusive(0), 0);
    }
}
