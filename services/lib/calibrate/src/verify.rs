//! Section 5.4: the reference prism predicted by the 6-DOF pose (eq 15 with ˢp_r) against
//! the station's measurement of it, per pose; with the ablation of levels II and I+II.

use crate::CalibrateError;
use crate::data::RigidRow;
use nalgebra::Vector3;
use std::io::Write;
use tspose_model::{Calibration, CameraIntrinsics, CameraMount, solve_pose};

#[derive(Debug, Clone, PartialEq)]
pub struct Verification {
    /// Per row, |predicted − measured| reference point.
    pub deviations_mm: Vec<f64>,
    pub mean_mm: f64,
    pub ablation: Option<Ablation>,
}

/// The same rows and ˢp_r with the ideal mount (no level II) and with the ideal camera and
/// mount (no level I or II).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ablation {
    pub mean_mm_ideal_mount: f64,
    pub mean_mm_ideal_all: f64,
}

/// |R_TS·ˢp_r + t − ᵀp_r| per row (eq 15), the pose solved with every validity rule on.
pub fn reference_deviations_mm(
    rows: &[RigidRow],
    calibration: &Calibration,
    p_r: &Vector3<f64>,
) -> Result<Vec<f64>, CalibrateError> {
    rows.iter()
        .enumerate()
        .map(|(index, row)| {
            let pose = solve_pose(&row.observation, calibration).map_err(|e| CalibrateError::Row {
                index,
                problem: e.to_string(),
            })?;
            Ok((pose.transform_point(p_r) - row.reference.position_m()).norm() * 1e3)
        })
        .collect()
}

fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

/// Verifies `calibration` (which must hold ˢp_r) on the rows.
pub fn verify(
    rows: &[RigidRow],
    calibration: &Calibration,
    ablation: bool,
) -> Result<Verification, CalibrateError> {
    if rows.is_empty() {
        return Err(CalibrateError::TooFewRows {
            used: 0,
            parameters: 0,
        });
    }
    let p_r = calibration
        .reference_point()
        .ok_or(CalibrateError::NoReferencePoint)?
        .vector();
    let deviations_mm = reference_deviations_mm(rows, calibration, &p_r)?;
    let ablation = if ablation {
        let ideal_mount = calibration.with_mount(CameraMount::ideal())?;
        let ideal_all = ideal_mount.with_camera(CameraIntrinsics::ideal())?;
        Some(Ablation {
            mean_mm_ideal_mount: mean(&reference_deviations_mm(rows, &ideal_mount, &p_r)?),
            mean_mm_ideal_all: mean(&reference_deviations_mm(rows, &ideal_all, &p_r)?),
        })
    } else {
        None
    };
    Ok(Verification {
        mean_mm: mean(&deviations_mm),
        deviations_mm,
        ablation,
    })
}

/// The CSV of `tspose calibrate verify`: `index,deviation_mm` rows, then `mean_mm,…` (and the
/// ablation means).
pub fn write_verification(v: &Verification, mut out: impl Write) -> std::io::Result<()> {
    writeln!(out, "index,deviation_mm")?;
    for (i, d) in v.deviations_mm.iter().enumerate() {
        writeln!(out, "{i},{d:.4}")?;
    }
    writeln!(out, "mean_mm,{:.4}", v.mean_mm)?;
    if let Some(a) = &v.ablation {
        writeln!(out, "mean_mm_ideal_mount,{:.4}", a.mean_mm_ideal_mount)?;
        writeln!(out, "mean_mm_ideal_all,{:.4}", a.mean_mm_ideal_all)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mount::InstrumentNoise;
    use crate::sim::{RigidBodyScene, VERIFICATION_STREAM, default_rigid_truth, simulate_rigid_body};

    #[test]
    fn noise_free_truth_has_no_deviation_and_ablation_is_centimetric() {
        let zero = InstrumentNoise {
            station_angle_arcsec: 0.0,
            distance_mm: 0.0,
            distance_ppm: 0.0,
            tilt_deg: 0.0,
            spot_px: 0.0,
        };
        let truth = default_rigid_truth();
        let rows = simulate_rigid_body(
            &truth,
            &RigidBodyScene::default(),
            &zero,
            10,
            1,
            VERIFICATION_STREAM,
        )
        .unwrap();
        let v = verify(&rows, &truth, true).unwrap();
        assert!(v.mean_mm < 1e-6, "{v:?}");
        let a = v.ablation.unwrap();
        // Table 3's mount is ~0.4° off the ideal one: ~1 cm at 1.6 m.
        assert!((5.0..20.0).contains(&a.mean_mm_ideal_mount), "{a:?}");
        let mut csv = Vec::new();
        write_verification(&v, &mut csv).unwrap();
        let text = String::from_utf8(csv).unwrap();
        assert!(text.starts_with("index,deviation_mm\n0,0.0000\n"), "{text}");
        assert_eq!(text.lines().count(), 1 + 10 + 3);
        assert!(text.contains("\nmean_mm_ideal_all,"));
    }

    #[test]
    fn needs_the_reference_point() {
        let truth = default_rigid_truth();
        let rows = simulate_rigid_body(
            &truth,
            &RigidBodyScene::default(),
            &InstrumentNoise::paper(),
            3,
            1,
            VERIFICATION_STREAM,
        )
        .unwrap();
        let e = verify(&rows, &Calibration::paper(), false).unwrap_err();
        assert!(matches!(e, CalibrateError::NoReferencePoint));
    }
}
