//! Variance component estimation of level II against the truth (issue 15): for three true
//! noise levels, the mount-angle scatter, the honesty of σ and the estimated noise per group
//! of unweighted LS, the fixed default noise, VCE (the default) and the true noise.
//! `cargo test --release -p tspose-calibrate --test vce -- --ignored --nocapture`
//! (`VCE_SEEDS=100` for more sets).

use tspose_calibrate::sim::{CALIBRATION_STREAM, VERIFICATION_STREAM, default_rigid_truth};
use tspose_calibrate::{
    InstrumentNoise, MOUNT_PARAMETERS, MountOptions, NoiseGroup, RigidBodyScene, Weighting, calibrate_mount,
    simulate_rigid_body, verify,
};
use tspose_model::{Calibration, CameraMount};

fn seeds() -> u64 {
    std::env::var("VCE_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(40)
}

fn levels() -> [(&'static str, InstrumentNoise); 4] {
    [
        (
            "better: 0.5″, 0.3 mm + 1.5 ppm, 0.003°, 0.24 px",
            InstrumentNoise {
                station_angle_arcsec: 0.5,
                distance_mm: 0.3,
                distance_ppm: 1.5,
                tilt_deg: 0.003,
                spot_px: 0.24,
            },
        ),
        (
            "the defaults: 1″, 1 mm + 1.5 ppm, 0.005°, 0.17 px",
            InstrumentNoise::paper(),
        ),
        (
            "worse: 2″, 2 mm + 2 ppm, 0.01°, 0.3 px",
            InstrumentNoise {
                station_angle_arcsec: 2.0,
                distance_mm: 2.0,
                distance_ppm: 2.0,
                tilt_deg: 0.01,
                spot_px: 0.3,
            },
        ),
        (
            "mixed: 2″, 0.5 mm + 1 ppm, 0.002°, 0.17 px",
            InstrumentNoise {
                station_angle_arcsec: 2.0,
                distance_mm: 0.5,
                distance_ppm: 1.0,
                tilt_deg: 0.002,
                spot_px: 0.17,
            },
        ),
    ]
}

#[derive(Default)]
struct Method {
    sum_e2: [f64; 6],
    sum_z2: [f64; 6],
    /// Per set, estimated σ / true σ per group (VCE only).
    ratios: [Vec<f64>; 4],
    estimated: [Vec<f64>; 4],
    truth: [Vec<f64>; 4],
    held: [usize; 4],
    /// Per estimated group, Σ ((σ̂ − σ_true) / u(σ̂))² and its count.
    sum_sigma_z2: [f64; 4],
    n_sigma_z: [usize; 4],
    /// Sum over the sets of the mean reference-point deviation on 10 verification poses.
    sum_verify_mm: f64,
    runs: usize,
}

impl Method {
    fn scatter_deg(&self) -> [f64; 3] {
        std::array::from_fn(|k| (self.sum_e2[k] / self.runs as f64).sqrt())
    }
    fn ne_rms(&self) -> [f64; 6] {
        std::array::from_fn(|k| (self.sum_z2[k] / self.runs as f64).sqrt())
    }
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

#[test]
#[ignore = "report: ~minutes; run with --release --ignored --nocapture"]
fn variance_components_report() {
    let truth = default_rigid_truth();
    let (m, p) = (truth.mount(), truth.reference_point().unwrap());
    let values = [m.theta_x_deg, m.theta_y_deg, m.theta_z_deg, p.x_m, p.y_m, p.z_m];
    let start = Calibration::paper().with_mount(CameraMount::ideal()).unwrap();
    let mut failures = Vec::new();
    for (title, true_noise) in levels() {
        let methods = [
            ("unweighted", Weighting::Unit),
            (
                "fixed defaults",
                Weighting::InstrumentNoise(InstrumentNoise::paper()),
            ),
            ("VCE (default)", Weighting::Estimated(InstrumentNoise::paper())),
            ("true noise", Weighting::InstrumentNoise(true_noise)),
        ];
        let mut tallies: Vec<Method> = methods.iter().map(|_| Method::default()).collect();
        for seed in 0..seeds() {
            let rows = simulate_rigid_body(
                &truth,
                &RigidBodyScene::default(),
                &true_noise,
                125,
                3000 + seed,
                CALIBRATION_STREAM,
            )
            .unwrap();
            let check = simulate_rigid_body(
                &truth,
                &RigidBodyScene::default(),
                &true_noise,
                10,
                3000 + seed,
                VERIFICATION_STREAM,
            )
            .unwrap();
            for ((_, weighting), tally) in methods.iter().zip(tallies.iter_mut()) {
                let options = MountOptions {
                    weighting: *weighting,
                    ..MountOptions::default()
                };
                let (cal, report) = calibrate_mount(&rows, &start, &options).unwrap();
                tally.sum_verify_mm += verify(&check, &cal, false).unwrap().mean_mm;
                for (k, name) in MOUNT_PARAMETERS.iter().enumerate() {
                    let e = report.parameter(name).unwrap();
                    tally.sum_e2[k] += (e.value - values[k]).powi(2);
                    tally.sum_z2[k] += ((e.value - values[k]) / e.sigma).powi(2);
                }
                if let (Weighting::Estimated(_), Some(noise)) = (weighting, &report.noise) {
                    for (k, (g, group)) in noise.groups.iter().zip(NoiseGroup::ALL).enumerate() {
                        let t = true_noise.group_sigma(group, noise.median_distance_m);
                        tally.ratios[k].push(g.sigma / t);
                        tally.estimated[k].push(g.sigma);
                        tally.truth[k].push(t);
                        tally.held[k] += usize::from(!g.estimated);
                        if let Some(u) = g.sigma_uncertainty {
                            tally.sum_sigma_z2[k] += ((g.sigma - t) / u).powi(2);
                            tally.n_sigma_z[k] += 1;
                        }
                    }
                }
                tally.runs += 1;
            }
        }
        println!("\n=== true noise {title} ({} sets × 125 poses)", seeds());
        println!(
            "{:<16} {:>9} {:>9} {:>9}   NE-RMS θx θy θz ref_x ref_y ref_z   verify mean [mm]",
            "method", "θx [°]", "θy [°]", "θz [°]"
        );
        for ((name, _), t) in methods.iter().zip(&tallies) {
            let s = t.scatter_deg();
            let z = t.ne_rms();
            println!(
                "{name:<16} {:>9.4} {:>9.4} {:>9.4}   {}   {:.4}",
                s[0],
                s[1],
                s[2],
                z.iter().map(|v| format!("{v:.2}")).collect::<Vec<_>>().join(" "),
                t.sum_verify_mm / t.runs as f64
            );
        }
        let vce = &tallies[2];
        let vce_runs = vce.ratios[0].len();
        println!("VCE median estimated σ per group vs truth (at each set's median distance):");
        for (k, group) in NoiseGroup::ALL.iter().enumerate() {
            let ratio = median(&vce.ratios[k]);
            println!(
                "  {:<17} {:>8.4} vs {:>8.4} {:<6} ratio {ratio:.3}   NE-RMS of σ̂ {:.2}   held in {} sets",
                group.name(),
                median(&vce.estimated[k]),
                median(&vce.truth[k]),
                group.unit(),
                (vce.sum_sigma_z2[k] / vce.n_sigma_z[k] as f64).sqrt(),
                vce.held[k]
            );
            // A group held (not estimable) in most sets keeps its assumed σ: reported, not judged.
            if 2 * vce.held[k] < vce_runs && !(0.8..=1.2).contains(&ratio) {
                failures.push(format!("{title}: {} median ratio {ratio:.3}", group.name()));
            }
        }
        let (unit, truth_w) = (tallies[0].scatter_deg(), tallies[3].scatter_deg());
        for k in 0..3 {
            if truth_w[k] >= unit[k] {
                println!(
                    "note: {}: the true-noise weighting ({:.4}°) is not better than unweighted \
                     ({:.4}°) over these sets",
                    MOUNT_PARAMETERS[k], truth_w[k], unit[k]
                );
            }
        }
        for k in 0..3 {
            let s = vce.scatter_deg()[k];
            // "Never worse than unweighted" is judged where the true-noise weighting itself is
            // better than unweighted over these sets (else the sets' own scatter decides it).
            if s > 1.1 * truth_w[k] || (s > unit[k] && truth_w[k] < unit[k]) {
                failures.push(format!(
                    "{title}: {} scatter {s:.4} vs true-noise {:.4}, unweighted {:.4}",
                    MOUNT_PARAMETERS[k], truth_w[k], unit[k]
                ));
            }
        }
        for (k, z) in vce.ne_rms().iter().enumerate() {
            if !(0.75..=1.33).contains(z) {
                failures.push(format!("{title}: {} NE-RMS {z:.3}", MOUNT_PARAMETERS[k]));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "acceptance not met:\n{}",
        failures.join("\n")
    );
}
