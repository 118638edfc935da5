//! Seeded sensor models: the MPU-9250 IMU, a motion-capture system and a UWB ranging node.
//!
//! Each model owns its own [`Rng`] stream (derived per vehicle and per sensor, see
//! [`crate::rng`]), so turning one sensor on or off never changes another's numbers.
//!
//! # IMU axes (thesis §5.2, appendix A, inconsistency 1)
//! The MPU-9250 is mounted with its x axis to the left and z up. Readings are produced in that
//! sensor frame; the firmware must undo it with appendix A's *correct* conversion
//! `x_b = −y_s, y_b = −x_s, z_b = −z_s` ([`sensor_to_body`]). The map is its own inverse, so
//! [`body_to_sensor`] is the same permutation. The accelerometer measures specific force (it
//! reads −g, "up", at rest: (0, 0, −9.81) m/s² in NED body axes, +9.81 on the sensor's z), so
//! the firmware's filter input is `g = −a` (inconsistency 2).
//!
//! # Noise
//! White noise is given as a density (per √Hz) and sampled with a bandwidth of half the output
//! rate: σ = density·√(rate/2). Biases start from N(0, σ₀) and random-walk by σ_walk·√Δt
//! every [`BIAS_WALK_EVERY_SAMPLES`] samples (Δt being that interval). Defaults are MPU-9250
//! datasheet noise densities (gyro 0.01 °/s/√Hz, accel 300 µg/√Hz); bias figures are typical
//! of consumer MEMS after the firmware's startup calibration, chosen here, not measured.

use crate::math::{Quat, QuatExt, Vec3, Vec3Ext};
use crate::rng::Rng;
use crate::time::{Schedule, SimTime};

/// `x_s = −y_b, y_s = −x_b, z_s = −z_b`: body (NED) → MPU-9250 sensor axes.
pub fn body_to_sensor(v: Vec3) -> Vec3 {
    Vec3::new(-v.y, -v.x, -v.z)
}

/// Appendix A's correct conversion `x_b = −y_s, y_b = −x_s, z_b = −z_s`: sensor → body.
pub fn sensor_to_body(v: Vec3) -> Vec3 {
    Vec3::new(-v.y, -v.x, -v.z)
}

const DEG: f64 = core::f64::consts::PI / 180.0;

/// IMU settings. Units are in the names.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImuConfig {
    /// Output rate (Hz). Default 500, the firmware's stabilizer rate; must not exceed the step rate.
    pub rate_hz: f64,
    pub gyro_noise_density_rad_s_per_sqrt_hz: f64,
    pub gyro_bias_initial_std_rad_s: f64,
    pub gyro_bias_walk_rad_s_per_sqrt_s: f64,
    pub accel_noise_density_m_s2_per_sqrt_hz: f64,
    pub accel_bias_initial_std_m_s2: f64,
    pub accel_bias_walk_m_s2_per_sqrt_s: f64,
    /// Full-scale ranges; readings saturate there (MPU-9250 at ±2000 °/s, ±16 g).
    pub gyro_range_rad_s: f64,
    pub accel_range_m_s2: f64,
}

impl Default for ImuConfig {
    fn default() -> Self {
        Self {
            rate_hz: 500.0,
            gyro_noise_density_rad_s_per_sqrt_hz: 0.01 * DEG,
            gyro_bias_initial_std_rad_s: 0.2 * DEG,
            gyro_bias_walk_rad_s_per_sqrt_s: 0.005 * DEG,
            accel_noise_density_m_s2_per_sqrt_hz: 300e-6 * 9.80665,
            accel_bias_initial_std_m_s2: 0.05,
            accel_bias_walk_m_s2_per_sqrt_s: 0.001,
            gyro_range_rad_s: 2000.0 * DEG,
            accel_range_m_s2: 16.0 * 9.80665,
        }
    }
}

impl ImuConfig {
    /// A noiseless, bias-free IMU (for tests that check the physics through the sensor).
    pub fn ideal() -> Self {
        Self {
            gyro_noise_density_rad_s_per_sqrt_hz: 0.0,
            gyro_bias_initial_std_rad_s: 0.0,
            gyro_bias_walk_rad_s_per_sqrt_s: 0.0,
            accel_noise_density_m_s2_per_sqrt_hz: 0.0,
            accel_bias_initial_std_m_s2: 0.0,
            accel_bias_walk_m_s2_per_sqrt_s: 0.0,
            ..Self::default()
        }
    }
}

/// One IMU reading in the MPU-9250's own axes, as `f32` like the firmware's.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct ImuSample {
    pub time: SimTime,
    /// Angular rate, sensor axes (rad/s).
    pub gyro_sensor_rad_s: [f32; 3],
    /// Specific force, sensor axes (m/s²).
    pub accel_sensor_m_s2: [f32; 3],
}

impl ImuSample {
    /// The rate in body (NED) axes, undoing the mounting.
    pub fn gyro_body_rad_s(&self) -> Vec3 {
        let [x, y, z] = self.gyro_sensor_rad_s.map(f64::from);
        sensor_to_body(Vec3::new(x, y, z))
    }

    /// The specific force in body (NED) axes, undoing the mounting.
    pub fn accel_body_m_s2(&self) -> Vec3 {
        let [x, y, z] = self.accel_sensor_m_s2.map(f64::from);
        sensor_to_body(Vec3::new(x, y, z))
    }

    /// Sensor-axes rate in °/s and specific force in g: the units the Crazyflie firmware's
    /// sensor layer hands to its estimator.
    pub fn firmware_units(&self) -> ([f32; 3], [f32; 3]) {
        (
            self.gyro_sensor_rad_s
                .map(|v| v * (180.0 / core::f32::consts::PI)),
            self.accel_sensor_m_s2.map(|v| v / 9.80665),
        )
    }
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct ImuModel {
    cfg: ImuConfig,
    pub(crate) schedule: Schedule,
    rng: Rng,
    gyro_bias: Vec3,
    accel_bias: Vec3,
    gyro_sigma: f64,
    accel_sigma: f64,
    gyro_walk: f64,
    accel_walk: f64,
    samples: u64,
}

/// The biases random-walk once every this many samples (with the step variance scaled to
/// match): at 500 Hz that is every 20 ms, far faster than a MEMS bias wanders, and it halves the
/// normals drawn per sample.
pub const BIAS_WALK_EVERY_SAMPLES: u64 = 10;

impl ImuModel {
    pub(crate) fn new(cfg: ImuConfig, period_ns: u64, mut rng: Rng) -> Self {
        let half_bw = (cfg.rate_hz * 0.5).sqrt();
        let dt_sqrt = (period_ns as f64 * 1e-9 * BIAS_WALK_EVERY_SAMPLES as f64).sqrt();
        let gyro_bias = normal3(&mut rng) * cfg.gyro_bias_initial_std_rad_s;
        let accel_bias = normal3(&mut rng) * cfg.accel_bias_initial_std_m_s2;
        Self {
            cfg,
            schedule: Schedule::new(period_ns),
            rng,
            gyro_bias,
            accel_bias,
            gyro_sigma: cfg.gyro_noise_density_rad_s_per_sqrt_hz * half_bw,
            accel_sigma: cfg.accel_noise_density_m_s2_per_sqrt_hz * half_bw,
            gyro_walk: cfg.gyro_bias_walk_rad_s_per_sqrt_s * dt_sqrt,
            accel_walk: cfg.accel_bias_walk_m_s2_per_sqrt_s * dt_sqrt,
            samples: 0,
        }
    }

    /// A reading of the true body rate and specific force.
    pub(crate) fn sample(
        &mut self,
        time: SimTime,
        rate_body: Vec3,
        specific_force_body: Vec3,
    ) -> ImuSample {
        // The number and order of draws depend only on the sample count.
        self.samples += 1;
        if self.samples.is_multiple_of(BIAS_WALK_EVERY_SAMPLES) {
            self.gyro_bias += normal3(&mut self.rng) * self.gyro_walk;
            self.accel_bias += normal3(&mut self.rng) * self.accel_walk;
        }
        let gyro = rate_body + self.gyro_bias + normal3(&mut self.rng) * self.gyro_sigma;
        let accel =
            specific_force_body + self.accel_bias + normal3(&mut self.rng) * self.accel_sigma;
        // `f64::clamp` without its check that −r ≤ r (the world's config has r ≥ 0), which
        // costs a compare and a branch on each of six values per sample.
        let clamp = |x: f64, r: f64| {
            let x = if x < -r { -r } else { x };
            if x > r {
                r
            } else {
                x
            }
        };
        let sat = |v: Vec3, r: f64| Vec3::new(clamp(v.x, r), clamp(v.y, r), clamp(v.z, r));
        ImuSample {
            time,
            gyro_sensor_rad_s: body_to_sensor(sat(gyro, self.cfg.gyro_range_rad_s)).to_f32(),
            accel_sensor_m_s2: body_to_sensor(sat(accel, self.cfg.accel_range_m_s2)).to_f32(),
        }
    }

    /// The current biases in body axes (truth, for tests and scoring).
    pub(crate) fn biases_body(&self) -> (Vec3, Vec3) {
        (self.gyro_bias, self.accel_bias)
    }

    pub(crate) fn hash_into(&self, h: &mut crate::hash::Fnv) {
        h.words(&self.rng.state_words());
        h.vec3(self.gyro_bias);
        h.vec3(self.accel_bias);
        h.u64(self.schedule.next_ns);
        h.u64(self.samples);
    }
}

fn normal3(rng: &mut Rng) -> Vec3 {
    let x = rng.normal();
    let y = rng.normal();
    Vec3::new(x, y, rng.normal())
}

/// Motion-capture settings. Frames are in the world's NED frame (a z-up mocap system's frames
/// are converted by whoever emulates that system, not here).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MocapConfig {
    /// Capture rate (Hz). Default 100.
    pub rate_hz: f64,
    /// Capture → delivery delay (ns). Default 10 ms. Must be under [`MOCAP_PIPELINE`] frames.
    pub latency_ns: u64,
    /// Per-axis position noise σ (m). Default 0.5 mm.
    pub position_noise_std_m: f64,
    /// Attitude noise σ per body axis (rad), applied as a small rotation. Default 0.2°.
    pub attitude_noise_std_rad: f64,
    /// Probability that a frame is lost (marker occlusion), independently per frame. Default 1 %.
    pub dropout_probability: f64,
}

impl Default for MocapConfig {
    fn default() -> Self {
        Self {
            rate_hz: 100.0,
            latency_ns: 10_000_000,
            position_noise_std_m: 0.0005,
            attitude_noise_std_rad: 0.2 * DEG,
            dropout_probability: 0.01,
        }
    }
}

/// How many mocap frames may be in flight or awaiting a poll; when full the oldest is dropped
/// (and counted), so a consumer that stops polling costs memory once, not forever.
pub const MOCAP_PIPELINE: usize = 64;

/// One rigid-body pose from the mocap system, with the capture time (not delivery time).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MocapFrame {
    pub captured_at: SimTime,
    pub position_ned_m: Vec3,
    pub attitude: Quat,
    /// Yaw ψ of `attitude` (rad), the angle the thesis's controller takes from the cameras.
    pub yaw_rad: f64,
}

impl Default for MocapFrame {
    // Not derived: nalgebra's default quaternion is zero, not the identity.
    fn default() -> Self {
        Self {
            captured_at: SimTime::default(),
            position_ned_m: Vec3::zeros(),
            attitude: Quat::identity(),
            yaw_rad: 0.0,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct MocapModel {
    cfg: MocapConfig,
    pub(crate) schedule: Schedule,
    rng: Rng,
    /// Boxed (once, at construction) so the 4.6 KB ring does not sit between the hot fields of
    /// neighbouring vehicles.
    queue: Box<[MocapFrame; MOCAP_PIPELINE]>,
    head: usize,
    len: usize,
    /// When the frame at `head` is due (its capture plus the latency, ns; meaningless while
    /// `len` is 0), kept beside the ring so that a step with nothing due does not touch the
    /// ring: at 1000 vehicles each vehicle's ring is a cache miss per step.
    head_due_ns: u64,
    pub(crate) dropouts: u64,
    pub(crate) overflows: u64,
}

impl MocapModel {
    pub(crate) fn new(cfg: MocapConfig, period_ns: u64, rng: Rng) -> Self {
        Self {
            cfg,
            schedule: Schedule::new(period_ns),
            rng,
            queue: Box::new([MocapFrame::default(); MOCAP_PIPELINE]),
            head: 0,
            len: 0,
            head_due_ns: 0,
            dropouts: 0,
            overflows: 0,
        }
    }

    /// Captures a frame of the true pose (unless it drops out) into the pipeline.
    pub(crate) fn capture(&mut self, time: SimTime, position_ned_m: Vec3, attitude: Quat) {
        // Draw the same numbers whether or not the frame drops, so a dropout does not shift the
        // noise of every later frame.
        let drop = self.rng.bernoulli(self.cfg.dropout_probability);
        let dp = normal3(&mut self.rng);
        let da = normal3(&mut self.rng);
        if drop {
            self.dropouts += 1;
            return;
        }
        let sp = self.cfg.position_noise_std_m;
        let sa = self.cfg.attitude_noise_std_rad;
        // A small body-frame rotation by the noise vector: no trigonometry needed.
        let h = da * (0.5 * sa);
        let noisy = (attitude * Quat::new(1.0, h.x, h.y, h.z)).normalized();
        let frame = MocapFrame {
            captured_at: time,
            position_ned_m: position_ned_m + dp * sp,
            attitude: noisy,
            yaw_rad: noisy.yaw(),
        };
        if self.len == MOCAP_PIPELINE {
            self.head = (self.head + 1) % MOCAP_PIPELINE;
            self.len -= 1;
            self.overflows += 1;
            self.head_due_ns = self.due_ns(self.head);
        }
        let tail = (self.head + self.len) % MOCAP_PIPELINE;
        if let Some(slot) = self.queue.get_mut(tail) {
            *slot = frame;
            self.len += 1;
            if self.len == 1 {
                self.head_due_ns = self.due_ns(self.head);
            }
        }
    }

    /// When the frame in ring slot `k` is due (ns).
    fn due_ns(&self, k: usize) -> u64 {
        self.queue.get(k).map_or(u64::MAX, |f| {
            f.captured_at.saturating_add_nanos(self.cfg.latency_ns).0
        })
    }

    /// The oldest frame whose latency has elapsed by `now`.
    pub(crate) fn poll(&mut self, now: SimTime) -> Option<MocapFrame> {
        if self.len == 0 || self.head_due_ns > now.0 {
            return None;
        }
        let frame = *self.queue.get(self.head)?;
        self.head = (self.head + 1) % MOCAP_PIPELINE;
        self.len -= 1;
        if self.len > 0 {
            self.head_due_ns = self.due_ns(self.head);
        }
        Some(frame)
    }

    pub(crate) fn hash_into(&self, h: &mut crate::hash::Fnv) {
        h.words(&self.rng.state_words());
        h.u64(self.schedule.next_ns);
        h.u64(self.len as u64);
        for k in 0..self.len {
            if let Some(f) = self.queue.get((self.head + k) % MOCAP_PIPELINE) {
                h.u64(f.captured_at.0);
                h.vec3(f.position_ned_m);
                h.f64(f.attitude.w);
                h.f64(f.attitude.i);
                h.f64(f.attitude.j);
                h.f64(f.attitude.k);
            }
        }
    }
}

/// UWB ranging (Decawave DWM1000, thesis §8.4.1) from each vehicle to one target node.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UwbConfig {
    /// Ranging rate per vehicle (Hz). Default 62.5: TDMA with 4 ms slots for 4 tags (§8.4.1).
    pub rate_hz: f64,
    /// TDMA slot length (ns). Vehicle `i` ranges in slot `i mod (period / slot)`, so the fleet's
    /// ranges are staggered as on the real system. Default 4 ms; 0 puts every vehicle in slot 0.
    pub tdma_slot_ns: u64,
    /// Constant range bias (m). Default +0.3: the ≈ 30 cm error of §8.4.1's figure 8.2.
    pub bias_m: f64,
    /// White range noise σ (m). Default 0.1, the system's advertised accuracy.
    pub noise_std_m: f64,
    /// Where the target node truly is (NED, m). Kept for scoring; never given to the vehicles.
    pub target_position_ned_m: Vec3,
}

impl Default for UwbConfig {
    fn default() -> Self {
        Self {
            rate_hz: 62.5,
            tdma_slot_ns: 4_000_000,
            bias_m: 0.3,
            noise_std_m: 0.1,
            target_position_ned_m: Vec3::new(1.0, 1.0, 0.0),
        }
    }
}

/// One range measurement to the target node.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct UwbRange {
    pub time: SimTime,
    /// Measured range (m), never negative.
    pub range_m: f64,
    /// The true range (m): ground truth for scoring, not something a vehicle can know.
    pub true_range_m: f64,
}

#[derive(Clone, Debug, PartialEq)]
pub(crate) struct UwbModel {
    cfg: UwbConfig,
    pub(crate) schedule: Schedule,
    rng: Rng,
}

impl UwbModel {
    /// `slot` is the vehicle's TDMA slot index (any value; it wraps to the slots available).
    pub(crate) fn new(cfg: UwbConfig, period_ns: u64, slot: u64, rng: Rng) -> Self {
        let mut schedule = Schedule::new(period_ns);
        if let Some(slots) = period_ns.checked_div(cfg.tdma_slot_ns) {
            schedule.next_ns = schedule
                .next_ns
                .saturating_add((slot % slots.max(1)) * cfg.tdma_slot_ns);
        }
        Self { cfg, schedule, rng }
    }

    pub(crate) fn measure(&mut self, time: SimTime, position_ned_m: Vec3) -> UwbRange {
        let true_range_m = (position_ned_m - self.cfg.target_position_ned_m).norm();
        let n = self.rng.normal();
        UwbRange {
            time,
            range_m: (true_range_m + self.cfg.bias_m + n * self.cfg.noise_std_m).max(0.0),
            true_range_m,
        }
    }

    pub(crate) fn hash_into(&self, h: &mut crate::hash::Fnv) {
        h.words(&self.rng.state_words());
        h.u64(self.schedule.next_ns);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mounting_is_appendix_a_correct_conversion() {
        let b = Vec3::new(1.0, 2.0, 3.0);
        let s = body_to_sensor(b);
        // Sensor x is to the left (−y_b), sensor z up (−z_b).
        assert_eq!(s, Vec3::new(-2.0, -1.0, -3.0));
        assert_eq!(sensor_to_body(s), b);
        // A proper rotation (det +1), not a reflection: right-handed in, right-handed out.
        let (ex, ey) = (
            body_to_sensor(Vec3::new(1.0, 0.0, 0.0)),
            body_to_sensor(Vec3::new(0.0, 1.0, 0.0)),
        );
        assert_eq!(ex.cross(&ey), body_to_sensor(Vec3::new(0.0, 0.0, 1.0)));
    }

    #[test]
    fn level_at_rest_reads_plus_one_g_on_sensor_z() {
        let mut imu = ImuModel::new(ImuConfig::ideal(), 2_000_000, Rng::from_seed(1));
        let s = imu.sample(SimTime(0), Vec3::zeros(), Vec3::new(0.0, 0.0, -9.81));
        assert_eq!(s.accel_sensor_m_s2, [0.0, 0.0, 9.81]);
        let (_, g) = s.firmware_units();
        assert!((g[2] - 9.81 / 9.80665).abs() < 1e-6);
    }

    #[test]
    fn imu_noise_statistics_with_fixed_seed() {
        let cfg = ImuConfig {
            gyro_bias_walk_rad_s_per_sqrt_s: 0.0,
            accel_bias_walk_m_s2_per_sqrt_s: 0.0,
            ..ImuConfig::default()
        };
        let mut imu = ImuModel::new(cfg, 2_000_000, Rng::from_seed(2024));
        let (gb, ab) = imu.biases_body();
        let n = 50_000;
        let (mut sum, mut sq) = (Vec3::zeros(), Vec3::zeros());
        for k in 0..n {
            let s = imu.sample(
                SimTime(k * 2_000_000),
                Vec3::zeros(),
                Vec3::new(0.0, 0.0, -9.81),
            );
            let g = s.gyro_body_rad_s() - gb;
            sum += g;
            sq += g.component_mul(&g);
            let _ = ab;
        }
        let mean = sum * (1.0 / n as f64);
        let sigma_expected = cfg.gyro_noise_density_rad_s_per_sqrt_hz * (250.0f64).sqrt();
        for (m, s2) in [(mean.x, sq.x), (mean.y, sq.y), (mean.z, sq.z)] {
            let sd = (s2 / n as f64 - m * m).sqrt();
            assert!(
                m.abs() < 4.0 * sigma_expected / (n as f64).sqrt() + 1e-7,
                "mean {m}"
            );
            assert!(
                (sd / sigma_expected - 1.0).abs() < 0.03,
                "σ {sd} vs {sigma_expected}"
            );
        }
    }

    #[test]
    fn gyro_bias_random_walk_grows_as_sqrt_time() {
        // Across many independent seeds, Var(b(T) − b(0)) = σ_walk² · T.
        let cfg = ImuConfig {
            gyro_bias_initial_std_rad_s: 0.0,
            ..ImuConfig::default()
        };
        let steps = 500; // 1 s at 500 Hz
        let mut var = 0.0;
        let seeds = 400;
        for seed in 0..seeds {
            let mut imu = ImuModel::new(cfg, 2_000_000, Rng::from_seed(seed));
            for k in 0..steps {
                imu.sample(SimTime(k * 2_000_000), Vec3::zeros(), Vec3::zeros());
            }
            let b = imu.biases_body().0;
            var += b.dot(&b) / 3.0;
        }
        var /= seeds as f64;
        let expected = cfg.gyro_bias_walk_rad_s_per_sqrt_s.powi(2) * 1.0;
        assert!(
            (var / expected - 1.0).abs() < 0.15,
            "var {var} vs {expected}"
        );
    }

    #[test]
    fn mocap_latency_and_dropouts() {
        let cfg = MocapConfig {
            dropout_probability: 0.2,
            ..MocapConfig::default()
        };
        let mut m = MocapModel::new(cfg, 10_000_000, Rng::from_seed(9));
        let mut delivered = 0;
        let frames = 2000u64;
        for k in 0..frames {
            let t = SimTime(k * 10_000_000);
            m.capture(t, Vec3::new(1.0, 2.0, -0.5), Quat::identity());
            while let Some(f) = m.poll(t) {
                // Never early: exactly the configured latency after capture here.
                assert_eq!(t.0 - f.captured_at.0, cfg.latency_ns);
                assert!((f.position_ned_m - Vec3::new(1.0, 2.0, -0.5)).norm() < 0.005);
                delivered += 1;
            }
        }
        let lost = m.dropouts as f64 / frames as f64;
        assert!((lost - 0.2).abs() < 0.03, "dropout rate {lost}");
        assert_eq!(delivered as u64 + m.dropouts + m.len as u64, frames);
    }

    #[test]
    fn mocap_pipeline_is_bounded() {
        let cfg = MocapConfig {
            dropout_probability: 0.0,
            ..MocapConfig::default()
        };
        let mut m = MocapModel::new(cfg, 10_000_000, Rng::from_seed(3));
        for k in 0..(MOCAP_PIPELINE as u64 + 10) {
            m.capture(SimTime(k), Vec3::zeros(), Quat::identity());
        }
        assert_eq!(m.overflows, 10);
        assert_eq!(m.poll(SimTime(u64::MAX)).unwrap().captured_at, SimTime(10));
    }

    #[test]
    fn uwb_bias_and_noise() {
        let cfg = UwbConfig::default();
        let mut u = UwbModel::new(cfg, 16_000_000, 0, Rng::from_seed(77));
        let p = Vec3::new(-1.0, 3.0, -1.0);
        let n = 20_000;
        let (mut s, mut s2) = (0.0, 0.0);
        for k in 0..n {
            let r = u.measure(SimTime(k), p);
            let e = r.range_m - r.true_range_m;
            s += e;
            s2 += e * e;
        }
        let mean = s / n as f64;
        let sd = (s2 / n as f64 - mean * mean).sqrt();
        assert!((mean - 0.3).abs() < 0.005, "bias {mean}");
        assert!((sd - 0.1).abs() < 0.005, "σ {sd}");
    }
}
