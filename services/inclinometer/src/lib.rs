//! The inclinometer service: publishes (η, θ) samples on `tilt`. Sources: `sim`.

use serde::{Deserialize, Serialize};
use tspose_ipc_types::{TiltSample, stage, tilt_flags, topic};
use tspose_node::{
    Counters, EventHandler, Flow, NodeError, Publisher, Runtime, ServiceContext, monotonic_ns,
};
use tspose_sim::{Scene, Schedule};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TiltSourceKind {
    Sim,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InclinometerConfig {
    pub source: TiltSourceKind,
}

#[derive(Debug, thiserror::Error)]
pub enum InclinometerError {
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Node(#[from] NodeError),
    #[error(transparent)]
    Scene(#[from] tspose_sim::SceneError),
}

/// A source of tilt samples.
pub trait TiltSource {
    fn next_due_ns(&mut self) -> Option<u64>;
    /// The samples available at `now_ns`, oldest first.
    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(TiltSample));
}

pub struct SimTiltSource {
    scene: Scene,
    schedule: Schedule,
    next_k: u64,
}

impl SimTiltSource {
    pub fn new(scene: Scene, epoch_ns: u64, now_ns: u64) -> Self {
        let schedule = Schedule::new(
            epoch_ns,
            scene.inclinometer.rate_hz,
            scene.inclinometer.latency_ms * 1e-3,
        );
        let next_k = schedule.next_after(now_ns);
        Self {
            scene,
            schedule,
            next_k,
        }
    }
}

impl TiltSource for SimTiltSource {
    fn next_due_ns(&mut self) -> Option<u64> {
        Some(self.schedule.due_ns(self.next_k))
    }

    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(TiltSample)) {
        while self.schedule.due_ns(self.next_k) <= now_ns {
            let k = self.next_k;
            self.next_k += 1;
            let s = self.scene.tilt_sample(k, self.schedule.scene_time_s(k));
            let mut msg = TiltSample {
                sequence: k + 1,
                time_ns: self.schedule.time_ns(k),
                receive_time_ns: now_ns,
                eta_rad: s.reading.eta_rad,
                theta_rad: s.reading.theta_rad,
                temperature_c: f64::NAN,
                flags: if s.out_of_range {
                    tilt_flags::OUT_OF_RANGE
                } else {
                    tilt_flags::VALID
                },
                ..TiltSample::default()
            };
            msg.trail.stamp(stage::ACQUIRED, now_ns);
            emit(msg);
        }
    }
}

struct TiltLoop<'a, S: TiltSource> {
    rt: &'a Runtime,
    source: S,
    tilt: Publisher<TiltSample>,
}

impl<S: TiltSource> EventHandler for TiltLoop<'_, S> {
    fn next_deadline_ns(&mut self) -> Option<u64> {
        self.source.next_due_ns()
    }
    fn on_deadline(&mut self, now_ns: u64) -> Flow {
        let (counters, tilt) = (self.rt.counters(), &self.tilt);
        self.source.poll(now_ns, &mut |msg| {
            Counters::add(&counters.processed, 1);
            if let Err(e) = tilt.publish(counters, stage::SOURCE_PUBLISHED, msg) {
                Counters::add(&counters.errors, 1);
                tracing::warn!("{e}");
            }
        });
        Flow::Continue
    }
}

pub fn run(rt: &Runtime, ctx: &ServiceContext) -> Result<(), InclinometerError> {
    let config: InclinometerConfig = ctx.config().map_err(InclinometerError::Config)?;
    let tilt = rt.publisher::<TiltSample>(topic::TILT)?;
    match config.source {
        TiltSourceKind::Sim => {
            let path = ctx
                .scene_path
                .as_ref()
                .ok_or_else(|| InclinometerError::Config("source `sim` needs a scene".into()))?;
            let source = SimTiltSource::new(Scene::load(path)?, ctx.epoch_ns, monotonic_ns());
            rt.signal_ready();
            rt.run(&[], &mut TiltLoop { rt, source, tilt })?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn sim_samples_arrive_after_their_latency() {
        let scene = Scene::from_toml_str(
            "[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n[inclinometer]\nrate_hz = 10\nlatency_ms = 20\n",
            "t",
            Path::new("."),
        )
        .unwrap();
        let mut src = SimTiltSource::new(scene, 0, 0);
        let mut got = Vec::new();
        src.poll(19_999_999, &mut |m| got.push(m));
        assert!(got.is_empty());
        src.poll(120_000_000, &mut |m| got.push(m));
        assert_eq!(got.len(), 2);
        assert_eq!(
            (got[0].sequence, got[0].time_ns, got[1].time_ns),
            (1, 0, 100_000_000)
        );
        assert_eq!(got[0].flags, tilt_flags::VALID);
    }
}
