//! A launch file made ready to run: the instance's lock (one launcher an instance), a run
//! directory with the scene and one spec file per service, the [`ServicePlan`]s the
//! supervisor starts, the launcher's own node, and the real-time settings held while the run
//! lasts. The run directory goes when this does; the directories of launchers that died
//! without that (SIGKILL) go when the next launcher prepares.

use crate::launchfile::shm::{self, ShmError};
use crate::launchfile::{LaunchFile, LimitError, RestartBackoff, ServiceSpec, launcher_node};
use crate::supervisor::{ServicePlan, Supervisor};
use rustix::fs::{FlockOperation, Mode, OFlags};
use rustix::io::Errno;
use std::io::Write;
use std::os::fd::OwnedFd;
use std::path::{Path, PathBuf};
use tspose_node::{NodeError, Runtime, TopicsConfig, monotonic_ns};

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("cannot write {path}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the launch file's {what} cannot be written as TOML")]
    Toml {
        what: String,
        #[source]
        source: toml::ser::Error,
    },
    #[error(transparent)]
    Scene(#[from] tspose_sim::SceneError),
    #[error(
        "run directory {path} exists and is not a directory of ours (owner uid {owner}, mode {mode:o}): refusing to use it"
    )]
    ForeignRunDir { path: PathBuf, owner: u32, mode: u32 },
    /// A service's config failed the registry's check (the message names file, service, key).
    #[error("{0:#}")]
    Check(anyhow::Error),
    #[error("launch file {path}")]
    Limits {
        path: PathBuf,
        #[source]
        source: Box<LimitError>,
    },
    #[error("launch file {path}")]
    SharedMemory {
        path: PathBuf,
        #[source]
        source: Box<ShmError>,
    },
    #[error(
        "instance `{instance}` is already running ({holder}): stop it first, or run this one with another --instance"
    )]
    AlreadyRunning { instance: String, holder: String },
    #[error("cannot lock {path}")]
    Lock {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("lock file {path} is not a file of ours (owner uid {owner}): refusing to use it")]
    ForeignLock { path: PathBuf, owner: u32 },
}

/// A prepared run of a launch file under an instance name.
pub struct Pipeline {
    instance: String,
    run_dir: PathBuf,
    plans: Vec<ServicePlan>,
    topics: TopicsConfig,
    backoff: RestartBackoff,
    /// Host time of scene time 0 (CLOCK_MONOTONIC ns).
    epoch_ns: u64,
    _cpu_latency: Option<CpuLatencyRequest>,
    /// Held while the run directory exists (dropped after it is removed).
    _run_dir_lock: OwnedFd,
    _instance_lock: InstanceLock,
}

impl Pipeline {
    /// Writes the scene and the service specs to a fresh run directory (the scene is
    /// validated now: a bad scene is the launch file's error, not a crash loop). Refuses an
    /// instance another launcher runs (its lock, or its live launcher node: one with another
    /// run-directory base) before anything is written.
    pub fn prepare(lf: &LaunchFile, instance: &str) -> Result<Self, PipelineError> {
        let limits = |source| PipelineError::Limits {
            path: lf.path.clone(),
            source: Box::new(source),
        };
        lf.check_names(instance).map_err(limits)?;
        let base = run_dir_base();
        remove_dead_run_dirs(&base);
        let instance_lock = InstanceLock::acquire(&base, instance)?;
        if let Some(node) = live_launcher(instance) {
            return Err(PipelineError::AlreadyRunning {
                instance: instance.to_string(),
                holder: format!("its launcher node `{node}` is alive"),
            });
        }
        let pid = std::process::id();
        let run_dir = private_run_dir(&base, instance, pid)?;
        let run_dir_lock = lock_run_dir(&run_dir, pid)?;
        let mut pipeline = Self {
            instance: instance.to_string(),
            run_dir,
            plans: Vec::new(),
            topics: lf.topics.clone(),
            backoff: lf.restart,
            epoch_ns: 0,
            _cpu_latency: None,
            _run_dir_lock: run_dir_lock,
            _instance_lock: instance_lock,
        };
        pipeline.write_specs(lf)?;
        pipeline._cpu_latency = lf.realtime.cpu_dma_latency_us.and_then(cpu_latency_request);
        Ok(pipeline)
    }

    fn write_specs(&mut self, lf: &LaunchFile) -> Result<(), PipelineError> {
        let base_dir = std::fs::canonicalize(&lf.base_dir).unwrap_or_else(|_| lf.base_dir.clone());
        let scene = match &lf.scene {
            Some(scene) => {
                let path = self.run_dir.join("scene.toml");
                let text = to_toml("[scene]", scene)?;
                tspose_sim::Scene::from_toml_str(&text, "[scene]", &base_dir)?;
                std::fs::write(&path, text).map_err(write_error(&path))?;
                Some(path)
            }
            None => None,
        };
        let epoch_ns = monotonic_ns();
        self.epoch_ns = epoch_ns;
        // Every service's config is checked before any process starts.
        let contexts = lf.contexts(&self.instance, &self.run_dir, epoch_ns, scene.clone());
        let ports = lf.check_services(&contexts).map_err(PipelineError::Check)?;
        // The topics' shared memory, with checked arithmetic, against what /dev/shm has.
        let shared_memory = |source| PipelineError::SharedMemory {
            path: lf.path.clone(),
            source: Box::new(source),
        };
        let services = lf.services.iter().zip(&contexts).zip(&ports);
        let need = shm::need(lf, services.map(|((e, c), p)| (e, c, p))).map_err(shared_memory)?;
        need.check_fits(shm::free_bytes().map_err(shared_memory)?)
            .map_err(shared_memory)?;
        tracing::debug!("shared memory of the topics: {}", need.describe());
        for ((entry, ctx), ports) in lf.services.iter().zip(&contexts).zip(ports) {
            let kind = crate::registry::kind(&entry.kind).map_err(PipelineError::Check)?;
            let spec = ServiceSpec {
                instance: self.instance.clone(),
                name: entry.name.clone(),
                kind: entry.kind.clone(),
                epoch_ns,
                scene: scene.clone(),
                base_dir: base_dir.clone(),
                topics: lf.topics.clone(),
                wait: entry.wait,
                cpus: entry.cpus.clone(),
                config: ctx.config.clone(),
            };
            let spec_path = self.run_dir.join(format!("{}.spec.toml", entry.name));
            let text = to_toml(&format!("spec of service {}", entry.name), &spec)?;
            std::fs::write(&spec_path, text).map_err(write_error(&spec_path))?;
            self.plans.push(ServicePlan {
                name: entry.name.clone(),
                spec_path,
                restart: entry.restart,
                start_rank: kind.start_rank(),
                publishes: ports.publishes,
                subscribes: ports.subscribes,
            });
        }
        Ok(())
    }

    /// Host time of scene time 0 (CLOCK_MONOTONIC ns).
    pub fn epoch_ns(&self) -> u64 {
        self.epoch_ns
    }

    pub fn instance(&self) -> &str {
        &self.instance
    }

    pub fn plans(&self) -> &[ServicePlan] {
        &self.plans
    }

    /// The launcher's own node in the instance (no stats of its own).
    pub fn runtime(&self) -> Result<Runtime, NodeError> {
        Runtime::new_tool(
            &self.instance,
            &launcher_node(std::process::id()),
            self.topics.clone(),
        )
    }

    /// The supervisor of this pipeline's services (none started yet).
    pub fn supervisor(&self) -> Supervisor {
        Supervisor::new(&self.instance, self.plans.clone(), self.backoff)
    }
}

impl Drop for Pipeline {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.run_dir);
    }
}

/// Where run directories go: `$XDG_RUNTIME_DIR` (private to the user) when set to an
/// absolute directory, else the temp dir.
fn run_dir_base() -> PathBuf {
    match std::env::var_os("XDG_RUNTIME_DIR").map(PathBuf::from) {
        Some(d) if d.is_absolute() && d.is_dir() => d,
        _ => std::env::temp_dir(),
    }
}

/// A fresh run directory `base/tspose-<instance>-<pid>` of mode 0700. The services read their
/// specs back from it, so one that already exists is used only when it is a real directory of
/// ours (then emptied: a stale run of the same pid); anything else (a symlink, another user's
/// directory) is refused.
fn private_run_dir(base: &Path, instance: &str, pid: u32) -> Result<PathBuf, PipelineError> {
    use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
    let path = base.join(format!("tspose-{instance}-{pid}"));
    if let Ok(meta) = std::fs::symlink_metadata(&path) {
        let ours = meta.is_dir() && meta.uid() == rustix::process::geteuid().as_raw();
        if !ours {
            return Err(PipelineError::ForeignRunDir {
                path,
                owner: meta.uid(),
                mode: meta.mode() & 0o7777,
            });
        }
        std::fs::remove_dir_all(&path).map_err(write_error(&path))?;
    }
    std::fs::DirBuilder::new()
        .mode(0o700)
        .create(&path)
        .map_err(write_error(&path))?;
    // The umask cannot widen 0700, but say it outright.
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o700)).map_err(write_error(&path))?;
    Ok(path)
}

/// The name of a run directory's lock file: held by its launcher while it lives.
const RUN_DIR_LOCK: &str = "launcher.lock";

fn lock_error(path: &Path) -> impl FnOnce(Errno) -> PipelineError {
    let path = path.to_path_buf();
    move |e| PipelineError::Lock {
        path,
        source: e.into(),
    }
}

/// Creates and locks the run directory's lock file (which marks it a launcher's).
fn lock_run_dir(run_dir: &Path, pid: u32) -> Result<OwnedFd, PipelineError> {
    let path = run_dir.join(RUN_DIR_LOCK);
    let flags = OFlags::RDWR | OFlags::CREATE | OFlags::EXCL | OFlags::NOFOLLOW | OFlags::CLOEXEC;
    let fd = rustix::fs::open(&path, flags, Mode::from_raw_mode(0o600)).map_err(lock_error(&path))?;
    // Blocking: a launcher cleaning up may hold it for a moment (it sees this pid alive).
    rustix::fs::flock(&fd, FlockOperation::LockExclusive).map_err(lock_error(&path))?;
    rustix::io::write(&fd, format!("{pid}\n").as_bytes()).map_err(lock_error(&path))?;
    Ok(fd)
}

/// The pid of a run directory's name `tspose-<instance>-<pid>`.
fn run_dir_pid(name: &str) -> Option<u32> {
    let (instance, pid) = name.strip_prefix("tspose-")?.rsplit_once('-')?;
    let digits = !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit());
    (digits && crate::launchfile::check_instance(instance).is_ok())
        .then(|| pid.parse().ok())
        .flatten()
}

fn process_alive(pid: u32) -> bool {
    // A pid beyond i32 (a crafted directory name) is no process: kill(2) would take it for a group.
    match i32::try_from(pid).ok().and_then(rustix::process::Pid::from_raw) {
        Some(p) => !matches!(rustix::process::test_kill_process(p), Err(Errno::SRCH)),
        None => false,
    }
}

/// Removes this user's run directories under `base` whose launcher is dead: its lock file
/// (the kernel releases a dead process's lock, however it died) can be taken and its pid
/// runs no more. A directory without the lock file is not a launcher's, and is left alone.
fn remove_dead_run_dirs(base: &Path) {
    let Ok(entries) = std::fs::read_dir(base) else {
        return;
    };
    let me = rustix::process::geteuid().as_raw();
    for entry in entries.flatten() {
        let name = entry.file_name();
        let Some(pid) = name.to_str().and_then(run_dir_pid) else {
            continue;
        };
        if pid == std::process::id() {
            continue;
        }
        let dir = entry.path();
        let lock = dir.join(RUN_DIR_LOCK);
        let Ok(fd) = rustix::fs::open(
            &lock,
            OFlags::RDONLY | OFlags::NOFOLLOW | OFlags::CLOEXEC,
            Mode::empty(),
        ) else {
            continue;
        };
        let ours = rustix::fs::fstat(&fd).is_ok_and(|st| st.st_uid == me)
            && std::fs::symlink_metadata(&dir).is_ok_and(|m| {
                use std::os::unix::fs::MetadataExt;
                m.is_dir() && m.uid() == me
            });
        if !ours
            || rustix::fs::flock(&fd, FlockOperation::NonBlockingLockExclusive).is_err()
            || process_alive(pid)
        {
            continue;
        }
        match std::fs::remove_dir_all(&dir) {
            Ok(()) => tracing::info!(
                "removed {}, the run directory of dead launcher {pid}",
                dir.display()
            ),
            Err(e) => tracing::debug!("cannot remove {}: {e}", dir.display()),
        }
    }
}

/// The instance's lock: `base/tspose-<instance>.lock`, locked (flock) while the pipeline
/// lives, holding the launcher's pid; the kernel releases it when the launcher dies however.
/// Removed when the pipeline goes.
struct InstanceLock {
    path: PathBuf,
    _fd: OwnedFd,
}

impl InstanceLock {
    fn acquire(base: &Path, instance: &str) -> Result<Self, PipelineError> {
        let path = base.join(format!("tspose-{instance}.lock"));
        let me = rustix::process::geteuid().as_raw();
        // Another try only when a launcher that finished removed the file meanwhile.
        for _ in 0..16 {
            let flags = OFlags::RDWR | OFlags::CREATE | OFlags::NOFOLLOW | OFlags::CLOEXEC;
            let fd = rustix::fs::open(&path, flags, Mode::from_raw_mode(0o600)).map_err(lock_error(&path))?;
            let st = rustix::fs::fstat(&fd).map_err(lock_error(&path))?;
            if st.st_uid != me {
                return Err(PipelineError::ForeignLock {
                    path,
                    owner: st.st_uid,
                });
            }
            match rustix::fs::flock(&fd, FlockOperation::NonBlockingLockExclusive) {
                Ok(()) => {}
                Err(Errno::WOULDBLOCK) => {
                    let pid = std::fs::read_to_string(&path).unwrap_or_default();
                    let pid = pid.trim();
                    let pid = if pid.is_empty() { "?" } else { pid };
                    return Err(PipelineError::AlreadyRunning {
                        instance: instance.to_string(),
                        holder: format!("launcher pid {pid} holds {}", path.display()),
                    });
                }
                Err(e) => return Err(lock_error(&path)(e)),
            }
            let same = rustix::fs::stat(&path).is_ok_and(|p| p.st_dev == st.st_dev && p.st_ino == st.st_ino);
            if !same {
                continue;
            }
            rustix::fs::ftruncate(&fd, 0).map_err(lock_error(&path))?;
            rustix::io::pwrite(&fd, format!("{}\n", std::process::id()).as_bytes(), 0)
                .map_err(lock_error(&path))?;
            return Ok(Self { path, _fd: fd });
        }
        Err(lock_error(&path)(Errno::AGAIN))
    }
}

impl Drop for InstanceLock {
    fn drop(&mut self) {
        // Before the lock goes (the descriptor closes after): a launcher that opened this
        // file meanwhile sees it gone and makes a new one.
        let _ = std::fs::remove_file(&self.path);
    }
}

/// The live launcher node of another process in this instance, if any.
fn live_launcher(instance: &str) -> Option<String> {
    let prefix = crate::launchfile::node_name(instance, crate::launchfile::LAUNCHER_NODE_PREFIX);
    let me = std::process::id();
    tspose_node::list_nodes(instance, false)
        .ok()?
        .into_iter()
        .find(|(name, liveness)| {
            *liveness == tspose_node::NodeLiveness::Alive
                && name
                    .strip_prefix(&prefix)
                    .and_then(|pid| pid.parse::<u32>().ok())
                    .is_some_and(|pid| pid != me)
        })
        .map(|(name, _)| name)
}

fn write_error(path: &Path) -> impl FnOnce(std::io::Error) -> PipelineError {
    let path = path.to_path_buf();
    move |source| PipelineError::Write { path, source }
}

fn to_toml(what: &str, value: &impl serde::Serialize) -> Result<String, PipelineError> {
    toml::to_string(value).map_err(|source| PipelineError::Toml {
        what: what.to_string(),
        source,
    })
}

/// Holds a PM QoS CPU wake-latency request while alive (the kernel drops it on close).
struct CpuLatencyRequest(#[allow(dead_code)] std::fs::File);

fn cpu_latency_request(us: i32) -> Option<CpuLatencyRequest> {
    let mut f = match std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")
    {
        Ok(f) => f,
        Err(e) => {
            tracing::warn!("cpu_dma_latency_us ignored: cannot open /dev/cpu_dma_latency: {e}");
            return None;
        }
    };
    match f.write_all(&us.to_ne_bytes()) {
        Ok(()) => {
            tracing::info!("holding a {us} µs CPU wake-latency request");
            Some(CpuLatencyRequest(f))
        }
        Err(e) => {
            tracing::warn!("cpu_dma_latency_us ignored: {e}");
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    fn base(tag: &str) -> PathBuf {
        let b = std::env::temp_dir().join(format!("tspose-rundir-test-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&b);
        std::fs::create_dir_all(&b).unwrap();
        b
    }

    #[test]
    fn run_dir_is_private_and_fresh() {
        let b = base("fresh");
        let d = private_run_dir(&b, "demo", 42).unwrap();
        assert_eq!(d, b.join("tspose-demo-42"));
        assert_eq!(std::fs::metadata(&d).unwrap().permissions().mode() & 0o777, 0o700);
        // A stale directory of ours (same pid) is emptied, not trusted.
        std::fs::write(d.join("fusion.spec.toml"), "planted").unwrap();
        let again = private_run_dir(&b, "demo", 42).unwrap();
        assert!(!again.join("fusion.spec.toml").exists());
        let _ = std::fs::remove_dir_all(&b);
    }

    #[test]
    fn a_planted_symlink_or_foreign_directory_is_refused() {
        let b = base("planted");
        let elsewhere = b.join("elsewhere");
        std::fs::create_dir(&elsewhere).unwrap();
        std::os::unix::fs::symlink(&elsewhere, b.join("tspose-demo-7")).unwrap();
        let e = private_run_dir(&b, "demo", 7).unwrap_err();
        assert!(matches!(e, PipelineError::ForeignRunDir { .. }), "{e}");
        assert!(elsewhere.exists(), "the symlink's target is left alone");
        // Another user's directory (as root here, a real chown; otherwise a file stands in for
        // what is not a directory of ours).
        let planted = b.join("tspose-demo-8");
        std::fs::create_dir(&planted).unwrap();
        let is_root = rustix::process::geteuid().is_root();
        if is_root {
            std::os::unix::fs::chown(&planted, Some(65534), Some(65534)).unwrap();
        } else {
            std::fs::remove_dir(&planted).unwrap();
            std::fs::write(&planted, "").unwrap();
        }
        let e = private_run_dir(&b, "demo", 8).unwrap_err();
        match e {
            PipelineError::ForeignRunDir { owner, .. } if is_root => assert_eq!(owner, 65534),
            PipelineError::ForeignRunDir { .. } => {}
            e => panic!("{e}"),
        }
        let _ = std::fs::remove_dir_all(&b);
    }
}
