//! The inclinometer service: publishes (η, θ) samples on `tilt`. Sources: `sim`.

use serde::{Deserialize, Serialize};
use tspose_clock::{ClockConfig, ClockMapper};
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
    /// How measurement times are obtained (device clock mapping or receive time − latency).
    #[serde(default)]
    pub clock: ClockConfig,
    /// The sensor's filter delay: a reading shows the tilt of this long before its stamp.
    #[serde(default)]
    pub filter_delay_ms: f64,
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

impl SimTiltSource {
    fn arrival_ns(&self, k: u64) -> u64 {
        self.schedule.due_ns(k) + self.scene.inclinometer.transport.delay_ns(self.scene.seed, 2, k)
    }
}

impl TiltSource for SimTiltSource {
    fn next_due_ns(&mut self) -> Option<u64> {
        Some(self.arrival_ns(self.next_k))
    }

    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(TiltSample)) {
        while self.arrival_ns(self.next_k) <= now_ns {
            let k = self.next_k;
            self.next_k += 1;
            let t_s = self.schedule.scene_time_s(k);
            let s = self.scene.tilt_sample(k, t_s);
            let mut msg = TiltSample {
                sequence: k + 1,
                device_time_ns: self.scene.inclinometer.clock.device_ns(t_s),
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
    clock: ClockMapper,
    filter_delay_ns: u64,
}

impl<S: TiltSource> EventHandler for TiltLoop<'_, S> {
    fn next_deadline_ns(&mut self) -> Option<u64> {
        self.source.next_due_ns()
    }
    fn on_deadline(&mut self, now_ns: u64) -> Flow {
        let (counters, tilt, clock, delay) = (
            self.rt.counters(),
            &self.tilt,
            &mut self.clock,
            self.filter_delay_ns,
        );
        self.source.poll(now_ns, &mut |mut msg| {
            let mapped = clock.map(msg.device_time_ns, msg.receive_time_ns);
            msg.time_ns = mapped.host_ns.saturating_sub(delay);
            if mapped.relocking {
                msg.flags |= tilt_flags::CLOCK_RELOCKED;
            }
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
            let clock = ClockMapper::new(config.clock);
            let filter_delay_ns = (config.filter_delay_ms.max(0.0) * 1e6) as u64;
            rt.run(
                &[],
                &mut TiltLoop {
                    rt,
                    source,
                    tilt,
                    clock,
                    filter_delay_ns,
                },
            )?;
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
            (got[0].sequence, got[0].device_time_ns, got[1].device_time_ns),
            (1, 0, 100_000_000)
        );
        assert_eq!(got[0].flags, tilt_flags::VALID);
    }
}
