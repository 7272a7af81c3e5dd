//! The total-station service: publishes polar observations of the sensor's prism on
//! `station`. Sources: `sim` (the scene's model) and `geocom` (a Leica instrument in tracking
//! mode over serial or TCP, or the emulated instrument with `emulate = true`).

pub mod geocom_source;

pub use geocom_source::{GeocomSource, GeocomSourceConfig};

use serde::{Deserialize, Serialize};
use tspose_ipc_types::{StationObservation, stage, station_flags, topic};
use tspose_node::{
    Counters, EventHandler, Flow, NodeError, Publisher, Runtime, ServiceContext, monotonic_ns,
};
use tspose_sim::{Scene, Schedule};
use tspose_time::{ClockConfig, ClockMapper};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StationSourceKind {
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
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Node(#[from] NodeError),
    #[error(transparent)]
    Scene(#[from] tspose_sim::SceneError),
}

/// A source of station observations.
pub trait StationSource {
    fn next_due_ns(&mut self) -> Option<u64>;
    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(StationObservation));
    /// Device errors since the last call (counted in the service's stats).
    fn take_errors(&mut self) -> u64 {
        0
    }
    /// Observations lost inside the source (a full ring) since the last call.
    fn take_lost(&mut self) -> u64 {
        0
    }
}

pub struct SimStationSource {
    scene: Scene,
    schedule: Schedule,
    next_k: u64,
}

impl SimStationSource {
    pub fn new(scene: Scene, epoch_ns: u64, now_ns: u64) -> Self {
        let schedule = Schedule::new(epoch_ns, scene.station.rate_hz, scene.station.latency_ms * 1e-3);
        let next_k = schedule.next_after(now_ns);
        Self {
            scene,
            schedule,
            next_k,
        }
    }
}

impl SimStationSource {
    /// Measured at `t_k`, sent after the instrument's latency, on the wire for its transport time.
    fn arrival_ns(&self, k: u64) -> u64 {
        self.schedule.due_ns(k) + self.scene.station.transport.delay_ns(self.scene.seed, 3, k)
    }
}

impl StationSource for SimStationSource {
    fn next_due_ns(&mut self) -> Option<u64> {
        Some(self.arrival_ns(self.next_k))
    }

    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(StationObservation)) {
        while self.arrival_ns(self.next_k) <= now_ns {
            let k = self.next_k;
            self.next_k += 1;
            let t_s = self.schedule.scene_time_s(k);
            let s = self.scene.station_sample(k, t_s);
            let mut msg = StationObservation {
                sequence: k + 1,
                device_time_ns: self.scene.station.clock.device_ns(t_s),
                receive_time_ns: now_ns,
                hz_rad: s.measurement.hz_rad,
                zenith_rad: s.measurement.zenith_rad,
                slope_distance_m: s.measurement.slope_distance_m,
                flags: station_flags::VALID,
                ..StationObservation::default()
            };
            msg.trail.stamp(stage::ACQUIRED, now_ns);
            emit(msg);
        }
    }
}

struct StationLoop<'a, S: StationSource> {
    rt: &'a Runtime,
    source: S,
    station: Publisher<StationObservation>,
    clock: ClockMapper,
}

impl<S: StationSource> EventHandler for StationLoop<'_, S> {
    fn next_deadline_ns(&mut self) -> Option<u64> {
        self.source.next_due_ns()
    }
    fn on_input(&mut self, _input: &str) -> Flow {
        self.on_deadline(monotonic_ns())
    }
    fn on_deadline(&mut self, now_ns: u64) -> Flow {
        let (counters, station, clock) = (self.rt.counters(), &self.station, &mut self.clock);
        self.source.poll(now_ns, &mut |mut msg| {
            let mapped = clock.map(msg.device_time_ns, msg.receive_time_ns);
            msg.time_ns = mapped.host_ns;
            if mapped.relocking {
                msg.flags |= station_flags::CLOCK_RELOCKED;
            }
            Counters::add(&counters.processed, 1);
            if let Err(e) = station.publish(counters, stage::SOURCE_PUBLISHED, msg) {
                Counters::add(&counters.errors, 1);
                tracing::warn!("{e}");
            }
        });
        Counters::add(&counters.errors, self.source.take_errors());
        Counters::add(&counters.lost_inputs, self.source.take_lost());
        Flow::Continue
    }
}

pub fn run(rt: &Runtime, ctx: &ServiceContext) -> Result<(), StationError> {
    let config: StationConfig = ctx.config().map_err(StationError::Config)?;
    let station = rt.publisher::<StationObservation>(topic::STATION)?;
    match config.source {
        StationSourceKind::Sim => {
            let path = ctx
                .scene_path
                .as_ref()
                .ok_or_else(|| StationError::Config("source `sim` needs a scene".into()))?;
            let source = SimStationSource::new(Scene::load(path)?, ctx.epoch_ns, monotonic_ns());
            rt.signal_ready();
            let clock = ClockMapper::new(config.clock);
            rt.run(
                &[],
                &mut StationLoop {
                    rt,
                    source,
                    station,
                    clock,
                },
            )?;
        }
        StationSourceKind::Geocom => {
            let g = config.geocom.clone().ok_or_else(|| {
                StationError::Config("source `geocom` needs a [config.geocom] table".into())
            })?;
            g.validate().map_err(StationError::Config)?;
            let (link, emulator) = if g.emulate {
                let path = ctx
                    .scene_path
                    .as_ref()
                    .ok_or_else(|| StationError::Config("geocom `emulate` needs a scene".into()))?;
                let scene = Scene::load(path)?;
                let io = |e: std::io::Error| StationError::Config(format!("cannot start the emulator: {e}"));
                match &g.tcp {
                    Some(addr) => {
                        let options = tspose_sim::emulators::geocom::GeocomOptions { baud: 0 };
                        let emu =
                            tspose_sim::emulators::geocom::spawn_tcp(scene, ctx.epoch_ns, addr, options)
                                .map_err(io)?;
                        let link = tspose_devices::LinkConfig::Tcp {
                            addr: emu.path().to_string(),
                        };
                        (link, Some(emu))
                    }
                    None => {
                        let options = tspose_sim::emulators::geocom::GeocomOptions { baud: g.baud };
                        let emu = tspose_sim::emulators::geocom::spawn_pty(scene, ctx.epoch_ns, options)
                            .map_err(io)?;
                        let link = tspose_devices::LinkConfig::Serial {
                            path: emu.path().to_string(),
                            baud: g.baud,
                        };
                        (link, Some(emu))
                    }
                }
            } else if let Some(port) = &g.port {
                let link = tspose_devices::LinkConfig::Serial {
                    path: port.clone(),
                    baud: g.baud,
                };
                (link, None)
            } else {
                let addr = g.tcp.clone().unwrap_or_default();
                (tspose_devices::LinkConfig::Tcp { addr }, None)
            };
            tracing::info!(?link, crc = g.crc, "geocom source");
            let (listener, waker) = rt.wake_channel("geocom")?;
            let source = GeocomSource::spawn(g, link, Some(waker), emulator)?;
            if !source.wait_first(std::time::Duration::from_secs(3)) {
                tracing::warn!("geocom: no observation yet; ready anyway (the session keeps trying)");
            }
            rt.signal_ready();
            let clock = ClockMapper::new(config.clock);
            let mut handler = StationLoop {
                rt,
                source,
                station,
                clock,
            };
            let result = rt.run(
                &[tspose_node::Input {
                    name: "device",
                    listener: &listener,
                }],
                &mut handler,
            );
            let faults = handler.source.stop();
            // Errors the reader counted after the loop's last wake-up, in a last report.
            Counters::add(&rt.counters().errors, handler.source.take_errors());
            rt.publish_stats();
            let errors = handler.source.errors();
            if let Some(f) = faults {
                tracing::info!(
                    total = f.total(),
                    garbage = f.garbage,
                    bad_checksum = f.bad_checksum,
                    truncated = f.truncated,
                    late = f.late,
                    timeout = f.timeout,
                    lock_loss = f.lock_loss,
                    replies = f.replies,
                    device_errors = errors,
                    "station emulator: faults injected"
                );
            }
            result?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The station configs of the shipped launch files parse and validate.
    #[test]
    fn shipped_geocom_configs_are_valid() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../launch");
        let mut n = 0;
        for file in ["emulated.toml", "hardware.example.toml"] {
            let text = std::fs::read_to_string(dir.join(file)).unwrap();
            let doc: toml::Table = toml::from_str(&text).unwrap();
            for svc in doc["service"].as_array().unwrap() {
                if svc["kind"].as_str() != Some("station") {
                    continue;
                }
                let config: StationConfig = svc["config"].clone().try_into().unwrap();
                assert_eq!(config.source, StationSourceKind::Geocom);
                config.geocom.unwrap().validate().unwrap();
                n += 1;
            }
        }
        assert_eq!(n, 2);
        let bad: Result<StationConfig, _> =
            toml::from_str("source = \"geocom\"\n[geocom]\nbaud = 1234\nport = \"/dev/x\"\n");
        assert!(bad.unwrap().geocom.unwrap().validate().is_err());
        let both: StationConfig =
            toml::from_str("source = \"geocom\"\n[geocom]\nport = \"/dev/x\"\ntcp = \"h:1\"\n").unwrap();
        assert!(both.geocom.unwrap().validate().is_err());
    }
    use std::path::Path;

    #[test]
    fn sim_observations_follow_the_scene() {
        let scene = Scene::from_toml_str(
            "[trajectory]\nkind = \"static\"\nposition_m = [0.0, 20.0, 0.0]\n",
            "t",
            Path::new("."),
        )
        .unwrap();
        let mut src = SimStationSource::new(scene, 0, 0);
        let mut got = Vec::new();
        src.poll(1_000_000_000, &mut |m| got.push(m));
        assert_eq!(got.len(), 20);
        let m = got[3];
        assert!((m.hz_rad - std::f64::consts::FRAC_PI_2).abs() < 3e-5);
        assert!((m.slope_distance_m - 20.0).abs() < 0.006);
        assert_eq!(
            m.device_time_ns, 150_000_000,
            "device clock = scene time by default"
        );
    }
}
