//! The fit report (JSON) and the least-squares statistics shared by both levels.
//!
//! σ of a parameter is `sqrt(s² · ((JᵀJ)⁻¹)_kk)` at the solution, with `s² = SSR / (m − n)`:
//! m counts the data residuals of the used rows (not eq 14's penalty row), n the free
//! parameters (level I: the 12 unknowns less eq 14's constraint |ᴿv0| = 1, which the
//! covariance holds exactly, see [`crate::camera`]), J the Jacobian of the residuals as fitted
//! (level II: whitened, see [`crate::mount`]).

use indexmap::IndexMap;
use nalgebra::DMatrix;
use serde::Serialize;

/// One fitted parameter and its standard uncertainty, in the units its name states.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ParameterEstimate {
    pub value: f64,
    pub sigma: f64,
}

/// What a calibration fit reports. `rms_px` (level I: 2-D pixel distance, table 2),
/// `rms_mm` (level II: eq 25 residual vectors) and `rms_urad` (the same as an angle: pixel
/// residual over a_x, a_y; eq 25 residual over |ˢp_r|) are `null` where they do not apply.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    pub rms_px: Option<f64>,
    pub rms_urad: Option<f64>,
    pub rms_mm: Option<f64>,
    pub n_used: usize,
    pub n_rejected: usize,
    /// 0-based data-row indices left out by the 3σ rejection.
    pub rejected: Vec<usize>,
    pub parameters: IndexMap<String, ParameterEstimate>,
    /// Rows and columns in the order of `parameters`.
    pub correlation: Vec<Vec<f64>>,
    /// Jacobian evaluations (one per accepted Levenberg–Marquardt step) of the final fit.
    pub iterations: usize,
    pub converged: bool,
    /// `s = sqrt(SSR / (m − n))`: px per image axis (level I), dimensionless for the
    /// noise-weighted level II (≈ 1 when the instrument noise model is right), mm unweighted.
    pub sigma0: f64,
    /// Level I: the a-posteriori pixel σ per image axis (= `sigma0`, the data's own estimate
    /// of the spot noise); `null` for level II.
    pub pixel_sigma_px: Option<f64>,
    /// How the residuals were weighted.
    pub weighting: String,
    /// Level II: the noise groups' σ as weighted (estimated by variance component estimation,
    /// or assumed); `null` when unweighted and for level I.
    pub noise: Option<NoiseReport>,
    /// Wall time of the fit, outlier rounds included.
    pub fit_time_s: f64,
    /// Per data row (rejected ones included), the residual at the solution: observed − model
    /// spot in px (level I) or the eq 25 vector in mm (level II). Not serialised.
    #[serde(skip)]
    pub residuals: Vec<Vec<f64>>,
}

/// One noise group's σ, in the unit its `unit` names.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NoiseGroupEstimate {
    pub group: String,
    pub unit: String,
    /// The σ assumed at the start (the instrument noise given).
    pub assumed_sigma: f64,
    /// The σ the fit weighted by: estimated when `estimated`, else the assumed one.
    pub sigma: f64,
    /// Standard uncertainty of `sigma` (`null` when not estimated).
    pub sigma_uncertainty: Option<f64>,
    /// Variance factor f = (sigma / assumed_sigma)².
    pub variance_factor: f64,
    /// Redundancy share r_k of the group (Σ r_k = m − n).
    pub redundancy: f64,
    pub estimated: bool,
    /// Why the group kept its assumed σ, if it did.
    pub message: Option<String>,
}

/// Variance component estimation of level II.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NoiseReport {
    /// `true`: factors estimated from the residuals; `false`: the assumed noise was kept.
    pub estimated: bool,
    pub iterations: usize,
    pub converged: bool,
    /// Median slope distance (m) of both prisms over the used poses: where `distance` is given.
    pub median_distance_m: f64,
    pub groups: Vec<NoiseGroupEstimate>,
    /// The noise weighted by, under the fusion's key names (`tspose calibrate mount` flags).
    pub instrument: NoiseKeys,
}

/// Instrument noise under the fusion's and the CLI's key names.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct NoiseKeys {
    pub station_angle_arcsec: f64,
    pub distance_mm: f64,
    pub distance_ppm: f64,
    pub tilt_sigma_deg: f64,
    pub spot_sigma_px: f64,
}

impl Report {
    pub fn to_json_pretty(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_else(|e| unreachable!("plain numbers serialise: {e}"))
    }

    pub fn parameter(&self, name: &str) -> Option<ParameterEstimate> {
        self.parameters.get(name).copied()
    }
}

/// `s² · (JᵀJ)⁻¹`, computed on column-normalised J by SVD (the columns span ~10 orders of
/// magnitude). `None` when J is rank deficient.
pub(crate) fn covariance(jacobian: &DMatrix<f64>, s2: f64) -> Option<DMatrix<f64>> {
    let n = jacobian.ncols();
    let norms: Vec<f64> = (0..n).map(|k| jacobian.column(k).norm()).collect();
    if norms.iter().any(|&d| !(d > 0.0 && d.is_finite())) {
        return None;
    }
    let mut scaled = jacobian.clone();
    for (k, d) in norms.iter().enumerate() {
        scaled.column_mut(k).scale_mut(1.0 / d);
    }
    let svd = scaled.svd(false, true);
    let v_t = svd.v_t?;
    let max = svd.singular_values.max();
    if !(svd.singular_values.min() > max * 1e-12) {
        return None;
    }
    let mut cov = DMatrix::zeros(n, n);
    for (k, sv) in svd.singular_values.iter().enumerate() {
        let row = v_t.row(k);
        cov += row.transpose() * row / (sv * sv);
    }
    for i in 0..n {
        for j in 0..n {
            cov[(i, j)] *= s2 / (norms[i] * norms[j]);
        }
    }
    Some(cov)
}

pub(crate) fn correlation(cov: &DMatrix<f64>) -> Vec<Vec<f64>> {
    let n = cov.nrows();
    (0..n)
        .map(|i| {
            (0..n)
                .map(|j| cov[(i, j)] / (cov[(i, i)] * cov[(j, j)]).sqrt())
                .collect()
        })
        .collect()
}

/// One round of 3σ rejection: rows whose residual norm exceeds 3 × the RMS norm over the used
/// rows leave `used`. Returns whether any row left. Keeps at least `min_used` rows.
pub(crate) fn reject_round(norms: &[f64], used: &mut [bool], min_used: usize) -> bool {
    let (sum, count) = norms
        .iter()
        .zip(used.iter())
        .filter(|(_, u)| **u)
        .fold((0.0, 0usize), |(s, c), (n, _)| (s + n * n, c + 1));
    if count == 0 {
        return false;
    }
    let threshold = 3.0 * (sum / count as f64).sqrt();
    let mut candidates: Vec<usize> = (0..norms.len())
        .filter(|&i| used[i] && !(norms[i] <= threshold))
        .collect();
    candidates.sort_by(|&a, &b| norms[b].total_cmp(&norms[a]));
    candidates.truncate(count.saturating_sub(min_used));
    for &i in &candidates {
        used[i] = false;
    }
    !candidates.is_empty()
}

/// Central differences of a problem's residuals with a step per parameter (tests only).
#[cfg(test)]
pub(crate) fn central_difference_jacobian<P>(problem: &mut P, steps: &[f64]) -> DMatrix<f64>
where
    P: levenberg_marquardt::LeastSquaresProblem<
            f64,
            nalgebra::Dyn,
            nalgebra::Dyn,
            ParameterStorage = nalgebra::Owned<f64, nalgebra::Dyn>,
            ResidualStorage = nalgebra::Owned<f64, nalgebra::Dyn>,
        >,
{
    let x = problem.params();
    let m = problem.residuals().map_or(0, |r| r.len());
    let mut j = DMatrix::zeros(m, x.len());
    for (k, h) in steps.iter().enumerate() {
        let mut shifted = x.clone();
        shifted[k] = x[k] + h;
        problem.set_params(&shifted);
        let plus = problem.residuals().expect("residuals at +h");
        shifted[k] = x[k] - h;
        problem.set_params(&shifted);
        let minus = problem.residuals().expect("residuals at -h");
        j.column_mut(k).copy_from(&((plus - minus) / (2.0 * h)));
    }
    problem.set_params(&x);
    j
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn covariance_of_a_straight_line_fit() {
        // y = a + b x at x = 0, 1, 2, 3: (JᵀJ)⁻¹ = [[0.7, −0.3], [−0.3, 0.2]].
        let j = DMatrix::from_row_slice(4, 2, &[1.0, 0.0, 1.0, 1.0, 1.0, 2.0, 1.0, 3.0]);
        let cov = covariance(&j, 2.0).unwrap();
        let expected = DMatrix::from_row_slice(2, 2, &[1.4, -0.6, -0.6, 0.4]);
        assert!((cov - &expected).norm() < 1e-12);
        let r = correlation(&expected);
        assert!((r[0][1] + 0.6 / (1.4f64 * 0.4).sqrt()).abs() < 1e-12 && r[1][1] == 1.0);
        let singular = DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 4.0]);
        assert!(covariance(&singular, 1.0).is_none());
    }

    #[test]
    fn rejection_is_three_times_the_rms_norm() {
        let mut norms = vec![1.0; 99];
        norms.push(31.0);
        let mut used = vec![true; 100];
        // RMS = sqrt((99 + 961) / 100) = 3.26 → threshold 9.77.
        assert!(reject_round(&norms, &mut used, 10));
        assert!(!used[99] && used[..99].iter().all(|u| *u));
        assert!(!reject_round(&norms, &mut used, 10));
        let mut used = vec![true; 100];
        assert!(!reject_round(&norms, &mut used, 100));
    }
}
