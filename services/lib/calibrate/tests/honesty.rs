//! Are the reported σ honest? Over many seeds, the normalised errors (estimate − truth)/σ of
//! every parameter must have an RMS between 0.7 and 1.3. `cargo test -p tspose-calibrate
//! --test honesty -- --nocapture` prints the tables.

use tspose_calibrate::sim::{CALIBRATION_STREAM, default_rigid_truth};
use tspose_calibrate::{
    CAMERA_PARAMETERS, CameraOptions, InstrumentNoise, MOUNT_PARAMETERS, MountOptions, Report,
    RigidBodyScene, RotaryNoise, RotaryTableTruth, TableOrientation, Weighting, calibrate_camera,
    calibrate_mount, simulate_rigid_body, simulate_rotary_table,
};
use tspose_model::{Calibration, CameraMount};

const DEFAULT_SEEDS: u64 = 100;

/// `HONESTY_SEEDS=200` for a closer look.
fn seeds() -> u64 {
    std::env::var("HONESTY_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(DEFAULT_SEEDS)
}

struct Tally {
    names: Vec<&'static str>,
    sum_z: Vec<f64>,
    sum_z2: Vec<f64>,
    sum_s2: f64,
    outside_3sigma: Vec<usize>,
    runs: usize,
}

impl Tally {
    fn new(names: &[&'static str]) -> Self {
        Self {
            names: names.to_vec(),
            sum_z: vec![0.0; names.len()],
            sum_z2: vec![0.0; names.len()],
            sum_s2: 0.0,
            outside_3sigma: vec![0; names.len()],
            runs: 0,
        }
    }

    fn add(&mut self, report: &Report, truth: &[f64]) {
        for (k, name) in self.names.iter().enumerate() {
            let e = report.parameter(name).unwrap();
            let z = (e.value - truth[k]) / e.sigma;
            self.sum_z[k] += z;
            self.sum_z2[k] += z * z;
            if z.abs() > 3.0 {
                self.outside_3sigma[k] += 1;
            }
        }
        self.sum_s2 += report.sigma0 * report.sigma0;
        self.runs += 1;
    }

    fn rms(&self) -> Vec<f64> {
        self.sum_z2
            .iter()
            .map(|s| (s / self.runs as f64).sqrt())
            .collect()
    }

    fn print(&self, title: &str) {
        let n = self.runs as f64;
        println!(
            "{title} ({} seeds, mean s² {:.4}): normalised error z = (estimate − truth)/σ",
            self.runs,
            self.sum_s2 / n
        );
        for (k, name) in self.names.iter().enumerate() {
            println!(
                "  {name:<18} RMS {:6.3}   mean {:+6.3}   beyond 3σ: {}",
                self.rms()[k],
                self.sum_z[k] / n,
                self.outside_3sigma[k]
            );
        }
    }

    fn assert_honest(&self) {
        for (name, rms) in self.names.iter().zip(self.rms()) {
            assert!((0.7..=1.3).contains(&rms), "{name}: normalised-error RMS {rms}");
        }
    }
}

#[test]
fn level_one_sigma_is_honest() {
    let truth = RotaryTableTruth::default();
    let (c, s) = (&truth.camera, &truth.setup);
    let values = [
        s.beam_r.x,
        s.beam_r.y,
        s.beam_r.z,
        s.table.theta_x_deg,
        s.table.theta_y_deg,
        s.table.theta_z_deg,
        c.ax_px,
        c.ay_px,
        c.u0_px,
        c.v0_px,
        c.k1,
        c.k2,
    ];
    let mut tally = Tally::new(&CAMERA_PARAMETERS);
    let mut rms_px = 0.0;
    for seed in 0..seeds() {
        let rows = simulate_rotary_table(&truth, &RotaryNoise::default(), 1000 + seed);
        let (_, report) = calibrate_camera(
            &rows,
            &Calibration::ideal(),
            TableOrientation::upright(),
            &CameraOptions::default(),
        )
        .unwrap();
        assert!(report.converged);
        rms_px += report.rms_px.unwrap() / seeds() as f64;
        assert_eq!(report.pixel_sigma_px, Some(report.sigma0));
        tally.add(&report, &values);
    }
    tally.print("level I");
    println!("  mean rms_px {rms_px:.4}");
    tally.assert_honest();
}

fn level_two(weighting: Weighting) -> Tally {
    let truth = default_rigid_truth();
    let (m, p) = (truth.mount(), truth.reference_point().unwrap());
    let values = [m.theta_x_deg, m.theta_y_deg, m.theta_z_deg, p.x_m, p.y_m, p.z_m];
    let start = Calibration::paper().with_mount(CameraMount::ideal()).unwrap();
    let mut tally = Tally::new(&MOUNT_PARAMETERS);
    let options = MountOptions {
        weighting,
        ..MountOptions::default()
    };
    for seed in 0..seeds() {
        let rows = simulate_rigid_body(
            &truth,
            &RigidBodyScene::default(),
            &InstrumentNoise::paper(),
            125,
            2000 + seed,
            CALIBRATION_STREAM,
        )
        .unwrap();
        let (_, report) = calibrate_mount(&rows, &start, &options).unwrap();
        assert!(report.converged);
        tally.add(&report, &values);
    }
    tally
}

#[test]
fn level_two_sigma_is_honest() {
    let tally = level_two(Weighting::InstrumentNoise(InstrumentNoise::paper()));
    tally.print("level II, instrument-noise weighting");
    tally.assert_honest();
}

/// The default: variance components estimated from the residuals (tests/vce.rs for noise
/// levels other than the assumed one).
#[test]
fn level_two_estimated_noise_sigma_is_honest() {
    let tally = level_two(Weighting::Estimated(InstrumentNoise::paper()));
    tally.print("level II, estimated instrument noise");
    tally.assert_honest();
}

/// Why level II weights by the instrument noise: plain eq 25 gets σ wrong both ways.
#[test]
fn level_two_unit_weights_are_not_honest() {
    let tally = level_two(Weighting::Unit);
    tally.print("level II, unit weights (plain eq 25)");
    let rms = tally.rms();
    assert!(rms[0] > 1.3 && rms[1] > 1.3, "θx, θy: σ too small {rms:?}");
    assert!(rms[3..].iter().all(|r| *r < 0.7), "ˢp_r: σ too large {rms:?}");
}
