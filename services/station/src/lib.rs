//! The total-station service: publishes polar observations of the sensor's prism on
//! `station`. Its source is injected: a Leica instrument over GeoCOM ([`geocom_source`]), or
//! any other [`SampleSource`] the launcher provides (the simulated scene). The source runtime
//! of `tspose-node` does the rest: the device thread, the clock mapping, publishing.

pub mod geocom_source;

pub use geocom_source::GeocomSourceConfig;

use serde::{Deserialize, Serialize};
use tspose_ipc_types::{StationObservation, topic};
use tspose_node::Runtime;
use tspose_node::source::{Backoff, DeviceThread, SampleService, SourceError, check_device_table};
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

impl StationConfig {
    pub fn validate(&self) -> Result<(), String> {
        self.clock.validate()?;
        let sim = self.source == StationSourceKind::Sim;
        check_device_table(sim, "geocom", self.geocom.as_ref(), GeocomSourceConfig::validate)
    }
}

impl SampleService for StationConfig {
    type Sample = StationObservation;
    const TOPIC: &'static str = topic::STATION;
    fn clock(&self) -> ClockConfig {
        self.clock
    }
}

/// The device source of `config` (source `geocom`): a device thread running the tracking
/// session, reconnecting with backoff.
pub fn device_source(
    rt: &Runtime,
    config: &StationConfig,
) -> Result<DeviceThread<StationObservation>, SourceError> {
    let g = match (config.source, &config.geocom) {
        (StationSourceKind::Geocom, Some(g)) => g.clone(),
        _ => return Err(SourceError::config("station")("not a device source".into())),
    };
    g.validate().map_err(SourceError::config("station"))?;
    let ring = g.ring_capacity;
    tracing::info!(link = ?g.link(), crc = g.crc, "geocom source");
    let connect = geocom_source::GeocomConnect::new(g);
    Ok(DeviceThread::spawn(
        rt,
        "geocom",
        connect,
        ring,
        Backoff::default(),
    )?)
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
        let rejected = [
            (
                "a non-standard baud",
                "source = \"geocom\"\n[geocom]\nbaud = 1234\nport = \"/dev/x\"\n",
            ),
            (
                "both links",
                "source = \"geocom\"\n[geocom]\nport = \"/dev/x\"\ntcp = \"h:1\"\n",
            ),
            ("no geocom table", "source = \"geocom\"\n"),
            (
                "a device table on sim",
                "source = \"sim\"\n[geocom]\nport = \"/dev/x\"\n",
            ),
            (
                "the retired emulate key",
                "source = \"geocom\"\n[geocom]\nemulate = true\n",
            ),
            (
                "no range",
                "source = \"geocom\"\n[geocom]\nport = \"/dev/x\"\nmax_distance_m = 0.0\n",
            ),
        ];
        for (why, text) in rejected {
            let ok = toml::from_str::<StationConfig>(text).is_ok_and(|c| c.validate().is_ok());
            assert!(!ok, "{why} is accepted");
        }
    }

    #[test]
    fn geocom_crc_is_on_by_default_and_values_are_range_checked() {
        let c: StationConfig = toml::from_str("source = \"geocom\"\n[geocom]\nport = \"/dev/x\"\n").unwrap();
        let g = c.geocom.unwrap();
        assert!(
            g.crc && g.client().crc,
            "CRC on unless the launch file turns it off"
        );
        assert_eq!(g.tracking().max_distance_m, 3500.0);
        let off: StationConfig = toml::from_str(
            "source = \"geocom\"\n[geocom]\nport = \"/dev/x\"\ncrc = false\nmax_distance_m = 7000.0\n",
        )
        .unwrap();
        let g = off.geocom.unwrap();
        assert!(!g.client().crc);
        assert_eq!(g.tracking().max_distance_m, 7000.0);
    }
}
