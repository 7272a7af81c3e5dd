//! Recent tilt and station samples, and their values at an arbitrary instant: interpolated
//! between the samples that bracket it, or predicted beyond the newest (least-squares
//! constant-rate fit over the last few samples).

use std::collections::VecDeque;
use tspose_ipc_types::{StationObservation, TiltSample, stage, station_flags, tilt_flags};
use tspose_model::StationMeasurement;
use tspose_model::nalgebra::{Matrix3, Vector3};

const MAX_STATION: usize = 256;
const MAX_TILT: usize = 1024;

/// How a value at an instant was obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Derivation {
    /// Between two samples `gap_ns` apart (0: at a sample), the nearer one at `nearest_ns`.
    Interpolated { nearest_ns: u64, gap_ns: u64 },
    /// Beyond the newest sample, by this many nanoseconds.
    Extrapolated { beyond_ns: u64 },
}

impl Derivation {
    /// How far the value at `t_ns` is from the nearest real sample (positive: the sample is
    /// older), as [`tspose_ipc_types::Pose::input_age_ns`] counts it.
    pub fn age_ns(&self, t_ns: u64) -> i64 {
        match *self {
            Self::Interpolated { nearest_ns, .. } => (t_ns as i128 - nearest_ns as i128) as i64,
            Self::Extrapolated { beyond_ns } => beyond_ns as i64,
        }
    }
}

/// A sensor's flag bits that derived samples carry.
#[derive(Clone, Copy)]
struct Bits {
    valid: u32,
    relocked: u32,
}

const STATION_BITS: Bits = Bits {
    valid: station_flags::VALID,
    relocked: station_flags::CLOCK_RELOCKED,
};
const TILT_BITS: Bits = Bits {
    valid: tilt_flags::VALID,
    relocked: tilt_flags::CLOCK_RELOCKED,
};

/// The flags of a sample derived from the samples whose flags are `used` (the template's
/// otherwise): the clock re-lock of any of them, and, when the sensor's newest unusable sample
/// (`rejected`: time, flags) lies after `after_ns` and before `before_ns`, its reason with
/// `VALID` cleared: a value bridged over, or projected past, what the sensor itself rejected is
/// no value.
fn derived_flags(
    bits: Bits,
    template: u32,
    used: impl Iterator<Item = u32>,
    rejected: Option<(u64, u32)>,
    (after_ns, before_ns): (u64, u64),
) -> u32 {
    let relock = used.fold(0, |f, u| f | u) & bits.relocked;
    match rejected.filter(|r| r.0 > after_ns && r.0 < before_ns) {
        Some((_, r)) => (r & !bits.valid) | relock,
        None => template | relock,
    }
}

/// When the host received a sample: its receive time, else its acquisition stamp, else its
/// measurement time (what decides, by the data alone, which samples a frame can have).
fn received_ns(receive_time_ns: u64, acquired_ns: u64, time_ns: u64) -> u64 {
    if receive_time_ns > 0 {
        receive_time_ns
    } else if acquired_ns > 0 {
        acquired_ns
    } else {
        time_ns
    }
}

pub fn station_received_ns(s: &StationObservation) -> u64 {
    received_ns(s.receive_time_ns, s.trail.stamps_ns[stage::ACQUIRED], s.time_ns)
}

pub fn tilt_received_ns(t: &TiltSample) -> u64 {
    received_ns(t.receive_time_ns, t.trail.stamps_ns[stage::ACQUIRED], t.time_ns)
}

#[derive(Debug, Default, Clone)]
pub struct History {
    station: VecDeque<(StationObservation, Vector3<f64>)>,
    tilt: VecDeque<TiltSample>,
    /// The newest sample each sensor reported unusable.
    rejected_station: Option<StationObservation>,
    rejected_tilt: Option<TiltSample>,
}

fn insert_sorted<T>(q: &mut VecDeque<T>, item: T, time: impl Fn(&T) -> u64, cap: usize) {
    let t = time(&item);
    let pos = q.iter().rposition(|x| time(x) <= t).map_or(0, |i| i + 1);
    if pos > 0 && time(&q[pos - 1]) == t {
        q[pos - 1] = item; // a repeated sample replaces the old one
    } else {
        q.insert(pos, item);
    }
    while q.len() > cap {
        q.pop_front();
    }
}

/// The index of the first sample at or after `t_ns`, `q.len()` if none is (the queues are
/// sorted by time; a binary search, so that a frame's lookup does not walk a cold history).
fn first_at_or_after<T>(q: &VecDeque<T>, t_ns: u64, time: impl Fn(&T) -> u64) -> usize {
    q.partition_point(|x| time(x) < t_ns)
}

/// Least-squares line through (t, y) evaluated at `at` (times in seconds relative to `at`).
fn line_at(points: &[(f64, f64)]) -> f64 {
    let n = points.len() as f64;
    let mt = points.iter().map(|p| p.0).sum::<f64>() / n;
    let my = points.iter().map(|p| p.1).sum::<f64>() / n;
    let stt: f64 = points.iter().map(|p| (p.0 - mt).powi(2)).sum();
    if stt <= 0.0 {
        return my;
    }
    let sty: f64 = points.iter().map(|p| (p.0 - mt) * (p.1 - my)).sum();
    my - (sty / stt) * mt
}

/// Variance of a least-squares line's value at `at` relative to one sample's (times relative
/// to anything): `1/n + (at − t̄)²/Σ(t − t̄)²`.
fn line_variance_scale(times: &[f64], at: f64) -> f64 {
    let n = times.len() as f64;
    if n == 0.0 {
        return f64::INFINITY;
    }
    let mt = times.iter().sum::<f64>() / n;
    let stt: f64 = times.iter().map(|t| (t - mt).powi(2)).sum();
    if stt <= 0.0 {
        return 1.0;
    }
    1.0 / n + (at - mt).powi(2) / stt
}

/// Slope of the least-squares line through (t, y).
fn line_slope(points: &[(f64, f64)]) -> Option<f64> {
    let n = points.len() as f64;
    if points.len() < 2 {
        return None;
    }
    let mt = points.iter().map(|p| p.0).sum::<f64>() / n;
    let my = points.iter().map(|p| p.1).sum::<f64>() / n;
    let stt: f64 = points.iter().map(|p| (p.0 - mt).powi(2)).sum();
    (stt > 0.0).then(|| points.iter().map(|p| (p.0 - mt) * (p.1 - my)).sum::<f64>() / stt)
}

impl History {
    /// The prism's velocity from a line through the newest `fit_samples` station positions.
    pub fn station_velocity(&self, fit_samples: usize) -> Option<Vector3<f64>> {
        let from = self.station.len().saturating_sub(fit_samples.max(2));
        let pts: Vec<&(StationObservation, Vector3<f64>)> = self.station.range(from..).collect();
        let t0 = pts.first()?.0.time_ns;
        let mut v = Vector3::zeros();
        for axis in 0..3 {
            let xy: Vec<(f64, f64)> = pts
                .iter()
                .map(|s| ((s.0.time_ns - t0) as f64 * 1e-9, s.1[axis]))
                .collect();
            v[axis] = line_slope(&xy)?;
        }
        Some(v)
    }

    /// The station's velocity × its mapped times' σ (the newest sample's
    /// `time_sigma_ns`; zero while unknown): where the track lies off along the velocity.
    pub fn station_time_bias_m(&self, fit_samples: usize) -> Vector3<f64> {
        let sigma_s = self
            .station
            .back()
            .map_or(0.0, |s| f64::from(s.0.time_sigma_ns) * 1e-9);
        if sigma_s == 0.0 {
            return Vector3::zeros();
        }
        self.station_velocity(fit_samples)
            .map_or_else(Vector3::zeros, |v| v * sigma_s)
    }

    /// The tilt's rate (η, θ per second) from a line through the newest `fit_samples`.
    pub fn tilt_rate(&self, fit_samples: usize) -> Option<[f64; 2]> {
        let from = self.tilt.len().saturating_sub(fit_samples.max(2));
        let t0 = self.tilt.get(from)?.time_ns;
        let rel = |s: &TiltSample| (s.time_ns - t0) as f64 * 1e-9;
        let eta: Vec<(f64, f64)> = self.tilt.range(from..).map(|s| (rel(s), s.eta_rad)).collect();
        let theta: Vec<(f64, f64)> = self.tilt.range(from..).map(|s| (rel(s), s.theta_rad)).collect();
        Some([line_slope(&eta)?, line_slope(&theta)?])
    }

    /// What a constant-velocity fit over the newest `fit_samples` station samples misses at
    /// `t_ns` under a constant acceleration `a`: `a/2 · (t² − line through (tᵢ, tᵢ²) at t)`.
    pub fn station_fit_acceleration_factor_s2(&self, t_ns: u64, fit_samples: usize) -> f64 {
        let from = self.station.len().saturating_sub(fit_samples.max(1));
        let pts: Vec<(f64, f64)> = self
            .station
            .range(from..)
            .map(|s| {
                let t = (s.0.time_ns as f64 - t_ns as f64) * 1e-9;
                (t, t * t)
            })
            .collect();
        if pts.is_empty() {
            return 0.0;
        }
        -0.5 * line_at(&pts)
    }

    /// An extrapolation's variance relative to one sample's: station and tilt fits at `t_ns`.
    pub fn fit_variance_scales(&self, t_ns: u64, station_fit: usize, tilt_fit: usize) -> (f64, f64) {
        let rel = |time: u64| (time as f64 - t_ns as f64) * 1e-9;
        let from = self.station.len().saturating_sub(station_fit.max(1));
        let st: Vec<f64> = self.station.range(from..).map(|s| rel(s.0.time_ns)).collect();
        let from = self.tilt.len().saturating_sub(tilt_fit.max(1));
        let tt: Vec<f64> = self.tilt.range(from..).map(|s| rel(s.time_ns)).collect();
        (line_variance_scale(&st, 0.0), line_variance_scale(&tt, 0.0))
    }

    pub fn push_station(&mut self, s: StationObservation) {
        let usable = s.flags & station_flags::VALID != 0 && s.flags & station_flags::ANGLES_ONLY == 0;
        if !usable || !(s.slope_distance_m > 0.0) {
            // Kept out of interpolation (`latest` still sees it); remembered, so that nothing
            // is bridged over or projected past it.
            if self.rejected_station.is_none_or(|r| s.time_ns >= r.time_ns) {
                self.rejected_station = Some(s);
            }
            return;
        }
        let p = StationMeasurement {
            hz_rad: s.hz_rad,
            zenith_rad: s.zenith_rad,
            slope_distance_m: s.slope_distance_m,
        }
        .position_m();
        insert_sorted(&mut self.station, (s, p), |x| x.0.time_ns, MAX_STATION);
    }

    pub fn push_tilt(&mut self, t: TiltSample) {
        if t.flags & tilt_flags::VALID == 0 || !(t.eta_rad.is_finite() && t.theta_rad.is_finite()) {
            if self.rejected_tilt.is_none_or(|r| t.time_ns >= r.time_ns) {
                self.rejected_tilt = Some(t);
            }
            return;
        }
        insert_sorted(&mut self.tilt, t, |x| x.time_ns, MAX_TILT);
    }

    /// When the host first held a station and a tilt sample at or after `t_ns` (the instant
    /// `t_ns` became bracketed), if it has.
    pub fn bracketed_since_ns(&self, t_ns: u64) -> Option<u64> {
        let station = self
            .station
            .iter()
            .rev()
            .take_while(|s| s.0.time_ns >= t_ns)
            .map(|s| station_received_ns(&s.0))
            .min()?;
        let tilt = self
            .tilt
            .iter()
            .rev()
            .take_while(|s| s.time_ns >= t_ns)
            .map(tilt_received_ns)
            .min()?;
        Some(station.max(tilt))
    }

    /// The history as it stood when the host had received everything up to `deadline_ns`:
    /// itself when it holds nothing received later (live, the common case), else a copy.
    pub fn received_by(&self, deadline_ns: u64) -> std::borrow::Cow<'_, History> {
        let later = self
            .station
            .iter()
            .any(|s| station_received_ns(&s.0) > deadline_ns)
            || self.tilt.iter().any(|t| tilt_received_ns(t) > deadline_ns)
            || self
                .rejected_station
                .is_some_and(|s| station_received_ns(&s) > deadline_ns)
            || self
                .rejected_tilt
                .is_some_and(|t| tilt_received_ns(&t) > deadline_ns);
        if !later {
            return std::borrow::Cow::Borrowed(self);
        }
        std::borrow::Cow::Owned(History {
            station: self
                .station
                .iter()
                .filter(|s| station_received_ns(&s.0) <= deadline_ns)
                .copied()
                .collect(),
            tilt: self
                .tilt
                .iter()
                .filter(|t| tilt_received_ns(t) <= deadline_ns)
                .copied()
                .collect(),
            rejected_station: self
                .rejected_station
                .filter(|s| station_received_ns(s) <= deadline_ns),
            rejected_tilt: self.rejected_tilt.filter(|t| tilt_received_ns(t) <= deadline_ns),
        })
    }

    /// Station and tilt samples held.
    pub fn sample_counts(&self) -> (usize, usize) {
        (self.station.len(), self.tilt.len())
    }

    pub fn newest_station_ns(&self) -> Option<u64> {
        self.station.back().map(|s| s.0.time_ns)
    }
    pub fn newest_tilt_ns(&self) -> Option<u64> {
        self.tilt.back().map(|s| s.time_ns)
    }

    /// The station observation at `t_ns`: cubic Hermite between the bracketing samples
    /// (tangent at the first from its predecessor to the second, at the second the chord) or a constant-velocity
    /// fit over the last `fit_samples` beyond the newest. `None` if the history is empty or
    /// `t_ns` is older than it (and `allow_extrapolation` is off).
    pub fn station_at(
        &self,
        t_ns: u64,
        allow_extrapolation: bool,
        fit_samples: usize,
    ) -> Option<(StationObservation, Derivation)> {
        let q = &self.station;
        let i = Some(first_at_or_after(q, t_ns, |s| s.0.time_ns)).filter(|&i| i < q.len());
        let rejected = self.rejected_station.map(|r| (r.time_ns, r.flags));
        let (p, template, how, flags) = match i {
            Some(0) if q[0].0.time_ns == t_ns => (
                q[0].1,
                q[0].0,
                Derivation::Interpolated {
                    nearest_ns: t_ns,
                    gap_ns: 0,
                },
                q[0].0.flags,
            ),
            Some(0) => return None,
            Some(i) => {
                let (a, b) = (&q[i - 1], &q[i]);
                let (ta, tb) = (a.0.time_ns as f64, b.0.time_ns as f64);
                let h = (tb - ta) * 1e-9;
                let s = (t_ns as f64 - ta) / (tb - ta);
                // Tangents from the bracket and the sample before it only (the result must not
                // depend on whether a later sample happened to arrive already: replays): the
                // derivatives of the quadratic through the three, exact under a constant
                // acceleration; the chord when there is no sample before.
                let chord = (b.1 - a.1) / h;
                let (d0, d1) = match i {
                    1 => (chord, chord),
                    _ => {
                        let z = &q[i - 2];
                        let h0 = (ta - z.0.time_ns as f64) * 1e-9;
                        let before = (a.1 - z.1) / h0;
                        (
                            (before * h + chord * h0) / (h0 + h),
                            chord + (chord - before) * (h / (h0 + h)),
                        )
                    }
                };
                let (m0, m1) = (d0 * h, d1 * h);
                let (s2, s3) = (s * s, s * s * s);
                let p = (2.0 * s3 - 3.0 * s2 + 1.0) * a.1
                    + (s3 - 2.0 * s2 + s) * m0
                    + (-2.0 * s3 + 3.0 * s2) * b.1
                    + (s3 - s2) * m1;
                let nearest_ns = if t_ns - a.0.time_ns <= b.0.time_ns - t_ns {
                    a.0.time_ns
                } else {
                    b.0.time_ns
                };
                let how = Derivation::Interpolated {
                    nearest_ns,
                    gap_ns: b.0.time_ns - a.0.time_ns,
                };
                let f = derived_flags(
                    STATION_BITS,
                    b.0.flags,
                    [a.0.flags, b.0.flags].into_iter(),
                    rejected,
                    (a.0.time_ns, b.0.time_ns),
                );
                (p, b.0, how, f)
            }
            None => {
                if !allow_extrapolation || q.is_empty() {
                    return None;
                }
                let newest = q[q.len() - 1].0;
                let from = q.len().saturating_sub(fit_samples.max(1));
                let pts: Vec<&(StationObservation, Vector3<f64>)> = q.range(from..).collect();
                let p = Vector3::from_fn(|axis, _| {
                    let xy: Vec<(f64, f64)> = pts
                        .iter()
                        .map(|s| ((s.0.time_ns as f64 - t_ns as f64) * 1e-9, s.1[axis]))
                        .collect();
                    line_at(&xy)
                });
                let f = derived_flags(
                    STATION_BITS,
                    newest.flags,
                    pts.iter().map(|s| s.0.flags),
                    rejected,
                    (newest.time_ns, u64::MAX),
                );
                (
                    p,
                    newest,
                    Derivation::Extrapolated {
                        beyond_ns: t_ns - newest.time_ns,
                    },
                    f,
                )
            }
        };
        let m = StationMeasurement::from_position_m(&p);
        let obs = StationObservation {
            time_ns: t_ns,
            hz_rad: m.hz_rad,
            zenith_rad: m.zenith_rad,
            slope_distance_m: m.slope_distance_m,
            flags,
            ..template
        };
        Some((obs, how))
    }

    /// The tilt at `t_ns`: linear between the bracketing samples, or a constant-rate fit over
    /// the last `fit_samples` beyond the newest.
    pub fn tilt_at(
        &self,
        t_ns: u64,
        allow_extrapolation: bool,
        fit_samples: usize,
    ) -> Option<(TiltSample, Derivation)> {
        let q = &self.tilt;
        let rejected = self.rejected_tilt.map(|r| (r.time_ns, r.flags));
        match Some(first_at_or_after(q, t_ns, |s| s.time_ns)).filter(|&i| i < q.len()) {
            Some(0) if q[0].time_ns == t_ns => Some((
                q[0],
                Derivation::Interpolated {
                    nearest_ns: t_ns,
                    gap_ns: 0,
                },
            )),
            Some(0) => None,
            Some(i) => {
                let (a, b) = (&q[i - 1], &q[i]);
                let w = (t_ns - a.time_ns) as f64 / (b.time_ns - a.time_ns) as f64;
                let nearest_ns = if w <= 0.5 { a.time_ns } else { b.time_ns };
                Some((
                    TiltSample {
                        time_ns: t_ns,
                        eta_rad: a.eta_rad + w * (b.eta_rad - a.eta_rad),
                        theta_rad: a.theta_rad + w * (b.theta_rad - a.theta_rad),
                        flags: derived_flags(
                            TILT_BITS,
                            b.flags,
                            [a.flags, b.flags].into_iter(),
                            rejected,
                            (a.time_ns, b.time_ns),
                        ),
                        ..*b
                    },
                    Derivation::Interpolated {
                        nearest_ns,
                        gap_ns: b.time_ns - a.time_ns,
                    },
                ))
            }
            None if allow_extrapolation && !q.is_empty() => {
                let newest = q[q.len() - 1];
                let from = q.len().saturating_sub(fit_samples.max(1));
                let rel = |s: &TiltSample| (s.time_ns as f64 - t_ns as f64) * 1e-9;
                let eta: Vec<(f64, f64)> = q.range(from..).map(|s| (rel(s), s.eta_rad)).collect();
                let theta: Vec<(f64, f64)> = q.range(from..).map(|s| (rel(s), s.theta_rad)).collect();
                Some((
                    TiltSample {
                        time_ns: t_ns,
                        eta_rad: line_at(&eta),
                        theta_rad: line_at(&theta),
                        flags: derived_flags(
                            TILT_BITS,
                            newest.flags,
                            q.range(from..).map(|s| s.flags),
                            rejected,
                            (newest.time_ns, u64::MAX),
                        ),
                        ..newest
                    },
                    Derivation::Extrapolated {
                        beyond_ns: t_ns - newest.time_ns,
                    },
                ))
            }
            None => None,
        }
    }

    /// The tilt's residual variance (η, θ; rad²) about a straight line through the `n` samples
    /// ending at the first one at or after `t_ns` (the newest when none is): what a vibrating
    /// or accelerating sensor shows that neither interpolation nor a rate fit follows. `None`
    /// with fewer than 3 samples.
    pub fn tilt_residual_variance(&self, t_ns: u64, n: usize) -> Option<[f64; 2]> {
        let q = &self.tilt;
        let end = (first_at_or_after(q, t_ns, |s| s.time_ns) + 1).min(q.len());
        let from = end.saturating_sub(n);
        if end - from < 3 {
            return None;
        }
        let t0 = q[from].time_ns;
        let n = (end - from) as f64;
        // Sums for the line fits of η and θ against t, without collecting the points.
        let (mut st, mut stt) = (0.0, 0.0);
        let (mut sy, mut sty, mut syy) = ([0.0; 2], [0.0; 2], [0.0; 2]);
        for s in q.range(from..end) {
            let t = (s.time_ns - t0) as f64 * 1e-9;
            st += t;
            stt += t * t;
            for (k, y) in [s.eta_rad, s.theta_rad].into_iter().enumerate() {
                sy[k] += y;
                sty[k] += t * y;
                syy[k] += y * y;
            }
        }
        let ctt = stt - st * st / n;
        if !(ctt > 0.0) {
            return None;
        }
        // RSS of the least-squares line = Syy − Sty²/Stt (centred sums).
        Some([0, 1].map(|k| {
            let (cyy, cty) = (syy[k] - sy[k] * sy[k] / n, sty[k] - st * sy[k] / n);
            (cyy - cty * cty / ctt).max(0.0) / (n - 2.0)
        }))
    }

    /// The prism's acceleration around `t_ns` from a quadratic least-squares fit to the
    /// station positions within ±`half_window_s`, using no sample later than the first one at
    /// or after `t_ns` (so that the answer does not depend on arrival timing); ≥ 5 samples.
    pub fn acceleration_at(&self, t_ns: u64, half_window_s: f64) -> Option<Vector3<f64>> {
        let half = (half_window_s * 1e9) as i128;
        let q = &self.station;
        let end = (first_at_or_after(q, t_ns, |s| s.0.time_ns) + 1).min(q.len());
        let start = first_at_or_after(q, (t_ns as i128 - half).max(0) as u64, |s| s.0.time_ns).min(end);
        let pts: Vec<(f64, Vector3<f64>)> = q
            .range(start..end)
            .filter(|s| (s.0.time_ns as i128 - t_ns as i128).abs() <= half)
            .map(|s| ((s.0.time_ns as f64 - t_ns as f64) * 1e-9, s.1))
            .collect();
        if pts.len() < 5 {
            return None;
        }
        // Normal equations of x(t) = c0 + c1 t + c2 t² per axis.
        let mut ata = Matrix3::zeros();
        let mut aty = [Vector3::zeros(); 3];
        for (t, p) in &pts {
            let row = Vector3::new(1.0, *t, t * t);
            ata += row * row.transpose();
            for axis in 0..3 {
                aty[axis] += row * p[axis];
            }
        }
        let inv = ata.try_inverse()?;
        Some(Vector3::from_fn(|axis, _| 2.0 * (inv * aty[axis])[2]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn station(k: u64, v_m_s: f64) -> StationObservation {
        let t = k as f64 * 0.05;
        let p = Vector3::new(12.0 + v_m_s * t, 0.2 * t, 0.5);
        let m = StationMeasurement::from_position_m(&p);
        StationObservation {
            sequence: k + 1,
            time_ns: k * 50_000_000,
            hz_rad: m.hz_rad,
            zenith_rad: m.zenith_rad,
            slope_distance_m: m.slope_distance_m,
            flags: station_flags::VALID,
            ..StationObservation::default()
        }
    }

    fn position(o: &StationObservation) -> Vector3<f64> {
        StationMeasurement {
            hz_rad: o.hz_rad,
            zenith_rad: o.zenith_rad,
            slope_distance_m: o.slope_distance_m,
        }
        .position_m()
    }

    #[test]
    fn interpolation_and_extrapolation_are_exact_for_constant_velocity() {
        let mut h = History::default();
        for k in [0, 2, 1, 3, 4, 5] {
            h.push_station(station(k, 1.0)); // out of order arrival is sorted
        }
        let (o, how) = h.station_at(123_000_000, false, 6).unwrap();
        assert_eq!(
            how,
            Derivation::Interpolated {
                nearest_ns: 100_000_000,
                gap_ns: 50_000_000
            }
        );
        assert_eq!(how.age_ns(123_000_000), 23_000_000);
        let expected = Vector3::new(12.0 + 0.123, 0.2 * 0.123, 0.5);
        assert!(
            (position(&o) - expected).norm() < 1e-9,
            "{}",
            position(&o) - expected
        );
        assert!(h.station_at(300_000_000, false, 6).is_none());
        let (o, how) = h.station_at(300_000_000, true, 6).unwrap();
        assert_eq!(
            how,
            Derivation::Extrapolated {
                beyond_ns: 50_000_000
            }
        );
        assert!((position(&o) - Vector3::new(12.3, 0.06, 0.5)).norm() < 1e-9);
        assert!(h.station_at(0, false, 6).is_some());
    }

    #[test]
    fn interpolation_is_exact_for_constant_acceleration() {
        // Braking at 0.5 m/s² along x, samples at uneven times (station jitter).
        let mut h = History::default();
        let at = |t: f64| Vector3::new(12.0 + 2.0 * t - 0.25 * t * t, 0.1 * t, 0.5);
        for (k, t) in [0.0, 0.048, 0.103, 0.149, 0.205, 0.251].into_iter().enumerate() {
            let m = StationMeasurement::from_position_m(&at(t));
            h.push_station(StationObservation {
                sequence: k as u64,
                time_ns: (t * 1e9) as u64,
                hz_rad: m.hz_rad,
                zenith_rad: m.zenith_rad,
                slope_distance_m: m.slope_distance_m,
                flags: station_flags::VALID,
                ..StationObservation::default()
            });
        }
        for t in [0.12, 0.135, 0.18, 0.23] {
            let (o, _) = h.station_at((t * 1e9) as u64, false, 6).unwrap();
            let e = (position(&o) - at(t)).norm();
            assert!(e < 1e-9, "{t} s: {e} m");
        }
    }

    #[test]
    fn acceleration_of_a_circle() {
        let mut h = History::default();
        let (r, v) = (30.0, 3.0);
        for k in 0..40u64 {
            let a = v / r * k as f64 * 0.1;
            let p = Vector3::new(r * a.cos(), r * a.sin(), 0.0);
            let m = StationMeasurement::from_position_m(&p);
            h.push_station(StationObservation {
                time_ns: k * 100_000_000,
                hz_rad: m.hz_rad,
                zenith_rad: m.zenith_rad,
                slope_distance_m: m.slope_distance_m,
                flags: station_flags::VALID,
                ..StationObservation::default()
            });
        }
        let a = h.acceleration_at(2_000_000_000, 0.5).unwrap();
        assert!((a.norm() - 0.3).abs() < 0.005, "{a}");
        let mut line = History::default();
        for k in 0..20 {
            line.push_station(station(k, 1.0));
        }
        assert!(line.acceleration_at(500_000_000, 0.5).unwrap().norm() < 1e-6);
    }

    fn tilt(k: u64, flags: u32) -> TiltSample {
        TiltSample {
            time_ns: k * 10_000_000,
            eta_rad: k as f64 * 0.001,
            flags,
            ..TiltSample::default()
        }
    }

    #[test]
    fn what_the_sensor_rejected_is_neither_bridged_nor_projected_past() {
        let mut h = History::default();
        for k in 0..5 {
            h.push_tilt(tilt(k, tilt_flags::VALID));
        }
        // Out of range at 50 ms: nothing is predicted beyond it from the good samples before.
        h.push_tilt(tilt(5, tilt_flags::OUT_OF_RANGE));
        let (t, _) = h.tilt_at(55_000_000, true, 5).unwrap();
        assert_eq!(t.flags & tilt_flags::VALID, 0);
        assert_ne!(t.flags & tilt_flags::OUT_OF_RANGE, 0);
        // Back in range at 60 ms: the bracket 40…60 ms spans the rejected sample, 60…70 not.
        h.push_tilt(tilt(6, tilt_flags::VALID));
        h.push_tilt(tilt(7, tilt_flags::VALID));
        assert_eq!(
            h.tilt_at(55_000_000, true, 5).unwrap().0.flags & tilt_flags::VALID,
            0
        );
        assert_eq!(h.tilt_at(65_000_000, true, 5).unwrap().0.flags, tilt_flags::VALID);
        assert_eq!(h.tilt_at(75_000_000, true, 5).unwrap().0.flags, tilt_flags::VALID);
        // The station losing its lock likewise.
        let mut h = History::default();
        for k in 0..4 {
            h.push_station(station(k, 1.0));
        }
        h.push_station(StationObservation {
            flags: station_flags::LOCK_LOST,
            ..station(4, 1.0)
        });
        let (s, _) = h.station_at(230_000_000, true, 6).unwrap();
        assert_eq!(s.flags & station_flags::VALID, 0);
        assert_ne!(s.flags & station_flags::LOCK_LOST, 0);
        assert_eq!(
            h.station_at(120_000_000, true, 6).unwrap().0.flags,
            station_flags::VALID
        );
    }

    #[test]
    fn a_value_from_a_relocking_sample_says_so() {
        let mut h = History::default();
        for k in 0..4 {
            h.push_tilt(tilt(k, tilt_flags::VALID));
        }
        h.push_tilt(tilt(4, tilt_flags::VALID | tilt_flags::CLOCK_RELOCKED));
        let relocked =
            |t: u64, h: &History| h.tilt_at(t, true, 5).unwrap().0.flags & tilt_flags::CLOCK_RELOCKED;
        assert_eq!(relocked(15_000_000, &h), 0);
        assert_ne!(relocked(35_000_000, &h), 0, "interpolated towards it");
        assert_ne!(relocked(45_000_000, &h), 0, "extrapolated from it");
    }

    #[test]
    fn a_tilt_that_moves_faster_than_a_line_shows_its_residual() {
        let mut h = History::default();
        let mut v = History::default();
        for k in 0..40u64 {
            // A straight ramp, and a 0.1° vibration at 5 Hz (100 Hz samples).
            h.push_tilt(TiltSample {
                time_ns: k * 10_000_000,
                eta_rad: k as f64 * 1e-4,
                theta_rad: 0.0,
                flags: tilt_flags::VALID,
                ..TiltSample::default()
            });
            let s = (std::f64::consts::TAU * 5.0 * k as f64 * 0.01).sin();
            v.push_tilt(TiltSample {
                time_ns: k * 10_000_000,
                eta_rad: 0.0,
                theta_rad: 0.1f64.to_radians() * s,
                flags: tilt_flags::VALID,
                ..TiltSample::default()
            });
        }
        let [eta, theta] = h.tilt_residual_variance(205_000_000, 10).unwrap();
        assert!(eta < 1e-20 && theta < 1e-20);
        let [eta, theta] = v.tilt_residual_variance(205_000_000, 10).unwrap();
        assert!(
            eta < 1e-20 && theta.sqrt() > 0.02f64.to_radians(),
            "{}",
            theta.sqrt().to_degrees()
        );
        assert!(v.tilt_residual_variance(5_000_000, 10).is_none(), "two samples");
    }

    #[test]
    fn tilt_linear_between_samples() {
        let mut h = History::default();
        for k in 0..5u64 {
            h.push_tilt(TiltSample {
                time_ns: k * 10_000_000,
                eta_rad: k as f64 * 0.001,
                theta_rad: -(k as f64) * 0.002,
                flags: tilt_flags::VALID,
                ..TiltSample::default()
            });
        }
        let (t, _) = h.tilt_at(15_000_000, false, 5).unwrap();
        assert!((t.eta_rad - 0.0015).abs() < 1e-15 && (t.theta_rad + 0.003).abs() < 1e-15);
        let (t, how) = h.tilt_at(50_000_000, true, 5).unwrap();
        assert!((t.eta_rad - 0.005).abs() < 1e-12);
        assert_eq!(
            how,
            Derivation::Extrapolated {
                beyond_ns: 10_000_000
            }
        );
    }
}
