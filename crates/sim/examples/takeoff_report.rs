//! Takeoff, hover and landing through the stock emulation's high-level commander
//! (`sim::crazyflie::takeoff`) on the thesis profile and on `cf2-realistic` (ground effect at
//! lift-off and touchdown, the seeded motor spread), over several seeds: the table of
//! `docs/sim.md`, "Takeoff and landing".
//!
//!     cargo run -p sim --example takeoff_report -- [HEIGHT_M] [SEEDS] [LAND_S]
//!
//! HEIGHT_M defaults to 0.5 (`crazyctl takeoff`'s), SEEDS to 1,2,3,4,5,6,7,8, LAND_S (the
//! landing's duration) to 2.

use sim::crazyflie::takeoff::{takeoff_hover_land, TakeoffExperiment};
use sim::params::{CF2_REALISTIC, THESIS_240MAH};
use sim::WorldConfig;

fn opt(v: Option<f64>) -> String {
    v.map_or("—".to_owned(), |s| format!("{s:.2}"))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let height: f32 = args.next().map_or(Ok(0.5), |a| a.parse())?;
    let seeds: Vec<u64> = match args.next() {
        Some(s) => s.split(',').map(str::parse).collect::<Result<_, _>>()?,
        None => (1..=8).collect(),
    };
    let land_s: f32 = args.next().map_or(Ok(2.0), |a| a.parse())?;
    println!(
        "takeoff to {height} m over 2 s, landing at 6 s over {land_s} s (heights of the centre of mass)"
    );
    println!("| profile | seed | lift-off (s) | contacts in flight | peak (m) | overshoot (cm) | within ±5 cm (s) | hover error at 6 s (cm) | touchdown (s after land) | touchdown speed (m/s) | motors off (s after land) | height then (cm) | rebound (cm) | on the floor at the end |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for profile in [THESIS_240MAH, CF2_REALISTIC] {
        for &seed in &seeds {
            let mut e = TakeoffExperiment::new(WorldConfig {
                profile,
                seed,
                ..WorldConfig::default()
            });
            e.height_m = height;
            e.land_s = land_s;
            e.end_s = e.land_at_s + f64::from(land_s) + 2.0;
            let r = takeoff_hover_land(&e)?;
            println!(
                "| {} | {seed} | {} | {} | {:.3} | {:.1} | {} | {:.1} | {} | {:.3} | {} | {:.1} | {:.1} | {} |",
                profile.name,
                opt(r.lift_off_s),
                r.contacts_in_flight,
                r.peak_height_m,
                r.overshoot_m * 100.0,
                opt(r.within_5cm_s),
                r.hover_error_m * 100.0,
                opt(r.touchdown_s),
                r.touchdown_speed_m_s,
                opt(r.motors_off_s),
                r.height_at_motors_off_m * 100.0,
                r.rebound_height_m * 100.0,
                r.grounded_at_end,
            );
        }
    }
    Ok(())
}
