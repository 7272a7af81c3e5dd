//! The state estimator of policies `estimate` and `estimate_smoothed`: an error-state extended
//! Kalman filter over the prism's track (position, velocity, acceleration, jerk in T) and the
//! sensor's attitude (`R_TS`, angular rate and acceleration in T).
//!
//! Every measurement is fused at its own mapped time: the station's polar observation, the
//! spot (u, v) through the camera model (two attitude DOF, free of acceleration), the
//! inclinometer as specific force `a + α × r + ω × (ω × r) + g·ẑ` in S. Measurements are kept in
//! a time-ordered chain with the belief after each; a late one (the station's ~30 ms) is
//! inserted at its time and the chain re-filtered from there.
//!
//! Which measurements a frame's pose includes is fixed by the data, not by arrival timing: all
//! those the host had received by the frame's instant (`receive_time_ns ≤ time_ns`), so a
//! replay of the same inputs gives the same poses. The smoother's pose of a frame comes from
//! the chain once a frame `lag_ms` later has been filtered (Rauch–Tung–Striebel backwards).

use crate::pose::{NoiseModel, SigmaLimits, pose_from_parts};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use tspose_ipc_types::{
    Pose, SpotCentroid, StationObservation, TiltSample, input, model_status, pose_flags, spot_flags,
    station_flags, tilt_flags, topic,
};
use tspose_model::nalgebra::{Matrix2, Matrix3, Matrix6, SMatrix, SVector, Vector2, Vector3, Vector6};
use tspose_model::{
    Calibration, CameraChecks, GRAVITY_M_S2, PixelPoint, RawObservation, StationMeasurement, TiltReading,
    exp_rotation, lever_arm_acceleration, log_rotation, skew, solve_pose_with, spot_from_beam, spot_jacobian,
    tilt_from_specific_force, tilt_jacobian, wrap_pi,
};

/// Error-state dimension: δp, δv, δa, δj, δθ, δω, δα (3 each), δb_η, and the roll vibration's
/// δγ, δγ̇, δω_v, and the track's turn rate squared δκ.
pub const N: usize = 26;
const P: usize = 0;
const V: usize = 3;
const A: usize = 6;
const J: usize = 9;
const TH: usize = 12;
const W: usize = 15;
const AL: usize = 18;
/// The η reading's bias: the inclinometer's η zero and the camera mount's rotation about Y_S
/// (which moves the camera's pitch) together. Observable whenever the camera sees the beam
/// and the station holds the track: η − camera pitch is the along-beam acceleration / g plus
/// it. The θ zero is not estimated: only gravity sees the rotation about the beam.
const BE: usize = 21;
/// A vibration about X_S (`roll_vibration_hz`): its angle γ (rad, the attitude is `R·Rx(γ)`),
/// rate γ̇ and angular frequency ω_v (rad/s), an oscillator γ̈ = −ω_v²·γ driven by white angular
/// acceleration. Without one configured these states stay at zero, unseen.
const VB: usize = 22;
const VR: usize = 23;
const VF: usize = 24;
/// The square of the track's horizontal turn rate, κ = ω_t² ((rad/s)², ≥ 0): the horizontal
/// acceleration and jerk turn as an oscillator, j̇ = −κ·a, so that a turn at constant speed
/// (a and j rotating at ω_t) needs no snap. κ = 0 is the constant-jerk track.
const KT: usize = 25;

type Cov = SMatrix<f64, N, N>;

/// A sensor that rejected a sample this recently (ns of measurement time before the frame)
/// flags the pose as missing it: a saturating inclinometer flickers in and out of range, and
/// the samples in range between say nothing of the acceleration that saturates it.
const REJECTED_HOLD_NS: u64 = 100_000_000;

/// A (re)started track rests on its start's assumptions (the acceleration's σ among them)
/// until the station has been fused this many times: its poses say `estimator_reset` until
/// then.
const SETTLING_STATION_SAMPLES: usize = 5;

/// The η bias's random walk, rad²/s ((0.0001°)² per second), and the σ it starts with when
/// the calibration states no uncertainty (rad).
const ETA_BIAS_WALK_RAD2_S: f64 = 3.0e-12;
const ETA_BIAS_FLOOR_RAD: f64 = 1e-6;
/// The roll vibration's frequency random walk, (rad/s)²/s ((0.02 Hz)² per second), and the
/// variance its states keep when no vibration is configured (decoupled, never seen; positive
/// for the smoother).
const VIBRATION_FREQUENCY_WALK_RAD2_S3: f64 = 0.0158;
/// The variance a switched-off state (the vibration's, the turn's) keeps: decoupled, unseen.
const UNUSED_STATE_VARIANCE: f64 = 1e-12;
/// κ's bound: a turn of 1 rad/s (the series of `turn_coefficients` converge far beyond).
const MAX_TURN_RATE_SQUARED: f64 = 1.0;
/// The tightest turn an acceleration onset is taken to begin (a turn at ω needs v ≥ ω·r: near
/// rest the velocity's direction is noise, no turn).
const TURN_MIN_RADIUS_M: f64 = 1.0;
/// The slowest track whose tilt across the beam is taken for a jerk step: a turn bends a slow
/// track little (a⊥ = v·ω), and there a mean across the beam is more likely roll's. At rest
/// (braking's stop, in `tspose evaluate`) it put the roll 5σ off unflagged for 0.16 s.
const LATERAL_JERK_STEP_MIN_SPEED_M_S: f64 = 0.5;
type ErrorState = SVector<f64, N>;

/// Settings of the estimator (`[estimator]` of the fusion config).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorConfig {
    /// Spectral density of the prism's snap (white noise driving the jerk), (m/s⁴)²·s per axis:
    /// the floor, for a still prism; it adapts upwards (`track_adapt_max`).
    pub snap_psd_m2_s7: f64,
    /// The same for the vertical axis: the station alone sees it (the tilt only through
    /// sin(tilt)/g), and a lower floor left its height over-confident.
    pub vertical_snap_psd_m2_s7: f64,
    /// Spectral density of the angular jerk (white noise driving the angular acceleration),
    /// (rad/s³)²·s, about the sensor's X_S (roll, about the beam: only gravity sees it), Y_S
    /// and Z_S (the camera sees those): the floor, for a still sensor; it adapts upwards
    /// (`angular_adapt_max`).
    pub angular_jerk_psd_rad2_s5: [f64; 3],
    /// The angular process noise follows the innovations, up to these factors: about X_S from
    /// the mean of the tilt's along that rotation, about Y_S and Z_S from the spot's; over
    /// about this many samples.
    pub angular_adapt_max: [f64; 2],
    /// The limit about X_S when the vibration is modelled (`roll_vibration_hz`): the oscillator
    /// follows it, the white angular jerk what is left (with 1e7 the smoother's roll σ was
    /// pessimistic, error/σ 0.62 in the tuning harness).
    pub vibration_angular_adapt_max: f64,
    pub angular_adapt_samples: f64,
    /// Innovation gates: normalised innovation squared above these is not fused (χ² 99.9 %
    /// for 2 and 3 DOF by default).
    pub gate_2dof: f64,
    pub gate_3dof: f64,
    /// The same for the squared running mean of the tilt's normalised innovation along X_S
    /// (16: 4σ; its samples are correlated over `angular_adapt_samples`, so a χ²₁ quantile
    /// would be exceeded often): above it the track's jerk stepped within the mean's window.
    pub gate_1dof: f64,
    /// The tilt's mean along Y_S (the track's acceleration across the beam, which the tilt does
    /// not tell from roll) above `gate_1dof` is taken for a jerk step of the track, as along
    /// X_S, while the roll's process-noise factor is below this: a roll that has been steady is
    /// more likely to disagree because the track turned (an arc's onset or end) than because it
    /// began to move. Above it the roll's adaptation follows the tilt alone (1e4: the 2° roll
    /// oscillation of `dynamic.toml` set it off, 2 % of its poses flagged). 0: never.
    pub lateral_jerk_step_roll_factor_max: f64,
    /// For this long after the tilt's mean along X_S showed a jerk step of the track, its mean
    /// across the beam above `gate_1dof_in_manoeuvre` (9: 3σ) is taken for a further one
    /// whatever the roll's factor: a manoeuvre comes in steps (at dynamic-fast's arc end the
    /// spline's jerk steps by 0.3–0.4 m/s³ every 0.3 s), and after the first the roll's factor
    /// had often risen past `lateral_jerk_step_roll_factor_max` before the mean reached
    /// `gate_1dof`: the roll drifted with the lateral acceleration's error (0.1–0.2° RMS over all
    /// poses on 7 of 40 seeds). The further steps do not extend the window, nor do the
    /// station's or the tilt's gated manoeuvres open it: on `turn` (2° of roll oscillating) they
    /// could keep it open in a live run and not in its replay (`record_replay` failed 2 of 4
    /// runs; it also fails now and then without them). 0.5 s set it off on a still sensor
    /// (99.3 → 98.8 % unflagged). 0: never.
    pub manoeuvre_window_s: f64,
    pub gate_1dof_in_manoeuvre: f64,
    /// A disagreement is a manoeuvre only if a step up to these explains it (larger ones stay
    /// rejected: a prism does not jump).
    pub max_manoeuvre_acceleration_m_s2: f64,
    pub max_manoeuvre_angular_acceleration_deg_s2: f64,
    /// Consecutive gated measurements of the tilt or the spot that restart the estimator.
    pub reset_after_gated: u32,
    /// Consecutive gated station observations that restart it.
    pub reset_after_gated_station: u32,
    /// Uncertainty of the station's mapped times (the clock mapping's residual offset, common
    /// to neighbouring samples: RMS 60–150 µs on the simulated 20 Hz station from 2 s after
    /// start, idle or beside 3 busy cores; 80–290 µs at 10 Hz): the track is off along the
    /// velocity by it, added to the pose's covariance. The floor: a sample's own σ from its
    /// mapping (`StationObservation::time_sigma_ns`) counts where larger.
    pub station_time_sigma_ms: f64,
    /// The station's mapped times' scatter from sample to sample (the clock mapping following
    /// the link's jitter): a sample is off by the velocity times it, added to its noise. The
    /// simulated station's: 15–35 µs (see `station_time_sigma_ms`); a station whose time
    /// fields have 1 ms resolution scatters by 0.29 ms.
    pub station_time_jitter_ms: f64,
    /// Uncertainty of a frame's mapped time: the pose at a time off by δt is off by the
    /// velocity and the angular rate times δt (added to the pose's covariance).
    pub frame_time_sigma_ms: f64,
    /// The track's process noise adapts to the station's innovations: up to this factor while
    /// their normalised squares average above 1 (the track curves more than the noise allows),
    /// back down to 1 while they average below; the average runs over about this many samples.
    pub track_adapt_max: f64,
    pub track_adapt_samples: f64,
    /// The tilt's and the spot's noise likewise (up to this factor, over 5× as many samples).
    pub noise_adapt_max: f64,
    /// How far back late measurements are still fused (ms of measurement time).
    pub buffer_ms: f64,
    /// `estimate_smoothed`: the fixed lag.
    pub lag_ms: f64,
    /// `estimate_smoothed`: a frame is published at the latest this long after `lag_ms`
    /// without later frames (end of a stream).
    pub smoother_timeout_ms: f64,
    /// Initial σ of the track's derivatives and the angular rates (a start or a reset).
    pub initial_velocity_m_s: f64,
    pub initial_acceleration_m_s2: f64,
    /// The vertical acceleration's initial σ: machines seldom start lifting, and the station
    /// (vertical σ ≈ 0.1 mm) confirms it within a few samples.
    pub initial_vertical_acceleration_m_s2: f64,
    pub initial_jerk_m_s3: f64,
    pub initial_attitude_deg: f64,
    pub initial_angular_rate_deg_s: f64,
    pub initial_angular_acceleration_deg_s2: f64,
    /// A spot after this long without one (ms, e.g. the beam blocked) that fails its gate
    /// re-acquires the attitude: from the beam with the newest tilt (eqs 6–10), its σ and the
    /// angular rates' back at their initial values, the track kept. The prediction over the
    /// gap is no prior to gate it with.
    pub reacquire_after_ms: f64,
    /// A vibration of the attitude about X_S (roll, which only the inclinometer sees) at about
    /// this frequency (Hz): modelled as an oscillator whose angle, rate and frequency are
    /// estimated. Without it the roll follows a vibration only through its white-angular-jerk
    /// process noise, and its σ says so. None (off) by default.
    pub roll_vibration_hz: Option<f64>,
    /// The σ of that frequency's prior (Hz).
    pub roll_vibration_hz_sigma: f64,
    /// The vibration's amplitude prior (σ, deg) and the spectral density of the white angular
    /// acceleration that lets its amplitude and phase wander, (rad/s²)²·s: its amplitude² grows
    /// by psd/ω_v² per second.
    pub roll_vibration_amplitude_deg: f64,
    pub roll_vibration_psd_rad2_s3: f64,
    /// The track's turn: the σ of the prior of its turn rate squared κ ((rad/s)²; 0: no turn
    /// state, the constant-jerk track) and the spectral density of its random walk
    /// ((rad/s)⁴/s).
    pub turn_rate_squared_sigma_rad2_s2: f64,
    pub turn_rate_squared_psd_rad4_s5: f64,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        Self {
            snap_psd_m2_s7: 1e-8,
            vertical_snap_psd_m2_s7: 1e-7,
            angular_jerk_psd_rad2_s5: [1e-7, 1e-5, 1e-5],
            angular_adapt_max: [1e7, 1e6],
            vibration_angular_adapt_max: 1e4,
            angular_adapt_samples: 10.0,
            gate_2dof: 13.82,
            gate_3dof: 16.27,
            gate_1dof: 16.0,
            lateral_jerk_step_roll_factor_max: 3e3,
            manoeuvre_window_s: 0.3,
            gate_1dof_in_manoeuvre: 9.0,
            max_manoeuvre_acceleration_m_s2: 20.0,
            max_manoeuvre_angular_acceleration_deg_s2: 2000.0,
            reset_after_gated: 20,
            reset_after_gated_station: 4,
            station_time_sigma_ms: 0.12,
            station_time_jitter_ms: 0.05,
            frame_time_sigma_ms: 0.0,
            track_adapt_max: 1e3,
            track_adapt_samples: 10.0,
            noise_adapt_max: 1e4,
            buffer_ms: 500.0,
            lag_ms: 100.0,
            smoother_timeout_ms: 200.0,
            initial_velocity_m_s: 3.0,
            initial_acceleration_m_s2: 1.0,
            initial_vertical_acceleration_m_s2: 0.1,
            initial_jerk_m_s3: 1.0,
            initial_attitude_deg: 1.0,
            initial_angular_rate_deg_s: 10.0,
            initial_angular_acceleration_deg_s2: 20.0,
            reacquire_after_ms: 100.0,
            roll_vibration_hz: None,
            roll_vibration_hz_sigma: 0.5,
            roll_vibration_amplitude_deg: 0.05,
            roll_vibration_psd_rad2_s3: 3e-5,
            turn_rate_squared_sigma_rad2_s2: 0.05,
            turn_rate_squared_psd_rad4_s5: 1e-5,
        }
    }
}

impl EstimatorConfig {
    /// The process-noise factors' limits about X_S (with or without the vibration modelled) and
    /// about Y_S, Z_S.
    fn angular_adapt_limits(&self) -> [f64; 2] {
        let about_x = match self.roll_vibration_hz {
            Some(_) => self.vibration_angular_adapt_max,
            None => self.angular_adapt_max[0],
        };
        [about_x, self.angular_adapt_max[1]]
    }

    pub fn validate(&self) -> Result<(), String> {
        for (key, v) in [
            ("snap_psd_m2_s7", self.snap_psd_m2_s7),
            ("vertical_snap_psd_m2_s7", self.vertical_snap_psd_m2_s7),
            ("angular_jerk_psd_rad2_s5[0]", self.angular_jerk_psd_rad2_s5[0]),
            ("angular_jerk_psd_rad2_s5[1]", self.angular_jerk_psd_rad2_s5[1]),
            ("angular_jerk_psd_rad2_s5[2]", self.angular_jerk_psd_rad2_s5[2]),
            ("gate_2dof", self.gate_2dof),
            ("gate_3dof", self.gate_3dof),
            ("gate_1dof", self.gate_1dof),
            ("gate_1dof_in_manoeuvre", self.gate_1dof_in_manoeuvre),
            (
                "max_manoeuvre_acceleration_m_s2",
                self.max_manoeuvre_acceleration_m_s2,
            ),
            (
                "max_manoeuvre_angular_acceleration_deg_s2",
                self.max_manoeuvre_angular_acceleration_deg_s2,
            ),
            ("track_adapt_samples", self.track_adapt_samples),
            ("angular_adapt_samples", self.angular_adapt_samples),
            ("buffer_ms", self.buffer_ms),
            ("lag_ms", self.lag_ms),
            ("smoother_timeout_ms", self.smoother_timeout_ms),
            ("initial_velocity_m_s", self.initial_velocity_m_s),
            ("initial_acceleration_m_s2", self.initial_acceleration_m_s2),
            (
                "initial_vertical_acceleration_m_s2",
                self.initial_vertical_acceleration_m_s2,
            ),
            ("initial_jerk_m_s3", self.initial_jerk_m_s3),
            ("initial_attitude_deg", self.initial_attitude_deg),
            ("reacquire_after_ms", self.reacquire_after_ms),
            ("roll_vibration_hz", self.roll_vibration_hz.unwrap_or(1.0)),
            ("roll_vibration_hz_sigma", self.roll_vibration_hz_sigma),
            ("roll_vibration_amplitude_deg", self.roll_vibration_amplitude_deg),
            ("roll_vibration_psd_rad2_s3", self.roll_vibration_psd_rad2_s3),
            ("initial_angular_rate_deg_s", self.initial_angular_rate_deg_s),
            (
                "initial_angular_acceleration_deg_s2",
                self.initial_angular_acceleration_deg_s2,
            ),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("estimator.{key} must be a positive number, not {v}"));
            }
        }
        if !(self.manoeuvre_window_s >= 0.0 && self.manoeuvre_window_s.is_finite()) {
            return Err(format!(
                "estimator.manoeuvre_window_s must be a finite time ≥ 0, not {}",
                self.manoeuvre_window_s
            ));
        }
        if !(self.lateral_jerk_step_roll_factor_max >= 0.0
            && self.lateral_jerk_step_roll_factor_max.is_finite())
        {
            return Err(format!(
                "estimator.lateral_jerk_step_roll_factor_max must be a finite factor ≥ 0, not {}",
                self.lateral_jerk_step_roll_factor_max
            ));
        }
        if !(self.noise_adapt_max >= 1.0 && self.noise_adapt_max.is_finite()) {
            return Err(format!(
                "estimator.noise_adapt_max must be a finite factor ≥ 1, not {}",
                self.noise_adapt_max
            ));
        }
        for (key, v) in [
            ("angular_adapt_max[0]", self.angular_adapt_max[0]),
            ("angular_adapt_max[1]", self.angular_adapt_max[1]),
            ("vibration_angular_adapt_max", self.vibration_angular_adapt_max),
        ] {
            if !(v >= 1.0 && v.is_finite()) {
                return Err(format!("estimator.{key} must be a finite factor ≥ 1, not {v}"));
            }
        }
        if !(self.track_adapt_max >= 1.0 && self.track_adapt_max.is_finite()) {
            return Err(format!(
                "estimator.track_adapt_max must be a finite factor ≥ 1, not {}",
                self.track_adapt_max
            ));
        }
        if !(self.frame_time_sigma_ms >= 0.0 && self.frame_time_sigma_ms.is_finite()) {
            return Err(format!(
                "estimator.frame_time_sigma_ms must be a finite σ ≥ 0, not {}",
                self.frame_time_sigma_ms
            ));
        }
        if !(self.station_time_jitter_ms >= 0.0 && self.station_time_jitter_ms.is_finite()) {
            return Err(format!(
                "estimator.station_time_jitter_ms must be a finite σ ≥ 0, not {}",
                self.station_time_jitter_ms
            ));
        }
        for (key, v) in [
            (
                "turn_rate_squared_sigma_rad2_s2",
                self.turn_rate_squared_sigma_rad2_s2,
            ),
            (
                "turn_rate_squared_psd_rad4_s5",
                self.turn_rate_squared_psd_rad4_s5,
            ),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(format!("estimator.{key} must be finite and ≥ 0, not {v}"));
            }
        }
        if !(self.station_time_sigma_ms >= 0.0 && self.station_time_sigma_ms.is_finite()) {
            return Err(format!(
                "estimator.station_time_sigma_ms must be a finite σ ≥ 0, not {}",
                self.station_time_sigma_ms
            ));
        }
        if self.reset_after_gated == 0 || self.reset_after_gated_station == 0 {
            return Err(
                "estimator.reset_after_gated and reset_after_gated_station must be at least 1".into(),
            );
        }
        Ok(())
    }
}

/// The nominal state.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Nominal {
    p: Vector3<f64>,
    v: Vector3<f64>,
    a: Vector3<f64>,
    j: Vector3<f64>,
    r: Matrix3<f64>,
    w: Vector3<f64>,
    al: Vector3<f64>,
    b_eta: f64,
    /// The roll vibration's angle, rate and angular frequency (`VB`, `VR`, `VF`).
    vib: f64,
    vib_rate: f64,
    vib_omega: f64,
    /// The turn rate squared κ (`KT`).
    turn: f64,
}

impl Nominal {
    fn inject(&mut self, dx: &ErrorState) {
        self.p += dx.fixed_rows::<3>(P);
        self.v += dx.fixed_rows::<3>(V);
        self.a += dx.fixed_rows::<3>(A);
        self.j += dx.fixed_rows::<3>(J);
        self.r = orthonormalise(&(exp_rotation(&dx.fixed_rows::<3>(TH).into_owned()) * self.r));
        self.w += dx.fixed_rows::<3>(W);
        self.al += dx.fixed_rows::<3>(AL);
        self.b_eta += dx[BE];
        self.vib += dx[VB];
        self.vib_rate += dx[VR];
        self.vib_omega += dx[VF];
        self.turn = (self.turn + dx[KT]).clamp(0.0, MAX_TURN_RATE_SQUARED);
    }

    /// X_S in T: the axis of the roll vibration.
    fn roll_axis(&self) -> Vector3<f64> {
        self.r.column(0).into_owned()
    }

    /// The sensor's attitude `R_TS`: the slow one turned by the vibration about X_S.
    fn attitude(&self) -> Matrix3<f64> {
        if self.vib == 0.0 {
            return self.r;
        }
        exp_rotation(&(self.roll_axis() * self.vib)) * self.r
    }

    /// The angular rate and acceleration in T, the vibration's (γ̇, γ̈ = −ω_v²·γ) included.
    fn angular_rate(&self) -> Vector3<f64> {
        self.w + self.roll_axis() * self.vib_rate
    }

    fn angular_acceleration(&self) -> Vector3<f64> {
        self.al - self.roll_axis() * (self.vib_omega * self.vib_omega * self.vib)
    }

    /// `self ⊟ other` as an error state.
    fn difference(&self, other: &Nominal) -> ErrorState {
        let mut d = ErrorState::zeros();
        d.fixed_rows_mut::<3>(P).copy_from(&(self.p - other.p));
        d.fixed_rows_mut::<3>(V).copy_from(&(self.v - other.v));
        d.fixed_rows_mut::<3>(A).copy_from(&(self.a - other.a));
        d.fixed_rows_mut::<3>(J).copy_from(&(self.j - other.j));
        d.fixed_rows_mut::<3>(TH)
            .copy_from(&log_rotation(&(self.r * other.r.transpose())));
        d.fixed_rows_mut::<3>(W).copy_from(&(self.w - other.w));
        d.fixed_rows_mut::<3>(AL).copy_from(&(self.al - other.al));
        d[BE] = self.b_eta - other.b_eta;
        d[VB] = self.vib - other.vib;
        d[VR] = self.vib_rate - other.vib_rate;
        d[VF] = self.vib_omega - other.vib_omega;
        d[KT] = self.turn - other.turn;
        d
    }
}

/// The covariance of the position and of the attitude `R·Rx(γ)` (δp, δθ + X_S·δγ).
fn position_attitude_covariance(b: &Belief) -> Matrix6<f64> {
    let p = &b.p;
    let rows = [P, P + 1, P + 2, TH, TH + 1, TH + 2];
    let mut c = Matrix6::from_fn(|i, j| p[(rows[i], rows[j])]);
    // E·P·Eᵀ with E = [I 0; 0 I u] over (δp, δθ, δγ), u = X_S: the attitude rows gain u·δγ.
    let u = b.x.roll_axis();
    let cross = Vector6::from_fn(|j, _| p[(VB, rows[j])]);
    for i in 0..3 {
        for j in 0..6 {
            c[(3 + i, j)] += u[i] * cross[j];
            c[(j, 3 + i)] += u[i] * cross[j];
        }
        for k in 0..3 {
            c[(3 + i, 3 + k)] += u[i] * u[k] * p[(VB, VB)];
        }
    }
    c
}

fn orthonormalise(r: &Matrix3<f64>) -> Matrix3<f64> {
    let q = tspose_model::nalgebra::UnitQuaternion::from_matrix(r);
    q.to_rotation_matrix().into_inner()
}

/// A belief: nominal state and error covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Belief {
    x: Nominal,
    p: Cov,
    /// Process-noise factors (≥ 1) following the innovations: track (station), rotation about
    /// X_S (tilt), about Y_S and Z_S (spot).
    q_scale: [f64; 3],
    /// Running means of the tilt's normalised innovation along the rotation about X_S and along
    /// the acceleration along X_S and along Y_S (0 when the model fits: a lagging model shows as
    /// a mean, white noise does not).
    tilt_innovation_mean: [f64; 3],
    /// Noise factors of the tilt and the spot, following their innovations once the process
    /// noise they drive is at its limit (≥ 1).
    r_scale: [f64; 2],
    /// Time since the tilt's mean along X_S last showed a jerk step of the track (s).
    since_jerk_step_s: f64,
}

/// One measurement in the chain.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Measurement {
    /// `time_shift_s`: how far this sample moved the station's clock mapping (its time base
    /// jumped: the track by the velocity times it).
    Station {
        m: StationMeasurement,
        time_shift_s: f64,
        /// The mapped time's σ as the clock mapping judged it (s), 0 unknown.
        time_sigma_s: f64,
    },
    Spot(PixelPoint),
    Tilt(TiltReading),
    /// A frame without a usable spot: the belief at its time, nothing fused.
    Frame,
    /// A sample its sensor reported unusable (out of range, lock lost, angles only): nothing
    /// fused, but no pose after it counts that sensor as present until it reports again.
    Rejected {
        sensor: usize,
    },
}

impl Measurement {
    fn sensor(&self) -> usize {
        match self {
            Self::Spot(_) | Self::Frame => input::SPOT,
            Self::Tilt(_) => input::TILT,
            Self::Station { .. } => input::STATION,
            Self::Rejected { sensor } => *sensor,
        }
    }

    /// The sensor's topic name.
    fn sensor_name(&self) -> &'static str {
        [topic::SPOT, topic::TILT, topic::STATION][self.sensor()]
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Entry {
    time_ns: u64,
    /// Order among equal times: station, tilt, spot.
    rank: u8,
    sequence: u64,
    measurement: Measurement,
    /// Belief predicted to `time_ns` (before this measurement).
    prior: Belief,
    /// Belief after it.
    post: Belief,
    gated: bool,
    /// Consecutive gated measurements of this sensor up to this one.
    gated_run: u32,
    /// A manoeuvre began between the previous measurement of this sensor and this one.
    onset: bool,
    /// Its time came from a clock mapping that was (re-)locking.
    unsettled: bool,
}

impl Entry {
    fn key(&self) -> (u64, u8, u64) {
        (self.time_ns, self.rank, self.sequence)
    }
}

/// The transition of the error state over `dt` and its process noise.
fn transition(x: &Nominal, dt: f64, cfg: &EstimatorConfig, q_scale: [f64; 3]) -> (Nominal, Cov, Cov) {
    let (dt2, dt3) = (dt * dt, dt * dt * dt);
    let phi = x.w * dt + x.al * (0.5 * dt2);
    let rot = exp_rotation(&phi);
    let turning = turn_coefficients(x.turn, dt);
    let straight = turn_coefficients(0.0, dt);
    let mut next = Nominal {
        r: rot * x.r,
        w: x.w + x.al * dt,
        al: x.al,
        b_eta: x.b_eta,
        ..*x
    };
    let mut f = Cov::identity();
    // The track per axis: horizontally the turn's oscillator, vertically constant jerk.
    for k in 0..3 {
        let t = if k < 2 { &turning } else { &straight };
        let (a, j) = (x.a[k], x.j[k]);
        let c = &t.c;
        next.p[k] = x.p[k] + x.v[k] * dt + c[2] * a + c[3] * j;
        next.v[k] = x.v[k] + c[1] * a + c[2] * j;
        next.a[k] = c[0] * a + c[1] * j;
        next.j[k] = -x.turn * c[1] * a + c[0] * j;
        for (row, col, v) in [
            (P, V, dt),
            (P, A, c[2]),
            (P, J, c[3]),
            (V, A, c[1]),
            (V, J, c[2]),
            (A, A, c[0]),
            (A, J, c[1]),
            (J, A, t.j_from_a),
            (J, J, c[0]),
        ] {
            f[(row + k, col + k)] = v;
        }
        if k < 2 {
            let d = &t.d;
            for (row, v) in [
                (P, d[2] * a + d[3] * j),
                (V, d[1] * a + d[2] * j),
                (A, d[0] * a + d[1] * j),
                (J, t.d_j_from_a * a + d[0] * j),
            ] {
                f[(row + k, KT)] = v;
            }
        }
    }
    let i3 = Matrix3::<f64>::identity();
    for (row, col, c) in [(TH, W, dt), (TH, AL, 0.5 * dt2), (W, AL, dt)] {
        f.fixed_view_mut::<3, 3>(row, col).copy_from(&(i3 * c));
    }
    f.fixed_view_mut::<3, 3>(TH, TH).copy_from(&rot);
    let mut q = Cov::zeros();
    let qs = Matrix3::from_diagonal(&Vector3::new(
        cfg.snap_psd_m2_s7,
        cfg.snap_psd_m2_s7,
        cfg.vertical_snap_psd_m2_s7,
    )) * q_scale[0];
    let qa_s = cfg.angular_jerk_psd_rad2_s5;
    let qa =
        x.r * Matrix3::from_diagonal(&Vector3::new(
            qa_s[0] * q_scale[1],
            qa_s[1] * q_scale[2],
            qa_s[2] * q_scale[2],
        )) * x.r.transpose();
    let (dt4, dt5) = (dt2 * dt2, dt2 * dt3);
    let (dt6, dt7) = (dt3 * dt3, dt3 * dt2 * dt2);
    // White snap through four integrators (p, v, a, j), white angular jerk through three.
    let track = [
        [dt7 / 252.0, dt6 / 72.0, dt5 / 30.0, dt4 / 24.0],
        [dt6 / 72.0, dt5 / 20.0, dt4 / 8.0, dt3 / 6.0],
        [dt5 / 30.0, dt4 / 8.0, dt3 / 3.0, dt2 / 2.0],
        [dt4 / 24.0, dt3 / 6.0, dt2 / 2.0, dt],
    ];
    let turn = [
        [dt5 / 20.0, dt4 / 8.0, dt3 / 6.0],
        [dt4 / 8.0, dt3 / 3.0, dt2 / 2.0],
        [dt3 / 6.0, dt2 / 2.0, dt],
    ];
    for (a, ra) in [P, V, A, J].iter().enumerate() {
        for (b, rb) in [P, V, A, J].iter().enumerate() {
            q.fixed_view_mut::<3, 3>(*ra, *rb).copy_from(&(qs * track[a][b]));
        }
    }
    for (a, ra) in [TH, W, AL].iter().enumerate() {
        for (b, rb) in [TH, W, AL].iter().enumerate() {
            q.fixed_view_mut::<3, 3>(*ra, *rb)
                .copy_from(&(i3 * (qa * turn[a][b])));
        }
    }
    // The zero drifts (temperature): a slow random walk, which also keeps its variance
    // positive for the smoother.
    q[(BE, BE)] = ETA_BIAS_WALK_RAD2_S * dt;
    q[(KT, KT)] = if cfg.turn_rate_squared_sigma_rad2_s2 > 0.0 {
        cfg.turn_rate_squared_psd_rad4_s5 * dt
    } else {
        0.0
    };
    if cfg.roll_vibration_hz.is_some() {
        let v = vibration_transition(x, dt);
        (next.vib, next.vib_rate) = (v.next[0], v.next[1]);
        for (i, row) in [VB, VR].into_iter().enumerate() {
            for (k, col) in [VB, VR, VF].into_iter().enumerate() {
                f[(row, col)] = v.f[i][k];
            }
            for (k, col) in [VB, VR].into_iter().enumerate() {
                q[(row, col)] = cfg.roll_vibration_psd_rad2_s3 * v.q[i][k];
            }
        }
        q[(VF, VF)] = VIBRATION_FREQUENCY_WALK_RAD2_S3 * dt;
    }
    (next, f, q)
}

/// The track's step over `dt` on an axis turning at ω_t (κ = ω_t²): p' = p + v·dt + c₂·a + c₃·j,
/// v' = v + c₁·a + c₂·j, a' = c₀·a + c₁·j, j' = −κ·c₁·a + c₀·j with c₀ = cos ω_t·dt,
/// c₁ = sin(ω_t·dt)/ω_t, c₂ = (1 − c₀)/ω_t², c₃ = (dt − c₁)/ω_t² (their series in κ·dt², which
/// also hold at κ = 0: constant jerk), and their derivatives by κ.
struct TurnStep {
    c: [f64; 4],
    d: [f64; 4],
    j_from_a: f64,
    d_j_from_a: f64,
}

fn turn_coefficients(kappa: f64, dt: f64) -> TurnStep {
    let x = kappa * dt * dt;
    let mut c = [0.0; 4];
    let mut d = [0.0; 4];
    for m in 0..4 {
        // Sₘ(x) = Σₙ (−x)ⁿ/(2n + m)! and Sₘ'(x); cₘ = dtᵐ·Sₘ(κ·dt²).
        let mut factorial: f64 = (1..=m).map(|k| k as f64).product();
        let (mut power, mut previous) = (1.0, 0.0);
        let (mut sum, mut derivative) = (0.0, 0.0);
        for n in 0..8 {
            if n > 0 {
                let k = (2 * n + m) as f64;
                factorial *= (k - 1.0) * k;
                previous = power;
                power *= -x;
            }
            sum += power / factorial;
            derivative -= n as f64 * previous / factorial;
        }
        let scale = dt.powi(m as i32);
        c[m] = sum * scale;
        d[m] = derivative * scale * dt * dt;
    }
    TurnStep {
        c,
        d,
        j_from_a: -kappa * c[1],
        d_j_from_a: -c[1] - kappa * d[1],
    }
}

/// The roll vibration over `dt`: the oscillator's exact step, its Jacobian (rows γ, γ̇; columns
/// γ, γ̇, ω_v) and the process noise of unit white angular acceleration (γ, γ̇).
struct VibrationStep {
    next: [f64; 2],
    f: [[f64; 3]; 2],
    q: [[f64; 2]; 2],
}

fn vibration_transition(x: &Nominal, dt: f64) -> VibrationStep {
    let (g, gd) = (x.vib, x.vib_rate);
    let w = x.vib_omega.max(1e-3);
    let (s, c) = (w * dt).sin_cos();
    let s2 = (2.0 * w * dt).sin();
    VibrationStep {
        next: [c * g + s / w * gd, -w * s * g + c * gd],
        f: [
            [c, s / w, -s * dt * g + gd * (c * dt * w - s) / (w * w)],
            [-w * s, c, -(s + w * c * dt) * g - s * dt * gd],
        ],
        q: [
            [(dt - s2 / (2.0 * w)) / (2.0 * w * w), s * s / (2.0 * w * w)],
            [s * s / (2.0 * w * w), (dt + s2 / (2.0 * w)) / 2.0],
        ],
    }
}

/// `F·M` for the transition `f` over `dt`, by rows (F is block-sparse: the chains
/// p ← v ← a ⇄ j ← κ per axis and θ ← ω ← α, the attitude block, the vibration's oscillator).
fn transition_rows(m: &Cov, dt: f64, f: &Cov) -> Cov {
    let h2 = 0.5 * dt * dt;
    let rot = f.fixed_view::<3, 3>(TH, TH);
    let mut out = *m;
    for c in 0..N {
        for row in [VB, VR] {
            out[(row, c)] = f[(row, VB)] * m[(VB, c)] + f[(row, VR)] * m[(VR, c)] + f[(row, VF)] * m[(VF, c)];
        }
        for k in 0..3 {
            let (p, v, a, j) = (m[(P + k, c)], m[(V + k, c)], m[(A + k, c)], m[(J + k, c)]);
            let turn = m[(KT, c)];
            let row = |r: usize| f[(r + k, A + k)] * a + f[(r + k, J + k)] * j + f[(r + k, KT)] * turn;
            out[(P + k, c)] = p + dt * v + row(P);
            out[(V + k, c)] = v + row(V);
            out[(A + k, c)] = row(A);
            out[(J + k, c)] = row(J);
            let (w, al) = (m[(W + k, c)], m[(AL + k, c)]);
            out[(TH + k, c)] = rot[(k, 0)] * m[(TH, c)]
                + rot[(k, 1)] * m[(TH + 1, c)]
                + rot[(k, 2)] * m[(TH + 2, c)]
                + dt * w
                + h2 * al;
            out[(W + k, c)] = w + dt * al;
        }
    }
    out
}

/// `F·P·Fᵀ` by rows twice (`F·(F·P)ᵀ`, P symmetric).
fn propagate(dt: f64, f: &Cov, p: &Cov) -> Cov {
    transition_rows(&transition_rows(p, dt, f).transpose(), dt, f)
}

/// The belief `dt` later, its process noise scaled by its `q_scale`.
fn predict(b: &Belief, dt: f64, cfg: &EstimatorConfig) -> Belief {
    if dt == 0.0 {
        return *b;
    }
    let (x, f, q) = transition(&b.x, dt, cfg, b.q_scale);
    let p = propagate(dt, &f, &b.p) + q;
    Belief {
        x,
        p: (p + p.transpose()) * 0.5,
        since_jerk_step_s: b.since_jerk_step_s + dt,
        ..*b
    }
}

/// The belief with covariance added for a manoeuvre that began within the last `onset_s`: a
/// step `δ` of the highest-order group `at` (the track's acceleration, the attitude's angular
/// acceleration) and what it did since to the lower ones (covariance augmentation on
/// manoeuvre detection), twice its size.
fn augment(b: &Belief, at: usize, delta: &Vector3<f64>, onset_s: f64) -> Belief {
    // The step at a uniformly unknown instant of the interval T: the lower derivatives moved
    // by δ·τ, δ·τ²/2 (τ the time since), mean at τ = T/2 and a spread about it.
    let lowest = if at < TH { P } else { TH };
    let mut mean = ErrorState::zeros();
    let mut spread = ErrorState::zeros();
    let t = onset_s;
    for (k, (m, s)) in [
        (0usize, (1.0, 0.0)),
        (1, (t / 2.0, t / 12f64.sqrt())),
        (2, (t * t / 6.0, t * t / 8.0)),
    ] {
        if k > (at - lowest) / 3 {
            break;
        }
        let row = at - 3 * k;
        mean.fixed_rows_mut::<3>(row).copy_from(&(delta * (2.0 * m)));
        spread.fixed_rows_mut::<3>(row).copy_from(&(delta * (2.0 * s)));
    }
    let mut out = *b;
    out.p += mean * mean.transpose() + spread * spread.transpose();
    out
}

/// The belief allowing for the turn an acceleration step from `before` to `after` (m/s², in T)
/// may have begun or ended: at velocity v the horizontal acceleration across it, a⊥, turns the
/// track at ω = a⊥/v, whose jerk is ω ẑ × a⊥. The jerk steps by the difference, or by the new
/// turn's jerk where a step spread over several samples shows only part of it each time (its
/// direction no prior: the tilt does not tell a lateral step from roll), ω ≤ v/`TURN_MIN_RADIUS_M`.
fn augment_turn_step(b: &Belief, before: &Vector3<f64>, after: &Vector3<f64>, onset_s: f64) -> Belief {
    let v = b.x.v.xy();
    let speed = v.norm();
    if speed < 1e-9 {
        return *b;
    }
    let along = v / speed;
    let turn_jerk = |a: &Vector3<f64>| {
        let across = Vector2::new(-along.y, along.x) * (along.x * a.y - along.y * a.x);
        let omega = (across.norm() / speed)
            .min(speed / TURN_MIN_RADIUS_M)
            .min(MAX_TURN_RATE_SQUARED.sqrt());
        Vector2::new(-across.y, across.x) * omega
    };
    let (new, old) = (turn_jerk(after), turn_jerk(before));
    let jerk = (new - old).norm().max(new.norm());
    augment_horizontal(b, J, jerk, onset_s)
}

/// `augment` by a step of `size` in any horizontal direction (X and Y of T).
fn augment_horizontal(b: &Belief, at: usize, size: f64, onset_s: f64) -> Belief {
    let b = augment(b, at, &Vector3::new(size, 0.0, 0.0), onset_s);
    augment(&b, at, &Vector3::new(0.0, size, 0.0), onset_s)
}

/// The least-norm change of the 3-state group at `first` that explains the innovation of `m`.
fn explaining_change<const M: usize>(m: &Linear<M>, first: usize) -> Option<Vector3<f64>> {
    let h = m.h.fixed_view::<M, 3>(0, first).into_owned();
    // Regularised normal equations: a tilt does not see the specific force's magnitude, a
    // spot not the rotation about the beam.
    let normal = h.transpose() * h;
    let eps = 1e-9 * normal.trace().max(1e-300);
    let x = (normal + Matrix3::identity() * eps).try_inverse()? * h.transpose() * m.innovation;
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// A linearised measurement: innovation, Jacobian, noise.
struct Linear<const M: usize> {
    innovation: SVector<f64, M>,
    h: SMatrix<f64, M, N>,
    r: SMatrix<f64, M, M>,
    /// States the measurement depends on but does not update (their gain is 0: a Schmidt
    /// "consider" update; their uncertainty still enters S and the covariance).
    consider: std::ops::Range<usize>,
}

/// What an update did.
// Moved once per update like the `Option<Belief>` before it; a box would allocate per update.
#[allow(clippy::large_enum_variant)]
enum Outcome<const M: usize> {
    /// Fused.
    Fused(Belief, Innovation<M>),
    /// The innovation failed the gate: nothing fused.
    Gated(Innovation<M>),
    /// S was singular or not finite.
    Unusable,
}

/// How an innovation compared with its covariance S.
struct Innovation<const M: usize> {
    /// Normalised innovation squared νᵀ·S⁻¹·ν.
    nis: f64,
    s_inv: SMatrix<f64, M, M>,
}

/// The Kalman update in Joseph form, if the innovation passes the gate.
/// The attitude (the belief's nominal one kept), the angular rate and acceleration as at a
/// start: zero rates, their initial σ, uncorrelated with the rest; a start knows nothing of the
/// motion, so their process noise and the measurement noise begin at their limits and 1, and
/// come down as the innovations allow.
fn start_angular(b: &mut Belief, cfg: &EstimatorConfig) {
    b.x.w = Vector3::zeros();
    b.x.al = Vector3::zeros();
    for k in TH..AL + 3 {
        b.p.row_mut(k).fill(0.0);
        b.p.column_mut(k).fill(0.0);
    }
    for (k, s) in [
        (TH, cfg.initial_attitude_deg.to_radians()),
        (W, cfg.initial_angular_rate_deg_s.to_radians()),
        (AL, cfg.initial_angular_acceleration_deg_s2.to_radians()),
    ] {
        b.p.fixed_view_mut::<3, 3>(k, k)
            .copy_from(&(Matrix3::identity() * (s * s)));
    }
    b.x.vib = 0.0;
    b.x.vib_rate = 0.0;
    for k in [VB, VR] {
        b.p.row_mut(k).fill(0.0);
        b.p.column_mut(k).fill(0.0);
    }
    let (amplitude, omega) = match cfg.roll_vibration_hz {
        Some(_) => (cfg.roll_vibration_amplitude_deg.to_radians(), b.x.vib_omega),
        None => (UNUSED_STATE_VARIANCE.sqrt(), 1.0),
    };
    b.p[(VB, VB)] = amplitude * amplitude;
    b.p[(VR, VR)] = (amplitude * omega).powi(2);
    [b.q_scale[1], b.q_scale[2]] = cfg.angular_adapt_limits();
    b.r_scale = [1.0; 2];
    b.tilt_innovation_mean = [0.0; 3];
}

/// `A·Hᵀ` over H's non-zero columns: a measurement sees few of the states.
fn times_ht<const M: usize>(a: &Cov, h: &SMatrix<f64, M, N>) -> SMatrix<f64, N, M> {
    let mut out = SMatrix::<f64, N, M>::zeros();
    for k in 0..N {
        for r in 0..M {
            let hrk = h[(r, k)];
            if hrk != 0.0 {
                out.column_mut(r).axpy(hrk, &a.column(k), 1.0);
            }
        }
    }
    out
}

fn update<const M: usize>(b: &Belief, m: &Linear<M>, gate: f64) -> Outcome<M> {
    let pht = times_ht(&b.p, &m.h);
    let s = m.h * pht + m.r;
    let Some(s_inv) = s.try_inverse() else {
        return Outcome::Unusable;
    };
    let nis = (m.innovation.transpose() * s_inv * m.innovation)[0];
    if !nis.is_finite() {
        return Outcome::Unusable;
    }
    if !(nis <= gate) {
        return Outcome::Gated(Innovation { nis, s_inv });
    }
    let mut k = pht * s_inv;
    for row in m.consider.clone() {
        k.row_mut(row).fill(0.0);
    }
    // (I − KH)·P·(I − KH)ᵀ + K·R·Kᵀ without forming I − KH: X = P − K·(PHᵀ)ᵀ,
    // X − (X·Hᵀ − K·R)·Kᵀ.
    let x_ = b.p - k * pht.transpose();
    let p = x_ - (times_ht(&x_, &m.h) - k * m.r) * k.transpose();
    let mut x = b.x;
    x.inject(&(k * m.innovation));
    Outcome::Fused(
        Belief {
            x,
            p: (p + p.transpose()) * 0.5,
            ..*b
        },
        Innovation { nis, s_inv },
    )
}

/// What a station time base later by `dt_s` changes in the state: the track is off along the
/// velocity, v·δt, and the attitude, which keeps the camera's beam, turns with the beam by
/// p × v·δt / d².
fn time_base_change(x: &Nominal, dt_s: f64) -> ErrorState {
    let mut w = ErrorState::zeros();
    let d2 = x.p.norm_squared();
    if d2 > 0.0 {
        let vs = x.v * dt_s;
        w.fixed_rows_mut::<3>(P).copy_from(&vs);
        w.fixed_rows_mut::<3>(TH).copy_from(&(x.p.cross(&vs) / d2));
    }
    w
}

/// The belief moved to a station time base `dt_s` later than the one its track was fused on.
fn with_time_base_shift(mut b: Belief, dt_s: f64) -> Belief {
    if dt_s != 0.0 {
        b.x.inject(&time_base_change(&b.x, -dt_s));
    }
    b
}

/// A factor following a sensor's innovations: up while their normalised squares per DOF
/// (`z`, capped so that one outlier moves it little) average above the aim, down while below,
/// by exp((z − aim)/n) a sample, within [1, `max`]. The aim, 5 % above 1, pulls the factor
/// down where the innovations cannot tell (process noise far below the sensor's: the floor
/// serves).
fn adapt(scale: f64, z: f64, n: f64, max: f64) -> f64 {
    const AIM: f64 = 1.05;
    (scale * ((z.min(9.0) - AIM) / n).exp()).clamp(1.0, max)
}

/// The running mean over about `n` samples of an innovation's normalised component along
/// `direction` (what one state moves), and its square scaled to χ²₁ (the mean's variance is
/// 1/(2n − 1) when the model fits): white noise leaves it near 1, a lagging model does not.
fn mean_statistic(
    s_inv: &Matrix2<f64>,
    direction: &Vector2<f64>,
    innovation: &Vector2<f64>,
    mean: f64,
    n: f64,
) -> (f64, f64) {
    let w = s_inv * direction;
    let u = w.dot(innovation) / w.dot(direction).max(1e-300).sqrt();
    let m = mean + (u.clamp(-3.0, 3.0) - mean) / n;
    (m * m * (2.0 * n - 1.0), m)
}

/// An update of the tilt (`which` 0) or the spot (1) whose process noise follows the
/// sensor's innovations: the rotation it sees (about X_S; about Y_S and Z_S) may move faster
/// than the floor allows. What the model cannot explain even at its limit (a filter it does not
/// know) counts as noise, so that the covariance stays honest. A gated innovation (`true`:
/// nothing fused) moves the factors too.
fn adaptive_update(
    prior: &Belief,
    mut l: Linear<2>,
    which: usize,
    sensor_dt_s: f64,
    cfg: &EstimatorConfig,
) -> (Belief, bool) {
    let scale = prior.r_scale[which];
    l.r *= scale;
    // The gate judges the nominal noise: a gross outlier stays one.
    let (mut b, inn, gated) = match update(prior, &l, cfg.gate_2dof * scale) {
        Outcome::Fused(b, inn) => (b, inn, false),
        Outcome::Gated(inn) => (*prior, inn, true),
        Outcome::Unusable => return (*prior, true),
    };
    let max = cfg.angular_adapt_limits()[which];
    let n = cfg.angular_adapt_samples;
    // The tilt judges the rotation about X_S by the running mean of its innovation along what
    // that rotation moves; the spot by both of its DOF.
    let z = if which == 0 {
        let about_x = l.h.fixed_view::<2, 3>(0, TH) * (prior.x.r * Vector3::x());
        let (z, m) = mean_statistic(
            &inn.s_inv,
            &about_x,
            &l.innovation,
            prior.tilt_innovation_mean[0],
            n,
        );
        // Along X_S the camera holds the attitude: a mean there is the track's acceleration
        // lagging, a jerk step within the mean's window, allowed for once. Along Y_S the tilt
        // cannot tell the track's acceleration from roll: while the roll has been steady, or
        // shortly after a jerk step, a jerk step explains the mean first, and the roll's own
        // mean starts again.
        let along = |axis: Vector3<f64>| l.h.fixed_view::<2, 3>(0, A) * (prior.x.r * axis);
        let (along_x, along_y) = (along(Vector3::x()), along(Vector3::y()));
        let (z_track, m_track) = mean_statistic(
            &inn.s_inv,
            &along_x,
            &l.innovation,
            prior.tilt_innovation_mean[1],
            n,
        );
        let (z_across, m_across) = mean_statistic(
            &inn.s_inv,
            &along_y,
            &l.innovation,
            prior.tilt_innovation_mean[2],
            n,
        );
        b.tilt_innovation_mean = [m, m_track, m_across];
        let window_s = n * sensor_dt_s;
        // The jerk that explains a mean `m` along `d` over the window: its σ units in m/s² are
        // 1/√(dᵀS⁻¹d).
        let jerk_step = |b: &Belief, m: f64, d: &Vector2<f64>| {
            let unit = 1.0 / d.dot(&(inn.s_inv * d)).max(1e-300).sqrt();
            augment_horizontal(b, J, m.abs() * unit / window_s, window_s)
        };
        if z_track > cfg.gate_1dof && !gated {
            b = jerk_step(&b, m_track, &along_x);
            b.tilt_innovation_mean[1] = 0.0;
            b.since_jerk_step_s = 0.0;
        }
        let moving = prior.x.v.xy().norm() > LATERAL_JERK_STEP_MIN_SPEED_M_S;
        let first =
            moving && z_across > cfg.gate_1dof && prior.q_scale[1] < cfg.lateral_jerk_step_roll_factor_max;
        let further = moving
            && z_across > cfg.gate_1dof_in_manoeuvre
            && prior.since_jerk_step_s < cfg.manoeuvre_window_s;
        if !gated && (first || further) {
            b = jerk_step(&b, m_across, &along_y);
            b.tilt_innovation_mean[0] = 0.0;
            b.tilt_innovation_mean[2] = 0.0;
        }
        z
    } else {
        inn.nis / 2.0
    };
    let q = &mut b.q_scale[1 + which];
    let at_limit = *q >= max;
    // The mean's squares are correlated over n samples: the roll's factor moves 2× slower.
    *q = adapt(*q, z, if which == 0 { 2.0 * n } else { n }, max);
    if at_limit || scale > 1.0 {
        let noise_samples = 5.0 * cfg.track_adapt_samples;
        b.r_scale[which] = adapt(scale, inn.nis / 2.0, noise_samples, cfg.noise_adapt_max);
    }
    (b, gated)
}

/// Everything the measurement models need.
struct Models<'a> {
    cal: &'a Calibration,
    noise: &'a NoiseModel,
    lever_arm_s: Vector3<f64>,
    /// The station's mapped times' scatter (s).
    station_time_jitter_s: f64,
    /// The roll vibration is modelled (`roll_vibration_hz`).
    vibration: bool,
}

/// The Jacobian's columns of the roll vibration from those of δθ, δω and δα: γ turns the
/// attitude about X_S, γ̇ is a rate about it and γ̈ = −ω_v²·γ an angular acceleration.
fn with_vibration_columns<const M: usize>(h: &mut SMatrix<f64, M, N>, x: &Nominal) {
    let u = x.roll_axis();
    let d_th = h.fixed_view::<M, 3>(0, TH) * u;
    let d_w = h.fixed_view::<M, 3>(0, W) * u;
    let d_al = h.fixed_view::<M, 3>(0, AL) * u;
    h.set_column(VB, &(d_th - d_al * (x.vib_omega * x.vib_omega)));
    h.set_column(VR, &d_w);
    h.set_column(VF, &(d_al * (-2.0 * x.vib_omega * x.vib)));
}

impl<'a> Models<'a> {
    fn new(cal: &'a Calibration, noise: &'a NoiseModel, cfg: &EstimatorConfig) -> Self {
        Self {
            cal,
            noise,
            lever_arm_s: cal.inclinometer().lever_arm(),
            station_time_jitter_s: cfg.station_time_jitter_ms * 1e-3,
            vibration: cfg.roll_vibration_hz.is_some(),
        }
    }

    fn station(&self, b: &Belief, m: &StationMeasurement) -> Option<Linear<3>> {
        let p = b.x.p;
        let d = StationMeasurement::jacobian_of_position(&p)?;
        let predicted = StationMeasurement::from_position_m(&p);
        let mut h = SMatrix::<f64, 3, N>::zeros();
        h.fixed_view_mut::<3, 3>(0, P).copy_from(&d);
        let sa = (self.noise.station_angle_arcsec / 3600.0).to_radians();
        let sd = self.noise.distance_mm * 1e-3 + self.noise.distance_ppm * 1e-6 * m.slope_distance_m;
        // A sample's time off by δt puts the prism off by v·δt: at 3 m/s across a 14 m beam
        // 0.3 ms is 13× the angles' noise.
        let moved = d * (b.x.v * self.station_time_jitter_s);
        Some(Linear {
            innovation: SVector::<f64, 3>::new(
                wrap_pi(m.hz_rad - predicted.hz_rad),
                m.zenith_rad - predicted.zenith_rad,
                m.slope_distance_m - predicted.slope_distance_m,
            ),
            h,
            r: SMatrix::<f64, 3, 3>::from_diagonal(&Vector3::new(sa * sa, sa * sa, sd * sd))
                + moved * moved.transpose(),
            consider: 0..0,
        })
    }

    fn spot(&self, b: &Belief, m: &PixelPoint) -> Option<Linear<2>> {
        let r = b.x.attitude();
        let predicted = spot_from_beam(self.cal, &r, &b.x.p, CameraChecks::NONE).ok()?;
        let j = spot_jacobian(self.cal, &r, &b.x.p).ok()?;
        let mut h = SMatrix::<f64, 2, N>::zeros();
        h.fixed_view_mut::<2, 3>(0, P).copy_from(&j.d_spot_d_position);
        h.fixed_view_mut::<2, 3>(0, TH).copy_from(&j.d_spot_d_attitude);
        if self.vibration {
            with_vibration_columns(&mut h, &b.x);
        }
        let s = self.noise.spot_sigma_px;
        Some(Linear {
            innovation: Vector2::new(m.u_px - predicted.u_px, m.v_px - predicted.v_px),
            h,
            r: Matrix2::identity() * (s * s),
            consider: 0..0,
        })
    }

    /// The specific force at the inclinometer (frame T) and the lever arm in T.
    fn specific_force(&self, x: &Nominal) -> (Vector3<f64>, Vector3<f64>) {
        let (w, al) = (x.angular_rate(), x.angular_acceleration());
        self.specific_force_at(x, &x.attitude(), &w, &al)
    }

    /// The same with the attitude, the angular rate and acceleration already at hand.
    fn specific_force_at(
        &self,
        x: &Nominal,
        r: &Matrix3<f64>,
        w: &Vector3<f64>,
        al: &Vector3<f64>,
    ) -> (Vector3<f64>, Vector3<f64>) {
        let r_t = r * self.lever_arm_s;
        let f = x.a + lever_arm_acceleration(w, al, &r_t) + Vector3::new(0.0, 0.0, GRAVITY_M_S2);
        (f, r_t)
    }

    fn tilt(&self, b: &Belief, m: &TiltReading) -> Option<Linear<2>> {
        let x = &b.x;
        let r = x.attitude();
        let (w, al) = (x.angular_rate(), x.angular_acceleration());
        let (f, r_t) = self.specific_force_at(x, &r, &w, &al);
        let mut predicted = tilt_from_specific_force(&r, &f);
        predicted.eta_rad += x.b_eta;
        let j = tilt_jacobian(&r, &f);
        let df = j.d_tilt_d_force;
        let mut h = SMatrix::<f64, 2, N>::zeros();
        h.fixed_view_mut::<2, 3>(0, A).copy_from(&df);
        // Lever arm: ∂/∂r = [α]× + [ω]×[ω]×, ∂r/∂δθ = −[r]×; ∂/∂ω = (ω·r)I + ω rᵀ − 2 r ωᵀ.
        let d_lever_d_r = skew(&al) + skew(&w) * skew(&w);
        let d_att = j.d_tilt_d_attitude - df * d_lever_d_r * skew(&r_t);
        h.fixed_view_mut::<2, 3>(0, TH).copy_from(&d_att);
        let d_w = Matrix3::identity() * w.dot(&r_t) + w * r_t.transpose() - 2.0 * r_t * w.transpose();
        h.fixed_view_mut::<2, 3>(0, W).copy_from(&(df * d_w));
        h.fixed_view_mut::<2, 3>(0, AL).copy_from(&(df * -skew(&r_t)));
        h[(0, BE)] = 1.0;
        if self.vibration {
            with_vibration_columns(&mut h, x);
        }
        let s = self.noise.tilt_sigma_deg.to_radians();
        Some(Linear {
            innovation: Vector2::new(m.eta_rad - predicted.eta_rad, m.theta_rad - predicted.theta_rad),
            h,
            r: Matrix2::identity() * (s * s),
            // The tilt sees the force's magnitude, the vertical acceleration, only through
            // sin(tilt)/g; left to it, a start's loose vertical acceleration takes what the roll
            // and the lateral one owe (0.4 m/s² on a 3 m/s start). The station holds it.
            consider: A + 2..A + 3,
        })
    }

    /// The prior with a manoeuvre that would explain `m` allowed for: the track for the
    /// station (from the position) and the tilt (from the acceleration), the attitude for the
    /// spot (from the angle).
    fn allow_manoeuvre(
        &self,
        prior: &Belief,
        m: &Measurement,
        onset_s: f64,
        cfg: &EstimatorConfig,
    ) -> Option<Belief> {
        let track_step = |size: f64| size <= cfg.max_manoeuvre_acceleration_m_s2;
        // With the turn an acceleration step by `delta` may begin or end.
        let with_turn = |b: Belief, delta: &Vector3<f64>| {
            augment_turn_step(&b, &prior.x.a, &(prior.x.a + delta), onset_s)
        };
        let attitude = |delta: Vector3<f64>| {
            (delta.norm() <= cfg.max_manoeuvre_angular_acceleration_deg_s2.to_radians())
                .then(|| augment(prior, AL, &delta, onset_s))
        };
        match m {
            // An acceleration step within the interval moves the position by δa·T²/6 on
            // average.
            Measurement::Station { m: s, .. } => {
                let l = self.station(prior, s)?;
                let delta = explaining_change(&l, P)? * (6.0 / (onset_s * onset_s));
                track_step(delta.norm()).then(|| with_turn(augment(prior, A, &delta, onset_s), &delta))
            }
            Measurement::Tilt(t) => {
                // A horizontal change: the tilt does not see the specific force's magnitude,
                // and a least-norm change across the tilted force would invent a vertical one.
                let mut l = self.tilt(prior, t)?;
                l.h.column_mut(A + 2).fill(0.0);
                let mut delta = explaining_change(&l, A)?;
                delta.z = 0.0;
                // The step's size, in any horizontal direction: θ cannot tell a lateral step
                // from roll, so the direction it suggests is no prior for the step.
                let size = delta.norm();
                track_step(size).then(|| with_turn(augment_horizontal(prior, A, size, onset_s), &delta))
            }
            Measurement::Spot(s) => {
                let l = self.spot(prior, s)?;
                attitude(explaining_change(&l, TH)? * (6.0 / (onset_s * onset_s)))
            }
            Measurement::Frame | Measurement::Rejected { .. } => None,
        }
    }

    /// The belief after `m` (the prior when gated or not linearisable) and whether it was gated.
    /// `sensor_dt_s`: the time since this sensor's previous measurement.
    fn fuse(
        &self,
        prior: &Belief,
        m: &Measurement,
        sensor_dt_s: f64,
        cfg: &EstimatorConfig,
    ) -> (Belief, bool) {
        match m {
            Measurement::Frame | Measurement::Rejected { .. } => (*prior, false),
            Measurement::Station { m: s, .. } => {
                let Some(l) = self.station(prior, s) else {
                    return (*prior, true);
                };
                // The track's process noise follows the station's innovations.
                let (mut b, inn, gated) = match update(prior, &l, cfg.gate_3dof) {
                    Outcome::Fused(b, inn) => (b, inn, false),
                    Outcome::Gated(inn) => (*prior, inn, true),
                    Outcome::Unusable => return (*prior, true),
                };
                b.q_scale[0] = adapt(
                    b.q_scale[0],
                    inn.nis / 3.0,
                    cfg.track_adapt_samples,
                    cfg.track_adapt_max,
                );
                (b, gated)
            }
            Measurement::Spot(s) => match self.spot(prior, s) {
                Some(l) => adaptive_update(prior, l, 1, sensor_dt_s, cfg),
                None => (*prior, true),
            },
            Measurement::Tilt(t) => match self.tilt(prior, t) {
                Some(l) => adaptive_update(prior, l, 0, sensor_dt_s, cfg),
                None => (*prior, true),
            },
        }
    }
}

/// A measurement waiting for the frame that releases it (its receive time ≤ the frame's time).
#[derive(Debug, Clone, Copy)]
struct Pending {
    release_ns: u64,
    time_ns: u64,
    rank: u8,
    sequence: u64,
    measurement: Measurement,
    unsettled: bool,
}

/// A frame whose smoothed pose is due.
#[derive(Debug, Clone, Copy)]
struct Waiting {
    spot: SpotCentroid,
    flags: u32,
    received_ns: u64,
}

/// The estimator behind both policies.
pub struct Estimator {
    cfg: EstimatorConfig,
    cal: Calibration,
    noise: NoiseModel,
    limits: SigmaLimits,
    max_age_ns: i64,
    smoothed: bool,
    pending: Vec<Pending>,
    chain: VecDeque<Entry>,
    /// Flags for the next pose: a gated measurement.
    carried_flags: u32,
    /// The measurement time the chain began at (a start or a restart): its poses say
    /// `estimator_reset` until the station has been fused `SETTLING_STATION_SAMPLES` times.
    started_ns: Option<u64>,
    /// Poses ready to publish.
    out: VecDeque<Pose>,
    waiting: VecDeque<Waiting>,
    /// Measurements that came too late for the buffer.
    pub late_dropped: u64,
    pub resets: u64,
    /// Attitudes re-acquired from a spot after a gap (see `reacquire_after_ms`; a re-filter
    /// over the same spot counts again).
    pub reacquisitions: u64,
    /// Measurements released before the chain starts, by key.
    prestart: Vec<((u64, u8, u64), Measurement, bool)>,
    /// Scratch: the measurements a frame releases.
    released: Vec<Pending>,
    /// Per sensor, the time of its first sample on a settled clock mapping.
    settled_from_ns: [Option<u64>; 3],
    /// The station mapping's shifts (s) of samples not fused since the last one fused.
    station_shift_unapplied_s: f64,
}

impl Estimator {
    pub fn new(
        cfg: EstimatorConfig,
        cal: Calibration,
        noise: NoiseModel,
        limits: SigmaLimits,
        max_input_age_ms: f64,
        smoothed: bool,
    ) -> Self {
        Self {
            cfg,
            cal,
            noise,
            limits,
            max_age_ns: (max_input_age_ms * 1e6) as i64,
            smoothed,
            pending: Vec::new(),
            chain: VecDeque::new(),
            carried_flags: 0,
            started_ns: None,
            out: VecDeque::new(),
            waiting: VecDeque::new(),
            late_dropped: 0,
            resets: 0,
            reacquisitions: 0,
            prestart: Vec::new(),
            released: Vec::new(),
            settled_from_ns: [None; 3],
            station_shift_unapplied_s: 0.0,
        }
    }

    /// Whether a sample's clock mapping re-locks after the sensor's had settled: its time can
    /// then be off by up to the mapping's reset threshold (a device clock stepped 300 ms), so it
    /// is not fused. A start's settling samples are.
    fn relocked_after_settling(&mut self, sensor: usize, time_ns: u64, unsettled: bool) -> bool {
        let first = &mut self.settled_from_ns[sensor];
        if !unsettled {
            *first = Some(first.map_or(time_ns, |t| t.min(time_ns)));
            return false;
        }
        first.is_some_and(|t| time_ns > t)
    }

    pub fn push_tilt(&mut self, t: &TiltSample) {
        let unsettled = t.flags & tilt_flags::CLOCK_RELOCKED != 0;
        let usable = t.flags & tilt_flags::VALID != 0
            && t.eta_rad.is_finite()
            && t.theta_rad.is_finite()
            && !self.relocked_after_settling(input::TILT, t.time_ns, unsettled);
        self.pending.push(Pending {
            release_ns: crate::history::tilt_received_ns(t),
            time_ns: t.time_ns,
            rank: 1,
            sequence: t.sequence,
            measurement: if usable {
                Measurement::Tilt(TiltReading {
                    eta_rad: t.eta_rad,
                    theta_rad: t.theta_rad,
                })
            } else {
                Measurement::Rejected { sensor: input::TILT }
            },
            unsettled,
        });
    }

    pub fn push_station(&mut self, s: &StationObservation) {
        let m = StationMeasurement {
            hz_rad: s.hz_rad,
            zenith_rad: s.zenith_rad,
            slope_distance_m: s.slope_distance_m,
        };
        let unsettled = s.flags & station_flags::CLOCK_RELOCKED != 0;
        let usable = s.flags & station_flags::VALID != 0
            && s.flags & station_flags::ANGLES_ONLY == 0
            && m.is_finite()
            && m.slope_distance_m > 0.0
            && !self.relocked_after_settling(input::STATION, s.time_ns, unsettled);
        // A sample not fused still moved the mapping: the next fused one carries its shift. A
        // re-locking mapping's moves relate to no earlier time base: they are not carried.
        let shift_s = f64::from(s.time_shift_ns) * 1e-9;
        let time_shift_s = if usable {
            std::mem::take(&mut self.station_shift_unapplied_s) + shift_s
        } else {
            self.station_shift_unapplied_s = if unsettled {
                0.0
            } else {
                self.station_shift_unapplied_s + shift_s
            };
            0.0
        };
        self.pending.push(Pending {
            release_ns: crate::history::station_received_ns(s),
            time_ns: s.time_ns,
            rank: 0,
            sequence: s.sequence,
            measurement: if usable {
                Measurement::Station {
                    m,
                    time_shift_s,
                    time_sigma_s: f64::from(s.time_sigma_ns) * 1e-9,
                }
            } else {
                Measurement::Rejected {
                    sensor: input::STATION,
                }
            },
            unsettled,
        });
    }

    /// A frame: the measurements received by its instant join the chain, then the spot; the
    /// `estimate` pose is ready at once, the smoothed one after the lag.
    pub fn push_spot(&mut self, spot: &SpotCentroid, received_ns: u64) {
        let t = spot.time_ns;
        let mut flags = 0;
        // The pose is at the frame's time: unsettled with the camera's mapping.
        let unsettled = spot.flags & spot_flags::CLOCK_RELOCKED != 0;
        if unsettled {
            flags |= pose_flags::CLOCK_UNSETTLED;
        }
        let usable = spot.flags & spot_flags::VALID != 0
            && spot.flags & (spot_flags::SATURATED | spot_flags::AT_EDGE | spot_flags::SEVERAL_SPOTS) == 0
            && spot.u_px.is_finite()
            && spot.v_px.is_finite()
            && !self.relocked_after_settling(input::SPOT, t, unsettled);
        if spot.flags & (spot_flags::NO_SPOT | spot_flags::BAD_FRAME) != 0 {
            flags |= pose_flags::MISSING_SPOT;
        } else if !usable {
            flags |= pose_flags::SPOT_SUSPECT;
        }
        // The scratch vector is kept: no allocation per frame.
        let mut released = std::mem::take(&mut self.released);
        released.clear();
        self.pending.retain(|p| {
            let go = p.release_ns <= t;
            if go {
                released.push(*p);
            }
            !go
        });
        released.sort_by_key(|p| (p.time_ns, p.rank, p.sequence));
        for p in &released {
            self.insert(p.time_ns, p.rank, p.sequence, p.measurement, p.unsettled);
        }
        self.released = released;
        let measurement = if usable {
            Measurement::Spot(PixelPoint {
                u_px: spot.u_px,
                v_px: spot.v_px,
            })
        } else {
            Measurement::Frame
        };
        self.insert(t, 2, spot.sequence, measurement, false);
        self.prune(t);
        if self.smoothed {
            self.waiting.push_back(Waiting {
                spot: *spot,
                flags,
                received_ns,
            });
            self.emit_smoothed(t, None);
        } else {
            let pose = self.pose_at(spot, flags, false);
            self.out.push_back(pose);
        }
    }

    /// The next pose ready at `now_ns`.
    pub fn pop_ready(&mut self, now_ns: u64) -> Option<Pose> {
        if self.smoothed {
            self.emit_smoothed(u64::MAX, Some(now_ns));
        }
        self.out.pop_front()
    }

    /// When a smoothed pose is due without later frames.
    pub fn next_deadline_ns(&self) -> Option<u64> {
        let w = self.waiting.front()?;
        Some(w.received_ns + ((self.cfg.lag_ms + self.cfg.smoother_timeout_ms) * 1e6) as u64)
    }

    fn emit_smoothed(&mut self, newest_frame_ns: u64, now_ns: Option<u64>) {
        let lag_ns = (self.cfg.lag_ms * 1e6) as u64;
        let timeout_ns = ((self.cfg.lag_ms + self.cfg.smoother_timeout_ms) * 1e6) as u64;
        while let Some(w) = self.waiting.front().copied() {
            let by_lag = newest_frame_ns != u64::MAX && newest_frame_ns >= w.spot.time_ns + lag_ns;
            let by_timeout = now_ns.is_some_and(|n| n >= w.received_ns + timeout_ns);
            if !(by_lag || by_timeout) {
                break;
            }
            self.waiting.pop_front();
            let pose = self.pose_at(&w.spot, w.flags, true);
            self.out.push_back(pose);
        }
    }

    /// Drops the chain older than the buffer (keeping one entry as the start).
    fn prune(&mut self, newest_ns: u64) {
        let keep_ns = (self.cfg.buffer_ms * 1e6) as u64 + (self.cfg.lag_ms * 1e6) as u64;
        while self.chain.len() > 1 && self.chain[1].time_ns + keep_ns < newest_ns {
            self.chain.pop_front();
        }
    }

    /// Inserts a measurement at its time and re-filters the chain after it.
    fn insert(&mut self, time_ns: u64, rank: u8, sequence: u64, measurement: Measurement, unsettled: bool) {
        let key = (time_ns, rank, sequence);
        let Some(first) = self.chain.front() else {
            if !matches!(measurement, Measurement::Rejected { .. }) {
                self.start(time_ns, rank, sequence, measurement, unsettled);
            }
            return;
        };
        if key <= first.key() {
            self.late_dropped += 1;
            return;
        }
        let idx = self.chain.partition_point(|e| e.key() < key);
        if idx < self.chain.len() && self.chain[idx].key() == key {
            return; // a repeated message
        }
        let blank = Belief {
            x: self.chain[idx - 1].post.x,
            p: Cov::zeros(),
            q_scale: [1.0; 3],
            tilt_innovation_mean: [0.0; 3],
            r_scale: [1.0; 2],
            since_jerk_step_s: f64::INFINITY,
        };
        self.chain.insert(
            idx,
            Entry {
                time_ns,
                rank,
                sequence,
                measurement,
                prior: blank,
                post: blank,
                gated: false,
                gated_run: 0,
                onset: false,
                unsettled,
            },
        );
        self.refilter(idx);
    }

    fn refilter(&mut self, from: usize) {
        let models = Models::new(&self.cal, &self.noise, &self.cfg);
        let mut restart: Option<(&'static str, u32, u64)> = None;
        for e in self.chain.range_mut(from..) {
            e.onset = false;
        }
        let mut i = from;
        while i < self.chain.len() {
            let (before, dt) = {
                let prev = &self.chain[i - 1];
                (prev.post, (self.chain[i].time_ns - prev.time_ns) as f64 * 1e-9)
            };
            let measurement = self.chain[i].measurement;
            let previous = self.previous_of_sensor(i);
            let previous_run = previous.map_or(0, |j| self.chain[j].gated_run);
            let sensor_dt_s = previous.map_or(dt, |j| {
                (self.chain[i].time_ns - self.chain[j].time_ns) as f64 * 1e-9
            });
            let mut prior = predict(&before, dt, &self.cfg);
            if let Measurement::Station { time_shift_s, .. } = measurement {
                // The mapping moved this sample and the later ones by δt: the track, on the old
                // times, moves by v·δt to the new ones, not through a manoeuvre; the smoother
                // compares with this prior, so the move is no innovation to it either.
                prior = with_time_base_shift(prior, time_shift_s);
            }
            let (mut post, mut gated) = models.fuse(&prior, &measurement, sensor_dt_s, &self.cfg);
            if gated
                && let Measurement::Spot(spot) = measurement
                && self.spot_gap_s(i) * 1e3 >= self.cfg.reacquire_after_ms
                && let Some(fresh) = self.reacquired(&prior, i, spot)
            {
                let (p, g) = models.fuse(&fresh, &measurement, sensor_dt_s, &self.cfg);
                if !g {
                    (prior, post, gated) = (fresh, p, g);
                    self.reacquisitions += 1;
                }
            }
            if gated && self.chain[i].onset {
                // A manoeuvre began since this sensor's previous measurement: retried with the
                // covariance it needs (a step of the highest derivative within that interval).
                if let Some(allowed) =
                    models.allow_manoeuvre(&prior, &measurement, sensor_dt_s.max(1e-3), &self.cfg)
                {
                    let (p, g) = models.fuse(&allowed, &measurement, sensor_dt_s, &self.cfg);
                    if !g {
                        (prior, post, gated) = (allowed, p, g);
                    }
                }
            }
            if gated && previous_run == 1 && !self.chain[i].onset {
                // A second disagreement in a row is a manoeuvre, not an outlier: it began
                // before the first one, which is re-filtered allowing for it (and everything
                // after it decided anew).
                if let Some(j) = previous.filter(|&j| !self.chain[j].onset) {
                    for e in self.chain.range_mut(j + 1..) {
                        e.onset = false;
                    }
                    self.chain[j].onset = true;
                    i = j;
                    continue;
                }
            }
            let run = if gated { previous_run + 1 } else { 0 };
            // The station anchors the track: a few of its samples rejected in a row mean the
            // track is lost, not that they are all outliers.
            let limit = if matches!(measurement, Measurement::Station { .. }) {
                self.cfg.reset_after_gated_station
            } else {
                self.cfg.reset_after_gated
            };
            // A sensor still raising its process noise is not lost yet.
            let adapting = match measurement {
                Measurement::Station { .. } => post.q_scale[0] < self.cfg.track_adapt_max,
                Measurement::Tilt(_) => post.q_scale[1] < self.cfg.angular_adapt_limits()[0],
                Measurement::Spot(_) => post.q_scale[2] < self.cfg.angular_adapt_limits()[1],
                _ => false,
            };
            if run >= limit && !adapting && restart.is_none() {
                restart = Some((measurement.sensor_name(), run, self.chain[i].time_ns));
            }
            let e = &mut self.chain[i];
            e.prior = prior;
            e.post = post;
            e.gated = gated;
            e.gated_run = run;
            i += 1;
        }
        if self.chain.range(from..).any(|e| e.gated) {
            self.carried_flags |= pose_flags::MEASUREMENT_GATED;
        }
        let diverged = self.chain.back().is_some_and(|e| {
            let p = &e.post.p;
            let position_var = p[(0, 0)] + p[(1, 1)] + p[(2, 2)];
            let attitude_var = p[(TH, TH)] + p[(TH + 1, TH + 1)] + p[(TH + 2, TH + 2)];
            // Lost: not finite, or the prism or the attitude no longer known to 1 m or 10°.
            !(p.iter().all(|v| v.is_finite())
                && e.post.x.p.iter().all(|v| v.is_finite())
                && position_var < 1.0
                && attitude_var < 10f64.to_radians().powi(2))
        });
        if diverged || restart.is_some() {
            // Diverged: the newest measurement is where it was noticed.
            let (sensor, gated_in_a_row, at_ns) = restart.unwrap_or_else(|| {
                self.chain
                    .back()
                    .map_or(("", 0, 0), |e| (e.measurement.sensor_name(), 0, e.time_ns))
            });
            let chain_age_ms = self
                .started_ns
                .map_or(f64::NAN, |s| (at_ns as f64 - s as f64) * 1e-6);
            tracing::warn!(
                diverged,
                sensor,
                gated_in_a_row,
                at_ns,
                chain_age_ms,
                "estimator restarts from the measurements"
            );
            self.chain.clear();
            self.resets += 1;
        }
    }

    /// Starts the chain: at a station observation, with the attitude from the newest tilt and
    /// spot by the paper's model once both are there. Until then nothing is kept.
    fn start(&mut self, time_ns: u64, rank: u8, sequence: u64, measurement: Measurement, unsettled: bool) {
        let key = (time_ns, rank, sequence);
        let at = self.prestart.partition_point(|p| p.0 < key);
        if self.prestart.get(at).is_none_or(|p| p.0 != key) {
            self.prestart.insert(at, (key, measurement, unsettled));
        }
        // Two seconds of measurements at most wait for a start.
        let newest = self.prestart.last().map_or(0, |p| p.0.0);
        self.prestart.retain(|p| p.0.0 + 2_000_000_000 >= newest);
        // The first station with a station before it (≤ 0.5 s: the velocity) and a tilt and a
        // spot at most 0.1 s before it (the attitude), all by measurement time.
        let window_ns = 100_000_000;
        let found = self.prestart.iter().enumerate().find_map(|(i, (k, m, _))| {
            let Measurement::Station { m: m1, .. } = m else {
                return None;
            };
            let before = &self.prestart[..i];
            let latest = |f: &dyn Fn(&Measurement) -> bool| {
                before
                    .iter()
                    .rev()
                    .find(|p| f(&p.1) && p.0.0 + window_ns >= k.0)
                    .map(|p| p.1)
            };
            let (Some(Measurement::Tilt(tilt)), Some(Measurement::Spot(spot))) = (
                latest(&|m| matches!(m, Measurement::Tilt(_))),
                latest(&|m| matches!(m, Measurement::Spot(_))),
            ) else {
                return None;
            };
            let (k0, m0) = before.iter().rev().find_map(|p| match p.1 {
                Measurement::Station { m: s, .. } => Some((p.0, s)),
                _ => None,
            })?;
            let dt = (k.0 - k0.0) as f64 * 1e-9;
            (dt > 0.0 && dt <= 0.5).then_some((i, *k, *m, *m1, m0, dt, tilt, spot))
        });
        let Some((i, (time_ns, rank, sequence), measurement, m, m0, dt, tilt, spot)) = found else {
            return;
        };
        let later: Vec<_> = self.prestart.drain(..).skip(i + 1).collect();
        if !self.begin_chain(time_ns, rank, sequence, measurement, m, m0, dt, tilt, spot) {
            return;
        }
        for ((t, r, q), m, u) in later {
            self.insert(t, r, q, m, u);
        }
    }

    /// The chain's first entry: position and velocity from two station samples, attitude from
    /// eqs 6–10 with a tilt and a spot; `false` when the model rejects them.
    #[allow(clippy::too_many_arguments)]
    fn begin_chain(
        &mut self,
        time_ns: u64,
        rank: u8,
        sequence: u64,
        measurement: Measurement,
        m: StationMeasurement,
        m0: StationMeasurement,
        dt: f64,
        tilt: TiltReading,
        spot: PixelPoint,
    ) -> bool {
        let obs = RawObservation {
            station: m,
            tilt,
            spot,
        };
        let Ok(sol) = solve_pose_with(&obs, &self.cal, tspose_model::ModelChecks::ALL) else {
            return false;
        };
        let c = &self.cfg;
        let (cov1, cov0) = (self.station_covariance(&m), self.station_covariance(&m0));
        let mut p = Cov::zeros();
        let i3 = Matrix3::<f64>::identity();
        let slack = c.initial_acceleration_m_s2 * dt * 0.5;
        p.fixed_view_mut::<3, 3>(P, P).copy_from(&cov1);
        p.fixed_view_mut::<3, 3>(P, V).copy_from(&(cov1 / dt));
        p.fixed_view_mut::<3, 3>(V, P).copy_from(&(cov1 / dt));
        p.fixed_view_mut::<3, 3>(V, V)
            .copy_from(&((cov1 + cov0) / (dt * dt) + i3 * (slack * slack)));
        for (k, s) in [(A, c.initial_acceleration_m_s2), (J, c.initial_jerk_m_s3)] {
            p.fixed_view_mut::<3, 3>(k, k).copy_from(&(i3 * (s * s)));
        }
        p[(A + 2, A + 2)] = c.initial_vertical_acceleration_m_s2.powi(2);
        p[(BE, BE)] = self.eta_bias_sigma_rad().powi(2);
        let x = Nominal {
            p: m.position_m(),
            v: (m.position_m() - m0.position_m()) / dt,
            a: Vector3::zeros(),
            j: Vector3::zeros(),
            r: sol.pose.rotation(),
            w: Vector3::zeros(),
            al: Vector3::zeros(),
            b_eta: 0.0,
            vib: 0.0,
            vib_rate: 0.0,
            vib_omega: c.roll_vibration_hz.map_or(0.0, |f| std::f64::consts::TAU * f),
            turn: 0.0,
        };
        let turn_sigma = c.turn_rate_squared_sigma_rad2_s2;
        p[(KT, KT)] = if turn_sigma > 0.0 {
            turn_sigma * turn_sigma
        } else {
            UNUSED_STATE_VARIANCE
        };
        p[(VF, VF)] = c.roll_vibration_hz.map_or(UNUSED_STATE_VARIANCE, |_| {
            (std::f64::consts::TAU * c.roll_vibration_hz_sigma).powi(2)
        });
        let mut b = Belief {
            x,
            p,
            q_scale: [1.0; 3],
            tilt_innovation_mean: [0.0; 3],
            r_scale: [1.0; 2],
            since_jerk_step_s: f64::INFINITY,
        };
        // The track's process noise from its floor: the station's start velocity holds it.
        start_angular(&mut b, &self.cfg);
        self.chain.push_back(Entry {
            time_ns,
            rank,
            sequence,
            measurement,
            prior: b,
            post: b,
            gated: false,
            gated_run: 0,
            onset: false,
            unsettled: false,
        });
        self.started_ns = Some(time_ns);
        true
    }

    /// The prior σ of the η bias: the calibration's η zero and mount uncertainty (the mount's
    /// rotation about Y_S, from its Euler angles' σ), at least `ETA_BIAS_FLOOR_RAD`.
    fn eta_bias_sigma_rad(&self) -> f64 {
        let Some(u) = self.cal.uncertainty() else {
            return ETA_BIAS_FLOOR_RAD;
        };
        let m = self.cal.mount();
        let mount = u.mount_sigma_rad();
        // δm = E·dθ (small rotation in S from the Euler angles' changes).
        let about_y = tspose_model::rpy_jacobian(
            m.theta_x_deg.to_radians(),
            m.theta_y_deg.to_radians(),
            m.theta_z_deg.to_radians(),
        )
        .and_then(|j| j.try_inverse())
        .map_or(0.0, |e| {
            (0..3).map(|k| (e[(1, k)] * mount[k]).powi(2)).sum::<f64>()
        });
        (u.inclinometer_zero_sigma_rad()[0].powi(2) + about_y)
            .sqrt()
            .max(ETA_BIAS_FLOOR_RAD)
    }

    /// Covariance of a station observation's position (first order through the polar form).
    fn station_covariance(&self, m: &StationMeasurement) -> Matrix3<f64> {
        let sa = (self.noise.station_angle_arcsec / 3600.0).to_radians();
        let sd = self.noise.distance_mm * 1e-3 + self.noise.distance_ppm * 1e-6 * m.slope_distance_m;
        let (sv, cv) = m.zenith_rad.sin_cos();
        let (sh, ch) = m.hz_rad.sin_cos();
        let d = m.slope_distance_m;
        // Columns: ∂t/∂Hz, ∂t/∂V, ∂t/∂d.
        #[rustfmt::skip]
        let j = Matrix3::new(
            -d * sv * sh, d * cv * ch, sv * ch,
            d * sv * ch, d * cv * sh, sv * sh,
            0.0, -d * sv, cv,
        );
        j * Matrix3::from_diagonal(&Vector3::new(sa * sa, sa * sa, sd * sd)) * j.transpose()
    }

    /// The index of the previous measurement of the sensor of entry `i`.
    /// Seconds since the spot before chain entry `i` (infinite without one in the chain).
    fn spot_gap_s(&self, i: usize) -> f64 {
        let t = self.chain[i].time_ns;
        self.chain
            .range(..i)
            .rev()
            .find(|e| matches!(e.measurement, Measurement::Spot(_)))
            .map_or(f64::INFINITY, |e| (t - e.time_ns) as f64 * 1e-9)
    }

    /// `prior` with the attitude from `spot` and the newest tilt before chain entry `i` at
    /// the prior's position (eqs 6–10), its σ and the angular rates' at their initial values,
    /// uncorrelated with the rest; `None` when the model rejects them.
    fn reacquired(&self, prior: &Belief, i: usize, spot: PixelPoint) -> Option<Belief> {
        let tilt = self.chain.range(..i).rev().find_map(|e| match e.measurement {
            Measurement::Tilt(t) => Some(t),
            _ => None,
        })?;
        let obs = RawObservation {
            station: StationMeasurement::from_position_m(&prior.x.p),
            tilt,
            spot,
        };
        let sol = solve_pose_with(&obs, &self.cal, tspose_model::ModelChecks::ALL).ok()?;
        let mut b = *prior;
        b.x.r = sol.pose.rotation();
        start_angular(&mut b, &self.cfg);
        Some(b)
    }

    fn previous_of_sensor(&self, i: usize) -> Option<usize> {
        let sensor = self.chain[i].measurement.sensor();
        (i.saturating_sub(256)..i).rev().find(|&j| {
            let e = &self.chain[j];
            e.measurement.sensor() == sensor
                && !matches!(e.measurement, Measurement::Frame | Measurement::Rejected { .. })
        })
    }

    /// The belief at chain entry `idx`: filtered, or smoothed backwards from the chain's end
    /// (Rauch–Tung–Striebel on the error state).
    fn belief_at(&self, idx: usize, smoothed: bool) -> Belief {
        let mut b = self.chain[idx].post;
        if !smoothed {
            return b;
        }
        let last = self.chain.len() - 1;
        let mut s = self.chain[last].post;
        for k in (idx..last).rev() {
            let (fk, next) = (&self.chain[k], &self.chain[k + 1]);
            let dt = (next.time_ns - fk.time_ns) as f64 * 1e-9;
            let (_, f, _) = transition(&fk.post.x, dt, &self.cfg, fk.post.q_scale);
            let Some(chol) = next.prior.p.cholesky() else {
                return b;
            };
            // C = P_f·Fᵀ·P_p⁻¹ = (P_p⁻¹·F·P_f)ᵀ
            let c = chol.solve(&(f * fk.post.p)).transpose();
            let mut x = fk.post.x;
            x.inject(&(c * s.x.difference(&next.prior.x)));
            let p = fk.post.p + c * (s.p - next.prior.p) * c.transpose();
            s = Belief {
                x,
                p: (p + p.transpose()) * 0.5,
                ..fk.post
            };
        }
        b = s;
        b
    }

    /// The pose of frame `spot` from the chain.
    fn pose_at(&mut self, spot: &SpotCentroid, flags: u32, smoothed: bool) -> Pose {
        let key = (spot.time_ns, 2u8, spot.sequence);
        let idx = self.chain.iter().position(|e| e.key() == key);
        let mut pose = pose_from_parts(spot, flags);
        let mut newest = [None::<(u64, u64)>; 3];
        // Per sensor: when it last rejected a sample; whether its newest one has an unsettled
        // time.
        let mut last_rejected_ns = [None::<u64>; 3];
        let mut unsettled = [false; 3];
        // Per sensor: its newest usable sample failed its gate (the estimate disagrees with the
        // newest evidence until one is fused again).
        let mut newest_gated = [false; 3];
        let mut newest_station = None;
        let mut previous_station: Option<(u64, StationMeasurement)> = None;
        let mut stations_fused_since_start = 0;
        let mut station_time_sigma_s = 0.0;
        if let Some(idx) = idx {
            for e in self.chain.range(..=idx) {
                if matches!(e.measurement, Measurement::Station { .. })
                    && !e.gated
                    && self.started_ns.is_some_and(|t| e.time_ns >= t)
                {
                    stations_fused_since_start += 1;
                }
                let sensor = e.measurement.sensor();
                if sensor == input::SPOT {
                    continue;
                }
                unsettled[sensor] = e.unsettled;
                if matches!(e.measurement, Measurement::Rejected { .. }) {
                    last_rejected_ns[sensor] = Some(e.time_ns);
                } else {
                    newest[sensor] = Some((e.time_ns, e.sequence));
                    newest_gated[sensor] = e.gated;
                }
                if let Measurement::Station { m, time_sigma_s, .. } = e.measurement {
                    previous_station = newest_station.replace((e.time_ns, m));
                    station_time_sigma_s = time_sigma_s;
                }
            }
        }
        for (sensor, missing) in [
            (input::TILT, pose_flags::MISSING_TILT),
            (input::STATION, pose_flags::MISSING_STATION),
        ] {
            if last_rejected_ns[sensor].is_some_and(|t| spot.time_ns <= t + REJECTED_HOLD_NS) {
                pose.flags |= missing;
            }
            if unsettled[sensor] {
                pose.flags |= pose_flags::CLOCK_UNSETTLED;
            }
            match newest[sensor] {
                Some((time_ns, sequence)) => {
                    let age = (spot.time_ns as i128 - time_ns as i128) as i64;
                    pose.input_age_ns[sensor] = age;
                    pose.input_sequence[sensor] = sequence;
                    if age.abs() > self.max_age_ns {
                        pose.flags |= pose_flags::STALE_INPUT;
                    }
                }
                None => pose.flags |= missing,
            }
        }
        let Some(idx) = idx else {
            return pose;
        };
        pose.flags |= std::mem::take(&mut self.carried_flags);
        let start_in_chain = self
            .started_ns
            .is_some_and(|t| self.chain.front().is_some_and(|e| e.time_ns <= t));
        if start_in_chain && stations_fused_since_start < SETTLING_STATION_SAMPLES {
            pose.flags |= pose_flags::ESTIMATOR_RESET;
        }
        if newest_gated.iter().any(|g| *g) || self.chain[idx].gated {
            pose.flags |= pose_flags::MEASUREMENT_GATED;
        }
        let b = self.with_time_uncertainty(self.belief_at(idx, smoothed), station_time_sigma_s);
        // A lost track is no pose: the prism must be where the newest station sample, carried
        // forward by the velocity, puts it (within 10 cm + 10 σ of that sample).
        if let Some((t, m)) = newest_station {
            let age_s = (spot.time_ns as f64 - t as f64) * 1e-9;
            // Carried forward by the velocity of the two newest samples, not the estimate's.
            let velocity = previous_station
                .map(|(t0, m0)| (m.position_m() - m0.position_m()) / ((t - t0).max(1) as f64 * 1e-9))
                .unwrap_or_else(Vector3::zeros);
            let expected = m.position_m() + velocity * age_s;
            let sd = self.noise.distance_mm * 1e-3 + self.noise.distance_ppm * 1e-6 * m.slope_distance_m;
            let lateral = (self.noise.station_angle_arcsec / 3600.0).to_radians() * m.slope_distance_m;
            if !((b.x.p - expected).norm() <= 0.1 + 10.0 * sd.max(lateral)) {
                pose.model_status = model_status::NO_CONVERGENCE;
                pose.flags |= pose_flags::MODEL_ERROR;
                return pose;
            }
        }
        crate::pose::fill_pose(
            &mut pose,
            &b.x.p,
            &b.x.attitude(),
            &position_attitude_covariance(&b),
            &self.calibration_attitude_covariance(&b.x),
            &self.limits,
        );
        if smoothed {
            // Where the filter could not vouch for the state (its σ beyond the limits), the
            // smoother does not either: its model is the filter's, and what the filter's
            // innovations showed unmodelled is not smoothed away.
            let f = self.with_time_uncertainty(self.chain[idx].post, station_time_sigma_s);
            if let Some(c) = crate::pose::rpy_covariance(&f.x.attitude(), &position_attitude_covariance(&f)) {
                pose.flags |= crate::pose::covariance_flags(&c, &self.limits);
            }
        }
        pose.model_status = model_status::OK;
        pose
    }

    /// The belief with the uncertainty of the frame's and the station's mapped times added.
    /// `station_time_sigma_s`: the newest station sample's mapped time σ as its clock mapping
    /// judged it (0 unknown); `station_time_sigma_ms` is its floor.
    fn with_time_uncertainty(&self, mut b: Belief, station_time_sigma_s: f64) -> Belief {
        // The frame's time is uncertain: the state moves by its rates times δt. The station's
        // times likewise (`time_base_change`).
        let st = self.cfg.frame_time_sigma_ms * 1e-3;
        let mut w = ErrorState::zeros();
        w.fixed_rows_mut::<3>(P).copy_from(&(b.x.v * st));
        w.fixed_rows_mut::<3>(TH).copy_from(&(b.x.angular_rate() * st));
        b.p += w * w.transpose();
        let w = time_base_change(
            &b.x,
            station_time_sigma_s.max(self.cfg.station_time_sigma_ms * 1e-3),
        );
        b.p += w * w.transpose();
        b
    }

    /// The attitude covariance (δθ, rad²) a calibration uncertainty adds: the mount angles'
    /// and the inclinometer zeros' σ through the sensitivity of the four attitude constraints.
    fn calibration_attitude_covariance(&self, x: &Nominal) -> Matrix3<f64> {
        let Some(u) = self.cal.uncertainty() else {
            return Matrix3::zeros();
        };
        let (f, _) = Models::new(&self.cal, &self.noise, &self.cfg).specific_force(x);
        crate::pose::calibration_attitude_covariance(&self.cal, u, &self.noise, &x.attitude(), &x.p, &f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;
    use tspose_model::{Pose as ModelPose, observe_with};
    use tspose_sim::Scene;
    use tspose_sim::stream::{Received, StreamTiming, host_ns, received_messages};

    /// Errors (x, y, z m; roll, pitch, yaw rad) and σ of the unflagged poses of a scene fed to
    /// the estimator at exact times: station 20 Hz received 36 ms late, tilt 100 Hz received
    /// 5 ms late, frames 100 Hz with 0.05 px of spot noise.
    pub(crate) fn run_scene(
        scene_toml: &str,
        seconds: f64,
        smoothed: bool,
        cfg: EstimatorConfig,
        base: &Calibration,
    ) -> Vec<Scored> {
        run_scene_timed(scene_toml, seconds, smoothed, cfg, base, StreamTiming::default())
    }

    pub(crate) fn run_scene_timed(
        scene_toml: &str,
        seconds: f64,
        smoothed: bool,
        cfg: EstimatorConfig,
        base: &Calibration,
        timing: StreamTiming,
    ) -> Vec<Scored> {
        let scene = Scene::from_toml_str(scene_toml, "test", Path::new(".")).unwrap();
        let cal = base
            .with_inclinometer(tspose_model::InclinometerConfig {
                lever_arm_m: scene.inclinometer.lever_arm_m,
                ..*base.inclinometer()
            })
            .unwrap();
        let noise = NoiseModel {
            spot_sigma_px: 0.05,
            ..NoiseModel::default()
        };
        // The harness's times are exact, unless told otherwise.
        let mut est = Estimator::new(
            EstimatorConfig {
                station_time_sigma_ms: if timing.station_time_error_s == 0.0 {
                    0.0
                } else {
                    cfg.station_time_sigma_ms
                },
                station_time_jitter_ms: if timing.station_time_jitter_s == 0.0 {
                    0.0
                } else {
                    cfg.station_time_jitter_ms
                },
                ..cfg
            },
            cal.clone(),
            noise,
            SigmaLimits::default(),
            500.0,
            smoothed,
        );
        let t0 = host_ns(0.0);
        // The scene renders with its own true calibration (a calibration error differs).
        let truth_cal = scene
            .true_calibration()
            .unwrap()
            .with_inclinometer(*cal.inclinometer())
            .unwrap();
        let msgs = received_messages(&scene, &truth_cal, seconds, timing);
        let mut out = Vec::new();
        let take = |p: Pose, out: &mut Vec<Scored>| {
            if p.flags & pose_flags::VALID == 0 {
                return;
            }
            let tf = (p.time_ns - t0) as f64 * 1e-9;
            let truth: ModelPose = scene.truth(tf).pose;
            let e = [
                p.position_m[0] - truth.position_m.x,
                p.position_m[1] - truth.position_m.y,
                p.position_m[2] - truth.position_m.z,
                wrap_pi(p.roll_rad - truth.roll_rad),
                wrap_pi(p.pitch_rad - truth.pitch_rad),
                wrap_pi(p.yaw_rad - truth.yaw_rad),
            ];
            out.push(Scored {
                t_s: tf,
                error: e,
                sigma: p.sigma,
                flags: p.flags,
            });
        };
        let trace_every = std::env::var("EXP_TRACE")
            .ok()
            .and_then(|s| s.parse::<u64>().ok());
        for (at, m) in msgs {
            match m {
                Received::Station(s) => est.push_station(&s),
                Received::Tilt(t) => est.push_tilt(&t),
                Received::Spot(s) => est.push_spot(&s, at),
            }
            while let Some(p) = est.pop_ready(at) {
                if trace_every.is_some_and(|n| p.sequence % n == 0) {
                    trace_pose(&est, &scene, &p, t0);
                }
                take(p, &mut out);
            }
        }
        if std::env::var("EXP_SCALES").is_ok() {
            let b = est.chain.back().map(|e| (e.post.q_scale, e.post.r_scale));
            eprintln!(
                "  scales at the end {b:?}, resets {}, reacquisitions {}",
                est.resets, est.reacquisitions
            );
        }
        out
    }

    /// `EXP_TRACE=N`: the track's acceleration error, the roll's error and σ, the process-noise
    /// factors and the newest station samples (`G` gated, `o` a manoeuvre's onset) at a pose.
    fn trace_pose(est: &Estimator, scene: &Scene, p: &Pose, t0: u64) {
        let t_s = (p.time_ns - t0) as f64 * 1e-9;
        let truth = scene.truth(t_s);
        let Some(e) = est.chain.back() else { return };
        let stations: String = est
            .chain
            .iter()
            .rev()
            .filter(|e| matches!(e.measurement, Measurement::Station { .. }))
            .take(4)
            .map(|e| {
                format!(
                    "{}{} ",
                    if e.gated { "G" } else { "f" },
                    if e.onset { "o" } else { "" }
                )
            })
            .collect();
        let te = (e.time_ns - t0) as f64 * 1e-9;
        let at_e = scene.truth(te);
        let da = e.post.x.a - at_e.acceleration_m_s2;
        let dv = e.post.x.v - at_e.velocity_m_s;
        let dp = e.post.x.p - at_e.pose.position_m;
        eprintln!(
            "trace t {t_s:.2} y: p {:.2} mm v {:.1} mm/s a {:.4} σa {:.4} | a−a_true [{:.3} {:.3} {:.3}] m/s² roll e {:.4}° σ {:.4}° (roll {:.4}° flags {:#x}) q {:.1e} {:.1e} {:.1e} stations {stations}",
            dp.y * 1e3,
            dv.y * 1e3,
            da.y,
            e.post.p[(A + 1, A + 1)].sqrt(),
            da.x,
            da.y,
            da.z,
            wrap_pi(p.roll_rad - truth.pose.roll_rad).to_degrees(),
            p.sigma[3].to_degrees(),
            p.roll_rad.to_degrees(),
            p.flags,
            e.post.q_scale[0],
            e.post.q_scale[1],
            e.post.q_scale[2],
        );
        if std::env::var("EXP_TRACE_JERK").is_ok() {
            let jt =
                (scene.truth(te + 1e-4).acceleration_m_s2 - scene.truth(te - 1e-4).acceleration_m_s2) / 2e-4;
            let x = &e.post.x;
            eprintln!(
                "      j [{:.4} {:.4}] true [{:.4} {:.4}] σj [{:.4} {:.4}] κ {:.4} σκ {:.4} corr(roll,a_y) {:.3}",
                x.j.x,
                x.j.y,
                jt.x,
                jt.y,
                e.post.p[(J, J)].sqrt(),
                e.post.p[(J + 1, J + 1)].sqrt(),
                x.turn,
                e.post.p[(KT, KT)].sqrt(),
                e.post.p[(TH, A + 1)] / (e.post.p[(TH, TH)] * e.post.p[(A + 1, A + 1)]).sqrt(),
            );
        }
        if est.cfg.roll_vibration_hz.is_some() {
            let x = &e.post.x;
            eprintln!(
                "      vibration {:.4} Hz σ {:.4} Hz, amplitude {:.4}°, σγ {:.4}°",
                x.vib_omega / std::f64::consts::TAU,
                e.post.p[(VF, VF)].sqrt() / std::f64::consts::TAU,
                (x.vib * x.vib + (x.vib_rate / x.vib_omega).powi(2))
                    .sqrt()
                    .to_degrees(),
                e.post.p[(VB, VB)].sqrt().to_degrees(),
            );
        }
    }

    /// A valid pose of the harness: its scene time, error against the truth, σ and flags.
    #[derive(Debug, Clone, Copy)]
    pub(crate) struct Scored {
        t_s: f64,
        error: [f64; 6],
        sigma: [f64; 6],
        flags: u32,
    }

    pub(crate) fn rms(poses: &[Scored], from: usize) -> ([f64; 6], [f64; 6], usize) {
        let tail = &poses[from.min(poses.len())..];
        let n = tail.len().max(1) as f64;
        let mut e = [0.0; 6];
        let mut z = [0.0; 6];
        for Scored {
            error: err, sigma, ..
        } in tail
        {
            for k in 0..6 {
                e[k] += err[k] * err[k] / n;
                z[k] += (err[k] / sigma[k]).powi(2) / n;
            }
        }
        (e.map(f64::sqrt), z.map(f64::sqrt), tail.len())
    }

    fn launch_doc(name: &str) -> toml::Table {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../../launch/{name}.toml"));
        std::fs::read_to_string(path).unwrap().parse().unwrap()
    }

    /// The poses no quality flag excludes.
    fn unflagged(poses: &[Scored]) -> Vec<Scored> {
        poses
            .iter()
            .copied()
            .filter(|p| p.flags & pose_flags::QUALITY_MASK == 0)
            .collect()
    }

    /// The unflagged poses after 2 s of dynamic.toml turned into 3 m/s across the beam at
    /// 12 m, for 6 s, with these estimator settings and station timing.
    fn across_the_beam_at_3_m_s(cfg: EstimatorConfig, timing: StreamTiming) -> Vec<Scored> {
        let mut doc: toml::Table = launch_scene("dynamic").parse().unwrap();
        doc["trajectory"]["velocity_m_s"] = toml::Value::try_from([0.0, 3.0, 0.0]).unwrap();
        let poses = run_scene_timed(
            &toml::to_string(&doc).unwrap(),
            6.0,
            false,
            cfg,
            &Calibration::paper(),
            timing,
        );
        unflagged(&poses[200..])
    }

    /// The `[scene]` of a launch file in launch/.
    pub(crate) fn launch_scene(name: &str) -> String {
        toml::to_string(&launch_doc(name)["scene"]).unwrap()
    }

    /// A key of a launch file's fusion service's `config`.
    fn launch_fusion_config(name: &str, key: &str) -> Option<toml::Value> {
        let doc = launch_doc(name);
        let fusion = doc["service"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["kind"].as_str() == Some("fusion"))?;
        fusion.get("config")?.get(key).cloned()
    }

    /// The calibration file of a launch file's fusion service (the paper's without one).
    pub(crate) fn launch_calibration(name: &str) -> Calibration {
        let file = launch_fusion_config(name, "calibration").and_then(|f| f.as_str().map(String::from));
        match file {
            Some(f) if f != "paper" => {
                let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../launch");
                Calibration::load(&dir.join(f)).unwrap()
            }
            _ => Calibration::paper(),
        }
    }

    /// `seconds` of a launch file's scene with scene seed `seed`, through the estimator with
    /// the launch file's calibration, the scene edited first by `edit` (its `[scene]` table).
    fn run_launch_scene(
        name: &str,
        seed: i64,
        seconds: f64,
        smoothed: bool,
        cfg: EstimatorConfig,
        timing: StreamTiming,
        edit: impl FnOnce(&mut toml::Table),
    ) -> Vec<Scored> {
        let mut doc: toml::Table = launch_scene(name).parse().unwrap();
        doc.insert("seed".into(), toml::Value::Integer(seed));
        edit(&mut doc);
        run_scene_timed(
            &toml::to_string(&doc).unwrap(),
            seconds,
            smoothed,
            cfg,
            &launch_calibration(name),
            timing,
        )
    }

    fn report(
        name: &str,
        seeds: u64,
        seconds: f64,
        smoothed: bool,
        cfg: EstimatorConfig,
    ) -> ([f64; 6], [f64; 6], usize, [u32; 16]) {
        report_timed(name, seeds, seconds, smoothed, cfg, StreamTiming::default())
    }

    fn report_timed(
        name: &str,
        seeds: u64,
        seconds: f64,
        smoothed: bool,
        cfg: EstimatorConfig,
        timing: StreamTiming,
    ) -> ([f64; 6], [f64; 6], usize, [u32; 16]) {
        let mut poses = Vec::new();
        let first: i64 = std::env::var("EXP_SEED0")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(100);
        for seed in 0..seeds {
            let p = run_launch_scene(name, first + seed as i64, seconds, smoothed, cfg, timing, |_| {});
            let tail = &p[200.min(p.len())..];
            let clean = unflagged(tail);
            let (e, z, n) = rms(&clean, 0);
            let (e_all, z_all, _) = rms(tail, 0);
            eprintln!(
                "  seed {}: {n} of {} clean, e {:?} z {:?}; all: e {:?} z {:?}",
                first + seed as i64,
                tail.len(),
                e.map(|v| (v * 1e6).round() / 1e6),
                z.map(|v| (v * 100.0).round() / 100.0),
                e_all.map(|v| (v * 1e6).round() / 1e6),
                z_all.map(|v| (v * 100.0).round() / 100.0)
            );
            // The columns of `tspose evaluate --errors` but its run and clean.
            if let Ok(dir) = std::env::var("EXP_CSV") {
                let mut text = String::from(
                    "t_s,flags,ex_m,ey_m,ez_m,eroll_rad,epitch_rad,eyaw_rad,sx_m,sy_m,sz_m,sroll_rad,spitch_rad,syaw_rad\n",
                );
                for Scored {
                    t_s: t,
                    error: e,
                    sigma: s,
                    flags: f,
                } in &p
                {
                    text += &format!(
                        "{t},{f},{}\n",
                        e.iter()
                            .chain(s)
                            .map(|v| v.to_string())
                            .collect::<Vec<_>>()
                            .join(",")
                    );
                }
                std::fs::write(format!("{dir}/{name}-{seed}.csv"), text).unwrap();
            }
            poses.extend_from_slice(tail);
        }
        let mut counts = [0u32; 16];
        for p in &poses {
            for (b, c) in counts.iter_mut().enumerate() {
                *c += (p.flags >> b) & 1;
            }
        }
        let clean = unflagged(&poses);
        let (e, z, n) = rms(&clean, 0);
        eprintln!(
            "{name}: {n} of {} unflagged; rms pos {:.3} mm roll {:.5} pitch {:.5} yaw {:.5} deg; e/σ {:?}; flags {counts:?}",
            poses.len(),
            (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt() * 1e3,
            e[3].to_degrees(),
            e[4].to_degrees(),
            e[5].to_degrees(),
            z.map(|v| (v * 100.0).round() / 100.0)
        );
        (e, z, n, counts)
    }

    /// The scene tests' accuracy and consistency bounds: unflagged share, position (mm),
    /// roll, pitch, yaw (deg): the issue's targets for `estimate`.
    fn check(name: &str, share: f64, limits: [f64; 4]) {
        let (e, z, n, _) = report(name, 3, 10.0, false, EstimatorConfig::default());
        let all = 3.0 * (1000.0 - 200.0);
        assert!(n as f64 >= share * all * 0.97, "{name}: {n} unflagged");
        let pos = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt() * 1e3;
        assert!(pos <= limits[0], "{name}: position {pos} mm");
        for (k, limit) in limits[1..].iter().enumerate() {
            let deg = e[3 + k].to_degrees();
            assert!(deg <= *limit, "{name}: angle {k} {deg}°");
        }
        for (k, z) in z.iter().enumerate() {
            assert!((0.6..1.4).contains(z), "{name}: dof {k}: normalised rms {z}");
        }
    }

    /// Tuning aid: `EXP_SCENE=vibration EXP_CFG='snap_psd_m2_s7 = 1e-5' cargo test --release
    /// -p tspose-fusion experiment -- --ignored --nocapture`. `EXP_SEEDS=N` runs N seeds,
    /// `EXP_START=S` starts at scene time S (a pipeline started late), `EXP_CSV=DIR` writes
    /// each pose's scene time, flags, error and σ per seed, `EXP_SMOOTHED=1` runs `estimate_smoothed`,
    /// `EXP_STATION_TIME_ERROR_MS` and `EXP_STATION_TIME_JITTER_MS` put the station's stamped
    /// times off (as a clock mapping does; then the estimator's settings for them apply),
    /// `EXP_TRACE=N` prints the state at every Nth pose (`EXP_TRACE_JERK=1`: and the jerk, κ, the
    /// roll–lateral-acceleration correlation), `EXP_SEED0=K` runs the seeds from K (100).
    #[test]
    #[ignore]
    fn experiment() {
        let scene = std::env::var("EXP_SCENE").unwrap_or_else(|_| "demo".into());
        let cfg: EstimatorConfig = toml::from_str(&std::env::var("EXP_CFG").unwrap_or_default()).unwrap();
        let seeds = std::env::var("EXP_SEEDS")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(1);
        for s in scene.split(',') {
            let start_s = std::env::var("EXP_START")
                .ok()
                .and_then(|s| s.parse().ok())
                .unwrap_or(0.0);
            let ms = |key: &str| {
                std::env::var(key)
                    .ok()
                    .and_then(|s| s.parse::<f64>().ok())
                    .unwrap_or(0.0)
                    * 1e-3
            };
            let timing = StreamTiming {
                start_s,
                station_time_error_s: ms("EXP_STATION_TIME_ERROR_MS"),
                station_time_jitter_s: ms("EXP_STATION_TIME_JITTER_MS"),
                ..StreamTiming::default()
            };
            let smoothed = std::env::var("EXP_SMOOTHED").is_ok();
            report_timed(s, seeds, 10.0 + start_s, smoothed, cfg, timing);
        }
    }

    /// A sensor 5 cm below the prism at 20 m, turning and vibrating about X_S.
    fn vibrating(vib: f64, vib_rate: f64, vib_hz: f64, roll: f64, pitch: f64, yaw: f64) -> Belief {
        let x = Nominal {
            p: Vector3::new(20.0, 0.5, 0.3),
            v: Vector3::new(0.2, 1.0, 0.0),
            a: Vector3::new(0.01, 0.03, 0.0),
            j: Vector3::zeros(),
            r: tspose_model::rotation_from_rpy(roll, pitch, yaw),
            w: Vector3::new(0.01, -0.02, 0.05),
            al: Vector3::new(0.1, 0.2, -0.1),
            b_eta: 0.0,
            vib,
            vib_rate,
            vib_omega: std::f64::consts::TAU * vib_hz,
            turn: 0.0,
        };
        Belief {
            x,
            p: Cov::identity() * 1e-6,
            q_scale: [1.0; 3],
            tilt_innovation_mean: [0.0; 3],
            r_scale: [1.0; 2],
            since_jerk_step_s: f64::INFINITY,
        }
    }

    /// ∂(innovation)/∂(error state k) by central differences: −H's column k.
    fn numeric_column<const M: usize>(
        b: &Belief,
        k: usize,
        step: f64,
        innovation: impl Fn(&Belief) -> SVector<f64, M>,
    ) -> SVector<f64, M> {
        let at = |sign: f64| {
            let mut moved = *b;
            let mut dx = ErrorState::zeros();
            dx[k] = sign * step;
            moved.x.inject(&dx);
            innovation(&moved)
        };
        -(at(1.0) - at(-1.0)) / (2.0 * step)
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]

        #[test]
        fn the_vibration_s_jacobian_columns_are_the_numeric_ones(
            vib in -1e-3f64..1e-3,
            vib_rate in -0.05f64..0.05,
            vib_hz in 1.0f64..20.0,
            roll in -0.1f64..0.1,
            pitch in -0.1f64..0.1,
            yaw in -0.3f64..0.3,
        ) {
            let cal = Calibration::paper();
            let models = Models {
                cal: &cal,
                noise: &NoiseModel::default(),
                lever_arm_s: Vector3::new(0.0, 0.0, -0.05),
                station_time_jitter_s: 0.0,
                vibration: true,
            };
            let b = vibrating(vib, vib_rate, vib_hz, roll, pitch, yaw);
            let tilt = TiltReading { eta_rad: 0.0, theta_rad: 0.0 };
            let spot = PixelPoint { u_px: 0.0, v_px: 0.0 };
            let lt = models.tilt(&b, &tilt).unwrap();
            let ls = models.spot(&b, &spot).unwrap();
            for (k, step) in [(VB, 1e-6), (VR, 1e-5), (VF, 1e-3)] {
                let nt = numeric_column(&b, k, step, |m| models.tilt(m, &tilt).unwrap().innovation);
                let ns = numeric_column(&b, k, step, |m| models.spot(m, &spot).unwrap().innovation);
                let (at, as_) = (lt.h.column(k).into_owned(), ls.h.column(k).into_owned());
                proptest::prop_assert!((nt - at).abs().max() <= 1e-5 * at.abs().max() + 1e-9, "tilt {k}: {nt:?} vs {at:?}");
                proptest::prop_assert!((ns - as_).abs().max() <= 1e-5 * as_.abs().max() + 1e-6, "spot {k}: {ns:?} vs {as_:?}");
            }
        }

        #[test]
        fn the_vibration_s_step_is_the_oscillator_s_and_its_jacobian_the_numeric_one(
            vib in -1e-3f64..1e-3,
            vib_rate in -0.05f64..0.05,
            vib_hz in 0.5f64..20.0,
            dt in 1e-4f64..0.05,
        ) {
            let x = vibrating(vib, vib_rate, vib_hz, 0.0, 0.0, 0.0).x;
            let v = vibration_transition(&x, dt);
            // The oscillator's own solution: amplitude and phase.
            let w = x.vib_omega;
            let (amplitude, phase) = ((vib * vib + (vib_rate / w).powi(2)).sqrt(), vib.atan2(vib_rate / w));
            let exact = [amplitude * (w * dt + phase).sin(), amplitude * w * (w * dt + phase).cos()];
            for (next, exact) in v.next.iter().zip(exact) {
                proptest::prop_assert!((next - exact).abs() <= 1e-12 + 1e-9 * exact.abs());
            }
            for (k, step) in [(0, 1e-7), (1, 1e-5), (2, 1e-4)] {
                let at = |sign: f64| {
                    let mut y = x;
                    match k {
                        0 => y.vib += sign * step,
                        1 => y.vib_rate += sign * step,
                        _ => y.vib_omega += sign * step,
                    }
                    vibration_transition(&y, dt).next
                };
                let (up, down) = (at(1.0), at(-1.0));
                for i in 0..2 {
                    let numeric = (up[i] - down[i]) / (2.0 * step);
                    proptest::prop_assert!((numeric - v.f[i][k]).abs() <= 1e-6 * v.f[i][k].abs().max(1e-3), "∂{i}/∂{k}: {numeric} vs {}", v.f[i][k]);
                }
            }
            // The process noise: ∫ Φ(s)·b·bᵀ·Φ(s)ᵀ ds, b = (0, 1), by Simpson's rule.
            let n = 200;
            let mut q = [[0.0; 2]; 2];
            for i in 0..=n {
                let s = dt * i as f64 / n as f64;
                let weight = if i == 0 || i == n { 1.0 } else if i % 2 == 1 { 4.0 } else { 2.0 };
                let phi_b = [(w * s).sin() / w, (w * s).cos()];
                for (r, row) in q.iter_mut().enumerate() {
                    for (c, cell) in row.iter_mut().enumerate() {
                        *cell += weight * phi_b[r] * phi_b[c] * dt / (3.0 * n as f64);
                    }
                }
            }
            for (numeric, closed) in q.iter().flatten().zip(v.q.iter().flatten()) {
                proptest::prop_assert!((numeric - closed).abs() <= 1e-6 * numeric.abs().max(1e-12), "q: {numeric} vs {closed}");
            }
        }

        #[test]
        fn the_turn_s_step_follows_the_circle_and_its_jacobian_is_the_numeric_one(
            radius in 2.0f64..50.0,
            speed in 0.05f64..1.9,
            angle in 0.0f64..std::f64::consts::TAU,
            dt in 1e-3f64..0.5,
        ) {
            // A horizontal circle at constant speed: p = c + r·(cos φ, sin φ), φ = φ₀ + ω·t.
            let w = speed / radius;
            let centre = Vector3::new(20.0, 0.0, 0.3);
            let on_circle = |t: f64| {
                let (s, c) = (angle + w * t).sin_cos();
                let (u, du) = (Vector3::new(c, s, 0.0), Vector3::new(-s, c, 0.0));
                (centre + u * radius, du * speed, -u * (speed * w), -du * (speed * w * w))
            };
            let (p, v, a, j) = on_circle(0.0);
            let x = Nominal { p, v, a, j, turn: w * w, ..vibrating(0.0, 0.0, 5.0, 0.0, 0.0, 0.0).x };
            let cfg = EstimatorConfig::default();
            let (next, f, _) = transition(&x, dt, &cfg, [1.0; 3]);
            let (p1, v1, a1, j1) = on_circle(dt);
            for (got, want) in [(next.p, p1), (next.v, v1), (next.a, a1), (next.j, j1)] {
                proptest::prop_assert!((got - want).norm() <= 1e-9 * (1.0 + want.norm()), "{got:?} vs {want:?}");
            }
            // F's track columns, κ's included, against central differences of the step.
            for (col, step) in [(A, 1e-4), (A + 1, 1e-4), (J, 1e-4), (J + 1, 1e-4), (KT, 1e-6)] {
                let at = |sign: f64| {
                    let mut dx = ErrorState::zeros();
                    dx[col] = sign * step;
                    let mut y = x;
                    y.inject(&dx);
                    transition(&y, dt, &cfg, [1.0; 3]).0
                };
                let d = at(1.0).difference(&at(-1.0)) / (2.0 * step);
                for row in P..P + 12 {
                    proptest::prop_assert!((d[row] - f[(row, col)]).abs() <= 1e-6 * (1.0 + f[(row, col)].abs()), "F[{row}, {col}]: {} vs {}", d[row], f[(row, col)]);
                }
            }
        }
    }

    #[test]
    fn the_pose_covariance_is_e_p_et_with_the_vibration_about_x_s() {
        let mut b = vibrating(2e-4, -0.01, 5.0, 0.01, 0.02, 0.3);
        let m = SMatrix::<f64, N, N>::from_fn(|r, c| {
            ((r * 5 + c * 7) % 13) as f64 * 0.01 + if r == c { 1.0 } else { 0.0 }
        });
        b.p = m * m.transpose();
        let mut e = SMatrix::<f64, 6, N>::zeros();
        e.fixed_view_mut::<3, 3>(0, P).copy_from(&Matrix3::identity());
        e.fixed_view_mut::<3, 3>(3, TH).copy_from(&Matrix3::identity());
        e.fixed_view_mut::<3, 1>(3, VB).copy_from(&b.x.roll_axis());
        let dense = e * b.p * e.transpose();
        assert!((position_attitude_covariance(&b) - dense).abs().max() < 1e-12 * dense.abs().max());
    }

    #[test]
    fn the_sparse_propagation_is_f_p_ft() {
        let x = Nominal {
            p: Vector3::new(20.0, 1.0, 0.3),
            v: Vector3::new(1.0, 0.2, 0.0),
            a: Vector3::new(0.01, -0.02, 0.0),
            j: Vector3::zeros(),
            r: tspose_model::rotation_from_rpy(0.01, 0.02, 0.3),
            w: Vector3::new(0.1, -0.05, 0.2),
            al: Vector3::new(0.3, 0.0, -0.1),
            b_eta: 1e-4,
            vib: 2e-4,
            vib_rate: -0.01,
            vib_omega: 31.0,
            turn: 0.01,
        };
        let m = SMatrix::<f64, N, N>::from_fn(|r, c| {
            ((r * 7 + c * 3) % 11) as f64 * 0.1 + if r == c { 5.0 } else { 0.0 }
        });
        let p = m * m.transpose();
        for cfg in [
            EstimatorConfig::default(),
            EstimatorConfig {
                roll_vibration_hz: Some(5.0),
                ..EstimatorConfig::default()
            },
        ] {
            let (_, f, _) = transition(&x, 0.013, &cfg, [1.0; 3]);
            let dense = f * p * f.transpose();
            assert!((propagate(0.013, &f, &p) - dense).abs().max() < 1e-12 * dense.abs().max());
        }
    }

    #[test]
    fn estimate_meets_the_targets_of_the_line_the_turn_and_braking() {
        check("dynamic", 0.99, [1.0, 0.005, 0.003, 0.001]);
        check("turn", 0.95, [1.5, 0.01, 0.005, 0.002]);
        check("braking", 0.95, [1.5, 0.005, 0.005, 0.002]);
    }

    #[test]
    fn a_1_m_s_turn_on_a_10_m_radius_keeps_an_honest_roll() {
        // 0.1 m/s² turning at 0.1 rad/s: the acceleration's direction turns, a snap of 1 mm/s⁴.
        // The constant-jerk track lagged it with a roll error/σ of 1.75 at the still sensor's
        // floor (1.43 at 100× it); the turn state follows it.
        let mut clean = Vec::new();
        for seed in 100..103 {
            let poses = run_launch_scene(
                "turn",
                seed,
                10.0,
                false,
                EstimatorConfig::default(),
                StreamTiming::default(),
                |doc| {
                    let trajectory = doc["trajectory"].as_table_mut().unwrap();
                    trajectory.insert("radius_m".into(), toml::Value::Float(10.0));
                    trajectory.insert("speed_m_s".into(), toml::Value::Float(1.0));
                    trajectory.insert(
                        "center_m".into(),
                        toml::Value::try_from([25.0, 0.0, 0.3]).unwrap(),
                    );
                },
            );
            clean.extend(unflagged(&poses[200..]));
        }
        assert!(clean.len() >= 3 * 720, "{} unflagged", clean.len());
        let (e, z, _) = rms(&clean, 0);
        assert!(e[3].to_degrees() <= 0.01, "roll {}°", e[3].to_degrees());
        assert!((0.7..1.2).contains(&z[3]), "roll normalised rms {}", z[3]);
        assert!((0.7..1.3).contains(&z[1]), "y normalised rms {}", z[1]);
    }

    #[test]
    fn an_acceleration_step_allows_for_the_turn_it_begins_and_ends() {
        // 3 m/s along Y, 0.3 m/s² steps in along X: a 30 m turn at 0.1 rad/s, jerk 0.03 m/s³
        // (twice, as every step's allowance); the same step out of it; one along the velocity
        // (braking) begins no turn, nor one near rest.
        let mut b = vibrating(0.0, 0.0, 5.0, 0.0, 0.0, 0.0);
        b.x.v = Vector3::new(0.0, 3.0, 0.0);
        b.p = Cov::zeros();
        let jerk_variance = |b: &Belief, before: [f64; 3], after: [f64; 3]| {
            let out = augment_turn_step(b, &Vector3::from(before), &Vector3::from(after), 1e-3);
            [out.p[(J, J)], out.p[(J + 1, J + 1)], out.p[(J + 2, J + 2)]]
        };
        let expected = (2.0 * 0.03f64).powi(2);
        for (before, after) in [([0.0; 3], [0.3, 0.0, 0.0]), ([0.3, 0.0, 0.0], [0.0; 3])] {
            let [x, y, z] = jerk_variance(&b, before, after);
            assert!(
                (x / expected - 1.0).abs() < 1e-9 && (y / expected - 1.0).abs() < 1e-9,
                "{x} {y}"
            );
            assert_eq!(z, 0.0);
        }
        assert_eq!(jerk_variance(&b, [0.0; 3], [0.0, -0.5, 0.0]), [0.0; 3]);
        b.x.v = Vector3::new(0.0, 0.01, 0.0);
        let [x, _, _] = jerk_variance(&b, [0.0; 3], [0.3, 0.0, 0.0]);
        assert!(x.sqrt() <= 2.0 * 0.3 * 0.01 + 1e-12, "near rest: {}", x.sqrt());
    }

    #[test]
    fn a_fast_arc_s_onset_and_end_leave_no_roll_off_unflagged() {
        // dynamic-fast: 3 m/s across a 14 m beam into a 30 m arc (0.3 m/s² along the beam at
        // its onset) and out of it. The arc turns the acceleration at 0.1 rad/s: a jerk of
        // 0.03 m/s³ across the velocity that the onset's acceleration step did not allow for
        // (roll 0.3° off unflagged, error/σ 23), and the natural spline's jerk steps at the
        // arc's end (0.38 m/s³ along the beam) that the floor of the snap took 1e4 s to reach:
        // roll 0.4–1.2° off and restarts.
        let mut clean = Vec::new();
        let mut all = Vec::new();
        for seed in 100..103 {
            let poses = dynamic_fast(seed);
            let tail = &poses[200.min(poses.len())..];
            clean.extend(unflagged(tail));
            all.extend_from_slice(tail);
        }
        assert!(all.len() >= 3 * 760, "{} valid poses: restarts", all.len());
        assert!(clean.len() >= 3 * 200, "{} unflagged", clean.len());
        let beyond = clean
            .iter()
            .filter(|p| p.error[3].abs() > 5.0 * p.sigma[3])
            .count();
        assert_eq!(beyond, 0, "unflagged roll beyond 5σ");
        let (_, z, _) = rms(&clean, 0);
        assert!(z[3] <= 1.4, "roll normalised rms {}", z[3]);
        let (e, _, _) = rms(&all, 0);
        assert!(
            e[3].to_degrees() <= 0.1,
            "roll of all poses {}°",
            e[3].to_degrees()
        );
    }

    /// dynamic-fast's first 10 s on `seed`, the estimator's defaults, exact times.
    fn dynamic_fast(seed: i64) -> Vec<Scored> {
        run_launch_scene(
            "dynamic-fast",
            seed,
            10.0,
            false,
            EstimatorConfig::default(),
            StreamTiming::default(),
            |_| {},
        )
    }

    /// dynamic-fast on `seed` from 2 s on (`tspose evaluate`'s warm-up): its all-pose roll
    /// RMS is at most `max_roll_deg`, its unflagged share at least `min_share`, and no
    /// unflagged roll lies beyond 5σ.
    fn dynamic_fast_s_roll_holds(seed: i64, max_roll_deg: f64, min_share: f64) {
        let poses = dynamic_fast(seed);
        let after: Vec<Scored> = poses.into_iter().filter(|p| p.t_s >= 2.0).collect();
        let clean = unflagged(&after);
        let (e, _, _) = rms(&after, 0);
        let roll_deg = e[3].to_degrees();
        assert!(
            roll_deg <= max_roll_deg,
            "seed {seed}: roll of all poses {roll_deg}°"
        );
        assert!(
            clean.len() as f64 >= min_share * after.len() as f64,
            "seed {seed}: {} of {} unflagged",
            clean.len(),
            after.len()
        );
        assert!(
            clean.iter().all(|p| p.error[3].abs() <= 5.0 * p.sigma[3]),
            "seed {seed}: unflagged roll beyond 5σ"
        );
    }

    #[test]
    fn an_arc_s_end_is_taken_for_the_track_s_jerk_while_the_roll_was_steady() {
        // dynamic-fast's arc ends in the spline's jerk steps (0.3–0.4 m/s³ every 0.3 s). The
        // tilt saw them across the beam at once; the roll's process noise took them, the track
        // kept its jerk (σ 0.004 m/s³, 0.4 off) and the roll drifted with the lateral
        // acceleration's error: 0.19° and 0.24° RMS over all poses from 2 s on, unflagged
        // 35 % and 21 % (seeds 102 and 124).
        for seed in [102, 124] {
            dynamic_fast_s_roll_holds(seed, 0.06, 0.4);
        }
    }

    #[test]
    fn a_manoeuvre_s_further_jerk_steps_are_allowed_for_whatever_the_roll_s_factor() {
        // After the arc's first jerk step the roll's factor rose past
        // `lateral_jerk_step_roll_factor_max` within 0.15 s, before the tilt's mean across the
        // beam reached `gate_1dof`: 0.16° and 0.15° RMS of roll over all poses from 2 s on
        // (seeds 133, 137).
        for seed in [133, 137] {
            dynamic_fast_s_roll_holds(seed, 0.06, 0.0);
        }
    }

    #[test]
    fn braking_s_onset_and_stop_do_not_put_the_roll_off_unflagged() {
        // A step of 0.5 m/s² along the beam: η sees it at once, θ its lateral part (the
        // sensor's yaw), which the tilt cannot tell from roll. With the step's prior along the
        // direction the tilt suggested, roll ran 4–5σ off for 0.1–0.2 s after the onset and
        // the stop on 4 of 8 seeds, unflagged (roll error/σ 1.23).
        let timing = StreamTiming {
            start_s: 1.0,
            ..StreamTiming::default()
        };
        let mut clean = Vec::new();
        for seed in 100..108 {
            let poses = run_launch_scene(
                "braking",
                seed,
                11.0,
                false,
                EstimatorConfig::default(),
                timing,
                |_| {},
            );
            clean.extend(unflagged(&poses).into_iter().filter(|p| p.t_s >= 3.0));
        }
        let beyond: Vec<f64> = clean
            .iter()
            .filter(|p| p.error[3].abs() > 4.0 * p.sigma[3])
            .map(|p| p.t_s)
            .collect();
        assert!(beyond.is_empty(), "roll beyond 4σ at {beyond:?} s");
        let (_, z, _) = rms(&clean, 0);
        assert!(z[3] <= 1.1, "roll normalised rms {}", z[3]);
    }

    #[test]
    fn a_still_sensor_s_attitude_averages_below_one_frame_s_noise() {
        // One frame's spot noise is 0.05 px / 4739 px = 0.0006° of yaw; with a fixed process
        // noise that followed dynamic.toml the still scene's yaw was that (0.00058°).
        let (e, z, n, _) = report("demo", 2, 10.0, false, EstimatorConfig::default());
        assert!(n >= 1500, "{n} unflagged");
        assert!(e[4].to_degrees() <= 0.0004, "pitch {}°", e[4].to_degrees());
        assert!(e[5].to_degrees() <= 0.0004, "yaw {}°", e[5].to_degrees());
        assert!(e[3].to_degrees() <= 0.0025, "roll {}°", e[3].to_degrees());
        for (k, z) in z.iter().enumerate() {
            assert!((0.6..1.4).contains(z), "dof {k}: normalised rms {z}");
        }
    }

    #[test]
    fn a_start_mid_stream_settles_without_a_restart() {
        // Started 1 s into the still scene, as a pipeline started late is. The tilt moved the
        // start's loose vertical acceleration at once (0.4 m/s² on dynamic-fast's 3 m/s
        // straight), the roll and the lateral one after it; then the station failed its gate
        // sample after sample: seed 103 restarted at 2.65 s (96.8 % unflagged).
        let timing = StreamTiming {
            start_s: 1.0,
            ..StreamTiming::default()
        };
        let (_, _, n, counts) = report_timed("demo", 4, 11.0, false, EstimatorConfig::default(), timing);
        let reset = pose_flags::ESTIMATOR_RESET.trailing_zeros() as usize;
        assert_eq!(counts[reset], 0, "{counts:?}");
        assert!(
            n as f64 >= 0.99 * counts[0] as f64,
            "{n} of {} unflagged",
            counts[0]
        );
    }

    #[test]
    fn a_beam_blocked_for_1_s_re_acquires_the_attitude_from_the_next_spot() {
        // dynamic.toml's yaw swings ±3° at 0.5 Hz: predicted over 1 s without a spot it ends
        // far beyond its σ. Taken for a manoeuvre, the returning spots raised the attitude's
        // process noise to its limit and the tilt dragged the roll and the acceleration with
        // them: over 4 seeds, unflagged poses up to 6.1σ off after the gap, x error/σ 3.0.
        let mut after: Vec<Scored> = Vec::new();
        for seed in 100..104 {
            let poses = run_launch_scene(
                "dynamic",
                seed,
                9.0,
                false,
                EstimatorConfig::default(),
                StreamTiming::default(),
                |doc| {
                    doc.insert(
                        "faults".into(),
                        toml::from_str("[[camera.occlusion]]\nat_s = 5.0\nduration_s = 1.0\n").unwrap(),
                    );
                },
            );
            after.extend(unflagged(&poses).into_iter().filter(|p| p.t_s >= 6.0));
        }
        assert!(after.len() >= 1000, "{} unflagged after the gap", after.len());
        let worst = after
            .iter()
            .map(|p| {
                (0..6)
                    .map(|k| (p.error[k] / p.sigma[k]).abs())
                    .fold(0.0, f64::max)
            })
            .fold(0.0, f64::max);
        assert!(worst < 4.0, "an unflagged pose {worst:.1}σ off after the gap");
        let (_, z, _) = rms(&after, 0);
        assert!(z.iter().all(|&z| z < 1.4), "normalised rms {z:?}");
    }

    #[test]
    fn a_station_time_offset_enters_the_attitude_s_covariance_too() {
        // 3 m/s across the beam at 12 m, the station's times 0.4 ms late: the track lags by
        // 1.2 mm across the beam and the yaw, which must keep the camera's beam, by 1e-4 rad,
        // ten times its σ from the camera unless the offset's σ enters it.
        let clean = across_the_beam_at_3_m_s(
            EstimatorConfig {
                station_time_sigma_ms: 0.4,
                ..EstimatorConfig::default()
            },
            StreamTiming {
                station_time_error_s: 0.4e-3,
                ..StreamTiming::default()
            },
        );
        assert!(clean.len() >= 300, "{} unflagged", clean.len());
        let (_, z, _) = rms(&clean, 0);
        assert!(z[5] < 1.6, "yaw normalised rms {}", z[5]);
    }

    #[test]
    fn a_station_sample_s_own_time_sigma_enters_the_covariance() {
        // The same 0.4 ms, the estimator's floor 0: the samples' σ from their clock mapping
        // (`time_sigma_ns`) is what keeps the yaw honest.
        let cfg = EstimatorConfig {
            station_time_sigma_ms: 0.0,
            ..EstimatorConfig::default()
        };
        let yaw_z = |reported_s: f64| {
            let clean = across_the_beam_at_3_m_s(
                cfg,
                StreamTiming {
                    station_time_error_s: 0.4e-3,
                    station_time_sigma_s: reported_s,
                    ..StreamTiming::default()
                },
            );
            assert!(clean.len() >= 300, "{} unflagged", clean.len());
            rms(&clean, 0).1[5]
        };
        let (unknown, told) = (yaw_z(0.0), yaw_z(0.4e-3));
        assert!(
            unknown > 2.0,
            "yaw normalised rms {unknown} without the samples' σ"
        );
        assert!(told < 1.6, "yaw normalised rms {told}");
    }

    #[test]
    fn the_station_time_sigma_is_the_clock_mapping_s_error_not_more() {
        // The simulated station's mapped times against the truth in the pipeline (`tspose
        // record … --topics station,truth` beside `tspose evaluate launch/dynamic.toml`), from 2 s
        // after start: RMS 60–130 µs idle, 105–150 µs beside 3 busy cores, each run's error
        // common to neighbouring samples, 15–35 µs from one sample to the next. Offsets of that
        // size on the 1 m/s line: the default σ neither hides nor inflates the track's errors
        // along and across the beam (0.3 ms made them 0.6 σ).
        let offsets_ms = [0.1, -0.1, 0.15, -0.05, 0.05, -0.15];
        let mut poses = Vec::new();
        for (k, offset_ms) in offsets_ms.iter().enumerate() {
            let timing = StreamTiming {
                station_time_error_s: offset_ms * 1e-3,
                station_time_jitter_s: 0.02e-3,
                ..StreamTiming::default()
            };
            let p = run_launch_scene(
                "dynamic",
                100 + k as i64,
                8.0,
                false,
                EstimatorConfig::default(),
                timing,
                |_| {},
            );
            poses.extend(unflagged(&p[200..]));
        }
        assert!(poses.len() >= 6 * 500, "{} unflagged", poses.len());
        let (_, z, _) = rms(&poses, 0);
        // Along the 1 m/s (x) the time's σ dominates; across (y, 0.2 m/s) the angles' noise.
        assert!((0.85..1.4).contains(&z[0]), "x: normalised rms {}", z[0]);
        assert!((0.7..1.4).contains(&z[1]), "y: normalised rms {}", z[1]);
    }

    /// The unflagged poses within `window` (scene s) of `dynamic` runs whose station times
    /// jump by each of `steps_ms` at 4 s, one seed each from `seed`; `late_before`: the times
    /// were that late before the jump (it puts them right), else right before it. The runs go
    /// on 0.5 s past the window, beyond the smoother's lag and the jump.
    fn around_a_time_base_jump(
        steps_ms: &[f64],
        seed: i64,
        late_before: bool,
        smoothed: bool,
        window: std::ops::Range<f64>,
    ) -> Vec<Scored> {
        let mut out = Vec::new();
        for (k, step_ms) in steps_ms.iter().enumerate() {
            let timing = StreamTiming {
                station_time_error_s: if late_before { -step_ms * 1e-3 } else { 0.0 },
                station_time_step: Some((4.0, step_ms * 1e-3)),
                ..StreamTiming::default()
            };
            let p = run_launch_scene(
                "dynamic",
                seed + k as i64,
                window.end + 0.5,
                smoothed,
                EstimatorConfig::default(),
                timing,
                |_| {},
            );
            out.extend(unflagged(&p).into_iter().filter(|s| window.contains(&s.t_s)));
        }
        out
    }

    fn worst_error_per_sigma(poses: &[Scored]) -> [f64; 6] {
        let mut worst = [0.0f64; 6];
        for s in poses {
            for (d, w) in worst.iter_mut().enumerate() {
                *w = w.max((s.error[d] / s.sigma[d]).abs());
            }
        }
        worst
    }

    #[test]
    fn a_station_time_base_that_jumps_is_not_taken_for_a_manoeuvre() {
        // The station's times were 2.4 ms late until its mapping found a delay that much below
        // its least so far and moved them at once (`clock.step_threshold_ms` 1.5, as on the
        // polled GeoCOM link soon after its start): on the 1 m/s line the track jumped 2.4 mm
        // along and 0.5 mm across the beam. Scored from the jump's arrival (36 ms later) on:
        // before it, the times were as late as they had been. Without the sample's shift the
        // track lagged the new times: x off by 10 σ, y by 7 σ.
        let p = around_a_time_base_jump(&[2.4, -2.4, 1.8, -1.8, 3.0, -3.0], 200, true, false, 4.05..7.0);
        let worst = worst_error_per_sigma(&p);
        let (_, nrms, n) = rms(&p, 0);
        eprintln!("{n} unflagged; worst error/σ {worst:.1?}, normalised rms {nrms:.2?}");
        assert!(n >= 6 * 250, "{n} unflagged");
        assert!(worst.iter().all(|w| *w < 5.0), "worst error/σ {worst:.1?}");
        assert!(nrms.iter().all(|z| *z < 1.4), "normalised rms {nrms:.2?}");
    }

    #[test]
    fn a_time_base_jump_does_not_reach_back_into_the_smoothed_poses() {
        // The station's times were right until its mapping moved them by ±2.4 ms at 4 s: the
        // smoothed poses before the jump keep the time base they were fused on. Compared with
        // the unshifted prior, the backward pass took the jump for an innovation and pulled
        // the poses within the lag before it along.
        let p = around_a_time_base_jump(&[2.4, -2.4, 3.0, -3.0], 300, false, true, 3.0..3.99);
        let worst = worst_error_per_sigma(&p);
        eprintln!("{} unflagged; worst error/σ {worst:.1?}", p.len());
        assert!(p.len() >= 4 * 90, "{} unflagged", p.len());
        assert!(worst.iter().all(|w| *w < 5.0), "worst error/σ {worst:.1?}");
    }

    #[test]
    fn station_times_that_scatter_do_not_lose_a_fast_track() {
        // 3 m/s across the beam at 12 m, the station's times scattered by 0.3 ms (time fields of
        // 1 ms resolution), so configured: each sample is off across the beam by 0.9 mm, 13× the
        // angles' noise. Taken at face value the samples fail their gates and the track runs
        // off, unflagged.
        let clean = across_the_beam_at_3_m_s(
            EstimatorConfig {
                station_time_jitter_ms: 0.3,
                ..EstimatorConfig::default()
            },
            StreamTiming {
                station_time_jitter_s: 0.3e-3,
                ..StreamTiming::default()
            },
        );
        assert!(clean.len() >= 300, "{} unflagged", clean.len());
        let (_, z, _) = rms(&clean, 0);
        assert!(z.iter().all(|z| *z < 1.4), "normalised rms {z:?}");
    }

    #[test]
    fn a_5_hz_vibration_is_followed_without_restarts() {
        // 0.02° at 5 Hz on every axis, 5 cm lever arm: the fixed process noise lost the track
        // (restarts, degrees of error); the adapted one follows it.
        let poses = run_scene(
            &launch_scene("vibration"),
            8.0,
            false,
            EstimatorConfig::default(),
            &launch_calibration("vibration"),
        );
        let tail = &poses[200..];
        assert!(tail.iter().all(|p| p.flags & pose_flags::ESTIMATOR_RESET == 0));
        let (e, z, _) = rms(tail, 0);
        assert!(e[3].to_degrees() <= 0.01, "roll {}°", e[3].to_degrees());
        for k in [4, 5] {
            assert!(e[k].to_degrees() <= 0.001, "dof {k}: {}°", e[k].to_degrees());
        }
        // The attitude's σ honest or pessimistic, never over-confident.
        assert!(z[3..].iter().all(|z| *z < 1.4), "normalised rms {z:?}");
    }

    /// The `estimator` settings of a launch file's fusion service.
    fn launch_estimator_config(name: &str) -> EstimatorConfig {
        launch_fusion_config(name, "estimator")
            .map_or_else(EstimatorConfig::default, |e| e.try_into().unwrap())
    }

    #[test]
    fn a_roll_vibration_is_tracked_as_an_oscillator_with_an_honest_sigma() {
        // Roll 0.02° at 5 Hz behind a 5 cm lever arm: with only white angular jerk the roll's σ
        // was 0.0175° for 0.005° of error, every pose flagged. The oscillator starts from 5 Hz
        // (launch/vibration.toml) and finds the frequency within its prior's σ of 0.5 Hz.
        let cfg = launch_estimator_config("vibration");
        assert_eq!(cfg.roll_vibration_hz, Some(5.0));
        for roll_hz in [5.0, 4.2, 5.8] {
            let mut doc: toml::Table = launch_scene("vibration").parse().unwrap();
            doc["oscillation"]["roll"]["frequency_hz"] = toml::Value::Float(roll_hz);
            let poses = run_scene(
                &toml::to_string(&doc).unwrap(),
                8.0,
                false,
                cfg,
                &launch_calibration("vibration"),
            );
            let tail = &poses[300..];
            let clean = unflagged(tail);
            assert!(
                clean.len() as f64 >= 0.9 * tail.len() as f64,
                "{roll_hz} Hz: {} of {} unflagged",
                clean.len(),
                tail.len()
            );
            let (e, z, _) = rms(&clean, 0);
            assert!(
                e[3].to_degrees() <= 0.01,
                "{roll_hz} Hz: roll {}°",
                e[3].to_degrees()
            );
            assert!(
                (0.7..1.4).contains(&z[3]),
                "{roll_hz} Hz: roll normalised rms {}",
                z[3]
            );
        }
    }

    #[test]
    fn an_eta_zero_is_estimated_not_taken_for_an_acceleration() {
        // 0.02° of η zero reads as g·0.02° = 3.4 mm/s² along the beam: without a bias state the
        // track bent along x (e/σ 2.8–5 on the calibration-error scene).
        let mut doc: toml::Table = launch_scene("dynamic").parse().unwrap();
        doc.insert(
            "calibration_error".into(),
            toml::toml! { inclinometer_zero_deg = [0.02, 0.0] }.into(),
        );
        let poses = run_scene(
            &toml::to_string(&doc).unwrap(),
            10.0,
            false,
            EstimatorConfig::default(),
            &launch_calibration("calibration-error"),
        );
        let clean = unflagged(&poses[200..]);
        assert!(clean.len() >= 700, "{} unflagged", clean.len());
        let (e, z, _) = rms(&clean, 0);
        let pos = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt() * 1e3;
        assert!(pos <= 0.6, "position {pos} mm");
        // Not over-confident (pessimistic while the bias and the along-beam acceleration are
        // still confounded: the EDM sees the track along the beam to 1 mm only).
        assert!((0.4..1.4).contains(&z[0]), "x normalised rms {}", z[0]);
    }

    #[test]
    fn the_smoother_is_more_accurate_than_the_filter() {
        let (filtered, ..) = report("dynamic", 1, 6.0, false, EstimatorConfig::default());
        let (smoothed, z, ..) = report("dynamic", 1, 6.0, true, EstimatorConfig::default());
        for k in 0..6 {
            assert!(
                smoothed[k] <= filtered[k] * 1.05,
                "dof {k}: {} vs {}",
                smoothed[k],
                filtered[k]
            );
            // The smoothed roll σ is pessimistic (≈ 0.5 of the errors' RMS on this line: the
            // track's process noise allows lateral accelerations the line does not have).
            assert!((0.4..1.5).contains(&z[k]), "dof {k}: normalised rms {}", z[k]);
        }
    }

    fn estimator() -> Estimator {
        Estimator::new(
            EstimatorConfig::default(),
            Calibration::paper(),
            NoiseModel {
                spot_sigma_px: 0.05,
                ..NoiseModel::default()
            },
            SigmaLimits::default(),
            500.0,
            false,
        )
    }

    #[test]
    fn a_shift_on_a_sample_not_fused_moves_the_next_fused_one() {
        // A lock-lost sample that moved the mapping by 2 ms: the samples after it are on the new
        // times, so the next fused one carries the 2 ms (it was dropped with the sample).
        // (Each test sample 50 ms after the previous.)
        let mut est = estimator();
        let sample = |sequence: u64, flags: u32, time_shift_ns: i32| StationObservation {
            sequence,
            time_ns: 1_000_000_000 + sequence * 50_000_000,
            hz_rad: 0.1,
            zenith_rad: 1.5,
            slope_distance_m: 20.0,
            flags,
            time_shift_ns,
            ..StationObservation::default()
        };
        est.push_station(&sample(1, station_flags::LOCK_LOST, 2_000_000));
        est.push_station(&sample(2, station_flags::VALID, 30_000));
        est.push_station(&sample(3, station_flags::VALID, 0));
        // A restarted station's mapping re-locks: not fused, and what it moved (from a line of
        // a few samples) is not carried. A fresh mapping meant 70 NEES outliers in the
        // `sigkill_station` row when it was.
        let relocking = station_flags::VALID | station_flags::CLOCK_RELOCKED;
        est.push_station(&sample(4, relocking, 0));
        est.push_station(&sample(5, relocking, 7_000_000));
        est.push_station(&sample(6, station_flags::VALID, 10_000));
        let shifts: Vec<Option<f64>> = est
            .pending
            .iter()
            .map(|p| match p.measurement {
                Measurement::Station { time_shift_s, .. } => Some(time_shift_s),
                _ => None,
            })
            .collect();
        assert_eq!(shifts.len(), 6);
        assert_eq!(shifts[0], None);
        assert!((shifts[1].unwrap() - 2.03e-3).abs() < 1e-12, "{shifts:?}");
        assert_eq!(shifts[2], Some(0.0));
        assert_eq!(&shifts[3..5], &[None, None]);
        assert!((shifts[5].unwrap() - 1e-5).abs() < 1e-12, "{shifts:?}");
    }

    #[test]
    fn poses_do_not_depend_on_arrival_order() {
        // The same measurements, a late station arriving before or after the frames it
        // precedes: the frames' poses depend on what the host had received by their instant.
        let scene = Scene::from_toml_str(&launch_scene("dynamic"), "t", Path::new(".")).unwrap();
        let cal = Calibration::paper();
        let ns = |t: f64| 1_000_000_000 + (t * 1e9) as u64;
        let mut stations = Vec::new();
        let mut tilts = Vec::new();
        let mut spots = Vec::new();
        for k in 0..60u64 {
            let t = k as f64 * 0.05;
            let m = scene.station_sample(k, t).measurement;
            stations.push(StationObservation {
                sequence: k,
                time_ns: ns(t),
                receive_time_ns: ns(t + 0.036),
                hz_rad: m.hz_rad,
                zenith_rad: m.zenith_rad,
                slope_distance_m: m.slope_distance_m,
                flags: station_flags::VALID,
                ..Default::default()
            });
        }
        for k in 0..300u64 {
            let t = k as f64 * 0.01;
            let r = scene.tilt_sample(k, t).reading;
            tilts.push(TiltSample {
                sequence: k,
                time_ns: ns(t),
                receive_time_ns: ns(t + 0.005),
                eta_rad: r.eta_rad,
                theta_rad: r.theta_rad,
                flags: tilt_flags::VALID,
                ..Default::default()
            });
            let o = observe_with(
                &scene.truth(t + 0.003).pose,
                &cal,
                tspose_model::ModelChecks::ANALYSIS,
            )
            .unwrap();
            spots.push(SpotCentroid {
                sequence: k,
                frame_sequence: k,
                time_ns: ns(t + 0.003),
                u_px: o.spot.u_px,
                v_px: o.spot.v_px,
                flags: spot_flags::VALID,
                ..Default::default()
            });
        }
        // Deliver each tilt and station `lag` ns after its receive time, before the frames
        // that arrive by then.
        let run = |tilt_lag: u64, station_lag: u64| {
            let mut e = estimator();
            let mut out = Vec::new();
            let (mut si, mut ti) = (0, 0);
            for spot in &spots {
                let by = spot.time_ns + 2_000_000;
                while ti < tilts.len() && tilts[ti].receive_time_ns + tilt_lag <= by {
                    e.push_tilt(&tilts[ti]);
                    ti += 1;
                }
                // Only the first half of the stations is held back.
                let lag = |s: &StationObservation| if s.sequence < 30 { station_lag } else { 0 };
                while si < stations.len() && stations[si].receive_time_ns + lag(&stations[si]) <= by {
                    e.push_station(&stations[si]);
                    si += 1;
                }
                e.push_spot(spot, by);
                while let Some(p) = e.pop_ready(by) {
                    out.push(p);
                }
            }
            out
        };
        let bits = |p: &Pose| {
            (
                p.flags,
                p.position_m.map(f64::to_bits),
                p.covariance.map(f64::to_bits),
            )
        };
        // Early or just in time (before the frame whose instant releases them): the same.
        let (a, b) = (run(0, 0), run(1_900_000, 1_900_000));
        assert_eq!(a.len(), b.len());
        assert!(a.iter().zip(&b).all(|(x, y)| bits(x) == bits(y)));
        let valid = a.iter().filter(|p| p.flags & pose_flags::VALID != 0).count();
        assert!(valid > 250, "{valid} valid poses");
        // Stations 30 ms later than that: the frames before they are in lack them; every
        // pose after the last one is in equals the early run's.
        let c = run(0, 30_000_000);
        let differing = a.iter().zip(&c).filter(|(x, y)| bits(x) != bits(y)).count();
        let in_by = stations[29].receive_time_ns + 30_000_000;
        let after: Vec<_> = a.iter().zip(&c).filter(|(x, _)| x.time_ns > in_by).collect();
        assert!(differing > 0 && after.len() > 100);
        assert!(
            after.iter().all(|(x, y)| bits(x) == bits(y)),
            "poses after the late stations are in differ"
        );
    }

    /// 4 s of the demo scene fed at once (no latency), the station's distance and the spot's u
    /// altered per sample by `station_m` and `spot_px`: the estimator and its poses.
    fn drive_demo(
        station_m: impl Fn(u64) -> f64,
        spot_px: impl Fn(u64) -> f64,
    ) -> (Estimator, Vec<Pose>, Scene) {
        drive_demo_messages(|m| match m {
            Received::Station(s) => s.slope_distance_m += station_m(s.sequence),
            Received::Spot(s) => s.u_px += spot_px(s.frame_sequence),
            Received::Tilt(_) => {}
        })
    }

    /// The demo scene's messages, each altered by `alter`, through the estimator.
    fn drive_demo_messages(mut alter: impl FnMut(&mut Received)) -> (Estimator, Vec<Pose>, Scene) {
        let scene = Scene::from_toml_str(&launch_scene("demo"), "t", Path::new(".")).unwrap();
        let timing = StreamTiming {
            station_latency_s: 0.0,
            tilt_latency_s: 0.0,
            spot_noise_px: 0.0,
            ..StreamTiming::default()
        };
        let mut e = estimator();
        let mut poses = Vec::new();
        for (at, mut m) in received_messages(&scene, &Calibration::paper(), 4.0, timing) {
            alter(&mut m);
            match m {
                Received::Station(s) => e.push_station(&s),
                Received::Tilt(t) => e.push_tilt(&t),
                Received::Spot(s) => e.push_spot(&s, at),
            }
            while let Some(p) = e.pop_ready(at) {
                poses.push(p);
            }
        }
        (e, poses, scene)
    }

    #[test]
    fn a_track_the_station_contradicts_gives_no_valid_pose() {
        // The prism is still; from 2 s on the station reports it 1 m further: the estimator
        // never publishes a valid pose 1 m off what the station says.
        let (e, poses, scene) = drive_demo(|k| if k >= 40 { 1.0 } else { 0.0 }, |_| 0.0);
        let d0 = scene.station_sample(0, 0.0).measurement.slope_distance_m;
        for p in &poses[200..] {
            if p.flags & pose_flags::VALID != 0 {
                let d = (p.position_m[0].powi(2) + p.position_m[1].powi(2) + p.position_m[2].powi(2)).sqrt();
                assert!(
                    (d - (d0 + 1.0)).abs() < 0.05,
                    "frame {}: a valid pose at {d} m",
                    p.frame_sequence
                );
            }
        }
        assert!(e.resets >= 1);
        assert!(
            poses[390].flags & pose_flags::VALID != 0,
            "the restarted track gives poses again"
        );
        // A restarted track rests on its start's assumptions until the station has been fused
        // 5 times (0.25 s): its poses say so, not only the first (dynamic-fast's end stop: a
        // restart's poses 114 mm off, σ 0.5 mm, unflagged).
        let valid = |p: &&Pose| p.flags & pose_flags::VALID != 0;
        let lost = poses[200..]
            .iter()
            .position(|p| !valid(&p))
            .expect("no pose while lost")
            + 200;
        let back: Vec<&Pose> = poses[lost..].iter().filter(valid).take(20).collect();
        for p in &back {
            assert_ne!(
                p.flags & pose_flags::ESTIMATOR_RESET,
                0,
                "frame {}: flags {:#x}",
                p.frame_sequence,
                p.flags
            );
        }
    }

    #[test]
    fn poses_after_a_gated_station_are_flagged_until_one_is_fused() {
        // Station 40 (t = 2.0 s) is 5 cm off and gated: every pose until station 41 (2.05 s)
        // is fused rests on a track its newest station contradicts.
        let (e, poses, _) = drive_demo(|k| if k == 40 { 0.05 } else { 0.0 }, |_| 0.0);
        let secs = |t: u64| (t - host_ns(0.0)) as f64 * 1e-9;
        let between: Vec<_> = poses
            .iter()
            .filter(|p| (2.0..2.05).contains(&secs(p.time_ns)))
            .collect();
        assert!(between.len() >= 3, "{} poses", between.len());
        for p in between {
            assert_ne!(
                p.flags & pose_flags::MEASUREMENT_GATED,
                0,
                "{:.3} s: {:#x}",
                secs(p.time_ns),
                p.flags
            );
        }
        assert!(
            poses
                .iter()
                .filter(|p| (2.2..2.5).contains(&secs(p.time_ns)))
                .all(|p| p.flags & pose_flags::MEASUREMENT_GATED == 0)
        );
        assert_eq!(e.resets, 0);
    }

    #[test]
    fn an_outlier_spot_is_gated_and_flagged_not_fused() {
        let (e, poses, scene) = drive_demo(|_| 0.0, |k| if k == 300 { 5.0 } else { 0.0 });
        let p = poses.iter().find(|p| p.frame_sequence == 300).unwrap();
        assert_ne!(p.flags & pose_flags::MEASUREMENT_GATED, 0, "{:#x}", p.flags);
        let truth = scene.truth(3.003).pose;
        assert!(
            (p.yaw_rad - truth.yaw_rad).abs() < 5.0 * p.sigma[5],
            "the outlier was not fused"
        );
        let later = poses.iter().find(|p| p.frame_sequence == 310).unwrap();
        assert_eq!(later.flags & pose_flags::MEASUREMENT_GATED, 0);
        assert_eq!(e.resets, 0);
    }

    #[test]
    fn unusable_and_unsettled_samples_flag_the_poses_until_the_sensor_recovers() {
        // Station times re-locking 1.0–1.2 s, the frames' 1.5–1.7 s, the tilt out of range
        // 2.0–2.5 s, the station's lock lost 3.0–3.3 s.
        let secs = |t: u64| (t - host_ns(0.0)) as f64 * 1e-9;
        let (_, poses, _) = drive_demo_messages(|m| match m {
            Received::Station(s) if (1.0..1.2).contains(&secs(s.time_ns)) => {
                s.flags |= station_flags::CLOCK_RELOCKED;
            }
            Received::Tilt(t) if (2.0..2.5).contains(&secs(t.time_ns)) => {
                t.flags = tilt_flags::OUT_OF_RANGE;
            }
            Received::Station(s) if (3.0..3.3).contains(&secs(s.time_ns)) => {
                s.flags = station_flags::LOCK_LOST;
            }
            Received::Spot(s) if (1.5..1.7).contains(&secs(s.time_ns)) => {
                s.flags |= spot_flags::CLOCK_RELOCKED;
            }
            _ => {}
        });
        let flags_in = |from: f64, to: f64| {
            let f: Vec<u32> = poses
                .iter()
                .filter(|p| (from..to).contains(&secs(p.time_ns)))
                .map(|p| p.flags)
                .collect();
            assert!(f.len() > 10, "{from}…{to} s: {} poses", f.len());
            f
        };
        let every = |from, to, flag: u32| flags_in(from, to).iter().all(|f| f & flag != 0);
        let none = |from, to, flag: u32| flags_in(from, to).iter().all(|f| f & flag == 0);
        assert!(every(1.01, 1.19, pose_flags::CLOCK_UNSETTLED));
        // A re-lock after the mapping had settled (a clock step): those times can be 300 ms
        // off, so the samples are not fused, and the station counts as missing.
        assert!(every(1.01, 1.19, pose_flags::MISSING_STATION));
        assert!(none(1.3, 1.49, pose_flags::CLOCK_UNSETTLED));
        // The camera's mapping re-locking (1.5–1.7 s): the pose's own time is not trusted.
        assert!(every(1.5, 1.69, pose_flags::CLOCK_UNSETTLED));
        assert!(none(1.75, 1.99, pose_flags::CLOCK_UNSETTLED));
        assert!(every(2.01, 2.49, pose_flags::MISSING_TILT));
        assert!(none(2.6, 2.9, pose_flags::MISSING_TILT));
        assert!(every(3.01, 3.29, pose_flags::MISSING_STATION));
        assert!(none(3.4, 3.9, pose_flags::MISSING_STATION));
        assert!(none(3.4, 3.9, pose_flags::QUALITY_MASK), "the pose recovers");
    }

    #[test]
    fn a_tilt_flickering_out_of_range_flags_every_pose_between() {
        // A saturating inclinometer (dynamic-fast's end stop) is in range now and then: the
        // samples between say nothing of the acceleration, and the poses 76 mm off, σ 0.4 mm,
        // went out unflagged between two rejected samples.
        let secs = |t: u64| (t - host_ns(0.0)) as f64 * 1e-9;
        let (_, poses, _) = drive_demo_messages(|m| {
            if let Received::Tilt(t) = m
                && (2.0..2.5).contains(&secs(t.time_ns))
                && t.sequence % 3 != 0
            {
                t.flags = tilt_flags::OUT_OF_RANGE;
            }
        });
        let between: Vec<&Pose> = poses
            .iter()
            .filter(|p| (2.01..2.49).contains(&secs(p.time_ns)))
            .collect();
        assert!(between.len() > 40);
        for p in between {
            assert_ne!(p.flags & pose_flags::MISSING_TILT, 0, "{} s", secs(p.time_ns));
        }
    }
}
