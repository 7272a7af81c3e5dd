//! The inclinometer service: publishes (η, θ) samples on `tilt`. Sources: `sim` (the scene's
//! model), `hca` (the binary `0x68` family of ±15°-class sensors) and `nivel` (Leica
//! Nivel210/220, near-level set-ups), each over a serial port or emulated (`emulate = true`).

pub mod device_source;

pub use device_source::{DeviceTiltSource, DriverSpec, HcaSourceConfig, NivelSourceConfig};

use serde::{Deserialize, Serialize};
use tspose_ipc_types::{TiltSample, stage, tilt_flags, topic};
use tspose_node::{
    Counters, EventHandler, Flow, NodeError, Publisher, Runtime, ServiceContext, monotonic_ns,
};
use tspose_sim::{Scene, Schedule};
use tspose_time::{ClockConfig, ClockMapper};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TiltSourceKind {
    Sim,
    Hca,
    Nivel,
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
    /// `source = "hca"`.
    #[serde(default)]
    pub hca: Option<HcaSourceConfig>,
    /// `source = "nivel"`.
    #[serde(default)]
    pub nivel: Option<NivelSourceConfig>,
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
    /// Device errors since the last call (counted in the service's stats).
    fn take_errors(&mut self) -> u64 {
        0
    }
    /// Samples lost inside the source (a full ring) since the last call.
    fn take_lost(&mut self) -> u64 {
        0
    }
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
    fn on_input(&mut self, _input: &str) -> Flow {
        self.on_deadline(monotonic_ns())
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
        Counters::add(&counters.errors, self.source.take_errors());
        Counters::add(&counters.lost_inputs, self.source.take_lost());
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
        TiltSourceKind::Hca | TiltSourceKind::Nivel => run_device(rt, ctx, &config, tilt)?,
    }
    Ok(())
}

fn emulator_scene(ctx: &ServiceContext) -> Result<Scene, InclinometerError> {
    let path = ctx
        .scene_path
        .as_ref()
        .ok_or_else(|| InclinometerError::Config("`emulate` needs a scene".into()))?;
    Ok(Scene::load(path)?)
}

/// `hca` and `nivel`: the link (or the emulator), the reader thread, the loop.
fn run_device(
    rt: &Runtime,
    ctx: &ServiceContext,
    config: &InclinometerConfig,
    tilt: Publisher<TiltSample>,
) -> Result<(), InclinometerError> {
    use tspose_sim::emulators::{hca as hca_emu, nivel as nivel_emu};
    let io = |e: std::io::Error| InclinometerError::Config(format!("cannot start the emulator: {e}"));
    let missing = |t: &str| InclinometerError::Config(format!("source `{t}` needs a [config.{t}] table"));
    let (spec, port, baud, ring, emulator) = match config.source {
        TiltSourceKind::Hca => {
            let h = config.hca.clone().ok_or_else(|| missing("hca"))?;
            let resolution = h.validate().map_err(InclinometerError::Config)?;
            tracing::info!(
                resolution_deg = resolution.deg(),
                angle_bytes = resolution.bytes,
                mode = ?h.mode,
                "hca inclinometer"
            );
            let emulator = if h.emulate {
                let mapping = h.mapping;
                let options = hca_emu::HcaOptions {
                    baud: h.baud,
                    address: h.address,
                    angle_bytes: resolution.bytes,
                    decimals: resolution.decimals,
                    to_device: Box::new(move |eta, theta| mapping.invert(eta, theta)),
                    auto_at_start: false,
                };
                Some(hca_emu::spawn_pty(emulator_scene(ctx)?, ctx.epoch_ns, options).map_err(io)?)
            } else {
                None
            };
            let port = h.port.clone();
            (
                DriverSpec::Hca(h.driver_config(resolution)),
                port,
                h.baud,
                h.ring_capacity,
                emulator,
            )
        }
        TiltSourceKind::Nivel | TiltSourceKind::Sim => {
            let n = config.nivel.clone().ok_or_else(|| missing("nivel"))?;
            n.validate().map_err(InclinometerError::Config)?;
            let emulator = if n.emulate {
                let mapping = n.mapping;
                let options = nivel_emu::NivelOptions {
                    baud: n.baud,
                    address: n.sensor_address.clone(),
                    range_mrad: n.range_mrad,
                    to_device: Box::new(move |eta, theta| mapping.invert(eta, theta)),
                };
                Some(nivel_emu::spawn_pty(emulator_scene(ctx)?, ctx.epoch_ns, options).map_err(io)?)
            } else {
                None
            };
            let port = n.port.clone();
            (
                DriverSpec::Nivel(n.driver_config()),
                port,
                n.baud,
                n.ring_capacity,
                emulator,
            )
        }
    };
    let path = match (&emulator, port) {
        (Some(e), _) => e.path().to_string(),
        (None, Some(p)) => p,
        (None, None) => return Err(InclinometerError::Config("no port".into())),
    };
    let link = tspose_devices::LinkConfig::Serial { path, baud };
    tracing::info!(?link, "inclinometer source");
    let (listener, waker) = rt.wake_channel("tilt")?;
    let source = DeviceTiltSource::spawn(spec, link, ring, Some(waker), emulator)?;
    if !source.wait_first(std::time::Duration::from_secs(3)) {
        tracing::warn!("inclinometer: no sample yet; ready anyway (the reader keeps trying)");
    }
    rt.signal_ready();
    let clock = ClockMapper::new(config.clock);
    let filter_delay_ns = (config.filter_delay_ms.max(0.0) * 1e6) as u64;
    let mut handler = TiltLoop {
        rt,
        source,
        tilt,
        clock,
        filter_delay_ns,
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
            replies = f.replies,
            device_errors = errors,
            "inclinometer emulator: faults injected"
        );
    }
    result?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The inclinometer configs of the shipped launch files parse and validate.
    #[test]
    fn shipped_device_configs_are_valid() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../launch");
        let mut n = 0;
        for file in ["emulated.toml", "hardware.example.toml"] {
            let text = std::fs::read_to_string(dir.join(file)).unwrap();
            let doc: toml::Table = toml::from_str(&text).unwrap();
            for svc in doc["service"].as_array().unwrap() {
                if svc["kind"].as_str() != Some("inclinometer") {
                    continue;
                }
                let config: InclinometerConfig = svc["config"].clone().try_into().unwrap();
                let res = config.hca.unwrap().validate().unwrap();
                assert_eq!(res.bytes, 4);
                n += 1;
            }
        }
        assert_eq!(n, 2);
        let nivel: InclinometerConfig =
            toml::from_str("source = \"nivel\"\n[nivel]\nport = \"/dev/x\"\nsensor_address = \"N3\"\n")
                .unwrap();
        nivel.nivel.unwrap().validate().unwrap();
        let bad: InclinometerConfig =
            toml::from_str("source = \"hca\"\n[hca]\nport = \"/dev/x\"\nresolution_deg = 0.5\n").unwrap();
        assert!(bad.hca.unwrap().validate().is_err());
        let bad: InclinometerConfig = toml::from_str(
            "source = \"hca\"\n[hca]\nport = \"/dev/x\"\nmapping = { eta = \"+x\", theta = \"-x\" }\n",
        )
        .unwrap();
        assert!(bad.hca.unwrap().validate().is_err());
    }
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
