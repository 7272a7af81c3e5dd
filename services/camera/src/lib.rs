//! The camera service: acquires Mono8 frames and publishes them zero-copy on `frames` (the
//! pixels are written straight into the loaned shared-memory slice). Sources: `sim` (rendered
//! from the scene; the ground truth goes out on `truth`) and `genicam` (a GigE Vision / USB3
//! Vision camera through Aravis; cargo feature `genicam`, see [`genicam`]).

pub mod genicam;

use serde::{Deserialize, Serialize};
use tspose_ipc_types::{FrameHeader, Truth, pixel_format, stage, topic};
use tspose_model::{Calibration, observe};
use tspose_node::{Counters, EventHandler, Flow, NodeError, Runtime, ServiceContext, monotonic_ns};
use tspose_sim::{FrameRenderer, Scene, Schedule};
use tspose_time as clock;
use tspose_time::{ClockConfig, ClockMapper};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraSourceKind {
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

#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Node(#[from] NodeError),
    #[error(transparent)]
    Scene(#[from] tspose_sim::SceneError),
}

/// One frame a source wants published.
pub trait FrameSource {
    /// Sensor size in pixels.
    fn size(&self) -> (u32, u32);
    /// When the next frame is complete in host memory (CLOCK_MONOTONIC ns).
    fn next_due_ns(&mut self) -> Option<u64>;
    /// Writes the next frame into `pixels` (exactly width·height bytes) and its header;
    /// returns the ground truth when the source knows it.
    fn fill(&mut self, header: &mut FrameHeader, pixels: &mut [u8], counters: &Counters) -> Option<Truth>;
    /// Whether a frame is there to [`Self::fill`] (a device source may have been woken for
    /// errors only).
    fn ready(&mut self) -> bool {
        true
    }
    /// Device errors (incomplete or lost frames) since the last call.
    fn take_errors(&mut self) -> u64 {
        0
    }
}

/// Frames rendered from the simulated scene.
pub struct SimFrameSource {
    scene: Scene,
    calibration: Calibration,
    renderer: FrameRenderer,
    schedule: Schedule,
    next_k: u64,
}

impl SimFrameSource {
    pub fn new(scene: Scene, epoch_ns: u64, now_ns: u64) -> Result<Self, CameraError> {
        let calibration = scene.true_calibration()?;
        let c = calibration.camera();
        let renderer = FrameRenderer::new(
            c.width_px as usize,
            c.height_px as usize,
            &scene.camera,
            scene.seed,
        );
        let latency_s = scene.camera.exposure_us * 0.5e-6 + scene.camera.readout_latency_ms * 1e-3;
        let schedule = Schedule::new(epoch_ns, scene.camera.fps, latency_s);
        let next_k = schedule.next_after(now_ns);
        Ok(Self {
            scene,
            calibration,
            renderer,
            schedule,
            next_k,
        })
    }
}

impl FrameSource for SimFrameSource {
    fn size(&self) -> (u32, u32) {
        let c = self.calibration.camera();
        (c.width_px, c.height_px)
    }

    fn next_due_ns(&mut self) -> Option<u64> {
        Some(
            self.schedule.due_ns(self.next_k)
                + self
                    .scene
                    .camera
                    .transport
                    .delay_ns(self.scene.seed, 1, self.next_k),
        )
    }

    fn fill(&mut self, header: &mut FrameHeader, pixels: &mut [u8], counters: &Counters) -> Option<Truth> {
        let k = self.next_k;
        self.next_k += 1;
        let t_s = self.schedule.scene_time_s(k);
        let truth = self.scene.truth(t_s);
        let spot = observe(&truth.pose, &self.calibration)
            .ok()
            .map(|o| (o.spot.u_px, o.spot.v_px));
        let cpu0 = clock::thread_cpu_ns();
        self.renderer.render(k, spot, pixels);
        Counters::add(&counters.sim_cpu_ns, clock::thread_cpu_ns().saturating_sub(cpu0));
        let (w, h) = self.size();
        *header = FrameHeader {
            sequence: k + 1,
            device_time_ns: self
                .scene
                .camera
                .clock
                .device_ns(t_s - self.scene.camera.exposure_us * 0.5e-6),
            width_px: w,
            height_px: h,
            stride_bytes: w,
            pixel_format: pixel_format::MONO8,
            exposure_us: self.scene.camera.exposure_us as f32,
            ..FrameHeader::default()
        };
        header.trail.stamp(stage::ACQUIRED, monotonic_ns());
        let p = truth.pose;
        Some(Truth {
            frame_sequence: k + 1,
            time_ns: self.schedule.time_ns(k),
            position_m: [p.position_m.x, p.position_m.y, p.position_m.z],
            roll_rad: p.roll_rad,
            pitch_rad: p.pitch_rad,
            yaw_rad: p.yaw_rad,
            spot_u_px: spot.map_or(f64::NAN, |s| s.0),
            spot_v_px: spot.map_or(f64::NAN, |s| s.1),
        })
    }
}

struct CameraLoop<'a, S: FrameSource> {
    rt: &'a Runtime,
    source: S,
    frames: tspose_node::FramePublisher,
    /// Only sources that know the ground truth publish it.
    truth: Option<tspose_node::Publisher<Truth>>,
    clock: ClockMapper,
}

impl<S: FrameSource> EventHandler for CameraLoop<'_, S> {
    fn next_deadline_ns(&mut self) -> Option<u64> {
        self.source.next_due_ns()
    }

    fn on_input(&mut self, _input: &str) -> Flow {
        // A device reader woke the loop: the frames are published from `on_deadline` (the
        // source says they are due now); only the errors are taken here.
        Counters::add(&self.rt.counters().errors, self.source.take_errors());
        Flow::Continue
    }

    fn on_deadline(&mut self, _now_ns: u64) -> Flow {
        let counters = self.rt.counters();
        Counters::add(&counters.errors, self.source.take_errors());
        if !self.source.ready() {
            return Flow::Continue;
        }
        let (w, h) = self.source.size();
        let len = w as usize * h as usize;
        let mut truth = None;
        let (source, clock) = (&mut self.source, &mut self.clock);
        let sent = self.frames.publish(counters, len, |header, pixels| {
            truth = source.fill(header, pixels, counters);
            // The device stamps the exposure start; the frame measures its middle.
            let start = clock.map(header.device_time_ns, header.trail.stamps_ns[stage::ACQUIRED]);
            header.exposure_mid_time_ns = start.host_ns + (f64::from(header.exposure_us) * 500.0) as u64;
            true
        });
        match sent {
            Ok(_) => Counters::add(&counters.processed, 1),
            Err(e) => {
                Counters::add(&counters.errors, 1);
                tracing::warn!("frame not sent: {e}");
            }
        }
        if let (Some(t), Some(p)) = (truth, &self.truth)
            && let Err(e) = p.send(t)
        {
            tracing::debug!("truth not sent: {e}");
        }
        Flow::Continue
    }
}

pub fn run(rt: &Runtime, ctx: &ServiceContext) -> Result<(), CameraError> {
    let config: CameraConfig = ctx.config().map_err(CameraError::Config)?;
    match config.source {
        CameraSourceKind::Sim => {
            let path = ctx
                .scene_path
                .as_ref()
                .ok_or_else(|| CameraError::Config("source `sim` needs a scene".into()))?;
            let source = SimFrameSource::new(Scene::load(path)?, ctx.epoch_ns, monotonic_ns())?;
            let (w, h) = source.size();
            let frames = rt.frame_publisher(w as usize * h as usize)?;
            let truth = Some(rt.publisher::<Truth>(topic::TRUTH)?);
            rt.signal_ready();
            let clock = ClockMapper::new(config.clock);
            rt.run(
                &[],
                &mut CameraLoop {
                    rt,
                    source,
                    frames,
                    truth,
                    clock,
                },
            )?;
        }
        CameraSourceKind::Genicam => run_genicam(rt, &config)?,
    }
    Ok(())
}

#[cfg(not(feature = "genicam"))]
fn run_genicam(_rt: &Runtime, _config: &CameraConfig) -> Result<(), CameraError> {
    Err(CameraError::Config(
        "source `genicam` needs tspose built with the cargo feature `genicam` \
         (`cargo build -p tspose --features genicam`; Debian libaravis-dev, libusb-1.0-0-dev)"
            .into(),
    ))
}

#[cfg(feature = "genicam")]
fn run_genicam(rt: &Runtime, config: &CameraConfig) -> Result<(), CameraError> {
    let g = config
        .genicam
        .clone()
        .ok_or_else(|| CameraError::Config("source `genicam` needs a `genicam` table".into()))?;
    let (listener, waker) = rt.wake_channel("genicam")?;
    let source = genicam::GenicamFrameSource::open(&g, Some(waker))?;
    let (w, h) = source.size();
    let frames = rt.frame_publisher(w as usize * h as usize)?;
    if !source.wait_first(std::time::Duration::from_secs(3)) {
        tracing::warn!("genicam: no frame yet; ready anyway (a triggered camera waits for its trigger)");
    }
    rt.signal_ready();
    let mut handler = CameraLoop {
        rt,
        source,
        frames,
        truth: None,
        clock: ClockMapper::new(config.clock),
    };
    let result = rt.run(
        &[tspose_node::Input {
            name: "device",
            listener: &listener,
        }],
        &mut handler,
    );
    handler.source.stop();
    // Errors the reader counted after the loop's last wake-up, in a last report.
    Counters::add(&rt.counters().errors, handler.source.take_errors());
    rt.publish_stats();
    let (completed, failures, underruns) = handler.source.statistics();
    tracing::info!(
        camera = handler.source.model(),
        frames = handler.source.produced(),
        errors = handler.source.errors(),
        completed,
        failures,
        underruns,
        "genicam source stopped"
    );
    result?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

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

    #[test]
    fn sim_source_renders_the_spot_where_the_model_puts_it() {
        let scene = Scene::from_toml_str(
            "[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n",
            "t",
            Path::new("."),
        )
        .unwrap();
        let mut src = SimFrameSource::new(scene, 1_000_000_000, 1_000_000_000).unwrap();
        assert_eq!(src.next_due_ns(), Some(1_000_000_000 + 2_000_000));
        let mut header = FrameHeader::default();
        let mut pixels = vec![0u8; 1280 * 1024];
        let truth = src.fill(&mut header, &mut pixels, &Counters::default()).unwrap();
        assert_eq!(
            (header.sequence, header.width_px, header.stride_bytes),
            (1, 1280, 1280)
        );
        let (u, v) = (truth.spot_u_px.round() as usize, truth.spot_v_px.round() as usize);
        assert!(pixels[v * 1280 + u] > 80, "spot drawn at the truth pixel");
        assert_eq!(src.next_due_ns(), Some(1_000_000_000 + 12_000_000));
    }
}
