//! The measurement model (section 3): raw observation ↔ 6-DOF pose.

use crate::calibration::Calibration;
use crate::camera::{CameraChecks, CameraError, PixelPoint};
use crate::domain::OutOfDomain;
use crate::inclinometer::{TiltError, TiltReading, pitch_roll_from_tilt, tilt_from_pitch_roll};
use crate::rotation::rotation_from_rpy;
use crate::station::StationMeasurement;
use nalgebra::{Matrix3, Vector3};

/// Below this horizontal length of a unit beam, yaw (eq 10) is undefined.
const MIN_HORIZONTAL_BEAM: f64 = 1e-9;

/// The pose of frame S in frame T: translation t and X-Y-Z fixed angles (eq 5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub position_m: Vector3<f64>,
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub yaw_rad: f64,
}

impl Pose {
    /// `R_TS` (eq 5).
    pub fn rotation(&self) -> Matrix3<f64> {
        rotation_from_rpy(self.roll_rad, self.pitch_rad, self.yaw_rad)
    }

    /// eq 15: a point given in frame S, expressed in frame T.
    pub fn transform_point(&self, p_s: &Vector3<f64>) -> Vector3<f64> {
        self.rotation() * p_s + self.position_m
    }
}

/// What the three instruments report for one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawObservation {
    pub station: StationMeasurement,
    pub tilt: TiltReading,
    pub spot: PixelPoint,
}

impl RawObservation {
    /// The station's and the inclinometer's domains ([`StationMeasurement::check_domain`],
    /// [`TiltReading::check_domain`]); the spot has its own per-pose rule (a pixel off the
    /// image is `beam_outside_fov`).
    pub fn check_domain(&self) -> Result<(), OutOfDomain> {
        self.station.check_domain()?;
        self.tilt.check_domain()
    }
}

/// Which validity rules the model applies. Everything is on for measurement; the
/// section 5.1 analysis switches off all but eq 6's own domain.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModelChecks {
    pub field_of_view: bool,
    pub image_bounds: bool,
    pub tilt_range: bool,
}

impl ModelChecks {
    pub const ALL: Self = Self {
        field_of_view: true,
        image_bounds: true,
        tilt_range: true,
    };
    pub const ANALYSIS: Self = Self {
        field_of_view: false,
        image_bounds: false,
        tilt_range: false,
    };

    fn camera(self) -> CameraChecks {
        CameraChecks {
            field_of_view: self.field_of_view,
            image_bounds: self.image_bounds,
        }
    }
}

/// Why an observation gives no pose.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum PoseError {
    #[error("beam_outside_fov: {0}")]
    BeamOutsideFov(CameraError),
    #[error("tilt_out_of_range: {0}")]
    TiltOutOfRange(TiltError),
    #[error("invalid_distance: slope distance {slope_distance_m} m is not positive")]
    InvalidDistance { slope_distance_m: f64 },
    #[error("no_convergence: {0}")]
    NoConvergence(CameraError),
    #[error("non_finite_input: {field} is not a finite number")]
    NonFiniteInput { field: &'static str },
    #[error("degenerate_geometry: the beam is vertical, yaw is undefined")]
    DegenerateGeometry,
}

impl PoseError {
    /// The short snake_case name written to CSV status columns and flags.
    pub fn short_name(&self) -> &'static str {
        match self {
            Self::BeamOutsideFov(_) => "beam_outside_fov",
            Self::TiltOutOfRange(_) => "tilt_out_of_range",
            Self::InvalidDistance { .. } => "invalid_distance",
            Self::NoConvergence(_) => "no_convergence",
            Self::NonFiniteInput { .. } => "non_finite_input",
            Self::DegenerateGeometry => "degenerate_geometry",
        }
    }
}

/// Why a pose cannot be observed.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ObserveError {
    #[error("beam_outside_fov: {0}")]
    BeamOutsideFov(CameraError),
    #[error("tilt_out_of_range: {0}")]
    TiltOutOfRange(TiltError),
    #[error("invalid_distance: the prism is at the station")]
    InvalidDistance,
    #[error("non_finite_input: {field} is not a finite number")]
    NonFiniteInput { field: &'static str },
}

impl ObserveError {
    pub fn short_name(&self) -> &'static str {
        match self {
            Self::BeamOutsideFov(_) => "beam_outside_fov",
            Self::TiltOutOfRange(_) => "tilt_out_of_range",
            Self::InvalidDistance => "invalid_distance",
            Self::NonFiniteInput { .. } => "non_finite_input",
        }
    }
}

/// A pose and what the model's own consistency check needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSolution {
    pub pose: Pose,
    /// p_z of eq 9: the beam's vertical component from camera and tilt.
    pub levelled_beam_z: f64,
    /// ᵀv_z: the beam's vertical component from the station.
    pub station_beam_z: f64,
}

impl PoseSolution {
    /// Beam elevation from camera and tilt minus that from the station: eq 8's third row,
    /// which the model does not use; large values betray a wrong spot or a bad tilt.
    pub fn beam_elevation_mismatch_rad(&self) -> f64 {
        self.levelled_beam_z.clamp(-1.0, 1.0).asin() - self.station_beam_z.clamp(-1.0, 1.0).asin()
    }
}

/// eqs 7–10 (appendix B): yaw from the levelled camera beam p and the station beam ᵀv.
pub fn yaw_from_beams(p: &Vector3<f64>, tv: &Vector3<f64>) -> Result<f64, PoseError> {
    if p.x.hypot(p.y) < MIN_HORIZONTAL_BEAM || tv.x.hypot(tv.y) < MIN_HORIZONTAL_BEAM {
        return Err(PoseError::DegenerateGeometry);
    }
    Ok((p.x * tv.y - p.y * tv.x).atan2(p.x * tv.x + p.y * tv.y)) // eq 10
}

/// eq 6 with the range and domain checks, returning β and sin γ (γ itself costs an asin).
fn tilt_to_pitch_sin_roll(tilt: TiltReading, range_rad: Option<f64>) -> Result<(f64, f64), PoseError> {
    let ratio = tilt.theta_rad.sin() / tilt.eta_rad.cos();
    let in_range = range_rad.is_none_or(|r| tilt.eta_rad.abs() <= r && tilt.theta_rad.abs() <= r);
    if in_range && tilt.eta_rad.abs() < std::f64::consts::FRAC_PI_2 && ratio.abs() <= 1.0 {
        return Ok((tilt.eta_rad, ratio));
    }
    // The slow path names the reason.
    match pitch_roll_from_tilt(tilt, range_rad) {
        Err(e) => Err(PoseError::TiltOutOfRange(e)),
        Ok((pitch, roll)) => Ok((pitch, roll.sin())),
    }
}

/// The pose from one raw observation with every validity rule on.
pub fn solve_pose(obs: &RawObservation, cal: &Calibration) -> Result<Pose, PoseError> {
    solve_pose_with(obs, cal, ModelChecks::ALL).map(|s| s.pose)
}

/// The pose from one raw observation under the given checks.
pub fn solve_pose_with(
    obs: &RawObservation,
    cal: &Calibration,
    checks: ModelChecks,
) -> Result<PoseSolution, PoseError> {
    let fields = [
        ("hz_rad", obs.station.hz_rad),
        ("zenith_rad", obs.station.zenith_rad),
        ("slope_distance_m", obs.station.slope_distance_m),
        ("eta_rad", obs.tilt.eta_rad),
        ("theta_rad", obs.tilt.theta_rad),
        ("u_px", obs.spot.u_px),
        ("v_px", obs.spot.v_px),
    ];
    if let Some((field, _)) = fields.iter().find(|(_, v)| !v.is_finite()) {
        return Err(PoseError::NonFiniteInput { field });
    }
    if !(obs.station.slope_distance_m > 0.0) {
        return Err(PoseError::InvalidDistance {
            slope_distance_m: obs.station.slope_distance_m,
        });
    }
    let t = obs.station.position_m();
    let range = checks.tilt_range.then(|| cal.tilt_range_rad());
    let (pitch, sin_roll) = tilt_to_pitch_sin_roll(obs.tilt, range)?; // eq 6
    let beam_c = cal
        .camera()
        .unproject(obs.spot, checks.camera())
        .map_err(|e| match e {
            CameraError::NoConvergence { .. } => PoseError::NoConvergence(e),
            _ => PoseError::BeamOutsideFov(e),
        })?;
    let (sb, cb) = pitch.sin_cos();
    let (sg, cg) = (sin_roll, (1.0 - sin_roll * sin_roll).sqrt());
    let levelling = Matrix3::new(cb, sb * sg, sb * cg, 0.0, cg, -sg, -sb, cb * sg, cb * cg); // Ry(β)·Rx(γ)
    let p = levelling * (cal.r_sc() * beam_c); // eq 9
    let tv = t / obs.station.slope_distance_m;
    let yaw = yaw_from_beams(&p, &tv)?; // eq 10
    Ok(PoseSolution {
        pose: Pose {
            position_m: t,
            roll_rad: sin_roll.asin(),
            pitch_rad: pitch,
            yaw_rad: yaw,
        },
        levelled_beam_z: p.z,
        station_beam_z: tv.z,
    })
}

/// The forward model with every validity rule on: what the instruments would report.
pub fn observe(pose: &Pose, cal: &Calibration) -> Result<RawObservation, ObserveError> {
    observe_with(pose, cal, ModelChecks::ALL)
}

/// The forward model under the given checks (noise-free).
pub fn observe_with(
    pose: &Pose,
    cal: &Calibration,
    checks: ModelChecks,
) -> Result<RawObservation, ObserveError> {
    let fields = [
        ("x_m", pose.position_m.x),
        ("y_m", pose.position_m.y),
        ("z_m", pose.position_m.z),
        ("roll_rad", pose.roll_rad),
        ("pitch_rad", pose.pitch_rad),
        ("yaw_rad", pose.yaw_rad),
    ];
    if let Some((field, _)) = fields.iter().find(|(_, v)| !v.is_finite()) {
        return Err(ObserveError::NonFiniteInput { field });
    }
    let d = pose.position_m.norm();
    if !(d > 0.0) {
        return Err(ObserveError::InvalidDistance);
    }
    let tilt = tilt_from_pitch_roll(pose.pitch_rad, pose.roll_rad);
    let range = checks.tilt_range.then(|| cal.tilt_range_rad());
    pitch_roll_from_tilt(tilt, range).map_err(ObserveError::TiltOutOfRange)?;
    let tv = pose.position_m / d;
    let beam_c = cal.r_sc().transpose() * (pose.rotation().transpose() * tv); // eq 7 inverted
    let spot = cal
        .camera()
        .project(&beam_c, checks.camera())
        .map_err(ObserveError::BeamOutsideFov)?;
    Ok(RawObservation {
        station: StationMeasurement::from_position_m(&pose.position_m),
        tilt,
        spot,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::{CameraMount, InclinometerConfig};
    use crate::camera::CameraIntrinsics;
    use crate::rotation::wrap_pi;
    use proptest::prelude::*;

    fn level_pose(yaw_deg: f64) -> Pose {
        Pose {
            position_m: Vector3::new(15.0, 0.0, 0.0),
            roll_rad: 0.0,
            pitch_rad: 0.0,
            yaw_rad: yaw_deg.to_radians(),
        }
    }

    #[test]
    fn level_sensor_on_axis_hits_principal_point() {
        let obs = observe(&level_pose(0.0), &Calibration::ideal()).unwrap();
        assert!((obs.spot.u_px - 640.0).abs() < 1e-9 && (obs.spot.v_px - 512.0).abs() < 1e-9);
        assert!((obs.station.zenith_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
        assert_eq!(obs.station.hz_rad, 0.0);
    }

    #[test]
    fn positive_yaw_moves_spot_right_by_tan() {
        // Level sensor, ideal camera: x = tan α, so u = u0 + a_x tan α.
        let cal = Calibration::ideal();
        let obs = observe(&level_pose(1.0), &cal).unwrap();
        let expected_u = 640.0 + cal.camera().ax_px * 1f64.to_radians().tan();
        assert!((obs.spot.u_px - expected_u).abs() < 1e-9, "{}", obs.spot.u_px);
        assert!((obs.spot.v_px - 512.0).abs() < 1e-9);
        let pose = solve_pose(&obs, &cal).unwrap();
        assert!((pose.yaw_rad - 1f64.to_radians()).abs() < 1e-13);
    }

    #[test]
    fn hand_checked_spot_to_yaw() {
        // Spot 100 px right of centre, level, station due north: α = atan(100 / a_x).
        let cal = Calibration::ideal();
        let obs = RawObservation {
            station: StationMeasurement {
                hz_rad: 0.0,
                zenith_rad: std::f64::consts::FRAC_PI_2,
                slope_distance_m: 15.0,
            },
            tilt: TiltReading {
                eta_rad: 0.0,
                theta_rad: 0.0,
            },
            spot: PixelPoint {
                u_px: 740.0,
                v_px: 512.0,
            },
        };
        let pose = solve_pose(&obs, &cal).unwrap();
        assert!((pose.yaw_rad - (100.0 / cal.camera().ax_px).atan()).abs() < 1e-15);
        assert!((pose.position_m - Vector3::new(15.0, 0.0, 0.0)).norm() < 1e-12);
        // The station turned to Hz = 30°: the whole sensor turns with it.
        let obs = RawObservation {
            station: StationMeasurement {
                hz_rad: 30f64.to_radians(),
                ..obs.station
            },
            ..obs
        };
        let pose = solve_pose(&obs, &cal).unwrap();
        assert!((pose.yaw_rad - (30f64.to_radians() + (100.0 / cal.camera().ax_px).atan())).abs() < 1e-14);
    }

    #[test]
    fn hand_checked_pitch_and_roll() {
        // η = 5°, θ = asin(cos 5° sin 3°) → pitch 5°, roll 3°.
        let cal = Calibration::ideal();
        let pose = Pose {
            roll_rad: 3f64.to_radians(),
            pitch_rad: 5f64.to_radians(),
            ..level_pose(0.0)
        };
        let obs = observe(&pose, &cal).unwrap();
        assert_eq!(obs.tilt.eta_rad, 5f64.to_radians());
        let theta = (5f64.to_radians().cos() * 3f64.to_radians().sin()).asin();
        assert!((obs.tilt.theta_rad - theta).abs() < 1e-16);
        // Pitch up by 5° sends the beam 5° "down" in S: v = v0 − a_y tan 5°·… (spot moves up).
        assert!(obs.spot.v_px < 512.0);
        let back = solve_pose(&obs, &cal).unwrap();
        assert!((back.pitch_rad - pose.pitch_rad).abs() < 1e-15);
        assert!((back.roll_rad - pose.roll_rad).abs() < 1e-15);
    }

    #[test]
    fn typed_errors() {
        let cal = Calibration::paper();
        let good = observe(&level_pose(0.5), &cal).unwrap();
        let with = |f: &dyn Fn(&mut RawObservation)| {
            let mut o = good;
            f(&mut o);
            solve_pose(&o, &cal).unwrap_err().short_name()
        };
        assert_eq!(with(&|o| o.station.slope_distance_m = 0.0), "invalid_distance");
        assert_eq!(with(&|o| o.station.slope_distance_m = -3.0), "invalid_distance");
        assert_eq!(with(&|o| o.tilt.eta_rad = f64::NAN), "non_finite_input");
        assert_eq!(with(&|o| o.spot.u_px = f64::INFINITY), "non_finite_input");
        assert_eq!(
            with(&|o| o.tilt.theta_rad = 15.01f64.to_radians()),
            "tilt_out_of_range"
        );
        assert_eq!(with(&|o| o.spot.v_px = 1024.0), "beam_outside_fov");
        assert_eq!(with(&|o| o.station.zenith_rad = 0.0), "degenerate_geometry");
        let far = Pose {
            yaw_rad: 10f64.to_radians(),
            ..level_pose(0.0)
        };
        assert_eq!(observe(&far, &cal).unwrap_err().short_name(), "beam_outside_fov");
        let steep = Pose {
            pitch_rad: 16f64.to_radians(),
            ..level_pose(0.0)
        };
        assert_eq!(
            observe(&steep, &cal).unwrap_err().short_name(),
            "tilt_out_of_range"
        );
        let origin = Pose {
            position_m: Vector3::zeros(),
            ..level_pose(0.0)
        };
        assert_eq!(
            observe(&origin, &cal).unwrap_err().short_name(),
            "invalid_distance"
        );
        // No distance limit in the model: 10 km, a station's longest range (the reading's
        // domain, `RawObservation::check_domain`), is a valid (if blurred) measurement.
        let far_away = Pose {
            position_m: Vector3::new(10_000.0, 0.0, 0.0),
            ..level_pose(0.0)
        };
        assert!(solve_pose(&observe(&far_away, &cal).unwrap(), &cal).is_ok());
    }

    #[test]
    fn analysis_checks_allow_off_image_beams() {
        let cal = Calibration::ideal();
        let pose = Pose {
            pitch_rad: 15f64.to_radians(),
            ..level_pose(0.0)
        };
        assert!(observe(&pose, &cal).is_err());
        let obs = observe_with(&pose, &cal, ModelChecks::ANALYSIS).unwrap();
        let back = solve_pose_with(&obs, &cal, ModelChecks::ANALYSIS).unwrap().pose;
        assert!((back.pitch_rad - pose.pitch_rad).abs() < 1e-15 && back.yaw_rad.abs() < 1e-12);
    }

    fn any_calibration() -> impl Strategy<Value = Calibration> {
        (
            (3000.0..7000.0f64, 0.98..1.02f64, 560.0..720.0f64, 440.0..580.0f64),
            (-0.2..0.2f64, -2.0..2.0f64),
            (-95.0..-85.0f64, -5.0..5.0f64, -95.0..-85.0f64),
        )
            .prop_map(|((ax, ratio, u0, v0), (k1, k2), (tx, ty, tz))| {
                let camera = CameraIntrinsics {
                    ax_px: ax,
                    ay_px: ax * ratio,
                    u0_px: u0,
                    v0_px: v0,
                    k1,
                    k2,
                    ..CameraIntrinsics::ideal()
                };
                let mount = CameraMount {
                    theta_x_deg: tx,
                    theta_y_deg: ty,
                    theta_z_deg: tz,
                };
                Calibration::new(camera, mount, InclinometerConfig::default(), None).unwrap()
            })
    }

    /// A pose whose beam lands on a chosen pixel: pixel → ᶜv → ˢv → ᵀv = R_TS ˢv → t = d ᵀv.
    fn pose_on_sensor(
        cal: &Calibration,
        (u, v): (f64, f64),
        (roll, pitch, yaw): (f64, f64, f64),
        d: f64,
    ) -> Option<Pose> {
        let c = cal.camera();
        let pixel = PixelPoint {
            u_px: u * (f64::from(c.width_px) - 1.0),
            v_px: v * (f64::from(c.height_px) - 1.0),
        };
        let beam_c = c
            .unproject(
                pixel,
                CameraChecks {
                    field_of_view: true,
                    image_bounds: true,
                },
            )
            .ok()?;
        let r = rotation_from_rpy(roll, pitch, yaw);
        let tv = r * (cal.r_sc() * beam_c);
        Some(Pose {
            position_m: d * tv,
            roll_rad: roll,
            pitch_rad: pitch,
            yaw_rad: yaw,
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]
        #[test]
        fn solve_inverts_observe(
            cal in any_calibration(),
            uv in (0.0..1.0f64, 0.0..1.0f64),
            roll_deg in -15.0..15.0f64,
            pitch_deg in -15.0..15.0f64,
            yaw_deg in -180.0..180.0f64,
            d in 3.0..150.0f64,
        ) {
            let rpy = (roll_deg.to_radians(), pitch_deg.to_radians(), yaw_deg.to_radians());
            let pose = pose_on_sensor(&cal, uv, rpy, d);
            prop_assume!(pose.is_some());
            let pose = pose.unwrap();
            let obs = observe(&pose, &cal);
            prop_assume!(!matches!(obs, Err(ObserveError::BeamOutsideFov(CameraError::OutsideFieldOfView { .. }))));
            let obs = obs.unwrap();
            let back = solve_pose(&obs, &cal).unwrap();
            prop_assert!((back.position_m - pose.position_m).norm() < 1e-9);
            prop_assert!((back.roll_rad - pose.roll_rad).abs() < 1e-9);
            prop_assert!((back.pitch_rad - pose.pitch_rad).abs() < 1e-9);
            prop_assert!(wrap_pi(back.yaw_rad - pose.yaw_rad).abs() < 1e-9);
            let again = observe(&back, &cal).unwrap();
            prop_assert!((again.spot.u_px - obs.spot.u_px).abs() < 1e-6);
            prop_assert!((again.spot.v_px - obs.spot.v_px).abs() < 1e-6);
        }

        #[test]
        fn noise_free_mismatch_is_zero(
            cal in any_calibration(),
            uv in (0.05..0.95f64, 0.05..0.95f64),
            roll_deg in -15.0..15.0f64,
            pitch_deg in -15.0..15.0f64,
        ) {
            let rpy = (roll_deg.to_radians(), pitch_deg.to_radians(), 0.3);
            if let Some(pose) = pose_on_sensor(&cal, uv, rpy, 40.0)
                && let Ok(obs) = observe(&pose, &cal) {
                let s = solve_pose_with(&obs, &cal, ModelChecks::ALL).unwrap();
                prop_assert!(s.beam_elevation_mismatch_rad().abs() < 1e-12);
            }
        }
    }
}
