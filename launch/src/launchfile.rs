//! Launch files: the services of one pipeline, their configs, restart policies, the topic
//! sizes and the simulated scene.

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tspose_node::{ServiceContext, TopicsConfig, WaitMode};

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
    /// A kind of the service registry (`camera`, `spot`, `inclinometer`, `station`, `fusion`,
    /// `foxglove`, `zenoh`, `ros2`, `emulator`).
    pub kind: String,
    #[serde(default)]
    pub restart: RestartPolicy,
    /// `event`, or `predictive` for a service with a paced input (spot, fusion).
    #[serde(default)]
    pub wait: WaitMode,
    /// The CPUs the service's process is kept to (all its threads); default: any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpus: Option<Vec<usize>>,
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
    /// The file it was read from (for messages).
    #[serde(skip)]
    pub path: PathBuf,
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
        lf.path = path.to_path_buf();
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
            let kind = crate::registry::kind(&s.kind).with_context(|| format!("service `{}`", s.name))?;
            if s.wait == WaitMode::Predictive && kind.paced_by().is_none() {
                bail!(
                    "service `{}` (kind {}): wait = \"predictive\" needs a paced input (kinds spot and fusion have one)",
                    s.name,
                    s.kind
                );
            }
            if let Some(cpus) = &s.cpus {
                tspose_node::affinity::check_cpus(cpus)
                    .with_context(|| format!("service `{}`: cpus = {cpus:?}", s.name))?;
            }
        }
        Ok(())
    }

    /// Every service's context as its process will see it: `${run_dir}` and `${instance}` in
    /// the config's strings expanded.
    pub fn contexts(
        &self,
        instance: &str,
        run_dir: &Path,
        epoch_ns: u64,
        scene: Option<PathBuf>,
    ) -> Vec<ServiceContext> {
        let base_dir = std::fs::canonicalize(&self.base_dir).unwrap_or_else(|_| self.base_dir.clone());
        self.services
            .iter()
            .map(|s| ServiceContext {
                instance: instance.to_string(),
                name: s.name.clone(),
                epoch_ns,
                scene_path: scene.clone(),
                base_dir: base_dir.clone(),
                topics: self.topics.clone(),
                config: expand(&s.config, instance, run_dir),
            })
            .collect()
    }

    /// Parses and checks every service's config (before any process starts): the first
    /// error names the file, the service, its kind and the key. Returns each service's ports.
    pub fn check_services(&self, contexts: &[ServiceContext]) -> Result<Vec<crate::registry::Ports>> {
        self.services
            .iter()
            .zip(contexts)
            .map(|(s, ctx)| {
                crate::registry::kind(&s.kind)?.check(ctx).with_context(|| {
                    format!(
                        "launch file {}: service `{}` (kind {})",
                        self.path.display(),
                        s.name,
                        s.kind
                    )
                })
            })
            .collect()
    }
}

/// `${run_dir}` and `${instance}` in every string of a config table.
fn expand(table: &toml::Table, instance: &str, run_dir: &Path) -> toml::Table {
    fn value(v: &toml::Value, instance: &str, run_dir: &str) -> toml::Value {
        match v {
            toml::Value::String(s) => {
                toml::Value::String(s.replace("${run_dir}", run_dir).replace("${instance}", instance))
            }
            toml::Value::Array(a) => {
                toml::Value::Array(a.iter().map(|x| value(x, instance, run_dir)).collect())
            }
            toml::Value::Table(t) => toml::Value::Table(
                t.iter()
                    .map(|(k, x)| (k.clone(), value(x, instance, run_dir)))
                    .collect(),
            ),
            other => other.clone(),
        }
    }
    let run_dir = run_dir.to_string_lossy();
    table
        .iter()
        .map(|(k, v)| (k.clone(), value(v, instance, &run_dir)))
        .collect()
}

/// What the launcher hands one service process (written to a file it reads at start).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServiceSpec {
    pub instance: String,
    pub name: String,
    pub kind: String,
    pub epoch_ns: u64,
    pub scene: Option<PathBuf>,
    pub base_dir: PathBuf,
    pub topics: TopicsConfig,
    #[serde(default)]
    pub wait: WaitMode,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpus: Option<Vec<usize>>,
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
                // Every service's config passes the registry's check, as `tspose run` does it.
                let scene_path =
                    std::env::temp_dir().join(format!("tspose-check-{}.toml", std::process::id()));
                let scene = lf.scene.as_ref().map(|s| {
                    std::fs::write(&scene_path, toml::to_string(s).unwrap()).unwrap();
                    scene_path.clone()
                });
                let contexts = lf.contexts("check", Path::new("/tmp/run"), 0, scene);
                let checked = lf.check_services(&contexts);
                let _ = std::fs::remove_file(&scene_path);
                match checked {
                    Ok(_) => {}
                    // A file naming a source this build lacks says which feature is missing.
                    Err(e)
                        if !tspose_camera::GENICAM_BUILT
                            && format!("{e:#}").contains("feature `genicam`") => {}
                    Err(e) => panic!("{}: {e:#}", path.display()),
                }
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
        let path = std::env::temp_dir().join(format!("tspose-kind-{}.toml", std::process::id()));
        std::fs::write(&path, "[[service]]\nname = \"a\"\nkind = \"laser\"\n").unwrap();
        let e = format!("{:#}", LaunchFile::load(&path).unwrap_err());
        let _ = std::fs::remove_file(&path);
        assert!(
            e.contains("laser") && e.contains("emulator") && e.contains("service `a`"),
            "{e}"
        );
        let e =
            toml::from_str::<LaunchFile>("[[service]]\nname = \"a\"\nkind = \"spot\"\nrestrt = \"never\"\n")
                .unwrap_err();
        assert!(e.to_string().contains("restrt"), "{e}");
        std::fs::write(
            &path,
            "[[service]]\nname = \"cam\"\nkind = \"camera\"\nwait = \"predictive\"\n",
        )
        .unwrap();
        let e = format!("{:#}", LaunchFile::load(&path).unwrap_err());
        assert!(e.contains("paced input") && e.contains("service `cam`"), "{e}");
        let e = toml::from_str::<LaunchFile>("[[service]]\nname = \"a\"\nkind = \"spot\"\nwait = \"poll\"\n")
            .unwrap_err();
        assert!(e.to_string().contains("poll"), "{e}");
        std::fs::write(
            &path,
            "[[service]]\nname = \"s\"\nkind = \"spot\"\ncpus = [4095]\n",
        )
        .unwrap();
        let e = format!("{:#}", LaunchFile::load(&path).unwrap_err());
        assert!(e.contains("service `s`") && e.contains("CPU 4095"), "{e}");
        std::fs::write(&path, "[[service]]\nname = \"s\"\nkind = \"spot\"\ncpus = []\n").unwrap();
        let e = format!("{:#}", LaunchFile::load(&path).unwrap_err());
        assert!(e.contains("no CPUs"), "{e}");
        std::fs::write(
            &path,
            "[[service]]\nname = \"st\"\nkind = \"station\"\nconfig = { source = \"sim\", clock = { slew_ppm = -5.0 } }\n",
        )
        .unwrap();
        let lf = LaunchFile::load(&path).unwrap();
        let contexts = lf.contexts("check", Path::new("/tmp/run"), 0, None);
        let e = format!("{:#}", lf.check_services(&contexts).unwrap_err());
        assert!(e.contains("service `st`") && e.contains("clock.slew_ppm"), "{e}");
        let _ = std::fs::remove_file(&path);
        assert!(check_instance("a/b").is_err());
        assert!(check_instance("demo-1_x").is_ok());
    }

    #[test]
    fn a_fault_the_emulator_cannot_inject_refuses_the_launch_file() {
        let dir = std::env::temp_dir().join(format!("tspose-emu-fault-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("l.toml");
        std::fs::write(
            &path,
            "[scene.trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n[[scene.faults.station.stall]]\nat_s = 1.0\nduration_s = 1.0\n\n[[service]]\nname = \"ts\"\nkind = \"emulator\"\nconfig = { device = \"geocom\", link = \"/tmp/ts.tty\" }\n",
        )
        .unwrap();
        let lf = LaunchFile::load(&path).unwrap();
        let scene = dir.join("scene.toml");
        std::fs::write(&scene, toml::to_string(lf.scene.as_ref().unwrap()).unwrap()).unwrap();
        let contexts = lf.contexts("t", &dir, 0, Some(scene));
        let e = format!("{:#}", lf.check_services(&contexts).unwrap_err());
        let _ = std::fs::remove_dir_all(&dir);
        assert!(
            e.contains("service `ts`") && e.contains("faults.station.stall"),
            "{e}"
        );
    }

    #[test]
    fn the_scene_calibration_is_found_next_to_the_launch_file() {
        let dir = std::env::temp_dir().join(format!("tspose-scene-cal-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let cal = Path::new(env!("CARGO_MANIFEST_DIR")).join("calibration/paper.toml");
        std::fs::copy(cal, dir.join("truth.toml")).unwrap();
        let text = "[scene]\ncalibration = \"truth.toml\"\n[scene.trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n\n[[service]]\nname = \"camera\"\nkind = \"camera\"\nconfig = { source = \"sim\" }\n";
        let check = |text: &str| {
            let path = dir.join("l.toml");
            std::fs::write(&path, text).unwrap();
            let lf = LaunchFile::load(&path).unwrap();
            let run_dir = dir.join("run");
            std::fs::create_dir_all(&run_dir).unwrap();
            let scene = run_dir.join("scene.toml");
            std::fs::write(&scene, toml::to_string(lf.scene.as_ref().unwrap()).unwrap()).unwrap();
            let contexts = lf.contexts("t", &run_dir, 0, Some(scene));
            lf.check_services(&contexts).map(|_| ())
        };
        let found = check(text);
        let missing = check(&text.replace("truth.toml", "nowhere.toml"));
        let _ = std::fs::remove_dir_all(&dir);
        found.unwrap();
        let e = format!("{:#}", missing.unwrap_err());
        assert!(
            e.contains("nowhere.toml") && e.contains("service `camera`"),
            "{e}"
        );
    }
}
