//! The camera service: acquires Mono8 frames and publishes them zero-copy on `frames` (the
//! pixels are written straight into the loaned shared-memory slice). Its source is injected:
//! a GigE Vision / USB3 Vision camera through Aravis (`genicam`, cargo feature `genicam`, see
//! [`genicam`]), or any other [`FrameSource`] the launcher provides (the simulated scene,
//! whose ground truth goes out on `truth`).

pub mod genicam;

use serde::{Deserialize, Serialize};
use tspose_ipc_types::{Truth, stage, topic};
use tspose_node::source::{FrameSource, SourceError, check_device_table, clock_state_of, run_acquisition};
use tspose_node::{Counters, Runtime};
use tspose_time::{ClockConfig, ClockMapper};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraSourceKind {
    /// Rendered from the launch file's scene (provided by the launcher).
    Sim,
    /// Needs the cargo feature `genicam` (and the `genicam` table).
    Genicam,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    pub source: CameraSourceKind,
    /// Frame times: the camera's timestamp (exposure start) mapped to the host clock, or the
    /// receive time minus a latency (`min_delay_ms`: exposure + readout + minimum transfer).
    #[serde(default)]
    pub clock: ClockConfig,
    /// `source = "genicam"`: the camera and its settings.
    #[serde(default)]
    pub genicam: Option<genicam::GenicamConfig>,
}

impl CameraConfig {
    pub fn validate(&self) -> Result<(), String> {
        self.clock.validate()?;
        let sim = self.source == CameraSourceKind::Sim;
        check_device_table(
            sim,
            "genicam",
            self.genicam.as_ref(),
            genicam::GenicamConfig::validate,
        )
    }
}

/// Publishes the frames of `source` until the runtime stops: each frame's device time mapped
/// to the host clock (the exposure's middle), the ground truth alongside when the source knows it.
pub fn run(rt: &Runtime, config: &CameraConfig, source: &mut dyn FrameSource) -> Result<(), SourceError> {
    let (w, h) = source.size();
    let len = w as usize * h as usize;
    let frames = rt.frame_publisher_with_loans(len, source.loaned_frames() + 2)?;
    source.lend(&frames);
    let mut truth_publisher = None;
    let mut mapper = ClockMapper::new(config.clock);
    run_acquisition(rt, source, |rt, source, _now_ns| {
        let counters = rt.counters();
        if !source.ready() {
            return;
        }
        let mut truth = None;
        let mut relocking = None;
        // The device stamps the exposure start; the frame measures its middle.
        let mut map_time = |header: &mut tspose_ipc_types::FrameHeader| {
            let start = mapper.map(header.device_time_ns, frame_receive_ns(&header.trail));
            relocking = Some(start.relocking);
            if start.relocking {
                header.flags |= tspose_ipc_types::frame_flags::CLOCK_RELOCKED;
            }
            header.exposure_mid_time_ns = start.host_ns + (f64::from(header.exposure_us) * 500.0) as u64;
        };
        let sent = match source.take_written(&frames) {
            Some(written) => frames.send_written(counters, written, map_time).map(Some),
            None => frames.publish(counters, len, |header, pixels| {
                truth = source.fill(header, pixels);
                map_time(header);
                true
            }),
        };
        match sent {
            Ok(_) => Counters::add(&counters.processed, 1),
            Err(e) => {
                Counters::add(&counters.errors, 1);
                tracing::warn!("frame not sent: {e}");
            }
        }
        if let Some(r) = relocking {
            rt.set_clock_state(clock_state_of(&config.clock, r));
        }
        if let Some(t) = truth {
            publish_truth(rt, &mut truth_publisher, t);
        }
    })?;
    Ok(())
}

/// When a frame reached the host: before the host wrote its pixels, if it did (a copy, the
/// simulator's drawing: their time is not the camera's delay), else when it was complete.
fn frame_receive_ns(trail: &tspose_ipc_types::StageTrail) -> u64 {
    match trail.stamps_ns[stage::COPY_STARTED] {
        0 => trail.stamps_ns[stage::ACQUIRED],
        copy_started => copy_started,
    }
}

/// The truth topic is opened by the first frame that has a ground truth (simulated sources).
fn publish_truth(rt: &Runtime, publisher: &mut Option<tspose_node::Publisher<Truth>>, t: Truth) {
    if publisher.is_none() {
        match rt.publisher::<Truth>(topic::TRUTH) {
            Ok(p) => *publisher = Some(p),
            Err(e) => {
                tracing::warn!("truth: {e}");
                return;
            }
        }
    }
    if let Some(p) = publisher
        && let Err(e) = p.send(t)
    {
        tracing::debug!("truth not sent: {e}");
    }
}

/// The GenICam source of `config` (needs the cargo feature `genicam`).
#[cfg(feature = "genicam")]
pub fn device_source(rt: &Runtime, config: &CameraConfig) -> Result<Box<dyn FrameSource>, SourceError> {
    let g = config
        .genicam
        .as_ref()
        .ok_or_else(|| SourceError::config("camera")("source `genicam` needs a `genicam` table".into()))?;
    Ok(Box::new(genicam::GenicamFrameSource::open(rt, g)?))
}

/// Opens the configured camera and sets its pixel format and region without acquiring
/// (`tspose doctor`): the model and the region it set.
#[cfg(feature = "genicam")]
pub fn probe(config: &CameraConfig) -> Result<String, SourceError> {
    let g = config
        .genicam
        .as_ref()
        .ok_or_else(|| SourceError::config("camera")("source `genicam` needs a `genicam` table".into()))?;
    genicam::probe(g)
}

/// Without the `genicam` feature there is no camera to probe: the error says how to build one.
#[cfg(not(feature = "genicam"))]
pub fn probe(_config: &CameraConfig) -> Result<String, SourceError> {
    Err(SourceError::config("camera")(GENICAM_MISSING.into()))
}

/// Whether this build has the GenICam source (cargo feature `genicam`).
pub const GENICAM_BUILT: bool = cfg!(feature = "genicam");

/// What a launch file naming `genicam` is told by a build without it.
pub const GENICAM_MISSING: &str = "source `genicam` needs tspose built with the cargo feature `genicam` \
     (`cargo build -p tspose --features genicam`; Debian libaravis-dev, libusb-1.0-0-dev)";

/// Without the `genicam` feature there is no device source: the error says how to build one.
#[cfg(not(feature = "genicam"))]
pub fn device_source(_rt: &Runtime, _config: &CameraConfig) -> Result<Box<dyn FrameSource>, SourceError> {
    Err(SourceError::config("camera")(GENICAM_MISSING.into()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn a_frame_is_received_before_the_host_writes_its_pixels() {
        let mut trail = tspose_ipc_types::StageTrail::default();
        trail.stamp(stage::ACQUIRED, 5_000);
        assert_eq!(frame_receive_ns(&trail), 5_000, "zero copy: when complete");
        trail.stamp(stage::COPY_STARTED, 4_200);
        assert_eq!(frame_receive_ns(&trail), 4_200, "copied or drawn: before");
    }

    /// The camera config of launch/genicam-fake.toml parses and validates (in every build).
    #[test]
    fn shipped_genicam_config_is_valid() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../launch/genicam-fake.toml");
        let doc: toml::Table = toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let svc = doc["service"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["kind"].as_str() == Some("camera"))
            .unwrap();
        let config: CameraConfig = svc["config"].clone().try_into().unwrap();
        config.validate().unwrap();
        assert_eq!(config.source, CameraSourceKind::Genicam);
        assert!(config.clock.device_clock);
        let g = config.genicam.unwrap();
        g.validate().unwrap();
        assert_eq!(
            (g.width_px, g.height_px, g.trigger),
            (Some(640), Some(480), genicam::Trigger::FreeRun)
        );
        let bad: CameraConfig =
            toml::from_str("source = \"genicam\"\n[genicam]\ntrigger = \"software\"\n").unwrap();
        assert!(
            bad.genicam.unwrap().validate().is_err(),
            "software trigger without fps"
        );
        assert!(toml::from_str::<CameraConfig>("source = \"genicam\"\n[genicam]\nwidth = 3\n").is_err());
        assert!(
            toml::from_str::<CameraConfig>("source = \"genicam\"\n[genicam]\ntrigger = \"line1\"\n").is_err()
        );
    }
}
