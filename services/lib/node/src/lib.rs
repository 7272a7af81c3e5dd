//! The node runtime of tspose: every service process runs in one [`Runtime`]. It owns the
//! iceoryx2 node, opens topics with the instance's sizes (each paired with an event service so
//! that subscribers wake through a WaitSet), stamps and counts messages, publishes the
//! service's [`ServiceStats`] once a second, and stops cleanly on SIGINT/SIGTERM.

pub mod context;
pub mod topics;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use std::cell::Cell;
use std::fmt::Debug;
use std::time::Duration;
use tspose_ipc_types::{FrameHeader, ServiceStats, Stamped, service_name, stage, topic};

pub use context::ServiceContext;
pub use topics::{TopicSettings, TopicsConfig};
pub use tspose_time::monotonic_ns;

#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    #[error("iceoryx2: {what}: {detail}")]
    Ipc { what: String, detail: String },
}

type PubSubFactory<T, H> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, H>;

/// The instance's queue sizes on a publish-subscribe service builder.
macro_rules! with_sizes {
    ($builder:expr, $s:expr, $overflow:expr) => {{
        let s: TopicSettings = $s;
        $builder
            .max_publishers(s.max_publishers)
            .max_subscribers(s.max_subscribers)
            .subscriber_max_buffer_size(s.buffer)
            .history_size(s.history)
            .enable_safe_overflow($overflow)
    }};
}

fn ipc<E: Debug>(what: impl Into<String>) -> impl FnOnce(E) -> NodeError {
    let what = what.into();
    move |e| NodeError::Ipc {
        what,
        detail: format!("{e:?}"),
    }
}

/// Logs to stderr with `RUST_LOG` (default `info`), iceoryx2's own chatter kept at warnings;
/// colours only when stderr is a terminal (log files and the launcher's pipes get plain text).
pub fn init_tracing() {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,iceoryx2_bb_loggers=error"));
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
    pub errors: Cell<u64>,
    pub sim_cpu_ns: Cell<u64>,
}

impl Counters {
    pub fn add(cell: &Cell<u64>, n: u64) {
        cell.set(cell.get().wrapping_add(n));
    }
}

/// What the handler wants next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    Stop,
}

/// The per-process runtime.
pub struct Runtime {
    node: Node<ipc::Service>,
    instance: String,
    service: String,
    topics: TopicsConfig,
    counters: Counters,
    stats: Option<Publisher<ServiceStats>>,
    started_ns: u64,
}

impl Runtime {
    /// Creates the iceoryx2 node `tspose-<instance>-<service>` (which removes the resources of
    /// dead nodes) and the service's stats publisher.
    pub fn new(instance: &str, service: &str, topics: TopicsConfig) -> Result<Self, NodeError> {
        let mut rt = Self::new_tool(instance, service, topics)?;
        rt.stats = Some(rt.publisher::<ServiceStats>(topic::STATS)?);
        Ok(rt)
    }

    /// A runtime for tools (launcher, echo, monitor, recorder): no stats of its own.
    pub fn new_tool(instance: &str, service: &str, topics: TopicsConfig) -> Result<Self, NodeError> {
        let name = format!("tspose-{instance}-{service}");
        let node_name: NodeName = name
            .as_str()
            .try_into()
            .map_err(ipc(format!("node name {name}")))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .create::<ipc::Service>()
            .map_err(ipc(format!("create node {name}")))?;
        let cleanup = node.try_cleanup_dead_nodes();
        tracing::debug!(?cleanup, "dead nodes cleaned");
        Ok(Self {
            node,
            instance: instance.to_string(),
            service: service.to_string(),
            topics,
            counters: Counters::default(),
            stats: None,
            started_ns: monotonic_ns(),
        })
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

    fn event_port(
        &self,
        topic: &str,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, NodeError> {
        let name = service_name(&self.instance, topic);
        let sn: ServiceName = name
            .as_str()
            .try_into()
            .map_err(ipc(format!("service name {name}")))?;
        self.node
            .service_builder(&sn)
            .event()
            .max_notifiers(16)
            .max_listeners(16)
            .open_or_create()
            .map_err(ipc(format!("event service {name}")))
    }

    fn pubsub_name(&self, topic: &str) -> Result<ServiceName, NodeError> {
        let name = service_name(&self.instance, topic);
        name.as_str()
            .try_into()
            .map_err(ipc(format!("service name {name}")))
    }

    /// The publish-subscribe service of a topic: opened or created with the instance's sizes
    /// (`sized`), or opened whatever its sizes (tools attaching to a running pipeline).
    fn typed_service<T: ZeroCopySend + Debug + Copy + 'static>(
        &self,
        topic: &str,
        sized: bool,
    ) -> Result<PubSubFactory<T, ()>, NodeError> {
        let b = self
            .node
            .service_builder(&self.pubsub_name(topic)?)
            .publish_subscribe::<T>();
        if sized {
            with_sizes!(b, self.topics.get(topic), self.topics.safe_overflow)
                .open_or_create()
                .map_err(ipc(format!("topic {topic}")))
        } else {
            b.open().map_err(ipc(format!(
                "topic {topic} (is the pipeline of instance `{}` running?)",
                self.instance
            )))
        }
    }

    fn frame_service(&self, sized: bool) -> Result<PubSubFactory<[u8], FrameHeader>, NodeError> {
        let b = self
            .node
            .service_builder(&self.pubsub_name(topic::FRAMES)?)
            .publish_subscribe::<[u8]>()
            .user_header::<FrameHeader>();
        if sized {
            with_sizes!(b, self.topics.frames, self.topics.safe_overflow)
                .open_or_create()
                .map_err(ipc("topic frames"))
        } else {
            b.open().map_err(ipc(format!(
                "topic frames (is the pipeline of instance `{}` running?)",
                self.instance
            )))
        }
    }

    fn listener(&self, topic: &str) -> Result<Listener<ipc::Service>, NodeError> {
        self.event_port(topic)?
            .listener_builder()
            .create()
            .map_err(ipc("listener"))
    }

    fn notifier(&self, topic: &str) -> Result<Notifier<ipc::Service>, NodeError> {
        self.event_port(topic)?
            .notifier_builder()
            .create()
            .map_err(ipc("notifier"))
    }

    fn typed_subscriber<T: ZeroCopySend + Debug + Copy + 'static>(
        &self,
        topic: &str,
        sized: bool,
    ) -> Result<Subscriber<T>, NodeError> {
        let subscriber = self
            .typed_service::<T>(topic, sized)?
            .subscriber_builder()
            .create()
            .map_err(ipc(format!("subscriber {topic}")))?;
        Ok(Subscriber {
            topic: topic.to_string(),
            subscriber,
            listener: self.listener(topic)?,
            last_sequence: Cell::new(None),
            lost: Cell::new(0),
        })
    }

    fn frame_subscriber_of(&self, sized: bool) -> Result<FrameSubscriber, NodeError> {
        let subscriber = self
            .frame_service(sized)?
            .subscriber_builder()
            .create()
            .map_err(ipc("frame subscriber"))?;
        Ok(FrameSubscriber {
            subscriber,
            listener: self.listener(topic::FRAMES)?,
            last_sequence: Cell::new(None),
            lost: Cell::new(0),
        })
    }

    /// A publisher of fixed-size messages on `tspose/<instance>/<topic>`.
    pub fn publisher<T: ZeroCopySend + Debug + Copy + 'static>(
        &self,
        topic: &str,
    ) -> Result<Publisher<T>, NodeError> {
        let publisher = self
            .typed_service::<T>(topic, true)?
            .publisher_builder()
            .create()
            .map_err(ipc(format!("publisher {topic}")))?;
        Ok(Publisher {
            publisher,
            notifier: self.notifier(topic)?,
            sequence: Cell::new(0),
        })
    }

    /// A subscriber of fixed-size messages with its wake-up listener.
    pub fn subscriber<T: ZeroCopySend + Debug + Copy + 'static>(
        &self,
        topic: &str,
    ) -> Result<Subscriber<T>, NodeError> {
        self.typed_subscriber(topic, true)
    }

    /// A subscriber of an existing topic, whatever its sizes (for tools attaching to a running
    /// pipeline).
    pub fn attach_subscriber<T: ZeroCopySend + Debug + Copy + 'static>(
        &self,
        topic: &str,
    ) -> Result<Subscriber<T>, NodeError> {
        self.typed_subscriber(topic, false)
    }

    /// The frame topic's publisher: `[u8]` slices of up to `max_frame_bytes` with a [`FrameHeader`].
    pub fn frame_publisher(&self, max_frame_bytes: usize) -> Result<FramePublisher, NodeError> {
        let publisher = self
            .frame_service(true)?
            .publisher_builder()
            .initial_max_slice_len(max_frame_bytes)
            .create()
            .map_err(ipc("frame publisher"))?;
        Ok(FramePublisher {
            publisher,
            notifier: self.notifier(topic::FRAMES)?,
            sequence: Cell::new(0),
            max_frame_bytes,
        })
    }

    /// The frame subscriber of a running pipeline, whatever its sizes (recorder, tools).
    pub fn attach_frame_subscriber(&self) -> Result<FrameSubscriber, NodeError> {
        self.frame_subscriber_of(false)
    }

    pub fn frame_subscriber(&self) -> Result<FrameSubscriber, NodeError> {
        self.frame_subscriber_of(true)
    }

    /// Tells the launcher that every port is open (a line on stdout it waits for).
    pub fn signal_ready(&self) {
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
            ..ServiceStats::default()
        };
        s.set_service(&self.service);
        if let Err(e) = p.send(s) {
            tracing::debug!("stats not sent: {e}");
        }
    }

    /// The event loop: waits on the listeners and the handler's next deadline without
    /// polling, drains each woken listener, and calls the handler. Stats go out once a
    /// second. Returns on SIGINT/SIGTERM or when the handler says [`Flow::Stop`].
    pub fn run(&self, inputs: &[Input<'_>], handler: &mut dyn EventHandler) -> Result<(), NodeError> {
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(ipc("waitset"))?;
        let mut guards = Vec::with_capacity(inputs.len());
        for input in inputs {
            guards.push(
                waitset
                    .attach_notification(input.listener)
                    .map_err(ipc("attach listener"))?,
            );
        }
        let stats_guard = waitset
            .attach_interval(Duration::from_secs(1))
            .map_err(ipc("attach stats"))?;
        self.publish_stats();
        let mut stop = false;
        while !stop {
            let deadline = handler.next_deadline_ns();
            let now = monotonic_ns();
            if let Some(d) = deadline
                && d <= now
            {
                stop = handler.on_deadline(now) == Flow::Stop;
                continue;
            }
            let timeout = deadline.map_or(Duration::from_secs(1), |d| Duration::from_nanos(d - now));
            let result = waitset
                .wait_and_process_once_with_timeout(
                    |id: WaitSetAttachmentId<ipc::Service>| {
                        for (i, g) in guards.iter().enumerate() {
                            if id.has_event_from(g) {
                                if let Err(e) = inputs[i].listener.try_wait(|_| {}) {
                                    tracing::warn!("listener: {e:?}");
                                }
                                if handler.on_input(inputs[i].name) == Flow::Stop {
                                    stop = true;
                                    return CallbackProgression::Stop;
                                }
                            }
                        }
                        if id.has_event_from(&stats_guard) {
                            self.publish_stats();
                        }
                        CallbackProgression::Continue
                    },
                    timeout.max(Duration::from_micros(1)),
                )
                .map_err(ipc("wait"))?;
            if matches!(
                result,
                WaitSetRunResult::Interrupt | WaitSetRunResult::TerminationRequest
            ) {
                tracing::info!("{}: termination requested", self.service);
                break;
            }
        }
        self.publish_stats();
        tracing::info!(
            processed = self.counters.processed.get(),
            published = self.counters.published.get(),
            lost_inputs = self.counters.lost_inputs.get(),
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
}

/// An [`EventHandler`] that only reacts to inputs.
pub struct OnInput<F: FnMut(&str) -> Flow>(pub F);

impl<F: FnMut(&str) -> Flow> EventHandler for OnInput<F> {
    fn on_input(&mut self, input: &str) -> Flow {
        (self.0)(input)
    }
}

/// A named input of the event loop: a topic's wake-up listener, or a wake channel.
#[derive(Clone, Copy)]
pub struct Input<'a> {
    pub name: &'a str,
    pub listener: &'a NodeListener,
}

/// The wake-up listener type every port pairs with.
pub type NodeListener = Listener<ipc::Service>;

/// The line a service prints on stdout when its ports are open.
pub const READY_LINE: &str = "tspose-service-ready";

/// Messages with a sequence number (for loss counting).
pub trait Sequenced {
    fn sequence(&self) -> u64;
}

macro_rules! sequenced {
    ($($t:ty),*) => {$(impl Sequenced for $t { fn sequence(&self) -> u64 { self.sequence } })*};
}
use tspose_ipc_types::{Pose, SpotCentroid, StationObservation, TiltSample, Truth};
sequenced!(FrameHeader, SpotCentroid, TiltSample, StationObservation, Pose);
impl Sequenced for Truth {
    fn sequence(&self) -> u64 {
        self.frame_sequence
    }
}
impl Sequenced for ServiceStats {
    fn sequence(&self) -> u64 {
        0
    }
}

/// Sequence-gap counting on the receiving side; a restart of the publisher (sequence going
/// back) starts a new count.
fn count_gap(last: &Cell<Option<u64>>, lost: &Cell<u64>, seq: u64) -> u64 {
    let gap = match last.get() {
        Some(prev) if seq > prev + 1 => seq - prev - 1,
        _ => 0,
    };
    lost.set(lost.get() + gap);
    last.set(Some(seq));
    gap
}

/// A publisher paired with its notifier; numbers its messages.
pub struct Publisher<T: ZeroCopySend + Debug + Copy + 'static> {
    publisher: IoxPublisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    sequence: Cell<u64>,
}

#[derive(Debug, thiserror::Error)]
#[error("send failed: {0}")]
pub struct SendError(String);

impl<T: ZeroCopySend + Debug + Copy + 'static> Publisher<T> {
    /// The next sequence number (1-based), consumed by [`Self::publish`].
    pub fn next_sequence(&self) -> u64 {
        self.sequence.get() + 1
    }

    /// Sends `msg` as is and wakes the subscribers.
    pub fn send(&self, msg: T) -> Result<usize, SendError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| SendError(format!("{e:?}")))?;
        let n = sample
            .write_payload(msg)
            .send()
            .map_err(|e| SendError(format!("{e:?}")))?;
        self.notifier.notify().map_err(|e| SendError(format!("{e:?}")))?;
        Ok(n)
    }

    /// Stamps `stage`, numbers (unless the message carries its own non-zero sequence, as
    /// simulated and replayed sources do) and sends `msg`, counting it in `counters`.
    pub fn publish(&self, counters: &Counters, stage_index: usize, mut msg: T) -> Result<u64, SendError>
    where
        T: Stamped + SetSequence + Sequenced,
    {
        let seq = if msg.sequence() != 0 {
            msg.sequence()
        } else {
            self.sequence.get() + 1
        };
        self.sequence.set(seq);
        msg.set_sequence(seq);
        msg.trail_mut().stamp(stage_index, monotonic_ns());
        self.send(msg)?;
        Counters::add(&counters.published, 1);
        Ok(seq)
    }
}

/// Messages whose sequence number the publisher assigns.
pub trait SetSequence {
    fn set_sequence(&mut self, seq: u64);
}
macro_rules! set_sequence {
    ($($t:ty),*) => {$(impl SetSequence for $t { fn set_sequence(&mut self, s: u64) { self.sequence = s; } })*};
}
set_sequence!(SpotCentroid, TiltSample, StationObservation, Pose);

/// A subscriber with its listener and loss counter.
pub struct Subscriber<T: ZeroCopySend + Debug + Copy + 'static> {
    topic: String,
    subscriber: IoxSubscriber<ipc::Service, T, ()>,
    listener: Listener<ipc::Service>,
    last_sequence: Cell<Option<u64>>,
    lost: Cell<u64>,
}

impl<T: ZeroCopySend + Debug + Copy + Sequenced + 'static> Subscriber<T> {
    pub fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    pub fn topic(&self) -> &str {
        &self.topic
    }

    /// This subscriber as an input of [`Runtime::run`], named by its topic.
    pub fn input(&self) -> Input<'_> {
        Input {
            name: &self.topic,
            listener: &self.listener,
        }
    }

    /// Calls `f` with every queued message, oldest first; returns how many were lost before them.
    pub fn drain(&self, mut f: impl FnMut(&T)) -> Result<u64, NodeError> {
        let mut lost = 0;
        while let Some(sample) = self.subscriber.receive().map_err(ipc("receive"))? {
            lost += count_gap(&self.last_sequence, &self.lost, sample.payload().sequence());
            f(sample.payload());
        }
        Ok(lost)
    }

    /// Messages lost so far (sequence gaps).
    pub fn lost(&self) -> u64 {
        self.lost.get()
    }
}

/// The frame publisher: loans a slice in shared memory, lets the caller write the pixels in
/// place, sends it without a copy.
pub struct FramePublisher {
    publisher: IoxPublisher<ipc::Service, [u8], FrameHeader>,
    notifier: Notifier<ipc::Service>,
    sequence: Cell<u64>,
    max_frame_bytes: usize,
}

impl FramePublisher {
    pub fn max_frame_bytes(&self) -> usize {
        self.max_frame_bytes
    }

    /// Loans `len` bytes, calls `fill(header, pixels)` to write every byte and the header,
    /// stamps, numbers (unless `fill` set a non-zero sequence) and sends. `fill` returns false to drop the frame unsent.
    pub fn publish(
        &self,
        counters: &Counters,
        len: usize,
        fill: impl FnOnce(&mut FrameHeader, &mut [u8]) -> bool,
    ) -> Result<Option<u64>, SendError> {
        let mut sample = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| SendError(format!("{e:?}")))?;
        let payload = sample.payload_mut();
        // SAFETY: u8 has no invalid bit patterns; `fill` must write every byte it wants read
        // (the renderer and device copies write the whole frame before the sample is sent).
        let pixels: &mut [u8] = unsafe { &mut *(payload as *mut [core::mem::MaybeUninit<u8>] as *mut [u8]) };
        let mut header = FrameHeader::default();
        if !fill(&mut header, pixels) {
            return Ok(None);
        }
        let seq = if header.sequence != 0 {
            header.sequence
        } else {
            self.sequence.get() + 1
        };
        self.sequence.set(seq);
        header.sequence = seq;
        header.trail.stamp(stage::SOURCE_PUBLISHED, monotonic_ns());
        *sample.user_header_mut() = header;
        // SAFETY: every byte was written by `fill` (see above).
        let sample = unsafe { sample.assume_init() };
        sample.send().map_err(|e| SendError(format!("{e:?}")))?;
        self.notifier.notify().map_err(|e| SendError(format!("{e:?}")))?;
        Counters::add(&counters.published, 1);
        Ok(Some(seq))
    }
}

/// The frame subscriber.
pub struct FrameSubscriber {
    subscriber: IoxSubscriber<ipc::Service, [u8], FrameHeader>,
    listener: Listener<ipc::Service>,
    last_sequence: Cell<Option<u64>>,
    lost: Cell<u64>,
}

impl FrameSubscriber {
    pub fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    /// This subscriber as an input of [`Runtime::run`] (named `frames`).
    pub fn input(&self) -> Input<'_> {
        Input {
            name: topic::FRAMES,
            listener: &self.listener,
        }
    }

    /// Calls `f(header, pixels)` for every queued frame (zero-copy views into shared memory).
    pub fn drain(&self, mut f: impl FnMut(&FrameHeader, &[u8])) -> Result<u64, NodeError> {
        let mut lost = 0;
        while let Some(sample) = self.subscriber.receive().map_err(ipc("receive frame"))? {
            lost += count_gap(&self.last_sequence, &self.lost, sample.user_header().sequence);
            f(sample.user_header(), sample.payload());
        }
        Ok(lost)
    }

    /// Only the newest queued frame is handed to `f`; older ones are released and counted as
    /// skipped (returned), so a slow consumer never works on stale frames.
    pub fn drain_latest(&self, f: impl FnOnce(&FrameHeader, &[u8])) -> Result<(u64, u64), NodeError> {
        let mut newest = None;
        let mut skipped = 0;
        let mut lost = 0;
        while let Some(sample) = self.subscriber.receive().map_err(ipc("receive frame"))? {
            lost += count_gap(&self.last_sequence, &self.lost, sample.user_header().sequence);
            if newest.replace(sample).is_some() {
                skipped += 1;
            }
        }
        if let Some(s) = newest {
            f(s.user_header(), s.payload());
        }
        Ok((lost, skipped))
    }

    pub fn lost(&self) -> u64 {
        self.lost.get()
    }
}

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
    .map_err(ipc("list nodes"))?;
    Ok(found)
}

/// Wakes a service's event loop from another thread of the same process (a device reader
/// that hands samples over an `rtrb` ring). Create it with [`Runtime::wake_channel`], move
/// the [`WakerSpec`] into the thread and call [`WakerSpec::connect`] there.
#[derive(Debug, Clone)]
pub struct WakerSpec {
    instance: String,
    service: String,
    event_name: String,
}

/// The thread side: `wake()` after pushing into the ring.
pub struct Waker {
    _node: Node<ipc::Service>,
    notifier: Notifier<ipc::Service>,
}

impl WakerSpec {
    /// Opens the notifier (call inside the thread that will use it).
    pub fn connect(self) -> Result<Waker, NodeError> {
        let name = format!("tspose-{}-{}-waker", self.instance, self.service);
        let node_name: NodeName = name
            .as_str()
            .try_into()
            .map_err(ipc(format!("node name {name}")))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(ipc("create waker node"))?;
        let sn: ServiceName = self.event_name.as_str().try_into().map_err(ipc("service name"))?;
        let notifier = node
            .service_builder(&sn)
            .event()
            .open_or_create()
            .map_err(ipc("waker event service"))?
            .notifier_builder()
            .create()
            .map_err(ipc("waker notifier"))?;
        Ok(Waker {
            _node: node,
            notifier,
        })
    }
}

impl Waker {
    pub fn wake(&self) {
        if let Err(e) = self.notifier.notify() {
            tracing::debug!("wake: {e:?}");
        }
    }
}

impl Runtime {
    /// A listener for the event loop and the spec of a [`Waker`] for another thread.
    pub fn wake_channel(&self, label: &str) -> Result<(Listener<ipc::Service>, WakerSpec), NodeError> {
        let event_name = format!("tspose/{}/{}/{label}-wake", self.instance, self.service);
        let sn: ServiceName = event_name.as_str().try_into().map_err(ipc("service name"))?;
        let listener = self
            .node
            .service_builder(&sn)
            .event()
            .open_or_create()
            .map_err(ipc("wake event service"))?
            .listener_builder()
            .create()
            .map_err(ipc("wake listener"))?;
        Ok((
            listener,
            WakerSpec {
                instance: self.instance.clone(),
                service: self.service.clone(),
                event_name,
            },
        ))
    }
}

#[cfg(test)]
mod wake_tests {
    use super::*;

    #[test]
    fn a_thread_wakes_the_loop() {
        let instance = format!("waketest{}", std::process::id());
        let rt = Runtime::new_tool(&instance, "svc", TopicsConfig::default()).unwrap();
        let (listener, spec) = rt.wake_channel("dev").unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let t = std::thread::spawn(move || {
            let waker = spec.connect().unwrap();
            for _ in 0..3 {
                rx.recv().unwrap();
                waker.wake();
            }
        });
        let mut woken = 0;
        struct H<'a> {
            woken: &'a mut u32,
            tx: std::sync::mpsc::Sender<()>,
        }
        impl EventHandler for H<'_> {
            fn on_input(&mut self, _: &str) -> Flow {
                *self.woken += 1;
                if *self.woken == 3 {
                    return Flow::Stop;
                }
                let _ = self.tx.send(());
                Flow::Continue
            }
        }
        tx.send(()).unwrap();
        rt.run(
            &[Input {
                name: "dev",
                listener: &listener,
            }],
            &mut H {
                woken: &mut woken,
                tx: tx.clone(),
            },
        )
        .unwrap();
        let _ = tx.send(());
        t.join().unwrap();
        assert_eq!(woken, 3);
    }
}
