//! The scene's measurements as messages in the order a host receives them, at exact times:
//! the station at its rate received `station_latency_s` late, the inclinometer at its rate
//! (its time one low-pass group delay back, as the inclinometer service stamps it), and
//! frames at 100 fps whose spot is the model's projection plus Gaussian noise. For driving the
//! estimator without processes (its tests, its benchmark).

use crate::scene::Scene;
use crate::sensors::sample_rng;
use rand_distr::{Distribution, Normal};
use tspose_ipc_types::{SpotCentroid, StationObservation, TiltSample, spot_flags, station_flags, tilt_flags};
use tspose_model::{Calibration, ModelChecks, observe_with};

/// One received message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Received {
    Station(StationObservation),
    Tilt(TiltSample),
    Spot(SpotCentroid),
}

impl Received {
    /// The message's measurement time (host clock).
    pub fn time_ns(&self) -> u64 {
        match self {
            Self::Station(s) => s.time_ns,
            Self::Tilt(t) => t.time_ns,
            Self::Spot(s) => s.time_ns,
        }
    }
}

/// Latencies and noise of [`received_messages`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamTiming {
    pub station_latency_s: f64,
    pub tilt_latency_s: f64,
    /// Frame time after the tilt sample of the same index, and its reception after that.
    pub frame_offset_s: f64,
    pub frame_latency_s: f64,
    pub spot_noise_px: f64,
    /// The station's stamped times off its measurement times by this (a clock mapping's
    /// residual offset) plus a Gaussian scatter of this σ per sample.
    pub station_time_error_s: f64,
    pub station_time_jitter_s: f64,
    /// The σ the station samples say their times have (`time_sigma_ns`, as a clock mapping
    /// judges it; 0 unknown).
    pub station_time_sigma_s: f64,
    /// (scene time s, δt s): from the first station sample at or after that time on, the
    /// stamped times are δt later (a clock mapping that found a lower delay), and that sample
    /// says so in its `time_shift_ns`.
    pub station_time_step: Option<(f64, f64)>,
    /// Messages measured before this scene time are left out: the estimator starts on a
    /// scene already moving, as a pipeline started late does.
    pub start_s: f64,
}

impl Default for StreamTiming {
    fn default() -> Self {
        Self {
            station_latency_s: 0.036,
            tilt_latency_s: 0.005,
            frame_offset_s: 0.003,
            frame_latency_s: 0.003,
            spot_noise_px: 0.05,
            station_time_error_s: 0.0,
            station_time_jitter_s: 0.0,
            station_time_sigma_s: 0.0,
            station_time_step: None,
            start_s: 0.0,
        }
    }
}

/// Host time of scene time `t_s` (the scene starts at 1 s of host time).
pub fn host_ns(t_s: f64) -> u64 {
    1_000_000_000 + (t_s * 1e9).round() as u64
}

/// `seconds` of the scene's messages as (host receive time ns, message), in receive order;
/// spots of beams the camera does not see, or of frames occluded or dropped, are left out.
pub fn received_messages(
    scene: &Scene,
    cal: &Calibration,
    seconds: f64,
    timing: StreamTiming,
) -> Vec<(u64, Received)> {
    let mut msgs = Vec::new();
    let jitter = |k: u64| -> f64 {
        let mut rng = sample_rng(scene.seed, 98, k);
        rand_distr::StandardNormal.sample(&mut rng)
    };
    let station_period = 1.0 / scene.station.rate_hz;
    let mut stepped = false;
    for k in 0..(seconds / station_period) as u64 {
        let t = k as f64 * station_period;
        let m = scene.station_sample(k, t).measurement;
        let rx = host_ns(t + timing.station_latency_s);
        let (step_s, time_shift_ns) = match timing.station_time_step {
            Some((at_s, step_s)) if t >= at_s => {
                let first = !std::mem::replace(&mut stepped, true);
                (step_s, if first { (step_s * 1e9).round() as i32 } else { 0 })
            }
            _ => (0.0, 0),
        };
        msgs.push((
            rx,
            Received::Station(StationObservation {
                sequence: k,
                time_ns: host_ns(
                    t + timing.station_time_error_s + step_s + timing.station_time_jitter_s * jitter(k),
                ),
                time_shift_ns,
                time_sigma_ns: (timing.station_time_sigma_s * 1e9).round() as u32,
                receive_time_ns: rx,
                hz_rad: m.hz_rad,
                zenith_rad: m.zenith_rad,
                slope_distance_m: m.slope_distance_m,
                flags: station_flags::VALID,
                ..Default::default()
            }),
        ));
    }
    let tilt_period = 1.0 / scene.inclinometer.rate_hz;
    let bandwidth = scene.inclinometer.bandwidth_hz;
    let group_delay_s = if bandwidth > 0.0 {
        1.0 / (std::f64::consts::TAU * bandwidth)
    } else {
        0.0
    };
    for k in 0..(seconds / tilt_period) as u64 {
        let t = k as f64 * tilt_period;
        let r = scene.tilt_sample(k, t).reading;
        let rx = host_ns(t + timing.tilt_latency_s);
        msgs.push((
            rx,
            Received::Tilt(TiltSample {
                sequence: k,
                time_ns: host_ns(t - group_delay_s),
                receive_time_ns: rx,
                eta_rad: r.eta_rad,
                theta_rad: r.theta_rad,
                flags: tilt_flags::VALID,
                ..Default::default()
            }),
        ));
    }
    let noise = Normal::new(0.0, timing.spot_noise_px.abs()).unwrap_or_else(|_| unreachable!("σ is finite"));
    let mut rng = sample_rng(scene.seed, 99, 0);
    for k in 0..(seconds * 100.0) as u64 {
        let tf = k as f64 * 0.01 + timing.frame_offset_s;
        let camera = &scene.faults.camera;
        if camera
            .occlusion
            .iter()
            .chain(&camera.frame_drop)
            .any(|f| f.contains(tf))
        {
            continue;
        }
        let Ok(o) = observe_with(&scene.truth(tf).pose, cal, ModelChecks::ANALYSIS) else {
            continue;
        };
        msgs.push((
            host_ns(tf + timing.frame_latency_s),
            Received::Spot(SpotCentroid {
                sequence: k,
                frame_sequence: k,
                time_ns: host_ns(tf),
                u_px: o.spot.u_px + noise.sample(&mut rng),
                v_px: o.spot.v_px + noise.sample(&mut rng),
                flags: spot_flags::VALID,
                ..Default::default()
            }),
        ));
    }
    msgs.retain(|(_, m)| m.time_ns() >= host_ns(timing.start_s.max(0.0)));
    msgs.sort_by_key(|m| m.0);
    msgs
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn times(timing: StreamTiming) -> Vec<u64> {
        let scene = Scene::from_toml_str(
            "[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.3]\n",
            "t",
            Path::new("."),
        )
        .unwrap();
        let cal = scene.true_calibration().unwrap();
        received_messages(&scene, &cal, 2.0, timing)
            .iter()
            .map(|(_, m)| m.time_ns())
            .collect()
    }

    #[test]
    fn a_late_start_leaves_out_what_was_measured_before_it() {
        let all = times(StreamTiming::default());
        let late = times(StreamTiming {
            start_s: 1.5,
            ..StreamTiming::default()
        });
        assert!(late.iter().all(|&t| t >= host_ns(1.5)));
        let expected = all.iter().filter(|&&t| t >= host_ns(1.5)).count();
        assert_eq!(late.len(), expected);
        assert!(expected > 0 && expected < all.len());
    }
}
