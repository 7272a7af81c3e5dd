//! The service registry: every kind of service a launch file can name, with its typed
//! config, its validation, the topics it publishes and subscribes, its start order and its
//! entry point. `tspose run` checks every service's config here before any process starts;
//! `tspose service` runs one. Simulated sources are chosen here and injected into the
//! production services (which never depend on the simulator).

use anyhow::{Context, Result, anyhow};
use serde::de::DeserializeOwned;
use tspose_ipc_types::topic;
use tspose_node::source::run_service;
use tspose_node::{Runtime, ServiceContext};
use tspose_sim::Scene;

/// What a service reads and writes (the launcher's accounting and the graph check use it).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Ports {
    pub publishes: Vec<String>,
    pub subscribes: Vec<String>,
}

impl Ports {
    fn new(publishes: &[&str], subscribes: &[&str]) -> Self {
        Self {
            publishes: publishes.iter().map(|t| t.to_string()).collect(),
            subscribes: subscribes.iter().map(|t| t.to_string()).collect(),
        }
    }
}

/// One kind of service.
pub struct Kind<C> {
    pub name: &'static str,
    /// Start order: lower starts first (emulators, then consumers before producers, so that
    /// no early sample is lost); stopping goes the other way.
    pub start_rank: u8,
    /// The input that paces the service, which `wait = "predictive"` polls for.
    pub paced_by: Option<&'static str>,
    /// Checks a parsed config against its context; the ports it will open.
    pub check: fn(&C, &ServiceContext) -> Result<Ports>,
    pub run: fn(&Runtime, &ServiceContext, C) -> Result<()>,
}

/// The type-erased registry entry.
pub trait ServiceKind: Sync {
    fn name(&self) -> &'static str;
    fn start_rank(&self) -> u8;
    fn paced_by(&self) -> Option<&'static str>;
    /// Parses (unknown keys are errors) and checks the service's config.
    fn check(&self, ctx: &ServiceContext) -> Result<Ports>;
    fn run(&self, rt: &Runtime, ctx: &ServiceContext) -> Result<()>;
}

fn parse<C: DeserializeOwned>(ctx: &ServiceContext) -> Result<C> {
    ctx.config::<C>().map_err(anyhow::Error::msg)
}

impl<C: DeserializeOwned + Sync> ServiceKind for Kind<C> {
    fn name(&self) -> &'static str {
        self.name
    }
    fn start_rank(&self) -> u8 {
        self.start_rank
    }
    fn paced_by(&self) -> Option<&'static str> {
        self.paced_by
    }
    fn check(&self, ctx: &ServiceContext) -> Result<Ports> {
        let config = parse::<C>(ctx)?;
        (self.check)(&config, ctx)
    }
    fn run(&self, rt: &Runtime, ctx: &ServiceContext) -> Result<()> {
        let config = parse::<C>(ctx)?;
        (self.check)(&config, ctx)?;
        (self.run)(rt, ctx, config)
    }
}

/// The launch file's scene (its relative paths against the launch file's directory).
fn scene(ctx: &ServiceContext) -> Result<Scene> {
    let path = ctx
        .scene_path
        .as_ref()
        .ok_or_else(|| anyhow!("a simulated source needs the launch file's [scene]"))?;
    Ok(Scene::load_relative_to(path, &ctx.base_dir)?)
}

fn needs_scene(ctx: &ServiceContext) -> Result<()> {
    scene(ctx).map(|_| ())
}

use tspose_camera::{CameraConfig, CameraSourceKind};
use tspose_foxglove::FoxgloveConfig;
use tspose_fusion::FusionConfig;
use tspose_inclinometer::{InclinometerConfig, TiltSourceKind};
use tspose_ros2::Ros2Config;
use tspose_sim::emulators::service::EmulatorConfig;
use tspose_spot::SpotServiceConfig;
use tspose_station::{StationConfig, StationSourceKind};
use tspose_zenoh::ZenohConfig;

static CAMERA: Kind<CameraConfig> = Kind {
    name: "camera",
    start_rank: 4,
    paced_by: None,
    check: |c, ctx| {
        c.validate().map_err(anyhow::Error::msg)?;
        Ok(match c.source {
            CameraSourceKind::Sim => {
                scene(ctx)?.true_calibration()?;
                Ports::new(&[topic::FRAMES, topic::TRUTH], &[])
            }
            CameraSourceKind::Genicam if !tspose_camera::GENICAM_BUILT => {
                return Err(anyhow!(tspose_camera::GENICAM_MISSING));
            }
            CameraSourceKind::Genicam => Ports::new(&[topic::FRAMES], &[]),
        })
    },
    run: |rt, ctx, c| {
        match c.source {
            CameraSourceKind::Sim => {
                let mut source =
                    tspose_sim::SimFrameSource::new(scene(ctx)?, ctx.epoch_ns, tspose_node::monotonic_ns())?;
                tspose_camera::run(rt, &c, &mut source)?;
            }
            CameraSourceKind::Genicam => {
                let mut source = tspose_camera::device_source(rt, &c)?;
                tspose_camera::run(rt, &c, source.as_mut())?;
            }
        }
        Ok(())
    },
};

static SPOT: Kind<SpotServiceConfig> = Kind {
    name: "spot",
    start_rank: 2,
    paced_by: Some(topic::FRAMES),
    check: |c, _| {
        c.detector.validate().map_err(anyhow::Error::msg)?;
        Ok(Ports::new(&[topic::SPOT], &[topic::FRAMES]))
    },
    run: |rt, _, c| Ok(tspose_spot::run(rt, &c)?),
};

static INCLINOMETER: Kind<InclinometerConfig> = Kind {
    name: "inclinometer",
    start_rank: 3,
    paced_by: None,
    check: |c, ctx| {
        c.validate().map_err(anyhow::Error::msg)?;
        if c.source == TiltSourceKind::Sim {
            needs_scene(ctx)?;
        }
        Ok(Ports::new(&[topic::TILT], &[]))
    },
    run: |rt, ctx, c| {
        match c.source {
            TiltSourceKind::Sim => {
                let mut source =
                    tspose_sim::SimTiltSource::new(scene(ctx)?, ctx.epoch_ns, tspose_node::monotonic_ns());
                run_service(rt, &c, &mut source)?;
            }
            TiltSourceKind::Hca | TiltSourceKind::Nivel => {
                let mut source = tspose_inclinometer::device_source(rt, &c)?;
                run_service(rt, &c, &mut source)?;
            }
        }
        Ok(())
    },
};

static STATION: Kind<StationConfig> = Kind {
    name: "station",
    start_rank: 3,
    paced_by: None,
    check: |c, ctx| {
        c.validate().map_err(anyhow::Error::msg)?;
        if c.source == StationSourceKind::Sim {
            needs_scene(ctx)?;
        }
        Ok(Ports::new(&[topic::STATION], &[]))
    },
    run: |rt, ctx, c| {
        match c.source {
            StationSourceKind::Sim => {
                let mut source =
                    tspose_sim::SimStationSource::new(scene(ctx)?, ctx.epoch_ns, tspose_node::monotonic_ns());
                run_service(rt, &c, &mut source)?;
            }
            StationSourceKind::Geocom => {
                let mut source = tspose_station::device_source(rt, &c)?;
                run_service(rt, &c, &mut source)?;
            }
        }
        Ok(())
    },
};

static FUSION: Kind<FusionConfig> = Kind {
    name: "fusion",
    start_rank: 1,
    paced_by: Some(topic::SPOT),
    check: |c, ctx| {
        c.validate(ctx)?;
        ctx.topics.get(&c.output_topic)?;
        Ok(Ports {
            publishes: vec![c.output_topic.clone()],
            subscribes: [topic::SPOT, topic::TILT, topic::STATION]
                .map(String::from)
                .to_vec(),
        })
    },
    run: |rt, ctx, c| Ok(tspose_fusion::run(rt, ctx, c)?),
};

static FOXGLOVE: Kind<FoxgloveConfig> = Kind {
    name: "foxglove",
    // A consumer: up before the producers, like fusion.
    start_rank: 1,
    paced_by: None,
    check: |c, _| {
        c.validate().map_err(anyhow::Error::msg)?;
        Ok(Ports::new(&[], &tspose_foxglove::SUBSCRIBES))
    },
    run: |rt, ctx, c| Ok(tspose_foxglove::run(rt, ctx, c)?),
};

static ZENOH: Kind<ZenohConfig> = Kind {
    name: "zenoh",
    // Publishing: a consumer, up before the producers; subscribing: a source of its own.
    start_rank: 1,
    paced_by: None,
    check: |c, ctx| {
        c.validate(ctx)?;
        let topics: Vec<&str> = c.topics.iter().map(String::as_str).collect();
        Ok(match c.direction {
            tspose_zenoh::Direction::Publish => Ports::new(&[], &topics),
            // Into another instance: nothing of this one's graph.
            tspose_zenoh::Direction::Subscribe if c.local_instance(ctx) != ctx.instance => Ports::default(),
            tspose_zenoh::Direction::Subscribe => Ports::new(&topics, &[]),
        })
    },
    run: |rt, ctx, c| Ok(tspose_zenoh::run(rt, ctx, c)?),
};

static ROS2: Kind<Ros2Config> = Kind {
    name: "ros2",
    start_rank: 1,
    paced_by: None,
    check: |c, ctx| {
        c.validate(ctx)?;
        Ok(Ports::new(&[], &[c.input_topic.as_str()]))
    },
    run: |rt, ctx, c| Ok(tspose_ros2::run(rt, ctx, c)?),
};

static EMULATOR: Kind<EmulatorConfig> = Kind {
    name: "emulator",
    start_rank: 0,
    paced_by: None,
    check: |c, ctx| {
        c.validate().map_err(anyhow::Error::msg)?;
        tspose_sim::emulators::service::unemulated_faults(c.device, &scene(ctx)?)
            .map_err(anyhow::Error::msg)?;
        Ok(Ports::default())
    },
    run: |rt, ctx, c| Ok(tspose_sim::emulators::service::run(rt, ctx, &c)?),
};

/// Every kind of service.
pub static KINDS: [&dyn ServiceKind; 9] = [
    &CAMERA,
    &SPOT,
    &INCLINOMETER,
    &STATION,
    &FUSION,
    &FOXGLOVE,
    &ZENOH,
    &ROS2,
    &EMULATOR,
];

/// The kind of this name.
pub fn kind(name: &str) -> Result<&'static dyn ServiceKind> {
    KINDS.iter().copied().find(|k| k.name() == name).with_context(|| {
        format!(
            "unknown service kind `{name}` (known: {})",
            KINDS.iter().map(|k| k.name()).collect::<Vec<_>>().join(", ")
        )
    })
}
