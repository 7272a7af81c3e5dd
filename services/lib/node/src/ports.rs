//! Publishers and subscribers: each topic is a publish-subscribe service paired with an event
//! service (subscribers wake through a WaitSet, never poll). One generic builder serves every
//! payload (fixed-size messages and `[u8]` frames with a [`FrameHeader`]).

use crate::{
    Counters, Input, InputWake, NodeError, NodeListener, Runtime, SendError, Sizing, topic_service_name,
};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::PortFactory as _;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use std::cell::Cell;
use std::fmt::Debug;
use std::mem::MaybeUninit;
use tspose_ipc_types::{
    FrameHeader, Pose, ServiceStats, SpotCentroid, Stamped, StationObservation, TiltSample, Truth, stage,
    topic,
};

pub(crate) fn event_service(rt: &Runtime, topic: &str) -> Result<EventFactory<ipc::Service>, NodeError> {
    // A listener per subscriber, and room for tools attaching.
    let listeners = rt
        .topics()
        .get(topic)
        .map_or(16, |s| s.max_subscribers + 8)
        .max(16);
    rt.node()
        .service_builder(&topic_service_name(rt, topic)?)
        .event()
        .max_notifiers(16)
        .max_listeners(listeners)
        .open_or_create()
        .map_err(|source| NodeError::Event {
            topic: topic.into(),
            source,
        })
}

/// Opens (or creates with the instance's sizes) the publish-subscribe service of a builder:
/// one path for every payload (iceoryx2 types sized and slice builders apart).
macro_rules! open_pubsub {
    ($builder:expr, $rt:expr, $topic:expr, $sizing:expr) => {{
        let (b, rt, topic): (_, &Runtime, &str) = ($builder, $rt, $topic);
        match $sizing {
            Sizing::Instance => {
                let s = rt.topics().get(topic)?;
                b.max_publishers(s.max_publishers)
                    .max_subscribers(s.max_subscribers)
                    .subscriber_max_buffer_size(s.buffer)
                    .history_size(s.history)
                    .enable_safe_overflow(rt.topics().safe_overflow)
                    .open_or_create()
                    .map_err(|source| NodeError::OpenOrCreateTopic {
                        topic: topic.into(),
                        source,
                    })
            }
            Sizing::Existing => b.open().map_err(|source| NodeError::OpenTopic {
                topic: topic.into(),
                instance: rt.instance().into(),
                source,
            }),
        }
    }};
}

fn message_service<T: ZeroCopySend + Debug + Copy + 'static>(
    rt: &Runtime,
    topic: &str,
    sizing: Sizing,
) -> Result<PortFactory<ipc::Service, T, ()>, NodeError> {
    let b = rt
        .node()
        .service_builder(&topic_service_name(rt, topic)?)
        .publish_subscribe::<T>();
    open_pubsub!(b, rt, topic, sizing)
}

fn frame_service(
    rt: &Runtime,
    sizing: Sizing,
) -> Result<PortFactory<ipc::Service, [u8], FrameHeader>, NodeError> {
    let b = rt
        .node()
        .service_builder(&topic_service_name(rt, topic::FRAMES)?)
        .publish_subscribe::<[u8]>()
        .user_header::<FrameHeader>();
    open_pubsub!(b, rt, topic::FRAMES, sizing)
}

/// A subscriber of a service, the listener it wakes through and its gap counter.
struct SubscriberPort<P: IceoryxSend + Debug + ?Sized + 'static, H: ZeroCopySend + Debug + 'static> {
    subscriber: IoxSubscriber<ipc::Service, P, H>,
    listener: NodeListener,
    gaps: GapCounter,
}

/// The [`SubscriberPort`] of a service: the gap counter sized by the service's own buffer and
/// history, its restarts summed into the runtime's counters.
fn subscriber_port<P, H>(
    rt: &Runtime,
    topic: &str,
    factory: PortFactory<ipc::Service, P, H>,
) -> Result<SubscriberPort<P, H>, NodeError>
where
    P: IceoryxSend + Debug + ?Sized + 'static,
    H: ZeroCopySend + Debug + 'static,
{
    let config = factory.static_config();
    let queued_samples = config.subscriber_max_buffer_size() + config.history_size();
    let gaps =
        GapCounter::new(queued_samples as u64).summing_restarts_into(rt.counters().sender_restarts.clone());
    let subscriber = factory
        .subscriber_builder()
        .create()
        .map_err(|source| NodeError::Subscriber {
            topic: topic.into(),
            source,
        })?;
    Ok(SubscriberPort {
        subscriber,
        listener: rt.listener(topic)?,
        gaps,
    })
}

/// Messages with a sequence number (for loss counting).
pub trait Sequenced {
    fn sequence(&self) -> u64;
}

macro_rules! sequenced {
    ($($t:ty),*) => {$(impl Sequenced for $t { fn sequence(&self) -> u64 { self.sequence } })*};
}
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
impl Sequenced for tspose_ipc_types::ServiceHealth {
    fn sequence(&self) -> u64 {
        0
    }
}

/// Messages whose sequence number the publisher assigns.
pub trait SetSequence {
    fn set_sequence(&mut self, seq: u64);
}
macro_rules! set_sequence {
    ($($t:ty),*) => {$(impl SetSequence for $t { fn set_sequence(&mut self, s: u64) { self.sequence = s; } })*};
}
set_sequence!(SpotCentroid, TiltSample, StationObservation, Pose, FrameHeader);

/// The fastest any topic can plausibly run: 200 × the fastest rate designed for (a camera at
/// 500 fps). A sequence gap larger than this rate allows over the time since the previous
/// sample (plus what the queue held) is a sender that restarted (or a crafted sequence), not
/// losses.
pub const MAX_PLAUSIBLE_RATE_HZ: u64 = 100_000;

/// Sequence-gap counting on the receiving side (and on a replay's, of what it was recorded
/// with). A jump back, or forward by more than a plausible gap, counts as a restart of the
/// sender, not as losses: the count goes on from the new number. A plausible gap is what
/// [`MAX_PLAUSIBLE_RATE_HZ`] allows since the previous sample arrived, plus the samples that
/// can queue with no time passing (`queued_samples`: the subscriber's buffer and the history).
/// Sequence 0 means "not numbered" and is not counted. Restarts can also be summed into a
/// shared counter (the runtime's [`Counters::sender_restarts`]).
#[derive(Debug)]
pub struct GapCounter {
    /// The previous sequence and when it arrived (monotonic ns).
    last: Cell<Option<(u64, u64)>>,
    lost: Cell<u64>,
    restarts: Cell<u64>,
    queued_samples: u64,
    restarts_total: Option<std::rc::Rc<Cell<u64>>>,
}

impl Default for GapCounter {
    /// With the queue of a topic of default sizes.
    fn default() -> Self {
        Self::new(crate::TopicSettings::default().buffer as u64)
    }
}

impl GapCounter {
    /// A counter for a queue of `queued_samples` (buffer + history).
    pub fn new(queued_samples: u64) -> Self {
        Self {
            last: Cell::new(None),
            lost: Cell::new(0),
            restarts: Cell::new(0),
            queued_samples,
            restarts_total: None,
        }
    }

    /// Also adds every restart to `total`.
    pub fn summing_restarts_into(mut self, total: std::rc::Rc<Cell<u64>>) -> Self {
        self.restarts_total = Some(total);
        self
    }

    /// The sequence numbers skipped before `seq`, which arrived now (0 for the first).
    pub fn count(&self, seq: u64) -> u64 {
        self.count_at(seq, crate::monotonic_ns())
    }

    /// As [`Self::count`], `seq` having arrived at `now_ns`.
    pub fn count_at(&self, seq: u64, now_ns: u64) -> u64 {
        if seq == 0 {
            return 0;
        }
        let previous = self.last.replace(Some((seq, now_ns)));
        let Some((prev, prev_ns)) = previous else {
            return 0;
        };
        let gap = seq.wrapping_sub(prev).wrapping_sub(1);
        if seq > prev && gap <= self.plausible_gap(now_ns.saturating_sub(prev_ns)) {
            Counters::add(&self.lost, gap);
            return gap;
        }
        Counters::add(&self.restarts, 1);
        if let Some(total) = &self.restarts_total {
            Counters::add(total, 1);
        }
        tracing::debug!(prev, seq, "sequence restarted: a new sender, not losses");
        0
    }

    /// The largest gap a sender can open in `elapsed_ns` without restarting.
    fn plausible_gap(&self, elapsed_ns: u64) -> u64 {
        let by_rate = u128::from(elapsed_ns) * u128::from(MAX_PLAUSIBLE_RATE_HZ) / 1_000_000_000;
        u64::try_from(by_rate)
            .unwrap_or(u64::MAX)
            .saturating_add(self.queued_samples)
    }

    /// All the sequence numbers skipped so far.
    pub fn skipped(&self) -> u64 {
        self.lost.get()
    }

    /// The restarts of the sender seen so far (jumps back or beyond a plausible gap).
    pub fn restarts(&self) -> u64 {
        self.restarts.get()
    }
}

/// Numbering on the sending side: a message's own non-zero sequence (simulated and replayed
/// sources) is kept, others get the next one.
#[derive(Debug, Default)]
struct Numbering(Cell<u64>);

impl Numbering {
    fn next(&self) -> u64 {
        self.0.get() + 1
    }
    fn assign(&self, own: u64) -> u64 {
        let seq = if own != 0 { own } else { self.next() };
        self.0.set(seq);
        seq
    }
}

/// A publisher paired with its notifier; numbers its messages.
pub struct Publisher<T: ZeroCopySend + Debug + Copy + 'static> {
    publisher: IoxPublisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    numbering: Numbering,
}

impl<T: ZeroCopySend + Debug + Copy + 'static> Publisher<T> {
    pub(crate) fn create(rt: &Runtime, topic: &str) -> Result<Self, NodeError> {
        let publisher = message_service::<T>(rt, topic, Sizing::Instance)?
            .publisher_builder()
            .create()
            .map_err(|source| NodeError::Publisher {
                topic: topic.into(),
                source,
            })?;
        Ok(Self {
            publisher,
            notifier: rt.notifier(topic)?,
            numbering: Numbering::default(),
        })
    }

    /// The next sequence number (1-based), consumed by [`Self::publish`].
    pub fn next_sequence(&self) -> u64 {
        self.numbering.next()
    }

    /// Sends `msg` as is and wakes the subscribers.
    pub fn send(&self, msg: T) -> Result<usize, SendError> {
        let sample = self.publisher.loan_uninit().map_err(SendError::Loan)?;
        let n = sample.write_payload(msg).send().map_err(SendError::Send)?;
        self.notifier.notify().map_err(SendError::Notify)?;
        Ok(n)
    }

    /// Stamps `stage`, numbers and sends `msg`, counting it in `counters`.
    pub fn publish(&self, counters: &Counters, stage_index: usize, mut msg: T) -> Result<u64, SendError>
    where
        T: Stamped + SetSequence + Sequenced,
    {
        let seq = self.numbering.assign(msg.sequence());
        msg.set_sequence(seq);
        msg.trail_mut().stamp(stage_index, crate::monotonic_ns());
        self.send(msg)?;
        Counters::add(&counters.published, 1);
        Ok(seq)
    }
}

/// A subscriber with its listener and loss counter.
pub struct Subscriber<T: ZeroCopySend + Debug + Copy + 'static> {
    topic: String,
    subscriber: IoxSubscriber<ipc::Service, T, ()>,
    listener: NodeListener,
    gaps: GapCounter,
}

impl<T: ZeroCopySend + Debug + Copy + Sequenced + 'static> Subscriber<T> {
    pub(crate) fn create(rt: &Runtime, topic: &str, sizing: Sizing) -> Result<Self, NodeError> {
        let SubscriberPort {
            subscriber,
            listener,
            gaps,
        } = subscriber_port(rt, topic, message_service::<T>(rt, topic, sizing)?)?;
        Ok(Self {
            topic: topic.to_string(),
            subscriber,
            listener,
            gaps,
        })
    }

    pub fn listener(&self) -> &NodeListener {
        &self.listener
    }

    pub fn topic(&self) -> &str {
        &self.topic
    }

    /// This subscriber as an input of [`Runtime::run`], named by its topic.
    pub fn input(&self) -> Input<'_> {
        Input {
            name: &self.topic,
            wake: InputWake::Listener(&self.listener),
            paced: None,
        }
    }

    /// This subscriber as the input pacing the service ([`Input::paced`]).
    pub fn paced_input(&self) -> Input<'_> {
        self.input().paced(self)
    }

    /// Calls `f` with every queued message, oldest first; returns how many were lost before them.
    pub fn drain(&self, mut f: impl FnMut(&T)) -> Result<u64, NodeError> {
        let mut lost = 0;
        while let Some(sample) = self.subscriber.receive().map_err(|source| NodeError::Receive {
            topic: self.topic.clone(),
            source,
        })? {
            lost += self.gaps.count(sample.payload().sequence());
            f(sample.payload());
        }
        Ok(lost)
    }

    /// Messages lost so far (sequence gaps).
    pub fn lost(&self) -> u64 {
        self.gaps.skipped()
    }

    /// Restarts of the sender seen so far (not counted as losses).
    pub fn sender_restarts(&self) -> u64 {
        self.gaps.restarts()
    }
}

impl<T: ZeroCopySend + Debug + Copy + 'static> crate::HasData for Subscriber<T> {
    fn has_data(&self) -> bool {
        self.subscriber.has_samples().unwrap_or(false)
    }
}

impl crate::HasData for FrameSubscriber {
    fn has_data(&self) -> bool {
        self.subscriber.has_samples().unwrap_or(false)
    }
}

/// The loaned shared memory of one frame: uninitialised until written whole. Safe code can
/// only read pixels it wrote, and a frame is sent only once every byte was written.
pub struct FrameBuf<'a> {
    memory: &'a mut [MaybeUninit<u8>],
    written: bool,
}

impl<'a> FrameBuf<'a> {
    /// Frame memory not yet written (a loaned sample's, or a buffer of one's own).
    pub fn new(memory: &'a mut [MaybeUninit<u8>]) -> Self {
        Self {
            memory,
            written: false,
        }
    }

    pub fn len(&self) -> usize {
        self.memory.len()
    }

    pub fn is_empty(&self) -> bool {
        self.memory.is_empty()
    }

    /// Writes every byte from `src` (of the frame's length) and gives the pixels for edits in
    /// place. `None` when the lengths differ (nothing is written).
    pub fn write_from(&mut self, src: &[u8]) -> Option<&mut [u8]> {
        if src.len() != self.memory.len() {
            return None;
        }
        // SAFETY: `MaybeUninit<u8>` has the layout of `u8`; the two slices have the same
        // length and cannot overlap (`src` is borrowed shared, `memory` exclusively).
        unsafe {
            std::ptr::copy_nonoverlapping(src.as_ptr(), self.memory.as_mut_ptr().cast::<u8>(), src.len());
        }
        self.written = true;
        self.pixels_mut()
    }

    /// Sets every byte to `value` and gives the pixels.
    pub fn fill(&mut self, value: u8) -> &mut [u8] {
        for b in self.memory.iter_mut() {
            b.write(value);
        }
        self.written = true;
        self.pixels_mut().unwrap_or_default()
    }

    /// The pixels, once every byte was written.
    pub fn pixels_mut(&mut self) -> Option<&mut [u8]> {
        if !self.written {
            return None;
        }
        // SAFETY: every byte was initialised by `write_from` or `fill` (`written`), and
        // `MaybeUninit<u8>` has the layout of `u8`.
        Some(unsafe { &mut *(std::ptr::from_mut::<[MaybeUninit<u8>]>(self.memory) as *mut [u8]) })
    }
}

/// The frame publisher: loans a slice in shared memory, lets the caller write the pixels in
/// place, sends it without a copy.
pub struct FramePublisher {
    publisher: IoxPublisher<ipc::Service, [u8], FrameHeader>,
    notifier: Notifier<ipc::Service>,
    numbering: Numbering,
    max_frame_bytes: usize,
}

/// A frame sample loaned ahead of its frame, for a device to write into (zero-copy
/// acquisition): uninitialised until [`FramePublisher::send_loaned`] says it was written.
pub struct LoanedFrame {
    sample: iceoryx2::sample_mut_uninit::SampleMutUninit<ipc::Service, [MaybeUninit<u8>], FrameHeader>,
}

impl LoanedFrame {
    /// Where the device writes the frame (valid while `self` lives).
    pub fn as_mut_ptr(&mut self) -> *mut u8 {
        self.sample.payload_mut().as_mut_ptr().cast::<u8>()
    }

    pub fn len(&self) -> usize {
        self.sample.payload().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The frame as written, with its header.
    ///
    /// # Safety
    /// Every byte of the frame was written (the device reported it complete).
    pub unsafe fn assume_written(self, header: FrameHeader) -> WrittenFrame {
        WrittenFrame { frame: self, header }
    }
}

/// A loaned frame its device wrote whole ([`LoanedFrame::assume_written`]), ready to send.
pub struct WrittenFrame {
    frame: LoanedFrame,
    header: FrameHeader,
}

impl FramePublisher {
    pub(crate) fn create(rt: &Runtime, max_frame_bytes: usize, max_loaned: usize) -> Result<Self, NodeError> {
        let publisher = frame_service(rt, Sizing::Instance)?
            .publisher_builder()
            .initial_max_slice_len(max_frame_bytes)
            .max_loaned_samples(max_loaned.max(2))
            .create()
            .map_err(|source| NodeError::Publisher {
                topic: topic::FRAMES.into(),
                source,
            })?;
        Ok(Self {
            publisher,
            notifier: rt.notifier(topic::FRAMES)?,
            numbering: Numbering::default(),
            max_frame_bytes,
        })
    }

    pub fn max_frame_bytes(&self) -> usize {
        self.max_frame_bytes
    }

    /// Loans a frame of `len` bytes to be written later (by a device, straight into shared
    /// memory) and sent with [`Self::send_loaned`].
    pub fn loan_frame(&self, len: usize) -> Result<LoanedFrame, SendError> {
        let sample = self.publisher.loan_slice_uninit(len).map_err(SendError::Loan)?;
        Ok(LoanedFrame { sample })
    }

    /// Sends a written frame, its header edited by `finish` (clock mapping), stamped and
    /// numbered as [`Self::publish`] does.
    pub fn send_written(
        &self,
        counters: &Counters,
        written: WrittenFrame,
        finish: impl FnOnce(&mut FrameHeader),
    ) -> Result<u64, SendError> {
        let WrittenFrame {
            mut frame,
            mut header,
        } = written;
        finish(&mut header);
        let seq = self.numbering.assign(header.sequence);
        header.sequence = seq;
        header.trail.stamp(stage::SOURCE_PUBLISHED, crate::monotonic_ns());
        *frame.sample.user_header_mut() = header;
        // SAFETY: a `WrittenFrame` is made only by `assume_written`, whose caller guarantees
        // that every byte of the payload was written.
        let sample = unsafe { frame.sample.assume_init() };
        sample.send().map_err(SendError::Send)?;
        self.notifier.notify().map_err(SendError::Notify)?;
        Counters::add(&counters.published, 1);
        Ok(seq)
    }

    /// Loans `len` bytes, calls `fill(header, pixels)` to write every byte and the header,
    /// stamps, numbers (unless `fill` set a non-zero sequence) and sends. `fill` returns false
    /// to drop the frame unsent; a frame whose pixels `fill` did not write is not sent either
    /// ([`SendError::Unwritten`]).
    pub fn publish(
        &self,
        counters: &Counters,
        len: usize,
        fill: impl FnOnce(&mut FrameHeader, &mut FrameBuf<'_>) -> bool,
    ) -> Result<Option<u64>, SendError> {
        let mut sample = self.publisher.loan_slice_uninit(len).map_err(SendError::Loan)?;
        let mut header = FrameHeader::default();
        let loaned = sample.payload_mut();
        let loaned_ptr = loaned.as_ptr();
        let mut buf = FrameBuf::new(loaned);
        if !fill(&mut header, &mut buf) {
            return Ok(None);
        }
        // `fill` may have swapped in a `FrameBuf` of its own: only the loaned memory counts.
        if !(buf.written && std::ptr::eq(buf.memory.as_ptr(), loaned_ptr) && buf.memory.len() == len) {
            return Err(SendError::Unwritten { len });
        }
        let seq = self.numbering.assign(header.sequence);
        header.sequence = seq;
        header.trail.stamp(stage::SOURCE_PUBLISHED, crate::monotonic_ns());
        *sample.user_header_mut() = header;
        // SAFETY: `buf` is still the loaned payload (same start, same length) and `written`
        // says every byte of it was written.
        let sample = unsafe { sample.assume_init() };
        sample.send().map_err(SendError::Send)?;
        self.notifier.notify().map_err(SendError::Notify)?;
        Counters::add(&counters.published, 1);
        Ok(Some(seq))
    }
}

/// The frame subscriber.
pub struct FrameSubscriber {
    subscriber: IoxSubscriber<ipc::Service, [u8], FrameHeader>,
    listener: NodeListener,
    gaps: GapCounter,
}

impl FrameSubscriber {
    pub(crate) fn create(rt: &Runtime, sizing: Sizing) -> Result<Self, NodeError> {
        let SubscriberPort {
            subscriber,
            listener,
            gaps,
        } = subscriber_port(rt, topic::FRAMES, frame_service(rt, sizing)?)?;
        Ok(Self {
            subscriber,
            listener,
            gaps,
        })
    }

    pub fn listener(&self) -> &NodeListener {
        &self.listener
    }

    /// This subscriber as an input of [`Runtime::run`] (named `frames`).
    pub fn input(&self) -> Input<'_> {
        Input {
            name: topic::FRAMES,
            wake: InputWake::Listener(&self.listener),
            paced: None,
        }
    }

    /// This subscriber as the input pacing the service ([`Input::paced`]).
    pub fn paced_input(&self) -> Input<'_> {
        self.input().paced(self)
    }

    fn receive(
        &self,
    ) -> Result<Option<iceoryx2::sample::Sample<ipc::Service, [u8], FrameHeader>>, NodeError> {
        self.subscriber.receive().map_err(|source| NodeError::Receive {
            topic: topic::FRAMES.into(),
            source,
        })
    }

    /// Calls `f(header, pixels)` for every queued frame (zero-copy views into shared memory).
    pub fn drain(&self, mut f: impl FnMut(&FrameHeader, &[u8])) -> Result<u64, NodeError> {
        let mut lost = 0;
        while let Some(sample) = self.receive()? {
            lost += self.gaps.count(sample.user_header().sequence);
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
        while let Some(sample) = self.receive()? {
            lost += self.gaps.count(sample.user_header().sequence);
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
        self.gaps.skipped()
    }

    /// Restarts of the sender seen so far (not counted as losses).
    pub fn sender_restarts(&self) -> u64 {
        self.gaps.restarts()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_are_counted_and_restarts_forgiven() {
        let g = GapCounter::default();
        assert_eq!([1, 2, 5, 6, 1, 3].map(|s| g.count(s)), [0, 0, 2, 0, 0, 1]);
        assert_eq!((g.skipped(), g.restarts()), (3, 1));
    }

    #[test]
    fn crafted_sequence_numbers_count_restarts_not_losses() {
        let total = std::rc::Rc::new(Cell::new(0));
        let g = GapCounter::new(16).summing_restarts_into(total.clone());
        let s_ns = 1_000_000_000;
        // u64::MAX (also twice: `prev + 1` overflowed), then the real sender again.
        let arrivals = [(1, 0), (2, 1), (u64::MAX, 2), (u64::MAX, 3), (3, 4), (4, 5)];
        let lost = arrivals.map(|(seq, t_s)| g.count_at(seq, t_s * s_ns));
        assert_eq!(lost, [0; 6]);
        assert_eq!((g.skipped(), g.restarts(), total.get()), (0, 3, 3));

        // Beyond the bound after one second: a restart; within it (a stall): losses.
        let g = GapCounter::new(16);
        g.count_at(10, 0);
        assert_eq!(g.count_at(10 + MAX_PLAUSIBLE_RATE_HZ + 18, s_ns), 0);
        assert_eq!(g.restarts(), 1);
        let stalled_ns = 10 * s_ns;
        assert_eq!(
            g.count_at(10 + 2 * MAX_PLAUSIBLE_RATE_HZ, s_ns + stalled_ns),
            MAX_PLAUSIBLE_RATE_HZ - 19
        );
        // No time passed: the queue's worth, no more.
        let g = GapCounter::new(16);
        g.count_at(1, 5);
        assert_eq!(g.count_at(18, 5), 16);
        assert_eq!(g.count_at(36, 5), 0);
        assert_eq!((g.skipped(), g.restarts()), (16, 1));
        // Unnumbered messages (stats) are not counted.
        assert_eq!([0, 0, 0].map(|s| g.count_at(s, 6)), [0; 3]);
        assert_eq!(g.restarts(), 1);
    }

    #[test]
    fn own_sequences_are_kept() {
        let n = Numbering::default();
        assert_eq!(
            (n.assign(0), n.assign(0), n.assign(10), n.assign(0)),
            (1, 2, 10, 11)
        );
    }

    #[test]
    fn a_swapped_frame_buffer_is_not_sent() {
        let instance = format!("framebuf{}", std::process::id());
        let rt = Runtime::new_tool(&instance, "svc", crate::TopicsConfig::default()).unwrap();
        let publisher = rt.frame_publisher(64).unwrap();
        let counters = Counters::default();
        let mine: &'static mut [MaybeUninit<u8>] =
            Box::leak(vec![MaybeUninit::new(0); 64].into_boxed_slice());
        let r = publisher.publish(&counters, 64, |_, buf| {
            *buf = FrameBuf::new(mine);
            buf.fill(7);
            true
        });
        assert!(matches!(r, Err(SendError::Unwritten { len: 64 })), "{r:?}");
        let unwritten = publisher.publish(&counters, 64, |_, _| true);
        assert!(matches!(unwritten, Err(SendError::Unwritten { .. })));
        assert!(matches!(
            publisher.publish(&counters, 64, |_, b| b.fill(1).len() == 64),
            Ok(Some(1))
        ));
        assert_eq!(counters.published.get(), 1);
    }
}
