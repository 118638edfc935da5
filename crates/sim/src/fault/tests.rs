use super::*;
use crate::math::{Quat, Vec3};

fn names(n: usize) -> Vec<String> {
    (1..=n).map(|i| format!("cf{i}")).collect()
}

fn spec(s: &str) -> ScheduledFault {
    ScheduledFault::parse_spec(s).unwrap()
}

const MS: u64 = 1_000_000;

#[test]
fn the_short_form_reads_every_kind() {
    let f = spec("mocap-cut@1.5s+250ms");
    assert_eq!(f.fault, Fault::MocapCut { target: None });
    assert_eq!(
        (f.at, f.duration_ns),
        (SimTime::from_millis(1500), 250 * MS)
    );
    assert_eq!(
        spec("mocap-garbage:cf1@3s+1s,garbage=duplicate-name").fault,
        Fault::MocapGarbage {
            target: Some("cf1".into()),
            garbage: Garbage::DuplicateName
        }
    );
    assert_eq!(
        spec("radio-loss:cf2@2s+3s,direction=uplink,p=0.3").fault,
        Fault::RadioLoss {
            target: Some("cf2".into()),
            direction: LossDirection::Uplink,
            model: LossModel::Bernoulli { p: 0.3 }
        }
    );
    assert_eq!(
        spec("radio-loss@2s+3s,direction=ack,ge=0.05/0.2").fault,
        Fault::RadioLoss {
            target: None,
            direction: LossDirection::Ack,
            model: LossModel::GilbertElliott(GilbertElliott {
                p_good_to_bad: 0.05,
                p_bad_to_good: 0.2,
                loss_good: 0.0,
                loss_bad: 1.0
            })
        }
    );
    assert_eq!(spec("dongle-unplug@10s+2s").fault, Fault::DongleUnplug);
    assert_eq!(
        spec("usb-error@4s+100ms,error=no-device").fault,
        Fault::UsbError {
            error: UsbErrorKind::NoDevice
        }
    );
    let r = spec("reboot:cf3@8s");
    assert_eq!(
        r.fault,
        Fault::Reboot {
            target: "cf3".into()
        }
    );
    assert_eq!(r.duration_ns, 0);
    assert_eq!(
        spec("battery-sag:cf1@6s+10s,drop_v=0.9").fault,
        Fault::BatterySag {
            target: Some("cf1".into()),
            drop_v: 0.9
        }
    );
    assert_eq!(spec("client-vanish@5s").fault, Fault::ClientVanish);
}

#[test]
fn bad_short_forms_are_typed_errors_that_say_what_is_wrong() {
    for (s, want) in [
        ("mocap-cut", "KIND[:TARGET]@AT"),
        ("mocap-chop@1s+1s", "unknown fault"),
        ("mocap-cut@1s", "`duration_ms` is required"),
        ("mocap-cut@1s+0ms", "at least 1"),
        ("mocap-cut@5+1s", "needs a unit"),
        ("mocap-cut@1.0001s+1s", "finer than a millisecond"),
        ("mocap-cut@-1s+1s", "not a number"),
        ("reboot@1s", "`target` (a vehicle) is required"),
        ("reboot:cf1@1s+1s", "`duration_ms` does not apply"),
        ("dongle-unplug:cf1@1s+1s", "`target` does not apply"),
        ("radio-loss@1s+1s,direction=uplink", "exactly one of `p`"),
        (
            "radio-loss@1s+1s,direction=uplink,p=0.1,ge=0.1/0.1",
            "exactly one",
        ),
        ("radio-loss@1s+1s,direction=up,p=0.1", "not a known value"),
        (
            "radio-loss@1s+1s,direction=uplink,p=1.5",
            "must be in [0, 1]",
        ),
        (
            "radio-loss@1s+1s,direction=uplink,p=NaN",
            "must be in [0, 1]",
        ),
        ("radio-loss@1s+1s,direction=uplink,ge=0.1", "P_GOOD_TO_BAD"),
        (
            "radio-loss@1s+1s,direction=uplink,p=0.1,p=0.2",
            "given twice",
        ),
        ("mocap-cut@1s+1s,p=0.5", "`p` does not apply"),
        ("mocap-cut@1s+1s,colour=red", "unknown key"),
        ("battery-sag@1s+1s,drop_v=9", "(0, 4.2]"),
        ("usb-error@1s+1s", "`error` is required"),
        ("mocap-cut@1s+99999999999s", "at most"),
        ("mocap-cut@99999999999999999999s+1s", "too large"),
    ] {
        let e = ScheduledFault::parse_spec(s).unwrap_err();
        assert!(matches!(e, FaultError::Spec { .. }), "{s}: {e:?}");
        assert!(e.to_string().contains(want), "{s}: {e}");
    }
    // A huge spec is cut in the message.
    let long = format!("mocap-cut:{}@1s+1s", "x".repeat(10_000));
    assert!(
        ScheduledFault::parse_spec(&long)
            .unwrap_err()
            .to_string()
            .len()
            < 400
    );
}

#[test]
fn the_short_form_and_the_files_read_back_what_they_write() {
    let plan = FaultPlan::random(7, 20_000, &FaultKind::ALL, 4);
    assert!(!plan.faults.is_empty());
    for f in &plan.faults {
        assert_eq!(&spec(&f.to_spec()), f, "{}", f.to_spec());
    }
    let toml = plan.to_toml();
    assert_eq!(FaultPlan::parse(&toml).unwrap(), plan, "{toml}");
    let json = serde_json::to_string(&plan).unwrap();
    assert_eq!(FaultPlan::parse(&json).unwrap(), plan, "{json}");
}

#[test]
fn a_toml_plan_is_read_and_its_errors_say_where() {
    let text = r#"
[[fault]]
kind = "mocap-cut"
target = "cf2"
at_ms = 5000
duration_ms = 2000

[[fault]]
kind = "radio-loss"
at_ms = 1000
duration_ms = 500
direction = "downlink"
gilbert_elliott = { p_good_to_bad = 0.1, p_bad_to_good = 0.3 }
"#;
    let plan = FaultPlan::parse(text).unwrap();
    assert_eq!(plan.faults.len(), 2);
    assert_eq!(plan.faults[0], spec("mocap-cut:cf2@5s+2s"));
    assert_eq!(
        plan.faults[1],
        spec("radio-loss@1s+500ms,direction=downlink,ge=0.1/0.3")
    );

    let e = FaultPlan::parse(
        "[[fault]]\nkind = \"mocap-cut\"\nat_ms = 1\nduration_ms = 1\nbody = \"cf1\"\n",
    )
    .unwrap_err();
    assert!(matches!(e, FaultError::Toml(_)));
    assert!(
        e.to_string().contains("body") && e.to_string().contains("line 5"),
        "{e}"
    );
    let e = FaultPlan::parse("[[fault]]\nkind = \"reboot\"\nat_ms = 1\n").unwrap_err();
    assert!(e.to_string().contains("`target`"), "{e}");
    let e = FaultPlan::parse(r#"{"fault": [{"kind": "mocap-cut", "at_ms": -1}]}"#).unwrap_err();
    assert!(matches!(e, FaultError::Json(_)), "{e:?}");
    assert_eq!(FaultPlan::parse("").unwrap(), FaultPlan::default());
}

#[test]
fn random_plans_are_seeded_and_keep_to_their_classes() {
    let a = FaultPlan::random(42, 10_000, &FaultKind::ALL, 3);
    assert_eq!(a, FaultPlan::random(42, 10_000, &FaultKind::ALL, 3));
    let differ = (0..20).any(|s| FaultPlan::random(s, 10_000, &FaultKind::ALL, 3) != a);
    assert!(differ);
    let mut seen = std::collections::BTreeSet::new();
    for seed in 0..200 {
        let p = FaultPlan::random(seed, 10_000, &[FaultKind::MocapCut, FaultKind::Reboot], 3);
        assert!((1..=4).contains(&p.faults.len()));
        for f in &p.faults {
            seen.insert(f.fault.kind());
            assert!(f.at >= SimTime::from_millis(1000) && f.at <= SimTime::from_millis(7000));
            assert!(f.at.as_nanos() <= p.faults.last().unwrap().at.as_nanos());
            if let Some(t) = f.fault.target() {
                assert!(["cf1", "cf2", "cf3"].contains(&t), "{t}");
            }
        }
    }
    assert_eq!(
        seen.into_iter().collect::<Vec<_>>(),
        vec![FaultKind::MocapCut, FaultKind::Reboot]
    );
    assert!(FaultPlan::random(1, 10_000, &[], 3).faults.is_empty());
    assert!(FaultPlan::random(1, 10_000, &[FaultKind::Reboot], 0)
        .faults
        .is_empty());
}

#[test]
fn a_cut_applies_to_its_vehicle_over_its_interval_only() {
    let mut inj = FaultInjector::new(1, names(3));
    inj.inject(spec("mocap-cut:cf2@1s+500ms")).unwrap();
    inj.inject(spec("mocap-cut@3s+1ms")).unwrap();
    let at = SimTime::from_millis;
    assert!(!inj.mocap_cut(at(999), 1));
    assert!(inj.mocap_cut(at(1000), 1));
    assert!(inj.mocap_cut(at(1499), 1));
    assert!(!inj.mocap_cut(at(1500), 1), "the end is exclusive");
    assert!(!inj.mocap_cut(at(1200), 0), "another vehicle");
    assert!((0..3).all(|v| inj.mocap_cut(at(3000), v)), "all");
    assert_eq!(
        inj.inject(spec("mocap-cut:cf9@1s+1s")),
        Err(FaultError::UnknownTarget {
            kind: FaultKind::MocapCut,
            target: "cf9".into()
        })
    );
    assert_eq!(inj.clear(), 2);
    assert!(!inj.mocap_cut(at(1200), 1));
}

#[test]
fn garbage_garbles_frames() {
    let mut inj = FaultInjector::new(1, names(1));
    inj.inject(spec("mocap-garbage@1s+1s,garbage=stale"))
        .unwrap();
    assert_eq!(
        inj.mocap_garbage(SimTime::from_millis(1500), 0),
        Some(Garbage::Stale)
    );
    assert_eq!(inj.mocap_garbage(SimTime::from_millis(2500), 0), None);
    let frame = MocapFrame {
        captured_at: SimTime::from_millis(3000),
        position_ned_m: Vec3::new(1.0, 2.0, -0.5),
        attitude: Quat::identity(),
        yaw_rad: 0.0,
    };
    let mut f = frame;
    Garbage::Nan.garble(&mut f, None);
    assert!(f.position_ned_m.x.is_nan() && f.position_ned_m.z.is_nan());
    let mut f = frame;
    Garbage::Stale.garble(&mut f, None);
    assert_eq!(f.captured_at, SimTime::from_millis(1000));
    let mut f = frame;
    Garbage::OutOfOrder.garble(&mut f, Some(SimTime::from_millis(2990)));
    assert!(f.captured_at < SimTime::from_millis(2990));
    let mut f = frame;
    Garbage::WrongName.garble(&mut f, None);
    assert_eq!(f, frame);
    assert_ne!(wrong_name("cf1"), "cf1");
    assert_eq!(duplicate_of(&frame).position_ned_m.x, 2.0);
}

#[test]
fn bernoulli_loss_has_its_rate_and_is_deterministic() {
    let run = |seed| {
        let mut inj = FaultInjector::new(seed, names(2));
        inj.inject(spec("radio-loss:cf1@0s+100s,direction=uplink,p=0.3"))
            .unwrap();
        (0..10_000u64)
            .map(|i| inj.drop_packet(SimTime(i * MS), 0, LossDirection::Uplink))
            .collect::<Vec<_>>()
    };
    let a = run(5);
    assert_eq!(a, run(5));
    assert_ne!(a, run(6));
    let rate = a.iter().filter(|l| **l).count() as f64 / a.len() as f64;
    assert!((rate - 0.3).abs() < 0.02, "{rate}");
    let mut inj = FaultInjector::new(5, names(2));
    inj.inject(spec("radio-loss:cf1@0s+100s,direction=uplink,p=1"))
        .unwrap();
    assert!(
        !inj.drop_packet(SimTime(MS), 1, LossDirection::Uplink),
        "other vehicle"
    );
    assert!(
        !inj.drop_packet(SimTime(MS), 0, LossDirection::Downlink),
        "other direction"
    );
    assert!(inj.drop_packet(SimTime(MS), 0, LossDirection::Uplink));
}

#[test]
fn an_ack_fault_loses_downlink_packets_too() {
    let mut inj = FaultInjector::new(5, names(1));
    inj.inject(spec("radio-loss@0s+1s,direction=ack,p=1"))
        .unwrap();
    assert!(inj.drop_packet(SimTime(MS), 0, LossDirection::Ack));
    assert!(inj.drop_packet(SimTime(MS), 0, LossDirection::Downlink));
    assert!(!inj.drop_packet(SimTime(MS), 0, LossDirection::Uplink));
}

#[test]
fn gilbert_elliott_loss_comes_in_bursts() {
    let mut inj = FaultInjector::new(9, names(1));
    inj.inject(spec("radio-loss@0s+1000s,direction=uplink,ge=0.05/0.2"))
        .unwrap();
    let lost: Vec<bool> = (0..20_000u64)
        .map(|i| inj.drop_packet(SimTime(i * MS), 0, LossDirection::Uplink))
        .collect();
    let n = lost.iter().filter(|l| **l).count() as f64;
    // Stationary P(bad) = 0.05 / 0.25 = 0.2; mean burst 1 / 0.2 = 5.
    assert!((n / lost.len() as f64 - 0.2).abs() < 0.03, "{n}");
    let bursts = lost.windows(2).filter(|w| !w[0] && w[1]).count() as f64;
    assert!((n / bursts - 5.0).abs() < 1.0, "mean burst {}", n / bursts);
}

#[test]
fn usb_faults_unplug_wins_and_ends() {
    let mut inj = FaultInjector::new(1, names(1));
    inj.inject(spec("usb-error@1s+2s,error=timeout")).unwrap();
    inj.inject(spec("dongle-unplug@2s+500ms")).unwrap();
    let at = SimTime::from_millis;
    assert_eq!(inj.usb(at(500)), None);
    assert_eq!(
        inj.usb(at(1500)),
        Some(UsbFault::Error(UsbErrorKind::Timeout))
    );
    assert_eq!(inj.usb(at(2200)), Some(UsbFault::Unplugged));
    assert_eq!(
        inj.usb(at(2600)),
        Some(UsbFault::Error(UsbErrorKind::Timeout))
    );
    assert_eq!(inj.usb(at(3000)), None, "plugged back, no error");
}

#[test]
fn battery_sags_add_up_per_vehicle() {
    let mut inj = FaultInjector::new(1, names(2));
    inj.inject(spec("battery-sag@1s+2s,drop_v=0.5")).unwrap();
    inj.inject(spec("battery-sag:cf2@1s+1s,drop_v=0.25"))
        .unwrap();
    let at = SimTime::from_millis;
    assert_eq!(inj.battery_sag_v(at(1500), 0), 0.5);
    assert_eq!(inj.battery_sag_v(at(1500), 1), 0.75);
    assert_eq!(inj.battery_sag_v(at(2500), 1), 0.5);
    assert_eq!(inj.battery_sag_v(at(3000), 1), 0.0);
}

#[test]
fn due_faults_come_once_in_time_order_and_ended_ones_are_dropped() {
    let mut inj = FaultInjector::new(1, names(2));
    inj.inject(spec("reboot:cf2@2s")).unwrap();
    inj.inject(spec("mocap-cut@1s+3s")).unwrap();
    inj.inject(spec("client-vanish@2s")).unwrap();
    assert_eq!(inj.poll_due(SimTime::from_millis(500)), None);
    let at = SimTime::from_millis(2000);
    let got: Vec<FaultKind> = std::iter::from_fn(|| inj.poll_due(at))
        .map(|(_, f)| f.fault.kind())
        .collect();
    assert_eq!(
        got,
        vec![
            FaultKind::MocapCut,
            FaultKind::Reboot,
            FaultKind::ClientVanish
        ]
    );
    assert_eq!(inj.list(at).len(), 1, "the one-shots are done");
    assert!(inj.list(at)[0].active);
    assert_eq!(inj.poll_due(SimTime::from_millis(4000)), None);
    assert!(inj.is_empty());
}

#[test]
fn the_injector_is_bounded() {
    let mut inj = FaultInjector::new(1, names(1));
    for _ in 0..MAX_FAULTS {
        inj.inject(spec("mocap-cut@1s+1s")).unwrap();
    }
    assert_eq!(
        inj.inject(spec("mocap-cut@1s+1s")),
        Err(FaultError::TooMany { max: MAX_FAULTS })
    );
}
