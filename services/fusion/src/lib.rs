//! The fusion service: for each spot, the tilt and station inputs at the frame's instant
//! (chosen by an alignment policy), the pose from the measurement model, its flags, input
//! ages and uncertainty, published on `pose`.

pub mod align;
pub mod history;
pub mod pose;

pub use align::{AlignConfig, AlignedInputs, Aligner, LatestAligner, Policy};
pub use pose::{NoiseModel, compute_pose};

use serde::{Deserialize, Serialize};
use tspose_ipc_types::{Pose, SpotCentroid, StationObservation, TiltSample, stage, topic};
use tspose_model::Calibration;
use tspose_node::{
    Counters, EventHandler, Flow, NodeError, Publisher, Runtime, ServiceContext, Subscriber, monotonic_ns,
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FusionConfig {
    #[serde(default)]
    pub policy: Policy,
    /// Calibration file (relative to the launch file), or `paper` / `ideal`.
    pub calibration: String,
    /// Inputs older than this (relative to the frame) flag the pose `stale_input`.
    #[serde(default = "default_max_age_ms")]
    pub max_input_age_ms: f64,
    /// The instrument noise of the pose's σ, per key; unset keys come from the calibration
    /// file's `[noise]`, then the defaults.
    #[serde(default)]
    pub noise: tspose_model::NoiseSection,
    #[serde(default)]
    pub align: AlignConfig,
    /// Horizontal acceleration above which the inclinometer's tilt is flagged degraded
    /// (its reading is specific force: 0.001 m/s² tilts it by 0.0057°).
    #[serde(default = "default_degraded_acceleration")]
    pub tilt_degraded_acceleration_m_s2: f64,
    /// Beam-elevation mismatch (camera and tilt vs station) above which the tilt is flagged.
    #[serde(default = "default_degraded_mismatch")]
    pub tilt_degraded_mismatch_deg: f64,
    /// The topic the poses go to (`pose`; `tspose evaluate` runs one fusion per policy).
    #[serde(default = "default_topic")]
    pub output_topic: String,
}

fn default_degraded_acceleration() -> f64 {
    0.03
}
fn default_degraded_mismatch() -> f64 {
    0.03
}
fn default_topic() -> String {
    topic::POSE.to_string()
}

fn default_max_age_ms() -> f64 {
    500.0
}

#[derive(Debug, thiserror::Error)]
pub enum FusionError {
    #[error("fusion config: {0}")]
    Config(String),
    #[error(transparent)]
    Calibration(#[from] tspose_model::CalibrationError),
    #[error(transparent)]
    Node(#[from] NodeError),
}

impl FusionConfig {
    /// Checks the settings and loads the calibration (relative to `ctx`'s directory).
    pub fn validate(&self, ctx: &ServiceContext) -> Result<Calibration, FusionError> {
        let positive = |name: &str, v: f64| {
            if v > 0.0 && v.is_finite() {
                Ok(())
            } else {
                Err(FusionError::Config(format!(
                    "{name} must be a positive number, not {v}"
                )))
            }
        };
        positive("max_input_age_ms", self.max_input_age_ms)?;
        positive("align.timeout_ms", self.align.timeout_ms)?;
        positive("align.horizon_ms", self.align.horizon_ms)?;
        positive(
            "align.acceleration_half_window_s",
            self.align.acceleration_half_window_s,
        )?;
        positive(
            "tilt_degraded_acceleration_m_s2",
            self.tilt_degraded_acceleration_m_s2,
        )?;
        positive("tilt_degraded_mismatch_deg", self.tilt_degraded_mismatch_deg)?;
        let n = &self.noise;
        for (key, v) in [
            ("noise.station_angle_arcsec", n.station_angle_arcsec),
            ("noise.distance_mm", n.distance_mm),
            ("noise.distance_ppm", n.distance_ppm),
            ("noise.tilt_sigma_deg", n.tilt_sigma_deg),
            ("noise.spot_sigma_px", n.spot_sigma_px),
        ] {
            if let Some(v) = v
                && !(v >= 0.0 && v.is_finite())
            {
                return Err(FusionError::Config(format!(
                    "{key} must be a finite σ ≥ 0, not {v}"
                )));
            }
        }
        if self.align.station_fit_samples < 2 || self.align.tilt_fit_samples < 2 {
            return Err(FusionError::Config(
                "align: a rate fit needs at least 2 samples".into(),
            ));
        }
        load_calibration(ctx, &self.calibration)
    }
}

pub fn load_calibration(ctx: &ServiceContext, name: &str) -> Result<Calibration, FusionError> {
    Ok(match name {
        "paper" => Calibration::paper(),
        "ideal" => Calibration::ideal(),
        path => Calibration::load(&ctx.resolve(path))?,
    })
}

struct FusionLoop<'a> {
    rt: &'a Runtime,
    spots: &'a Subscriber<SpotCentroid>,
    tilts: &'a Subscriber<TiltSample>,
    stations: &'a Subscriber<StationObservation>,
    poses: Publisher<Pose>,
    aligner: Box<dyn Aligner>,
    calibration: Calibration,
    config: FusionConfig,
    noise: NoiseModel,
}

impl FusionLoop<'_> {
    fn emit_ready(&mut self, now_ns: u64) {
        let counters = self.rt.counters();
        while let Some(inputs) = self.aligner.pop_ready(now_ns) {
            let mut pose = compute_pose(&inputs, &self.calibration, &self.config, &self.noise);
            pose.policy = self.aligner.policy().code();
            Counters::add(&counters.processed, 1);
            if let Err(e) = self.poses.publish(counters, stage::POSE_PUBLISHED, pose) {
                Counters::add(&counters.errors, 1);
                tracing::warn!("{e}");
            }
        }
    }
}

impl EventHandler for FusionLoop<'_> {
    fn on_input(&mut self, input: &str) -> Flow {
        let now = monotonic_ns();
        let counters = self.rt.counters();
        let aligner = &mut self.aligner;
        let lost = match input {
            topic::SPOT => self.spots.drain(|s| {
                let mut s = *s;
                s.trail.stamp(stage::FUSION_RECEIVED, now);
                aligner.push_spot(s);
            }),
            topic::TILT => self.tilts.drain(|t| aligner.push_tilt(*t)),
            topic::STATION => self.stations.drain(|s| aligner.push_station(*s)),
            _ => Ok(0),
        };
        match lost {
            Ok(n) => Counters::add(&counters.lost_inputs, n),
            Err(e) => tracing::warn!("{e}"),
        }
        self.emit_ready(now);
        Flow::Continue
    }

    fn next_deadline_ns(&mut self) -> Option<u64> {
        self.aligner.next_deadline_ns()
    }

    fn on_deadline(&mut self, now_ns: u64) -> Flow {
        self.emit_ready(now_ns);
        Flow::Continue
    }
}

pub fn run(rt: &Runtime, ctx: &ServiceContext, config: FusionConfig) -> Result<(), FusionError> {
    let calibration = config.validate(ctx)?;
    let spots = rt.subscriber::<SpotCentroid>(topic::SPOT)?;
    let tilts = rt.subscriber::<TiltSample>(topic::TILT)?;
    let stations = rt.subscriber::<StationObservation>(topic::STATION)?;
    let poses = rt.publisher::<Pose>(&config.output_topic)?;
    let Some(aligner) = config.policy.aligner(&config.align) else {
        return Err(FusionError::Config(format!(
            "policy {} is not built yet",
            config.policy.name()
        )));
    };
    rt.signal_ready();
    let listeners = [spots.input(), tilts.input(), stations.input()];
    let mut handler = FusionLoop {
        rt,
        spots: &spots,
        tilts: &tilts,
        stations: &stations,
        poses,
        noise: NoiseModel::resolve(&config.noise, calibration.noise()),
        aligner,
        calibration,
        config,
    };
    tracing::info!(noise = ?handler.noise, "pose σ from this instrument noise");
    rt.run(&listeners, &mut handler)?;
    Ok(())
}
