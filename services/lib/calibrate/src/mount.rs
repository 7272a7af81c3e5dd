//! Level II (section 4.2): R_SC and the reference point ˢp_r from poses of a rigid bar that
//! carries the sensor and a reference prism, both measured by the station.
//!
//! Start: ˢp_r by least squares on the z rows (eqs 17–19), each pose's yaw from the x/y rows
//! (eqs 20–21, appendix B), R_SC by SVD of the stacked beams (eqs 22–24, a proper rotation).
//! Then Levenberg–Marquardt on eq 25 over (θx, θy, θz, ˢp_r), each pose's yaw recomputed
//! from eq 10 with the current R_SC (the yaw of eqs 20–21 would make R_SC drop out).
//!
//! Weighting. The eq 25 residual of a pose is far from isotropic and its size varies from pose
//! to pose: both prisms' distance errors (1 mm + 1.5 ppm each) lie along nearly the same line
//! of sight and add up to ≈ 1.5 mm there, while across it the residual is 0.1–0.3 mm (1″
//! angles, the inclinometer's 0.005° over the 1.6 m bar). The parameters are not seen alike:
//! θx and θy change the yaw from pose to pose (with the beam's elevation and the roll), which
//! moves the reference point along the line of sight, the noisy direction; the yaw offset θz
//! and ref_x move it along the line of sight in the same way and are told apart only across it
//! (in the vertical, through the pitch), as are ref_y and ref_z. With unit weights
//! `s²(JᵀJ)⁻¹` uses one s (≈ 0.85 mm) for both: over 1000 simulated runs the RMS of
//! (estimate − truth)/σ was 1.74 and 1.70 for θx, θy (σ too small) and 0.27–0.36 for the
//! others (σ too large). By default each pose's residual is therefore whitened: its 3 × 3
//! covariance Σ_i is propagated to first order from the ten raw measurements of the row (sensor
//! prism Hz, V, d; reference prism Hz, V, d; η, θ; u, v; independent, σ from
//! [`InstrumentNoise`]) through the same eq 25 residual (central differences of ±1σ, yaw
//! recomputed), and the fit minimises `Σ e_iᵀ Σ_i⁻¹ e_i` (generalised least squares, Σ_i
//! refreshed at the solution). SSR, s² and J are those of the whitened residuals: s ≈ 1 when the
//! stated noise is right (mean s² 1.001 over 1000 runs, normalised-error RMS 0.98–1.06 for every
//! parameter), and `s²(JᵀJ)⁻¹` stays honest if the noise is right only up to a common factor.
//! The camera calibration is taken as exact: σ are conditional on level I.

use crate::CalibrateError;
use crate::data::RigidRow;
use crate::report::{self, ParameterEstimate, Report};
use indexmap::IndexMap;
use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{DMatrix, DVector, Dyn, Matrix3, Owned, RowVector3, Vector3};
use std::cell::Cell;
use std::time::Instant;
use tspose_model::{
    Calibration, CameraChecks, CameraMount, ModelChecks, PoseError, ReferencePoint, pitch_roll_from_tilt,
    pitch_roll_matrix, rot_z, rotation_from_rpy, rotation_from_rpy_partials, rpy_from_rotation,
    solve_pose_with, yaw_from_beams,
};

/// Report names of the level-II parameters, in fit order.
pub const MOUNT_PARAMETERS: [&str; 6] = [
    "theta_x_deg",
    "theta_y_deg",
    "theta_z_deg",
    "ref_x_m",
    "ref_y_m",
    "ref_z_m",
];

/// Standard uncertainties of the instruments (section 5 and DESIGN.md), used to simulate and
/// to weight level II.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InstrumentNoise {
    /// Each of Hz and V.
    pub station_angle_arcsec: f64,
    /// Slope distance: `distance_mm + distance_ppm · d`.
    pub distance_mm: f64,
    pub distance_ppm: f64,
    /// Each of η and θ.
    pub tilt_deg: f64,
    /// Each image axis.
    pub spot_px: f64,
}

impl InstrumentNoise {
    /// Leica TS15 (1″, 1 mm + 1.5 ppm), the ±15° inclinometer (0.005°), 0.17 px spot.
    pub fn paper() -> Self {
        Self {
            station_angle_arcsec: 1.0,
            distance_mm: 1.0,
            distance_ppm: 1.5,
            tilt_deg: 0.005,
            spot_px: 0.17,
        }
    }

    pub fn angle_sigma_rad(&self) -> f64 {
        (self.station_angle_arcsec / 3600.0).to_radians()
    }

    pub fn distance_sigma_m(&self, slope_distance_m: f64) -> f64 {
        1e-3 * self.distance_mm + 1e-6 * self.distance_ppm * slope_distance_m
    }

    pub fn tilt_sigma_rad(&self) -> f64 {
        self.tilt_deg.to_radians()
    }

    fn is_valid(&self) -> bool {
        let all = [
            self.station_angle_arcsec,
            self.distance_mm,
            self.distance_ppm,
            self.tilt_deg,
            self.spot_px,
        ];
        all.iter().all(|v| v.is_finite() && *v >= 0.0) && all.iter().any(|v| *v > 0.0)
    }
}

impl Default for InstrumentNoise {
    fn default() -> Self {
        Self::paper()
    }
}

/// How the eq 25 residuals are weighted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Weighting {
    /// Whitened by each pose's covariance propagated from this noise (the default).
    InstrumentNoise(InstrumentNoise),
    /// Plain eq 25 (residuals in mm), as in the paper: for comparison only, its σ are not
    /// honest (module docs).
    Unit,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MountOptions {
    /// Iterative 3σ rejection of poses (on the whitened residual norm).
    pub reject_outliers: bool,
    pub weighting: Weighting,
}

impl Default for MountOptions {
    fn default() -> Self {
        Self {
            reject_outliers: true,
            weighting: Weighting::InstrumentNoise(InstrumentNoise::paper()),
        }
    }
}

/// One pose's fixed data: t, the reference prism ᵀp_r, Ry(β)·Rx(γ) from eq 6, ᶜv, ᵀv.
#[derive(Debug, Clone, Copy)]
struct PoseData {
    t: Vector3<f64>,
    reference: Vector3<f64>,
    level: Matrix3<f64>,
    beam_c: Vector3<f64>,
    tv: Vector3<f64>,
}

const ALL_CAMERA_CHECKS: CameraChecks = CameraChecks {
    field_of_view: true,
    image_bounds: true,
};

fn prepare(rows: &[RigidRow], calibration: &Calibration) -> Result<Vec<PoseData>, CalibrateError> {
    rows.iter()
        .enumerate()
        .map(|(index, row)| {
            let problem = |problem: String| CalibrateError::Row { index, problem };
            let obs = &row.observation;
            let (pitch, roll) = pitch_roll_from_tilt(obs.tilt, Some(calibration.tilt_range_rad()))
                .map_err(|e| problem(e.to_string()))?; // eq 6
            let beam_c = calibration
                .camera()
                .unproject(obs.spot, ALL_CAMERA_CHECKS)
                .map_err(|e| problem(e.to_string()))?;
            let t = obs.station.position_m();
            Ok(PoseData {
                t,
                reference: row.reference.position_m(),
                level: pitch_roll_matrix(pitch, roll),
                beam_c,
                tv: t / obs.station.slope_distance_m,
            })
        })
        .collect()
}

/// eqs 17–24 on prepared poses: (R_SC, ˢp_r).
fn linear_estimate(data: &[PoseData]) -> Result<(Matrix3<f64>, Vector3<f64>), CalibrateError> {
    let n = data.len();
    let d_matrix = DMatrix::from_fn(n, 3, |i, k| data[i].level[(2, k)]); // eq 18
    let d_vector = DVector::from_fn(n, |i, _| data[i].reference.z - data[i].t.z);
    let normal = (d_matrix.transpose() * &d_matrix)
        .try_inverse()
        .ok_or_else(|| CalibrateError::Fit("eq 19: the tilts do not determine ˢp_r".into()))?;
    let p = normal * d_matrix.transpose() * d_vector; // eq 19
    let p_r = Vector3::new(p[0], p[1], p[2]);
    let mut h = Matrix3::zeros();
    for (index, pose) in data.iter().enumerate() {
        let yaw = yaw_from_beams(&(pose.level * p_r), &(pose.reference - pose.t)) // eqs 20–21
            .map_err(|e| CalibrateError::Row {
                index,
                problem: e.to_string(),
            })?;
        let r_ts = rot_z(yaw) * pose.level; // eq 5
        h += pose.beam_c * (r_ts.transpose() * pose.tv).transpose(); // eq 23: A·Bᵀ
    }
    let svd = h.svd(true, true);
    let (u, v_t) = svd
        .u
        .zip(svd.v_t)
        .ok_or_else(|| CalibrateError::Fit("eq 24: SVD failed".into()))?;
    let v = v_t.transpose();
    let sign = (v * u.transpose()).determinant().signum();
    let r_sc = v * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, sign)) * u.transpose(); // eq 24
    Ok((r_sc, p_r))
}

/// The linear start of level II (eqs 17–24) with `calibration`'s camera.
pub fn linear_mount_estimate(
    rows: &[RigidRow],
    calibration: &Calibration,
) -> Result<(CameraMount, ReferencePoint), CalibrateError> {
    let (r_sc, p_r) = linear_estimate(&prepare(rows, calibration)?)?;
    Ok((mount_from_rotation(&r_sc), ReferencePoint::from_vector(&p_r)))
}

fn mount_from_rotation(r: &Matrix3<f64>) -> CameraMount {
    let (x, y, z) = rpy_from_rotation(r);
    CameraMount {
        theta_x_deg: x.to_degrees(),
        theta_y_deg: y.to_degrees(),
        theta_z_deg: z.to_degrees(),
    }
}

/// eq 25's residual `R_TS·ˢp_r + t − ᵀp_r` of one row, in metres, with the pose solved by the
/// model (yaw from eq 10 with `calibration`'s R_SC), without validity checks.
pub fn eq25_residual_m(
    row: &RigidRow,
    calibration: &Calibration,
    p_r: &Vector3<f64>,
) -> Result<Vector3<f64>, PoseError> {
    let pose = solve_pose_with(&row.observation, calibration, ModelChecks::ANALYSIS)?.pose;
    Ok(pose.transform_point(p_r) - row.reference.position_m()) // eq 15
}

/// First-order covariance (m²) of one row's eq 25 residual from the instrument noise:
/// central differences of ±1σ in each of the ten raw measurements.
pub fn eq25_covariance_m2(
    row: &RigidRow,
    calibration: &Calibration,
    p_r: &Vector3<f64>,
    noise: &InstrumentNoise,
) -> Result<Matrix3<f64>, PoseError> {
    let angle = noise.angle_sigma_rad();
    let tilt = noise.tilt_sigma_rad();
    let sigmas = [
        angle,
        angle,
        noise.distance_sigma_m(row.observation.station.slope_distance_m),
        angle,
        angle,
        noise.distance_sigma_m(row.reference.slope_distance_m),
        tilt,
        tilt,
        noise.spot_px,
        noise.spot_px,
    ];
    let perturbed = |k: usize, h: f64| {
        let mut r = *row;
        let value = match k {
            0 => &mut r.observation.station.hz_rad,
            1 => &mut r.observation.station.zenith_rad,
            2 => &mut r.observation.station.slope_distance_m,
            3 => &mut r.reference.hz_rad,
            4 => &mut r.reference.zenith_rad,
            5 => &mut r.reference.slope_distance_m,
            6 => &mut r.observation.tilt.eta_rad,
            7 => &mut r.observation.tilt.theta_rad,
            8 => &mut r.observation.spot.u_px,
            _ => &mut r.observation.spot.v_px,
        };
        *value += h;
        r
    };
    let mut cov = Matrix3::zeros();
    for (k, sigma) in sigmas.iter().enumerate() {
        if *sigma == 0.0 {
            continue;
        }
        let plus = eq25_residual_m(&perturbed(k, *sigma), calibration, p_r)?;
        let minus = eq25_residual_m(&perturbed(k, -*sigma), calibration, p_r)?;
        let delta = (plus - minus) / 2.0;
        cov += delta * delta.transpose();
    }
    Ok(cov)
}

/// Parameters: θx, θy, θz (rad, eq 5 order), ˢp_r (m). Residuals: W_i·e_i per pose.
struct MountProblem {
    data: Vec<PoseData>,
    whitening: Vec<Matrix3<f64>>,
    params: DVector<f64>,
    jacobian_calls: Cell<usize>,
}

impl MountProblem {
    fn p_r(&self) -> Vector3<f64> {
        Vector3::new(self.params[3], self.params[4], self.params[5])
    }

    fn r_sc(&self) -> Matrix3<f64> {
        rotation_from_rpy(self.params[0], self.params[1], self.params[2])
    }

    /// eq 10 yaw with the current R_SC, and eq 25's residual.
    fn pose_residual(&self, pose: &PoseData) -> Option<(f64, Vector3<f64>)> {
        let p = pose.level * (self.r_sc() * pose.beam_c); // eq 9
        let yaw = yaw_from_beams(&p, &pose.tv).ok()?; // eq 10
        let e = rot_z(yaw) * (pose.level * self.p_r()) + pose.t - pose.reference; // eq 25
        Some((yaw, e))
    }

    fn raw_residuals_m(&self) -> Option<Vec<Vector3<f64>>> {
        self.data
            .iter()
            .map(|pose| self.pose_residual(pose).map(|(_, e)| e))
            .collect()
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for MountProblem {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, x: &DVector<f64>) {
        self.params.copy_from(x);
    }

    fn params(&self) -> DVector<f64> {
        self.params.clone()
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        let mut r = DVector::zeros(3 * self.data.len());
        for (i, e) in self.raw_residuals_m()?.iter().enumerate() {
            r.fixed_rows_mut::<3>(3 * i).copy_from(&(self.whitening[i] * e));
        }
        Some(r)
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        self.jacobian_calls.set(self.jacobian_calls.get() + 1);
        let partials = rotation_from_rpy_partials(self.params[0], self.params[1], self.params[2]);
        let (r_sc, p_r) = (self.r_sc(), self.p_r());
        let mut j = DMatrix::zeros(3 * self.data.len(), 6);
        for (i, pose) in self.data.iter().enumerate() {
            let p = pose.level * (r_sc * pose.beam_c);
            let yaw = yaw_from_beams(&p, &pose.tv).ok()?;
            let (q, level_p_r) = (pose.tv, pose.level * p_r);
            let num = p.x * q.y - p.y * q.x; // eq 10
            let den = p.x * q.x + p.y * q.y;
            let d_num = RowVector3::new(q.y, -q.x, 0.0);
            let d_den = RowVector3::new(q.x, q.y, 0.0);
            let d_yaw_d_p = (d_num * den - d_den * num) / (num * num + den * den);
            let (s, c) = yaw.sin_cos();
            let d_rot_z = Matrix3::new(-s, -c, 0.0, c, -s, 0.0, 0.0, 0.0, 0.0);
            let d_e_d_yaw = d_rot_z * level_p_r;
            let mut block = DMatrix::<f64>::zeros(3, 6);
            for (k, partial) in partials.iter().enumerate() {
                let d_yaw = (d_yaw_d_p * (pose.level * (partial * pose.beam_c)))[0];
                block.column_mut(k).copy_from(&(d_e_d_yaw * d_yaw));
            }
            block
                .view_mut((0, 3), (3, 3))
                .copy_from(&(rot_z(yaw) * pose.level));
            j.view_mut((3 * i, 0), (3, 6))
                .copy_from(&(self.whitening[i] * block));
        }
        Some(j)
    }
}

fn params_calibration(
    calibration: &Calibration,
    params: &DVector<f64>,
) -> Result<Calibration, CalibrateError> {
    Ok(calibration.with_mount(CameraMount {
        theta_x_deg: params[0].to_degrees(),
        theta_y_deg: params[1].to_degrees(),
        theta_z_deg: params[2].to_degrees(),
    })?)
}

/// Each row's whitening matrix at the given parameters: `L⁻¹` with `Σ = L·Lᵀ` (residuals in
/// units of their σ), or `1000·I` for unit weights (residuals in mm).
fn whitening(
    rows: &[RigidRow],
    calibration: &Calibration,
    params: &DVector<f64>,
    weighting: &Weighting,
) -> Result<Vec<Matrix3<f64>>, CalibrateError> {
    let Weighting::InstrumentNoise(noise) = weighting else {
        return Ok(vec![Matrix3::identity() * 1e3; rows.len()]);
    };
    let at = params_calibration(calibration, params)?;
    let p_r = Vector3::new(params[3], params[4], params[5]);
    rows.iter()
        .enumerate()
        .map(|(index, row)| {
            let problem = |problem: String| CalibrateError::Row { index, problem };
            let cov = eq25_covariance_m2(row, &at, &p_r, noise).map_err(|e| problem(e.to_string()))?;
            cov.cholesky()
                .and_then(|ch| ch.l().try_inverse())
                .ok_or_else(|| problem("the propagated eq 25 covariance is singular".into()))
        })
        .collect()
}

/// Level II: fits R_SC and ˢp_r to the rows with `calibration`'s camera (and tilt range);
/// returns `calibration` with the new `[camera_to_sensor]` and `[reference_point]` (the rest
/// kept) and the report.
pub fn calibrate_mount(
    rows: &[RigidRow],
    calibration: &Calibration,
    options: &MountOptions,
) -> Result<(Calibration, Report), CalibrateError> {
    let started = Instant::now();
    if let Weighting::InstrumentNoise(noise) = &options.weighting
        && !noise.is_valid()
    {
        return Err(CalibrateError::Fit(
            "the instrument noise must be finite, non-negative and not all zero".into(),
        ));
    }
    let n_params = MOUNT_PARAMETERS.len();
    let min_used = n_params / 3 + 2;
    if rows.len() < min_used {
        return Err(CalibrateError::TooFewRows {
            used: rows.len(),
            parameters: n_params,
        });
    }
    let data = prepare(rows, calibration)?;
    let (r_sc, p_r) = linear_estimate(&data)?;
    let (x, y, z) = rpy_from_rotation(&r_sc);
    let mut params = DVector::from_vec(vec![x, y, z, p_r.x, p_r.y, p_r.z]);
    tracing::debug!(
        linear = ?mount_from_rotation(&r_sc),
        ref_m = ?p_r,
        "level II: linear start (eqs 17–24)"
    );
    let weight_passes = match options.weighting {
        Weighting::InstrumentNoise(_) => 2,
        Weighting::Unit => 1,
    };
    let mut used = vec![true; rows.len()];
    let (problem, converged) = loop {
        let used_idx: Vec<usize> = (0..rows.len()).filter(|&i| used[i]).collect();
        let mut outcome = None;
        for _ in 0..weight_passes {
            let weights = whitening(rows, calibration, &params, &options.weighting)?;
            let problem = MountProblem {
                data: used_idx.iter().map(|&i| data[i]).collect(),
                whitening: used_idx.iter().map(|&i| weights[i]).collect(),
                params: params.clone(),
                jacobian_calls: Cell::new(0),
            };
            let (problem, lm) = LevenbergMarquardt::new().minimize(problem);
            if lm.termination.was_usage_issue() || !lm.objective_function.is_finite() {
                return Err(CalibrateError::Fit(format!("{:?}", lm.termination)));
            }
            params.copy_from(&problem.params);
            outcome = Some((problem, lm.termination.was_successful()));
        }
        let (problem, converged) = outcome.unwrap_or_else(|| unreachable!("at least one weighting pass"));
        if !options.reject_outliers {
            break (problem, converged);
        }
        let weights = whitening(rows, calibration, &params, &options.weighting)?;
        let all = MountProblem {
            data: data.clone(),
            whitening: weights,
            params: params.clone(),
            jacobian_calls: Cell::new(0),
        };
        let r = all
            .residuals()
            .ok_or_else(|| CalibrateError::Fit("yaw undefined for a pose".into()))?;
        let norms: Vec<f64> = (0..rows.len()).map(|i| r.fixed_rows::<3>(3 * i).norm()).collect();
        if !report::reject_round(&norms, &mut used, min_used) {
            break (problem, converged);
        }
        tracing::debug!(
            rejected = used.iter().filter(|u| !**u).count(),
            "level II: rejected outliers, refitting"
        );
    };
    let residuals = problem
        .residuals()
        .ok_or_else(|| CalibrateError::Fit("yaw undefined for a pose".into()))?;
    let jacobian = problem
        .jacobian()
        .ok_or_else(|| CalibrateError::Fit("yaw undefined for a pose".into()))?;
    let m = residuals.len();
    let s2 = residuals.norm_squared() / (m - n_params) as f64;
    let cov = report::covariance(&jacobian, s2).ok_or(CalibrateError::RankDeficient)?;

    let p_r = problem.p_r();
    let mount = mount_from_rotation(&problem.r_sc());
    let out = calibration
        .with_mount(mount)?
        .with_reference_point(Some(ReferencePoint::from_vector(&p_r)))?;
    let all = MountProblem {
        data,
        whitening: vec![Matrix3::identity(); rows.len()],
        params: problem.params.clone(),
        jacobian_calls: Cell::new(0),
    };
    let all_e = all
        .raw_residuals_m()
        .ok_or_else(|| CalibrateError::Fit("yaw undefined for a pose".into()))?;
    let n_used = problem.data.len();
    let sum_m2: f64 = all_e
        .iter()
        .zip(&used)
        .filter(|(_, u)| **u)
        .map(|(e, _)| e.norm_squared())
        .sum();
    let rms_m = (sum_m2 / n_used as f64).sqrt();
    let mut parameters = IndexMap::new();
    for (k, name) in MOUNT_PARAMETERS.iter().enumerate() {
        let to_unit = if k < 3 { 180.0 / std::f64::consts::PI } else { 1.0 };
        parameters.insert(
            name.to_string(),
            ParameterEstimate {
                value: problem.params[k] * to_unit,
                sigma: cov[(k, k)].sqrt() * to_unit,
            },
        );
    }
    let rejected: Vec<usize> = (0..rows.len()).filter(|&i| !used[i]).collect();
    let report = Report {
        rms_px: None,
        rms_urad: Some(rms_m / p_r.norm() * 1e6),
        rms_mm: Some(rms_m * 1e3),
        n_used,
        n_rejected: rejected.len(),
        rejected,
        parameters,
        correlation: report::correlation(&cov),
        iterations: problem.jacobian_calls.get(),
        converged,
        sigma0: s2.sqrt(),
        weighting: match options.weighting {
            Weighting::InstrumentNoise(_) => "instrument noise (per-pose eq 25 covariance, whitened)".into(),
            Weighting::Unit => "unit (eq 25 in mm)".into(),
        },
        fit_time_s: started.elapsed().as_secs_f64(),
        residuals: all_e
            .iter()
            .map(|e| (e * 1e3).iter().copied().collect())
            .collect(),
    };
    Ok((out, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{CALIBRATION_STREAM, RigidBodyScene, default_rigid_truth, simulate_rigid_body};
    use levenberg_marquardt::differentiate_numerically;

    fn rows(n: usize, seed: u64, noise: &InstrumentNoise) -> Vec<RigidRow> {
        simulate_rigid_body(
            &default_rigid_truth(),
            &RigidBodyScene::default(),
            noise,
            n,
            seed,
            CALIBRATION_STREAM,
        )
        .unwrap()
    }

    fn truth_values() -> [f64; 6] {
        let t = default_rigid_truth();
        let (m, p) = (t.mount(), t.reference_point().unwrap());
        [m.theta_x_deg, m.theta_y_deg, m.theta_z_deg, p.x_m, p.y_m, p.z_m]
    }

    fn problem_at_truth(rows: &[RigidRow]) -> MountProblem {
        let truth = default_rigid_truth();
        let v = truth_values();
        let params = DVector::from_vec(vec![
            v[0].to_radians(),
            v[1].to_radians(),
            v[2].to_radians(),
            v[3],
            v[4],
            v[5],
        ]);
        let whitening = whitening(
            rows,
            &truth,
            &params,
            &Weighting::InstrumentNoise(InstrumentNoise::paper()),
        )
        .unwrap();
        MountProblem {
            data: prepare(rows, &truth).unwrap(),
            whitening,
            params,
            jacobian_calls: Cell::new(0),
        }
    }

    #[test]
    fn fast_residual_is_the_model_residual() {
        let rows = rows(20, 4, &InstrumentNoise::paper());
        let problem = problem_at_truth(&rows);
        let truth = default_rigid_truth();
        let p_r = truth.reference_point().unwrap().vector();
        for (e, row) in problem.raw_residuals_m().unwrap().iter().zip(&rows) {
            let model = eq25_residual_m(row, &truth, &p_r).unwrap();
            assert!((e - model).norm() < 1e-12, "{e} vs {model}");
        }
    }

    #[test]
    fn analytic_jacobian_matches_numerical() {
        let rows = rows(30, 5, &InstrumentNoise::paper());
        let mut problem = problem_at_truth(&rows);
        let analytic = problem.jacobian().unwrap();
        let numeric = differentiate_numerically(&mut problem).unwrap();
        for (k, name) in MOUNT_PARAMETERS.iter().enumerate() {
            let (a, n) = (analytic.column(k), numeric.column(k));
            assert!(
                (a - n).norm() <= 1e-6 * n.norm(),
                "column {k} ({name}): {} vs {}",
                a.norm(),
                n.norm()
            );
        }
    }

    #[test]
    fn propagated_covariance_is_long_along_the_line_of_sight() {
        let rows = rows(10, 6, &InstrumentNoise::paper());
        let truth = default_rigid_truth();
        let p_r = truth.reference_point().unwrap().vector();
        for row in &rows {
            let cov = eq25_covariance_m2(row, &truth, &p_r, &InstrumentNoise::paper()).unwrap();
            let los = row.observation.station.position_m().normalize();
            let along_mm = (los.transpose() * cov * los)[0].sqrt() * 1e3;
            // Two distances of 1 mm + 1.5 ppm: ≈ √2 · 1.03 mm.
            assert!((1.40..1.55).contains(&along_mm), "{along_mm}");
            let up = Vector3::<f64>::z();
            let vertical_mm = (up.transpose() * cov * up)[0].sqrt() * 1e3;
            assert!(vertical_mm < 0.5, "{vertical_mm}");
        }
    }

    #[test]
    fn linear_start_is_close_and_proper() {
        let rows = rows(125, 7, &InstrumentNoise::paper());
        let (mount, p_r) = linear_mount_estimate(&rows, &default_rigid_truth()).unwrap();
        let t = truth_values();
        assert!((mount.theta_x_deg - t[0]).abs() < 1.0, "{mount:?}");
        assert!((mount.theta_y_deg - t[1]).abs() < 1.0, "{mount:?}");
        assert!((mount.theta_z_deg - t[2]).abs() < 1.0, "{mount:?}");
        assert!(
            (p_r.vector() - Vector3::new(t[3], t[4], t[5])).norm() < 0.01,
            "{p_r:?}"
        );
        assert!((mount.rotation().determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn noise_free_data_give_the_truth() {
        let zero = InstrumentNoise {
            station_angle_arcsec: 0.0,
            distance_mm: 0.0,
            distance_ppm: 0.0,
            tilt_deg: 0.0,
            spot_px: 0.0,
        };
        let rows = rows(40, 8, &zero);
        let start = Calibration::paper().with_mount(CameraMount::ideal()).unwrap();
        let options = MountOptions {
            weighting: Weighting::Unit,
            ..MountOptions::default()
        };
        let (cal, report) = calibrate_mount(&rows, &start, &options).unwrap();
        assert!(report.rms_mm.unwrap() < 1e-6, "{report:?}");
        let t = truth_values();
        let m = cal.mount();
        assert!((m.theta_x_deg - t[0]).abs() < 1e-7 && (m.theta_z_deg - t[2]).abs() < 1e-7);
        assert!((cal.reference_point().unwrap().y_m - t[4]).abs() < 1e-9);
        assert_eq!(cal.camera(), Calibration::paper().camera());
    }

    #[test]
    fn recovers_the_truth_within_three_sigma() {
        let rows = rows(125, 9, &InstrumentNoise::paper());
        let start = Calibration::paper().with_mount(CameraMount::ideal()).unwrap();
        let (cal, report) = calibrate_mount(&rows, &start, &MountOptions::default()).unwrap();
        assert!(report.converged, "{report:?}");
        assert!((0.8..1.2).contains(&report.sigma0), "s = {}", report.sigma0);
        for (name, truth) in MOUNT_PARAMETERS.iter().zip(truth_values()) {
            let e = report.parameter(name).unwrap();
            assert!(
                (e.value - truth).abs() < 3.0 * e.sigma,
                "{name}: {} ± {} vs {truth}",
                e.value,
                e.sigma
            );
        }
        assert!(cal.reference_point().is_some());
        let json: serde_json::Value = serde_json::from_str(&report.to_json_pretty()).unwrap();
        assert!(json["rms_px"].is_null() && json["rms_mm"].as_f64().unwrap() > 0.5);
        assert_eq!(
            json["parameters"]["ref_y_m"]["value"].as_f64(),
            Some(cal.reference_point().unwrap().y_m)
        );
    }

    #[test]
    fn injected_outliers_are_rejected() {
        use rand::{Rng, SeedableRng};
        let mut rows = rows(125, 10, &InstrumentNoise::paper());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(77);
        let mut injected: Vec<usize> = rand::seq::index::sample(&mut rng, rows.len(), 7).into_vec();
        injected.sort_unstable();
        for &i in &injected {
            // A reference prism mis-measured by 15–40 mm in a random direction.
            let offset = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            )
            .normalize()
                * rng.random_range(0.015..0.040);
            let p = rows[i].reference.position_m() + offset;
            rows[i].reference = tspose_model::StationMeasurement::from_position_m(&p);
        }
        let start = Calibration::paper();
        let (_, report) = calibrate_mount(&rows, &start, &MountOptions::default()).unwrap();
        for i in &injected {
            assert!(report.rejected.contains(i), "row {i} kept: {:?}", report.rejected);
        }
        assert!(report.n_rejected <= injected.len() + 2, "{:?}", report.rejected);
        for (name, truth) in MOUNT_PARAMETERS.iter().zip(truth_values()) {
            let e = report.parameter(name).unwrap();
            assert!((e.value - truth).abs() < 3.0 * e.sigma, "{name}");
        }
    }

    #[test]
    fn bad_rows_are_named() {
        let mut rows = rows(20, 11, &InstrumentNoise::paper());
        rows[7].observation.spot.u_px = 2000.0;
        let e = calibrate_mount(&rows, &Calibration::paper(), &MountOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("data row 7"), "{e}");
    }
}
