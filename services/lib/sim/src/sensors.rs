//! The total station and the inclinometer: samples on a fixed schedule with noise drawn
//! from a per-sample random stream (so a restarted service produces the same samples).

use crate::scene::Scene;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use tspose_model::nalgebra::{Matrix3, Rotation3, Vector3};
use tspose_model::{StationMeasurement, TiltReading};

/// Random stream of sample `k` of `stream` (1 camera, 2 inclinometer, 3 station, 4 render tiles).
pub fn sample_rng(seed: u64, stream: u64, k: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    rng.set_stream(k);
    rng
}

pub const STREAM_CAMERA: u64 = 1;
pub const STREAM_INCLINOMETER: u64 = 2;
pub const STREAM_STATION: u64 = 3;
pub const STREAM_TILES: u64 = 4;
/// The scene's calibration error (one draw per seed).
pub const STREAM_CALIBRATION: u64 = 5;
/// Transport jitter of each device: stream `STREAM_TRANSPORT + device stream`.
pub const STREAM_TRANSPORT: u64 = 16;

/// Standard gravity (m/s²).
pub const GRAVITY_M_S2: f64 = 9.80665;

/// Samples at `epoch + k·period`, each available `latency` later.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Schedule {
    pub epoch_ns: u64,
    pub period_ns: u64,
    pub latency_ns: u64,
}

impl Schedule {
    pub fn new(epoch_ns: u64, rate_hz: f64, latency_s: f64) -> Self {
        Self {
            epoch_ns,
            period_ns: ((1e9 / rate_hz).round() as u64).max(1),
            latency_ns: (latency_s * 1e9).max(0.0).round() as u64,
        }
    }
    /// Measurement time of sample k.
    pub fn time_ns(&self, k: u64) -> u64 {
        self.epoch_ns + k * self.period_ns
    }
    /// When sample k reaches the host.
    pub fn due_ns(&self, k: u64) -> u64 {
        self.time_ns(k) + self.latency_ns
    }
    /// The first sample not yet due at `now_ns`.
    pub fn next_after(&self, now_ns: u64) -> u64 {
        let first_due = self.epoch_ns + self.latency_ns;
        if now_ns < first_due {
            0
        } else {
            (now_ns - first_due) / self.period_ns + 1
        }
    }
    pub fn scene_time_s(&self, k: u64) -> f64 {
        (k * self.period_ns) as f64 * 1e-9
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimTiltSample {
    pub k: u64,
    pub reading: TiltReading,
    pub out_of_range: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimStationSample {
    pub k: u64,
    pub measurement: StationMeasurement,
}

/// What an ideal inclinometer reads: the axes' inclinations to the plane normal to the
/// specific force `f = a + g·ẑ` (η: depression of +X_S, θ: elevation of +Y_S). At rest this is
/// the forward form of eq 6.
pub fn sensed_tilt(truth: &crate::TruthState) -> TiltReading {
    let f_t = truth.acceleration_m_s2 + Vector3::new(0.0, 0.0, GRAVITY_M_S2);
    tilt_of_force_s(&(truth.pose.rotation().transpose() * f_t))
}

/// The inclinometer's reading of the specific force `f_s` (frame S).
pub fn tilt_of_force_s(f_s: &Vector3<f64>) -> TiltReading {
    let up = f_s.normalize();
    TiltReading {
        eta_rad: (-up.x).clamp(-1.0, 1.0).asin(),
        theta_rad: up.y.clamp(-1.0, 1.0).asin(),
    }
}

/// Acceleration of a point at `r_t` (frame T) from the prism of a body turning at `omega` with
/// angular acceleration `alpha` (rad/s, rad/s², in T), relative to the prism: `α × r + ω × (ω × r)`.
pub fn lever_arm_acceleration(
    omega: &Vector3<f64>,
    alpha: &Vector3<f64>,
    r_t: &Vector3<f64>,
) -> Vector3<f64> {
    alpha.cross(r_t) + omega.cross(&omega.cross(r_t))
}

/// Step of the central differences of the true orientation, s.
const ANGULAR_STEP_S: f64 = 1e-3;
/// The low-pass convolution: kernel truncated after this many time constants.
const LOW_PASS_TIME_CONSTANTS: f64 = 8.0;
/// The low-pass convolution's quadrature step: at most this, and at most τ/10.
const LOW_PASS_MAX_STEP_S: f64 = 1e-3;

/// `∫ f(t − s) e^{−s/τ}/τ ds` over the past `LOW_PASS_TIME_CONSTANTS`·τ (each bin's kernel weight
/// integrated exactly, `f` at the bin's centre, weights normalised so that a constant passes
/// unchanged): a first-order low-pass of `f` at `t_s`, a pure function of `t_s`.
pub fn low_pass(f: impl Fn(f64) -> Vector3<f64>, t_s: f64, tau_s: f64) -> Vector3<f64> {
    if !(tau_s > 0.0) {
        return f(t_s);
    }
    let step = (tau_s / 10.0).min(LOW_PASS_MAX_STEP_S);
    let n = (LOW_PASS_TIME_CONSTANTS * tau_s / step).ceil() as usize;
    let decay = (-step / tau_s).exp();
    let (mut sum, mut weights, mut w) = (Vector3::zeros(), 0.0, 1.0 - decay);
    for i in 0..n {
        sum += f(t_s - (i as f64 + 0.5) * step) * w;
        weights += w;
        w *= decay;
    }
    sum / weights
}

impl crate::scene::TransportSim {
    /// The delay of message `k` on this link: wire time plus uniform jitter.
    pub fn delay_ns(&self, seed: u64, stream: u64, k: u64) -> u64 {
        let jitter = if self.jitter_ms > 0.0 {
            use rand::Rng;
            sample_rng(seed, STREAM_TRANSPORT + stream, k).random_range(0.0..self.jitter_ms * 1e-3)
        } else {
            0.0
        };
        ((self.wire_s() + jitter) * 1e9).round() as u64
    }
}

fn normal(sigma: f64) -> Normal<f64> {
    Normal::new(0.0, sigma.abs()).unwrap_or_else(|_| unreachable!("σ is finite"))
}

impl Scene {
    /// The body's angular velocity and acceleration in T (rad/s, rad/s²) at `t_s`, from central
    /// differences of the true orientation: `[ω]× = Ṙ·Rᵀ`.
    pub fn angular_motion(&self, t_s: f64) -> (Vector3<f64>, Vector3<f64>) {
        let h = ANGULAR_STEP_S;
        let r = |k: f64| self.truth(t_s + k * h).pose.rotation();
        let rate = |later: Matrix3<f64>, earlier: Matrix3<f64>| {
            Rotation3::from_matrix_unchecked(later * earlier.transpose()).scaled_axis() / (2.0 * h)
        };
        let (r_m2, r_m1, r_0, r_p1, r_p2) = (r(-2.0), r(-1.0), r(0.0), r(1.0), r(2.0));
        let omega = rate(r_p1, r_m1);
        let alpha = (rate(r_p2, r_0) - rate(r_0, r_m2)) / (2.0 * h);
        (omega, alpha)
    }

    /// The specific force at the inclinometer at `t_s`, in S, unfiltered: the prism's
    /// acceleration plus the lever arm's `α × r + ω × (ω × r)` (r = R_TS·lever_arm) plus g·ẑ.
    pub fn specific_force_s(&self, t_s: f64) -> Vector3<f64> {
        let truth = self.truth(t_s);
        let r_ts = truth.pose.rotation();
        let mut a_t = truth.acceleration_m_s2;
        let lever_s = Vector3::from(self.inclinometer.lever_arm_m);
        if lever_s != Vector3::zeros() {
            let (omega, alpha) = self.angular_motion(t_s);
            a_t += lever_arm_acceleration(&omega, &alpha, &(r_ts * lever_s));
        }
        r_ts.transpose() * (a_t + Vector3::new(0.0, 0.0, GRAVITY_M_S2))
    }

    /// What the inclinometer's filter passes at `t_s`: the specific force in S through the
    /// first-order low-pass of `bandwidth_hz` (τ = 1/(2π·bandwidth)), if any.
    pub fn filtered_force_s(&self, t_s: f64) -> Vector3<f64> {
        let bw = self.inclinometer.bandwidth_hz;
        if bw > 0.0 {
            low_pass(
                |t| self.specific_force_s(t),
                t_s,
                1.0 / (std::f64::consts::TAU * bw),
            )
        } else {
            self.specific_force_s(t_s)
        }
    }

    /// The inclinometer's reading at scene time `t_s` (sample `k`). It senses specific force
    /// (gravity minus the acceleration of its own point), not tilt, through its filter (the
    /// low-pass of `bandwidth_hz`, and the reading shows the state `filter_delay_ms` earlier),
    /// plus the scene's zero-offset error and Gaussian noise on each axis.
    pub fn tilt_sample(&self, k: u64, t_s: f64) -> SimTiltSample {
        let ideal = tilt_of_force_s(&self.filtered_force_s(t_s - self.inclinometer.filter_delay_ms * 1e-3));
        let [zero_eta_deg, zero_theta_deg] = self.calibration_offsets().inclinometer_zero_deg;
        let mut rng = sample_rng(self.seed, STREAM_INCLINOMETER, k);
        let n = normal(self.inclinometer.tilt_sigma_deg.to_radians());
        let reading = TiltReading {
            eta_rad: ideal.eta_rad + zero_eta_deg.to_radians() + n.sample(&mut rng),
            theta_rad: ideal.theta_rad + zero_theta_deg.to_radians() + n.sample(&mut rng),
        };
        let range = self.inclinometer.range_deg.to_radians();
        SimTiltSample {
            k,
            reading,
            out_of_range: reading.eta_rad.abs() > range || reading.theta_rad.abs() > range,
        }
    }

    /// The station's polar measurement at scene time `t_s` (sample `k`): angle noise on Hz and
    /// V, distance noise a + b·d.
    pub fn station_sample(&self, k: u64, t_s: f64) -> SimStationSample {
        let truth = self.truth(t_s);
        let m = StationMeasurement::from_position_m(&truth.pose.position_m);
        let mut rng = sample_rng(self.seed, STREAM_STATION, k);
        let angle = normal((self.station.station_angle_arcsec / 3600.0).to_radians());
        let dist =
            normal(self.station.distance_mm * 1e-3 + self.station.distance_ppm * 1e-6 * m.slope_distance_m);
        SimStationSample {
            k,
            measurement: StationMeasurement {
                hz_rad: (m.hz_rad + angle.sample(&mut rng)).rem_euclid(std::f64::consts::TAU),
                zenith_rad: m.zenith_rad + angle.sample(&mut rng),
                slope_distance_m: m.slope_distance_m + dist.sample(&mut rng),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn scene() -> Scene {
        Scene::from_toml_str(
            "[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n",
            "t",
            Path::new("."),
        )
        .unwrap()
    }

    #[test]
    fn schedule_indices() {
        let s = Schedule::new(1_000, 100.0, 0.005);
        assert_eq!(s.period_ns, 10_000_000);
        assert_eq!(s.next_after(0), 0);
        assert_eq!(s.next_after(1_000 + 5_000_000 - 1), 0);
        assert_eq!(Schedule::new(0, 10.0, 0.02).next_after(0), 0);
        assert_eq!(s.next_after(1_000 + 5_000_000), 1);
        assert_eq!(s.next_after(1_000 + 5_000_000 + 10_000_000 - 1), 1);
        assert_eq!(s.next_after(1_000 + 5_000_000 + 10_000_000), 2);
    }

    #[test]
    fn at_rest_the_inclinometer_reads_eq_6() {
        let mut s = scene();
        s.oscillation.pitch.offset_deg = 5.0;
        s.oscillation.roll.offset_deg = -3.0;
        let t = s.truth(0.0);
        let r = sensed_tilt(&t);
        let e = tspose_model::tilt_from_pitch_roll(t.pose.pitch_rad, t.pose.roll_rad);
        assert!((r.eta_rad - e.eta_rad).abs() < 1e-15 && (r.theta_rad - e.theta_rad).abs() < 1e-15);
    }

    #[test]
    fn acceleration_tilts_the_reading() {
        // Accelerating along +X at a: the sensed "up" leans back, X reads a depression of
        // −atan(a/g) (the nose seems to rise).
        let s = Scene::from_toml_str(
            "[trajectory]\nkind = \"circle\"\ncenter_m = [0.0, 0.0, 0.0]\nradius_m = 30.0\nspeed_m_s = 3.0\n",
            "t",
            Path::new("."),
        )
        .unwrap();
        let t = s.truth(0.0); // at (30, 0): centripetal 0.3 m/s² towards −X, sensor facing +X
        let r = sensed_tilt(&t);
        assert!(
            (r.eta_rad - (0.3f64 / GRAVITY_M_S2).atan()).abs() < 1e-9,
            "{}",
            r.eta_rad.to_degrees()
        );
        assert!(r.theta_rad.abs() < 1e-12);
    }

    fn circle_about_the_station(lever_arm_m: [f64; 3]) -> Scene {
        let mut s = Scene::from_toml_str(
            "[trajectory]\nkind = \"circle\"\ncenter_m = [0.0, 0.0, 0.0]\nradius_m = 30.0\nspeed_m_s = 3.0\n",
            "t",
            Path::new("."),
        )
        .unwrap();
        s.inclinometer.lever_arm_m = lever_arm_m;
        s
    }

    #[test]
    fn a_lever_arm_on_a_turning_body_adds_the_centripetal_term() {
        // Facing the station while circling it: the body turns at ω = v/R = 0.1 rad/s about Z.
        let s = circle_about_the_station([0.5, 0.0, 0.0]);
        let t = 0.0;
        let (omega, alpha) = s.angular_motion(t);
        assert!((omega - Vector3::new(0.0, 0.0, 0.1)).norm() < 1e-9, "{omega}");
        assert!(alpha.norm() < 1e-6, "{alpha}");
        // X_S points away from the station: the inclinometer circles at 30.5 m.
        let f = s.specific_force_s(t);
        let plain = circle_about_the_station([0.0; 3]).specific_force_s(t);
        assert!((f.x - plain.x - (-0.01 * 0.5)).abs() < 1e-9, "{f} {plain}");
        assert!((f.y - plain.y).abs() < 1e-9 && (f.z - plain.z).abs() < 1e-9);
        let r = s.tilt_sample(0, t).reading;
        let noise = 4.0 * 0.005f64.to_radians();
        assert!(
            (r.eta_rad - (0.01f64 * 30.5 / GRAVITY_M_S2).atan()).abs() < noise,
            "{}",
            r.eta_rad
        );
    }

    #[test]
    fn angular_acceleration_of_a_yaw_oscillation() {
        let mut s = scene();
        s.oscillation.yaw.amplitude_deg = 2.0;
        s.oscillation.yaw.frequency_hz = 5.0;
        let (a, w) = (2.0f64.to_radians(), std::f64::consts::TAU * 5.0);
        for t in [0.01, 0.033, 0.07] {
            let (omega, alpha) = s.angular_motion(t);
            assert!((omega.z - a * w * (w * t).cos()).abs() < 1e-3 * a * w, "{omega}");
            assert!(
                (alpha.z + a * w * w * (w * t).sin()).abs() < 1e-3 * a * w * w,
                "{alpha}"
            );
            assert!(omega.xy().norm() < 1e-12 && alpha.xy().norm() < 1e-6);
        }
        // r = 5 cm along −Z_S (below the prism): α × r vanishes, ω × (ω × r) too.
        s.inclinometer.lever_arm_m = [0.0, 0.0, -0.05];
        let f = s.specific_force_s(0.033);
        assert!((f - Vector3::new(0.0, 0.0, GRAVITY_M_S2)).norm() < 1e-9, "{f}");
        // Along +Y_S: the tangential α × r shows on Y.
        s.inclinometer.lever_arm_m = [0.0, 0.05, 0.0];
        let t = 0.033;
        let (omega, alpha) = s.angular_motion(t);
        let f = s.specific_force_s(t);
        assert!((f.x - (-alpha.z * 0.05)).abs() < 1e-6, "{f}");
        assert!((f.y - (-omega.z * omega.z * 0.05)).abs() < 1e-6, "{f}");
    }

    #[test]
    fn low_pass_of_a_step_reaches_63_percent_after_one_time_constant() {
        let tau = 1.0 / (std::f64::consts::TAU * 20.0);
        let step = |t: f64| Vector3::new(if t >= 0.0 { 1.0 } else { 0.0 }, 2.0, 0.0);
        let at = |t: f64| low_pass(step, t, tau);
        assert!(at(0.0).x.abs() < 1e-12 && (at(0.0).y - 2.0).abs() < 1e-12);
        assert!(
            (at(tau).x - (1.0 - (-1.0f64).exp())).abs() < 2e-3,
            "{}",
            at(tau).x
        );
        assert!((at(3.0 * tau).x - (1.0 - (-3.0f64).exp())).abs() < 2e-3);
        assert!((at(20.0 * tau).x - 1.0).abs() < 1e-12);
        assert_eq!(low_pass(step, tau, 0.0), step(tau));
    }

    #[test]
    fn the_inclinometer_filter_lags_the_onset_of_braking() {
        let mut s = Scene::from_toml_str(
            "[trajectory]\nkind = \"braking\"\nstart_m = [12.0, 0.0, 0.3]\nvelocity_m_s = [2.0, 0.0, 0.0]\nbrake_at_s = 1.0\ndeceleration_m_s2 = 0.5\n",
            "t",
            Path::new("."),
        )
        .unwrap();
        s.inclinometer.bandwidth_hz = 20.0;
        let tau = 1.0 / (std::f64::consts::TAU * 20.0);
        // Decelerating along +X_S (facing away from the station): f_x = −0.5 m/s² in full.
        let fx = |t: f64| s.filtered_force_s(t).x;
        assert!(fx(1.0).abs() < 1e-9);
        assert!((fx(1.0 + tau) / -0.5 - 0.632).abs() < 3e-3, "{}", fx(1.0 + tau));
        assert!((fx(1.5) + 0.5).abs() < 1e-6);
        assert_eq!(
            s.tilt_sample(7, 1.01),
            s.tilt_sample(7, 1.01),
            "a pure function of (seed, k)"
        );
    }

    #[test]
    fn calibration_error_is_fixed_plus_a_per_seed_draw() {
        let mut s = scene();
        s.calibration_error.camera_to_sensor_deg = [0.1, 0.0, -0.2];
        s.calibration_error.inclinometer_zero_deg = [0.01, -0.02];
        let o = s.calibration_offsets();
        assert_eq!(o.camera_to_sensor_deg, [0.1, 0.0, -0.2]);
        assert_eq!(o.inclinometer_zero_deg, [0.01, -0.02]);
        let m = s.true_calibration().unwrap();
        let paper = tspose_model::CameraMount::paper();
        assert!((m.mount().theta_x_deg - (paper.theta_x_deg + 0.1)).abs() < 1e-12);
        assert!((m.mount().theta_z_deg - (paper.theta_z_deg - 0.2)).abs() < 1e-12);
        let r = s.tilt_sample(3, 0.0).reading;
        s.calibration_error = Default::default();
        let r0 = s.tilt_sample(3, 0.0).reading;
        assert!((r.eta_rad - r0.eta_rad - 0.01f64.to_radians()).abs() < 1e-15);
        assert!((r.theta_rad - r0.theta_rad + 0.02f64.to_radians()).abs() < 1e-15);
        // The random part: σ per angle over seeds, the same for one seed.
        s.calibration_error.camera_to_sensor_sigma_deg = 0.02;
        s.calibration_error.inclinometer_zero_sigma_deg = 0.01;
        let n = 4000;
        let (mut m2, mut z2) = (0.0, 0.0);
        for seed in 0..n {
            s.seed = seed;
            let o = s.calibration_offsets();
            assert_eq!(o, s.calibration_offsets());
            m2 += o.camera_to_sensor_deg.iter().map(|x| x * x).sum::<f64>() / 3.0;
            z2 += o.inclinometer_zero_deg.iter().map(|x| x * x).sum::<f64>() / 2.0;
        }
        let (sm, sz) = ((m2 / n as f64).sqrt(), (z2 / n as f64).sqrt());
        assert!(
            (sm / 0.02 - 1.0).abs() < 0.04 && (sz / 0.01 - 1.0).abs() < 0.04,
            "{sm} {sz}"
        );
        assert_ne!(s.calibration_offsets(), {
            s.seed += 1;
            s.calibration_offsets()
        });
    }

    #[test]
    fn transport_delay() {
        let t = crate::scene::TransportSim {
            bytes: 70,
            baud: 115200.0,
            jitter_ms: 5.0,
        };
        let d: Vec<u64> = (0..1000).map(|k| t.delay_ns(1, 3, k)).collect();
        let wire = 70.0 * 10.0 / 115200.0 * 1e9;
        assert!(
            d.iter()
                .all(|&x| x as f64 >= wire - 1.0 && (x as f64) < wire + 5e6)
        );
        assert_eq!(t.delay_ns(1, 3, 7), d[7]);
    }

    #[test]
    fn samples_are_deterministic_and_noisy_as_configured() {
        let s = scene();
        assert_eq!(s.tilt_sample(5, 0.05), s.tilt_sample(5, 0.05));
        let n = 20_000;
        let eta: Vec<f64> = (0..n).map(|k| s.tilt_sample(k, 0.0).reading.eta_rad).collect();
        let sd = (eta.iter().map(|e| e * e).sum::<f64>() / n as f64)
            .sqrt()
            .to_degrees();
        assert!((sd / 0.005 - 1.0).abs() < 0.03, "{sd}");
        let d: Vec<f64> = (0..n)
            .map(|k| s.station_sample(k, 0.0).measurement.slope_distance_m - 20.0)
            .collect();
        let sd = (d.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
        assert!((sd / 1.03e-3 - 1.0).abs() < 0.03, "{sd}");
    }
}
