//! Launch files: the services of one pipeline, their configs, restart policies, the topic
//! sizes and the simulated scene.

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tspose_node::{ServiceContext, TopicSettings, TopicsConfig, WaitMode};

pub mod shm;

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

/// The longest restart delay `[restart]` may ask for: a service down longer than this is a
/// pipeline that failed, better stopped and reported than left waiting.
pub const MAX_RESTART_BACKOFF_MS: u64 = 10 * 60 * 1000;
/// The longest run after which `[restart]` may reset the backoff.
pub const MAX_RESET_AFTER_S: f64 = 24.0 * 3600.0;

impl RestartBackoff {
    /// 1 ms ≤ `initial_ms` ≤ `max_ms` ≤ [`MAX_RESTART_BACKOFF_MS`]; `reset_after_s` positive
    /// and at most [`MAX_RESET_AFTER_S`].
    pub fn validate(&self) -> Result<(), LimitError> {
        let in_range = |key: &'static str, value: u64, min: u64| {
            if (min..=MAX_RESTART_BACKOFF_MS).contains(&value) {
                Ok(())
            } else {
                Err(LimitError::BackoffMs {
                    key,
                    value,
                    min,
                    max: MAX_RESTART_BACKOFF_MS,
                })
            }
        };
        in_range("initial_ms", self.initial_ms, 1)?;
        in_range("max_ms", self.max_ms, self.initial_ms)?;
        if !(self.reset_after_s > 0.0 && self.reset_after_s <= MAX_RESET_AFTER_S) {
            return Err(LimitError::ResetAfter {
                value: self.reset_after_s,
                max: MAX_RESET_AFTER_S,
            });
        }
        Ok(())
    }
}

/// A launch-file value iceoryx2 or the launcher cannot honour (the message names the key).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LimitError {
    #[error("{table} {key} = 0: must be at least 1")]
    Zero { table: String, key: &'static str },
    #[error(
        "{table} history = {history} is more than buffer = {buffer}: a subscriber's queue could not hold it"
    )]
    History {
        table: String,
        history: usize,
        buffer: usize,
    },
    #[error(
        "{table} max_subscribers = {max_subscribers}, buffer = {buffer}, history = {history}: a publisher's \
         data segment would hold {samples} samples (max_subscribers · (buffer + {borrowed} borrowed) + history \
         + {loaned} loaned), iceoryx2 0.10 holds at most {max}"
    )]
    SegmentSamples {
        table: String,
        max_subscribers: usize,
        buffer: usize,
        history: usize,
        borrowed: usize,
        loaned: usize,
        samples: SampleCount,
        max: usize,
    },
    #[error("{table} max_publishers = {value}: iceoryx2 0.10 holds at most {max}")]
    Publishers { table: String, value: usize, max: usize },
    #[error("[restart] {key} = {value} ms: must be {min} to {max} ms")]
    BackoffMs {
        key: &'static str,
        value: u64,
        min: u64,
        max: u64,
    },
    #[error("[restart] reset_after_s = {value} s: must be above 0 and at most {max} s")]
    ResetAfter { value: f64, max: f64 },
    #[error(
        "{what}: its iceoryx2 node name `{name}` has {len} characters, iceoryx2 0.10 takes at most {max} \
         (shorten the instance or the service name)"
    )]
    NodeNameLength {
        what: String,
        name: String,
        len: usize,
        max: usize,
    },
    #[error(
        "topic `{topic}`: its iceoryx2 service name `{name}` has {len} characters, iceoryx2 0.10 takes at \
         most {max} (shorten the instance or the topic name)"
    )]
    ServiceNameLength {
        topic: String,
        name: String,
        len: usize,
        max: usize,
    },
    #[error("{what}: `{name}` is not a valid iceoryx2 {kind} name")]
    InvalidName {
        what: String,
        name: String,
        kind: &'static str,
    },
}

/// A number of samples, or more than a `usize` holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleCount(pub Option<usize>);

impl std::fmt::Display for SampleCount {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0 {
            Some(n) => write!(f, "{n}"),
            None => f.write_str("more than 2^64"),
        }
    }
}

/// The most samples one iceoryx2 0.10 data segment (and port list) can index: its pool
/// allocator's `UniqueIndexSet` takes capacities below 2^24 − 1 (iceoryx2-bb-lock-free,
/// `mpmc/unique_index_set.rs`; only a debug assertion guards it).
pub const MAX_SEGMENT_SAMPLES: usize = (1 << 24) - 2;

/// Samples of one publisher's data segment as iceoryx2 sizes it
/// (`required_amount_of_samples_per_data_segment`), None on overflow.
pub fn segment_samples(s: &TopicSettings, borrowed: usize, loaned: usize) -> Option<usize> {
    s.max_subscribers
        .checked_mul(s.buffer.checked_add(borrowed)?)?
        .checked_add(s.history)?
        .checked_add(loaned)
}

/// iceoryx2's defaults for the ports the nodes make: samples a subscriber may borrow, samples a
/// message publisher may loan.
pub fn iceoryx2_port_defaults() -> (usize, usize) {
    let d = &iceoryx2::config::Config::global_config()
        .defaults
        .publish_subscribe;
    (d.subscriber_max_borrowed_samples, d.publisher_max_loaned_samples)
}

/// `[topics.<topic>]` as the launch file writes it (further topics live under `extra`).
pub fn topic_table(topic: &str) -> String {
    if tspose_ipc_types::topic::ALL.contains(&topic) {
        format!("[topics.{topic}]")
    } else {
        format!("[topics.extra.{topic}]")
    }
}

/// Every topic's sizes: ports and queues at least 1, a history the queue holds, a data
/// segment iceoryx2 can index ([`MAX_SEGMENT_SAMPLES`]). The memory they take is checked
/// against `/dev/shm` when the pipeline is prepared ([`shm`]).
pub fn check_topics(topics: &TopicsConfig) -> Result<(), LimitError> {
    let (borrowed, loaned) = iceoryx2_port_defaults();
    for topic in topics.names() {
        let Ok(s) = topics.get(&topic) else { continue };
        let table = topic_table(&topic);
        for (key, value) in [
            ("max_publishers", s.max_publishers),
            ("max_subscribers", s.max_subscribers),
            ("buffer", s.buffer),
        ] {
            if value == 0 {
                return Err(LimitError::Zero { table, key });
            }
        }
        if s.history > s.buffer {
            return Err(LimitError::History {
                table,
                history: s.history,
                buffer: s.buffer,
            });
        }
        if s.max_publishers > MAX_SEGMENT_SAMPLES {
            return Err(LimitError::Publishers {
                table,
                value: s.max_publishers,
                max: MAX_SEGMENT_SAMPLES,
            });
        }
        let samples = segment_samples(&s, borrowed, loaned);
        if samples.is_none_or(|n| n > MAX_SEGMENT_SAMPLES) {
            return Err(LimitError::SegmentSamples {
                table,
                max_subscribers: s.max_subscribers,
                buffer: s.buffer,
                history: s.history,
                borrowed,
                loaned,
                samples: SampleCount(samples),
                max: MAX_SEGMENT_SAMPLES,
            });
        }
    }
    Ok(())
}

/// The launcher's node in its instance is `launcher-<pid>`.
pub const LAUNCHER_NODE_PREFIX: &str = "launcher-";

/// The node of the launcher of process `pid` in its instance.
pub fn launcher_node(pid: u32) -> String {
    format!("{LAUNCHER_NODE_PREFIX}{pid}")
}

/// The iceoryx2 node name of a process of an instance (as `tspose_node::Runtime` makes it).
pub fn node_name(instance: &str, service: &str) -> String {
    format!("tspose-{instance}-{service}")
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
        Self::parse(&text, path)
    }

    /// A launch file of this text, as if read from `path` (relative paths in it are against
    /// its directory): parsed and validated.
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let mut lf: LaunchFile =
            toml::from_str(text).map_err(|e| anyhow::anyhow!("launch file {}: {e}", path.display()))?;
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
        check_topics(&self.topics)?;
        self.restart.validate()?;
        self.check_names(&self.instance)?;
        Ok(())
    }

    /// The iceoryx2 names the pipeline makes under `instance` fit iceoryx2's limits: every
    /// service's node, the launcher's (and the tools' of the same length: `recorder-<pid>`)
    /// for the largest pid, every topic's service.
    pub fn check_names(&self, instance: &str) -> Result<(), LimitError> {
        use iceoryx2::prelude::{NodeName, ServiceName};
        let nodes = self
            .services
            .iter()
            .map(|s| (format!("service `{}`", s.name), s.name.clone()))
            .chain([("the launcher".to_string(), launcher_node(u32::MAX))]);
        for (what, node) in nodes {
            let name = node_name(instance, &node);
            let max = NodeName::max_len();
            if name.len() > max {
                return Err(LimitError::NodeNameLength {
                    what,
                    len: name.len(),
                    name,
                    max,
                });
            }
            if NodeName::new(&name).is_err() {
                return Err(LimitError::InvalidName {
                    what,
                    name,
                    kind: "node",
                });
            }
        }
        for topic in self.topics.names() {
            let name = tspose_ipc_types::service_name(instance, &topic);
            let max = ServiceName::max_len();
            if name.len() > max {
                return Err(LimitError::ServiceNameLength {
                    topic,
                    len: name.len(),
                    name,
                    max,
                });
            }
            let valid: Result<ServiceName, _> = name.as_str().try_into();
            if valid.is_err() {
                return Err(LimitError::InvalidName {
                    what: format!("topic `{topic}`"),
                    name,
                    kind: "service",
                });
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

    /// Loads a launch file of this text (written to a file of its own); the error as text.
    fn load_error(tag: &str, text: &str) -> Option<String> {
        let path = std::env::temp_dir().join(format!("tspose-lf-{tag}-{}.toml", std::process::id()));
        std::fs::write(&path, text).unwrap();
        let result = LaunchFile::load(&path);
        let _ = std::fs::remove_file(&path);
        result.err().map(|e| format!("{e:#}"))
    }

    const SPOT: &str = "[[service]]\nname = \"spot\"\nkind = \"spot\"\n";

    #[test]
    fn topic_sizes_are_checked_naming_the_key() {
        for (topics, keys) in [
            (
                "[topics]\nframes = { buffer = 1000000000, max_subscribers = 100000 }\n",
                &["[topics.frames]", "buffer"][..],
            ),
            (
                "[topics.frames]\nmax_subscribers = 1000000\n",
                &["[topics.frames]", "max_subscribers"],
            ),
            ("[topics.pose]\nbuffer = 0\n", &["[topics.pose]", "buffer"]),
            (
                "[topics.stats]\nmax_publishers = 0\n",
                &["[topics.stats]", "max_publishers"],
            ),
            (
                "[topics.tilt]\nbuffer = 4\nhistory = 5\n",
                &["[topics.tilt]", "history"],
            ),
            (
                "[topics.extra.pose_x]\nmax_subscribers = 0\n",
                &["[topics.extra.pose_x]", "max_subscribers"],
            ),
        ] {
            let e = load_error("topics", &format!("{topics}{SPOT}"))
                .unwrap_or_else(|| panic!("accepted: {topics}"));
            for key in keys {
                assert!(e.contains(key), "{topics}: the error names {key}: {e}");
            }
        }
        assert_eq!(
            load_error("topics-ok", &format!("[topics.frames]\nbuffer = 4\n{SPOT}")),
            None
        );
    }

    #[test]
    fn restart_backoff_is_bounded_naming_the_key() {
        for (restart, key) in [
            ("initial_ms = 9223372036854775807", "initial_ms"),
            ("initial_ms = 0", "initial_ms"),
            ("max_ms = 9223372036854775807", "max_ms"),
            ("initial_ms = 2000\nmax_ms = 1000", "max_ms"),
            ("reset_after_s = nan", "reset_after_s"),
            ("reset_after_s = -1.0", "reset_after_s"),
            ("reset_after_s = 1e300", "reset_after_s"),
        ] {
            let e = load_error("restart", &format!("[restart]\n{restart}\n{SPOT}"))
                .unwrap_or_else(|| panic!("accepted: {restart}"));
            assert!(e.contains("[restart]") && e.contains(key), "{restart}: {e}");
        }
        assert_eq!(
            load_error("restart-ok", &format!("[restart]\ninitial_ms = 50\n{SPOT}")),
            None
        );
    }

    #[test]
    fn names_longer_than_iceoryx2_allows_are_refused() {
        // 64 + 64 characters passed the instance check, then failed when the node was made.
        let (instance, service) = ("i".repeat(64), "s".repeat(64));
        let text = format!("instance = \"{instance}\"\n[[service]]\nname = \"{service}\"\nkind = \"spot\"\n");
        let e = load_error("names", &text).expect("a 64 + 64 character node name is refused");
        assert!(
            e.contains(&service) && e.contains("iceoryx2") && e.contains("128"),
            "{e}"
        );
        // A topic name the instance's service names cannot hold.
        let topic = "t".repeat(200);
        let text = format!("instance = \"{instance}\"\n[topics.extra.{topic}]\nbuffer = 4\n{SPOT}");
        let e = load_error("topic-name", &text).expect("a 272 character service name is refused");
        assert!(e.contains(&topic) && e.contains("255"), "{e}");
    }

    /// What `tspose run` does with a launch file's text before any process starts: parse and
    /// validate, write and load the scene, check every service, compute the shared memory.
    /// Ok or an error with a message; a panic fails the property below.
    fn prepare_like_run(text: &str, scene_path: &Path) -> Result<(), String> {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
        let lf = LaunchFile::parse(text, &dir.join("prop.toml")).map_err(|e| format!("{e:#}"))?;
        let scene = match &lf.scene {
            None => None,
            Some(scene) => {
                let text = toml::to_string(scene).map_err(|e| e.to_string())?;
                tspose_sim::Scene::from_toml_str(&text, "[scene]", dir).map_err(|e| e.to_string())?;
                std::fs::write(scene_path, text).map_err(|e| e.to_string())?;
                Some(scene_path.to_path_buf())
            }
        };
        let contexts = lf.contexts(&lf.instance, Path::new("/tmp/run"), 0, scene);
        let ports = lf.check_services(&contexts).map_err(|e| format!("{e:#}"))?;
        let services = lf.services.iter().zip(&contexts).zip(&ports);
        shm::need(&lf, services.map(|((e, c), p)| (e, c, p))).map_err(|e| format!("{e:#}"))?;
        Ok(())
    }

    /// Fragments a launch file is made of, and some that break it.
    #[rustfmt::skip]
    const TOKENS: &[&str] = &[
        "[[service]]", "[scene]", "[scene.trajectory]", "[topics]", "[topics.frames]", "[topics.extra.p]",
        "[restart]", "[realtime]", "name", "kind", "config", "instance", "restart", "wait", "cpus", "buffer",
        "max_subscribers", "max_publishers", "history", "initial_ms", "max_ms", "reset_after_s", "source",
        "policy", "calibration", "=", "\"", "'", "\n", " ", "{", "}", "[", "]", ",", ".", "#", "0", "1", "-1",
        "1e9", "1e300", "nan", "inf", "-inf", "true", "false", "9223372036854775807", "\"spot\"", "\"camera\"",
        "\"fusion\"", "\"sim\"", "\"paper\"", "\"estimate\"", "\"on-failure\"", "\"never\"",
        "\"predictive\"", "\"${run_dir}\"", "\"\\u0000\"", "é", "\u{0}",
    ];

    /// Values a mutation puts in place of a number or a string.
    #[rustfmt::skip]
    const VALUES: &[&str] = &[
        "0", "1", "2", "3", "64", "1000", "65536", "1000000", "16777214", "4294967296", "-1", "1e9", "-0.0",
        "0.5", "nan", "inf", "9223372036854775807", "-9223372036854775808", "18446744073709551615", "1e-320",
        "\"\"", "\"x\"", "[]", "{}", "true", "\"../../etc\"", "[1, 2, 3]", "{ a = 1 }",
    ];

    /// The sizes and bounds of a launch file, by table and key.
    const SIZES: &[(&str, &str)] = &[
        ("topics.frames", "buffer"),
        ("topics.frames", "max_subscribers"),
        ("topics.pose", "history"),
        ("topics.stats", "max_publishers"),
        ("topics.extra.pose_x", "buffer"),
        ("topics", "safe_overflow"),
        ("restart", "initial_ms"),
        ("restart", "max_ms"),
        ("restart", "reset_after_s"),
        ("realtime", "cpu_dma_latency_us"),
    ];

    #[test]
    fn launch_file_checks_never_panic() {
        use proptest::prelude::*;
        let scene_path = std::env::temp_dir().join(format!("tspose-prop-scene-{}.toml", std::process::id()));
        let check = |text: &str| -> Result<(), TestCaseError> {
            if let Err(e) = prepare_like_run(text, &scene_path) {
                prop_assert!(!e.trim().is_empty(), "an empty error for {text:?}");
            }
            Ok(())
        };
        // TOML-ish text: fragments of launch files and arbitrary characters.
        let fragment = prop_oneof![
            3 => proptest::sample::select(TOKENS).prop_map(str::to_string),
            1 => any::<char>().prop_map(|c| c.to_string()),
        ];
        let tomlish = proptest::collection::vec(fragment, 0..120).prop_map(|v| v.concat());
        tspose_testkit::seeded_runner(2000, 11)
            .run(&tomlish, |text| check(&text))
            .unwrap();
        // The demo, mutated: lines dropped, doubled, swapped, values replaced, text cut.
        let demo = include_str!("../demo.toml");
        let lines: Vec<&str> = demo.lines().collect();
        let n = lines.len();
        let mutation = prop_oneof![
            1 => (0..n).prop_map(|i| (0u8, i, 0, "")),
            1 => (0..n).prop_map(|i| (1u8, i, 0, "")),
            1 => (0..n, 0..n).prop_map(|(i, j)| (2u8, i, j, "")),
            4 => (0..n, proptest::sample::select(VALUES)).prop_map(|(i, v)| (3u8, i, 0, v)),
            1 => (0..n, 0..80usize).prop_map(|(i, j)| (4u8, i, j, "")),
            1 => (0..n, proptest::sample::select(TOKENS)).prop_map(|(i, t)| (5u8, i, 0, t)),
            8 => (0..SIZES.len(), proptest::sample::select(VALUES)).prop_map(|(i, v)| (6u8, i, 0, v)),
        ];
        let mutated = proptest::collection::vec(mutation, 1..6).prop_map(move |ops| {
            let mut lines: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
            // Tables added at the end, after the services (a key once).
            let mut tables = std::collections::BTreeMap::new();
            for (op, i, j, text) in ops {
                if op == 6 {
                    let (table, key) = SIZES[i];
                    tables.insert((table, key), text);
                    continue;
                }
                if lines.is_empty() {
                    break;
                }
                let i = i % lines.len();
                match op {
                    0 => {
                        lines.remove(i);
                    }
                    1 => lines.insert(i, lines[i].clone()),
                    2 => {
                        let j = j % lines.len();
                        lines.swap(i, j);
                    }
                    // The value after `=` replaced.
                    3 => {
                        if let Some((key, _)) = lines[i].split_once('=') {
                            lines[i] = format!("{key}= {text}");
                        }
                    }
                    // The line cut short.
                    4 => {
                        let cut = lines[i].char_indices().nth(j).map_or(lines[i].len(), |(k, _)| k);
                        lines[i].truncate(cut);
                    }
                    _ => lines.insert(i, text.to_string()),
                }
            }
            let mut text = lines.join("\n");
            let mut last_table = "";
            for ((table, key), value) in tables {
                if table != last_table {
                    text.push_str(&format!("\n[{table}]\n"));
                    last_table = table;
                }
                text.push_str(&format!("{key} = {value}\n"));
            }
            text
        });
        tspose_testkit::seeded_runner(2000, 12)
            .run(&mutated, |text| check(&text))
            .unwrap();
        let _ = std::fs::remove_file(&scene_path);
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
