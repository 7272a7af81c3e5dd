//! Launch files: the services of one pipeline, their configs, restart policies, the topic
//! sizes and the simulated scene.

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tspose_node::TopicsConfig;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ServiceKind {
    Camera,
    Spot,
    Inclinometer,
    Station,
    Fusion,
}

impl ServiceKind {
    /// Consumers start before producers so that no early sample is lost.
    pub fn start_rank(self) -> u8 {
        match self {
            Self::Fusion => 0,
            Self::Spot => 1,
            Self::Inclinometer | Self::Station => 2,
            Self::Camera => 3,
        }
    }

    /// The topics a service of this kind publishes and subscribes (besides `stats`, which
    /// every service publishes): the launcher's plan reads them. The seam the service
    /// registry replaces.
    pub fn ports(self) -> (Vec<String>, Vec<String>) {
        use tspose_ipc_types::topic::{FRAMES, POSE, SPOT, STATION, TILT, TRUTH};
        let (publishes, subscribes): (&[&str], &[&str]) = match self {
            Self::Camera => (&[FRAMES, TRUTH], &[]),
            Self::Spot => (&[SPOT], &[FRAMES]),
            Self::Inclinometer => (&[TILT], &[]),
            Self::Station => (&[STATION], &[]),
            Self::Fusion => (&[POSE], &[SPOT, TILT, STATION]),
        };
        let owned = |topics: &[&str]| topics.iter().map(|t| t.to_string()).collect();
        (owned(publishes), owned(subscribes))
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    Never,
    #[default]
    OnFailure,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServiceEntry {
    pub name: String,
    pub kind: ServiceKind,
    #[serde(default)]
    pub restart: RestartPolicy,
    #[serde(default)]
    pub config: toml::Table,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RestartBackoff {
    pub initial_ms: u64,
    pub max_ms: u64,
    /// A process that ran this long resets the backoff.
    pub reset_after_s: f64,
}

impl Default for RestartBackoff {
    fn default() -> Self {
        Self {
            initial_ms: 100,
            max_ms: 5_000,
            reset_after_s: 10.0,
        }
    }
}

/// `[realtime]`: system settings held for the duration of a run.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RealtimeConfig {
    /// A PM QoS request on `/dev/cpu_dma_latency` (µs; 0: idle cores poll instead of
    /// sleeping deeply), so that event wake-ups do not pay the CPU's exit latency. Needs root;
    /// released when the launcher exits.
    pub cpu_dma_latency_us: Option<i32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LaunchFile {
    #[serde(default = "default_instance")]
    pub instance: String,
    /// The simulated scene (inline), for `source = "sim"` services.
    #[serde(default)]
    pub scene: Option<toml::Table>,
    #[serde(default)]
    pub topics: TopicsConfig,
    #[serde(default)]
    pub restart: RestartBackoff,
    /// Real-time tuning the launcher applies while the pipeline runs.
    #[serde(default)]
    pub realtime: RealtimeConfig,
    #[serde(rename = "service")]
    pub services: Vec<ServiceEntry>,
    #[serde(skip)]
    pub base_dir: PathBuf,
}

fn default_instance() -> String {
    "demo".into()
}

/// Instance names become part of service names: keep them to a safe alphabet.
pub fn check_instance(name: &str) -> Result<()> {
    if name.is_empty()
        || name.len() > 64
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        bail!("instance `{name}` must be 1–64 characters of [A-Za-z0-9_-]");
    }
    Ok(())
}

impl LaunchFile {
    pub fn load(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
        let mut lf: LaunchFile =
            toml::from_str(&text).map_err(|e| anyhow::anyhow!("launch file {}: {e}", path.display()))?;
        lf.base_dir = path
            .parent()
            .map_or_else(|| PathBuf::from("."), Path::to_path_buf);
        lf.validate()
            .with_context(|| format!("launch file {}", path.display()))?;
        Ok(lf)
    }

    fn validate(&self) -> Result<()> {
        check_instance(&self.instance)?;
        if self.services.is_empty() {
            bail!("no [[service]] entries");
        }
        let mut names = std::collections::HashSet::new();
        for s in &self.services {
            if !names.insert(&s.name) {
                bail!("service name `{}` appears twice", s.name);
            }
            check_instance(&s.name).with_context(|| format!("service name `{}`", s.name))?;
        }
        Ok(())
    }
}

/// What the launcher hands one service process (written to a file it reads at start).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServiceSpec {
    pub instance: String,
    pub name: String,
    pub kind: ServiceKind,
    pub epoch_ns: u64,
    pub scene: Option<PathBuf>,
    pub base_dir: PathBuf,
    pub topics: TopicsConfig,
    pub config: toml::Table,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_launch_files_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
        let mut n = 0;
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml")
                && path.file_name().is_some_and(|f| f != "Cargo.toml")
            {
                let lf = LaunchFile::load(&path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
                if let Some(scene) = &lf.scene {
                    let text = toml::to_string(scene).unwrap();
                    tspose_sim::Scene::from_toml_str(&text, "scene", dir).unwrap();
                }
                n += 1;
            }
        }
        assert!(n >= 1);
    }

    #[test]
    fn errors_name_the_problem() {
        let e = toml::from_str::<LaunchFile>("[[service]]\nname = \"a\"\nkind = \"laser\"\n").unwrap_err();
        assert!(e.to_string().contains("laser"), "{e}");
        let e =
            toml::from_str::<LaunchFile>("[[service]]\nname = \"a\"\nkind = \"spot\"\nrestrt = \"never\"\n")
                .unwrap_err();
        assert!(e.to_string().contains("restrt"), "{e}");
        assert!(check_instance("a/b").is_err());
        assert!(check_instance("demo-1_x").is_ok());
    }
}
