//! One pose from aligned inputs: the measurement model, flags, input ages and uncertainty.

use crate::FusionConfig;
use crate::align::AlignedInputs;
use serde::{Deserialize, Serialize};
use tspose_ipc_types::{Pose, input, model_status, pose_flags, spot_flags, station_flags, tilt_flags};
use tspose_model::NoiseSection;
use tspose_model::nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use tspose_model::{
    Calibration, PixelPoint, RawObservation, StationMeasurement, TiltReading, solve_pose_with,
};

/// Instrument noise used for the pose's uncertainty estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NoiseModel {
    pub station_angle_arcsec: f64,
    pub distance_mm: f64,
    pub distance_ppm: f64,
    pub tilt_sigma_deg: f64,
    pub spot_sigma_px: f64,
}

impl Default for NoiseModel {
    fn default() -> Self {
        Self {
            station_angle_arcsec: 1.0,
            distance_mm: 1.0,
            distance_ppm: 1.5,
            tilt_sigma_deg: 0.005,
            spot_sigma_px: 0.1,
        }
    }
}

impl NoiseModel {
    /// Per key: the launch file's `noise`, else the calibration file's `[noise]`, else the
    /// default.
    pub fn resolve(launch: &NoiseSection, calibration: Option<&NoiseSection>) -> Self {
        let d = Self::default();
        let c = calibration.copied().unwrap_or_default();
        let pick = |l: Option<f64>, c: Option<f64>, d: f64| l.or(c).unwrap_or(d);
        Self {
            station_angle_arcsec: pick(
                launch.station_angle_arcsec,
                c.station_angle_arcsec,
                d.station_angle_arcsec,
            ),
            distance_mm: pick(launch.distance_mm, c.distance_mm, d.distance_mm),
            distance_ppm: pick(launch.distance_ppm, c.distance_ppm, d.distance_ppm),
            tilt_sigma_deg: pick(launch.tilt_sigma_deg, c.tilt_sigma_deg, d.tilt_sigma_deg),
            spot_sigma_px: pick(launch.spot_sigma_px, c.spot_sigma_px, d.spot_sigma_px),
        }
    }

    /// σ of x, y, z (m) and roll, pitch, yaw (rad), first-order propagation.
    pub fn pose_sigma(&self, m: &StationMeasurement, pitch_rad: f64, roll_rad: f64, ax_px: f64) -> [f64; 6] {
        let sa = (self.station_angle_arcsec / 3600.0).to_radians();
        let sd = self.distance_mm * 1e-3 + self.distance_ppm * 1e-6 * m.slope_distance_m;
        let (sv, cv) = m.zenith_rad.sin_cos();
        let (sh, ch) = m.hz_rad.sin_cos();
        let d = m.slope_distance_m;
        // Columns: ∂t/∂Hz, ∂t/∂V, ∂t/∂d.
        let j = Matrix3::new(
            -d * sv * sh,
            d * cv * ch,
            sv * ch,
            d * sv * ch,
            d * cv * sh,
            sv * sh,
            0.0,
            -d * sv,
            cv,
        );
        let cov = j * Matrix3::from_diagonal(&Vector3::new(sa * sa, sa * sa, sd * sd)) * j.transpose();
        let st = self.tilt_sigma_deg.to_radians();
        let yaw_spot = self.spot_sigma_px / ax_px;
        let yaw_tilt = st * pitch_rad.tan().abs();
        [
            cov[(0, 0)].sqrt(),
            cov[(1, 1)].sqrt(),
            cov[(2, 2)].sqrt(),
            st / (pitch_rad.cos() * roll_rad.cos()).abs().max(1e-9),
            st,
            (yaw_spot * yaw_spot + sa * sa + yaw_tilt * yaw_tilt).sqrt(),
        ]
    }
}

fn age_ns(pose_time: u64, input_time: u64) -> i64 {
    (pose_time as i128 - input_time as i128).clamp(i64::MIN as i128, i64::MAX as i128) as i64
}

/// The pose message for one spot. Never silently wrong: anything missing or rejected leaves
/// `VALID` unset, values NaN, and the reason in the flags and `model_status`.
pub fn compute_pose(
    inputs: &AlignedInputs,
    cal: &Calibration,
    config: &FusionConfig,
    noise: &NoiseModel,
) -> Pose {
    let spot = &inputs.spot;
    let mut pose = Pose {
        time_ns: spot.time_ns,
        frame_sequence: spot.frame_sequence,
        position_m: [f64::NAN; 3],
        roll_rad: f64::NAN,
        pitch_rad: f64::NAN,
        yaw_rad: f64::NAN,
        quaternion_wxyz: [f64::NAN; 4],
        sigma: [f64::NAN; 6],
        beam_elevation_mismatch_rad: f64::NAN,
        flags: inputs.flags,
        model_status: model_status::NOT_RUN,
        trail: spot.trail,
        ..Pose::default()
    };
    pose.input_sequence[input::SPOT] = spot.sequence;
    pose.input_age_ns[input::SPOT] = 0;
    let max_age_ns = (config.max_input_age_ms * 1e6) as i64;
    if spot.flags & (spot_flags::NO_SPOT | spot_flags::BAD_FRAME) != 0 {
        pose.flags |= pose_flags::MISSING_SPOT;
    } else if spot.flags & spot_flags::VALID == 0
        || spot.flags & (spot_flags::SATURATED | spot_flags::AT_EDGE | spot_flags::SEVERAL_SPOTS) != 0
    {
        pose.flags |= pose_flags::SPOT_SUSPECT;
    }
    match &inputs.tilt {
        Some(t) if t.flags & tilt_flags::VALID != 0 => {
            pose.input_sequence[input::TILT] = t.sequence;
            pose.input_age_ns[input::TILT] = age_ns(spot.time_ns, t.time_ns);
        }
        Some(t) => {
            pose.input_sequence[input::TILT] = t.sequence;
            pose.input_age_ns[input::TILT] = age_ns(spot.time_ns, t.time_ns);
            pose.flags |= pose_flags::MISSING_TILT;
            if t.flags & tilt_flags::OUT_OF_RANGE != 0 {
                pose.model_status = model_status::TILT_OUT_OF_RANGE;
            }
        }
        None => pose.flags |= pose_flags::MISSING_TILT,
    }
    match &inputs.station {
        Some(s) if s.flags & station_flags::VALID != 0 && s.flags & station_flags::ANGLES_ONLY == 0 => {
            pose.input_sequence[input::STATION] = s.sequence;
            pose.input_age_ns[input::STATION] = age_ns(spot.time_ns, s.time_ns);
        }
        Some(s) => {
            pose.input_sequence[input::STATION] = s.sequence;
            pose.input_age_ns[input::STATION] = age_ns(spot.time_ns, s.time_ns);
            pose.flags |= pose_flags::MISSING_STATION;
        }
        None => pose.flags |= pose_flags::MISSING_STATION,
    }
    if pose.input_age_ns.iter().any(|a| a.abs() > max_age_ns) {
        pose.flags |= pose_flags::STALE_INPUT;
    }
    let missing = pose_flags::MISSING_SPOT | pose_flags::MISSING_TILT | pose_flags::MISSING_STATION;
    let (Some(tilt), Some(station)) = (&inputs.tilt, &inputs.station) else {
        return pose;
    };
    if pose.flags & missing != 0 {
        return pose;
    }
    let station_m = StationMeasurement {
        hz_rad: station.hz_rad,
        zenith_rad: station.zenith_rad,
        slope_distance_m: station.slope_distance_m,
    };
    let obs = RawObservation {
        station: station_m,
        tilt: TiltReading {
            eta_rad: tilt.eta_rad,
            theta_rad: tilt.theta_rad,
        },
        spot: PixelPoint {
            u_px: spot.u_px,
            v_px: spot.v_px,
        },
    };
    match solve_pose_with(&obs, cal, tspose_model::ModelChecks::ALL) {
        Ok(sol) => {
            let p = sol.pose;
            pose.position_m = [p.position_m.x, p.position_m.y, p.position_m.z];
            pose.roll_rad = p.roll_rad;
            pose.pitch_rad = p.pitch_rad;
            pose.yaw_rad = p.yaw_rad;
            let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(p.rotation()));
            pose.quaternion_wxyz = [q.w, q.i, q.j, q.k];
            pose.sigma = noise.pose_sigma(&station_m, p.pitch_rad, p.roll_rad, cal.camera().ax_px);
            pose.beam_elevation_mismatch_rad = sol.beam_elevation_mismatch_rad();
            pose.model_status = model_status::OK;
            pose.flags |= pose_flags::VALID;
            let accelerating = inputs
                .acceleration_m_s2
                .is_some_and(|a| a.x.hypot(a.y) > config.tilt_degraded_acceleration_m_s2);
            let mismatched =
                pose.beam_elevation_mismatch_rad.abs() > config.tilt_degraded_mismatch_deg.to_radians();
            if accelerating || mismatched {
                pose.flags |= pose_flags::TILT_DEGRADED;
            }
        }
        Err(e) => {
            pose.model_status = model_status::from_short_name(e.short_name());
            pose.flags |= pose_flags::MODEL_ERROR;
        }
    }
    pose
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::align::Policy;
    use tspose_ipc_types::{SpotCentroid, StationObservation, TiltSample};
    use tspose_model::{Pose as ModelPose, observe};

    fn config() -> FusionConfig {
        FusionConfig {
            policy: Policy::Latest,
            calibration: "paper".into(),
            max_input_age_ms: 500.0,
            noise: NoiseSection::default(),
            align: crate::AlignConfig::default(),
            tilt_degraded_acceleration_m_s2: 0.03,
            tilt_degraded_mismatch_deg: 0.03,
            output_topic: "pose".into(),
        }
    }

    fn inputs() -> AlignedInputs {
        let cal = Calibration::paper();
        let truth = ModelPose {
            position_m: Vector3::new(20.0, 1.0, 0.3),
            roll_rad: 0.02,
            pitch_rad: -0.01,
            yaw_rad: (1.0f64).atan2(20.0) + 0.01,
        };
        let o = observe(&truth, &cal).unwrap();
        AlignedInputs {
            spot: SpotCentroid {
                sequence: 7,
                time_ns: 1_000_000_000,
                u_px: o.spot.u_px,
                v_px: o.spot.v_px,
                flags: spot_flags::VALID,
                ..SpotCentroid::default()
            },
            tilt: Some(TiltSample {
                sequence: 3,
                time_ns: 990_000_000,
                eta_rad: o.tilt.eta_rad,
                theta_rad: o.tilt.theta_rad,
                flags: tilt_flags::VALID,
                ..TiltSample::default()
            }),
            station: Some(StationObservation {
                sequence: 2,
                time_ns: 950_000_000,
                hz_rad: o.station.hz_rad,
                zenith_rad: o.station.zenith_rad,
                slope_distance_m: o.station.slope_distance_m,
                flags: station_flags::VALID,
                ..StationObservation::default()
            }),
            flags: 0,
            acceleration_m_s2: None,
        }
    }

    #[test]
    fn valid_inputs_give_the_model_pose() {
        let p = compute_pose(
            &inputs(),
            &Calibration::paper(),
            &config(),
            &NoiseModel::default(),
        );
        assert_eq!(p.flags, pose_flags::VALID);
        assert!((p.position_m[0] - 20.0).abs() < 1e-9 && (p.roll_rad - 0.02).abs() < 1e-12);
        assert_eq!(p.input_age_ns, [0, 10_000_000, 50_000_000]);
        assert_eq!(p.input_sequence, [7, 3, 2]);
        let q = p.quaternion_wxyz;
        assert!(((q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]) - 1.0).abs() < 1e-12);
        assert!(p.sigma.iter().all(|s| s.is_finite() && *s > 0.0));
        assert!(p.beam_elevation_mismatch_rad.abs() < 1e-9);
    }

    #[test]
    fn missing_and_bad_inputs_are_flagged_never_silently_wrong() {
        let cal = Calibration::paper();
        let mut i = inputs();
        i.station = None;
        let p = compute_pose(&i, &cal, &config(), &NoiseModel::default());
        assert_eq!(p.flags & pose_flags::VALID, 0);
        assert_ne!(p.flags & pose_flags::MISSING_STATION, 0);
        assert!(p.yaw_rad.is_nan());

        let mut i = inputs();
        i.spot.flags = spot_flags::NO_SPOT;
        assert_ne!(
            compute_pose(&i, &cal, &config(), &NoiseModel::default()).flags & pose_flags::MISSING_SPOT,
            0
        );

        let mut i = inputs();
        i.spot.flags = spot_flags::SEVERAL_SPOTS;
        let p = compute_pose(&i, &cal, &config(), &NoiseModel::default());
        assert_ne!(p.flags & pose_flags::SPOT_SUSPECT, 0);

        let mut i = inputs();
        i.tilt.as_mut().unwrap().flags = tilt_flags::OUT_OF_RANGE;
        let p = compute_pose(&i, &cal, &config(), &NoiseModel::default());
        assert_eq!(p.flags & pose_flags::VALID, 0);
        assert_eq!(p.model_status, model_status::TILT_OUT_OF_RANGE);

        let mut i = inputs();
        i.spot.u_px = 5000.0;
        let p = compute_pose(&i, &cal, &config(), &NoiseModel::default());
        assert_eq!(p.model_status, model_status::BEAM_OUTSIDE_FOV);
        assert_ne!(p.flags & pose_flags::MODEL_ERROR, 0);

        let mut i = inputs();
        i.station.as_mut().unwrap().time_ns = 100;
        assert_ne!(
            compute_pose(&i, &cal, &config(), &NoiseModel::default()).flags & pose_flags::STALE_INPUT,
            0
        );
    }

    #[test]
    fn noise_comes_from_the_launch_file_then_the_calibration_then_defaults() {
        let launch = NoiseSection {
            distance_mm: Some(0.5),
            ..NoiseSection::default()
        };
        let calibration = NoiseSection {
            distance_mm: Some(0.8),
            station_angle_arcsec: Some(0.7),
            ..NoiseSection::default()
        };
        let n = NoiseModel::resolve(&launch, Some(&calibration));
        let d = NoiseModel::default();
        assert_eq!((n.distance_mm, n.station_angle_arcsec), (0.5, 0.7));
        assert_eq!(
            (n.distance_ppm, n.tilt_sigma_deg, n.spot_sigma_px),
            (d.distance_ppm, d.tilt_sigma_deg, d.spot_sigma_px)
        );
        assert_eq!(NoiseModel::resolve(&NoiseSection::default(), None), d);
    }
}
