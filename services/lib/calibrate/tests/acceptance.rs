//! The acceptance figures of the calibration suite on simulated data (issue 6).
//! `cargo test -p tspose-calibrate --test acceptance -- --nocapture --test-threads 1` prints them.

use tspose_calibrate::sim::{CALIBRATION_STREAM, VERIFICATION_STREAM, default_rigid_truth};
use tspose_calibrate::verify::reference_deviations_mm;
use tspose_calibrate::{
    CAMERA_PARAMETERS, CameraOptions, InstrumentNoise, MOUNT_PARAMETERS, MountOptions, Report,
    RigidBodyScene, RotaryNoise, RotaryTableTruth, TableOrientation, calibrate_camera, calibrate_mount,
    simulate_rigid_body, simulate_rotary_table, verify,
};
use tspose_model::{Calibration, CameraMount};

fn print_and_check(title: &str, report: &Report, names: &[&str], truth: &[f64]) {
    println!(
        "{title}: {} used, {} rejected, {} iterations, s = {:.4}, fit {:.2} ms",
        report.n_used,
        report.n_rejected,
        report.iterations,
        report.sigma0,
        report.fit_time_s * 1e3
    );
    for (name, t) in names.iter().zip(truth) {
        let e = report.parameter(name).unwrap();
        let z = (e.value - t) / e.sigma;
        println!(
            "  {name:<18} {:>14.7} ± {:<11.3e} truth {:>14.7}  error/σ {z:+.2}",
            e.value, e.sigma, t
        );
        assert!(z.abs() < 3.0, "{name} beyond 3σ");
    }
}

fn camera_truth_values(truth: &RotaryTableTruth) -> [f64; 12] {
    let (c, s) = (&truth.camera, &truth.setup);
    [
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
    ]
}

fn level_one(seed: u64) -> (Calibration, Report) {
    let truth = RotaryTableTruth::default();
    let rows = simulate_rotary_table(&truth, &RotaryNoise::default(), seed);
    calibrate_camera(
        &rows,
        &Calibration::ideal(),
        TableOrientation::upright(),
        &CameraOptions::default(),
    )
    .unwrap()
}

#[test]
fn level_one_on_simulated_data() {
    let truth = RotaryTableTruth::default();
    let (_, report) = level_one(1);
    let rms = report.rms_px.unwrap();
    println!(
        "level I: rms_px {rms:.4} (expected ≈ √2·√(0.17² + (3″·a_x)²) = {:.4} less the fit's \
         share), rms_urad {:.1}",
        2f64.sqrt() * (0.17f64.powi(2) + (3.0 / 206_264.8 * truth.camera.ax_px).powi(2)).sqrt(),
        report.rms_urad.unwrap()
    );
    print_and_check(
        "level I",
        &report,
        &CAMERA_PARAMETERS,
        &camera_truth_values(&truth),
    );
    assert!((0.23..0.29).contains(&rms));
    assert!(report.parameter("ax_px").unwrap().sigma < 1.0);
    assert!(report.converged);
}

#[test]
fn level_two_on_125_simulated_poses() {
    let truth = default_rigid_truth();
    let rows = simulate_rigid_body(
        &truth,
        &RigidBodyScene::default(),
        &InstrumentNoise::paper(),
        125,
        1,
        CALIBRATION_STREAM,
    )
    .unwrap();
    let start = Calibration::paper().with_mount(CameraMount::ideal()).unwrap();
    let (_, report) = calibrate_mount(&rows, &start, &MountOptions::default()).unwrap();
    let (m, p) = (truth.mount(), truth.reference_point().unwrap());
    println!(
        "level II: rms_mm {:.4}, rms_urad {:.1}",
        report.rms_mm.unwrap(),
        report.rms_urad.unwrap()
    );
    print_and_check(
        "level II",
        &report,
        &MOUNT_PARAMETERS,
        &[m.theta_x_deg, m.theta_y_deg, m.theta_z_deg, p.x_m, p.y_m, p.z_m],
    );
    assert!(report.converged);
}

/// Level I from a rotary scan, level II with that camera, then section 5.4 on independent
/// poses: the calibrated model against the true one on the same data, and the ablation.
#[test]
fn verification_of_the_whole_chain() {
    let truth = default_rigid_truth();
    let noise = InstrumentNoise::paper();
    let scene = RigidBodyScene::default();
    let (level_one_cal, _) = level_one(77);
    let rows = simulate_rigid_body(&truth, &scene, &noise, 125, 77, CALIBRATION_STREAM).unwrap();
    let (cal, _) = calibrate_mount(&rows, &level_one_cal, &MountOptions::default()).unwrap();
    for poses in [10, 200] {
        let check = simulate_rigid_body(&truth, &scene, &noise, poses, 77, VERIFICATION_STREAM).unwrap();
        let v = verify(&check, &cal, true).unwrap();
        let p_r = truth.reference_point().unwrap().vector();
        let truth_dev = reference_deviations_mm(&check, &truth, &p_r).unwrap();
        let truth_mean = truth_dev.iter().sum::<f64>() / truth_dev.len() as f64;
        let a = v.ablation.unwrap();
        println!(
            "verify on {poses} poses: mean {:.3} mm calibrated, {truth_mean:.3} mm with the true \
             parameters (ratio {:.3}); ideal mount {:.2} mm, ideal camera and mount {:.2} mm",
            v.mean_mm,
            v.mean_mm / truth_mean,
            a.mean_mm_ideal_mount,
            a.mean_mm_ideal_all
        );
        assert!((v.mean_mm / truth_mean - 1.0).abs() < 0.2);
        assert!((6.0..16.0).contains(&a.mean_mm_ideal_mount));
    }
}
