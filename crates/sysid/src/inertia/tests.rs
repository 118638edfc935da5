use super::*;
use seedrng::Xoshiro256StarStar;

/// The thesis's pendulum (§6.3.2: D = 6.35 cm, h = 222.25 cm) with table 6.2d's mass.
fn thesis_geometry() -> Geometry {
    Geometry {
        mass_kg: 0.0317,
        wire_separation_m: 0.0635,
        wire_length_m: 2.2225,
        mass_sigma_kg: 0.0,
        wire_separation_sigma_m: 0.0,
        wire_length_sigma_m: 0.0,
    }
}

/// A swing of eq 6.1 integrated independently of the fitter (RK4 at 0.1 ms, sampled at
/// `rate_hz`), with seeded Gaussian noise of `noise` on the signal and an offset.
fn swing(
    g: &Geometry,
    inertia: f64,
    theta0: f64,
    signal: Signal,
    noise: f64,
    seconds: f64,
    seed: u64,
) -> (Vec<f64>, Vec<f64>) {
    let k = g.stiffness_nm() / inertia;
    let (kq, c) = (0.02, 0.03); // K/I (1/rad), C/I (1/s)
    let dh2 = (g.wire_separation_m / g.wire_length_m).powi(2);
    let acc = |th: f64, w: f64| {
        -kq * w * w.abs() - c * w - k * th.sin() / (1.0 - 0.5 * dh2 * (1.0 - th.cos())).sqrt()
    };
    let mut rng = Xoshiro256StarStar::from_seed(seed);
    let (mut th, mut w) = (theta0, 0.0);
    let h = 1e-4;
    let per_sample = 100; // 100 Hz
    let (mut ts, mut ys) = (Vec::new(), Vec::new());
    let samples = (seconds * 100.0) as usize;
    for i in 0..samples {
        ts.push(i as f64 * 0.01 + 3.0);
        let v = match signal {
            Signal::Angle => th + 0.1,
            Signal::Rate => w - 0.004,
        };
        ys.push(v + noise * rng.normal());
        for _ in 0..per_sample {
            let (k1t, k1w) = (w, acc(th, w));
            let (k2t, k2w) = (
                w + h / 2.0 * k1w,
                acc(th + h / 2.0 * k1t, w + h / 2.0 * k1w),
            );
            let (k3t, k3w) = (
                w + h / 2.0 * k2w,
                acc(th + h / 2.0 * k2t, w + h / 2.0 * k2w),
            );
            let (k4t, k4w) = (w + h * k3w, acc(th + h * k3t, w + h * k3w));
            th += h / 6.0 * (k1t + 2.0 * k2t + 2.0 * k3t + k4t);
            w += h / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w);
        }
    }
    (ts, ys)
}

#[test]
fn recovers_inertia_from_a_large_noisy_swing_within_one_percent() {
    let g = thesis_geometry();
    let truth = 1.433e-5; // table 6.2d I_xx
    let (t, y) = swing(&g, truth, 0.6, Signal::Angle, 0.005, 40.0, 1);
    let r = identify(&t, &y, Signal::Angle, g).unwrap();
    let err = (r.inertia_kg_m2 - truth) / truth;
    assert!(
        err.abs() < 0.01,
        "I = {:e}, error {err:.4}",
        r.inertia_kg_m2
    );
    // The standard error is sane: small, positive, and the truth within a few of them.
    assert!(r.inertia_fit_sigma_kg_m2 > 0.0 && r.inertia_fit_sigma_kg_m2 < 0.005 * truth);
    assert!((r.inertia_kg_m2 - truth).abs() < 5.0 * r.inertia_fit_sigma_kg_m2 + 1e-4 * truth);
    assert!((r.amplitude_rad - 0.6).abs() < 0.02, "{}", r.amplitude_rad);
    // The linearised model (eq 6.2) misses the large swing's longer period by more than 1 %:
    // this is why eq 6.1 is fitted.
    let lin_err = (r.linear_inertia_kg_m2 - truth) / truth;
    assert!(lin_err.abs() > 0.01, "linear {lin_err:.4}");
    // A wire separation measured 5 % long gives an inertia about 10 % high.
    let wrong = Geometry {
        wire_separation_m: g.wire_separation_m * 1.05,
        ..g
    };
    let r2 = identify(&t, &y, Signal::Angle, wrong).unwrap();
    assert!((r2.inertia_kg_m2 / truth - 1.1025).abs() < 0.01);
}

#[test]
fn recovers_inertia_from_a_gyro_record() {
    let g = thesis_geometry();
    let truth = 2.670e-5; // table 6.2d I_zz
    let (t, y) = swing(&g, truth, 0.4, Signal::Rate, 0.01, 30.0, 2);
    let r = identify(&t, &y, Signal::Rate, g).unwrap();
    let err = (r.inertia_kg_m2 - truth) / truth;
    assert!(
        err.abs() < 0.01,
        "I = {:e}, error {err:.4}",
        r.inertia_kg_m2
    );
}

#[test]
fn geometry_uncertainty_adds_in_quadrature() {
    let g = Geometry {
        mass_sigma_kg: 0.0001,
        wire_separation_sigma_m: 0.0005,
        wire_length_sigma_m: 0.005,
        ..thesis_geometry()
    };
    let (t, y) = swing(&g, 1.433e-5, 0.3, Signal::Angle, 0.002, 20.0, 3);
    let r = identify(&t, &y, Signal::Angle, g).unwrap();
    let rel_geom: f64 =
        ((0.0001f64 / 0.0317).powi(2) + (0.001f64 / 0.0635).powi(2) + (0.005f64 / 2.2225).powi(2))
            .sqrt();
    let rel = r.inertia_sigma_kg_m2 / r.inertia_kg_m2;
    let rel_fit = r.inertia_fit_sigma_kg_m2 / r.inertia_kg_m2;
    assert!((rel * rel - rel_fit * rel_fit - rel_geom * rel_geom).abs() < 1e-9);
    assert!(rel > 0.016, "D's 0.5 mm dominates: {rel}");
}

#[test]
fn bad_records_are_typed_errors() {
    let g = thesis_geometry();
    let t: Vec<f64> = (0..100).map(|i| f64::from(i) * 0.01).collect();
    let flat = vec![0.2; 100];
    assert!(matches!(
        identify(&t, &flat, Signal::Angle, g),
        Err(InertiaError::NotOscillating { .. })
    ));
    let bad = Geometry {
        wire_length_m: 0.0,
        ..g
    };
    assert!(matches!(
        identify(&t, &flat, Signal::Angle, bad),
        Err(InertiaError::Geometry {
            field: "wire_length_m",
            ..
        })
    ));
    assert!(parse("t_s,x\n0,1\n").is_err());
    let (_, _, s) = parse("# gyro\nt_s,rate_rad_s\n0,1\n0.01,2\n").unwrap();
    assert_eq!(s, Signal::Rate);
}
