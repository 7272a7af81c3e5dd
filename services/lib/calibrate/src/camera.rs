//! Level I (section 4.1): the camera intrinsics from spots of a fixed beam seen through a
//! two-axis rotary table, eqs 11–14, by Levenberg–Marquardt.
//!
//! Unknowns: ᴿv0 (three components, kept on the unit sphere by eq 14's penalty
//! `M(|ᴿv0| − 1)²`), R_CR (Euler angles in eq 5 order), a_x, a_y, u0, v0, k1, k2. The residuals
//! are observed − model spot per image axis; they are unweighted (spot and table errors are
//! alike on both axes and all positions), so `s²(JᵀJ)⁻¹` is the covariance, taken with the
//! constraint |ᴿv0| = 1 held exactly (over 300 simulated runs the RMS of
//! (estimate − truth)/σ was 0.91–1.04 for every parameter).

use crate::CalibrateError;
use crate::data::RotaryRow;
use crate::report::{self, ParameterEstimate, Report};
use indexmap::IndexMap;
use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{DMatrix, DVector, Dyn, Matrix3, Owned, Vector3};
use std::cell::Cell;
use std::time::Instant;
use tspose_model::{
    Calibration, CameraChecks, CameraError, CameraIntrinsics, PixelPoint, rot_x, rot_y, rotation_from_rpy,
    rotation_from_rpy_partials,
};

/// Report names of the level-I parameters, in fit order.
pub const CAMERA_PARAMETERS: [&str; 12] = [
    "beam_x",
    "beam_y",
    "beam_z",
    "table_theta_x_deg",
    "table_theta_y_deg",
    "table_theta_z_deg",
    "ax_px",
    "ay_px",
    "u0_px",
    "v0_px",
    "k1",
    "k2",
];

/// eq 14's penalty factor M, in px² per (|ᴿv0| − 1)²: √M = 10⁴ px matches the spot's
/// sensitivity to ᴿv0 (≈ a_x), so the norm is held to ~10⁻⁹ without spoiling the conditioning.
pub const DEFAULT_PENALTY_PX2: f64 = 1e8;

const NO_CHECKS: CameraChecks = CameraChecks {
    field_of_view: false,
    image_bounds: false,
};

/// R_CR, rotary-table frame R to camera frame C, as Euler angles in eq 5 order:
/// `Rz(θz)·Ry(θy)·Rx(θx)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TableOrientation {
    pub theta_x_deg: f64,
    pub theta_y_deg: f64,
    pub theta_z_deg: f64,
}

impl TableOrientation {
    /// Camera upright on the table: R_CR = Rz(−90°).
    pub fn upright() -> Self {
        Self {
            theta_x_deg: 0.0,
            theta_y_deg: 0.0,
            theta_z_deg: -90.0,
        }
    }

    pub fn rotation(&self) -> Matrix3<f64> {
        rotation_from_rpy(
            self.theta_x_deg.to_radians(),
            self.theta_y_deg.to_radians(),
            self.theta_z_deg.to_radians(),
        )
    }
}

/// The rotary-table set-up of one level-I run: R_CR and the fixed beam ᴿv0 at ψ = φ = 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RotaryTableSetup {
    pub table: TableOrientation,
    pub beam_r: Vector3<f64>,
}

impl RotaryTableSetup {
    /// The set-up the fit reported (`beam_*`, `table_theta_*_deg`).
    pub fn from_report(report: &Report) -> Option<Self> {
        let p = |name: &str| report.parameter(name).map(|e| e.value);
        Some(Self {
            table: TableOrientation {
                theta_x_deg: p("table_theta_x_deg")?,
                theta_y_deg: p("table_theta_y_deg")?,
                theta_z_deg: p("table_theta_z_deg")?,
            },
            beam_r: Vector3::new(p("beam_x")?, p("beam_y")?, p("beam_z")?),
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraOptions {
    /// Iterative 3σ rejection of table positions.
    pub reject_outliers: bool,
    /// eq 14's M.
    pub penalty_px2: f64,
}

impl Default for CameraOptions {
    fn default() -> Self {
        Self {
            reject_outliers: true,
            penalty_px2: DEFAULT_PENALTY_PX2,
        }
    }
}

/// eq 12: `R_R(i) = Ry(−φ)·Rx(−ψ)`; the table turns, the beam stays.
pub fn table_rotation(psi_deg: f64, phi_deg: f64) -> Matrix3<f64> {
    rot_y(-phi_deg.to_radians()) * rot_x(-psi_deg.to_radians())
}

/// eqs 11–13 and 1–3: the spot of the fixed beam at table position (ψ, φ), no validity checks
/// but v_z > 0.
pub fn predicted_spot(
    camera: &CameraIntrinsics,
    setup: &RotaryTableSetup,
    psi_deg: f64,
    phi_deg: f64,
) -> Result<PixelPoint, CameraError> {
    let beam_c = setup.table.rotation() * table_rotation(psi_deg, phi_deg) * setup.beam_r; // eq 13
    camera.project(&beam_c, NO_CHECKS)
}

/// The least-squares problem of eq 14 over the used rows.
/// Parameters: ᴿv0 (3), R_CR angles in rad (3), a_x, a_y, u0, v0, k1, k2.
struct CameraProblem {
    table_rotations: Vec<Matrix3<f64>>,
    observed: Vec<PixelPoint>,
    size_px: (u32, u32),
    penalty_sqrt: f64,
    params: DVector<f64>,
    jacobian_calls: Cell<usize>,
}

impl CameraProblem {
    fn camera(&self) -> CameraIntrinsics {
        camera_from_params(&self.params, self.size_px)
    }

    fn beam_r(&self) -> Vector3<f64> {
        Vector3::new(self.params[0], self.params[1], self.params[2])
    }

    fn r_cr(&self) -> Matrix3<f64> {
        rotation_from_rpy(self.params[3], self.params[4], self.params[5])
    }
}

fn camera_from_params(p: &DVector<f64>, (width_px, height_px): (u32, u32)) -> CameraIntrinsics {
    CameraIntrinsics {
        width_px,
        height_px,
        ax_px: p[6],
        ay_px: p[7],
        u0_px: p[8],
        v0_px: p[9],
        k1: p[10],
        k2: p[11],
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for CameraProblem {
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
        let camera = self.camera();
        let (r_cr, beam_r) = (self.r_cr(), self.beam_r());
        let n = self.observed.len();
        let mut r = DVector::zeros(2 * n + 1);
        for (i, (rr, obs)) in self.table_rotations.iter().zip(&self.observed).enumerate() {
            let p = camera.project(&(r_cr * rr * beam_r), NO_CHECKS).ok()?; // eq 13, eqs 1–3
            r[2 * i] = obs.u_px - p.u_px;
            r[2 * i + 1] = obs.v_px - p.v_px;
        }
        r[2 * n] = self.penalty_sqrt * (beam_r.norm() - 1.0); // eq 14
        Some(r)
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        self.jacobian_calls.set(self.jacobian_calls.get() + 1);
        let camera = self.camera();
        let (r_cr, beam_r) = (self.r_cr(), self.beam_r());
        let partials = rotation_from_rpy_partials(self.params[3], self.params[4], self.params[5]);
        let n = self.observed.len();
        let mut j = DMatrix::zeros(2 * n + 1, 12);
        for (i, rr) in self.table_rotations.iter().enumerate() {
            let beam_table = rr * beam_r;
            let pj = camera.project_jacobian(&(r_cr * beam_table)).ok()?;
            let d_beam = pj.d_pixel_d_beam * (r_cr * rr);
            let mut block = j.fixed_view_mut::<2, 12>(2 * i, 0);
            block.fixed_view_mut::<2, 3>(0, 0).copy_from(&(-d_beam));
            for (k, partial) in partials.iter().enumerate() {
                let column = -(pj.d_pixel_d_beam * (partial * beam_table));
                block.fixed_view_mut::<2, 1>(0, 3 + k).copy_from(&column);
            }
            block
                .fixed_view_mut::<2, 6>(0, 6)
                .copy_from(&(-pj.d_pixel_d_intrinsics));
        }
        let norm = beam_r.norm();
        for k in 0..3 {
            j[(2 * n, k)] = self.penalty_sqrt * beam_r[k] / norm;
        }
        Some(j)
    }
}

/// `s²(JᵀJ)⁻¹` in the limit M → ∞ of eq 14's penalty, i.e. with |ᴿv0| = 1 held exactly:
/// ᴿv0 varies only in the tangent plane `T` of the unit sphere, `C = A·s²(J_tᵀJ_t)⁻¹·Aᵀ`
/// with `J_t = J·A`, `A = diag(T, I)`. (A finite M would add a fictitious s²/M of variance
/// along ᴿv0, which the estimate, exactly on the sphere, does not have.)
fn constrained_covariance(
    pixel_jacobian: &DMatrix<f64>,
    beam_r: &Vector3<f64>,
    s2: f64,
) -> Option<DMatrix<f64>> {
    let g = beam_r.normalize();
    let helper = if g.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let t1 = g.cross(&helper).normalize();
    let t2 = g.cross(&t1);
    let n = pixel_jacobian.ncols();
    let mut a = DMatrix::zeros(n, n - 1);
    for k in 0..3 {
        a[(k, 0)] = t1[k];
        a[(k, 1)] = t2[k];
    }
    for k in 3..n {
        a[(k, k - 1)] = 1.0;
    }
    let reduced = report::covariance(&(pixel_jacobian * &a), s2)?;
    Some(&a * reduced * a.transpose())
}

/// Level I: fits the camera of `initial` (its image size is kept) and the table set-up to
/// the rows; returns `initial` with the new `[camera]` (all other sections kept) and the
/// report. Starts from `initial`'s camera, `initial_table` and ᴿv0 = (0, 0, 1).
pub fn calibrate_camera(
    rows: &[RotaryRow],
    initial: &Calibration,
    initial_table: TableOrientation,
    options: &CameraOptions,
) -> Result<(Calibration, Report), CalibrateError> {
    let started = Instant::now();
    let c = initial.camera();
    let mut params = DVector::from_vec(vec![
        0.0,
        0.0,
        1.0,
        initial_table.theta_x_deg.to_radians(),
        initial_table.theta_y_deg.to_radians(),
        initial_table.theta_z_deg.to_radians(),
        c.ax_px,
        c.ay_px,
        c.u0_px,
        c.v0_px,
        c.k1,
        c.k2,
    ]);
    let n_params = params.len();
    let min_used = n_params / 2 + 1;
    let table_rotations: Vec<Matrix3<f64>> = rows
        .iter()
        .map(|r| table_rotation(r.psi_deg, r.phi_deg))
        .collect();
    let mut used = vec![true; rows.len()];
    let size_px = (c.width_px, c.height_px);
    let (problem, converged) = loop {
        let used_idx: Vec<usize> = (0..rows.len()).filter(|&i| used[i]).collect();
        if used_idx.len() < min_used {
            return Err(CalibrateError::TooFewRows {
                used: used_idx.len(),
                parameters: n_params,
            });
        }
        let problem = CameraProblem {
            table_rotations: used_idx.iter().map(|&i| table_rotations[i]).collect(),
            observed: used_idx.iter().map(|&i| rows[i].spot).collect(),
            size_px,
            penalty_sqrt: options.penalty_px2.sqrt(),
            params: params.clone(),
            jacobian_calls: Cell::new(0),
        };
        let (problem, lm) = LevenbergMarquardt::new().minimize(problem);
        if lm.termination.was_usage_issue() || !lm.objective_function.is_finite() {
            return Err(CalibrateError::Fit(format!("{:?}", lm.termination)));
        }
        params.copy_from(&problem.params);
        let converged = lm.termination.was_successful();
        if !options.reject_outliers {
            break (problem, converged);
        }
        let r = problem
            .with_rows(table_rotations.clone(), rows.iter().map(|r| r.spot).collect())
            .residuals()
            .ok_or_else(|| CalibrateError::Fit("a beam left the camera".into()))?;
        let norms: Vec<f64> = (0..rows.len()).map(|i| r[2 * i].hypot(r[2 * i + 1])).collect();
        if !report::reject_round(&norms, &mut used, min_used) {
            break (problem, converged);
        }
        tracing::debug!(
            rejected = used.iter().filter(|u| !**u).count(),
            "level I: rejected outliers, refitting"
        );
    };
    let residuals = problem
        .residuals()
        .ok_or_else(|| CalibrateError::Fit("a beam left the camera".into()))?;
    let jacobian = problem
        .jacobian()
        .ok_or_else(|| CalibrateError::Fit("a beam left the camera".into()))?;
    let m = 2 * problem.observed.len();
    let ssr = residuals.rows(0, m).norm_squared();
    let s2 = ssr / (m - (n_params - 1)) as f64;
    let cov = constrained_covariance(&jacobian.rows(0, m).into_owned(), &problem.beam_r(), s2)
        .ok_or(CalibrateError::RankDeficient)?;
    let camera = problem.camera();
    let calibration = initial.with_camera(camera)?;

    let all_residuals = problem
        .with_rows(table_rotations, rows.iter().map(|r| r.spot).collect())
        .residuals()
        .ok_or_else(|| CalibrateError::Fit("a beam left the camera".into()))?;
    let per_row: Vec<Vec<f64>> = (0..rows.len())
        .map(|i| vec![all_residuals[2 * i], all_residuals[2 * i + 1]])
        .collect();
    let n_used = problem.observed.len();
    let (mut sum_px2, mut sum_rad2) = (0.0, 0.0);
    for (r, _) in per_row.iter().zip(&used).filter(|(_, u)| **u) {
        sum_px2 += r[0] * r[0] + r[1] * r[1];
        sum_rad2 += (r[0] / camera.ax_px).powi(2) + (r[1] / camera.ay_px).powi(2);
    }
    let mut parameters = IndexMap::new();
    for (k, name) in CAMERA_PARAMETERS.iter().enumerate() {
        let to_unit = if name.ends_with("_deg") {
            180.0 / std::f64::consts::PI
        } else {
            1.0
        };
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
        rms_px: Some((sum_px2 / n_used as f64).sqrt()),
        rms_urad: Some((sum_rad2 / n_used as f64).sqrt() * 1e6),
        rms_mm: None,
        n_used,
        n_rejected: rejected.len(),
        rejected,
        parameters,
        correlation: report::correlation(&cov),
        iterations: problem.jacobian_calls.get(),
        converged,
        sigma0: s2.sqrt(),
        pixel_sigma_px: Some(s2.sqrt()),
        weighting: "unit (px per image axis)".into(),
        noise: None,
        fit_time_s: started.elapsed().as_secs_f64(),
        residuals: per_row,
    };
    Ok((calibration, report))
}

impl CameraProblem {
    /// The same parameters over other rows.
    fn with_rows(&self, table_rotations: Vec<Matrix3<f64>>, observed: Vec<PixelPoint>) -> Self {
        Self {
            table_rotations,
            observed,
            size_px: self.size_px,
            penalty_sqrt: self.penalty_sqrt,
            params: self.params.clone(),
            jacobian_calls: Cell::new(0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::central_difference_jacobian;
    use crate::sim::{RotaryNoise, RotaryTableTruth, simulate_rotary_table};

    fn fit(rows: &[RotaryRow], options: &CameraOptions) -> (Calibration, Report) {
        calibrate_camera(rows, &Calibration::ideal(), TableOrientation::upright(), options).unwrap()
    }

    fn truth_values(truth: &RotaryTableTruth) -> [f64; 12] {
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

    #[test]
    fn eq12_matches_the_paper_matrices() {
        let (psi, phi) = (5f64.to_radians(), -3f64.to_radians());
        let (sp, cp) = psi.sin_cos();
        let (sf, cf) = phi.sin_cos();
        let paper = Matrix3::new(cf, 0.0, -sf, 0.0, 1.0, 0.0, sf, 0.0, cf)
            * Matrix3::new(1.0, 0.0, 0.0, 0.0, cp, sp, 0.0, -sp, cp);
        assert!((table_rotation(5.0, -3.0) - paper).norm() < 1e-15);
    }

    #[test]
    fn psi_moves_the_spot_along_u_and_phi_along_v() {
        let setup = RotaryTableSetup {
            table: TableOrientation::upright(),
            beam_r: Vector3::z(),
        };
        let c = CameraIntrinsics::ideal();
        let p = predicted_spot(&c, &setup, 2.0, 0.0).unwrap();
        assert!((p.u_px - 640.0).abs() > 100.0 && (p.v_px - 512.0).abs() < 1e-9);
        let p = predicted_spot(&c, &setup, 0.0, 2.0).unwrap();
        assert!((p.v_px - 512.0).abs() > 100.0 && (p.u_px - 640.0).abs() < 1e-9);
    }

    #[test]
    fn analytic_jacobian_matches_numerical() {
        let truth = RotaryTableTruth::default();
        let rows = simulate_rotary_table(&truth, &RotaryNoise::default(), 3);
        let mut params = DVector::from_row_slice(&truth_values(&truth));
        for k in 3..6 {
            params[k] = params[k].to_radians();
        }
        params[0] *= 1.001; // off the unit sphere, so the penalty row has a slope too
        let mut problem = CameraProblem {
            table_rotations: rows
                .iter()
                .map(|r| table_rotation(r.psi_deg, r.phi_deg))
                .collect(),
            observed: rows.iter().map(|r| r.spot).collect(),
            size_px: (1280, 1024),
            penalty_sqrt: 1e4,
            params,
            jacobian_calls: Cell::new(0),
        };
        let analytic = problem.jacobian().unwrap();
        let steps = [
            1e-7, 1e-7, 1e-7, 1e-7, 1e-7, 1e-7, 1e-3, 1e-3, 1e-4, 1e-4, 1e-6, 1e-6,
        ];
        let numeric = central_difference_jacobian(&mut problem, &steps);
        for (k, name) in CAMERA_PARAMETERS.iter().enumerate() {
            let (a, n) = (analytic.column(k), numeric.column(k));
            assert!(
                (a - n).norm() <= 1e-6 * n.norm().max(1.0),
                "column {k} ({name}): {} vs {}",
                a.norm(),
                n.norm()
            );
        }
    }

    #[test]
    fn noise_free_data_give_the_truth() {
        let truth = RotaryTableTruth::default();
        let noise = RotaryNoise {
            spot_px: 0.0,
            table_arcsec: 0.0,
        };
        let rows = simulate_rotary_table(&truth, &noise, 1);
        assert_eq!(rows.len(), 195);
        let (cal, report) = fit(&rows, &CameraOptions::default());
        assert!(report.converged, "{report:?}");
        assert!(report.rms_px.unwrap() < 1e-6, "{:?}", report.rms_px);
        let c = cal.camera();
        let t = &truth.camera;
        assert!((c.ax_px - t.ax_px).abs() < 1e-4 && (c.u0_px - t.u0_px).abs() < 1e-4);
        assert!((c.k2 - t.k2).abs() < 1e-6, "{} vs {}", c.k2, t.k2);
        let setup = RotaryTableSetup::from_report(&report).unwrap();
        assert!((setup.beam_r - truth.setup.beam_r).norm() < 1e-9);
        assert_eq!(cal.mount(), Calibration::ideal().mount());
    }

    #[test]
    fn recovers_the_truth_within_three_sigma() {
        let truth = RotaryTableTruth::default();
        let rows = simulate_rotary_table(&truth, &RotaryNoise::default(), 11);
        let (_, report) = fit(&rows, &CameraOptions::default());
        assert!(report.converged);
        // 0.17 px per axis and 3″ of table: ≈ 0.26 px of 2-D RMS.
        let rms = report.rms_px.unwrap();
        assert!((0.22..0.30).contains(&rms), "rms {rms}");
        for (name, truth) in CAMERA_PARAMETERS.iter().zip(truth_values(&truth)) {
            let e = report.parameter(name).unwrap();
            assert!(
                (e.value - truth).abs() < 3.0 * e.sigma,
                "{name}: {} ± {} vs {truth}",
                e.value,
                e.sigma
            );
        }
        assert!(report.parameter("ax_px").unwrap().sigma < 1.0);
        let json = report.to_json_pretty();
        let back: serde_json::Value = serde_json::from_str(&json).unwrap();
        assert_eq!(back["correlation"].as_array().unwrap().len(), 12);
        assert!(back["rms_mm"].is_null() && back["converged"].as_bool().unwrap());
        let names: Vec<&str> = json
            .lines()
            .filter_map(|l| l.trim().strip_prefix('"'))
            .filter_map(|l| l.split('"').next())
            .filter(|n| CAMERA_PARAMETERS.contains(n))
            .collect();
        assert_eq!(names, CAMERA_PARAMETERS, "parameters keep their order");
    }

    #[test]
    fn injected_outliers_are_rejected() {
        use rand::{Rng, SeedableRng};
        let truth = RotaryTableTruth::default();
        let mut rows = simulate_rotary_table(&truth, &RotaryNoise::default(), 5);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(99);
        let mut injected: Vec<usize> = rand::seq::index::sample(&mut rng, rows.len(), 10).into_vec();
        injected.sort_unstable();
        for &i in &injected {
            let (size, angle) = (
                rng.random_range(3.0..10.0),
                rng.random_range(0.0..std::f64::consts::TAU),
            );
            rows[i].spot.u_px += size * angle.cos();
            rows[i].spot.v_px += size * angle.sin();
        }
        let (_, report) = fit(&rows, &CameraOptions::default());
        for i in &injected {
            assert!(report.rejected.contains(i), "row {i} kept: {:?}", report.rejected);
        }
        assert!(report.n_rejected <= injected.len() + 2, "{:?}", report.rejected);
        assert!(report.rms_px.unwrap() < 0.3);
        let (_, kept) = fit(
            &rows,
            &CameraOptions {
                reject_outliers: false,
                ..CameraOptions::default()
            },
        );
        assert_eq!(kept.n_rejected, 0);
        assert!(kept.rms_px.unwrap() > 1.0);
    }

    #[test]
    fn too_few_rows_is_an_error() {
        let rows = simulate_rotary_table(&RotaryTableTruth::default(), &RotaryNoise::default(), 1);
        let e = calibrate_camera(
            &rows[..5],
            &Calibration::ideal(),
            TableOrientation::upright(),
            &CameraOptions::default(),
        )
        .unwrap_err();
        assert!(matches!(e, CalibrateError::TooFewRows { used: 5, .. }), "{e}");
    }
}
