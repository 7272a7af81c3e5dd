//! The estimator's cost per frame: a simulated 100 fps scene (station 20 Hz received 36 ms
//! late, inclinometer 100 Hz) fed to `tspose_fusion::Estimator` in arrival order; each frame's
//! work (the measurements it releases, their late insertion and re-filtering, the spot's
//! update and the pose) is timed on its own.

use std::hint::black_box;
use std::path::Path;
use std::time::Instant;
use tspose_fusion::{Estimator, EstimatorConfig, NoiseModel, SigmaLimits};
use tspose_model::Calibration;
use tspose_sim::Scene;
use tspose_sim::stream::{Received, StreamTiming, received_messages};

/// The scene: dynamic.toml's line with oscillating attitude.
const SCENE: &str = r#"
seed = 7
[trajectory]
kind = "line"
start_m = [12.0, 0.0, 0.3]
velocity_m_s = [1.0, 0.2, 0.0]
[oscillation.yaw]
amplitude_deg = 3.0
frequency_hz = 0.5
[oscillation.pitch]
amplitude_deg = 2.0
frequency_hz = 0.3
"#;

#[derive(Debug, Clone)]
pub struct EstimatorBenchResult {
    pub frames: usize,
    pub smoothed: bool,
    /// Per-frame time (µs): median, p90, p99, max.
    pub per_frame_us: [f64; 4],
    /// Per-frame time of the frames that also took a late station (µs, median).
    pub with_station_us: f64,
    pub valid_poses: usize,
}

impl EstimatorBenchResult {
    pub fn table(&self) -> String {
        format!(
            "estimator{} per frame over {} frames (µs): median {:.1}, p90 {:.1}, p99 {:.1}, max {:.1}; \
             frames that re-filter a late station: median {:.1}; valid poses {}",
            if self.smoothed { " (smoothed)" } else { "" },
            self.frames,
            self.per_frame_us[0],
            self.per_frame_us[1],
            self.per_frame_us[2],
            self.per_frame_us[3],
            self.with_station_us,
            self.valid_poses
        )
    }
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "frames": self.frames,
            "median_us": self.per_frame_us[0],
            "p90_us": self.per_frame_us[1],
            "p99_us": self.per_frame_us[2],
            "max_us": self.per_frame_us[3],
            "with_late_station_median_us": self.with_station_us,
            "valid_poses": self.valid_poses,
        })
    }
}

/// Runs `seconds` of the scene through the estimator.
pub fn run(seconds: f64, smoothed: bool) -> EstimatorBenchResult {
    let scene = Scene::from_toml_str(SCENE, "bench", Path::new("."))
        .unwrap_or_else(|e| unreachable!("the built-in scene parses: {e}"));
    let cal = Calibration::paper();
    let msgs = received_messages(&scene, &cal, seconds, StreamTiming::default());
    let mut est = Estimator::new(
        EstimatorConfig::default(),
        cal,
        NoiseModel::default(),
        SigmaLimits::default(),
        500.0,
        smoothed,
    );
    let mut times = Vec::new();
    let mut with_station = Vec::new();
    let mut valid = 0;
    let mut station_pending = false;
    let mut started = Instant::now();
    let mut open = false;
    for (at, m) in msgs {
        if !open {
            started = Instant::now();
            open = true;
        }
        match m {
            Received::Station(s) => {
                est.push_station(&s);
                station_pending = true;
            }
            Received::Tilt(t) => est.push_tilt(&t),
            Received::Spot(s) => {
                est.push_spot(&s, at);
                while let Some(p) = est.pop_ready(at) {
                    valid += usize::from(p.flags & tspose_ipc_types::pose_flags::VALID != 0);
                    black_box(p);
                }
                let us = started.elapsed().as_secs_f64() * 1e6;
                times.push(us);
                if std::mem::take(&mut station_pending) {
                    with_station.push(us);
                }
                open = false;
            }
        }
    }
    let q = |v: &mut Vec<f64>, p: f64| {
        v.sort_by(f64::total_cmp);
        v.get(((v.len().max(1) - 1) as f64 * p).round() as usize)
            .copied()
            .unwrap_or(f64::NAN)
    };
    EstimatorBenchResult {
        frames: times.len(),
        smoothed,
        per_frame_us: [
            q(&mut times, 0.5),
            q(&mut times, 0.9),
            q(&mut times, 0.99),
            q(&mut times, 1.0),
        ],
        with_station_us: q(&mut with_station, 0.5),
        valid_poses: valid,
    }
}
