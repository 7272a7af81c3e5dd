//! The total-station service: publishes polar observations of the sensor's prism on
//! `station`. Its source is injected: a Leica instrument over GeoCOM ([`geocom_source`]), or
//! any other [`SampleSource`] the launcher provides (the simulated scene). The source runtime
//! of `tspose-node` does the rest: the device thread, the clock mapping, publishing.

pub mod geocom_source;

pub use geocom_source::GeocomSourceConfig;

use serde::{Deserialize, Serialize};
use tspose_ipc_types::{StationObservation, topic};
use tspose_node::source::{Backoff, DeviceThread, SampleSource, run_sample_source};
use tspose_node::{NodeError, Runtime};
use tspose_time::ClockConfig;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StationSourceKind {
    /// Simulated from the launch file's scene (provided by the launcher).
    Sim,
    Geocom,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StationConfig {
    pub source: StationSourceKind,
    /// How measurement times are obtained: the instrument's clock mapped to the host, or the
    /// receive time minus a latency.
    #[serde(default)]
    pub clock: ClockConfig,
    /// `source = "geocom"`: the link and the tracking session.
    #[serde(default)]
    pub geocom: Option<GeocomSourceConfig>,
}

#[derive(Debug, thiserror::Error)]
pub enum StationError {
    #[error("station config: {0}")]
    Config(String),
    #[error(transparent)]
    Node(#[from] NodeError),
}

impl StationConfig {
    pub fn validate(&self) -> Result<(), String> {
        match (self.source, &self.geocom) {
            (StationSourceKind::Geocom, Some(g)) => g.validate(),
            (StationSourceKind::Geocom, None) => Err("source `geocom` needs a `geocom` table".into()),
            (StationSourceKind::Sim, Some(_)) => Err("a `geocom` table with source `sim`".into()),
            (StationSourceKind::Sim, None) => Ok(()),
        }
    }
}

/// The device source of `config` (source `geocom`): a device thread running the tracking
/// session, reconnecting with backoff.
pub fn device_source(
    rt: &Runtime,
    config: &StationConfig,
) -> Result<DeviceThread<StationObservation>, StationError> {
    let g = match (config.source, &config.geocom) {
        (StationSourceKind::Geocom, Some(g)) => g.clone(),
        _ => return Err(StationError::Config("not a device source".into())),
    };
    g.validate().map_err(StationError::Config)?;
    let ring = g.ring_capacity;
    tracing::info!(link = ?g.link(), crc = g.crc, "geocom source");
    Ok(DeviceThread::spawn(
        rt,
        "geocom",
        geocom_source::GeocomConnect::new(g),
        ring,
        Backoff::default(),
    )?)
}

/// Publishes `source` on `station` until the runtime stops.
pub fn run(
    rt: &Runtime,
    config: &StationConfig,
    source: &mut dyn SampleSource<StationObservation>,
) -> Result<(), StationError> {
    Ok(run_sample_source(rt, topic::STATION, source, config.clock, 0)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_are_checked() {
        let ok: StationConfig = toml::from_str("source = \"geocom\"\n[geocom]\nport = \"/dev/x\"\n").unwrap();
        ok.validate().unwrap();
        let sim: StationConfig = toml::from_str("source = \"sim\"\n").unwrap();
        sim.validate().unwrap();
        for bad in [
            "source = \"geocom\"\n[geocom]\nbaud = 1234\nport = \"/dev/x\"\n",
            "source = \"geocom\"\n[geocom]\nport = \"/dev/x\"\ntcp = \"h:1\"\n",
            "source = \"geocom\"\n",
            "source = \"sim\"\n[geocom]\nport = \"/dev/x\"\n",
        ] {
            let c: StationConfig = toml::from_str(bad).unwrap();
            assert!(c.validate().is_err(), "{bad}");
        }
        assert!(toml::from_str::<StationConfig>("source = \"geocom\"\n[geocom]\nemulate = true\n").is_err());
    }
}
