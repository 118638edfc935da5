//! The 32-bit compressed unit quaternion used by the full-state setpoint (generic setpoint type 6)
//! and the packed external pose (localization generic type 9).
//!
//! Component order is `(x, y, z, w)`. Because a unit quaternion and its negation are the same
//! rotation, the largest component can be made non-negative and then rebuilt from the other three
//! (`√(1 − Σ q_j²)`), so only three need to travel:
//!
//! | bits | content |
//! |---|---|
//! | 31–30 | index `i` of the component with the largest magnitude |
//! | 29–20 | first of the other three (ascending index): sign bit, then 9-bit magnitude |
//! | 19–10 | second |
//! | 9–0 | third |
//!
//! Magnitude = `round(511 · |q_j| · √2)`: the three small components are at most `1/√2`, so the
//! 9 bits cover exactly that range. The resolution is therefore `1/(511·√2) ≈ 1.4e-3` per
//! component. Rounding is half-up, computed in `f64`, which is what cflib's Python (doubles)
//! produces, so the encoded bits match cflib's.
//!
//! When the largest component is negative the whole quaternion is negated first; like cflib
//! and the firmware, the sign bit is computed as `(q_j < 0) XOR negated`, so a zero component
//! of a negated quaternion carries a set sign bit (it decodes as `-0.0`).

use crate::error::EncodeError;

/// Largest magnitude a non-largest component of a unit quaternion can have.
const SMALL_MAX: f64 = std::f64::consts::FRAC_1_SQRT_2;
/// 9-bit magnitude mask.
const MAG_MASK: u32 = (1 << 9) - 1;

/// Compress a quaternion `[x, y, z, w]`.
///
/// The input is normalised first, so any non-zero finite quaternion is accepted; a non-finite
/// component or a zero (or underflowing) norm cannot describe a rotation and is refused.
pub fn compress(q: [f32; 4]) -> Result<u32, EncodeError> {
    if q.iter().any(|c| !c.is_finite()) {
        return Err(EncodeError::NonFinite {
            field: "quaternion",
        });
    }
    let q = q.map(f64::from);
    let norm = q.iter().map(|c| c * c).sum::<f64>().sqrt();
    if !(norm.is_finite() && norm > f64::MIN_POSITIVE) {
        return Err(EncodeError::Invalid {
            field: "quaternion",
            reason: "zero norm",
        });
    }
    let q = q.map(|c| c / norm);

    // First largest wins on ties, as in the firmware and cflib.
    let mut largest = 0usize;
    let mut largest_abs = 0.0f64;
    for (i, c) in q.iter().enumerate() {
        if c.abs() > largest_abs {
            largest = i;
            largest_abs = c.abs();
        }
    }
    let negate = q.get(largest).is_some_and(|&c| c < 0.0);

    // `largest` is 0..=3, so it fits the two top bits.
    let mut out = largest as u32;
    for (i, &c) in q.iter().enumerate() {
        if i == largest {
            continue;
        }
        let negative = (c < 0.0) != negate;
        let mag = ((MAG_MASK as f64) * (c.abs() / SMALL_MAX) + 0.5) as u32;
        out = (out << 10) | (u32::from(negative) << 9) | mag.min(MAG_MASK);
    }
    Ok(out)
}

/// Rebuild `[x, y, z, w]` from its compressed form. Every `u32` decodes to a unit (or, for
/// corrupt input whose small components already exceed norm 1, a clamped) quaternion: the
/// largest component becomes `√max(0, 1 − Σ)`.
pub fn decompress(c: u32) -> [f32; 4] {
    let largest = (c >> 30) as usize;
    let mut q = [0.0f32; 4];
    let mut rest = c;
    let mut sum_sq = 0.0f32;
    // The last-packed component sits in the low bits, so walk the indices downwards.
    for i in (0..4usize).rev() {
        if i == largest {
            continue;
        }
        let mag = rest & MAG_MASK;
        let negative = (rest >> 9) & 1 == 1;
        rest >>= 10;
        let v = (SMALL_MAX as f32) * (mag as f32) / (MAG_MASK as f32);
        let v = if negative { -v } else { v };
        if let Some(slot) = q.get_mut(i) {
            *slot = v;
        }
        sum_sq += v * v;
    }
    if let Some(slot) = q.get_mut(largest) {
        *slot = (1.0 - sum_sq).max(0.0).sqrt();
    }
    q
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Produced by cflib 0.1.34's `cflib.utils.encoding.compress_quaternion` (a real peer),
    /// for the quaternion (x, y, z, w) on the left.
    // 0.7071 is the literal cflib was given, not an approximation of 1/√2 to tidy up.
    #[allow(clippy::approx_constant)]
    const CFLIB_VECTORS: [([f32; 4], u32); 8] = [
        ([0.0, 0.0, 0.0, 1.0], 0xC0000000),
        ([0.0, 0.0, 0.7071, 0.7071], 0x800001FF),
        ([0.1, -0.2, 0.3, 0.927], 0xC48A44D9),
        ([0.0, 0.0, 0.0, -1.0], 0xE0080200),
        ([0.5, 0.5, 0.5, 0.5], 0x1695A569),
        ([-0.6, 0.1, 0.2, 0.768], 0xFB212091),
        ([0.01, 0.99, -0.1, 0.05], 0x40792424),
        ([0.3, -0.3, -0.8, 0.4], 0xADB36F24),
    ];

    #[test]
    fn matches_cflib() {
        for (q, want) in CFLIB_VECTORS {
            assert_eq!(compress(q).unwrap(), want, "{q:?}");
        }
    }

    /// Resolution of one small component: half a 9-bit step, plus f32 slack.
    const TOL: f32 = 0.5 / 511.0 * std::f32::consts::SQRT_2 + 1e-5;

    #[test]
    fn identity() {
        // w (index 3) is largest; the others are 0.
        assert_eq!(compress([0.0, 0.0, 0.0, 1.0]), Ok(3 << 30));
        assert_eq!(decompress(3 << 30), [0.0, 0.0, 0.0, 1.0]);
        // The negated identity: negating flips every sign, so the zero components get their
        // sign bit (as cflib and the firmware do), decoding to -0.0.
        let neg = (3 << 30) | (1 << 29) | (1 << 19) | (1 << 9);
        assert_eq!(compress([0.0, 0.0, 0.0, -1.0]), Ok(neg));
        assert_eq!(decompress(neg), [-0.0, -0.0, -0.0, 1.0]);
        // Unnormalised input is normalised.
        assert_eq!(compress([0.0, 0.0, 0.0, 5.0]), Ok(3 << 30));
    }

    #[test]
    fn known_vectors() {
        let h = std::f32::consts::FRAC_1_SQRT_2;
        // 90° about z: (0, 0, h, h). First largest is z (index 2); x, y = 0; w = h → 511.
        assert_eq!(compress([0.0, 0.0, h, h]), Ok((2 << 30) | 511));
        // 90° about x: (h, 0, 0, h): x is largest; y = z = 0, w = 511.
        assert_eq!(compress([h, 0.0, 0.0, h]), Ok(511));
        // A negative small component sets its sign bit (x = -0.5 with w largest).
        let q = [-0.5, 0.0, 0.0, 0.866_025_4];
        let mag = (511.0 * 0.5 * std::f64::consts::SQRT_2 + 0.5) as u32; // 361
        assert_eq!(mag, 361);
        assert_eq!(compress(q), Ok((3 << 30) | (1 << 29) | (mag << 20)));
        // Largest negative: the whole quaternion is negated, so x's sign flips to positive
        // (and the zero components y, z get sign bits).
        let q = [-0.5, 0.0, 0.0, -0.866_025_4];
        assert_eq!(
            compress(q),
            Ok((3 << 30) | (mag << 20) | (1 << 19) | (1 << 9))
        );
        let d = decompress((3 << 30) | (mag << 20));
        assert!((d[0] - 0.5).abs() < TOL && (d[3] - 0.866_025_4).abs() < TOL);
    }

    #[test]
    fn rejects_bad_input() {
        assert!(matches!(
            compress([f32::NAN, 0.0, 0.0, 1.0]),
            Err(EncodeError::NonFinite { .. })
        ));
        assert!(matches!(
            compress([0.0, f32::INFINITY, 0.0, 1.0]),
            Err(EncodeError::NonFinite { .. })
        ));
        assert!(matches!(
            compress([0.0; 4]),
            Err(EncodeError::Invalid { .. })
        ));
    }

    fn same_rotation(a: [f32; 4], b: [f32; 4]) -> bool {
        let close = |s: f32| {
            a.iter()
                .zip(b.iter())
                .all(|(x, y)| (x - s * y).abs() <= 4.0 * TOL)
        };
        close(1.0) || close(-1.0)
    }

    proptest! {
        #[test]
        fn round_trip(q in prop::array::uniform4(-1.0f32..1.0)) {
            let n = q.iter().map(|c| c * c).sum::<f32>().sqrt();
            prop_assume!(n > 1e-3);
            let unit = q.map(|c| c / n);
            let back = decompress(compress(q).unwrap());
            prop_assert!(same_rotation(unit, back), "{unit:?} -> {back:?}");
            let norm = back.iter().map(|c| c * c).sum::<f32>();
            prop_assert!((norm - 1.0).abs() < 1e-3);
        }

        #[test]
        fn decompress_any(c in any::<u32>()) {
            let q = decompress(c);
            prop_assert!(q.iter().all(|x| x.is_finite()));
        }
    }
}
