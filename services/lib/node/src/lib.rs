//! The node runtime of tspose: every service process runs in one [`Runtime`]. It owns the
//! iceoryx2 node, opens topics with the instance's sizes (each paired with an event service so
//! that subscribers wake through a WaitSet), stamps and counts messages, publishes the
//! service's [`ServiceStats`] once a second, and stops cleanly on SIGINT/SIGTERM.
//! [`source`] is the lifecycle every acquisition service shares (device thread → ring →
//! wake-up → clock mapping → publish).

pub mod affinity;
pub mod context;
pub mod error;
pub mod ports;
pub mod predict;
pub mod source;
pub mod topics;
pub mod wake;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use std::cell::Cell;
use std::cell::RefCell;
use std::fmt::Debug;
use std::time::Duration;
use tspose_ipc_types::{ServiceHealth, ServiceStats, clock_state, health_state, service_name, topic};

pub use context::ServiceContext;
pub use error::{NodeError, SendError};
pub use ports::{
    FrameBuf, FramePublisher, FrameSubscriber, GapCounter, LoanedFrame, Publisher, Sequenced, SetSequence,
    Subscriber, WrittenFrame,
};
pub use predict::WaitMode;
pub use topics::{TopicSettings, TopicsConfig};
pub use tspose_time::monotonic_ns;
pub use wake::{WakeReceiver, Waker};

/// Logs to stderr with `RUST_LOG` (default `info`), the chatter of iceoryx2 and RustDDS kept at
/// warnings; colour codes only on a terminal.
pub fn init_tracing() {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new("info,iceoryx2_bb_loggers=error,rustdds=warn")
    });
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .try_init();
    iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Warn);
}

/// Counters of a service, reported in its [`ServiceStats`].
#[derive(Debug, Default)]
pub struct Counters {
    pub processed: Cell<u64>,
    pub published: Cell<u64>,
    pub lost_inputs: Cell<u64>,
    /// Restarts of an input's sender seen in its sequence numbers (not losses; every
    /// subscriber of the runtime adds to it).
    pub sender_restarts: std::rc::Rc<Cell<u64>>,
    pub errors: Cell<u64>,
    /// CPU a simulated source spent simulating (rendering), reported apart from the service's own.
    pub sim_cpu_ns: Cell<u64>,
}

impl Counters {
    pub fn add(cell: &Cell<u64>, n: u64) {
        cell.set(cell.get().wrapping_add(n));
    }
}

fn saturated_u32(n: u64) -> u32 {
    u32::try_from(n).unwrap_or(u32::MAX)
}

/// What the handler wants next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    Stop,
}

/// How a port finds its topic: created with the instance's sizes, or an existing one opened
/// whatever its sizes (tools attaching to a running pipeline).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sizing {
    Instance,
    Existing,
}

fn invalid_name<E>(name: &str) -> impl FnOnce(E) -> NodeError + '_ {
    move |_| NodeError::InvalidName { name: name.into() }
}

/// What the service's health message says besides its counters.
#[derive(Debug)]
struct HealthState {
    state: u32,
    restarts: u32,
    clock_state: u32,
    expected_output_rate_hz: f64,
    last_error: Option<(u32, String)>,
    /// (time, processed, published, errors, lost) at the last health message.
    last: (u64, u64, u64, u64, u64),
    /// When errors or losses last grew, and when the service last published.
    trouble_ns: Option<u64>,
    output_ns: u64,
    /// An acquisition service: publishing nothing is a fault.
    producer: bool,
}

/// How long errors, losses or a silent producer keep a service `degraded`.
pub const DEGRADED_HOLD_NS: u64 = 3_000_000_000;

/// Codes of [`ServiceHealth::last_error_code`].
pub mod error_code {
    pub const DEVICE: u32 = 1;
    pub const PUBLISH: u32 = 2;
    pub const FATAL: u32 = 3;
}

/// The per-process runtime.
pub struct Runtime {
    node: Node<ipc::Service>,
    instance: String,
    service: String,
    topics: TopicsConfig,
    counters: Counters,
    stats: Option<Publisher<ServiceStats>>,
    health: Option<Publisher<ServiceHealth>>,
    health_state: RefCell<HealthState>,
    started_ns: u64,
    wait: Cell<WaitMode>,
}

impl Runtime {
    /// Creates the iceoryx2 node `tspose-<instance>-<service>` (which removes the resources of
    /// dead nodes) and the service's stats publisher.
    pub fn new(instance: &str, service: &str, topics: TopicsConfig) -> Result<Self, NodeError> {
        let mut rt = Self::new_tool(instance, service, topics)?;
        rt.stats = Some(rt.publisher::<ServiceStats>(topic::STATS)?);
        rt.health = Some(rt.publisher::<ServiceHealth>(topic::HEALTH)?);
        Ok(rt)
    }

    /// A runtime for tools (launcher, echo, monitor, recorder): no stats of its own.
    pub fn new_tool(instance: &str, service: &str, topics: TopicsConfig) -> Result<Self, NodeError> {
        let name = format!("tspose-{instance}-{service}");
        let node_name: NodeName = name.as_str().try_into().map_err(invalid_name(&name))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .create::<ipc::Service>()
            .map_err(|source| NodeError::CreateNode {
                name: name.clone(),
                source,
            })?;
        let cleanup = node.try_cleanup_dead_nodes();
        tracing::debug!(?cleanup, "dead nodes cleaned");
        Ok(Self {
            node,
            instance: instance.to_string(),
            service: service.to_string(),
            topics,
            counters: Counters::default(),
            stats: None,
            health: None,
            health_state: RefCell::new(HealthState {
                state: health_state::STARTING,
                restarts: 0,
                clock_state: clock_state::NONE,
                expected_output_rate_hz: f64::NAN,
                last_error: None,
                last: (monotonic_ns(), 0, 0, 0, 0),
                trouble_ns: None,
                output_ns: monotonic_ns(),
                producer: false,
            }),
            started_ns: monotonic_ns(),
            wait: Cell::new(WaitMode::Event),
        })
    }

    /// How [`Self::run`] waits for the paced inputs (the `[[service]]` entry's `wait`).
    pub fn set_wait_mode(&self, mode: WaitMode) {
        self.wait.set(mode);
    }

    pub fn wait_mode(&self) -> WaitMode {
        self.wait.get()
    }

    pub fn instance(&self) -> &str {
        &self.instance
    }
    pub fn service(&self) -> &str {
        &self.service
    }
    pub fn counters(&self) -> &Counters {
        &self.counters
    }
    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }
    pub fn topics(&self) -> &TopicsConfig {
        &self.topics
    }

    fn listener(&self, topic: &str) -> Result<Listener<ipc::Service>, NodeError> {
        ports::event_service(self, topic)?
            .listener_builder()
            .create()
            .map_err(|source| NodeError::Listener {
                topic: topic.into(),
                source,
            })
    }

    fn notifier(&self, topic: &str) -> Result<Notifier<ipc::Service>, NodeError> {
        ports::event_service(self, topic)?
            .notifier_builder()
            .create()
            .map_err(|source| NodeError::Notifier {
                topic: topic.into(),
                source,
            })
    }

    /// A publisher of fixed-size messages on `tspose/<instance>/<topic>`.
    pub fn publisher<T: ZeroCopySend + Debug + Copy + 'static>(
        &self,
        topic: &str,
    ) -> Result<Publisher<T>, NodeError> {
        Publisher::create(self, topic)
    }

    /// A subscriber of fixed-size messages with its wake-up listener.
    pub fn subscriber<T: ZeroCopySend + Debug + Copy + Sequenced + 'static>(
        &self,
        topic: &str,
    ) -> Result<Subscriber<T>, NodeError> {
        Subscriber::create(self, topic, Sizing::Instance)
    }

    /// A subscriber of an existing topic, whatever its sizes (for tools attaching to a running
    /// pipeline).
    pub fn attach_subscriber<T: ZeroCopySend + Debug + Copy + Sequenced + 'static>(
        &self,
        topic: &str,
    ) -> Result<Subscriber<T>, NodeError> {
        Subscriber::create(self, topic, Sizing::Existing)
    }

    /// The frame topic's publisher: `[u8]` slices of up to `max_frame_bytes` with a [`FrameHeader`].
    pub fn frame_publisher(&self, max_frame_bytes: usize) -> Result<FramePublisher, NodeError> {
        FramePublisher::create(self, max_frame_bytes, 2)
    }

    /// A frame publisher that can hold `max_loaned` frames loaned at once (a zero-copy camera
    /// keeps one per device buffer, plus one for copies).
    pub fn frame_publisher_with_loans(
        &self,
        max_frame_bytes: usize,
        max_loaned: usize,
    ) -> Result<FramePublisher, NodeError> {
        FramePublisher::create(self, max_frame_bytes, max_loaned)
    }

    pub fn frame_subscriber(&self) -> Result<FrameSubscriber, NodeError> {
        FrameSubscriber::create(self, Sizing::Instance)
    }

    /// The frame subscriber of a running pipeline, whatever its sizes (recorder, tools).
    pub fn attach_frame_subscriber(&self) -> Result<FrameSubscriber, NodeError> {
        FrameSubscriber::create(self, Sizing::Existing)
    }

    /// A wake-up channel for another thread of this process (a device reader handing samples
    /// over an `rtrb` ring): the [`Waker`] goes to the thread, the [`WakeReceiver`] into
    /// [`Runtime::run`] as an input named `label`. No second iceoryx2 node, no event service.
    pub fn wake_channel(&self, label: &str) -> Result<(WakeReceiver, Waker), NodeError> {
        wake::channel(label)
    }

    /// How many times the launcher restarted this service before this life.
    pub fn set_restarts(&self, restarts: u32) {
        self.health_state.borrow_mut().restarts = restarts;
    }

    /// The service's device time mapping (one of [`clock_state`]).
    pub fn set_clock_state(&self, state: u32) {
        self.health_state.borrow_mut().clock_state = state;
    }

    /// An acquisition service: a second of publishing nothing makes it `degraded`.
    pub fn set_producer(&self) {
        self.health_state.borrow_mut().producer = true;
    }

    /// What the source is configured to produce, for the health message.
    pub fn set_expected_output_rate_hz(&self, hz: f64) {
        self.health_state.borrow_mut().expected_output_rate_hz = hz;
    }

    /// Remembers the last error for the health message (one of [`error_code`]).
    pub fn set_last_error(&self, code: u32, text: &str) {
        self.health_state.borrow_mut().last_error = Some((code, text.to_string()));
    }

    /// The service stops on `error`: a last health message says so.
    pub fn report_failure(&self, error: &str) {
        {
            let mut h = self.health_state.borrow_mut();
            h.state = health_state::FAILED;
            h.last_error = Some((error_code::FATAL, error.to_string()));
        }
        self.publish_health(monotonic_ns());
    }

    fn publish_health(&self, now_ns: u64) {
        let Some(p) = &self.health else { return };
        let c = &self.counters;
        let mut h = self.health_state.borrow_mut();
        let (t0, processed0, published0, errors0, lost0) = h.last;
        let span_s = now_ns.saturating_sub(t0) as f64 * 1e-9;
        let rate = |now: u64, then: u64| now.saturating_sub(then) as f64 / span_s.max(1e-3);
        let (errors, lost) = (c.errors.get(), c.lost_inputs.get());
        if errors > errors0 || lost > lost0 {
            h.trouble_ns = Some(now_ns);
        }
        if c.published.get() > published0 {
            h.output_ns = now_ns;
        }
        let recent = |t: u64| now_ns.saturating_sub(t) <= DEGRADED_HOLD_NS;
        let silent = h.producer && !recent(h.output_ns);
        let troubled = h.trouble_ns.is_some_and(recent) || silent || h.clock_state == clock_state::RELOCKING;
        let state = match h.state {
            health_state::READY | health_state::DEGRADED if troubled => health_state::DEGRADED,
            health_state::READY | health_state::DEGRADED => health_state::READY,
            other => other,
        };
        let mut msg = ServiceHealth {
            time_ns: now_ns,
            input_rate_hz: rate(c.processed.get(), processed0),
            output_rate_hz: rate(c.published.get(), published0),
            expected_output_rate_hz: h.expected_output_rate_hz,
            errors,
            lost_inputs: lost,
            sender_restarts: saturated_u32(c.sender_restarts.get()),
            pid: std::process::id(),
            restarts: h.restarts,
            state,
            clock_state: h.clock_state,
            last_error_code: h.last_error.as_ref().map_or(0, |e| e.0),
            ..ServiceHealth::default()
        };
        msg.set_service(&self.service);
        if let Some((_, text)) = &h.last_error {
            msg.set_last_error(text);
        }
        h.last = (now_ns, c.processed.get(), c.published.get(), errors, lost);
        drop(h);
        if let Err(e) = p.send(msg) {
            tracing::debug!("health not sent: {e}");
        }
    }

    /// Tells the launcher that every port is open (a line on stdout it waits for).
    pub fn signal_ready(&self) {
        {
            let mut h = self.health_state.borrow_mut();
            if h.state == health_state::STARTING {
                h.state = health_state::READY;
                h.output_ns = monotonic_ns();
            }
        }
        use std::io::Write;
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{READY_LINE}");
        let _ = out.flush();
        tracing::info!(instance = %self.instance, "{} ready", self.service);
    }

    /// Publishes this service's counters now.
    pub fn publish_stats(&self) {
        let Some(p) = &self.stats else { return };
        let c = &self.counters;
        let mut s = ServiceStats {
            time_ns: monotonic_ns(),
            processed: c.processed.get(),
            published: c.published.get(),
            lost_inputs: c.lost_inputs.get(),
            errors: c.errors.get(),
            process_cpu_ns: tspose_time::process_cpu_ns(),
            sim_cpu_ns: c.sim_cpu_ns.get(),
            pid: std::process::id(),
            sender_restarts: saturated_u32(c.sender_restarts.get()),
            ..ServiceStats::default()
        };
        s.set_service(&self.service);
        if let Err(e) = p.send(s) {
            tracing::debug!("stats not sent: {e}");
        }
        self.publish_health(s.time_ns);
    }

    /// The event loop: waits on the inputs and the handler's next deadline without polling,
    /// drains each woken input's notifications, and calls the handler with the input's name.
    /// With [`WaitMode::Predictive`] it sleeps until shortly before a paced input's next sample
    /// is expected and polls for it until it arrives or the window ends ([`predict`]).
    /// Stats go out once a second. Returns on SIGINT/SIGTERM or when the handler says
    /// [`Flow::Stop`].
    pub fn run(&self, inputs: &[Input<'_>], handler: &mut dyn EventHandler) -> Result<(), NodeError> {
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(NodeError::WaitSetCreate)?;
        let mut guards = Vec::with_capacity(inputs.len());
        for input in inputs {
            let guard = match input.wake {
                InputWake::Listener(l) => waitset.attach_notification(l),
                InputWake::Thread(w) => waitset.attach_notification(w.socket()),
            };
            guards.push(guard.map_err(NodeError::WaitSetAttach)?);
        }
        let descriptors = input_descriptors(inputs);
        let mut watched: Vec<rustix::event::PollFd<'_>> = descriptors
            .iter()
            .map(|fd| rustix::event::PollFd::new(fd, rustix::event::PollFlags::IN))
            .collect();
        let stats_guard = waitset
            .attach_interval(Duration::from_secs(1))
            .map_err(NodeError::WaitSetAttach)?;
        let predictive = self.wait.get() == WaitMode::Predictive;
        let mut predictors: Vec<Option<predict::ArrivalPredictor>> = inputs
            .iter()
            .map(|i| (predictive && i.paced.is_some()).then(predict::ArrivalPredictor::default))
            .collect();
        if predictive || inputs.is_empty() {
            predict::sharpen_timers();
        }
        self.publish_stats();
        let mut stop = false;
        let mut tally = predict::Tally::default();
        while !stop {
            let deadline = handler.next_deadline_ns();
            let now = monotonic_ns();
            if let Some(d) = deadline
                && d <= now
            {
                stop = handler.on_deadline(now) == Flow::Stop;
                continue;
            }
            let window = predictors
                .iter()
                .flatten()
                .filter_map(|p| p.window(now))
                .min_by_key(|w| w.start_ns);
            let polling = window.is_some_and(|w| w.start_ns <= now);
            if tally.polling(polling, now) {
                handler.on_window(now);
            }
            if polling {
                for (input, p) in inputs.iter().zip(&mut predictors) {
                    if let (Some(p), Some(probe)) = (p, input.paced)
                        && probe.has_data()
                    {
                        p.arrived(monotonic_ns(), true);
                        tracing::trace!(name = input.name, "polled");
                        tally.polled += 1;
                        if handler.on_input(input.name) == Flow::Stop {
                            stop = true;
                            break;
                        }
                    }
                }
                if stop {
                    break;
                }
            }
            // The WaitSet's epoll rounds its timeout up to whole milliseconds: the last stretch
            // before a polling window (or a deadline of a loop without inputs, a replay's) is
            // waited with `ppoll` on the inputs' descriptors, to the nanosecond; a sample that
            // comes early ends it and is served by the WaitSet pass below.
            let precise = match window {
                Some(w) if !polling => Some(deadline.map_or(w.start_ns, |d| d.min(w.start_ns))),
                None if inputs.is_empty() => deadline,
                _ => None,
            };
            let mut until = deadline;
            let mut slept = false;
            if let Some(t) = precise {
                let left = t - now;
                if left <= predict::PRECISE_SLEEP_NS {
                    wait_precisely(&mut watched, left);
                    // The WaitSet is still looked at (without waiting): stats, signals, inputs.
                    slept = true;
                } else {
                    // Wakes between 1.5 and 0.5 ms before `t`.
                    until = Some(t - predict::PRECISE_SLEEP_NS);
                }
            }
            let timeout = if polling || slept {
                Duration::ZERO
            } else {
                until.map_or(Duration::from_secs(1), |d| {
                    Duration::from_nanos(d - now).max(Duration::from_micros(1))
                })
            };
            tracing::trace!(?timeout, polling, ?window, "wait");
            let mut woken = false;
            let result = waitset
                .wait_and_process_once_with_timeout(
                    |id: WaitSetAttachmentId<ipc::Service>| {
                        for ((input, g), p) in inputs.iter().zip(&guards).zip(&mut predictors) {
                            if !id.has_event_from(g) {
                                continue;
                            }
                            input.wake.drain();
                            if let (Some(p), Some(probe)) = (p, input.paced) {
                                // Taken by polling before its notification came.
                                if !probe.has_data() {
                                    tracing::trace!(name = input.name, "event after poll");
                                    continue;
                                }
                                tracing::trace!(name = input.name, polling, "event");
                                let t = monotonic_ns();
                                if polling {
                                    tally.polled += 1;
                                } else {
                                    tally.woken(t, window);
                                }
                                p.arrived(t, polling);
                            }
                            woken = true;
                            if handler.on_input(input.name) == Flow::Stop {
                                stop = true;
                                return CallbackProgression::Stop;
                            }
                        }
                        if id.has_event_from(&stats_guard) {
                            self.publish_stats();
                        }
                        CallbackProgression::Continue
                    },
                    timeout,
                )
                .map_err(NodeError::WaitSetRun)?;
            // `Interrupt` is any signal that ended the wait (EINTR); a SIGINT among them is
            // reported as `TerminationRequest` by the next pass.
            if result == WaitSetRunResult::TerminationRequest {
                tracing::info!("{}: termination requested", self.service);
                break;
            }
            if polling && !woken {
                // Two cores, three busy processes at a frame's arrival: let the others run.
                std::thread::yield_now();
            }
        }
        self.publish_stats();
        if predictive {
            let p = predictors.iter().flatten().next();
            tracing::info!(
                caught_polling = tally.polled,
                woken_by_event = tally.woken,
                woken_early = tally.early,
                woken_in_window = tally.in_window,
                woken_late = tally.late,
                woken_unpredicted = tally.unpredicted,
                polling_s = tally.polling_ns as f64 * 1e-9,
                period_us = p.and_then(|p| p.period_ns()).map(|x| x * 1e-3),
                spread_us = p.and_then(|p| p.spread_ns()).map(|x| x * 1e-3),
                "{}: predictive wait",
                self.service
            );
        }
        tracing::info!(
            processed = self.counters.processed.get(),
            published = self.counters.published.get(),
            lost_inputs = self.counters.lost_inputs.get(),
            sender_restarts = self.counters.sender_restarts.get(),
            errors = self.counters.errors.get(),
            uptime_s = (monotonic_ns() - self.started_ns) as f64 * 1e-9,
            "{} stopped",
            self.service
        );
        Ok(())
    }
}

/// What a service does when the runtime wakes it.
pub trait EventHandler {
    /// The input of this name (a topic, or a wake channel's label) was notified (already drained).
    fn on_input(&mut self, _input: &str) -> Flow {
        Flow::Continue
    }
    /// The next instant (CLOCK_MONOTONIC ns) the service wants [`Self::on_deadline`] called.
    fn next_deadline_ns(&mut self) -> Option<u64> {
        None
    }
    fn on_deadline(&mut self, _now_ns: u64) -> Flow {
        Flow::Continue
    }
    /// A polling window opened ([`WaitMode::Predictive`]): the paced input is due. A handler
    /// may rehearse what that input will need, without effect, so that it finds its code and
    /// data in the caches.
    fn on_window(&mut self, _now_ns: u64) {}
}

/// An [`EventHandler`] that only reacts to inputs.
pub struct OnInput<F: FnMut(&str) -> Flow>(pub F);

impl<F: FnMut(&str) -> Flow> EventHandler for OnInput<F> {
    fn on_input(&mut self, input: &str) -> Flow {
        (self.0)(input)
    }
}

/// The wake-up listener type every port pairs with.
pub type NodeListener = Listener<ipc::Service>;

/// What wakes the loop for an input.
#[derive(Clone, Copy)]
pub enum InputWake<'a> {
    /// A topic's event listener.
    Listener(&'a NodeListener),
    /// A thread of this process.
    Thread(&'a WakeReceiver),
}

impl InputWake<'_> {
    /// The descriptor the WaitSet watches for this input.
    fn file_descriptor(&self) -> &iceoryx2_bb_posix::file_descriptor::FileDescriptor {
        use iceoryx2_bb_posix::file_descriptor::FileDescriptorBased;
        match self {
            Self::Listener(l) => l.file_descriptor(),
            Self::Thread(w) => w.socket().file_descriptor(),
        }
    }

    fn drain(&self) {
        match self {
            Self::Listener(l) => {
                if let Err(e) = l.try_wait(|_| {}) {
                    tracing::warn!("listener: {e:?}");
                }
            }
            Self::Thread(w) => w.drain(),
        }
    }
}

/// The inputs' descriptors, for [`wait_precisely`].
fn input_descriptors<'a>(inputs: &'a [Input<'_>]) -> Vec<rustix::fd::BorrowedFd<'a>> {
    inputs
        .iter()
        // SAFETY: each descriptor is owned by its input's listener or socket, which `inputs`
        // borrows for as long as the borrowed descriptor lives.
        .map(|i| unsafe { rustix::fd::BorrowedFd::borrow_raw(i.wake.file_descriptor().native_handle()) })
        .collect()
}

/// Waits until one of the inputs' descriptors is readable or `timeout_ns` has passed
/// (`ppoll`, nanosecond timeout).
fn wait_precisely(watched: &mut [rustix::event::PollFd<'_>], timeout_ns: u64) {
    let timeout = rustix::time::Timespec {
        tv_sec: (timeout_ns / 1_000_000_000) as i64,
        tv_nsec: (timeout_ns % 1_000_000_000) as i64,
    };
    match rustix::event::poll(watched, Some(&timeout)) {
        Ok(_) | Err(rustix::io::Errno::INTR) => {}
        Err(e) => {
            tracing::debug!("ppoll: {e}");
            std::thread::sleep(Duration::from_nanos(timeout_ns));
        }
    }
}

/// Whether an input holds a message (for polling it).
pub trait HasData {
    fn has_data(&self) -> bool;
}

/// A named input of the event loop.
#[derive(Clone, Copy)]
pub struct Input<'a> {
    pub name: &'a str,
    pub wake: InputWake<'a>,
    /// The input that paces the service (its samples come at a rate): with
    /// [`WaitMode::Predictive`] the runtime polls it around its expected arrivals.
    pub paced: Option<&'a dyn HasData>,
}

impl<'a> Input<'a> {
    /// This input as the one pacing the service.
    pub fn paced(self, probe: &'a dyn HasData) -> Self {
        Self {
            paced: Some(probe),
            ..self
        }
    }
}

/// The line a service prints on stdout when its ports are open.
pub const READY_LINE: &str = "tspose-service-ready";

/// State of an iceoryx2 node as seen by [`list_nodes`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeLiveness {
    Alive,
    Dead,
    Other,
}

/// The iceoryx2 nodes whose name starts with `tspose-<instance>-`; dead ones are cleaned
/// up (their stale resources removed) when `cleanup` is set.
pub fn list_nodes(instance: &str, cleanup: bool) -> Result<Vec<(String, NodeLiveness)>, NodeError> {
    use iceoryx2::node::NodeView;
    let prefix = format!("tspose-{instance}-");
    let mut found = Vec::new();
    Node::<ipc::Service>::list(Config::global_config(), |state| {
        let (name, liveness) = match &state {
            NodeState::Alive(v) => (
                v.details().as_ref().map(|d| d.name().to_string()),
                NodeLiveness::Alive,
            ),
            NodeState::Dead(v) => {
                let name = v.details().as_ref().map(|d| d.name().to_string());
                if cleanup && name.as_deref().is_some_and(|n| n.starts_with(&prefix)) {
                    let _ = v.clone().try_remove_stale_resources();
                }
                (name, NodeLiveness::Dead)
            }
            _ => (None, NodeLiveness::Other),
        };
        if let Some(n) = name
            && n.starts_with(&prefix)
        {
            found.push((n, liveness));
        }
        CallbackProgression::Continue
    })
    .map_err(NodeError::ListNodes)?;
    Ok(found)
}

/// The iceoryx2 service name of a topic of this runtime's instance.
fn topic_service_name(rt: &Runtime, topic: &str) -> Result<ServiceName, NodeError> {
    let name = service_name(&rt.instance, topic);
    name.as_str().try_into().map_err(invalid_name(&name))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A loop without inputs whose deadlines come faster than the precise-sleep stretch (a
    /// 2 kHz source) still looks at its WaitSet: the stats go out every second.
    #[test]
    fn fast_deadlines_without_inputs_still_publish_stats() {
        let instance = format!("fastdl{}", std::process::id());
        let rt = Runtime::new(&instance, "src", TopicsConfig::default()).unwrap();
        let tool = Runtime::new_tool(&instance, "probe", TopicsConfig::default()).unwrap();
        let stats = tool.subscriber::<ServiceStats>(topic::STATS).unwrap();
        struct Fast {
            next_ns: u64,
            until_ns: u64,
            ticks: u64,
        }
        impl EventHandler for Fast {
            fn next_deadline_ns(&mut self) -> Option<u64> {
                Some(self.next_ns)
            }
            fn on_deadline(&mut self, now_ns: u64) -> Flow {
                self.ticks += 1;
                self.next_ns += 500_000;
                if now_ns >= self.until_ns {
                    Flow::Stop
                } else {
                    Flow::Continue
                }
            }
        }
        let t0 = monotonic_ns();
        let mut h = Fast {
            next_ns: t0,
            until_ns: t0 + 2_500_000_000,
            ticks: 0,
        };
        rt.run(&[], &mut h).unwrap();
        let mut n = 0;
        stats.drain(|_| n += 1).unwrap();
        // At the start, at 1 s and 2 s, at the end.
        assert!(n >= 4, "{n} stats messages");
        assert!(h.ticks > 4000, "{} ticks", h.ticks);
    }
    /// Issue 34, defect 13: a sample numbered `u64::MAX` is a restart of its sender, reported
    /// in the stats and health apart from the losses (which it used to add ≈ 1.8e19 to).
    #[test]
    fn sender_restarts_are_reported_apart_from_losses() {
        use tspose_ipc_types::Pose;
        let instance = format!("restarts{}", std::process::id());
        let rt = Runtime::new(&instance, "fusion", TopicsConfig::default()).unwrap();
        let tool = Runtime::new_tool(&instance, "probe", TopicsConfig::default()).unwrap();
        let (stats, health) = (
            tool.subscriber::<ServiceStats>(topic::STATS).unwrap(),
            tool.subscriber::<ServiceHealth>(topic::HEALTH).unwrap(),
        );
        let poses = tool.publisher::<Pose>(topic::POSE).unwrap();
        let sub = rt.subscriber::<Pose>(topic::POSE).unwrap();
        for sequence in [1, 2, u64::MAX, 3, 5] {
            poses
                .send(Pose {
                    sequence,
                    ..Pose::default()
                })
                .unwrap();
        }
        let lost = sub.drain(|_| {}).unwrap();
        Counters::add(&rt.counters().lost_inputs, lost);
        assert_eq!((lost, sub.lost(), sub.sender_restarts()), (1, 1, 2));
        rt.publish_stats();
        let (mut s, mut h) = (None, None);
        stats.drain(|m| s = Some(*m)).unwrap();
        health.drain(|m| h = Some(*m)).unwrap();
        let (s, h) = (s.unwrap(), h.unwrap());
        assert_eq!((s.lost_inputs, s.sender_restarts), (1, 2));
        assert_eq!((h.lost_inputs, h.sender_restarts), (1, 2));
    }

    /// A signal that is no termination request (job control's SIGSTOP/SIGCONT, a debugger
    /// attaching, a handled SIGUSR1) interrupts the WaitSet's wait; the loop goes on.
    #[test]
    fn an_interrupted_wait_is_no_stop() {
        extern "C" fn ignore(_: libc::c_int) {}
        // SAFETY: the handler does nothing, which is async-signal-safe.
        unsafe { libc::signal(libc::SIGUSR1, ignore as *const () as libc::sighandler_t) };
        struct Once {
            at_ns: u64,
            ticks: u32,
        }
        impl EventHandler for Once {
            fn next_deadline_ns(&mut self) -> Option<u64> {
                Some(self.at_ns)
            }
            fn on_deadline(&mut self, _now_ns: u64) -> Flow {
                self.ticks += 1;
                Flow::Stop
            }
        }
        let instance = format!("eintr{}", std::process::id());
        let looping = std::thread::spawn(move || {
            let rt = Runtime::new(&instance, "svc", TopicsConfig::default()).unwrap();
            let t0 = monotonic_ns();
            let mut h = Once {
                at_ns: t0 + 600_000_000,
                ticks: 0,
            };
            rt.run(&[], &mut h).unwrap();
            (h.ticks, monotonic_ns() - t0)
        });
        std::thread::sleep(Duration::from_millis(200));
        use std::os::unix::thread::JoinHandleExt;
        // SAFETY: the thread is alive (it is joined below, after its 600 ms deadline).
        assert_eq!(
            unsafe { libc::pthread_kill(looping.as_pthread_t(), libc::SIGUSR1) },
            0
        );
        let (ticks, elapsed_ns) = looping.join().unwrap();
        assert_eq!(ticks, 1, "the loop stopped before its deadline");
        assert!(elapsed_ns >= 590_000_000, "{elapsed_ns} ns");
    }
}
