//! The total station and the inclinometer: samples on a fixed schedule with noise drawn
//! from a per-sample random stream (so a restarted service produces the same samples).

use crate::scene::Scene;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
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
    let f = truth.acceleration_m_s2 + tspose_model::nalgebra::Vector3::new(0.0, 0.0, GRAVITY_M_S2);
    let up = f.normalize();
    let r = truth.pose.rotation();
    let x = r.column(0).dot(&up);
    let y = r.column(1).dot(&up);
    TiltReading {
        eta_rad: (-x).clamp(-1.0, 1.0).asin(),
        theta_rad: y.clamp(-1.0, 1.0).asin(),
    }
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
    /// The inclinometer's reading at scene time `t_s` (sample `k`). It senses specific force
    /// (gravity minus the trajectory's acceleration), not tilt, through its filter (the reading
    /// shows the state `filter_delay_ms` earlier), plus Gaussian noise on each axis.
    pub fn tilt_sample(&self, k: u64, t_s: f64) -> SimTiltSample {
        let truth = self.truth(t_s - self.inclinometer.filter_delay_ms * 1e-3);
        let ideal = sensed_tilt(&truth);
        let mut rng = sample_rng(self.seed, STREAM_INCLINOMETER, k);
        let n = normal(self.inclinometer.tilt_sigma_deg.to_radians());
        let reading = TiltReading {
            eta_rad: ideal.eta_rad + n.sample(&mut rng),
            theta_rad: ideal.theta_rad + n.sample(&mut rng),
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
