//! What the launcher hands a service process: instance, name, the run's epoch, the scene file
//! (for simulated sources), the topic sizes and the service's own config table.

use crate::topics::TopicsConfig;
use serde::de::DeserializeOwned;
use std::path::PathBuf;

#[derive(Debug, Clone)]
pub struct ServiceContext {
    pub instance: String,
    /// The service's name in the launch file (also its iceoryx2 node name suffix).
    pub name: String,
    /// CLOCK_MONOTONIC ns of scene time 0, shared by every process of the run.
    pub epoch_ns: u64,
    /// The scene file simulated sources read.
    pub scene_path: Option<PathBuf>,
    /// Directory relative paths in the config are resolved against (the launch file's).
    pub base_dir: PathBuf,
    pub topics: TopicsConfig,
    /// The `[service.config]` table of the launch file.
    pub config: toml::Table,
}

impl ServiceContext {
    /// The service's config table as its typed config (unknown keys are errors).
    pub fn config<T: DeserializeOwned>(&self) -> Result<T, String> {
        toml::Value::Table(self.config.clone())
            .try_into()
            .map_err(|e: toml::de::Error| format!("service `{}` config: {}", self.name, e.message()))
    }

    pub fn resolve(&self, path: &str) -> PathBuf {
        self.base_dir.join(path)
    }
}
