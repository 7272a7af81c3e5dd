//! The service processes of a run: each one `tspose service --spec FILE` in its own process
//! group, dying with the launcher; started consumers first, each awaited until it prints the
//! ready line; restarted per policy with backoff; stopped producers first (SIGTERM, SIGKILL
//! after a timeout) and reaped. The run loop waits on the [`Observer`]s' inputs meanwhile.

use crate::launchfile::{RestartBackoff, RestartPolicy};
use crossbeam::channel::{Receiver, Sender, unbounded};
use rustix::process::{Pid, Signal};
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};
use tspose_node::{EventHandler, Flow, Input, NodeError, READY_LINE, Runtime, monotonic_ns};

/// How often exits are looked for and restarts due are made.
const SUPERVISE_PERIOD: Duration = Duration::from_millis(20);
/// How long a service may take from spawn to its ready line.
const READY_TIMEOUT: Duration = Duration::from_secs(20);
/// How long a service may take to exit after SIGTERM before it gets SIGKILL.
const STOP_TIMEOUT: Duration = Duration::from_secs(5);
/// After a service stopped, how long its consumers get to finish what is in flight.
const SETTLE_AFTER_STOP: Duration = Duration::from_millis(50);

/// One service of the run as the supervisor sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct ServicePlan {
    pub name: String,
    /// The spec file handed to `tspose service --spec`.
    pub spec_path: PathBuf,
    pub restart: RestartPolicy,
    /// Lower ranks start first and stop last (consumers before producers).
    pub start_rank: u8,
    /// Topics the service publishes (besides `stats`).
    pub publishes: Vec<String>,
    /// Topics the service subscribes.
    pub subscribes: Vec<String>,
}

impl ServicePlan {
    pub fn publishes(&self, topic: &str) -> bool {
        self.publishes.iter().any(|t| t == topic)
    }
    pub fn subscribes(&self, topic: &str) -> bool {
        self.subscribes.iter().any(|t| t == topic)
    }
}

/// Something the run loop feeds: topics it drains, and the run's milestones.
pub trait Observer<'s> {
    /// The inputs to wake on (named by topic; names may repeat across observers); none by
    /// default (an observer of the run's milestones only).
    fn inputs(&self) -> Vec<Input<'s>> {
        Vec::new()
    }
    /// An input of this name was notified (or the loop drains everything, while stopping).
    fn on_input(&mut self, _input: &str) {}
    /// Every service is ready; the run's time counts from `now_ns` (CLOCK_MONOTONIC).
    fn on_ready(&mut self, _now_ns: u64) {}
    /// Once a second while the run lasts: seconds since ready, services not ready now.
    fn on_second(&mut self, _elapsed_s: f64, _down: &[&str]) {}
    /// At start-up: a service was started and is awaited for up to `ready_timeout`.
    fn on_starting(&mut self, _service: &str, _ready_timeout: Duration) {}
    /// Every supervision period (20 ms) while the run lasts, after exits and restarts were
    /// handled: the services not ready now.
    fn on_supervise(&mut self, _now: Instant, _down: &[&str]) {}
    /// The run ends: the services are about to be stopped.
    fn on_stopping(&mut self) {}
}

/// No observer at all.
impl Observer<'_> for () {}

#[derive(Debug, thiserror::Error)]
pub enum SupervisorError {
    #[error("cannot find the tspose binary")]
    CurrentExe(#[source] std::io::Error),
    #[error("cannot start service {service}")]
    Spawn {
        service: String,
        #[source]
        source: std::io::Error,
    },
    #[error("service {service} exited during start-up: {status}")]
    ExitedDuringStartup { service: String, status: ExitStatus },
    #[error("service {service} not ready after {timeout:?}")]
    NotReady { service: String, timeout: Duration },
    #[error("service {service} exited and its restart policy is `never`")]
    NoRestart { service: String },
    #[error("no service {service} in this pipeline")]
    UnknownService { service: String },
    #[error("launcher event loop")]
    EventLoop(#[from] NodeError),
}

/// The restarts of one service over a run.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Restarts {
    pub count: u32,
    /// Per restart: ms from the exit being seen to the new process's ready line.
    pub ready_ms: Vec<f64>,
}

/// How a run ended.
#[derive(Debug)]
pub struct RunOutcome {
    /// Seconds from every service ready to the start of the stop.
    pub elapsed_s: f64,
    /// Set when a service died for good (the run stopped because of it).
    pub failure: Option<SupervisorError>,
}

/// A ready line seen on a child's stdout.
struct ReadyEvent {
    service: usize,
    pid: u32,
}

struct Supervised {
    plan: ServicePlan,
    child: Option<Child>,
    pid: u32,
    started: Instant,
    ready: bool,
    backoff_ms: u64,
    restart_at: Option<Instant>,
    died_at: Option<Instant>,
    restarts: Restarts,
    /// A SIGKILL due at this host time (CLOCK_MONOTONIC ns): a fault injected on purpose.
    kill_at_ns: Option<u64>,
}

/// The processes of one run.
pub struct Supervisor {
    instance: String,
    services: Vec<Supervised>,
    backoff: RestartBackoff,
    ready_tx: Sender<ReadyEvent>,
    ready_rx: Receiver<ReadyEvent>,
    failure: Option<SupervisorError>,
}

fn signal(pid: u32, sig: Signal) {
    let Some(pid) = i32::try_from(pid).ok().and_then(Pid::from_raw) else {
        return;
    };
    if let Err(e) = rustix::process::kill_process(pid, sig) {
        tracing::debug!(pid = pid.as_raw_nonzero().get(), "kill: {e}");
    }
}

/// Forwards a child's output lines to stderr, prefixed with the service name.
fn forward_lines(
    name: String,
    out: impl std::io::Read + Send + 'static,
    ready: Option<(Sender<ReadyEvent>, usize, u32)>,
) {
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            if let Some((tx, service, pid)) = &ready
                && line == READY_LINE
            {
                let _ = tx.send(ReadyEvent {
                    service: *service,
                    pid: *pid,
                });
            } else {
                eprintln!("[{name}] {line}");
            }
        }
    });
}

impl Supervisor {
    /// Nothing started yet: see [`Self::run`].
    pub fn new(instance: &str, plans: Vec<ServicePlan>, backoff: RestartBackoff) -> Self {
        let (ready_tx, ready_rx) = unbounded();
        Self {
            instance: instance.to_string(),
            services: plans
                .into_iter()
                .map(|plan| Supervised {
                    plan,
                    child: None,
                    pid: 0,
                    started: Instant::now(),
                    ready: false,
                    backoff_ms: backoff.initial_ms,
                    restart_at: None,
                    died_at: None,
                    restarts: Restarts::default(),
                    kill_at_ns: None,
                })
                .collect(),
            backoff,
            ready_tx,
            ready_rx,
            failure: None,
        }
    }

    /// The restarts of each service, by name.
    pub fn restarts(&self) -> BTreeMap<String, Restarts> {
        self.services
            .iter()
            .map(|s| (s.plan.name.clone(), s.restarts.clone()))
            .collect()
    }

    /// Kills `service` with SIGKILL once host time reaches `at_ns` (CLOCK_MONOTONIC ns) while
    /// the run lasts, as a crash would; its restart policy applies. Fails for an unknown name.
    pub fn kill_at(&mut self, service: &str, at_ns: u64) -> Result<(), SupervisorError> {
        let s = self
            .services
            .iter_mut()
            .find(|s| s.plan.name == service)
            .ok_or_else(|| SupervisorError::UnknownService {
                service: service.to_string(),
            })?;
        s.kill_at_ns = Some(at_ns);
        Ok(())
    }

    /// Names of the services not ready now.
    pub fn down(&self) -> Vec<&str> {
        self.services
            .iter()
            .filter(|s| !s.ready)
            .map(|s| s.plan.name.as_str())
            .collect()
    }

    /// Starts every service, waits on the observers' inputs until `duration` (counted from
    /// all services ready) has passed, SIGINT/SIGTERM arrives or a service dies for good,
    /// then stops every service and reaps it. Fails if a service cannot be started.
    pub fn run<'s>(
        &mut self,
        rt: &Runtime,
        observers: &mut [&mut dyn Observer<'s>],
        duration: Option<Duration>,
    ) -> Result<RunOutcome, SupervisorError> {
        if let Err(e) = self.start_all(observers) {
            for o in observers.iter_mut() {
                o.on_stopping();
            }
            self.stop_all(observers);
            return Err(e);
        }
        drain_all(observers);
        let now_ns = monotonic_ns();
        for o in observers.iter_mut() {
            o.on_ready(now_ns);
        }
        tracing::info!(instance = %self.instance, services = self.services.len(), "pipeline ready");
        let started = Instant::now();
        let inputs: Vec<Input<'s>> = observers.iter().flat_map(|o| o.inputs()).collect();
        let input_names = observers.iter().map(|o| input_names(&**o)).collect();
        let mut run_loop = RunLoop {
            supervisor: self,
            observers: &mut *observers,
            input_names,
            started,
            end_at: duration.map(|d| started + d),
            next_supervise: started,
            next_second: started + Duration::from_secs(1),
        };
        let result = rt.run(&inputs, &mut run_loop);
        let elapsed_s = started.elapsed().as_secs_f64();
        for o in observers.iter_mut() {
            o.on_stopping();
        }
        self.stop_all(observers);
        result?;
        Ok(RunOutcome {
            elapsed_s,
            failure: self.failure.take(),
        })
    }

    fn spawn(&mut self, index: usize) -> Result<(), SupervisorError> {
        let exe = std::env::current_exe().map_err(SupervisorError::CurrentExe)?;
        let s = &mut self.services[index];
        let mut cmd = Command::new(exe);
        cmd.arg("service")
            .arg("--spec")
            .arg(&s.plan.spec_path)
            .arg("--restarts")
            .arg(s.restarts.count.to_string())
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        // Own process group: Ctrl-C reaches the launcher, which stops the services in order.
        cmd.process_group(0);
        // The service manager talks to the launcher only (sd_notify).
        for var in ["NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"] {
            cmd.env_remove(var);
        }
        // SAFETY: the closure only makes the prctl system call (async-signal-safe, no
        // allocation), so that the child gets SIGTERM when the launcher dies.
        unsafe {
            cmd.pre_exec(|| {
                rustix::process::set_parent_process_death_signal(Some(Signal::TERM))?;
                Ok(())
            });
        }
        let mut child = cmd.spawn().map_err(|source| SupervisorError::Spawn {
            service: s.plan.name.clone(),
            source,
        })?;
        let pid = child.id();
        if let Some(out) = child.stdout.take() {
            forward_lines(
                s.plan.name.clone(),
                out,
                Some((self.ready_tx.clone(), index, pid)),
            );
        }
        if let Some(err) = child.stderr.take() {
            forward_lines(s.plan.name.clone(), err, None);
        }
        s.child = Some(child);
        s.pid = pid;
        s.started = Instant::now();
        s.ready = false;
        tracing::debug!(service = %s.plan.name, pid, "started");
        Ok(())
    }

    fn start_all(&mut self, observers: &mut [&mut dyn Observer<'_>]) -> Result<(), SupervisorError> {
        let mut order: Vec<usize> = (0..self.services.len()).collect();
        order.sort_by_key(|&i| self.services[i].plan.start_rank);
        for i in order {
            self.spawn(i)?;
            for o in observers.iter_mut() {
                o.on_starting(&self.services[i].plan.name, READY_TIMEOUT);
            }
            self.wait_ready(i)?;
        }
        Ok(())
    }

    fn wait_ready(&mut self, index: usize) -> Result<(), SupervisorError> {
        let deadline = Instant::now() + READY_TIMEOUT;
        loop {
            match self.ready_rx.recv_timeout(Duration::from_millis(50)) {
                Ok(ev) => {
                    if self.mark_ready(&ev) == Some(index) {
                        return Ok(());
                    }
                }
                Err(_) => {
                    let s = &mut self.services[index];
                    if let Some(child) = &mut s.child
                        && let Ok(Some(status)) = child.try_wait()
                    {
                        s.child = None;
                        return Err(SupervisorError::ExitedDuringStartup {
                            service: s.plan.name.clone(),
                            status,
                        });
                    }
                    if Instant::now() > deadline {
                        return Err(SupervisorError::NotReady {
                            service: s.plan.name.clone(),
                            timeout: READY_TIMEOUT,
                        });
                    }
                }
            }
        }
    }

    /// Marks the service of a ready line ready (if that life still runs); returns its index.
    fn mark_ready(&mut self, ev: &ReadyEvent) -> Option<usize> {
        let s = self.services.get_mut(ev.service)?;
        if s.pid != ev.pid || s.child.is_none() {
            return None;
        }
        s.ready = true;
        if let Some(died) = s.died_at.take() {
            let ms = died.elapsed().as_secs_f64() * 1e3;
            s.restarts.ready_ms.push(ms);
            tracing::info!(service = %s.plan.name, pid = s.pid, "restarted, ready {ms:.0} ms after the exit was seen");
        }
        Some(ev.service)
    }

    /// Takes ready lines, notices exits, restarts what is due.
    fn supervise(&mut self) {
        while let Ok(ev) = self.ready_rx.try_recv() {
            self.mark_ready(&ev);
        }
        let now = Instant::now();
        let now_ns = monotonic_ns();
        for i in 0..self.services.len() {
            let s = &mut self.services[i];
            if let Some(at) = s.kill_at_ns
                && now_ns >= at
                && s.child.is_some()
            {
                s.kill_at_ns = None;
                tracing::warn!(service = %s.plan.name, pid = s.pid, "injected fault: SIGKILL");
                signal(s.pid, Signal::KILL);
            }
            if let Some(child) = &mut s.child
                && let Ok(Some(status)) = child.try_wait()
            {
                s.child = None;
                s.ready = false;
                let lived = now.duration_since(s.started);
                tracing::warn!(service = %s.plan.name, pid = s.pid, "exited: {status} after {:.1} s", lived.as_secs_f64());
                if s.plan.restart == RestartPolicy::Never {
                    if self.failure.is_none() {
                        self.failure = Some(SupervisorError::NoRestart {
                            service: s.plan.name.clone(),
                        });
                    }
                    continue;
                }
                if lived.as_secs_f64() > self.backoff.reset_after_s {
                    s.backoff_ms = self.backoff.initial_ms;
                }
                s.died_at = Some(now);
                // The launch file bounds the backoff; saturate all the same.
                s.restart_at = Some(later(now, s.backoff_ms));
                s.backoff_ms = s.backoff_ms.saturating_mul(2).min(self.backoff.max_ms);
            }
            if let Some(at) = s.restart_at
                && now >= at
            {
                s.restart_at = None;
                s.restarts.count += 1;
                if let Err(e) = self.spawn(i) {
                    tracing::error!(
                        "{e}: {}",
                        std::error::Error::source(&e).map_or(String::new(), ToString::to_string)
                    );
                    let s = &mut self.services[i];
                    s.restart_at = Some(later(now, s.backoff_ms));
                }
            }
        }
    }

    /// Producers first, so that the last frames still become poses; consumers last. The
    /// observers keep draining meanwhile.
    fn stop_all(&mut self, observers: &mut [&mut dyn Observer<'_>]) {
        let mut order: Vec<usize> = (0..self.services.len()).collect();
        order.sort_by_key(|&i| std::cmp::Reverse(self.services[i].plan.start_rank));
        for i in order {
            let s = &mut self.services[i];
            s.restart_at = None;
            let Some(child) = &mut s.child else { continue };
            signal(s.pid, Signal::TERM);
            let deadline = Instant::now() + STOP_TIMEOUT;
            loop {
                drain_all(observers);
                match child.try_wait() {
                    Ok(Some(_)) => break,
                    Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(5)),
                    _ => {
                        tracing::warn!(service = %s.plan.name, "did not stop, killing it");
                        signal(s.pid, Signal::KILL);
                        let _ = child.wait();
                        break;
                    }
                }
            }
            s.child = None;
            s.ready = false;
            let settle = Instant::now() + SETTLE_AFTER_STOP;
            while Instant::now() < settle {
                drain_all(observers);
                std::thread::sleep(Duration::from_millis(2));
            }
        }
        drain_all(observers);
        let nodes = tspose_node::list_nodes(&self.instance, true).unwrap_or_default();
        let alive: Vec<_> = nodes
            .iter()
            .filter(|(_, l)| *l == tspose_node::NodeLiveness::Alive)
            .collect();
        // The launcher's own node is the one expected.
        if alive.len() > 1 {
            tracing::warn!("nodes still alive after stop: {alive:?}");
        }
    }
}

/// `ms` after `now`, or the furthest instant this clock holds.
fn later(now: Instant, ms: u64) -> Instant {
    let mut d = Duration::from_millis(ms);
    loop {
        if let Some(t) = now.checked_add(d) {
            return t;
        }
        d /= 2;
    }
}

fn input_names(o: &dyn Observer<'_>) -> Vec<String> {
    o.inputs().iter().map(|i| i.name.to_string()).collect()
}

fn drain_all(observers: &mut [&mut dyn Observer<'_>]) {
    for o in observers.iter_mut() {
        for name in &input_names(&**o) {
            o.on_input(name);
        }
    }
}

/// The event handler of a running pipeline: inputs to their observers, supervision every
/// [`SUPERVISE_PERIOD`], a tick a second, the end of the run.
struct RunLoop<'a, 'o, 's> {
    supervisor: &'a mut Supervisor,
    observers: &'a mut [&'o mut dyn Observer<'s>],
    /// Per observer, the names of its inputs.
    input_names: Vec<Vec<String>>,
    started: Instant,
    end_at: Option<Instant>,
    next_supervise: Instant,
    next_second: Instant,
}

impl EventHandler for RunLoop<'_, '_, '_> {
    fn on_input(&mut self, input: &str) -> Flow {
        for (o, names) in self.observers.iter_mut().zip(&self.input_names) {
            if names.iter().any(|n| n == input) {
                o.on_input(input);
            }
        }
        Flow::Continue
    }
    fn next_deadline_ns(&mut self) -> Option<u64> {
        let mut next = self.next_supervise.min(self.next_second);
        if let Some(end) = self.end_at {
            next = next.min(end);
        }
        Some(monotonic_ns() + next.saturating_duration_since(Instant::now()).as_nanos() as u64)
    }
    fn on_deadline(&mut self, _now_ns: u64) -> Flow {
        let now = Instant::now();
        if now >= self.next_supervise {
            self.supervisor.supervise();
            self.next_supervise = now + SUPERVISE_PERIOD;
            let down = self.supervisor.down();
            for o in self.observers.iter_mut() {
                o.on_supervise(now, &down);
            }
        }
        if now >= self.next_second {
            let elapsed_s = now.duration_since(self.started).as_secs_f64();
            let down = self.supervisor.down();
            for o in self.observers.iter_mut() {
                o.on_second(elapsed_s, &down);
            }
            self.next_second += Duration::from_secs(1);
        }
        if self.supervisor.failure.is_some() || self.end_at.is_some_and(|end| now >= end) {
            return Flow::Stop;
        }
        Flow::Continue
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plan_topics() {
        let plan = ServicePlan {
            name: "spot".into(),
            spec_path: PathBuf::from("spot.spec.toml"),
            restart: RestartPolicy::OnFailure,
            start_rank: 1,
            publishes: vec!["spot".into()],
            subscribes: vec!["frames".into()],
        };
        assert!(plan.publishes("spot") && !plan.publishes("frames"));
        assert!(plan.subscribes("frames") && !plan.subscribes("spot"));
    }

    #[test]
    fn a_kill_is_scheduled_only_for_a_service_of_the_run() {
        let plan = ServicePlan {
            name: "spot".into(),
            spec_path: PathBuf::from("spot.spec.toml"),
            restart: RestartPolicy::OnFailure,
            start_rank: 1,
            publishes: vec![],
            subscribes: vec![],
        };
        let mut s = Supervisor::new("t", vec![plan], RestartBackoff::default());
        assert!(s.kill_at("spot", 1).is_ok());
        assert!(matches!(
            s.kill_at("camera", 1),
            Err(SupervisorError::UnknownService { .. })
        ));
    }
}
