//! Alignment policies: the tilt and station values that go with a spot (the camera frame's
//! instant).
//! - `latest`: the newest samples as they are (the naive baseline);
//! - `interpolate`: hold the spot until samples after its instant have arrived, then
//!   interpolate (bounded waiting; on timeout, predict and flag `timeout_fallback`);
//! - `extrapolate`: predict from the newest samples at once (lowest latency), flagged
//!   `extrapolated`, and `beyond_horizon` past the configured horizon.

use crate::history::{Derivation, History, station_received_ns, tilt_received_ns};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use tspose_ipc_types::{SpotCentroid, StationObservation, TiltSample, input, policy, pose_flags, stage};
use tspose_model::nalgebra::Vector3;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Policy {
    Latest,
    Interpolate,
    Extrapolate,
    /// The state estimator: a pose for every frame at once.
    #[default]
    Estimate,
    /// The estimator's fixed-lag smoother (`estimator.lag_ms` later).
    EstimateSmoothed,
}

impl Policy {
    pub const ALL: [Policy; 5] = [
        Policy::Latest,
        Policy::Interpolate,
        Policy::Extrapolate,
        Policy::Estimate,
        Policy::EstimateSmoothed,
    ];
    pub fn code(self) -> u32 {
        match self {
            Self::Latest => policy::LATEST,
            Self::Interpolate => policy::INTERPOLATE,
            Self::Extrapolate => policy::EXTRAPOLATE,
            Self::Estimate => policy::ESTIMATE,
            Self::EstimateSmoothed => policy::ESTIMATE_SMOOTHED,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::Latest => "latest",
            Self::Interpolate => "interpolate",
            Self::Extrapolate => "extrapolate",
            Self::Estimate => "estimate",
            Self::EstimateSmoothed => "estimate_smoothed",
        }
    }
    /// The aligner of an alignment policy (`None`: the estimator's policies).
    pub fn aligner(self, config: &AlignConfig) -> Option<Box<dyn Aligner>> {
        match self {
            Self::Latest => Some(Box::new(LatestAligner::default())),
            Self::Interpolate | Self::Extrapolate => Some(Box::new(HistoryAligner {
                policy: self,
                config: *config,
                history: History::default(),
                pending: VecDeque::new(),
                data_now_ns: 0,
                last_spot: None,
            })),
            Self::Estimate | Self::EstimateSmoothed => None,
        }
    }
}

/// Parameters of the interpolating and extrapolating policies.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AlignConfig {
    /// `interpolate`: the longest a spot waits for its bracketing samples.
    pub timeout_ms: f64,
    /// Predictions further than this beyond the newest sample are flagged `beyond_horizon`.
    pub horizon_ms: f64,
    /// Station samples in the constant-velocity fit of a prediction.
    pub station_fit_samples: usize,
    /// Tilt samples in the constant-rate fit of a prediction.
    pub tilt_fit_samples: usize,
    /// Half-width of the window of the acceleration estimate (tilt degradation check).
    pub acceleration_half_window_s: f64,
    /// An interpolation between samples further apart than this is flagged `stale_input`
    /// (raise it for a slow sensor, e.g. a 1 Hz Nivel).
    pub max_gap_ms: f64,
}

impl Default for AlignConfig {
    fn default() -> Self {
        Self {
            timeout_ms: 250.0,
            horizon_ms: 250.0,
            station_fit_samples: 6,
            tilt_fit_samples: 5,
            acceleration_half_window_s: 1.0,
            max_gap_ms: 250.0,
        }
    }
}

/// Samples needed before a rate fit counts as a prediction.
const MIN_FIT_SAMPLES: usize = 3;

/// Tilt samples whose spread about a line judges the sensor's unfollowed motion.
const TILT_RESIDUAL_SAMPLES: usize = 10;

/// The inputs of one pose: the spot, and tilt/station values at the spot's time (raw
/// samples, or values the policy derived from several samples).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignedInputs {
    pub spot: SpotCentroid,
    pub tilt: Option<TiltSample>,
    pub station: Option<StationObservation>,
    /// Pose flags the policy adds (extrapolated, timeout fallback, beyond horizon …).
    pub flags: u32,
    /// The prism's acceleration at the spot's instant, when the history allows an estimate.
    pub acceleration_m_s2: Option<Vector3<f64>>,
    /// The station input's variance relative to one raw observation (an extrapolating fit's
    /// prediction variance), and the tilt input's.
    pub station_variance_scale: f64,
    pub tilt_variance_scale: f64,
    /// What the policy's way of aligning may be off by (σ-sized, systematic): the position
    /// (velocity × a stale input's age, an extrapolation's unmodelled acceleration) and the
    /// tilt (its rate × age).
    pub position_bias_m: Vector3<f64>,
    /// The station's velocity × its mapped times' σ (`StationObservation::time_sigma_ns`): the
    /// clock mapping's offset, common to neighbouring samples, puts the track off by it.
    pub station_time_bias_m: Vector3<f64>,
    pub tilt_bias_rad: [f64; 2],
    /// The tilt's residual variance about a line through the samples around the instant (η, θ;
    /// rad²): the sensor's motion beyond what the policy follows.
    pub tilt_residual_variance_rad2: Option<[f64; 2]>,
    /// Age of each input (spot, tilt, station) to its nearest real sample, as
    /// [`tspose_ipc_types::Pose::input_age_ns`] reports it.
    pub input_age_ns: [i64; 3],
}

impl AlignedInputs {
    /// The inputs as they are, nothing derived.
    pub fn raw(spot: SpotCentroid, tilt: Option<TiltSample>, station: Option<StationObservation>) -> Self {
        let age = |time_ns: Option<u64>| time_ns.map_or(0, |t| age_ns(spot.time_ns, t));
        Self {
            input_age_ns: [0, age(tilt.map(|t| t.time_ns)), age(station.map(|s| s.time_ns))],
            tilt_residual_variance_rad2: None,
            spot,
            tilt,
            station,
            flags: 0,
            acceleration_m_s2: None,
            station_variance_scale: 1.0,
            tilt_variance_scale: 1.0,
            position_bias_m: Vector3::zeros(),
            station_time_bias_m: Vector3::zeros(),
            tilt_bias_rad: [0.0; 2],
        }
    }
}

/// `pose_time − input_time`, saturated.
pub(crate) fn age_ns(pose_time: u64, input_time: u64) -> i64 {
    (pose_time as i128 - input_time as i128).clamp(i64::MIN as i128, i64::MAX as i128) as i64
}

pub trait Aligner {
    fn policy(&self) -> Policy;
    fn push_spot(&mut self, spot: SpotCentroid);
    fn push_tilt(&mut self, tilt: TiltSample);
    fn push_station(&mut self, station: StationObservation);
    /// The next spot whose inputs are ready at `now_ns`, in time order.
    fn pop_ready(&mut self, now_ns: u64) -> Option<AlignedInputs>;
    /// When the policy wants to be asked again without new input (timeouts).
    fn next_deadline_ns(&self) -> Option<u64> {
        None
    }
    /// The inputs a spot arriving at `now_ns` would get, computed without changing anything:
    /// a rehearsal that warms the caches just before the next spot (predictive wait).
    fn rehearse(&self, _now_ns: u64) -> Option<AlignedInputs> {
        None
    }
}

/// The naive baseline: each spot with the newest tilt and station sample received. A short
/// history only says how far they may be off (rate × age, for the covariance).
#[derive(Debug, Default)]
pub struct LatestAligner {
    pending: VecDeque<SpotCentroid>,
    tilt: Option<TiltSample>,
    station: Option<StationObservation>,
    history: History,
}

/// Samples of the rate estimates of `latest`'s covariance.
const LATEST_RATE_SAMPLES: usize = 4;

impl Aligner for LatestAligner {
    fn policy(&self) -> Policy {
        Policy::Latest
    }
    fn push_spot(&mut self, spot: SpotCentroid) {
        self.pending.push_back(spot);
    }
    fn push_tilt(&mut self, tilt: TiltSample) {
        if self.tilt.is_none_or(|t| tilt.time_ns >= t.time_ns) {
            self.tilt = Some(tilt);
        }
        self.history.push_tilt(tilt);
    }
    fn push_station(&mut self, station: StationObservation) {
        if self.station.is_none_or(|s| station.time_ns >= s.time_ns) {
            self.station = Some(station);
        }
        self.history.push_station(station);
    }
    fn pop_ready(&mut self, _now_ns: u64) -> Option<AlignedInputs> {
        let spot = self.pending.pop_front()?;
        let mut inputs = AlignedInputs::raw(spot, self.tilt, self.station);
        let age_s = |time_ns: u64| (spot.time_ns as f64 - time_ns as f64) * 1e-9;
        if let (Some(s), Some(v)) = (self.station, self.history.station_velocity(LATEST_RATE_SAMPLES)) {
            inputs.position_bias_m = v * age_s(s.time_ns);
        }
        inputs.station_time_bias_m = self.history.station_time_bias_m(LATEST_RATE_SAMPLES);
        if let (Some(t), Some(rate)) = (self.tilt, self.history.tilt_rate(LATEST_RATE_SAMPLES)) {
            inputs.tilt_bias_rad = [rate[0] * age_s(t.time_ns), rate[1] * age_s(t.time_ns)];
        }
        inputs.acceleration_m_s2 = self.history.acceleration_at(spot.time_ns, 1.0);
        inputs.tilt_residual_variance_rad2 = self
            .history
            .tilt_residual_variance(spot.time_ns, TILT_RESIDUAL_SAMPLES);
        Some(inputs)
    }
}

/// `interpolate` and `extrapolate` over a history of samples.
pub struct HistoryAligner {
    policy: Policy,
    config: AlignConfig,
    history: History,
    pending: VecDeque<SpotCentroid>,
    /// The newest receive time any input carried: how far the data has come.
    data_now_ns: u64,
    /// The last spot aligned (the template of a rehearsal).
    last_spot: Option<SpotCentroid>,
}

/// `interpolate` times a spot out once the data has come this far past its deadline (inputs
/// received before the deadline may still be on their way through other topics).
const TIMEOUT_SLACK_NS: u64 = 20_000_000;

impl HistoryAligner {
    fn received_ns(spot: &SpotCentroid) -> u64 {
        let t = spot.trail.stamps_ns[stage::FUSION_RECEIVED];
        if t == 0 { spot.time_ns } else { t }
    }

    fn predict(&self, history: &History, spot: SpotCentroid, extra_flags: u32) -> AlignedInputs {
        let t = spot.time_ns;
        let c = &self.config;
        let station = history.station_at(t, true, c.station_fit_samples);
        let tilt = history.tilt_at(t, true, c.tilt_fit_samples);
        let horizon_ns = (c.horizon_ms * 1e6) as u64;
        let mut flags = extra_flags;
        let (n_station, n_tilt) = history.sample_counts();
        for (how, n) in [(station.map(|s| s.1), n_station), (tilt.map(|s| s.1), n_tilt)] {
            if let Some(Derivation::Extrapolated { beyond_ns }) = how {
                flags |= pose_flags::EXTRAPOLATED;
                // A rate needs a few samples; a prediction from fewer is no prediction.
                if beyond_ns > horizon_ns || n < MIN_FIT_SAMPLES {
                    flags |= pose_flags::BEYOND_HORIZON;
                }
            }
        }
        let mut inputs = AlignedInputs::raw(spot, tilt.map(|s| s.0), station.map(|s| s.0));
        // Ages to the nearest real sample; a wide bracket is a gap bridged, not a measurement.
        let max_gap_ns = (c.max_gap_ms * 1e6) as u64;
        for (k, how) in [
            (input::TILT, tilt.map(|s| s.1)),
            (input::STATION, station.map(|s| s.1)),
        ] {
            if let Some(how) = how {
                inputs.input_age_ns[k] = how.age_ns(t);
                if matches!(how, Derivation::Interpolated { gap_ns, .. } if gap_ns > max_gap_ns) {
                    flags |= pose_flags::STALE_INPUT;
                }
            }
        }
        inputs.flags = flags;
        inputs.station_time_bias_m = history.station_time_bias_m(c.station_fit_samples);
        inputs.acceleration_m_s2 = history.acceleration_at(t, c.acceleration_half_window_s);
        inputs.tilt_residual_variance_rad2 = history.tilt_residual_variance(t, TILT_RESIDUAL_SAMPLES);
        if let Some((_, Derivation::Extrapolated { beyond_ns })) = station {
            let (scale, _) = history.fit_variance_scales(t, c.station_fit_samples, c.tilt_fit_samples);
            inputs.station_variance_scale = scale;
            let _ = beyond_ns;
            if let Some(a) = inputs.acceleration_m_s2 {
                inputs.position_bias_m = a * self
                    .history
                    .station_fit_acceleration_factor_s2(t, c.station_fit_samples);
            }
        }
        if let Some((_, Derivation::Extrapolated { .. })) = tilt {
            let (_, scale) = history.fit_variance_scales(t, c.station_fit_samples, c.tilt_fit_samples);
            inputs.tilt_variance_scale = scale;
        }
        inputs
    }
}

impl Aligner for HistoryAligner {
    fn policy(&self) -> Policy {
        self.policy
    }
    fn push_spot(&mut self, spot: SpotCentroid) {
        self.data_now_ns = self.data_now_ns.max(spot.time_ns);
        self.pending.push_back(spot);
    }
    fn push_tilt(&mut self, tilt: TiltSample) {
        self.data_now_ns = self.data_now_ns.max(tilt_received_ns(&tilt));
        self.history.push_tilt(tilt);
    }
    fn push_station(&mut self, station: StationObservation) {
        self.data_now_ns = self.data_now_ns.max(station_received_ns(&station));
        self.history.push_station(station);
    }

    /// `interpolate` decides by the data's own receive times, so that a replay at any speed
    /// decides as the live run did: a spot at `t` is interpolated from the history as it stood
    /// when `t` became bracketed, if that was by `t + timeout_ms`; otherwise it falls back to the
    /// history as it stood at that deadline, once the data (or, with every input stalled, the
    /// wall clock) has passed it.
    fn pop_ready(&mut self, now_ns: u64) -> Option<AlignedInputs> {
        let spot = *self.pending.front()?;
        let t = spot.time_ns;
        let timeout_ns = (self.config.timeout_ms * 1e6) as u64;
        let deadline_ns = t.saturating_add(timeout_ns);
        let inputs = match self.policy {
            Policy::Extrapolate => self.predict(&self.history, spot, 0),
            _ if let Some(since) = self.history.bracketed_since_ns(t)
                && since <= deadline_ns =>
            {
                self.predict(&self.history.received_by(since), spot, 0)
            }
            _ => {
                let by_data = self.data_now_ns >= deadline_ns.saturating_add(TIMEOUT_SLACK_NS);
                let waited_ns = now_ns.saturating_sub(Self::received_ns(&spot));
                let by_wall = waited_ns >= timeout_ns.saturating_add(TIMEOUT_SLACK_NS);
                if !(by_data || by_wall) {
                    return None;
                }
                let then = self.history.received_by(deadline_ns);
                self.predict(&then, spot, pose_flags::TIMEOUT_FALLBACK)
            }
        };
        self.pending.pop_front();
        self.last_spot = Some(spot);
        Some(inputs)
    }

    fn rehearse(&self, now_ns: u64) -> Option<AlignedInputs> {
        let mut spot = self.last_spot?;
        spot.time_ns += now_ns.saturating_sub(Self::received_ns(&spot));
        Some(self.predict(&self.history, spot, 0))
    }

    fn next_deadline_ns(&self) -> Option<u64> {
        if self.policy != Policy::Interpolate {
            return None;
        }
        self.pending
            .front()
            .map(|s| Self::received_ns(s) + (self.config.timeout_ms * 1e6) as u64 + TIMEOUT_SLACK_NS)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tspose_ipc_types::{station_flags, tilt_flags};

    fn tilt(t_ms: u64) -> TiltSample {
        TiltSample {
            time_ns: t_ms * 1_000_000,
            eta_rad: 0.01,
            flags: tilt_flags::VALID,
            ..TiltSample::default()
        }
    }
    fn station(t_ms: u64) -> StationObservation {
        StationObservation {
            time_ns: t_ms * 1_000_000,
            hz_rad: 0.0,
            zenith_rad: 1.5,
            slope_distance_m: 20.0 + t_ms as f64 * 1e-3,
            flags: station_flags::VALID,
            ..StationObservation::default()
        }
    }
    fn spot(t_ms: u64, received_ms: u64) -> SpotCentroid {
        let mut s = SpotCentroid {
            time_ns: t_ms * 1_000_000,
            ..SpotCentroid::default()
        };
        s.trail.stamp(stage::FUSION_RECEIVED, received_ms * 1_000_000);
        s
    }

    #[test]
    fn latest_takes_the_newest_samples() {
        let mut a = LatestAligner::default();
        a.push_tilt(TiltSample {
            time_ns: 10,
            eta_rad: 0.1,
            ..TiltSample::default()
        });
        a.push_tilt(TiltSample {
            time_ns: 5,
            eta_rad: 0.2,
            ..TiltSample::default()
        });
        a.push_spot(SpotCentroid {
            time_ns: 12,
            ..SpotCentroid::default()
        });
        let r = a.pop_ready(0).unwrap();
        assert_eq!(
            r.tilt.unwrap().eta_rad,
            0.1,
            "an older late sample does not replace a newer one"
        );
        assert!(r.station.is_none());
        assert!(a.pop_ready(0).is_none());
    }

    #[test]
    fn interpolate_waits_for_brackets_then_times_out() {
        let mut a = Policy::Interpolate.aligner(&AlignConfig::default()).unwrap();
        for t in [0, 10, 20, 30] {
            a.push_tilt(tilt(t));
        }
        a.push_station(station(0));
        a.push_spot(spot(25, 27));
        assert!(
            a.pop_ready(30_000_000).is_none(),
            "no station sample after 25 ms yet"
        );
        assert_eq!(
            a.next_deadline_ns(),
            Some(297_000_000),
            "timeout and slack after receipt"
        );
        a.push_station(station(50));
        let r = a.pop_ready(80_000_000).unwrap();
        assert_eq!(r.flags, 0);
        let s = r.station.unwrap();
        assert_eq!(s.time_ns, 25_000_000);
        assert!((s.slope_distance_m - 20.025).abs() < 1e-9);
        // A spot whose samples never come: predicted after the timeout, flagged.
        a.push_spot(spot(100, 102));
        assert!(a.pop_ready(200_000_000).is_none());
        assert!(a.pop_ready(352_000_000).is_none(), "within the slack");
        let r = a.pop_ready(372_000_000).unwrap();
        assert_ne!(r.flags & pose_flags::TIMEOUT_FALLBACK, 0);
        assert_ne!(r.flags & pose_flags::EXTRAPOLATED, 0);
    }

    #[test]
    fn interpolate_decides_time_outs_by_the_data_so_a_replay_decides_as_live() {
        // Tilt every 10 ms received 5 ms late; the station every 50 ms received 30 ms late,
        // except those measured from 300 to 550 ms, which a stalled link delivers at 900 ms: the
        // spots after 250 ms whose deadline comes first time out live. Live: each message at its receive time,
        // the loop woken then. Replay at speed 0: everything pushed at once.
        let mut messages: Vec<(u64, u8, u64)> = Vec::new(); // (receive ms, kind, time ms)
        for t in (0..=1000).step_by(10) {
            messages.push((t + 5, 0, t));
            messages.push((t + 2, 2, t));
        }
        for t in (0..=1000).step_by(50) {
            let rx = if (300..=550).contains(&t) { 900 } else { t + 30 };
            messages.push((rx, 1, t));
        }
        messages.sort();
        let push = |a: &mut Box<dyn Aligner>, (rx, kind, t): (u64, u8, u64)| match kind {
            0 => a.push_tilt(TiltSample {
                receive_time_ns: rx * 1_000_000,
                ..tilt(t)
            }),
            1 => a.push_station(StationObservation {
                receive_time_ns: rx * 1_000_000,
                ..station(t)
            }),
            _ => a.push_spot(spot(t, rx)),
        };
        let config = AlignConfig::default();
        let mut live = Policy::Interpolate.aligner(&config).unwrap();
        let mut live_out = Vec::new();
        for m in &messages {
            push(&mut live, *m);
            while let Some(r) = live.pop_ready(m.0 * 1_000_000) {
                live_out.push(r);
            }
        }
        let mut replay = Policy::Interpolate.aligner(&config).unwrap();
        let mut replay_out = Vec::new();
        for m in &messages {
            push(&mut replay, *m);
        }
        while let Some(r) = replay.pop_ready(0) {
            replay_out.push(r);
        }
        let timed_out = live_out
            .iter()
            .filter(|r| r.flags & pose_flags::TIMEOUT_FALLBACK != 0)
            .count();
        assert!(timed_out >= 4, "{timed_out} time-outs live");
        let n = live_out.len().min(replay_out.len());
        assert!(n > 90, "{} live, {} replayed", live_out.len(), replay_out.len());
        for (l, r) in live_out[..n].iter().zip(&replay_out[..n]) {
            assert_eq!(l.spot.time_ns, r.spot.time_ns);
            assert_eq!(l.flags, r.flags, "spot at {} ns", l.spot.time_ns);
            assert_eq!(l.station, r.station, "spot at {} ns", l.spot.time_ns);
            assert_eq!(l.tilt, r.tilt);
        }
    }

    #[test]
    fn a_bridged_gap_is_flagged_and_ages_count_to_the_nearest_sample() {
        let config = AlignConfig::default();
        let mut a = Policy::Interpolate.aligner(&config).unwrap();
        for t in (0..=1000).step_by(10) {
            a.push_tilt(tilt(t));
        }
        // Station samples every 50 ms, then a 400 ms gap (a lock loss) from 100 to 500 ms.
        for t in [0, 50, 100, 500, 550] {
            a.push_station(station(t));
        }
        a.push_spot(spot(60, 61));
        let r = a.pop_ready(70_000_000).unwrap();
        assert_eq!(r.flags & pose_flags::STALE_INPUT, 0);
        assert_eq!(
            r.input_age_ns[input::STATION],
            10_000_000,
            "50 ms is the nearer sample"
        );
        assert_eq!(r.input_age_ns[input::TILT], 0);
        a.push_spot(spot(300, 301));
        let r = a.pop_ready(600_000_000).unwrap();
        assert_ne!(
            r.flags & pose_flags::STALE_INPUT,
            0,
            "a 400 ms bracket > max_gap_ms"
        );
        assert_eq!(r.input_age_ns[input::STATION], 200_000_000);
        a.push_spot(spot(520, 521));
        let r = a.pop_ready(600_000_000).unwrap();
        assert_eq!(r.flags & pose_flags::STALE_INPUT, 0);
        assert_eq!(r.input_age_ns[input::STATION], 20_000_000);
        // Beyond the newest sample: the age is how far beyond it.
        let mut e = Policy::Extrapolate.aligner(&config).unwrap();
        for t in [0, 50, 100] {
            e.push_station(station(t));
            e.push_tilt(tilt(t));
        }
        e.push_spot(spot(130, 131));
        let r = e.pop_ready(131_000_000).unwrap();
        assert_eq!(r.input_age_ns[input::STATION], 30_000_000);
        assert_eq!(r.input_age_ns[input::TILT], 30_000_000);
    }

    #[test]
    fn extrapolate_answers_at_once_and_flags_the_horizon() {
        let mut a = Policy::Extrapolate.aligner(&AlignConfig::default()).unwrap();
        for t in [0, 10, 20] {
            a.push_tilt(tilt(t));
        }
        for t in [0, 50, 100] {
            a.push_station(station(t));
        }
        a.push_spot(spot(130, 131));
        let r = a.pop_ready(131_000_000).unwrap();
        assert_eq!(r.flags, pose_flags::EXTRAPOLATED);
        assert!((r.station.unwrap().slope_distance_m - 20.130).abs() < 1e-9);
        a.push_spot(spot(600, 601));
        let r = a.pop_ready(601_000_000).unwrap();
        assert_ne!(r.flags & pose_flags::BEYOND_HORIZON, 0);
    }

    #[test]
    fn the_station_times_sigma_puts_the_track_off_along_its_velocity() {
        // 1 m/s along the beam (the station test samples), times σ 0.3 ms: 0.3 mm; unknown: 0.
        for policy in [Policy::Latest, Policy::Interpolate, Policy::Extrapolate] {
            for (sigma_ns, expected_m) in [(300_000u32, 0.3e-3), (0, 0.0)] {
                let mut a = policy.aligner(&AlignConfig::default()).unwrap();
                for t in [0, 10, 20, 30, 40, 50] {
                    a.push_tilt(tilt(t));
                }
                for t in [0, 20, 40, 60] {
                    a.push_station(StationObservation {
                        time_sigma_ns: sigma_ns,
                        ..station(t)
                    });
                }
                a.push_spot(spot(30, 31));
                let r = a.pop_ready(200_000_000).unwrap();
                let b = r.station_time_bias_m.norm();
                assert!((b - expected_m).abs() < 1e-9, "{policy:?}: {b} m");
            }
        }
    }
}
