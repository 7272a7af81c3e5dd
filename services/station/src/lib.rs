//! The total-station service: publishes polar observations of the sensor's prism on
//! `station`. Sources: `sim`.

use serde::{Deserialize, Serialize};
use tspose_ipc_types::{StationObservation, stage, station_flags, topic};
use tspose_node::{
    Counters, EventHandler, Flow, NodeError, Publisher, Runtime, ServiceContext, monotonic_ns,
};
use tspose_sim::{Scene, Schedule};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StationSourceKind {
    Sim,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StationConfig {
    pub source: StationSourceKind,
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

impl StationSource for SimStationSource {
    fn next_due_ns(&mut self) -> Option<u64> {
        Some(self.schedule.due_ns(self.next_k))
    }

    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(StationObservation)) {
        while self.schedule.due_ns(self.next_k) <= now_ns {
            let k = self.next_k;
            self.next_k += 1;
            let s = self.scene.station_sample(k, self.schedule.scene_time_s(k));
            let mut msg = StationObservation {
                sequence: k + 1,
                time_ns: self.schedule.time_ns(k),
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
}

impl<S: StationSource> EventHandler for StationLoop<'_, S> {
    fn next_deadline_ns(&mut self) -> Option<u64> {
        self.source.next_due_ns()
    }
    fn on_deadline(&mut self, now_ns: u64) -> Flow {
        let (counters, station) = (self.rt.counters(), &self.station);
        self.source.poll(now_ns, &mut |msg| {
            Counters::add(&counters.processed, 1);
            if let Err(e) = station.publish(counters, stage::SOURCE_PUBLISHED, msg) {
                Counters::add(&counters.errors, 1);
                tracing::warn!("{e}");
            }
        });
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
            rt.run(&[], &mut StationLoop { rt, source, station })?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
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
        assert_eq!(m.time_ns, 150_000_000);
    }
}
