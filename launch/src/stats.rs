//! What the launcher and `tspose monitor` compute from the pose stream: per-stage latency
//! histograms (hdrhistogram), rates, the error against the simulator's truth.

use hdrhistogram::Histogram;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap, VecDeque};
use tspose_ipc_types::{Pose, SpotCentroid, Truth, pose_flags, stage};
use tspose_model::nalgebra::{Matrix6, Vector6};

/// Latency spans measured on every pose trail: (name, from stage, to stage).
pub const SPANS: [(&str, usize, usize); 6] = [
    ("camera_to_spot", stage::SOURCE_PUBLISHED, stage::SPOT_RECEIVED),
    ("spot", stage::SPOT_RECEIVED, stage::SPOT_PUBLISHED),
    ("spot_to_fusion", stage::SPOT_PUBLISHED, stage::FUSION_RECEIVED),
    ("fusion", stage::FUSION_RECEIVED, stage::POSE_PUBLISHED),
    ("end_to_end", stage::ACQUIRED, stage::POSE_PUBLISHED),
    ("acquired_to_published", stage::ACQUIRED, stage::SOURCE_PUBLISHED),
];

pub struct Latencies {
    hist: Vec<Histogram<u64>>,
}

fn new_hist() -> Histogram<u64> {
    Histogram::new_with_bounds(1, 60_000_000_000, 3).unwrap_or_else(|_| unreachable!("valid bounds"))
}

impl Default for Latencies {
    fn default() -> Self {
        Self {
            hist: SPANS.iter().map(|_| new_hist()).collect(),
        }
    }
}

impl Latencies {
    pub fn record(&mut self, pose: &Pose) {
        for (h, (_, from, to)) in self.hist.iter_mut().zip(SPANS) {
            if let Some(ns) = pose.trail.span_ns(from, to) {
                let _ = h.record(ns.max(1));
            }
        }
    }
    pub fn reset(&mut self) {
        self.hist.iter_mut().for_each(Histogram::reset);
    }
    /// Another run's histograms added to these.
    pub fn absorb(&mut self, other: &Latencies) {
        for (h, o) in self.hist.iter_mut().zip(&other.hist) {
            let _ = h.add(o);
        }
    }
    pub fn get(&self, name: &str) -> Option<&Histogram<u64>> {
        SPANS
            .iter()
            .position(|(n, _, _)| *n == name)
            .map(|i| &self.hist[i])
    }
    /// Per span (non-empty ones only): quantiles and maximum in µs, and the count.
    pub fn summary_us(&self) -> BTreeMap<String, SpanLatency> {
        self.hist
            .iter()
            .zip(SPANS)
            .filter(|(h, _)| !h.is_empty())
            .map(|(h, (name, _, _))| {
                let us = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
                let span = SpanLatency {
                    p50: us(0.5),
                    p99: us(0.99),
                    p999: us(0.999),
                    max: h.max() as f64 / 1e3,
                    count: h.len(),
                };
                (name.to_string(), span)
            })
            .collect()
    }
    /// Rows of `name p50 p99 p99.9 max` in µs.
    pub fn table(&self) -> String {
        let mut out = format!(
            "{:<22} {:>9} {:>9} {:>9} {:>9} {:>8}\n",
            "span (µs)", "p50", "p99", "p99.9", "max", "n"
        );
        for (h, (name, _, _)) in self.hist.iter().zip(SPANS) {
            if h.is_empty() {
                continue;
            }
            let us = |v: u64| v as f64 / 1e3;
            out += &format!(
                "{name:<22} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>8}\n",
                us(h.value_at_quantile(0.5)),
                us(h.value_at_quantile(0.99)),
                us(h.value_at_quantile(0.999)),
                us(h.max()),
                h.len()
            );
        }
        out
    }
}

/// One latency span over a run: quantiles and maximum in µs, number of poses measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SpanLatency {
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
    pub count: u64,
}

/// Whether a pose counts in accuracy statistics (valid, no quality flag).
pub fn is_clean(p: &Pose) -> bool {
    p.flags & pose_flags::VALID != 0 && p.flags & pose_flags::QUALITY_MASK == 0
}

fn angle_error(a: f64, b: f64) -> f64 {
    tspose_model::wrap_pi(a - b)
}

/// The truths of the newest frames, by frame sequence.
#[derive(Default)]
pub struct TruthWindow {
    truths: HashMap<u64, Truth>,
    order: VecDeque<u64>,
}

impl TruthWindow {
    pub fn insert(&mut self, t: Truth) {
        self.truths.insert(t.frame_sequence, t);
        self.order.push_back(t.frame_sequence);
        while self.order.len() > TRUTH_WINDOW {
            if let Some(old) = self.order.pop_front() {
                self.truths.remove(&old);
            }
        }
    }
    pub fn get(&self, frame_sequence: u64) -> Option<&Truth> {
        self.truths.get(&frame_sequence)
    }
}

/// Running error of clean poses against the truth of their frame.
#[derive(Default)]
pub struct TruthError {
    truths: TruthWindow,
    waiting: HashMap<u64, Pose>,
    waiting_spots: HashMap<u64, SpotCentroid>,
    pub n: u64,
    sum_pos2: f64,
    sum_roll2: f64,
    sum_pitch2: f64,
    sum_yaw2: f64,
    pub spot: SpotNoise,
    /// Clean poses whose frame's truth never came.
    pub unmatched: u64,
    /// Compared poses whose time is more than 50 ms from their frame's true instant (a clock
    /// mapping failure: their errors count, and so do they).
    pub time_off: u64,
}

const TRUTH_WINDOW: usize = 4096;

impl TruthError {
    pub fn push_truth(&mut self, t: Truth) {
        if let Some(p) = self.waiting.remove(&t.frame_sequence) {
            self.accumulate(&p, &t);
        }
        if let Some(s) = self.waiting_spots.remove(&t.frame_sequence) {
            self.spot.push(s.u_px - t.spot_u_px, s.v_px - t.spot_v_px);
        }
        self.truths.insert(t);
        if self.waiting.len() > TRUTH_WINDOW {
            self.unmatched += self.waiting.len() as u64;
            self.waiting.clear();
        }
        if self.waiting_spots.len() > TRUTH_WINDOW {
            self.waiting_spots.clear();
        }
    }

    /// A valid spot, compared with the rendered spot centre of its frame.
    pub fn push_spot(&mut self, s: &SpotCentroid) {
        match self.truths.get(s.frame_sequence) {
            Some(t) => self.spot.push(s.u_px - t.spot_u_px, s.v_px - t.spot_v_px),
            None => {
                self.waiting_spots.insert(s.frame_sequence, *s);
            }
        }
    }

    /// A clean pose (the caller filters), matched with its frame's truth now or when it comes.
    pub fn push_pose(&mut self, p: &Pose) {
        match self.truths.get(p.frame_sequence) {
            Some(t) => {
                let t = *t;
                self.accumulate(p, &t)
            }
            None => {
                self.waiting.insert(p.frame_sequence, *p);
            }
        }
    }

    fn accumulate(&mut self, p: &Pose, t: &Truth) {
        // Same frame; the pose's time is the mapped one, the truth's the true instant: a pose
        // far from it is a timing failure, compared like any other and counted.
        if (t.time_ns as i128 - p.time_ns as i128).abs() > 50_000_000 {
            self.time_off += 1;
        }
        let d2: f64 = (0..3).map(|i| (p.position_m[i] - t.position_m[i]).powi(2)).sum();
        self.n += 1;
        self.sum_pos2 += d2;
        self.sum_roll2 += angle_error(p.roll_rad, t.roll_rad).powi(2);
        self.sum_pitch2 += angle_error(p.pitch_rad, t.pitch_rad).powi(2);
        self.sum_yaw2 += angle_error(p.yaw_rad, t.yaw_rad).powi(2);
    }

    /// RMS errors over the poses compared.
    pub fn rms(&self) -> PoseRms {
        let n = self.n.max(1) as f64;
        PoseRms {
            position_mm: (self.sum_pos2 / n).sqrt() * 1e3,
            roll_deg: (self.sum_roll2 / n).sqrt().to_degrees(),
            pitch_deg: (self.sum_pitch2 / n).sqrt().to_degrees(),
            yaw_deg: (self.sum_yaw2 / n).sqrt().to_degrees(),
        }
    }
}

/// RMS pose errors against truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseRms {
    pub position_mm: f64,
    pub roll_deg: f64,
    pub pitch_deg: f64,
    pub yaw_deg: f64,
}

/// Centroid error of the spot service against the rendered spot centre (per axis, px).
#[derive(Default)]
pub struct SpotNoise {
    pub n: u64,
    sum_u2: f64,
    sum_v2: f64,
}

impl SpotNoise {
    pub fn push(&mut self, du: f64, dv: f64) {
        if du.is_finite() && dv.is_finite() {
            self.n += 1;
            self.sum_u2 += du * du;
            self.sum_v2 += dv * dv;
        }
    }
    pub fn rms_px(&self) -> (f64, f64) {
        let n = self.n.max(1) as f64;
        ((self.sum_u2 / n).sqrt(), (self.sum_v2 / n).sqrt())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truth_matching_either_order() {
        let mut e = TruthError::default();
        let t = Truth {
            frame_sequence: 3,
            time_ns: 10,
            position_m: [20.0, 0.0, 0.0],
            ..Truth::default()
        };
        let p = Pose {
            frame_sequence: 3,
            time_ns: 10,
            position_m: [20.001, 0.0, 0.0],
            ..Pose::default()
        };
        e.push_pose(&p);
        assert_eq!(e.n, 0);
        e.push_truth(t);
        assert_eq!(e.n, 1);
        let p2 = Pose {
            frame_sequence: 3,
            ..p
        };
        e.push_pose(&p2);
        assert_eq!(e.n, 2);
        assert!((e.rms().position_mm - 1.0).abs() < 1e-9);
    }

    #[test]
    fn a_pose_far_from_its_truth_time_counts_in_the_error_and_is_counted() {
        let mut e = TruthError::default();
        e.push_truth(Truth {
            frame_sequence: 1,
            time_ns: 1_000_000_000,
            position_m: [20.0, 0.0, 0.0],
            ..Truth::default()
        });
        e.push_pose(&Pose {
            frame_sequence: 1,
            time_ns: 1_060_000_000,
            position_m: [20.003, 0.0, 0.0],
            ..Pose::default()
        });
        assert_eq!((e.n, e.time_off), (1, 1));
        assert!((e.rms().position_mm - 3.0).abs() < 1e-9);
    }

    #[test]
    fn latency_spans() {
        let mut l = Latencies::default();
        let mut p = Pose::default();
        p.trail.stamp(stage::ACQUIRED, 1_000);
        p.trail.stamp(stage::POSE_PUBLISHED, 301_000);
        l.record(&p);
        let j = l.summary_us();
        assert!((j["end_to_end"].p50 - 300.0).abs() < 1.0);
        assert!(!j.contains_key("spot"));
    }
}

/// The pose's six DOF in the order of `Pose::covariance`.
pub const DOFS: [&str; 6] = ["x", "y", "z", "roll", "pitch", "yaw"];

/// χ²₆ 99.7 % quantile: the 6-DOF NEES above which a pose is an outlier.
pub const NEES_99_7_6DOF: f64 = 19.8;

/// One valid pose against its frame's truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorRow {
    pub clean: bool,
    pub flags: u32,
    pub time_ns: u64,
    /// Pose − truth: x, y, z (m), roll, pitch, yaw (rad, wrapped to ±π).
    pub error: [f64; 6],
    /// The pose's covariance (row-major 6×6 over the same DOF).
    pub covariance: [f64; 36],
}

impl ErrorRow {
    /// A pose of no error at `t_ms` (tests of what counts poses by time).
    #[cfg(test)]
    pub(crate) fn at_ms(t_ms: u64, clean: bool) -> Self {
        Self {
            clean,
            flags: 1,
            time_ns: t_ms * 1_000_000,
            error: [0.0; 6],
            covariance: [0.0; 36],
        }
    }

    pub fn of(p: &Pose, t: &Truth) -> Self {
        let d = |i: usize| p.position_m[i] - t.position_m[i];
        Self {
            clean: is_clean(p),
            flags: p.flags,
            time_ns: p.time_ns,
            error: [
                d(0),
                d(1),
                d(2),
                angle_error(p.roll_rad, t.roll_rad),
                angle_error(p.pitch_rad, t.pitch_rad),
                angle_error(p.yaw_rad, t.yaw_rad),
            ],
            covariance: p.covariance,
        }
    }
    /// σ of DOF `i`: the square root of the covariance's diagonal.
    pub fn sigma(&self, i: usize) -> f64 {
        self.covariance[6 * i + i].sqrt()
    }
    /// eᵀ·Σ⁻¹·e; `None` when Σ is not positive definite (or not finite).
    pub fn nees(&self) -> Option<f64> {
        if !self.covariance.iter().chain(&self.error).all(|v| v.is_finite()) {
            return None;
        }
        let cov = Matrix6::from_row_slice(&self.covariance);
        let chol = cov.cholesky()?;
        let e = Vector6::from_row_slice(&self.error);
        let nees = e.dot(&chol.solve(&e));
        nees.is_finite().then_some(nees)
    }
}

/// Per-pose errors against truth for one pose stream (one fusion policy), for RMS, p95 and
/// max tables and the covariance's consistency: all valid poses and those without quality flags.
#[derive(Default)]
pub struct ErrorLog {
    pub rows: Vec<ErrorRow>,
    pending: HashMap<u64, Pose>,
}

impl ErrorLog {
    pub fn push(&mut self, p: &Pose, truth: Option<&Truth>) {
        if p.flags & pose_flags::VALID == 0 {
            return;
        }
        match truth {
            Some(t) => self.rows.push(ErrorRow::of(p, t)),
            None => {
                if self.pending.len() < TRUTH_WINDOW {
                    self.pending.insert(p.frame_sequence, *p);
                }
            }
        }
    }
    pub fn truth_arrived(&mut self, t: &Truth) {
        if let Some(p) = self.pending.remove(&t.frame_sequence) {
            self.rows.push(ErrorRow::of(&p, t));
        }
    }
    /// The rows of another log (another run of the scenario) appended.
    pub fn absorb(&mut self, other: ErrorLog) {
        self.rows.extend(other.rows);
    }
    /// RMS, p95 and maximum per DOF over all valid poses or the clean ones (position: the 3-D
    /// distance).
    pub fn table(&self, clean_only: bool) -> ErrorTable {
        let rows: Vec<[f64; 4]> = self
            .rows
            .iter()
            .filter(|r| !clean_only || r.clean)
            .map(|r| {
                let e = &r.error;
                [
                    (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt() * 1e3,
                    e[3].to_degrees().abs(),
                    e[4].to_degrees().abs(),
                    e[5].to_degrees().abs(),
                ]
            })
            .collect();
        let column = |i: usize| {
            let mut v: Vec<f64> = rows.iter().map(|r| r[i]).collect();
            v.sort_by(f64::total_cmp);
            DofError::of_sorted(&v)
        };
        ErrorTable {
            n: rows.len(),
            position_mm: column(0),
            roll_deg: column(1),
            pitch_deg: column(2),
            yaw_deg: column(3),
        }
    }
    /// The covariance's consistency over the clean poses.
    pub fn consistency_clean(&self) -> Consistency {
        Consistency::of(self.rows.iter().filter(|r| r.clean))
    }
}

/// How well one DOF's σ describes its errors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DofConsistency {
    /// Fraction of poses with |e| ≤ 3σ (a zero or NaN σ is not covered).
    pub coverage_3sigma: f64,
    /// RMS of e/σ (infinite when some σ is zero; NaN without poses).
    pub normalised_rms: f64,
}

/// The covariance against the errors over a set of poses.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Consistency {
    pub n: usize,
    /// Per DOF of [`DOFS`].
    pub dofs: BTreeMap<String, DofConsistency>,
    /// Poses whose 6-DOF NEES exceeds [`NEES_99_7_6DOF`] (or whose Σ is not positive definite).
    pub nees_outliers: usize,
    /// Poses with some DOF's |e| > 5σ.
    pub beyond_5sigma: usize,
}

impl Consistency {
    pub fn of<'a>(rows: impl IntoIterator<Item = &'a ErrorRow>) -> Self {
        let (mut n, mut covered, mut sum_z2) = (0usize, [0usize; 6], [0.0f64; 6]);
        let (mut nees_outliers, mut beyond_5sigma) = (0, 0);
        for r in rows {
            n += 1;
            let mut beyond = false;
            for i in 0..6 {
                let (e, sigma) = (r.error[i].abs(), r.sigma(i));
                let z = e / sigma;
                if sigma > 0.0 && e <= 3.0 * sigma {
                    covered[i] += 1;
                }
                sum_z2[i] += if z.is_nan() { f64::INFINITY } else { z * z };
                beyond |= !(e <= 5.0 * sigma);
            }
            beyond_5sigma += usize::from(beyond);
            nees_outliers += usize::from(r.nees().is_none_or(|v| v > NEES_99_7_6DOF));
        }
        let dofs = DOFS
            .iter()
            .enumerate()
            .map(|(i, name)| {
                let c = if n == 0 {
                    DofConsistency {
                        coverage_3sigma: f64::NAN,
                        normalised_rms: f64::NAN,
                    }
                } else {
                    DofConsistency {
                        coverage_3sigma: covered[i] as f64 / n as f64,
                        normalised_rms: (sum_z2[i] / n as f64).sqrt(),
                    }
                };
                (name.to_string(), c)
            })
            .collect();
        Self {
            n,
            dofs,
            nees_outliers,
            beyond_5sigma,
        }
    }
    /// The fraction of NEES outliers (NaN without poses).
    pub fn nees_outlier_fraction(&self) -> f64 {
        if self.n == 0 {
            f64::NAN
        } else {
            self.nees_outliers as f64 / self.n as f64
        }
    }
}
/// Errors of a pose stream against truth per DOF (position in mm, angles in degrees).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ErrorTable {
    /// Poses compared.
    pub n: usize,
    pub position_mm: DofError,
    pub roll_deg: DofError,
    pub pitch_deg: DofError,
    pub yaw_deg: DofError,
}

/// RMS, 95th percentile and maximum of absolute errors (NaN when there are none).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DofError {
    pub rms: f64,
    pub p95: f64,
    pub max: f64,
}

impl DofError {
    fn of_sorted(v: &[f64]) -> Self {
        let n = v.len();
        if n == 0 {
            return Self {
                rms: f64::NAN,
                p95: f64::NAN,
                max: f64::NAN,
            };
        }
        Self {
            rms: (v.iter().map(|x| x * x).sum::<f64>() / n as f64).sqrt(),
            p95: v[((n - 1) as f64 * 0.95).round() as usize],
            max: v[n - 1],
        }
    }
}

#[cfg(test)]
mod consistency_tests {
    use super::*;

    fn row(z: [f64; 6], sigma: [f64; 6]) -> ErrorRow {
        let mut covariance = [0.0; 36];
        for i in 0..6 {
            covariance[6 * i + i] = sigma[i] * sigma[i];
        }
        ErrorRow {
            flags: 0,
            clean: true,
            time_ns: 0,
            error: std::array::from_fn(|i| z[i] * sigma[i]),
            covariance,
        }
    }

    #[test]
    fn coverage_normalised_rms_nees_and_5_sigma_of_known_errors() {
        let sigma = [1e-3, 2e-3, 1e-3, 1e-5, 2e-5, 1e-5];
        let mut rows: Vec<ErrorRow> = (0..100)
            .map(|k| {
                let s = if k % 2 == 0 { 1.0 } else { -1.0 };
                row([s; 6], sigma)
            })
            .collect();
        for r in rows.iter_mut().take(5) {
            r.error[0] = 4.0 * sigma[0]; // NEES 5 + 16 = 21
        }
        for r in rows.iter_mut().skip(10).take(2) {
            r.error[5] = -6.0 * sigma[5]; // NEES 5 + 36, beyond 5σ
        }
        let c = Consistency::of(&rows);
        assert_eq!(c.n, 100);
        assert!((c.dofs["x"].coverage_3sigma - 0.95).abs() < 1e-12);
        assert!((c.dofs["yaw"].coverage_3sigma - 0.98).abs() < 1e-12);
        assert_eq!(c.dofs["pitch"].coverage_3sigma, 1.0);
        assert!((c.dofs["x"].normalised_rms - 1.75f64.sqrt()).abs() < 1e-9);
        assert!((c.dofs["roll"].normalised_rms - 1.0).abs() < 1e-9);
        assert_eq!((c.nees_outliers, c.beyond_5sigma), (7, 2));
        assert!((c.nees_outlier_fraction() - 0.07).abs() < 1e-12);
        assert!((rows[20].nees().unwrap() - 6.0).abs() < 1e-9);
    }

    #[test]
    fn degenerate_covariances_are_neither_covered_nor_consistent() {
        let zero = ErrorRow {
            clean: true,
            flags: 0,
            time_ns: 0,
            error: [1e-4, 0.0, 0.0, 0.0, 0.0, 0.0],
            covariance: [0.0; 36],
        };
        assert_eq!(zero.nees(), None);
        let c = Consistency::of([&zero]);
        assert_eq!(c.dofs["x"].coverage_3sigma, 0.0);
        assert_eq!(
            c.dofs["y"].coverage_3sigma, 0.0,
            "a zero σ is not covered even at e = 0"
        );
        assert!(c.dofs["x"].normalised_rms.is_infinite() && c.dofs["y"].normalised_rms.is_infinite());
        assert_eq!((c.nees_outliers, c.beyond_5sigma), (1, 1));
        let mut nan = row([0.5; 6], [1.0; 6]);
        nan.covariance[7] = f64::NAN;
        assert_eq!(nan.nees(), None);
        assert_eq!(Consistency::of([&nan]).dofs["y"].coverage_3sigma, 0.0);
        // Not positive definite: a correlation above 1.
        let mut bad = row([0.5; 6], [1.0; 6]);
        bad.covariance[1] = 2.0;
        bad.covariance[6] = 2.0;
        assert_eq!(bad.nees(), None);
        assert_eq!(Consistency::of([&bad]).nees_outliers, 1);
        let empty = Consistency::of(std::iter::empty::<&ErrorRow>());
        assert!(empty.dofs["x"].coverage_3sigma.is_nan() && empty.nees_outlier_fraction().is_nan());
    }

    #[test]
    fn nees_uses_the_full_covariance() {
        // x, y correlated 0.5: eᵀΣ⁻¹e = [1 1]·[[1, .5], [.5, 1]]⁻¹·[1 1]ᵀ = 2 / 1.5.
        let mut r = row([0.0; 6], [1.0; 6]);
        r.error[0] = 1.0;
        r.error[1] = 1.0;
        r.covariance[1] = 0.5;
        r.covariance[6] = 0.5;
        assert!((r.nees().unwrap() - 2.0 / 1.5).abs() < 1e-12);
    }

    #[test]
    fn rows_hold_signed_wrapped_errors() {
        let t = Truth {
            position_m: [20.0, 0.0, 0.0],
            yaw_rad: std::f64::consts::PI - 1e-3,
            ..Truth::default()
        };
        let p = Pose {
            position_m: [20.001, -0.002, 0.0],
            yaw_rad: -std::f64::consts::PI + 1e-3,
            flags: pose_flags::VALID,
            ..Pose::default()
        };
        let r = ErrorRow::of(&p, &t);
        assert!((r.error[0] - 1e-3).abs() < 1e-12 && (r.error[1] + 2e-3).abs() < 1e-12);
        assert!((r.error[5] - 2e-3).abs() < 1e-12, "{}", r.error[5]);
        let mut log = ErrorLog::default();
        log.push(&p, Some(&t));
        assert!((log.table(true).position_mm.rms - 5f64.sqrt()).abs() < 1e-9);
    }
}
