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
//!
//! Variance components (the default, [`Weighting::Estimated`]). The stated noise is only a
//! start: `Σ_i = Σ_k f_k Q_ik` with one factor per [`NoiseGroup`] (station angles, station
//! distance, inclinometer, spot) and Q_ik the group's part of the propagation above. After each
//! fit, `f_k ← f_k · λ_k` with Helmert's `H λ = q` (Förstner's `λ_k = q_k / r_k` if that gives
//! a factor ≤ 0; [`VceStatistics`]), then re-weight and refit,
//! until every factor moves by < 1e-3 (at most [`MAX_VCE_ITERATIONS`]). `Cov(f/f) ≈ 2 H⁻¹`
//! gives each σ its uncertainty and decides estimability: a group with σ(f)/f > 0.5, no
//! redundancy, or still moving after the last iteration keeps its assumed σ, with a message.
//! The spot is such a group in the simulated set-up: 0.17 px is ≈ 0.05 mm at the reference
//! point against ≈ 1 mm from the station, a redundancy share of ≈ 0.2–0.5 of m − n ≈ 369 (its
//! σ comes from level I, [`crate::report::Report::pixel_sigma_px`]).

use crate::CalibrateError;
use crate::data::RigidRow;
use crate::report::{self, NoiseGroupEstimate, NoiseKeys, NoiseReport, ParameterEstimate, Report};
use indexmap::IndexMap;
use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{DMatrix, DVector, Dyn, Matrix3, Owned, RowVector3, Vector3};
use std::cell::Cell;
use std::time::Instant;
use tspose_model::{
    Calibration, CameraChecks, CameraMount, ModelChecks, NoiseSection, PoseError, ReferencePoint,
    UncertaintySection, pitch_roll_from_tilt, pitch_roll_matrix, rot_z, rotation_from_rpy,
    rotation_from_rpy_partials, rpy_from_rotation, solve_pose_with, yaw_from_beams,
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

/// The noise groups of level II's variance component estimation, in factor order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoiseGroup {
    /// Hz and V of both prisms.
    StationAngle,
    /// Slope distance of both prisms (the mm and ppm parts scale together).
    StationDistance,
    /// η and θ.
    Tilt,
    /// u and v.
    Spot,
}

impl NoiseGroup {
    pub const ALL: [NoiseGroup; 4] = [
        NoiseGroup::StationAngle,
        NoiseGroup::StationDistance,
        NoiseGroup::Tilt,
        NoiseGroup::Spot,
    ];

    pub fn name(self) -> &'static str {
        match self {
            NoiseGroup::StationAngle => "station_angle",
            NoiseGroup::StationDistance => "station_distance",
            NoiseGroup::Tilt => "tilt",
            NoiseGroup::Spot => "spot",
        }
    }

    /// The unit of the group's σ in the report (distance: at the set's median distance).
    pub fn unit(self) -> &'static str {
        match self {
            NoiseGroup::StationAngle => "arcsec",
            NoiseGroup::StationDistance => "mm",
            NoiseGroup::Tilt => "deg",
            NoiseGroup::Spot => "px",
        }
    }
}

/// The group of each of the ten raw measurements of a row, in [`eq25_covariance_m2`] order.
const MEASUREMENT_GROUP: [usize; 10] = [0, 0, 1, 0, 0, 1, 2, 2, 3, 3];

impl InstrumentNoise {
    /// Each group's σ multiplied by `sqrt(f_k)` (factors in [`NoiseGroup::ALL`] order).
    pub fn scaled(&self, variance_factors: &[f64; 4]) -> Self {
        let k: Vec<f64> = variance_factors.iter().map(|f| f.sqrt()).collect();
        Self {
            station_angle_arcsec: self.station_angle_arcsec * k[0],
            distance_mm: self.distance_mm * k[1],
            distance_ppm: self.distance_ppm * k[1],
            tilt_deg: self.tilt_deg * k[2],
            spot_px: self.spot_px * k[3],
        }
    }

    /// A group's σ in its report unit ([`NoiseGroup::unit`]), distance at `distance_m`.
    pub fn group_sigma(&self, group: NoiseGroup, distance_m: f64) -> f64 {
        match group {
            NoiseGroup::StationAngle => self.station_angle_arcsec,
            NoiseGroup::StationDistance => 1e3 * self.distance_sigma_m(distance_m),
            NoiseGroup::Tilt => self.tilt_deg,
            NoiseGroup::Spot => self.spot_px,
        }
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
    /// Variance component estimation (the default): starts from this noise, estimates one
    /// variance factor per [`NoiseGroup`] from the residuals and whitens by the result.
    Estimated(InstrumentNoise),
    /// Whitened by each pose's covariance propagated from this noise, kept fixed.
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
            weighting: Weighting::Estimated(InstrumentNoise::paper()),
        }
    }
}

impl Weighting {
    fn noise(&self) -> Option<&InstrumentNoise> {
        match self {
            Weighting::Estimated(n) | Weighting::InstrumentNoise(n) => Some(n),
            Weighting::Unit => None,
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
    Ok(eq25_group_covariances_m2(row, calibration, p_r, noise)?
        .iter()
        .sum())
}

/// [`eq25_covariance_m2`] split by [`NoiseGroup`]: `Σ_i = Σ_k Q_ik`.
pub fn eq25_group_covariances_m2(
    row: &RigidRow,
    calibration: &Calibration,
    p_r: &Vector3<f64>,
    noise: &InstrumentNoise,
) -> Result<[Matrix3<f64>; 4], PoseError> {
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
    let mut cov = [Matrix3::zeros(); 4];
    for (k, sigma) in sigmas.iter().enumerate() {
        if *sigma == 0.0 {
            continue;
        }
        let plus = eq25_residual_m(&perturbed(k, *sigma), calibration, p_r)?;
        let minus = eq25_residual_m(&perturbed(k, -*sigma), calibration, p_r)?;
        let delta = (plus - minus) / 2.0;
        cov[MEASUREMENT_GROUP[k]] += delta * delta.transpose();
    }
    Ok(cov)
}

/// The residual statistics of one variance component estimation step (Förstner 1979, Koch),
/// on whitened residuals `w = L⁻¹e`, Jacobian `A = L⁻¹J` and `C_ik = L_i⁻¹ f_k Q_ik L_i⁻ᵀ`
/// (Σ_k C_ik = I): with `P = I − A (AᵀA)⁻¹ Aᵀ`,
/// `q_k = Σ_i w_iᵀ C_ik w_i` (= vᵀWΣ_kWv), `r_k = tr(C_k P)` (redundancy share, Σ r_k = m − n),
/// `H_kl = tr(C_k P C_l P)`: E q = H·1, Cov q = 2H, so `f_k ← f_k q_k / r_k` and
/// `Cov(f/f) ≈ 2 H⁻¹` at the fixed point.
#[derive(Debug, Clone, PartialEq)]
pub struct VceStatistics {
    pub q: [f64; 4],
    pub r: [f64; 4],
    pub h: [[f64; 4]; 4],
}

pub fn vce_statistics(a: &DMatrix<f64>, w: &DVector<f64>, c: &[[Matrix3<f64>; 4]]) -> Option<VceStatistics> {
    let m = a.nrows();
    if m != w.len() || m != 3 * c.len() {
        return None;
    }
    let n_inv = report::covariance(a, 1.0)?;
    let p = DMatrix::<f64>::identity(m, m) - a * n_inv * a.transpose();
    let mut q = [0.0; 4];
    let mut cp: Vec<DMatrix<f64>> = vec![DMatrix::zeros(m, m); 4];
    for (i, ci) in c.iter().enumerate() {
        let wi = w.fixed_rows::<3>(3 * i);
        let rows = p.rows(3 * i, 3);
        for k in 0..4 {
            q[k] += (wi.transpose() * ci[k] * wi)[0];
            cp[k].rows_mut(3 * i, 3).copy_from(&(ci[k] * rows));
        }
    }
    let mut r = [0.0; 4];
    let mut h = [[0.0; 4]; 4];
    for k in 0..4 {
        r[k] = cp[k].trace();
        for l in k..4 {
            let v = cp[k].dot(&cp[l].transpose()); // tr(C_k P C_l P)
            h[k][l] = v;
            h[l][k] = v;
        }
    }
    Some(VceStatistics { q, r, h })
}

/// `2 (H⁻¹)` restricted to the `active` groups: the variances of their relative factors.
fn relative_factor_variances(h: &[[f64; 4]; 4], active: &[bool; 4]) -> Option<[f64; 4]> {
    let idx: Vec<usize> = (0..4).filter(|&k| active[k]).collect();
    let sub = DMatrix::from_fn(idx.len(), idx.len(), |a, b| h[idx[a]][idx[b]]);
    let inv = sub.try_inverse()?;
    let mut out = [f64::NAN; 4];
    for (a, &k) in idx.iter().enumerate() {
        out[k] = 2.0 * inv[(a, a)];
    }
    Some(out)
}

/// Least used poses to estimate variance factors at all.
pub const MIN_VCE_POSES: usize = 20;
/// Variance component iterations (each a re-weighted fit) at most.
pub const MAX_VCE_ITERATIONS: usize = 20;
/// Relative change of every factor below which the estimation has converged.
const VCE_TOLERANCE: f64 = 1e-3;
/// A group whose relative factor the data give with σ(f)/f above this keeps its assumed σ.
pub const MAX_RELATIVE_FACTOR_SIGMA: f64 = 0.5;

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

/// Each row's eq 25 covariance split by group at the given parameters and assumed noise.
fn group_covariances(
    rows: &[RigidRow],
    calibration: &Calibration,
    params: &DVector<f64>,
    noise: &InstrumentNoise,
) -> Result<Vec<[Matrix3<f64>; 4]>, CalibrateError> {
    let at = params_calibration(calibration, params)?;
    let p_r = Vector3::new(params[3], params[4], params[5]);
    rows.iter()
        .enumerate()
        .map(|(index, row)| {
            eq25_group_covariances_m2(row, &at, &p_r, noise).map_err(|e| CalibrateError::Row {
                index,
                problem: e.to_string(),
            })
        })
        .collect()
}

/// Each row's whitening matrix `L⁻¹` with `Σ_i = Σ_k f_k Q_ik = L·Lᵀ` (residuals in units of
/// their σ), or `1000·I` for unit weights (`groups` `None`: residuals in mm).
fn whitening(
    groups: Option<&[[Matrix3<f64>; 4]]>,
    factors: &[f64; 4],
    n_rows: usize,
) -> Result<Vec<Matrix3<f64>>, CalibrateError> {
    let Some(groups) = groups else {
        return Ok(vec![Matrix3::identity() * 1e3; n_rows]);
    };
    groups
        .iter()
        .enumerate()
        .map(|(index, q)| {
            let cov: Matrix3<f64> = q.iter().zip(factors).map(|(q, f)| q * *f).sum();
            cov.cholesky()
                .and_then(|ch| ch.l().try_inverse())
                .ok_or_else(|| CalibrateError::Row {
                    index,
                    problem: "the propagated eq 25 covariance is singular".into(),
                })
        })
        .collect()
}

/// `C_ik = L_i⁻¹ f_k Q_ik L_i⁻ᵀ` of one row.
fn whitened_groups(l_inv: &Matrix3<f64>, q: &[Matrix3<f64>; 4], factors: &[f64; 4]) -> [Matrix3<f64>; 4] {
    std::array::from_fn(|k| l_inv * (q[k] * factors[k]) * l_inv.transpose())
}

/// Holds (one at a time, the worst first) the active groups the data cannot resolve: no
/// redundancy share, or σ(f)/f from `2 H⁻¹` above [`MAX_RELATIVE_FACTOR_SIGMA`].
fn hold_unresolved(stats: &VceStatistics, held: &mut [Option<String>; 4]) {
    loop {
        let active: [bool; 4] = std::array::from_fn(|k| held[k].is_none());
        if !active.iter().any(|a| *a) {
            return;
        }
        let variances = relative_factor_variances(&stats.h, &active).unwrap_or([f64::INFINITY; 4]);
        let worst = (0..4)
            .filter(|&k| active[k])
            .map(|k| {
                let rel = if stats.r[k] > 1e-9 {
                    variances[k].sqrt()
                } else {
                    f64::INFINITY
                };
                (k, if rel.is_nan() { f64::INFINITY } else { rel })
            })
            .max_by(|a, b| a.1.total_cmp(&b.1));
        match worst {
            Some((k, rel)) if !(rel <= MAX_RELATIVE_FACTOR_SIGMA) => {
                held[k] = Some(format!(
                    "not estimable: the data give its variance factor only to σ(f)/f = {rel:.2} \
                     (> {MAX_RELATIVE_FACTOR_SIGMA}; redundancy share {:.1})",
                    stats.r[k]
                ));
            }
            _ => return,
        }
    }
}

/// The relative factors λ of one step (1 for held groups): Helmert's `H λ = q` over the
/// active groups (Newton-like), or Förstner's `λ_k = q_k / r_k` when that has a factor ≤ 0.
/// Both stop at the same point, q = r.
fn factor_step(stats: &VceStatistics, held: &[Option<String>; 4]) -> [f64; 4] {
    let idx: Vec<usize> = (0..4).filter(|&k| held[k].is_none()).collect();
    let mut lambda = [1.0; 4];
    let h = DMatrix::from_fn(idx.len(), idx.len(), |a, b| stats.h[idx[a]][idx[b]]);
    let q = DVector::from_fn(idx.len(), |a, _| stats.q[idx[a]]);
    if let Some(l) = h.lu().solve(&q)
        && l.iter().all(|v| *v > 0.0 && v.is_finite())
    {
        for (a, &k) in idx.iter().enumerate() {
            lambda[k] = l[a];
        }
    } else {
        for &k in &idx {
            lambda[k] = stats.q[k] / stats.r[k]; // f_k ← f_k q_k / r_k
        }
    }
    lambda
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    match n {
        0 => f64::NAN,
        _ if n % 2 == 1 => values[n / 2],
        _ => 0.5 * (values[n / 2 - 1] + values[n / 2]),
    }
}

fn fit(
    data: &[PoseData],
    used_idx: &[usize],
    weights: &[Matrix3<f64>],
    params: &DVector<f64>,
) -> Result<(MountProblem, bool), CalibrateError> {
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
    let ok = lm.termination.was_successful();
    Ok((problem, ok))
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
    if let Some(noise) = options.weighting.noise()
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
    let noise = options.weighting.noise().copied();
    let estimate = matches!(options.weighting, Weighting::Estimated(_));
    let undefined = || CalibrateError::Fit("yaw undefined for a pose".into());
    let mut factors = [1.0f64; 4];
    let mut held: [Option<String>; 4] = Default::default();
    if let Some(noise) = &noise {
        for (k, group) in NoiseGroup::ALL.iter().enumerate() {
            if noise.group_sigma(*group, 1.0) == 0.0 {
                held[k] = Some("its assumed σ is zero".into());
            }
        }
    }
    let mut vce_iterations = 0;
    let mut vce_converged = !estimate;
    let mut last_stats: Option<VceStatistics> = None;
    let mut used = vec![true; rows.len()];
    let (problem, converged) = loop {
        let used_idx: Vec<usize> = (0..rows.len()).filter(|&i| used[i]).collect();
        if estimate && used_idx.len() < MIN_VCE_POSES {
            for h in held.iter_mut().filter(|h| h.is_none()) {
                *h = Some(format!("too few poses ({} < {MIN_VCE_POSES})", used_idx.len()));
            }
        }
        let mut groups = None;
        let (mut pass, mut round_iterations, mut finish) = (0, 0, false);
        let (problem, converged) = loop {
            // Q_ik at the start and at the first solution; later passes move the parameters
            // by noise-sized amounts only.
            if pass < 2
                && let Some(noise) = &noise
            {
                groups = Some(group_covariances(rows, calibration, &params, noise)?);
            }
            let weights = whitening(groups.as_deref(), &factors, rows.len())?;
            let (problem, ok) = fit(&data, &used_idx, &weights, &params)?;
            params.copy_from(&problem.params);
            pass += 1;
            let Some(g) = &groups else {
                break (problem, ok); // unit weights: one pass
            };
            let c: Vec<_> = used_idx
                .iter()
                .map(|&i| whitened_groups(&weights[i], &g[i], &factors))
                .collect();
            let a = problem.jacobian().ok_or_else(undefined)?;
            let w = problem.residuals().ok_or_else(undefined)?;
            let stats = vce_statistics(&a, &w, &c).ok_or(CalibrateError::RankDeficient)?;
            let estimating = estimate && !finish && held.iter().any(Option::is_none);
            if !estimating {
                last_stats = Some(stats);
                if pass < 2 {
                    continue;
                }
                break (problem, ok);
            }
            hold_unresolved(&stats, &mut held);
            vce_iterations += 1;
            round_iterations += 1;
            let mut change = 0.0f64;
            let lambda = factor_step(&stats, &held);
            for k in 0..4 {
                if held[k].is_some() {
                    if factors[k] != 1.0 {
                        factors[k] = 1.0; // newly held: back to the assumed σ
                        change = f64::INFINITY;
                    }
                    continue;
                }
                if !(factors[k] * lambda[k] > 1e-6) {
                    held[k] = Some("not estimable: its variance factor vanished".into());
                    factors[k] = 1.0;
                    change = f64::INFINITY;
                    continue;
                }
                factors[k] *= lambda[k];
                change = change.max((lambda[k] - 1.0).abs());
            }
            last_stats = Some(stats);
            tracing::debug!(?factors, change, "level II: variance component iteration");
            if change < VCE_TOLERANCE {
                vce_converged = true;
                break (problem, ok);
            }
            if round_iterations >= MAX_VCE_ITERATIONS {
                vce_converged = false;
                for k in 0..4 {
                    if held[k].is_none() && (lambda[k] - 1.0).abs() > 10.0 * VCE_TOLERANCE {
                        held[k] = Some(format!(
                            "not estimable: its variance factor still moved by {:.1} % after \
                             {MAX_VCE_ITERATIONS} iterations",
                            100.0 * (lambda[k] - 1.0).abs()
                        ));
                        factors[k] = 1.0;
                    }
                }
                finish = true; // one more fit at the final factors
            }
        };
        if !options.reject_outliers {
            break (problem, converged);
        }
        let weights = whitening(groups.as_deref(), &factors, rows.len())?;
        let all = MountProblem {
            data: data.clone(),
            whitening: weights,
            params: params.clone(),
            jacobian_calls: Cell::new(0),
        };
        let r = all.residuals().ok_or_else(undefined)?;
        let norms: Vec<f64> = (0..rows.len()).map(|i| r.fixed_rows::<3>(3 * i).norm()).collect();
        if !report::reject_round(&norms, &mut used, min_used) {
            break (problem, converged);
        }
        tracing::debug!(
            rejected = used.iter().filter(|u| !**u).count(),
            "level II: rejected outliers, refitting"
        );
    };
    let noise_report = noise.map(|noise| {
        let median_distance_m = median(
            rows.iter()
                .zip(&used)
                .filter(|(_, u)| **u)
                .flat_map(|(r, _)| {
                    [
                        r.observation.station.slope_distance_m,
                        r.reference.slope_distance_m,
                    ]
                })
                .collect(),
        );
        let active: [bool; 4] = std::array::from_fn(|k| estimate && held[k].is_none());
        let variances = last_stats
            .as_ref()
            .and_then(|s| relative_factor_variances(&s.h, &active))
            .unwrap_or([f64::NAN; 4]);
        let weighted = noise.scaled(&factors);
        let groups = NoiseGroup::ALL
            .iter()
            .enumerate()
            .map(|(k, group)| {
                let sigma = weighted.group_sigma(*group, median_distance_m);
                NoiseGroupEstimate {
                    group: group.name().into(),
                    unit: group.unit().into(),
                    assumed_sigma: noise.group_sigma(*group, median_distance_m),
                    sigma,
                    sigma_uncertainty: active[k].then(|| 0.5 * sigma * variances[k].sqrt()),
                    variance_factor: factors[k],
                    redundancy: last_stats.as_ref().map_or(f64::NAN, |s| s.r[k]),
                    estimated: active[k],
                    message: if estimate { held[k].clone() } else { None },
                }
            })
            .collect();
        NoiseReport {
            estimated: active.iter().any(|a| *a),
            iterations: vce_iterations,
            converged: vce_converged || !active.iter().any(|a| *a), // nothing to iterate
            median_distance_m,
            groups,
            instrument: NoiseKeys {
                station_angle_arcsec: weighted.station_angle_arcsec,
                distance_mm: weighted.distance_mm,
                distance_ppm: weighted.distance_ppm,
                tilt_sigma_deg: weighted.tilt_deg,
                spot_sigma_px: weighted.spot_px,
            },
        }
    });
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
        pixel_sigma_px: None,
        weighting: match options.weighting {
            Weighting::Estimated(_) => {
                "estimated instrument noise (variance components, per-pose eq 25 covariance, whitened)".into()
            }
            Weighting::InstrumentNoise(_) => "instrument noise (per-pose eq 25 covariance, whitened)".into(),
            Weighting::Unit => "unit (eq 25 in mm)".into(),
        },
        noise: noise_report,
        fit_time_s: started.elapsed().as_secs_f64(),
        residuals: all_e
            .iter()
            .map(|e| (e * 1e3).iter().copied().collect())
            .collect(),
    };
    let out = out
        .with_noise(report.noise.as_ref().and_then(noise_section))?
        .with_uncertainty(Some(uncertainty_section(&report)))?;
    Ok((out, report))
}

/// The `[noise]` of the calibration file: the σ of the groups the data estimated (a group
/// that kept its assumed σ is no finding and is left to the fusion's own setting).
pub fn noise_section(noise: &NoiseReport) -> Option<NoiseSection> {
    let estimated = |group: NoiseGroup| {
        noise
            .groups
            .iter()
            .any(|g| g.group == group.name() && g.estimated)
    };
    let n = &noise.instrument;
    let when = |group: NoiseGroup, v: f64| estimated(group).then_some(v);
    let section = NoiseSection {
        station_angle_arcsec: when(NoiseGroup::StationAngle, n.station_angle_arcsec),
        distance_mm: when(NoiseGroup::StationDistance, n.distance_mm),
        distance_ppm: when(NoiseGroup::StationDistance, n.distance_ppm),
        tilt_sigma_deg: when(NoiseGroup::Tilt, n.tilt_sigma_deg),
        spot_sigma_px: when(NoiseGroup::Spot, n.spot_sigma_px),
    };
    (section != NoiseSection::default()).then_some(section)
}

/// The `[uncertainty]` of the calibration file: σ of the fitted mount angles and reference point.
pub fn uncertainty_section(report: &Report) -> UncertaintySection {
    let sigma = |name: &str| report.parameter(name).map(|p| p.sigma);
    UncertaintySection {
        theta_x_deg: sigma("theta_x_deg"),
        theta_y_deg: sigma("theta_y_deg"),
        theta_z_deg: sigma("theta_z_deg"),
        reference_x_m: sigma("ref_x_m"),
        reference_y_m: sigma("ref_y_m"),
        reference_z_m: sigma("ref_z_m"),
        // Level II does not fit the inclinometer's zero offsets.
        ..UncertaintySection::default()
    }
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
        let groups = group_covariances(rows, &truth, &params, &InstrumentNoise::paper()).unwrap();
        let whitening = whitening(Some(&groups), &[1.0; 4], rows.len()).unwrap();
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
    fn group_covariances_add_up_to_the_covariance() {
        let rows = rows(5, 12, &InstrumentNoise::paper());
        let truth = default_rigid_truth();
        let p_r = truth.reference_point().unwrap().vector();
        let noise = InstrumentNoise::paper();
        for row in &rows {
            let groups = eq25_group_covariances_m2(row, &truth, &p_r, &noise).unwrap();
            let total = eq25_covariance_m2(row, &truth, &p_r, &noise).unwrap();
            assert!((groups.iter().sum::<Matrix3<f64>>() - total).norm() < 1e-15);
            // Doubling one group's σ quadruples its part (first order).
            let scaled = noise.scaled(&[1.0, 4.0, 1.0, 1.0]);
            let g4 = eq25_group_covariances_m2(row, &truth, &p_r, &scaled).unwrap();
            assert!((g4[1] - groups[1] * 4.0).norm() < 1e-6 * groups[1].norm());
            assert!((g4[0] - groups[0]).norm() < 1e-15);
        }
    }

    #[test]
    fn redundancy_shares_add_up_to_the_redundancy() {
        let rows = rows(60, 13, &InstrumentNoise::paper());
        let mut problem = problem_at_truth(&rows);
        let truth = default_rigid_truth();
        let groups = group_covariances(&rows, &truth, &problem.params, &InstrumentNoise::paper()).unwrap();
        let c: Vec<_> = groups
            .iter()
            .zip(&problem.whitening)
            .map(|(g, w)| whitened_groups(w, g, &[1.0; 4]))
            .collect();
        for ci in &c {
            assert!((ci.iter().sum::<Matrix3<f64>>() - Matrix3::identity()).norm() < 1e-9);
        }
        let (fitted, _) =
            LevenbergMarquardt::new().minimize(std::mem::replace(&mut problem, problem_at_truth(&rows)));
        let stats = vce_statistics(&fitted.jacobian().unwrap(), &fitted.residuals().unwrap(), &c).unwrap();
        let total: f64 = stats.r.iter().sum();
        assert!((total - (3.0 * 60.0 - 6.0)).abs() < 1e-6, "{:?}", stats.r);
        for k in 0..4 {
            let row_sum: f64 = stats.h[k].iter().sum();
            assert!(
                (row_sum - stats.r[k]).abs() < 1e-6 * stats.r[k].max(1.0),
                "H·1 = r"
            );
        }
        // 0.17 px is ≈ 0.05 mm at the reference point: the spot has next to no share.
        assert!(
            stats.r[..3].iter().all(|r| *r > 10.0) && stats.r[3] < 1.0,
            "{:?}",
            stats.r
        );
    }

    #[test]
    fn estimates_a_noise_unlike_the_assumed_one() {
        let true_noise = InstrumentNoise {
            station_angle_arcsec: 2.0,
            distance_mm: 0.3,
            distance_ppm: 1.5,
            tilt_deg: 0.01,
            spot_px: 0.3,
        };
        let rows = rows(125, 14, &true_noise);
        let (_, report) = calibrate_mount(&rows, &Calibration::paper(), &MountOptions::default()).unwrap();
        let noise = report.noise.as_ref().unwrap();
        assert!(noise.estimated && noise.converged, "{noise:?}");
        assert!((0.9..1.1).contains(&report.sigma0), "s = {}", report.sigma0);
        let spot = &noise.groups[3];
        assert!(!spot.estimated && spot.message.as_deref().unwrap().contains("not estimable"));
        for (g, group) in noise.groups.iter().zip(NoiseGroup::ALL).take(3) {
            let t = true_noise.group_sigma(group, noise.median_distance_m);
            let u = g.sigma_uncertainty.unwrap();
            assert!(g.estimated && g.message.is_none(), "{g:?}");
            assert!(
                (g.sigma - t).abs() < 3.0 * u,
                "{}: {} ± {u} vs {t}",
                g.group,
                g.sigma
            );
            assert!(u < 0.3 * t, "{}: σ {u} of {t}", g.group);
        }
    }

    #[test]
    fn groups_that_cannot_be_estimated_keep_the_assumed_noise() {
        let few = rows(15, 15, &InstrumentNoise::paper());
        let (_, report) = calibrate_mount(&few, &Calibration::paper(), &MountOptions::default()).unwrap();
        let noise = report.noise.unwrap();
        assert!(!noise.estimated);
        for g in &noise.groups {
            assert!(g.message.as_deref().unwrap().contains("too few poses"), "{g:?}");
            assert_eq!(g.sigma, g.assumed_sigma);
        }
        let no_tilt = InstrumentNoise {
            tilt_deg: 0.0,
            ..InstrumentNoise::paper()
        };
        let options = MountOptions {
            weighting: Weighting::Estimated(no_tilt),
            ..MountOptions::default()
        };
        let many = rows(125, 16, &no_tilt);
        let (_, report) = calibrate_mount(&many, &Calibration::paper(), &options).unwrap();
        let noise = report.noise.unwrap();
        assert!(noise.estimated);
        let tilt = &noise.groups[2];
        assert!(!tilt.estimated && tilt.message.as_deref() == Some("its assumed σ is zero"));
        assert!(
            noise.groups[0].estimated && noise.groups[1].estimated,
            "{noise:?}"
        );
    }

    #[test]
    fn fixed_noise_is_not_estimated() {
        let rows = rows(40, 17, &InstrumentNoise::paper());
        let options = MountOptions {
            weighting: Weighting::InstrumentNoise(InstrumentNoise::paper()),
            ..MountOptions::default()
        };
        let (_, report) = calibrate_mount(&rows, &Calibration::paper(), &options).unwrap();
        let noise = report.noise.unwrap();
        assert!(!noise.estimated && noise.iterations == 0);
        assert!(
            noise
                .groups
                .iter()
                .all(|g| g.variance_factor == 1.0 && g.message.is_none())
        );
        let unit = MountOptions {
            weighting: Weighting::Unit,
            ..MountOptions::default()
        };
        assert!(
            calibrate_mount(&rows, &Calibration::paper(), &unit)
                .unwrap()
                .1
                .noise
                .is_none()
        );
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
