//! `solve_pose` throughput: median nanoseconds per pose over batches of varied observations.
//! Run: `cargo bench -p tspose-benches --bench solve_pose`.

use std::hint::black_box;
use tspose_benches::{machine_description, time_per_item};
use tspose_model::nalgebra::Vector3;
use tspose_model::{Calibration, Pose, RawObservation, observe, solve_pose};

fn observations(cal: &Calibration, n: usize) -> Vec<RawObservation> {
    (0..n)
        .filter_map(|i| {
            let f = i as f64 / n as f64;
            let pose = Pose {
                position_m: Vector3::new(20.0 + 80.0 * f, 5.0 * (7.0 * f).sin(), 0.2),
                roll_rad: (8.0 * (13.0 * f).sin()).to_radians(),
                pitch_rad: (3.0 * (11.0 * f).cos()).to_radians(),
                yaw_rad: (5.0 * (17.0 * f).sin()).to_radians(),
            };
            let mut pose = pose;
            // Point the sensor at the station so the spot lands on the image.
            pose.yaw_rad += pose.position_m.y.atan2(pose.position_m.x);
            observe(&pose, cal).ok()
        })
        .collect()
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        println!("solve_pose: bench");
        return;
    }
    let quick = std::env::args().any(|a| a == "--quick");
    let mut rows = Vec::new();
    for (name, cal) in [("ideal", Calibration::ideal()), ("paper", Calibration::paper())] {
        let obs = observations(&cal, 4096);
        assert!(obs.len() > 4000, "benchmark poses must be observable");
        let t = time_per_item(if quick { 20 } else { 200 }, obs.len(), || {
            for o in &obs {
                let _ = black_box(solve_pose(black_box(o), &cal));
            }
        });
        rows.push((name, t));
    }
    println!("solve_pose on {}", machine_description());
    println!(
        "{:<12} {:>12} {:>12} {:>12} {:>8}",
        "calibration", "median ns", "p10 ns", "p90 ns", "batches"
    );
    for (name, t) in &rows {
        println!(
            "{name:<12} {:>12.1} {:>12.1} {:>12.1} {:>8}",
            t.median_ns, t.p10_ns, t.p90_ns, t.batches
        );
    }
    let json = serde_json::json!({
        "machine": machine_description(),
        "solve_pose": rows.iter().map(|(n, t)| (n.to_string(), serde_json::json!({
            "median_ns_per_pose": t.median_ns, "p10_ns": t.p10_ns, "p90_ns": t.p90_ns, "batches": t.batches,
        }))).collect::<serde_json::Map<_, _>>(),
    });
    let path = tspose_benches::results_path!("solve_pose");
    match std::fs::write(&path, serde_json::to_string_pretty(&json).unwrap_or_default()) {
        Ok(()) => println!("results: {}", path.display()),
        Err(e) => eprintln!("cannot write {}: {e}", path.display()),
    }
}
