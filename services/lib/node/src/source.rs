//! The acquisition-source runtime every acquisition service shares: a device thread that
//! owns the link (open, set up, read, reconnect with backoff) and hands samples over an
//! `rtrb` ring, waking the loop; the loop that maps each stream's device time to the host
//! clock once, stamps, numbers and publishes; counters, readiness and a clean stop. A service
//! is its config plus a [`Connect`] (its driver); simulated sources implement the same
//! traits from outside the service and are injected by the launcher.

use crate::{
    Counters, EventHandler, Flow, Input, NodeError, Runtime, Sequenced, SetSequence, WakeReceiver, Waker,
    monotonic_ns,
};
use iceoryx2::prelude::ZeroCopySend;
use std::fmt::Debug;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;
use tspose_ipc_types::{Stamped, StationObservation, TiltSample, stage, station_flags, tilt_flags};
use tspose_time::{ClockConfig, ClockMapper, Mapped};

/// What the acquisition loop asks of any source (device thread or simulation).
pub trait Acquisition {
    /// When the loop should look again without a wake-up (CLOCK_MONOTONIC ns).
    fn next_due_ns(&mut self) -> Option<u64>;
    /// The device thread's wake-up channel, if there is one.
    fn wake(&self) -> Option<Arc<WakeReceiver>> {
        None
    }
    /// Device errors since the last call.
    fn take_errors(&mut self) -> u64 {
        0
    }
    /// Samples lost inside the source (a full ring) since the last call.
    fn take_lost(&mut self) -> u64 {
        0
    }
    /// CPU spent simulating (not acquiring) since the last call, reported apart.
    fn take_simulation_cpu_ns(&mut self) -> u64 {
        0
    }
    /// Waits until the source produced its first sample (or `limit` passed).
    fn wait_first(&self, _limit: Duration) -> bool {
        true
    }
    /// Stops threads; called once when the loop ends.
    fn stop(&mut self) {}
    /// Why the source cannot go on (its device thread ended): the service then exits so that
    /// its restart policy applies.
    fn failure(&self) -> Option<String> {
        None
    }
    /// The device's last link or session error since the last call (for the health message).
    fn take_last_error(&mut self) -> Option<String> {
        None
    }
    /// The rate the source is configured to produce, when it knows it.
    fn expected_rate_hz(&self) -> Option<f64> {
        None
    }
}

/// A source of fixed-size samples (tilt, station observations).
pub trait SampleSource<M>: Acquisition {
    /// The samples available at `now_ns`, oldest first.
    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(M));
}

/// A source of camera frames.
pub trait FrameSource: Acquisition {
    /// Frame size in pixels.
    fn size(&self) -> (u32, u32);
    /// Whether a frame is there to [`Self::fill`] (a device thread may wake for errors only).
    fn ready(&mut self) -> bool {
        true
    }
    /// Writes the next frame's pixels (every byte) and its header; returns the ground truth
    /// when the source knows it (simulated sources).
    fn fill(
        &mut self,
        header: &mut tspose_ipc_types::FrameHeader,
        pixels: &mut crate::FrameBuf<'_>,
    ) -> Option<tspose_ipc_types::Truth>;
    /// Frames the source keeps loaned at once for its device to write into (zero copy).
    fn loaned_frames(&self) -> usize {
        0
    }
    /// Loans the device's buffers from `frames` (called once, before the first frame).
    fn lend(&mut self, _frames: &crate::FramePublisher) {}
    /// The next frame when the device wrote it into a frame loaned from `frames`; `None`:
    /// [`Self::fill`] (a copy) is called instead.
    fn take_written(&mut self, _frames: &crate::FramePublisher) -> Option<crate::WrittenFrame> {
        None
    }
}

/// A message whose measurement time the source runtime maps from its (device, receive) pair.
pub trait TimedSample: Stamped + SetSequence + Sequenced + ZeroCopySend + Debug + Copy + 'static {
    /// (device clock ns, host receive ns).
    fn clock_pair(&self) -> (u64, u64);
    /// Sets the measurement time on the host clock (`host_ns`: the mapped time less the
    /// sensor's delay) and what the mapping says of it: not settled, moved.
    fn set_host_time(&mut self, host_ns: u64, mapped: &Mapped);
}

/// A mapping's shift as the messages carry it (ns, saturated at ±2.1 s, far beyond any step
/// the mapping takes without a reset under its default `reset_threshold_ms`).
fn shift_ns_i32(mapped: &Mapped) -> i32 {
    mapped
        .shift_ns
        .round()
        .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
}

impl TimedSample for TiltSample {
    fn clock_pair(&self) -> (u64, u64) {
        (self.device_time_ns, self.receive_time_ns)
    }
    fn set_host_time(&mut self, host_ns: u64, mapped: &Mapped) {
        self.time_ns = host_ns;
        self.time_shift_ns = shift_ns_i32(mapped);
        if mapped.relocking {
            self.flags |= tilt_flags::CLOCK_RELOCKED;
        }
    }
}

impl TimedSample for StationObservation {
    fn clock_pair(&self) -> (u64, u64) {
        (self.device_time_ns, self.receive_time_ns)
    }
    fn set_host_time(&mut self, host_ns: u64, mapped: &Mapped) {
        self.time_ns = host_ns;
        self.time_shift_ns = shift_ns_i32(mapped);
        self.time_sigma_ns = mapped.sigma_ns.round().clamp(0.0, f64::from(u32::MAX)) as u32;
        if mapped.relocking {
            self.flags |= station_flags::CLOCK_RELOCKED;
            self.time_sigma_ns = 0;
        }
    }
}

/// Why an acquisition service cannot run.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("{service} config: {message}")]
    Config { service: &'static str, message: String },
    #[error("{device}: {message}")]
    Device { device: &'static str, message: String },
    #[error(transparent)]
    Node(#[from] NodeError),
}

impl SourceError {
    /// A config error of `service` (for `map_err`).
    pub fn config(service: &'static str) -> impl Fn(String) -> Self {
        move |message| Self::Config { service, message }
    }
}

/// The rule of a service with one device table: a simulated source takes no device table, a
/// device source needs its own (`name`) and that table must be valid.
pub fn check_device_table<T>(
    simulated: bool,
    name: &str,
    table: Option<&T>,
    validate: impl FnOnce(&T) -> Result<(), String>,
) -> Result<(), String> {
    match (simulated, table) {
        (false, Some(t)) => validate(t),
        (false, None) => Err(format!("source `{name}` needs a `{name}` table")),
        (true, Some(_)) => Err(format!("a `{name}` table with source `sim`")),
        (true, None) => Ok(()),
    }
}

/// An acquisition service that publishes one stream of timed samples.
pub trait SampleService {
    type Sample: TimedSample;
    /// The topic it publishes.
    const TOPIC: &'static str;
    /// How its samples' times are obtained.
    fn clock(&self) -> ClockConfig;
    /// Subtracted from the mapped time (a sensor's filter delay).
    fn delay_ns(&self) -> u64 {
        0
    }
}

/// Runs a sample service on `source` (device or simulated) until the runtime stops.
pub fn run_service<C: SampleService>(
    rt: &Runtime,
    config: &C,
    source: &mut dyn SampleSource<C::Sample>,
) -> Result<(), NodeError> {
    run_sample_source(rt, C::TOPIC, source, config.clock(), config.delay_ns())
}

/// How long an acquisition service waits for its device before saying ready anyway.
pub const FIRST_SAMPLE_WAIT: Duration = Duration::from_secs(3);

struct AcquisitionLoop<'a, A: ?Sized, F> {
    rt: &'a Runtime,
    source: &'a mut A,
    step: F,
    failure: Option<String>,
}

impl<A: Acquisition + ?Sized, F: FnMut(&Runtime, &mut A, u64)> AcquisitionLoop<'_, A, F> {
    fn account(&mut self) {
        let c = self.rt.counters();
        Counters::add(&c.errors, self.source.take_errors());
        Counters::add(&c.lost_inputs, self.source.take_lost());
        Counters::add(&c.sim_cpu_ns, self.source.take_simulation_cpu_ns());
        if let Some(e) = self.source.take_last_error() {
            self.rt.set_last_error(crate::error_code::DEVICE, &e);
        }
    }
}

impl<A: Acquisition + ?Sized, F: FnMut(&Runtime, &mut A, u64)> EventHandler for AcquisitionLoop<'_, A, F> {
    fn next_deadline_ns(&mut self) -> Option<u64> {
        self.source.next_due_ns()
    }
    fn on_input(&mut self, _input: &str) -> Flow {
        self.on_deadline(monotonic_ns())
    }
    fn on_deadline(&mut self, now_ns: u64) -> Flow {
        (self.step)(self.rt, self.source, now_ns);
        self.account();
        if let Some(why) = self.source.failure() {
            self.failure = Some(why);
            return Flow::Stop;
        }
        Flow::Continue
    }
}

/// The lifecycle of an acquisition service: ready once the source produced (or after
/// [`FIRST_SAMPLE_WAIT`]), the loop calling `step` when the source is due or wakes it, then
/// the stop and a last report of what the device thread counted after the last wake-up.
pub fn run_acquisition<A: Acquisition + ?Sized>(
    rt: &Runtime,
    source: &mut A,
    step: impl FnMut(&Runtime, &mut A, u64),
) -> Result<(), NodeError> {
    if !source.wait_first(FIRST_SAMPLE_WAIT) {
        tracing::warn!(
            "{}: no sample yet; ready anyway (the device thread keeps trying)",
            rt.service()
        );
    }
    if let Some(hz) = source.expected_rate_hz() {
        rt.set_expected_output_rate_hz(hz);
    }
    rt.set_producer();
    rt.signal_ready();
    let wake = source.wake();
    let inputs: Vec<Input<'_>> = wake.as_deref().map(WakeReceiver::input).into_iter().collect();
    let mut looped = AcquisitionLoop {
        rt,
        source,
        step,
        failure: None,
    };
    let result = rt.run(&inputs, &mut looped);
    looped.source.stop();
    looped.account();
    rt.publish_stats();
    result?;
    match looped.failure {
        Some(why) => Err(NodeError::SourceEnded(why)),
        None => Ok(()),
    }
}

/// Publishes a sample source on `topic`: each sample's time mapped once (one [`ClockMapper`]
/// per stream), minus `delay_ns` (a sensor's filter delay), stamped and numbered.
pub fn run_sample_source<M: TimedSample>(
    rt: &Runtime,
    topic: &str,
    source: &mut dyn SampleSource<M>,
    clock: ClockConfig,
    delay_ns: u64,
) -> Result<(), NodeError> {
    let publisher = rt.publisher::<M>(topic)?;
    let mut mapper = ClockMapper::new(clock);
    run_acquisition(rt, source, |rt, source, now_ns| {
        let counters = rt.counters();
        let mut relocking = None;
        source.poll(now_ns, &mut |mut msg: M| {
            let (device_ns, receive_ns) = msg.clock_pair();
            let mapped = mapper.map(device_ns, receive_ns);
            relocking = Some(mapped.relocking);
            msg.set_host_time(mapped.host_ns.saturating_sub(delay_ns), &mapped);
            Counters::add(&counters.processed, 1);
            if let Err(e) = publisher.publish(counters, stage::SOURCE_PUBLISHED, msg) {
                Counters::add(&counters.errors, 1);
                rt.set_last_error(crate::error_code::PUBLISH, &e.to_string());
                tracing::warn!("{e}");
            }
        });
        if let Some(relocking) = relocking {
            rt.set_clock_state(clock_state_of(&clock, relocking));
        }
    })
}

/// The health message's view of a stream's time mapping.
pub fn clock_state_of(clock: &ClockConfig, relocking: bool) -> u32 {
    use tspose_ipc_types::clock_state;
    match (clock.device_clock, relocking) {
        (false, _) => clock_state::RECEIVE_TIME,
        (true, true) => clock_state::RELOCKING,
        (true, false) => clock_state::LOCKED,
    }
}

/// One connected device: yields samples until the link fails.
pub trait DeviceSession<S>: Send {
    /// The next sample (blocking up to the driver's timeout). `Ok(None)`: nothing this time
    /// (errors are counted); `Err`: the session ended, reconnect.
    fn next_sample(&mut self) -> Result<Option<S>, DeviceError>;
    /// Device errors counted in this session so far.
    fn errors(&self) -> u64;
    /// Called when the session ends (log its statistics).
    fn end(&mut self) {}
}

/// A failure of a device link or session.
#[derive(Debug, thiserror::Error)]
#[error("{what}: {source}")]
pub struct DeviceError {
    pub what: &'static str,
    /// Device errors counted before the failure (a set-up's failed calls).
    pub errors: u64,
    #[source]
    pub source: Box<dyn std::error::Error + Send + Sync>,
}

impl DeviceError {
    pub fn new(what: &'static str, source: impl std::error::Error + Send + Sync + 'static) -> Self {
        Self {
            what,
            errors: 0,
            source: Box::new(source),
        }
    }

    pub fn with_errors(mut self, errors: u64) -> Self {
        self.errors = errors;
        self
    }
}

/// How a device thread reaches its device: opens the link and sets the device up.
pub trait Connect<S>: Send + 'static {
    fn connect(&mut self) -> Result<Box<dyn DeviceSession<S>>, DeviceError>;
}

/// Waits between reconnects: doubling from `initial` to `max`, back to `initial` once a
/// session produced.
#[derive(Debug, Clone, Copy)]
pub struct Backoff {
    pub initial: Duration,
    pub max: Duration,
}

impl Default for Backoff {
    fn default() -> Self {
        Self {
            initial: Duration::from_millis(200),
            max: Duration::from_secs(2),
        }
    }
}

#[derive(Debug, Default)]
struct Shared {
    stop: AtomicBool,
    errors: AtomicU64,
    dropped: AtomicU64,
    produced: AtomicU64,
    /// The last link or session error (held only to swap a string, never across a read).
    last_error: std::sync::Mutex<Option<String>>,
}

impl Shared {
    fn note_error(&self, e: &dyn std::fmt::Display) {
        if let Ok(mut last) = self.last_error.lock() {
            *last = Some(e.to_string());
        }
    }
}

/// Counts taken since the last look.
#[derive(Debug, Default)]
struct Taken {
    errors: u64,
    dropped: u64,
}

/// The loop's end of a device thread: ring consumer, counters, wake-up channel.
pub struct DeviceThread<S> {
    name: String,
    consumer: rtrb::Consumer<S>,
    shared: Arc<Shared>,
    taken: Taken,
    wake: Arc<WakeReceiver>,
    thread: Option<JoinHandle<()>>,
}

impl<S: Send + 'static> DeviceThread<S> {
    /// Starts the thread `name`, which connects through `connect` and pushes every sample into
    /// a ring of `ring_capacity`, waking the loop of `rt`.
    pub fn spawn(
        rt: &Runtime,
        name: &str,
        connect: impl Connect<S>,
        ring_capacity: usize,
        backoff: Backoff,
    ) -> Result<Self, NodeError> {
        let (wake, waker) = rt.wake_channel("device")?;
        let (producer, consumer) = rtrb::RingBuffer::new(ring_capacity.max(1));
        let shared = Arc::new(Shared::default());
        let s = shared.clone();
        let label = name.to_string();
        let thread = std::thread::Builder::new()
            .name(name.into())
            .spawn(move || device_thread(&label, connect, producer, waker, &s, backoff))
            .map_err(|source| NodeError::Thread {
                name: name.into(),
                source,
            })?;
        Ok(Self {
            name: name.into(),
            consumer,
            shared,
            taken: Taken::default(),
            wake: Arc::new(wake),
            thread: Some(thread),
        })
    }

    /// The next sample in the ring.
    pub fn pop(&mut self) -> Option<S> {
        self.consumer.pop().ok()
    }

    pub fn is_empty(&self) -> bool {
        self.consumer.is_empty()
    }

    /// Samples the thread produced so far.
    pub fn produced(&self) -> u64 {
        self.shared.produced.load(Ordering::Relaxed)
    }

    /// Device errors the thread counted so far.
    pub fn errors(&self) -> u64 {
        self.shared.errors.load(Ordering::Relaxed)
    }
}

impl<S> DeviceThread<S> {
    fn halt(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take()
            && t.join().is_err()
        {
            tracing::error!("{}: the device thread panicked", self.name);
        }
    }
}

impl<S> Drop for DeviceThread<S> {
    fn drop(&mut self) {
        self.halt();
    }
}

impl<S: Send + 'static> Acquisition for DeviceThread<S> {
    fn next_due_ns(&mut self) -> Option<u64> {
        if self.consumer.is_empty() {
            // The thread wakes the loop; this only bounds a missed wake-up.
            Some(monotonic_ns() + 250_000_000)
        } else {
            Some(0)
        }
    }
    fn wake(&self) -> Option<Arc<WakeReceiver>> {
        Some(self.wake.clone())
    }
    fn take_errors(&mut self) -> u64 {
        let e = self.shared.errors.load(Ordering::Relaxed);
        let d = e.saturating_sub(self.taken.errors);
        self.taken.errors = e;
        d
    }
    fn take_lost(&mut self) -> u64 {
        let e = self.shared.dropped.load(Ordering::Relaxed);
        let d = e.saturating_sub(self.taken.dropped);
        self.taken.dropped = e;
        d
    }
    fn wait_first(&self, limit: Duration) -> bool {
        let end = monotonic_ns() + limit.as_nanos() as u64;
        while monotonic_ns() < end {
            if self.produced() > 0 {
                return true;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        false
    }
    fn stop(&mut self) {
        self.halt();
    }
    fn take_last_error(&mut self) -> Option<String> {
        self.shared.last_error.lock().ok().and_then(|mut e| e.take())
    }
    fn failure(&self) -> Option<String> {
        let ended = self.thread.as_ref().is_some_and(JoinHandle::is_finished);
        (ended && self.consumer.is_empty()).then(|| format!("the device thread {} ended", self.name))
    }
}

impl<S: Send + 'static> SampleSource<S> for DeviceThread<S> {
    fn poll(&mut self, _now_ns: u64, emit: &mut dyn FnMut(S)) {
        while let Ok(m) = self.consumer.pop() {
            emit(m);
        }
    }
}

fn sleep_unless_stopped(shared: &Shared, d: Duration) {
    let end = monotonic_ns() + d.as_nanos() as u64;
    while !shared.stop.load(Ordering::Relaxed) && monotonic_ns() < end {
        std::thread::sleep(Duration::from_millis(20).min(d));
    }
}

fn device_thread<S>(
    name: &str,
    mut connect: impl Connect<S>,
    mut producer: rtrb::Producer<S>,
    waker: Waker,
    shared: &Shared,
    backoff: Backoff,
) {
    let mut log = RateLimited::default();
    // Errors of sessions that ended, plus link and set-up failures.
    let mut base_errors = 0u64;
    let mut wait = backoff.initial;
    let report = |errors: u64| {
        shared.errors.store(errors, Ordering::Relaxed);
        waker.wake();
    };
    while !shared.stop.load(Ordering::Relaxed) {
        let mut session = match connect.connect() {
            Ok(s) => s,
            Err(e) => {
                // At least one error: the failure itself, unless the driver counted it.
                base_errors += e.errors.max(1);
                shared.note_error(&e);
                report(base_errors);
                log.warn(name, &e);
                sleep_unless_stopped(shared, wait);
                wait = (wait * 2).min(backoff.max);
                continue;
            }
        };
        let mut reported = base_errors;
        let mut produced = false;
        let ended = loop {
            if shared.stop.load(Ordering::Relaxed) {
                break None;
            }
            let next = session.next_sample();
            let errors = base_errors + session.errors();
            let mut wake = false;
            if errors != reported {
                reported = errors;
                shared.errors.store(errors, Ordering::Relaxed);
                wake = true;
            }
            match next {
                Ok(Some(sample)) => {
                    produced = true;
                    shared.produced.fetch_add(1, Ordering::Relaxed);
                    if producer.push(sample).is_err() {
                        shared.dropped.fetch_add(1, Ordering::Relaxed);
                    }
                    wake = true;
                }
                Ok(None) => {}
                Err(e) => break Some(e),
            }
            if wake {
                waker.wake();
            }
        };
        session.end();
        base_errors += session.errors();
        report(base_errors);
        if produced {
            wait = backoff.initial;
        }
        if let Some(e) = ended {
            shared.note_error(&e);
            log.warn(name, &e);
            sleep_unless_stopped(shared, wait);
            wait = (wait * 2).min(backoff.max);
        }
    }
}

/// At most one warning a second from a device thread (a dead link fails many times a second).
#[derive(Default)]
struct RateLimited {
    last_ns: u64,
    suppressed: u64,
}

impl RateLimited {
    fn warn(&mut self, name: &str, e: &dyn std::fmt::Display) {
        let now = monotonic_ns();
        if self.last_ns == 0 || now.saturating_sub(self.last_ns) >= 1_000_000_000 {
            tracing::warn!(suppressed = self.suppressed, "{name}: {e}");
            self.last_ns = now;
            self.suppressed = 0;
        } else {
            self.suppressed += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TopicsConfig;

    #[derive(Debug, thiserror::Error)]
    #[error("link down")]
    struct Down;

    /// A device that fails to connect once, then yields `n` samples and an error, forever.
    struct Flaky {
        connects: u32,
        n: u64,
    }
    struct FlakySession {
        left: u64,
        next: u64,
    }
    impl DeviceSession<u64> for FlakySession {
        fn next_sample(&mut self) -> Result<Option<u64>, DeviceError> {
            if self.left == 0 {
                return Err(DeviceError::new("read", Down));
            }
            self.left -= 1;
            self.next += 1;
            Ok(Some(self.next))
        }
        fn errors(&self) -> u64 {
            1
        }
    }
    impl Connect<u64> for Flaky {
        fn connect(&mut self) -> Result<Box<dyn DeviceSession<u64>>, DeviceError> {
            self.connects += 1;
            if self.connects == 1 {
                return Err(DeviceError::new("open", Down).with_errors(2));
            }
            Ok(Box::new(FlakySession {
                left: self.n,
                next: u64::from(self.connects) * 1000,
            }))
        }
    }

    #[test]
    fn reconnects_and_counts() {
        let instance = format!("srctest{}", std::process::id());
        let rt = Runtime::new_tool(&instance, "svc", TopicsConfig::default()).unwrap();
        let backoff = Backoff {
            initial: Duration::from_millis(1),
            max: Duration::from_millis(4),
        };
        let mut t = DeviceThread::spawn(&rt, "flaky", Flaky { connects: 0, n: 3 }, 64, backoff).unwrap();
        assert!(t.wait_first(Duration::from_secs(20)));
        let mut got = Vec::new();
        let end = monotonic_ns() + 20_000_000_000;
        // Sessions 2 and 3 have certainly ended (and been counted) once session 4 delivers.
        while got.len() < 7 && monotonic_ns() < end {
            t.poll(0, &mut |s| got.push(s));
            std::thread::sleep(Duration::from_millis(1));
        }
        t.stop();
        assert_eq!(&got[..7], &[2001, 2002, 2003, 3001, 3002, 3003, 4001]);
        // 2 + 1 for the failed connect, 1 per ended session.
        let errors = t.take_errors();
        assert!(errors >= 5, "{errors} errors");
        assert_eq!(t.take_errors(), 0, "taken once");
    }

    struct Crashing;
    impl Connect<u64> for Crashing {
        fn connect(&mut self) -> Result<Box<dyn DeviceSession<u64>>, DeviceError> {
            panic!("driver bug (expected by the test)");
        }
    }

    #[test]
    fn a_dead_device_thread_ends_the_source() {
        let instance = format!("srcdead{}", std::process::id());
        let rt = Runtime::new_tool(&instance, "svc", TopicsConfig::default()).unwrap();
        let mut t = DeviceThread::spawn(&rt, "crashing", Crashing, 4, Backoff::default()).unwrap();
        let end = monotonic_ns() + 20_000_000_000;
        while t.failure().is_none() && monotonic_ns() < end {
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(t.failure().as_deref(), Some("the device thread crashing ended"));
        // The acquisition loop stops with it instead of spinning on the closed wake channel.
        let r = run_acquisition(&rt, &mut t, |_, _, _| {});
        assert!(matches!(r, Err(NodeError::SourceEnded(_))), "{r:?}");
    }
}
