//! The fusion service: for each spot, the tilt and station inputs at the frame's instant
//! (chosen by an alignment policy), the pose from the measurement model, its flags, input
//! ages and uncertainty, published on `pose`.

pub mod align;
pub mod estimator;
pub mod history;
pub mod pose;

pub use align::{AlignConfig, AlignedInputs, Aligner, LatestAligner, Policy};
pub use estimator::{Estimator, EstimatorConfig};
pub use pose::{NoiseModel, SigmaLimits, compute_pose};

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
    /// The state estimator's settings (policies `estimate`, `estimate_smoothed`).
    #[serde(default)]
    pub estimator: EstimatorConfig,
    /// σ limits of the quality flags, judged on the noise-driven covariance.
    #[serde(default)]
    pub limits: SigmaLimits,
    /// The topic the poses go to (`pose`; `tspose evaluate` runs one fusion per policy).
    #[serde(default = "default_topic")]
    pub output_topic: String,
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
        positive("align.max_gap_ms", self.align.max_gap_ms)?;
        positive(
            "align.acceleration_half_window_s",
            self.align.acceleration_half_window_s,
        )?;
        positive("limits.position_mm", self.limits.position_mm)?;
        positive("limits.tilt_deg", self.limits.tilt_deg)?;
        positive("limits.yaw_deg", self.limits.yaw_deg)?;
        positive("limits.beam_mismatch_sigma", self.limits.beam_mismatch_sigma)?;
        self.estimator.validate().map_err(FusionError::Config)?;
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

/// What turns inputs into poses: an alignment policy and the measurement model, or the
/// estimator.
enum PoseMaker {
    Aligned {
        aligner: Box<dyn Aligner>,
        calibration: Box<Calibration>,
        noise: NoiseModel,
    },
    Estimated(Box<Estimator>),
}

impl PoseMaker {
    fn new(config: &FusionConfig, calibration: Calibration) -> Self {
        let noise = NoiseModel::resolve(&config.noise, calibration.noise());
        match config.policy.aligner(&config.align) {
            Some(aligner) => Self::Aligned {
                aligner,
                calibration: Box::new(calibration),
                noise,
            },
            None => Self::Estimated(Box::new(Estimator::new(
                config.estimator,
                calibration,
                noise,
                config.limits,
                config.max_input_age_ms,
                config.policy == Policy::EstimateSmoothed,
            ))),
        }
    }
    fn push_spot(&mut self, spot: SpotCentroid, received_ns: u64) {
        match self {
            Self::Aligned { aligner, .. } => aligner.push_spot(spot),
            Self::Estimated(e) => e.push_spot(&spot, received_ns),
        }
    }
    fn push_tilt(&mut self, tilt: &TiltSample) {
        match self {
            Self::Aligned { aligner, .. } => aligner.push_tilt(*tilt),
            Self::Estimated(e) => e.push_tilt(tilt),
        }
    }
    fn push_station(&mut self, station: &StationObservation) {
        match self {
            Self::Aligned { aligner, .. } => aligner.push_station(*station),
            Self::Estimated(e) => e.push_station(station),
        }
    }
    fn pop_ready(&mut self, now_ns: u64, config: &FusionConfig) -> Option<Pose> {
        match self {
            Self::Aligned {
                aligner,
                calibration,
                noise,
            } => aligner
                .pop_ready(now_ns)
                .map(|inputs| compute_pose(&inputs, calibration, config, noise)),
            Self::Estimated(e) => e.pop_ready(now_ns),
        }
    }
    fn next_deadline_ns(&self) -> Option<u64> {
        match self {
            Self::Aligned { aligner, .. } => aligner.next_deadline_ns(),
            Self::Estimated(e) => e.next_deadline_ns(),
        }
    }
}

struct FusionLoop<'a> {
    rt: &'a Runtime,
    spots: &'a Subscriber<SpotCentroid>,
    tilts: &'a Subscriber<TiltSample>,
    stations: &'a Subscriber<StationObservation>,
    poses: Publisher<Pose>,
    maker: PoseMaker,
    config: FusionConfig,
}

impl FusionLoop<'_> {
    fn emit_ready(&mut self, now_ns: u64) {
        let counters = self.rt.counters();
        while let Some(mut pose) = self.maker.pop_ready(now_ns, &self.config) {
            pose.policy = self.config.policy.code();
            Counters::add(&counters.processed, 1);
            if let Err(e) = self.poses.publish(counters, stage::POSE_PUBLISHED, pose) {
                Counters::add(&counters.errors, 1);
                tracing::warn!("{e}");
            }
        }
    }
}

impl EventHandler for FusionLoop<'_> {
    /// Any input drains every topic, tilt and station before spots: a frame then finds the
    /// samples the host received before it.
    fn on_input(&mut self, _input: &str) -> Flow {
        let now = monotonic_ns();
        let counters = self.rt.counters();
        let maker = &mut self.maker;
        for lost in [
            self.tilts.drain(|t| maker.push_tilt(t)),
            self.stations.drain(|s| maker.push_station(s)),
            self.spots.drain(|s| {
                let mut s = *s;
                s.trail.stamp(stage::FUSION_RECEIVED, now);
                maker.push_spot(s, now);
            }),
        ] {
            match lost {
                Ok(n) => Counters::add(&counters.lost_inputs, n),
                Err(e) => tracing::warn!("{e}"),
            }
        }
        self.emit_ready(now);
        Flow::Continue
    }

    fn next_deadline_ns(&mut self) -> Option<u64> {
        self.maker.next_deadline_ns()
    }

    fn on_deadline(&mut self, now_ns: u64) -> Flow {
        self.emit_ready(now_ns);
        Flow::Continue
    }

    /// The aligned policies rehearse the coming spot's alignment and pose (the estimator's
    /// state is not to be touched).
    fn on_window(&mut self, now_ns: u64) {
        if let PoseMaker::Aligned {
            aligner,
            calibration,
            noise,
        } = &self.maker
            && let Some(inputs) = aligner.rehearse(now_ns)
        {
            std::hint::black_box(compute_pose(&inputs, calibration, &self.config, noise));
        }
    }
}

pub fn run(rt: &Runtime, ctx: &ServiceContext, config: FusionConfig) -> Result<(), FusionError> {
    let calibration = config.validate(ctx)?;
    let spots = rt.subscriber::<SpotCentroid>(topic::SPOT)?;
    let tilts = rt.subscriber::<TiltSample>(topic::TILT)?;
    let stations = rt.subscriber::<StationObservation>(topic::STATION)?;
    let poses = rt.publisher::<Pose>(&config.output_topic)?;
    rt.signal_ready();
    let listeners = [spots.paced_input(), tilts.input(), stations.input()];
    let noise = NoiseModel::resolve(&config.noise, calibration.noise());
    tracing::info!(?noise, "pose σ from this instrument noise");
    if let Some(blind_hz) = calibration.inclinometer().roll_blind_frequency_hz() {
        tracing::warn!(
            below_prism_m = -calibration.inclinometer().lever_arm_m[2],
            blind_hz,
            "the inclinometer sits below the prism: its roll reading is blind to rotation about \
             X_S near this frequency (a pendulum of that length); the poses' roll σ assumes no \
             motion there"
        );
    }
    let maker = PoseMaker::new(&config, calibration);
    let mut handler = FusionLoop {
        rt,
        spots: &spots,
        tilts: &tilts,
        stations: &stations,
        poses,
        maker,
        config,
    };
    tracing::info!(policy = handler.config.policy.name(), "fusion");
    rt.run(&listeners, &mut handler)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_that_mean_never_wait_or_all_stale_are_refused() {
        // NaN compared false everywhere: `timeout_ms = nan` meant "never wait", a negative
        // `max_input_age_ms` "every input stale".
        let ctx = ServiceContext {
            instance: "t".into(),
            name: "fusion".into(),
            epoch_ns: 0,
            scene_path: None,
            base_dir: std::path::PathBuf::from("."),
            topics: tspose_node::TopicsConfig::default(),
            config: toml::Table::new(),
        };
        for (setting, key) in [
            ("align = { timeout_ms = nan }", "align.timeout_ms"),
            ("align = { timeout_ms = -5.0 }", "align.timeout_ms"),
            ("align = { horizon_ms = -inf }", "align.horizon_ms"),
            ("align = { horizon_ms = nan }", "align.horizon_ms"),
            ("max_input_age_ms = -1.0", "max_input_age_ms"),
            ("max_input_age_ms = nan", "max_input_age_ms"),
            ("align = { max_gap_ms = 0.0 }", "align.max_gap_ms"),
        ] {
            let text = format!("calibration = \"paper\"\n{setting}\n");
            let config: FusionConfig = toml::from_str(&text).unwrap();
            let e = config.validate(&ctx).unwrap_err().to_string();
            assert!(e.contains(key), "{setting}: {e}");
        }
        let ok: FusionConfig = toml::from_str("calibration = \"paper\"\n").unwrap();
        assert!(ok.validate(&ctx).is_ok());
    }
}
