//! One pose from aligned inputs: the measurement model, flags, input ages and uncertainty.

use crate::FusionConfig;
use crate::align::AlignedInputs;
use serde::{Deserialize, Serialize};
use std::ops::AddAssign;
use tspose_ipc_types::{
    Pose, SpotCentroid, input, model_status, pose_flags, spot_flags, station_flags, tilt_flags,
};
use tspose_model::nalgebra::{
    self, Matrix2, Matrix3, Matrix6, Rotation3, SMatrix, SVector, UnitQuaternion, Vector2, Vector3,
};
use tspose_model::{
    Calibration, NoiseSection, PixelPoint, Pose as ModelPose, RawObservation, StationMeasurement,
    TiltReading, UncertaintySection, rpy_from_rotation, solve_pose_with, wrap_pi,
};

type Matrix7<T> = SMatrix<T, 7, 7>;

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
            spot_sigma_px: 0.05,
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
}

/// σ limits of the quality flags (noise-driven part of the covariance).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SigmaLimits {
    /// 3-D position σ (`position_degraded`).
    pub position_mm: f64,
    /// Roll or pitch σ (`tilt_degraded`).
    pub tilt_deg: f64,
    /// Yaw σ (`yaw_degraded`).
    pub yaw_deg: f64,
    /// `interpolate`, `extrapolate`, `latest`: a beam elevation mismatch (camera and tilt
    /// against the station) beyond this many of its σ flags `tilt_degraded`.
    pub beam_mismatch_sigma: f64,
}

impl Default for SigmaLimits {
    fn default() -> Self {
        Self {
            position_mm: 2.0,
            tilt_deg: 0.01,
            yaw_deg: 0.005,
            beam_mismatch_sigma: 4.0,
        }
    }
}

/// The flags of a pose covariance (x, y, z, roll, pitch, yaw) against the limits.
pub fn covariance_flags(cov: &Matrix6<f64>, limits: &SigmaLimits) -> u32 {
    let mut flags = 0;
    let position = (cov[(0, 0)] + cov[(1, 1)] + cov[(2, 2)]).sqrt();
    if !(position <= limits.position_mm * 1e-3) {
        flags |= pose_flags::POSITION_DEGRADED;
    }
    let tilt = limits.tilt_deg.to_radians();
    if !(cov[(3, 3)].sqrt() <= tilt && cov[(4, 4)].sqrt() <= tilt) {
        flags |= pose_flags::TILT_DEGRADED;
    }
    if !(cov[(5, 5)].sqrt() <= limits.yaw_deg.to_radians()) {
        flags |= pose_flags::YAW_DEGRADED;
    }
    flags
}

/// An invalid pose of frame `spot` (NaN values) carrying `flags`, to be filled.
pub fn pose_from_parts(spot: &SpotCentroid, flags: u32) -> Pose {
    let mut pose = Pose {
        time_ns: spot.time_ns,
        frame_sequence: spot.frame_sequence,
        position_m: [f64::NAN; 3],
        roll_rad: f64::NAN,
        pitch_rad: f64::NAN,
        yaw_rad: f64::NAN,
        quaternion_wxyz: [f64::NAN; 4],
        sigma: [f64::NAN; 6],
        covariance: [f64::NAN; 36],
        beam_elevation_mismatch_rad: f64::NAN,
        flags,
        model_status: model_status::NOT_RUN,
        trail: spot.trail,
        ..Pose::default()
    };
    pose.input_sequence[input::SPOT] = spot.sequence;
    pose.input_age_ns[input::SPOT] = 0;
    pose
}

/// Position, attitude and covariance into `pose`, `VALID` and the σ flags: `noise` is the
/// covariance the flags judge, `calibration` what a calibration uncertainty adds to it.
pub fn set_pose_values(
    pose: &mut Pose,
    position_m: &Vector3<f64>,
    r_ts: &Matrix3<f64>,
    noise: &Matrix6<f64>,
    calibration: &Matrix6<f64>,
    limits: &SigmaLimits,
) {
    let (roll, pitch, yaw) = rpy_from_rotation(r_ts);
    pose.position_m = [position_m.x, position_m.y, position_m.z];
    pose.roll_rad = roll;
    pose.pitch_rad = pitch;
    pose.yaw_rad = yaw;
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r_ts));
    pose.quaternion_wxyz = [q.w, q.i, q.j, q.k];
    let total = noise + calibration;
    for r in 0..6 {
        for c in 0..6 {
            pose.covariance[6 * r + c] = total[(r, c)];
        }
        pose.sigma[r] = total[(r, r)].max(0.0).sqrt();
    }
    pose.flags |= pose_flags::VALID | covariance_flags(noise, limits);
}

/// The 6×6 covariance of (x, y, z, roll, pitch, yaw) from the covariance of (δp, δθ) (δθ a
/// small rotation in T, `R = Exp(δθ)·R̂`).
pub fn rpy_covariance(r_ts: &Matrix3<f64>, position_attitude: &Matrix6<f64>) -> Option<Matrix6<f64>> {
    let (roll, pitch, yaw) = rpy_from_rotation(r_ts);
    let e = tspose_model::rpy_jacobian(roll, pitch, yaw)?;
    let mut g = Matrix6::identity();
    g.fixed_view_mut::<3, 3>(3, 3).copy_from(&e);
    Some(g * position_attitude * g.transpose())
}

/// Fills the pose from an estimator belief: position, `R_TS`, the (δp, δθ) covariance blocks
/// and the attitude covariance a calibration uncertainty adds.
#[allow(clippy::too_many_arguments)]
pub fn fill_pose(
    pose: &mut Pose,
    position_m: &Vector3<f64>,
    r_ts: &Matrix3<f64>,
    noise: &Matrix6<f64>,
    cal_aa: &Matrix3<f64>,
    limits: &SigmaLimits,
) {
    let mut cal = Matrix6::zeros();
    cal.fixed_view_mut::<3, 3>(3, 3).copy_from(cal_aa);
    match (rpy_covariance(r_ts, noise), rpy_covariance(r_ts, &cal)) {
        (Some(n), Some(c)) => set_pose_values(pose, position_m, r_ts, &n, &c, limits),
        _ => {
            pose.model_status = model_status::DEGENERATE_GEOMETRY;
            pose.flags |= pose_flags::MODEL_ERROR;
        }
    }
}

/// The mount angles' and inclinometer zeros' σ of `[uncertainty]`, through the sensitivity
/// of the four attitude constraints at attitude `r_ts`, prism `position_m` and specific
/// force `force_t`: the attitude covariance (δθ, rad²) a calibration error of that size gives.
pub fn calibration_attitude_covariance(
    cal: &Calibration,
    u: &UncertaintySection,
    noise: &NoiseModel,
    r_ts: &Matrix3<f64>,
    position_m: &Vector3<f64>,
    force_t: &Vector3<f64>,
) -> Matrix3<f64> {
    let mount = Vector3::from(u.mount_sigma_rad().map(|s| s * s));
    let zero = Vector2::from(u.inclinometer_zero_sigma_rad().map(|s| s * s));
    if mount.iter().chain(zero.iter()).all(|v| *v == 0.0) {
        return Matrix3::zeros();
    }
    let Ok(spot) = tspose_model::spot_from_beam(cal, r_ts, position_m, tspose_model::CameraChecks::NONE)
    else {
        return Matrix3::zeros();
    };
    let (sp, st) = (noise.spot_sigma_px, noise.tilt_sigma_deg.to_radians());
    let c = tspose_model::AttitudeConstraints {
        beam_t: *position_m,
        spot,
        spot_covariance_px2: Matrix2::identity() * (sp * sp).max(1e-12),
        tilt: tspose_model::tilt_from_specific_force(r_ts, force_t),
        tilt_covariance_rad2: Matrix2::identity() * (st * st).max(1e-18),
        specific_force_t: *force_t,
    };
    let (Ok((sens, _)), Ok(d_spot_d_mount)) = (
        tspose_model::attitude_sensitivity(cal, &c, r_ts),
        tspose_model::spot_mount_jacobian(cal, r_ts, position_m),
    ) else {
        return Matrix3::zeros();
    };
    // Mount Euler angles → small rotation in S: δm = E·(dθx, dθy, dθz).
    let m = cal.mount();
    let (x, y, z) = (
        m.theta_x_deg.to_radians(),
        m.theta_y_deg.to_radians(),
        m.theta_z_deg.to_radians(),
    );
    let Some(e_inv) = tspose_model::rpy_jacobian(x, y, z) else {
        return Matrix3::zeros();
    };
    let Some(e) = e_inv.try_inverse() else {
        return Matrix3::zeros();
    };
    // Biases of (u, v, η, θ): the spot moves with the mount, the readings with their zeros.
    let spot_bias = d_spot_d_mount * e;
    let mut b = nalgebra::Matrix4x5::<f64>::zeros();
    b.fixed_view_mut::<2, 3>(0, 0).copy_from(&spot_bias);
    b[(2, 3)] = 1.0;
    b[(3, 4)] = 1.0;
    let mut sigma = nalgebra::Matrix5::<f64>::zeros();
    for k in 0..3 {
        sigma[(k, k)] = mount[k];
    }
    sigma[(3, 3)] = zero[0];
    sigma[(4, 4)] = zero[1];
    let j = sens * b;
    j * sigma * j.transpose()
}

/// The pose message for one spot. Never silently wrong: anything missing or rejected leaves
/// `VALID` unset, values NaN, and the reason in the flags and `model_status`. The covariance is
/// the first-order propagation of the instrument noise through eqs 6–10 plus what the policy
/// adds (staleness times rate, the acceleration's tilt of the inclinometer).
pub fn compute_pose(
    inputs: &AlignedInputs,
    cal: &Calibration,
    config: &FusionConfig,
    noise: &NoiseModel,
) -> Pose {
    let spot = &inputs.spot;
    let mut pose = pose_from_parts(spot, inputs.flags);
    let max_age_ns = (config.max_input_age_ms * 1e6) as i64;
    if spot.flags & (spot_flags::NO_SPOT | spot_flags::BAD_FRAME) != 0 {
        pose.flags |= pose_flags::MISSING_SPOT;
    } else if spot.flags & spot_flags::VALID == 0
        || spot.flags & (spot_flags::SATURATED | spot_flags::AT_EDGE | spot_flags::SEVERAL_SPOTS) != 0
    {
        pose.flags |= pose_flags::SPOT_SUSPECT;
    }
    if spot.flags & spot_flags::CLOCK_RELOCKED != 0
        || inputs
            .tilt
            .is_some_and(|t| t.flags & tilt_flags::CLOCK_RELOCKED != 0)
        || inputs
            .station
            .is_some_and(|s| s.flags & station_flags::CLOCK_RELOCKED != 0)
    {
        pose.flags |= pose_flags::CLOCK_UNSETTLED;
    }
    match &inputs.tilt {
        Some(t) if t.flags & tilt_flags::VALID != 0 => {
            pose.input_sequence[input::TILT] = t.sequence;
            pose.input_age_ns[input::TILT] = inputs.input_age_ns[input::TILT];
        }
        Some(t) => {
            pose.input_sequence[input::TILT] = t.sequence;
            pose.input_age_ns[input::TILT] = inputs.input_age_ns[input::TILT];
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
            pose.input_age_ns[input::STATION] = inputs.input_age_ns[input::STATION];
        }
        Some(s) => {
            pose.input_sequence[input::STATION] = s.sequence;
            pose.input_age_ns[input::STATION] = inputs.input_age_ns[input::STATION];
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
    let obs = RawObservation {
        station: StationMeasurement {
            hz_rad: station.hz_rad,
            zenith_rad: station.zenith_rad,
            slope_distance_m: station.slope_distance_m,
        },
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
            pose.beam_elevation_mismatch_rad = sol.beam_elevation_mismatch_rad();
            pose.model_status = model_status::OK;
            let (noise_cov, cal_cov, mismatch_var) = aligned_covariance(&obs, &p, inputs, cal, noise);
            set_pose_values(
                &mut pose,
                &p.position_m,
                &p.rotation(),
                &noise_cov,
                &cal_cov,
                &config.limits,
            );
            // The redundancy of eq 8: camera and tilt against the station's beam elevation. A
            // tilt that acceleration moved (or a wrong spot) fails it before any σ says so.
            let m = pose.beam_elevation_mismatch_rad;
            if !(m.abs() <= config.limits.beam_mismatch_sigma * mismatch_var.sqrt()) {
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

/// (x, y, z, roll, pitch, yaw) of eqs 6–10, angles unwrapped around `reference`, and the beam
/// elevation mismatch (eq 8's unused row) as a vector.
fn pose_vector(obs: &RawObservation, cal: &Calibration, reference: &ModelPose) -> Option<SVector<f64, 7>> {
    let sol = solve_pose_with(obs, cal, tspose_model::ModelChecks::ANALYSIS).ok()?;
    let p = sol.pose;
    Some(SVector::<f64, 7>::from([
        p.position_m.x,
        p.position_m.y,
        p.position_m.z,
        p.roll_rad,
        p.pitch_rad,
        reference.yaw_rad + wrap_pi(p.yaw_rad - reference.yaw_rad),
        sol.beam_elevation_mismatch_rad(),
    ]))
}

/// The covariance of an aligned policy's pose: (noise-driven, calibration) parts, and the
/// variance of the beam elevation mismatch (the noise's, plus the calibration's pitch).
fn aligned_covariance(
    obs: &RawObservation,
    pose: &ModelPose,
    inputs: &AlignedInputs,
    cal: &Calibration,
    noise: &NoiseModel,
) -> (Matrix6<f64>, Matrix6<f64>, f64) {
    // Inputs (Hz, V, d, η, θ, u, v) and their covariance.
    let sa = (noise.station_angle_arcsec / 3600.0).to_radians();
    let sd = noise.distance_mm * 1e-3 + noise.distance_ppm * 1e-6 * obs.station.slope_distance_m;
    let st = noise.tilt_sigma_deg.to_radians();
    let sp = noise.spot_sigma_px;
    let mut sz = Matrix7::<f64>::zeros();
    let station_scale = inputs.station_variance_scale;
    let tilt_scale = inputs.tilt_variance_scale;
    for (k, v) in [
        sa * sa * station_scale,
        sa * sa * station_scale,
        sd * sd * station_scale,
        st * st * tilt_scale,
        st * st * tilt_scale,
        sp * sp,
        sp * sp,
    ]
    .into_iter()
    .enumerate()
    {
        sz[(k, k)] = v;
    }
    // The acceleration tilts the inclinometer (specific force) by what it reads beyond gravity;
    // a tilt input older than the frame is off by its rate times its age.
    let r = pose.rotation();
    let g = Vector3::new(0.0, 0.0, tspose_model::GRAVITY_M_S2);
    if let Some(a) = inputs.acceleration_m_s2 {
        let (at, at_rest) = (
            tspose_model::tilt_from_specific_force(&r, &(a + g)),
            tspose_model::tilt_from_specific_force(&r, &g),
        );
        sz[(3, 3)] += (at.eta_rad - at_rest.eta_rad).powi(2);
        sz[(4, 4)] += (at.theta_rad - at_rest.theta_rad).powi(2);
    }
    sz[(3, 3)] += inputs.tilt_bias_rad[0].powi(2);
    sz[(4, 4)] += inputs.tilt_bias_rad[1].powi(2);
    // A tilt that moves about a line by more than twice its noise allows (a vibration, the
    // lever arm's α × r) is uncertain by that excess.
    if let Some(r) = inputs.tilt_residual_variance_rad2 {
        sz[(3, 3)] += (r[0] - 2.0 * st * st).max(0.0);
        sz[(4, 4)] += (r[1] - 2.0 * st * st).max(0.0);
    }
    // A systematic position error of the alignment (staleness, a fit's or an interpolation's
    // unmodelled acceleration) enters as the station inputs' error it amounts to, so that it
    // reaches the yaw (the beam direction) as well as the position.
    // The station times' σ likewise, independent of it.
    if let Some(d) = StationMeasurement::jacobian_of_position(&obs.station.position_m()) {
        for b in [inputs.position_bias_m, inputs.station_time_bias_m] {
            if b.norm() > 0.0 {
                let db = d * b;
                sz.fixed_view_mut::<3, 3>(0, 0).add_assign(&(db * db.transpose()));
            }
        }
    }
    let Some(j) = numeric_jacobian(obs, cal, pose) else {
        return (Matrix6::zeros(), Matrix6::zeros(), f64::INFINITY);
    };
    let full = j * sz * j.transpose();
    let cal_full = cal
        .uncertainty()
        .and_then(|u| aligned_calibration_covariance(obs, cal, pose, u, &j))
        .unwrap_or_else(Matrix7::zeros);
    (
        full.fixed_view::<6, 6>(0, 0).into_owned(),
        cal_full.fixed_view::<6, 6>(0, 0).into_owned(),
        full[(6, 6)] + cal_full[(6, 6)],
    )
}

/// What `[uncertainty]` adds to a pose of eqs 6–10 evaluated directly: the mount angles through
/// R_SC (eqs 8–10, by central differences) and the inclinometer zeros through η and θ (eq 6,
/// columns 3 and 4 of `j`). Pitch is η's alone here, so a mount error does not reach it.
fn aligned_calibration_covariance(
    obs: &RawObservation,
    cal: &Calibration,
    pose: &ModelPose,
    u: &UncertaintySection,
    j: &Matrix7<f64>,
) -> Option<Matrix7<f64>> {
    let mount_sigma = u.mount_sigma_rad();
    let zero_sigma = u.inclinometer_zero_sigma_rad();
    let mut jc = SMatrix::<f64, 7, 5>::zeros();
    let h_rad = 1e-7;
    for (k, sigma) in mount_sigma.iter().enumerate() {
        if *sigma == 0.0 {
            continue;
        }
        let shifted = |d_rad: f64| {
            let mut m = *cal.mount();
            match k {
                0 => m.theta_x_deg += d_rad.to_degrees(),
                1 => m.theta_y_deg += d_rad.to_degrees(),
                _ => m.theta_z_deg += d_rad.to_degrees(),
            }
            pose_vector(obs, &cal.with_mount(m).ok()?, pose)
        };
        jc.set_column(k, &((shifted(h_rad)? - shifted(-h_rad)?) / (2.0 * h_rad)));
    }
    jc.set_column(3, &j.column(3));
    jc.set_column(4, &j.column(4));
    let mut sigma2 = SMatrix::<f64, 5, 5>::zeros();
    for (k, s) in mount_sigma.iter().chain(zero_sigma.iter()).enumerate() {
        sigma2[(k, k)] = s * s;
    }
    Some(jc * sigma2 * jc.transpose())
}

/// ∂(x, y, z, roll, pitch, yaw, beam elevation mismatch)/∂(Hz, V, d, η, θ, u, v) of eqs 6–10
/// by central differences.
fn numeric_jacobian(obs: &RawObservation, cal: &Calibration, pose: &ModelPose) -> Option<Matrix7<f64>> {
    let steps = [1e-7, 1e-7, 1e-5, 1e-7, 1e-7, 1e-3, 1e-3];
    let mut j = Matrix7::<f64>::zeros();
    for (k, h) in steps.into_iter().enumerate() {
        let shifted = |d: f64| {
            let mut o = *obs;
            match k {
                0 => o.station.hz_rad += d,
                1 => o.station.zenith_rad += d,
                2 => o.station.slope_distance_m += d,
                3 => o.tilt.eta_rad += d,
                4 => o.tilt.theta_rad += d,
                5 => o.spot.u_px += d,
                _ => o.spot.v_px += d,
            }
            pose_vector(&o, cal, pose)
        };
        let (plus, minus) = (shifted(h)?, shifted(-h)?);
        j.set_column(k, &((plus - minus) / (2.0 * h)));
    }
    Some(j)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::align::Policy;
    use tspose_ipc_types::{SpotCentroid, StationObservation, TiltSample};
    use tspose_model::nalgebra::Vector6;
    use tspose_model::{Pose as ModelPose, observe};

    fn config() -> FusionConfig {
        FusionConfig {
            policy: Policy::Latest,
            calibration: "paper".into(),
            max_input_age_ms: 500.0,
            noise: NoiseSection::default(),
            align: crate::AlignConfig::default(),
            estimator: crate::EstimatorConfig::default(),
            limits: SigmaLimits::default(),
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
        AlignedInputs::raw(
            SpotCentroid {
                sequence: 7,
                time_ns: 1_000_000_000,
                u_px: o.spot.u_px,
                v_px: o.spot.v_px,
                flags: spot_flags::VALID,
                ..SpotCentroid::default()
            },
            Some(TiltSample {
                sequence: 3,
                time_ns: 990_000_000,
                eta_rad: o.tilt.eta_rad,
                theta_rad: o.tilt.theta_rad,
                flags: tilt_flags::VALID,
                ..TiltSample::default()
            }),
            Some(StationObservation {
                sequence: 2,
                time_ns: 950_000_000,
                hz_rad: o.station.hz_rad,
                zenith_rad: o.station.zenith_rad,
                slope_distance_m: o.station.slope_distance_m,
                flags: station_flags::VALID,
                ..StationObservation::default()
            }),
        )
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

        let i = inputs();
        let old_station = StationObservation {
            time_ns: 100,
            ..i.station.unwrap()
        };
        let i = AlignedInputs::raw(i.spot, i.tilt, Some(old_station));
        assert_ne!(
            compute_pose(&i, &cal, &config(), &NoiseModel::default()).flags & pose_flags::STALE_INPUT,
            0
        );
    }

    #[test]
    fn a_tilt_the_camera_and_station_contradict_is_flagged() {
        // Braking along the beam at 0.2 m/s² moves η by ≈ 1.2° while the camera and the
        // station still see the same beam: the covariance alone (a lagging acceleration
        // estimate) would not say so.
        let cal = Calibration::paper();
        let clean = compute_pose(&inputs(), &cal, &config(), &NoiseModel::default());
        assert_eq!(clean.flags & pose_flags::TILT_DEGRADED, 0);
        for eta_error_deg in [0.05, -0.05, 1.2] {
            let mut i = inputs();
            i.tilt.as_mut().unwrap().eta_rad += f64::to_radians(eta_error_deg);
            let p = compute_pose(&i, &cal, &config(), &NoiseModel::default());
            assert_ne!(
                p.flags & pose_flags::TILT_DEGRADED,
                0,
                "η off by {eta_error_deg}°"
            );
        }
        // Within the noise: not flagged.
        let mut i = inputs();
        i.tilt.as_mut().unwrap().eta_rad += f64::to_radians(0.005);
        let p = compute_pose(&i, &cal, &config(), &NoiseModel::default());
        assert_eq!(p.flags & pose_flags::TILT_DEGRADED, 0);
    }

    #[test]
    fn an_input_on_a_relocking_clock_flags_the_pose() {
        let cal = Calibration::paper();
        for relock in [0, 1, 2] {
            let mut i = inputs();
            match relock {
                0 => i.tilt.as_mut().unwrap().flags |= tilt_flags::CLOCK_RELOCKED,
                1 => i.station.as_mut().unwrap().flags |= station_flags::CLOCK_RELOCKED,
                _ => i.spot.flags |= spot_flags::CLOCK_RELOCKED,
            }
            let p = compute_pose(&i, &cal, &config(), &NoiseModel::default());
            assert_ne!(p.flags & pose_flags::CLOCK_UNSETTLED, 0, "{relock}");
            assert_ne!(p.flags & pose_flags::QUALITY_MASK, 0);
        }
    }

    #[test]
    fn an_aligned_pose_s_calibration_covariance_is_what_each_error_does_to_it() {
        // Eq 6 reads pitch from η alone: a mount error reaches roll and yaw (through R_SC in
        // eqs 8–10) but not pitch. Each calibration error of 1σ, alone, in the truth the
        // sensor is observed with: the pose's covariance must be the sum of their outer
        // products (first order), here with no instrument noise.
        let u = UncertaintySection {
            theta_x_deg: Some(0.02),
            theta_y_deg: Some(0.02),
            theta_z_deg: Some(0.02),
            inclinometer_zero_eta_deg: Some(0.01),
            inclinometer_zero_theta_deg: Some(0.01),
            ..UncertaintySection::default()
        };
        let nominal = Calibration::paper().with_uncertainty(Some(u)).unwrap();
        let quiet = NoiseModel {
            station_angle_arcsec: 0.0,
            distance_mm: 0.0,
            distance_ppm: 0.0,
            tilt_sigma_deg: 0.0,
            spot_sigma_px: 0.0,
        };
        let truth = ModelPose {
            position_m: Vector3::new(20.0, 1.0, 0.3),
            roll_rad: 0.02,
            pitch_rad: -0.01,
            yaw_rad: (1.0f64).atan2(20.0) + 0.01,
        };
        let mut expected = Matrix6::<f64>::zeros();
        for k in 0..5 {
            let mut m = *nominal.mount();
            let (mut d_eta, mut d_theta) = (0.0, 0.0);
            match k {
                0 => m.theta_x_deg += 0.02,
                1 => m.theta_y_deg += 0.02,
                2 => m.theta_z_deg += 0.02,
                3 => d_eta = 0.01f64.to_radians(),
                _ => d_theta = 0.01f64.to_radians(),
            }
            let mut o = observe(&truth, &nominal.with_mount(m).unwrap()).unwrap();
            o.tilt.eta_rad += d_eta;
            o.tilt.theta_rad += d_theta;
            let mut i = inputs();
            (i.spot.u_px, i.spot.v_px) = (o.spot.u_px, o.spot.v_px);
            let tilt = i.tilt.as_mut().unwrap();
            (tilt.eta_rad, tilt.theta_rad) = (o.tilt.eta_rad, o.tilt.theta_rad);
            let p = compute_pose(&i, &nominal, &config(), &quiet);
            let e = Vector6::new(
                p.position_m[0] - truth.position_m.x,
                p.position_m[1] - truth.position_m.y,
                p.position_m[2] - truth.position_m.z,
                p.roll_rad - truth.roll_rad,
                p.pitch_rad - truth.pitch_rad,
                wrap_pi(p.yaw_rad - truth.yaw_rad),
            );
            expected += e * e.transpose();
        }
        let p = compute_pose(&inputs(), &nominal, &config(), &quiet);
        let got = Matrix6::from_row_slice(&p.covariance);
        for d in 3..6 {
            let (g, x) = (got[(d, d)].sqrt(), expected[(d, d)].sqrt());
            assert!(
                (g - x).abs() <= 0.03 * x,
                "dof {d}: σ {g} rad, the errors' {x} rad"
            );
        }
        assert!(
            (got[(4, 4)].sqrt() - 0.01f64.to_radians()).abs() < 1e-3 * 0.01f64.to_radians(),
            "pitch σ {}°, the η zero's 0.01°",
            got[(4, 4)].sqrt().to_degrees()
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
