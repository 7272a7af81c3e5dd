//! `tspose replay`: a recording's frames, tilt and station samples published into a pipeline's
//! acquisition topics, streamed from the mapped file.
//!
//! The file is indexed first (each message's due time and place, 56 bytes a message), then each
//! message is read at its due time from the map, or from its chunk (decompressed when first
//! needed; two are kept). The mapped pages behind the replay are dropped, so its resident memory
//! is a constant plus a window of frames whatever the recording's length.

use super::read::{self, Chunk, IN_FILE, Place, ReadError, ReadLimits};
use anyhow::{Context, Result, bail};
use std::borrow::Cow;
use std::collections::HashMap;
use std::path::PathBuf;
use tspose_ipc_types::{FrameHeader, StationObservation, TiltSample, Wire, stage, topic};
use tspose_node::{EventHandler, Flow, Runtime, TopicsConfig, monotonic_ns};

#[derive(clap::Args)]
pub struct ReplayArgs {
    file: PathBuf,
    #[arg(long, default_value = "demo")]
    instance: String,
    /// 1: recorded pace; 2: twice as fast; 0: as fast as possible.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Start again at the end (times and sequence numbers keep increasing).
    #[arg(long)]
    r#loop: bool,
    /// Stop after this many frames (default: the file once, or forever with --loop).
    #[arg(long)]
    frames: Option<u64>,
    /// The pipeline is lossless (`[topics] safe_overflow = false`): publishers wait for
    /// their subscribers instead of overwriting.
    #[arg(long)]
    lossless: bool,
    /// Write `{"frames": …, "recorded_frame_gaps": …, "seconds": …, "frames_per_s": …,
    /// "frame_times_backwards": …, "unreadable": …}` here at the end (`recorded_frame_gaps`:
    /// frame sequence numbers the recording itself lacks; `frame_times_backwards`: frames whose
    /// exposure time is before the previous one's).
    #[arg(long)]
    report_json: Option<PathBuf>,
    /// What paces the messages at `--speed` > 0.
    #[arg(long, value_enum, default_value_t = Pace::Log)]
    pace: Pace,
    /// Keep the replay to these CPUs (`0` or `0,1`), as a camera's reader thread would be.
    #[arg(long, value_delimiter = ',')]
    cpus: Vec<usize>,
    /// The largest decompressed chunk accepted (MB, 10⁶ bytes): a chunk declaring more is an
    /// error (two are held at a time).
    #[arg(long, default_value_t = ReadLimits::DEFAULT_MAX_CHUNK_BYTES as f64 / 1e6)]
    max_chunk_mb: f64,
}

/// The times a replay publishes at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Pace {
    /// The recorder's log times (when it received each message).
    Log,
    /// When each source published the message live (its `source_published` stamp).
    Source,
    /// Frames at their exposure time plus the recording's median exposure → publish delay, as
    /// a camera's clock paces them; tilt and station samples as with `source`.
    Exposure,
}

/// One acquisition message of a recording (pixels borrowed from the mapped file or a chunk).
pub enum Replayed<'a> {
    Frame(FrameHeader, Cow<'a, [u8]>),
    Tilt(TiltSample),
    Station(StationObservation),
}

/// The frame header's size in a recording, from its frame channel's schema ("message = N
/// header bytes …"): 120 before the header gained its flags, the current size if unsaid.
pub(super) fn recorded_frame_header_len(schema: Option<&[u8]>) -> usize {
    let current = std::mem::size_of::<FrameHeader>();
    let Some(text) = schema.and_then(|s| std::str::from_utf8(s).ok()) else {
        return current;
    };
    text.split_once("message = ")
        .and_then(|(_, rest)| rest.split_whitespace().next()?.parse::<usize>().ok())
        .filter(|&n| n > 0 && n <= current)
        .unwrap_or(current)
}

/// A recorded message of `n` bytes, `n` up to the current size: one an older, shorter layout
/// wrote is read with the fields it lacks zero.
pub(super) fn zero_extended<T: Wire>(data: &[u8], n: usize) -> Option<T> {
    if n == std::mem::size_of::<T>() {
        return T::from_bytes(data.get(..n)?);
    }
    let mut bytes = T::default().as_bytes().to_vec();
    bytes.get_mut(..n)?.copy_from_slice(data.get(..n)?);
    T::from_bytes(&bytes)
}

/// `tspose::StationObservation` was 128 bytes before it gained `time_shift_ns`.
pub(super) const STATION_OBSERVATION_V1_LEN: usize = 128;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Frame,
    Tilt,
    Station,
}

impl Kind {
    fn of_topic(topic: &str) -> Option<Kind> {
        match topic {
            "/frames" => Some(Kind::Frame),
            "/tilt" => Some(Kind::Tilt),
            "/station" => Some(Kind::Station),
            _ => None,
        }
    }
}

/// A recorded message as its type (`frame_header_len`: the recording's frame header size).
fn decode(kind: Kind, frame_header_len: usize, data: &[u8]) -> Option<Replayed<'_>> {
    match kind {
        Kind::Frame => {
            let h = zero_extended::<FrameHeader>(data, frame_header_len)?;
            Some(Replayed::Frame(h, Cow::Borrowed(data.get(frame_header_len..)?)))
        }
        Kind::Tilt => TiltSample::from_bytes(data).map(Replayed::Tilt),
        Kind::Station => {
            let known = data.len() == STATION_OBSERVATION_V1_LEN
                || data.len() == std::mem::size_of::<StationObservation>();
            zero_extended::<StationObservation>(data, data.len())
                .filter(|_| known)
                .map(Replayed::Station)
        }
    }
}

fn sensor_time(r: &Replayed<'_>) -> u64 {
    match r {
        Replayed::Frame(h, _) => h.exposure_mid_time_ns,
        Replayed::Tilt(t) => t.time_ns,
        Replayed::Station(s) => s.time_ns,
    }
}

fn published_time(r: &Replayed<'_>) -> u64 {
    match r {
        Replayed::Frame(h, _) => h.trail.stamps_ns[stage::SOURCE_PUBLISHED],
        Replayed::Tilt(t) => t.trail.stamps_ns[stage::SOURCE_PUBLISHED],
        Replayed::Station(s) => s.trail.stamps_ns[stage::SOURCE_PUBLISHED],
    }
}

/// One acquisition message of the index.
#[derive(Debug, Clone, Copy)]
struct Entry {
    /// When it is due (the recorder's log time, or the `--pace` time).
    due_ns: u64,
    /// Its `source_published` stamp (0: none).
    published_ns: u64,
    sensor_ns: u64,
    /// The first file byte this and the later entries read: the pages before are not needed.
    keep_from: u64,
    place: Place,
    kind: Kind,
    frame_header_len: u8,
}

// The index's size, as the module's documentation says.
const _: () = assert!(std::mem::size_of::<Entry>() == 56);

/// The frame times of a recording, in file order.
#[derive(Debug, Default)]
struct FrameTimes {
    count: u64,
    min_ns: u64,
    max_ns: u64,
    last_ns: Option<u64>,
    /// Frames whose exposure time is before the previous frame's.
    backwards: u64,
}

impl FrameTimes {
    fn add(&mut self, t_ns: u64) {
        if self.count == 0 {
            (self.min_ns, self.max_ns) = (t_ns, t_ns);
        }
        self.count += 1;
        self.min_ns = self.min_ns.min(t_ns);
        self.max_ns = self.max_ns.max(t_ns);
        if self.last_ns.is_some_and(|last| t_ns < last) {
            self.backwards += 1;
        }
        self.last_ns = Some(t_ns);
    }

    /// The mean frame period over the recording's span of frame times (10 ms for one frame).
    fn period_ns(&self) -> u64 {
        if self.count > 1 {
            (self.max_ns - self.min_ns) / (self.count - 1)
        } else {
            10_000_000
        }
    }
}

/// The acquisition messages of a recording in publishing order, and what a replay needs of
/// them; their bytes stay in the file.
pub struct Acquisition {
    entries: Vec<Entry>,
    chunks: Vec<Chunk>,
    /// Messages of the acquisition topics that do not read as their type.
    pub unreadable: u64,
    /// Frames whose exposure time is before the previous frame's (file order).
    pub frame_times_backwards: u64,
    /// The largest frame's pixel bytes.
    pub max_frame_bytes: usize,
    /// Per topic (frames, tilt, station): sequences per lap, so laps continue without gaps.
    seq_span: [u64; 3],
    first_due_ns: u64,
    /// What times advance by per lap: the recording's span plus one frame period.
    lap_span_ns: u64,
}

impl Acquisition {
    /// Indexes the acquisition messages of `file` (a cut-short file: those before the cut).
    /// `pages`: the file's map, whose pages are dropped behind the reading.
    fn index(
        file: &[u8],
        limits: ReadLimits,
        pace: Pace,
        mut pages: Option<&mut Pages<'_>>,
    ) -> Result<Self, ReadError> {
        let mut entries = Vec::new();
        let mut header_len: HashMap<u16, usize> = HashMap::new();
        let mut unreadable = 0;
        let mut seq = [(u64::MAX, 0u64); 3];
        let mut frames = FrameTimes::default();
        let (mut sensor_min, mut sensor_max) = (u64::MAX, 0);
        let mut max_frame_bytes = 0;
        let scanned = read::scan(file, limits, |m| {
            let Some(kind) = Kind::of_topic(m.topic) else {
                return;
            };
            let n = match kind {
                Kind::Frame => *header_len
                    .entry(m.channel_id)
                    .or_insert_with(|| recorded_frame_header_len(m.schema_data)),
                _ => 0,
            };
            let Some(r) = decode(kind, n, m.data) else {
                unreadable += 1;
                return;
            };
            let (i, sequence) = match &r {
                Replayed::Frame(h, px) => {
                    frames.add(h.exposure_mid_time_ns);
                    max_frame_bytes = max_frame_bytes.max(px.len());
                    (0, h.sequence)
                }
                Replayed::Tilt(t) => (1, t.sequence),
                Replayed::Station(s) => (2, s.sequence),
            };
            seq[i] = (seq[i].0.min(sequence), seq[i].1.max(sequence));
            let sensor_ns = sensor_time(&r);
            (sensor_min, sensor_max) = (sensor_min.min(sensor_ns), sensor_max.max(sensor_ns));
            entries.push(Entry {
                due_ns: m.log_time_ns,
                published_ns: published_time(&r),
                sensor_ns,
                keep_from: 0,
                place: m.place,
                kind,
                frame_header_len: n as u8,
            });
            if let Some(p) = pages.as_deref_mut() {
                p.release_before(m.read_to);
            }
        })?;
        if let read::Ending::CutShort { offset, reason } = &scanned.ending {
            tracing::warn!("recording ends early (byte {offset}): {reason}");
        }
        if unreadable > 0 {
            tracing::warn!("{unreadable} recorded messages of an unknown size were left out");
        }
        if frames.backwards > 0 {
            tracing::warn!(
                "{} frames have an exposure time before the previous frame's (kept in file order)",
                frames.backwards
            );
        }
        pace_entries(&mut entries, pace);
        // What the entries from each one on still read of the file.
        let mut low = u64::MAX;
        for e in entries.iter_mut().rev() {
            low = low.min(file_span(&scanned.chunks, e.place).0);
            e.keep_from = low;
        }
        let first_due_ns = entries.iter().map(|e| e.due_ns).min().unwrap_or(0);
        let last_due_ns = entries.iter().map(|e| e.due_ns).max().unwrap_or(0);
        let sensor_span_ns = sensor_max.saturating_sub(sensor_min);
        Ok(Acquisition {
            entries,
            chunks: scanned.chunks,
            unreadable,
            frame_times_backwards: frames.backwards,
            max_frame_bytes,
            seq_span: seq.map(|(lo, hi)| if hi >= lo { (hi - lo).saturating_add(1) } else { 0 }),
            first_due_ns,
            lap_span_ns: (last_due_ns - first_due_ns)
                .max(sensor_span_ns)
                .saturating_add(frames.period_ns()),
        })
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

/// The bytes of the file that `place` reads: its own, or its chunk's.
fn file_span(chunks: &[Chunk], place: Place) -> (u64, u64) {
    match chunks
        .get(place.chunk as usize)
        .filter(|_| place.chunk != IN_FILE)
    {
        Some(c) => (c.data_offset as u64, (c.data_offset + c.compressed_bytes) as u64),
        None => (place.offset, place.offset.saturating_add(u64::from(place.len))),
    }
}

/// Replaces each entry's log time by its pacing time; `log` where a message lacks the stamp.
fn pace_entries(entries: &mut [Entry], pace: Pace) {
    if pace == Pace::Log {
        return;
    }
    if entries.iter().any(|e| e.published_ns == 0) {
        tracing::warn!("--pace {pace:?}: some messages carry no source_published stamp; pacing by log times");
        return;
    }
    let mut delays: Vec<u64> = entries
        .iter()
        .filter(|e| e.kind == Kind::Frame)
        .map(|e| e.published_ns.saturating_sub(e.sensor_ns))
        .collect();
    delays.sort_unstable();
    let delay = delays.get(delays.len() / 2).copied().unwrap_or(0);
    for e in entries.iter_mut() {
        e.due_ns = match (pace, e.kind) {
            (Pace::Exposure, Kind::Frame) => e.sensor_ns.saturating_add(delay),
            _ => e.published_ns,
        };
    }
    // Published in the order of their new times (a sample logged before a frame may now be due
    // after it).
    entries.sort_by_key(|e| e.due_ns);
}

/// The bytes of entries: from the file, or from their chunk, decompressed when first needed
/// (two kept: the publishing order may go back and forth across a chunk's end).
struct Source<'a> {
    file: &'a [u8],
    chunks: &'a [Chunk],
    slots: [(u32, Vec<u8>); 2],
    victim: usize,
}

impl<'a> Source<'a> {
    fn new(file: &'a [u8], chunks: &'a [Chunk]) -> Self {
        Source {
            file,
            chunks,
            slots: [(IN_FILE, Vec::new()), (IN_FILE, Vec::new())],
            victim: 0,
        }
    }

    fn data(&mut self, place: Place) -> Result<&[u8], ReadError> {
        let records = if place.chunk == IN_FILE {
            None
        } else {
            let slot = match self.slots.iter().position(|s| s.0 == place.chunk) {
                Some(i) => i,
                None => {
                    let i = self.victim;
                    let chunk = self.chunks.get(place.chunk as usize).ok_or_else(|| gone(place))?;
                    self.slots[i].0 = IN_FILE;
                    read::decompress(self.file, chunk, &mut self.slots[i].1)?;
                    self.slots[i].0 = place.chunk;
                    i
                }
            };
            self.victim = 1 - slot;
            Some(&self.slots[slot].1[..])
        };
        read::data(self.file, records, place).ok_or_else(|| gone(place))
    }
}

fn gone(place: Place) -> ReadError {
    ReadError::Malformed {
        record: "message",
        offset: place.offset,
        what: "no longer where the index found it (the file changed?)".into(),
    }
}

/// The mapped file's pages: dropped from the resident set behind the reading, read ahead of it.
struct Pages<'m> {
    map: &'m memmap2::Mmap,
    page_bytes: usize,
    released: usize,
    read_ahead_to: usize,
}

/// Pages are dropped in steps of this much.
const RELEASE_STEP_BYTES: usize = 8 << 20;
/// The file is read ahead by this much.
const READ_AHEAD_BYTES: usize = 32 << 20;

impl<'m> Pages<'m> {
    fn new(map: &'m memmap2::Mmap) -> Self {
        // SAFETY: sysconf(3) reads a constant of the system.
        let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
        Pages {
            map,
            page_bytes: usize::try_from(page).unwrap_or(4096).max(1),
            released: 0,
            read_ahead_to: 0,
        }
    }

    /// The bytes before `offset` are not needed any more.
    fn release_before(&mut self, offset: u64) {
        let end = usize::try_from(offset).unwrap_or(usize::MAX).min(self.map.len());
        let end = end - end % self.page_bytes;
        if end < self.released + RELEASE_STEP_BYTES {
            return;
        }
        // SAFETY: the map is a read-only shared mapping of a file nothing writes through it:
        // MADV_DONTNEED only drops the pages from this process; a later read of them reads the
        // file's same bytes again.
        if let Err(e) = unsafe {
            self.map.unchecked_advise_range(
                memmap2::UncheckedAdvice::DontNeed,
                self.released,
                end - self.released,
            )
        } {
            tracing::debug!("madvise(DONTNEED): {e}");
        }
        self.released = end;
    }

    /// The bytes up to `offset` are about to be read.
    fn read_ahead(&mut self, offset: u64) {
        let at = usize::try_from(offset).unwrap_or(usize::MAX).min(self.map.len());
        if at + READ_AHEAD_BYTES / 2 <= self.read_ahead_to || self.read_ahead_to >= self.map.len() {
            return;
        }
        let from = self.read_ahead_to.max(self.released);
        let to = (at + READ_AHEAD_BYTES).min(self.map.len());
        if to > from
            && let Err(e) = self.map.advise_range(memmap2::Advice::WillNeed, from, to - from)
        {
            tracing::debug!("madvise(WILLNEED): {e}");
        }
        self.read_ahead_to = to;
    }

    /// The reading starts again at the file's start.
    fn restart(&mut self) {
        self.released = 0;
        self.read_ahead_to = 0;
    }
}

/// The acquisition messages of a recording, in file (receive) order, with their log times
/// (pixels copied out of compressed chunks).
pub fn read_acquisition(bytes: &[u8]) -> Result<Vec<(u64, Replayed<'_>)>, ReadError> {
    read_acquisition_with(bytes, ReadLimits::default())
}

/// [`read_acquisition`] with the limits given.
pub fn read_acquisition_with(
    bytes: &[u8],
    limits: ReadLimits,
) -> Result<Vec<(u64, Replayed<'_>)>, ReadError> {
    let acquisition = Acquisition::index(bytes, limits, Pace::Log, None)?;
    let mut source = Source::new(bytes, &acquisition.chunks);
    let mut out = Vec::with_capacity(acquisition.entries.len());
    for e in &acquisition.entries {
        let in_file = e.place.chunk == IN_FILE;
        let data = source.data(e.place)?;
        let Some(r) = decode(e.kind, e.frame_header_len.into(), data) else {
            return Err(gone(e.place));
        };
        let r = match r {
            Replayed::Frame(h, px) if !in_file => Replayed::Frame(h, Cow::Owned(px.into_owned())),
            Replayed::Frame(h, _) => {
                // Borrowed from `bytes` itself (not the chunk buffer).
                let px = read::data(bytes, None, e.place)
                    .and_then(|d| d.get(usize::from(e.frame_header_len)..))
                    .ok_or_else(|| gone(e.place))?;
                Replayed::Frame(h, Cow::Borrowed(px))
            }
            Replayed::Tilt(t) => Replayed::Tilt(t),
            Replayed::Station(s) => Replayed::Station(s),
        };
        out.push((e.due_ns, r));
    }
    Ok(out)
}

struct Player<'a> {
    rt: &'a Runtime,
    acquisition: &'a Acquisition,
    source: Source<'a>,
    pages: Option<Pages<'a>>,
    next: usize,
    lap: u64,
    start_wall_ns: u64,
    speed: f64,
    looping: bool,
    frames_left: u64,
    frames: tspose_node::FramePublisher,
    tilts: tspose_node::Publisher<TiltSample>,
    stations: tspose_node::Publisher<StationObservation>,
    published_frames: u64,
    /// Frame sequence numbers missing from the recording itself (the live camera's losses).
    recorded_frame_gaps: tspose_node::ports::GapCounter,
    error: Option<ReadError>,
}

impl Player<'_> {
    fn due_ns(&self) -> u64 {
        if self.speed <= 0.0 {
            return 0;
        }
        let a = self.acquisition;
        let log = a.entries[self.next]
            .due_ns
            .saturating_sub(a.first_due_ns)
            .saturating_add(self.lap.saturating_mul(a.lap_span_ns));
        self.start_wall_ns
            .saturating_add((log as f64 / self.speed) as u64)
    }

    fn publish_one(&mut self) {
        let a = self.acquisition;
        let e = a.entries[self.next];
        let dt = self.lap.saturating_mul(a.lap_span_ns);
        let ds = |i: usize| self.lap.saturating_mul(a.seq_span[i]);
        let counters = self.rt.counters();
        let now = monotonic_ns();
        let fresh = |trail: &mut tspose_ipc_types::StageTrail| {
            *trail = Default::default();
            trail.stamp(stage::ACQUIRED, now);
        };
        if let Some(p) = self.pages.as_mut() {
            p.read_ahead(file_span(&a.chunks, e.place).1);
        }
        let data = match self.source.data(e.place) {
            Ok(d) => d,
            Err(err) => {
                self.error = Some(err);
                return;
            }
        };
        match decode(e.kind, e.frame_header_len.into(), data) {
            Some(Replayed::Frame(h, px)) => {
                let mut h = h;
                h.sequence = h.sequence.saturating_add(ds(0));
                h.exposure_mid_time_ns = h.exposure_mid_time_ns.saturating_add(dt);
                let r = self.frames.publish(counters, px.len(), |header, pixels| {
                    *header = h;
                    let copy_started_ns = monotonic_ns();
                    if pixels.write_from(&px).is_none() {
                        return false;
                    }
                    // Complete in (shared) host memory now, as a zero-copy camera's frame would be.
                    header.trail = Default::default();
                    header.trail.stamp(stage::COPY_STARTED, copy_started_ns);
                    header.trail.stamp(stage::ACQUIRED, monotonic_ns());
                    true
                });
                if let Err(e) = r {
                    tracing::warn!("{e}");
                }
                self.published_frames += 1;
                // The recorded time, not replay's: a stall in the recording is a gap at any speed.
                self.recorded_frame_gaps
                    .count_at(h.sequence, h.exposure_mid_time_ns);
                self.frames_left = self.frames_left.saturating_sub(1);
            }
            Some(Replayed::Tilt(mut t)) => {
                t.sequence = t.sequence.saturating_add(ds(1));
                t.time_ns = t.time_ns.saturating_add(dt);
                fresh(&mut t.trail);
                if let Err(e) = self.tilts.publish(counters, stage::SOURCE_PUBLISHED, t) {
                    tracing::warn!("tilt {}: {e}", t.sequence);
                }
            }
            Some(Replayed::Station(mut s)) => {
                s.sequence = s.sequence.saturating_add(ds(2));
                s.time_ns = s.time_ns.saturating_add(dt);
                fresh(&mut s.trail);
                if let Err(e) = self.stations.publish(counters, stage::SOURCE_PUBLISHED, s) {
                    tracing::warn!("station {}: {e}", s.sequence);
                }
            }
            None => {
                self.error = Some(gone(e.place));
                return;
            }
        }
        self.next += 1;
        match a.entries.get(self.next) {
            Some(n) => {
                if let Some(p) = self.pages.as_mut() {
                    p.release_before(n.keep_from);
                }
            }
            None if self.looping => {
                self.next = 0;
                self.lap += 1;
                if let Some(p) = self.pages.as_mut() {
                    p.restart();
                }
            }
            None => {}
        }
    }

    fn more(&self) -> bool {
        self.error.is_none() && self.next < self.acquisition.entries.len() && self.frames_left > 0
    }
}

impl EventHandler for Player<'_> {
    fn next_deadline_ns(&mut self) -> Option<u64> {
        self.more().then(|| self.due_ns())
    }
    fn on_deadline(&mut self, now_ns: u64) -> Flow {
        while self.more() && self.due_ns() <= now_ns {
            self.publish_one();
        }
        if self.more() { Flow::Continue } else { Flow::Stop }
    }
}

pub fn replay(args: &ReplayArgs) -> Result<()> {
    crate::launchfile::check_instance(&args.instance)?;
    if !args.cpus.is_empty() {
        tspose_node::affinity::pin_to(&args.cpus).context("--cpus")?;
    }
    anyhow::ensure!(args.speed >= 0.0 && args.speed.is_finite(), "--speed must be ≥ 0");
    anyhow::ensure!(
        args.max_chunk_mb > 0.0 && args.max_chunk_mb.is_finite(),
        "--max-chunk-mb must be > 0"
    );
    let limits = ReadLimits {
        max_chunk_bytes: (args.max_chunk_mb * 1e6) as u64,
    };
    let file =
        std::fs::File::open(&args.file).with_context(|| format!("cannot open {}", args.file.display()))?;
    // SAFETY: the recording is only read; a file truncated while mapped would fault, which a
    // replay of a finished recording does not meet.
    let map = unsafe { memmap2::Mmap::map(&file) }
        .with_context(|| format!("cannot map {}", args.file.display()))?;
    if let Err(e) = map.advise(memmap2::Advice::Sequential) {
        tracing::debug!("madvise(SEQUENTIAL): {e}");
    }
    let mut pages = Pages::new(&map);
    let acquisition = Acquisition::index(&map, limits, args.pace, Some(&mut pages))
        .with_context(|| format!("reading {}", args.file.display()))?;
    if acquisition.is_empty() {
        bail!("{}: no frames, tilt or station messages", args.file.display());
    }
    pages.release_before(u64::MAX);
    pages.restart();
    let topics = TopicsConfig {
        safe_overflow: !args.lossless,
        ..TopicsConfig::default()
    };
    let rt = Runtime::new(&args.instance, &format!("replay-{}", std::process::id()), topics)?;
    let frames = rt.frame_publisher(acquisition.max_frame_bytes.max(1))?;
    let tilts = rt.publisher::<TiltSample>(topic::TILT)?;
    let stations = rt.publisher::<StationObservation>(topic::STATION)?;
    let mut player = Player {
        rt: &rt,
        acquisition: &acquisition,
        source: Source::new(&map, &acquisition.chunks),
        pages: Some(pages),
        next: 0,
        lap: 0,
        start_wall_ns: monotonic_ns(),
        speed: args.speed,
        looping: args.r#loop,
        // Without --frames: the whole file (including the tilt and station samples after its
        // last frame), or forever with --loop.
        frames_left: args.frames.unwrap_or(u64::MAX),
        frames,
        tilts,
        stations,
        published_frames: 0,
        recorded_frame_gaps: Default::default(),
        error: None,
    };
    let t0 = std::time::Instant::now();
    rt.run(&[], &mut player)?;
    if let Some(e) = player.error.take() {
        return Err(e).with_context(|| format!("replaying {}", args.file.display()));
    }
    let s = t0.elapsed().as_secs_f64();
    let fps = player.published_frames as f64 / s.max(1e-9);
    eprintln!(
        "replayed {} frames in {s:.2} s ({fps:.0} frames/s)",
        player.published_frames
    );
    if let Some(path) = &args.report_json {
        let j = serde_json::json!({
            "frames": player.published_frames,
            "recorded_frame_gaps": player.recorded_frame_gaps.skipped(),
            "seconds": s,
            "frames_per_s": fps,
            "frame_times_backwards": acquisition.frame_times_backwards,
            "unreadable": acquisition.unreadable,
        });
        std::fs::write(path, j.to_string()).with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::{add_channels, schema_text};

    #[test]
    fn a_recording_made_before_the_frame_header_had_flags_still_reads() {
        let old = b"tspose::FrameHeader: little-endian #[repr(C)] struct, layout in ipc-types/README.md \
                    of tspose (type name `tspose::FrameHeader`); message = 120 header bytes then \
                    width\xc2\xb7height Mono8 pixels";
        assert_eq!(recorded_frame_header_len(Some(old)), 120);
        let now = schema_text("tspose::FrameHeader");
        assert_eq!(recorded_frame_header_len(Some(now.as_bytes())), 128);
        assert_eq!(recorded_frame_header_len(None), 128);
        let h = FrameHeader {
            sequence: 7,
            width_px: 2,
            flags: 1,
            ..FrameHeader::default()
        };
        let mut data = h.as_bytes()[..120].to_vec();
        data.extend([9, 9]);
        let read = zero_extended::<FrameHeader>(&data, 120).unwrap();
        assert_eq!((read.sequence, read.width_px, read.flags), (7, 2, 0));
        assert!(zero_extended::<FrameHeader>(&data[..100], 120).is_none());
    }

    #[test]
    fn station_messages_recorded_before_the_time_shift_still_read() {
        let mut file = std::io::Cursor::new(Vec::new());
        let mut w = mcap::Writer::new(&mut file).unwrap();
        let channels = add_channels(&mut w, &[topic::STATION]).unwrap();
        let id = channels.ids[topic::STATION];
        let s = StationObservation {
            sequence: 3,
            slope_distance_m: 20.0,
            time_shift_ns: -2_400_000,
            ..StationObservation::default()
        };
        let bytes = s.as_bytes();
        for (k, data) in [&bytes[..STATION_OBSERVATION_V1_LEN], bytes, &bytes[..100]]
            .into_iter()
            .enumerate()
        {
            let header = mcap::records::MessageHeader {
                channel_id: id,
                sequence: k as u32,
                log_time: k as u64,
                publish_time: k as u64,
            };
            w.write_to_known_channel(&header, data).unwrap();
        }
        w.finish().unwrap();
        drop(w);
        let read = read_acquisition(file.get_ref()).unwrap();
        let stations: Vec<&StationObservation> = read
            .iter()
            .filter_map(|(_, r)| match r {
                Replayed::Station(s) => Some(s),
                _ => None,
            })
            .collect();
        // The 100-byte one is refused (and counted), not read as garbage.
        assert_eq!(stations.len(), 2);
        assert_eq!((stations[0].sequence, stations[0].time_shift_ns), (3, 0));
        assert_eq!(*stations[1], s);
    }

    /// Issue 34, defect 14: frame times going backwards (a camera clock reset) wrapped the lap
    /// period (`(last − first) / (n − 1)` in u64): they are counted, the period spans them.
    #[test]
    fn frame_times_going_backwards_are_counted_and_do_not_wrap_the_period() {
        use crate::record::testing;
        let ms = 1_000_000u64;
        // Exposure times 1000, 1010 ms, then 500, 510 ms; logged 10 ms apart.
        let messages: Vec<_> = [1000, 1010, 500, 510]
            .iter()
            .enumerate()
            .map(|(k, &t)| {
                (
                    topic::FRAMES,
                    2000 * ms + k as u64 * 10 * ms,
                    testing::frame(k as u64, t * ms, 8, 4),
                )
            })
            .collect();
        let file = testing::recording(false, 4096, &messages);
        let a = Acquisition::index(&file, ReadLimits::default(), Pace::Log, None).unwrap();
        assert_eq!(a.frame_times_backwards, 1);
        // Period: the frame times' span (510 ms) over 3 periods; a lap: the sensor span (510 ms,
        // more than the 30 ms of log times) plus a period.
        assert_eq!(a.lap_span_ns, 510 * ms + 170 * ms);
        // Paced by exposure: the frames replay in their new order, the span the same.
        let published = |f: &[u8]| {
            let mut h = FrameHeader::from_bytes(&f[..128]).unwrap();
            h.trail.stamps_ns[stage::SOURCE_PUBLISHED] = h.exposure_mid_time_ns + 3 * ms;
            [h.as_bytes(), &f[128..]].concat()
        };
        let messages: Vec<_> = messages
            .iter()
            .map(|(t, log, f)| (*t, *log, published(f)))
            .collect();
        let file = testing::recording(true, 4096, &messages);
        let a = Acquisition::index(&file, ReadLimits::default(), Pace::Exposure, None).unwrap();
        let dues: Vec<u64> = a.entries.iter().map(|e| e.due_ns / ms).collect();
        assert_eq!(dues, [503, 513, 1003, 1013]);
        assert_eq!((a.frame_times_backwards, a.lap_span_ns), (1, 510 * ms + 170 * ms));
    }
}
