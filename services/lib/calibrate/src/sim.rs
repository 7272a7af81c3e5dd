//! Simulated calibration data (deterministic per seed, ChaCha8): the section 5.2 rotary-table
//! scan and the section 5.3 rigid bar.

use crate::camera::{RotaryTableSetup, TableOrientation, table_rotation};
use crate::data::{RigidRow, RotaryRow};
use crate::mount::InstrumentNoise;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use tspose_model::{
    Calibration, CameraChecks, CameraIntrinsics, PixelPoint, Pose, ReferencePoint, StationMeasurement,
    TiltReading, observe,
};

const ALL_CHECKS: CameraChecks = CameraChecks {
    field_of_view: true,
    image_bounds: true,
};

/// Seconds of arc in a radian.
const ARCSEC_PER_RAD: f64 = 180.0 * 3600.0 / std::f64::consts::PI;

/// The ψ values of the section 5.2 scan: −7°…7° in 1° steps (along u).
pub const SCAN_PSI_DEG: std::ops::RangeInclusive<i32> = -7..=7;
/// The φ values: −6°…6° in 1° steps (along v).
pub const SCAN_PHI_DEG: std::ops::RangeInclusive<i32> = -6..=6;

/// What a level-I simulation needs: the camera and the table set-up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RotaryTableTruth {
    pub camera: CameraIntrinsics,
    pub setup: RotaryTableSetup,
}

impl RotaryTableTruth {
    /// The default set-up: camera a few tenths of a degree off upright, beam aimed to hit
    /// about (+8, +3) px from the principal point at ψ = φ = 0.
    pub fn default_setup() -> RotaryTableSetup {
        RotaryTableSetup {
            table: TableOrientation {
                theta_x_deg: 0.35,
                theta_y_deg: -0.25,
                theta_z_deg: -90.3,
            },
            beam_r: Vector3::new(0.0037, 0.0078, 1.0).normalize(),
        }
    }
}

impl Default for RotaryTableTruth {
    /// Table 2's mean camera with [`Self::default_setup`].
    fn default() -> Self {
        Self {
            camera: CameraIntrinsics::paper(),
            setup: Self::default_setup(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RotaryNoise {
    /// Spot-centre noise per image axis.
    pub spot_px: f64,
    /// Positioning error of each table axis (σ).
    pub table_arcsec: f64,
}

impl Default for RotaryNoise {
    /// 0.17 px per axis (≈ 0.24 px of 2-D RMS with the table) and the table's 3″.
    fn default() -> Self {
        Self {
            spot_px: 0.17,
            table_arcsec: 3.0,
        }
    }
}

fn gaussian(rng: &mut ChaCha8Rng, sigma: f64) -> f64 {
    let z: f64 = rng.sample(StandardNormal);
    sigma * z
}

/// The 15 × 13 scan (ψ outer, φ inner): each row holds the commanded angles and the spot of
/// the table's actual position (commanded + table error), plus spot noise. Positions whose
/// spot would leave the image are left out.
pub fn simulate_rotary_table(truth: &RotaryTableTruth, noise: &RotaryNoise, seed: u64) -> Vec<RotaryRow> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let table_sigma_deg = noise.table_arcsec / 3600.0;
    let r_cr = truth.setup.table.rotation();
    let mut rows = Vec::new();
    for psi in SCAN_PSI_DEG {
        for phi in SCAN_PHI_DEG {
            let (psi_deg, phi_deg) = (f64::from(psi), f64::from(phi));
            let actual_psi = psi_deg + gaussian(&mut rng, table_sigma_deg);
            let actual_phi = phi_deg + gaussian(&mut rng, table_sigma_deg);
            let du = gaussian(&mut rng, noise.spot_px);
            let dv = gaussian(&mut rng, noise.spot_px);
            let beam_c = r_cr * table_rotation(actual_psi, actual_phi) * truth.setup.beam_r; // eq 13
            if let Ok(p) = truth.camera.project(&beam_c, ALL_CHECKS) {
                rows.push(RotaryRow {
                    psi_deg,
                    phi_deg,
                    spot: PixelPoint {
                        u_px: p.u_px + du,
                        v_px: p.v_px + dv,
                    },
                });
            }
        }
    }
    rows
}

/// Where the rigid bar is put (section 5.3): distance, tilt, height limits, spot margin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidBodyScene {
    pub min_distance_m: f64,
    pub max_distance_m: f64,
    /// Roll uniform in ±this.
    pub roll_deg: f64,
    /// Pitch uniform in ±this.
    pub pitch_deg: f64,
    /// |height of the sensor prism over the station's axis| at most this.
    pub max_height_m: f64,
    /// The spot is drawn uniformly over the image less this fraction at each border.
    pub spot_margin_fraction: f64,
}

impl Default for RigidBodyScene {
    fn default() -> Self {
        Self {
            min_distance_m: 8.0,
            max_distance_m: 40.0,
            roll_deg: 8.0,
            pitch_deg: 4.0,
            max_height_m: 2.0,
            spot_margin_fraction: 0.05,
        }
    }
}

/// The default level-II truth: tables 2 and 3 means and a 1.6 m bar along −Y_S.
pub fn default_rigid_truth() -> Calibration {
    Calibration::paper()
        .with_reference_point(Some(default_reference_point()))
        .unwrap_or_else(|e| unreachable!("the paper's values are valid: {e}"))
}

pub fn default_reference_point() -> ReferencePoint {
    ReferencePoint {
        x_m: 0.021,
        y_m: -1.598,
        z_m: 0.043,
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("the truth has no [reference_point] (ˢp_r)")]
    NoReferencePoint,
    #[error("no valid pose found in {attempts} attempts: check the truth and the scene")]
    NoValidPose { attempts: usize },
}

/// Random stream of the calibration poses and of the verification poses of one seed.
pub const CALIBRATION_STREAM: u64 = 0;
pub const VERIFICATION_STREAM: u64 = 1;

fn noisy_station(rng: &mut ChaCha8Rng, m: StationMeasurement, noise: &InstrumentNoise) -> StationMeasurement {
    StationMeasurement {
        hz_rad: m.hz_rad + gaussian(rng, noise.angle_sigma_rad()),
        zenith_rad: m.zenith_rad + gaussian(rng, noise.angle_sigma_rad()),
        slope_distance_m: m.slope_distance_m + gaussian(rng, noise.distance_sigma_m(m.slope_distance_m)),
    }
}

/// `poses` poses of the bar: yaw anywhere, roll and pitch uniform in the scene's ranges, the
/// spot uniform over the image (so the yaw is within the field of view), the distance uniform;
/// both prisms measured by the same station (independent errors), noisy tilt and spot.
/// `stream` separates calibration ([`CALIBRATION_STREAM`]) from verification poses.
pub fn simulate_rigid_body(
    truth: &Calibration,
    scene: &RigidBodyScene,
    noise: &InstrumentNoise,
    poses: usize,
    seed: u64,
    stream: u64,
) -> Result<Vec<RigidRow>, SimError> {
    let p_r = truth
        .reference_point()
        .ok_or(SimError::NoReferencePoint)?
        .vector();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    let camera = truth.camera();
    let (w, h) = (f64::from(camera.width_px), f64::from(camera.height_px));
    let m = scene.spot_margin_fraction;
    let max_attempts = 1000 * poses.max(1);
    let mut rows = Vec::with_capacity(poses);
    let mut attempts = 0;
    while rows.len() < poses {
        attempts += 1;
        if attempts > max_attempts {
            return Err(SimError::NoValidPose { attempts });
        }
        let roll = rng.random_range(-scene.roll_deg..=scene.roll_deg).to_radians();
        let pitch = rng.random_range(-scene.pitch_deg..=scene.pitch_deg).to_radians();
        let yaw = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
        let spot = PixelPoint {
            u_px: rng.random_range(m * (w - 1.0)..=(1.0 - m) * (w - 1.0)),
            v_px: rng.random_range(m * (h - 1.0)..=(1.0 - m) * (h - 1.0)),
        };
        let distance = rng.random_range(scene.min_distance_m..=scene.max_distance_m);
        let Ok(beam_c) = camera.unproject(spot, ALL_CHECKS) else {
            continue;
        };
        let mut pose = Pose {
            position_m: Vector3::zeros(),
            roll_rad: roll,
            pitch_rad: pitch,
            yaw_rad: yaw,
        };
        let tv = pose.rotation() * (truth.r_sc() * beam_c); // eq 7
        pose.position_m = distance * tv;
        if pose.position_m.z.abs() > scene.max_height_m {
            continue;
        }
        let Ok(obs) = observe(&pose, truth) else {
            continue;
        };
        let reference = StationMeasurement::from_position_m(&pose.transform_point(&p_r)); // eq 15
        let mut row = RigidRow {
            observation: obs,
            reference,
        };
        row.observation.station = noisy_station(&mut rng, obs.station, noise);
        row.reference = noisy_station(&mut rng, reference, noise);
        row.observation.tilt = TiltReading {
            eta_rad: obs.tilt.eta_rad + gaussian(&mut rng, noise.tilt_sigma_rad()),
            theta_rad: obs.tilt.theta_rad + gaussian(&mut rng, noise.tilt_sigma_rad()),
        };
        row.observation.spot = PixelPoint {
            u_px: obs.spot.u_px + gaussian(&mut rng, noise.spot_px),
            v_px: obs.spot.v_px + gaussian(&mut rng, noise.spot_px),
        };
        rows.push(row);
    }
    Ok(rows)
}

/// The seconds of arc of an angle in radians (for logs).
pub fn arcsec(angle_rad: f64) -> f64 {
    angle_rad * ARCSEC_PER_RAD
}

#[cfg(test)]
mod tests {
    use super::*;
    use tspose_model::solve_pose;

    #[test]
    fn rotary_scan_is_the_full_grid_inside_the_image() {
        let truth = RotaryTableTruth::default();
        let rows = simulate_rotary_table(&truth, &RotaryNoise::default(), 7);
        assert_eq!(rows.len(), 15 * 13);
        assert_eq!((rows[0].psi_deg, rows[0].phi_deg), (-7.0, -6.0));
        assert_eq!((rows[1].psi_deg, rows[1].phi_deg), (-7.0, -5.0));
        let c = &truth.camera;
        let (mut min_u, mut max_u, mut min_v, mut max_v) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for r in &rows {
            assert!(c.contains(r.spot), "{r:?}");
            min_u = min_u.min(r.spot.u_px);
            max_u = max_u.max(r.spot.u_px);
            min_v = min_v.min(r.spot.v_px);
            max_v = max_v.max(r.spot.v_px);
        }
        // The scan covers nearly the whole sensor.
        assert!(min_u < 80.0 && max_u > 1200.0 && min_v < 30.0 && max_v > 990.0);
        let centre = rows
            .iter()
            .find(|r| r.psi_deg == 0.0 && r.phi_deg == 0.0)
            .unwrap();
        assert!((centre.spot.u_px - c.u0_px - 8.0).abs() < 2.0, "{centre:?}");
        assert!((centre.spot.v_px - c.v0_px - 3.0).abs() < 2.0, "{centre:?}");
        assert_eq!(rows, simulate_rotary_table(&truth, &RotaryNoise::default(), 7));
        assert_ne!(rows, simulate_rotary_table(&truth, &RotaryNoise::default(), 8));
    }

    #[test]
    fn rigid_poses_follow_the_scene() {
        let truth = default_rigid_truth();
        let scene = RigidBodyScene::default();
        let noise = InstrumentNoise::paper();
        let rows = simulate_rigid_body(&truth, &scene, &noise, 200, 3, CALIBRATION_STREAM).unwrap();
        assert_eq!(rows.len(), 200);
        let again = simulate_rigid_body(&truth, &scene, &noise, 200, 3, CALIBRATION_STREAM).unwrap();
        assert_eq!(rows, again);
        let verify = simulate_rigid_body(&truth, &scene, &noise, 10, 3, VERIFICATION_STREAM).unwrap();
        assert_ne!(verify[0], rows[0]);
        let (mut max_roll, mut max_pitch) = (0.0f64, 0.0f64);
        for r in &rows {
            let d = r.observation.station.slope_distance_m;
            assert!((7.99..=40.01).contains(&d), "{d}");
            let pose = solve_pose(&r.observation, &truth).unwrap();
            max_roll = max_roll.max(pose.roll_rad.abs().to_degrees());
            max_pitch = max_pitch.max(pose.pitch_rad.abs().to_degrees());
            assert!(pose.position_m.z.abs() <= 2.01);
            let bar = r.reference.position_m() - pose.position_m;
            assert!((bar.norm() - 1.6).abs() < 0.01, "{}", bar.norm());
            // ˢp_r in S is along −Y_S: horizontal and across the line of sight.
            assert!(bar.z.abs() < 0.3 && bar.normalize().dot(&pose.position_m.normalize()).abs() < 0.35);
        }
        assert!(max_roll > 7.5 && max_roll <= 8.05 && max_pitch > 3.7 && max_pitch <= 4.05);
        let none = Calibration::paper();
        assert!(matches!(
            simulate_rigid_body(&none, &scene, &noise, 1, 0, 0),
            Err(SimError::NoReferencePoint)
        ));
    }
}
