//! `tspose service --spec FILE`: runs one service in this process (started by the launcher).

use crate::launchfile::ServiceSpec;
use anyhow::{Context, Result};
use std::path::PathBuf;
use tspose_node::{Runtime, ServiceContext};

#[derive(clap::Args)]
pub struct ServiceArgs {
    /// The service spec the launcher wrote.
    #[arg(long)]
    spec: PathBuf,
    /// Restarts before this life (for the health message).
    #[arg(long, default_value_t = 0)]
    restarts: u32,
}

pub fn run(args: &ServiceArgs) -> Result<()> {
    let text = std::fs::read_to_string(&args.spec)
        .with_context(|| format!("cannot read {}", args.spec.display()))?;
    let spec: ServiceSpec =
        toml::from_str(&text).with_context(|| format!("service spec {}", args.spec.display()))?;
    let ctx = ServiceContext {
        instance: spec.instance.clone(),
        name: spec.name.clone(),
        epoch_ns: spec.epoch_ns,
        scene_path: spec.scene.clone(),
        base_dir: spec.base_dir.clone(),
        topics: spec.topics.clone(),
        config: spec.config.clone(),
    };
    let kind = crate::registry::kind(&spec.kind)?;
    // Before any thread starts: they all inherit it.
    if let Some(cpus) = &spec.cpus {
        tspose_node::affinity::pin_to(cpus).with_context(|| format!("service {}", spec.name))?;
    }
    let rt = Runtime::new(&spec.instance, &spec.name, spec.topics.clone())?;
    rt.set_restarts(args.restarts);
    rt.set_wait_mode(spec.wait);
    let result = kind.run(&rt, &ctx);
    if let Err(e) = &result {
        rt.report_failure(&format!("{e:#}"));
    }
    result
}
