//! `tspose record` and `tspose replay`: MCAP recordings of an instance's topics, and their
//! replay into a pipeline's acquisition topics.
//!
//! Channels carry the raw little-endian `repr(C)` bytes of the ipc-types messages (message
//! encoding `tspose-repr-c`), each with a schema naming the type and describing its layout;
//! the frame channel's message is the `FrameHeader` bytes followed by the pixels. `log_time`
//! is the recorder's wall-clock receive time, `publish_time` the sensor time (host monotonic;
//! the monotonic times stay in the payload). A `/pose_enu` channel carries each valid pose as
//! `foxglove.PoseInFrame` JSON in a right-handed east-north-up frame, for viewing.
//!
//! To fit a disk: rotation (`--rotate-mb`, `--rotate-s`: files `<stem>-0001.mcap`, …, each
//! complete, the oldest removed past `--keep-total-mb`) and frame reduction
//! (`--full-frame-every N`: the other frames recorded as a `--window-px` square around the spot,
//! a frame of that size whose header carries its sensor offset).
//!
//! What is written reaches the file at least every `--flush-ms` (a SIGKILL loses at most that:
//! the file reads up to its last whole record); a finished file is fsynced.

pub mod read;
mod replay;

pub use replay::{Acquisition, Pace, ReplayArgs, Replayed, read_acquisition, read_acquisition_with, replay};

use anyhow::{Context, Result, bail};
use mcap::records::MessageHeader;
use std::collections::BTreeMap;
use std::io::{BufWriter, Seek, Write};
use std::path::PathBuf;
use tspose_ipc_types::{
    FrameHeader, Pose, SpotCentroid, StationObservation, TiltSample, Truth, Wire, pose_flags, topic,
};
use tspose_node::{EventHandler, Flow, Runtime, TopicsConfig, monotonic_ns};
use tspose_time as clock;

pub const MESSAGE_ENCODING: &str = "tspose-repr-c";
const SCHEMA_ENCODING: &str = "tspose-layout";

#[derive(clap::Args)]
pub struct RecordArgs {
    #[arg(long, default_value = "demo")]
    instance: String,
    #[arg(long)]
    output: PathBuf,
    /// Topics to record (default: frames,spot,tilt,station,pose,truth).
    #[arg(long, value_delimiter = ',')]
    topics: Vec<String>,
    /// LZ4-compress the chunks (the mcap chunks mix channels, so frames are compressed too;
    /// off by default so that replay is not bound by decompression).
    #[arg(long)]
    compress: bool,
    /// Stop after this many seconds.
    #[arg(long)]
    duration: Option<f64>,
    /// Start a new file once the current one passes this many MB (10⁶ bytes). Files are
    /// named `<stem>-0001.mcap`, `<stem>-0002.mcap`, … (each a complete MCAP).
    #[arg(long)]
    rotate_mb: Option<f64>,
    /// Start a new file once the current one spans this many seconds.
    #[arg(long)]
    rotate_s: Option<f64>,
    /// Remove the oldest files of this recording once all of them pass this many MB
    /// (needs --rotate-mb or --rotate-s; the current file is never removed).
    #[arg(long)]
    keep_total_mb: Option<f64>,
    /// Record every Nth frame whole and, of the others, only a window around the spot
    /// (its header gives the window's size and sensor offset).
    #[arg(long)]
    full_frame_every: Option<u64>,
    /// Side of the window recorded around the spot with --full-frame-every (pixels): the spot
    /// detector's search window (2 × `roi_half_px`, 64 by default) reproduces its centroids.
    #[arg(long, default_value_t = 64)]
    window_px: u32,
    /// Hand what was recorded to the file at least this often (ms; with --compress the open
    /// chunk is closed): a recorder killed loses at most this much.
    #[arg(long, default_value_t = 500)]
    flush_ms: u64,
}

fn schema_text(name: &str) -> String {
    format!(
        "{name}: little-endian #[repr(C)] struct, layout in ipc-types/README.md of tspose \
         (type name `{name}`){}",
        if name == "tspose::FrameHeader" {
            format!(
                "; message = {} header bytes then width·height Mono8 pixels",
                std::mem::size_of::<FrameHeader>()
            )
        } else {
            String::new()
        }
    )
}

struct Channels {
    ids: BTreeMap<&'static str, u16>,
    pose_enu: Option<u16>,
}

fn add_channels<W: Write + Seek>(w: &mut mcap::Writer<W>, topics: &[&'static str]) -> Result<Channels> {
    let mut ids = BTreeMap::new();
    for &t in topics {
        let type_name = match t {
            topic::FRAMES => "tspose::FrameHeader",
            topic::SPOT => "tspose::SpotCentroid",
            topic::TILT => "tspose::TiltSample",
            topic::STATION => "tspose::StationObservation",
            topic::POSE => "tspose::Pose",
            topic::TRUTH => "tspose::Truth",
            other => bail!("topic `{other}` cannot be recorded"),
        };
        let schema = w.add_schema(type_name, SCHEMA_ENCODING, schema_text(type_name).as_bytes())?;
        let id = w.add_channel(schema, &format!("/{t}"), MESSAGE_ENCODING, &BTreeMap::new())?;
        ids.insert(t, id);
    }
    let pose_enu = if topics.contains(&topic::POSE) {
        let schema = w.add_schema(
            "foxglove.PoseInFrame",
            "jsonschema",
            POSE_IN_FRAME_SCHEMA.as_bytes(),
        )?;
        Some(w.add_channel(schema, "/pose_enu", "json", &BTreeMap::new())?)
    } else {
        None
    };
    Ok(Channels { ids, pose_enu })
}

const POSE_IN_FRAME_SCHEMA: &str = r#"{"title":"foxglove.PoseInFrame","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"pose":{"type":"object","properties":{"position":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}}},"orientation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}}}}}}}"#;

/// The pose in a right-handed east-north-up frame ([`tspose_model::enu::pose_t_to_enu`]).
pub fn pose_enu_json(p: &Pose, wall_ns: u64) -> String {
    let e = tspose_model::enu::pose_t_to_enu(p.position_m, p.roll_rad, p.pitch_rad, p.yaw_rad);
    let (t, q) = (e.position_m, e.quaternion_xyzw);
    format!(
        r#"{{"timestamp":{{"sec":{},"nsec":{}}},"frame_id":"station_enu","pose":{{"position":{{"x":{},"y":{},"z":{}}},"orientation":{{"x":{},"y":{},"z":{},"w":{}}}}}}}"#,
        wall_ns / 1_000_000_000,
        wall_ns % 1_000_000_000,
        t[0],
        t[1],
        t[2],
        q[0],
        q[1],
        q[2],
        q[3]
    )
}

/// A `Write + Seek` that counts the bytes of the file it writes (its largest position).
struct Counting<W> {
    inner: W,
    pos: u64,
    size: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl<W: Write> Write for Counting<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.pos += n as u64;
        self.size
            .fetch_max(self.pos, std::sync::atomic::Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl<W: Seek> Seek for Counting<W> {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        self.pos = self.inner.seek(pos)?;
        Ok(self.pos)
    }
}

type FileWriter = mcap::Writer<Counting<BufWriter<std::fs::File>>>;

/// The chunk size of compressed recordings (a flush closes a chunk sooner).
const CHUNK_BYTES: u64 = 4 << 20;

/// How recordings are written. Uncompressed: no chunks, every message is written through
/// (bounded memory, a file cut short stays readable up to its last whole record, replay maps
/// the pixels in place). Compressed: LZ4 chunks of ~`chunk_bytes` (readable up to the last
/// whole chunk).
fn write_options(compress: bool, chunk_bytes: u64) -> mcap::WriteOptions {
    mcap::WriteOptions::new()
        .use_chunks(compress)
        .compression(compress.then_some(mcap::Compression::Lz4))
        .chunk_size(Some(chunk_bytes))
        .profile("tspose")
        .library(concat!("tspose ", env!("CARGO_PKG_VERSION")))
}

/// Recordings made in memory as the recorder writes them (tests of the readers).
#[cfg(test)]
pub(crate) mod testing {
    use super::*;

    /// A recording of `messages` (topic, log time, message bytes) with the recorder's
    /// channels; with `compress`, in LZ4 chunks of ~`chunk_bytes`.
    pub fn recording(compress: bool, chunk_bytes: u64, messages: &[(&'static str, u64, Vec<u8>)]) -> Vec<u8> {
        let mut file = std::io::Cursor::new(Vec::new());
        let mut w = write_options(compress, chunk_bytes).create(&mut file).unwrap();
        let channels =
            add_channels(&mut w, &[topic::FRAMES, topic::TILT, topic::STATION, topic::POSE]).unwrap();
        for (k, (t, log_ns, data)) in messages.iter().enumerate() {
            let header = MessageHeader {
                channel_id: channels.ids[t],
                sequence: k as u32,
                log_time: *log_ns,
                publish_time: *log_ns,
            };
            w.write_to_known_channel(&header, data).unwrap();
        }
        w.finish().unwrap();
        drop(w);
        file.into_inner()
    }

    /// A frame message: its header, then `width`×`height` Mono8 pixels.
    pub fn frame(sequence: u64, exposure_mid_time_ns: u64, width: u32, height: u32) -> Vec<u8> {
        let h = FrameHeader {
            sequence,
            exposure_mid_time_ns,
            width_px: width,
            height_px: height,
            stride_bytes: width,
            pixel_format: tspose_ipc_types::pixel_format::MONO8,
            ..FrameHeader::default()
        };
        let mut data = h.as_bytes().to_vec();
        data.extend((0..width * height).map(|i| (i % 251) as u8));
        data
    }

    /// A small recording of each acquisition topic (and poses, which replay leaves out).
    pub fn small(compress: bool) -> Vec<u8> {
        let mut messages = Vec::new();
        for k in 0..6u64 {
            let t = 1_000_000_000 + k * 10_000_000;
            messages.push((topic::FRAMES, t, frame(k, t, 8, 4)));
            let tilt = TiltSample {
                sequence: k,
                time_ns: t,
                ..Default::default()
            };
            messages.push((topic::TILT, t + 1, tilt.as_bytes().to_vec()));
            if k % 2 == 0 {
                let s = StationObservation {
                    sequence: k / 2,
                    time_ns: t,
                    ..Default::default()
                };
                messages.push((topic::STATION, t + 2, s.as_bytes().to_vec()));
            }
            messages.push((topic::POSE, t + 3, Pose::default().as_bytes().to_vec()));
        }
        recording(compress, 400, &messages)
    }
}

/// The files of one recording: one file, or a rotating sequence `<stem>-0001.mcap`, ….
struct Output {
    base: PathBuf,
    rotating: bool,
    compress: bool,
    rotate_bytes: Option<u64>,
    rotate_ns: Option<u64>,
    keep_bytes: Option<u64>,
    index: u32,
    /// Finished files still on disk, oldest first, with their sizes.
    finished: std::collections::VecDeque<(PathBuf, u64)>,
    finished_bytes: u64,
    current: PathBuf,
    current_size: std::sync::Arc<std::sync::atomic::AtomicU64>,
    current_start_ns: u64,
    /// Every file written: (path, messages), in order.
    written: Vec<(PathBuf, u64)>,
    removed: Vec<PathBuf>,
    /// The fsyncs of finished files under way (rotation does not wait for them).
    syncing: Vec<(PathBuf, std::thread::JoinHandle<std::io::Result<()>>)>,
}

impl Output {
    /// The path of file `index` (1-based) of a rotating recording: `<stem>-0001.mcap`.
    fn rotated_path(base: &std::path::Path, index: u32) -> PathBuf {
        let stem = base
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let ext = base
            .extension()
            .map_or_else(|| "mcap".to_string(), |e| e.to_string_lossy().into_owned());
        base.with_file_name(format!("{stem}-{index:04}.{ext}"))
    }

    /// Opens the next file with its schemas and channels.
    fn open(&mut self, topics: &[&'static str]) -> Result<(FileWriter, Channels)> {
        self.index += 1;
        self.current = if self.rotating {
            Self::rotated_path(&self.base, self.index)
        } else {
            self.base.clone()
        };
        let file = std::fs::File::create(&self.current)
            .with_context(|| format!("cannot create {}", self.current.display()))?;
        self.current_size = Default::default();
        self.current_start_ns = monotonic_ns();
        let mut writer = write_options(self.compress, CHUNK_BYTES).create(Counting {
            inner: BufWriter::with_capacity(1 << 20, file),
            pos: 0,
            size: self.current_size.clone(),
        })?;
        let channels = add_channels(&mut writer, topics)?;
        self.written.push((self.current.clone(), 0));
        Ok((writer, channels))
    }

    fn current_bytes(&self) -> u64 {
        self.current_size.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The current file passed its size or its duration.
    fn due(&self) -> bool {
        self.rotate_bytes.is_some_and(|b| self.current_bytes() >= b)
            || self
                .rotate_ns
                .is_some_and(|d| monotonic_ns().saturating_sub(self.current_start_ns) >= d)
    }

    /// Finishes the current file: summary written, flushed to the file, fsynced (in the
    /// background: [`Self::synced`] waits for it).
    fn finish(&mut self, mut writer: FileWriter) -> Result<()> {
        writer.finish()?;
        let file = writer
            .into_inner()
            .inner
            .into_inner()
            .map_err(|e| e.into_error())
            .with_context(|| format!("cannot write {}", self.current.display()))?;
        let size = self.current_bytes();
        self.finished.push_back((self.current.clone(), size));
        self.finished_bytes += size;
        let done: Vec<_> = self.syncing.extract_if(.., |(_, s)| s.is_finished()).collect();
        Self::joined(done)?;
        // The file, then its directory: a rotated file's entry survives a power loss too.
        let dir = self
            .current
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(std::path::Path::new("."))
            .to_path_buf();
        self.syncing.push((
            self.current.clone(),
            std::thread::spawn(move || {
                file.sync_all()?;
                std::fs::File::open(dir)?.sync_all()
            }),
        ));
        Ok(())
    }

    /// Waits for the finished files' fsyncs.
    fn synced(&mut self) -> Result<()> {
        Self::joined(std::mem::take(&mut self.syncing))
    }

    fn joined(syncs: Vec<(PathBuf, std::thread::JoinHandle<std::io::Result<()>>)>) -> Result<()> {
        for (path, s) in syncs {
            match s.join() {
                Ok(r) => r.with_context(|| format!("cannot fsync {}", path.display()))?,
                Err(_) => bail!("the fsync of {} panicked", path.display()),
            }
        }
        Ok(())
    }

    /// Removes the oldest finished files while the recording's files pass the total.
    fn enforce_total(&mut self) {
        let Some(keep) = self.keep_bytes else { return };
        while self.finished_bytes + self.current_bytes() > keep
            && let Some((path, size)) = self.finished.pop_front()
        {
            if let Err(e) = std::fs::remove_file(&path) {
                tracing::warn!("cannot remove {}: {e}", path.display());
            }
            self.finished_bytes -= size;
            self.removed.push(path);
        }
    }
}

/// `--full-frame-every`: which frames are recorded whole, and where the spot detector will
/// search the others.
///
/// A frame's window is the detector's own search window: centred on the last good centroid
/// the spot service had before that frame (its prediction), so a replayed window yields the
/// centroid the live window search did. Without the spot of the previous frame, whole.
struct Reduction {
    every: u64,
    window_px: u32,
    frames_seen: u64,
    /// The detector's prediction after each recent frame (sensor pixels; `None`: no good
    /// centroid yet), by frame sequence.
    by_frame: BTreeMap<u64, Option<(f64, f64)>>,
    last_good: Option<(f64, f64)>,
    previous_frame: Option<u64>,
}

impl Reduction {
    fn new(every: u64, window_px: u32) -> Self {
        Reduction {
            every,
            window_px,
            frames_seen: 0,
            by_frame: BTreeMap::new(),
            last_good: None,
            previous_frame: None,
        }
    }

    fn on_spot(&mut self, m: &SpotCentroid) {
        if m.flags & tspose_ipc_types::spot_flags::VALID != 0 && m.u_px.is_finite() && m.v_px.is_finite() {
            self.last_good = Some((m.u_px, m.v_px));
        }
        self.by_frame.insert(m.frame_sequence, self.last_good);
        while self.by_frame.len() > 256 {
            self.by_frame.pop_first();
        }
    }

    /// The window of frame `h` to record (its header), or `None`: record the frame whole.
    fn window(&mut self, h: &FrameHeader) -> Option<FrameHeader> {
        let k = self.frames_seen;
        self.frames_seen += 1;
        let previous = self.previous_frame.replace(h.sequence);
        if k.is_multiple_of(self.every.max(1)) || h.pixel_format != tspose_ipc_types::pixel_format::MONO8 {
            return None;
        }
        let (u, v) = (*self.by_frame.get(&previous?)?)?;
        window_header(h, u, v, self.window_px)
    }
}

/// The header of the `side`×`side` window (cut to the frame) centred on sensor pixel
/// (`u`, `v`) of frame `h` and shifted, not cut, at the frame's edges; `None` when the point
/// is outside the frame or the window would be the whole frame.
pub fn window_header(h: &FrameHeader, u: f64, v: f64, side: u32) -> Option<FrameHeader> {
    let (lu, lv) = (u - f64::from(h.offset_x_px), v - f64::from(h.offset_y_px));
    let (w, hh) = (h.width_px, h.height_px);
    let inside = lu >= -0.5 && lu < f64::from(w) - 0.5 && lv >= -0.5 && lv < f64::from(hh) - 0.5;
    if !inside || side == 0 || (side >= w && side >= hh) {
        return None;
    }
    let (ww, wh) = (side.min(w), side.min(hh));
    let x0 = ((lu.round() as i64) - i64::from(side / 2)).clamp(0, i64::from(w - ww)) as u32;
    let y0 = ((lv.round() as i64) - i64::from(side / 2)).clamp(0, i64::from(hh - wh)) as u32;
    Some(FrameHeader {
        width_px: ww,
        height_px: wh,
        stride_bytes: ww,
        offset_x_px: h.offset_x_px + x0,
        offset_y_px: h.offset_y_px + y0,
        ..*h
    })
}

/// A Mono8 frame's header matches its pixels: a row is at least as long as it is wide, and
/// the last row ends inside them.
pub fn mono8_frame_fits(h: &FrameHeader, pixels_len: usize) -> bool {
    let (w, hh, stride) = (
        u64::from(h.width_px),
        u64::from(h.height_px),
        u64::from(h.stride_bytes),
    );
    w > 0 && hh > 0 && stride >= w && (hh - 1) * stride + w <= pixels_len as u64
}

/// Copies the pixels of window `win` (from [`window_header`]) out of frame `h`'s pixels;
/// `false` (nothing copied) when the window is not inside the frame or the frame's header does
/// not match its pixels.
pub fn copy_window(h: &FrameHeader, pixels: &[u8], win: &FrameHeader, out: &mut Vec<u8>) -> bool {
    let (Some(x0), Some(y0)) = (
        win.offset_x_px.checked_sub(h.offset_x_px),
        win.offset_y_px.checked_sub(h.offset_y_px),
    ) else {
        return false;
    };
    let inside = u64::from(x0) + u64::from(win.width_px) <= u64::from(h.width_px)
        && u64::from(y0) + u64::from(win.height_px) <= u64::from(h.height_px);
    if !inside || !mono8_frame_fits(h, pixels.len()) {
        return false;
    }
    let (x0, y0) = (x0 as usize, y0 as usize);
    let (w, stride) = (win.width_px as usize, h.stride_bytes as usize);
    for y in y0..y0 + win.height_px as usize {
        out.extend_from_slice(&pixels[y * stride + x0..y * stride + x0 + w]);
    }
    true
}

/// What a frame is recorded as.
enum FrameRecord {
    Whole,
    Window,
    /// Its header does not match its pixels: not recorded.
    Malformed,
}

/// The message of frame `h` (header then pixels, whole or its window) in `out`.
fn frame_message(
    h: &FrameHeader,
    pixels: &[u8],
    reduction: Option<&mut Reduction>,
    out: &mut Vec<u8>,
) -> FrameRecord {
    out.clear();
    if h.pixel_format == tspose_ipc_types::pixel_format::MONO8 && !mono8_frame_fits(h, pixels.len()) {
        return FrameRecord::Malformed;
    }
    if let Some(win) = reduction.and_then(|r| r.window(h)) {
        out.extend_from_slice(win.as_bytes());
        if copy_window(h, pixels, &win, out) {
            return FrameRecord::Window;
        }
        out.clear();
    }
    out.extend_from_slice(h.as_bytes());
    out.extend_from_slice(pixels);
    FrameRecord::Whole
}

struct Recorder<'a> {
    writer: Option<FileWriter>,
    channels: Channels,
    topics: Vec<&'static str>,
    output: Output,
    reduction: Option<Reduction>,
    frames: Option<&'a tspose_node::FrameSubscriber>,
    spots: Option<&'a tspose_node::Subscriber<SpotCentroid>>,
    tilts: Option<&'a tspose_node::Subscriber<TiltSample>>,
    stations: Option<&'a tspose_node::Subscriber<StationObservation>>,
    poses: Option<&'a tspose_node::Subscriber<Pose>>,
    truths: Option<&'a tspose_node::Subscriber<Truth>>,
    counts: BTreeMap<&'static str, u64>,
    windowed_frames: u64,
    /// Frames whose header does not match their pixels (not recorded).
    malformed_frames: u64,
    error: Option<anyhow::Error>,
    end_ns: Option<u64>,
    flush_interval_ns: u64,
    next_flush_ns: u64,
    buf: Vec<u8>,
}

impl Recorder<'_> {
    /// Starts the next file when the current one is due: the current one is finished
    /// (summary written) first.
    fn rotate_if_due(&mut self) -> Result<()> {
        if !self.output.rotating || !self.output.due() {
            return Ok(());
        }
        if let Some(w) = self.writer.take() {
            self.output.finish(w)?;
        }
        let (w, c) = self.output.open(&self.topics)?;
        self.writer = Some(w);
        self.channels = c;
        self.output.enforce_total();
        Ok(())
    }

    fn write_raw(&mut self, header: &MessageHeader, data: &[u8]) {
        let Some(w) = self.writer.as_mut() else { return };
        if let Err(e) = w.write_to_known_channel(header, data) {
            self.error.get_or_insert(e.into());
        }
        if let Some(last) = self.output.written.last_mut() {
            last.1 += 1;
        }
    }

    fn write(&mut self, topic: &'static str, sequence: u64, sensor_ns: u64, data: &[u8]) {
        if !self.channels.ids.contains_key(topic) {
            return;
        }
        if let Err(e) = self.rotate_if_due() {
            self.error.get_or_insert(e);
            return;
        }
        let channel_id = self.channels.ids[topic];
        let header = MessageHeader {
            channel_id,
            sequence: sequence as u32,
            log_time: clock::realtime_ns(),
            publish_time: sensor_ns,
        };
        self.write_raw(&header, data);
        *self.counts.entry(topic).or_default() += 1;
        self.output.enforce_total();
    }
}

impl EventHandler for Recorder<'_> {
    fn on_input(&mut self, input: &str) -> Flow {
        let Some(topic) = topic::ALL.iter().copied().find(|t| *t == input) else {
            return Flow::Continue;
        };
        let mut batch: Vec<(u64, u64, Vec<u8>)> = Vec::new();
        let r = match topic {
            topic::FRAMES => self.frames.map(|s| {
                let buf = &mut self.buf;
                let reduction = &mut self.reduction;
                let windowed = &mut self.windowed_frames;
                let malformed = &mut self.malformed_frames;
                s.drain(|h, px| {
                    match frame_message(h, px, reduction.as_mut(), buf) {
                        FrameRecord::Malformed => {
                            *malformed += 1;
                            if malformed.is_power_of_two() {
                                tracing::warn!(
                                    "frame {}: its header ({}×{}, stride {}) does not match its {} bytes of pixels: not recorded ({malformed} so far)",
                                    h.sequence,
                                    h.width_px,
                                    h.height_px,
                                    h.stride_bytes,
                                    px.len()
                                );
                            }
                            return;
                        }
                        FrameRecord::Window => *windowed += 1,
                        FrameRecord::Whole => {}
                    }
                    batch.push((h.sequence, h.exposure_mid_time_ns, std::mem::take(buf)));
                })
            }),
            topic::SPOT => self.spots.map(|s| {
                let reduction = &mut self.reduction;
                s.drain(|m| {
                    if let Some(r) = reduction.as_mut() {
                        r.on_spot(m);
                    }
                    batch.push((m.sequence, m.time_ns, m.as_bytes().to_vec()));
                })
            }),
            topic::TILT => self
                .tilts
                .map(|s| s.drain(|m| batch.push((m.sequence, m.time_ns, m.as_bytes().to_vec())))),
            topic::STATION => self
                .stations
                .map(|s| s.drain(|m| batch.push((m.sequence, m.time_ns, m.as_bytes().to_vec())))),
            topic::POSE => {
                let mut enu = Vec::new();
                let r = self.poses.map(|s| {
                    s.drain(|m| {
                        batch.push((m.sequence, m.time_ns, m.as_bytes().to_vec()));
                        if m.flags & pose_flags::VALID != 0 {
                            enu.push((m.sequence, m.time_ns, pose_enu_json(m, clock::realtime_ns())));
                        }
                    })
                });
                for (seq, t, json) in enu {
                    let Some(id) = self.channels.pose_enu else { break };
                    let header = MessageHeader {
                        channel_id: id,
                        sequence: seq as u32,
                        log_time: clock::realtime_ns(),
                        publish_time: t,
                    };
                    self.write_raw(&header, json.as_bytes());
                }
                r
            }
            topic::TRUTH => self
                .truths
                .map(|s| s.drain(|m| batch.push((m.frame_sequence, m.time_ns, m.as_bytes().to_vec())))),
            _ => None,
        };
        if let Some(Err(e)) = r {
            tracing::warn!("{e}");
        }
        for (seq, t, data) in batch {
            self.write(topic, seq, t, &data);
            if topic == topic::FRAMES {
                self.buf = data; // reuse the frame buffer
            }
        }
        if self.error.is_some() {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }
    fn next_deadline_ns(&mut self) -> Option<u64> {
        Some(
            self.end_ns
                .map_or(self.next_flush_ns, |end| end.min(self.next_flush_ns)),
        )
    }
    fn on_deadline(&mut self, now_ns: u64) -> Flow {
        if self.end_ns.is_some_and(|end| now_ns >= end) {
            return Flow::Stop;
        }
        if now_ns >= self.next_flush_ns {
            self.next_flush_ns = now_ns.saturating_add(self.flush_interval_ns);
            // Closes the open chunk (--compress) and empties the buffer into the file.
            if let Some(Err(e)) = self.writer.as_mut().map(|w| w.flush()) {
                self.error.get_or_insert(e.into());
                return Flow::Stop;
            }
        }
        Flow::Continue
    }
}

pub fn record(args: &RecordArgs) -> Result<()> {
    crate::launchfile::check_instance(&args.instance)?;
    let all = [
        topic::FRAMES,
        topic::SPOT,
        topic::TILT,
        topic::STATION,
        topic::POSE,
        topic::TRUTH,
    ];
    let topics: Vec<&'static str> = if args.topics.is_empty() {
        all.to_vec()
    } else {
        args.topics
            .iter()
            .map(|t| {
                all.iter()
                    .copied()
                    .find(|a| a == t)
                    .with_context(|| format!("unknown topic `{t}`"))
            })
            .collect::<Result<_>>()?
    };
    let rt = Runtime::new_tool(
        &args.instance,
        &format!("recorder-{}", std::process::id()),
        TopicsConfig::default(),
    )?;
    let frames = topics
        .contains(&topic::FRAMES)
        .then(|| rt.attach_frame_subscriber())
        .transpose()?;
    // Frame reduction follows the spot topic even when it is not recorded.
    let spots = if topics.contains(&topic::SPOT) {
        Some(rt.attach_subscriber::<SpotCentroid>(topic::SPOT)?)
    } else if args.full_frame_every.is_some() && frames.is_some() {
        match rt.attach_subscriber::<SpotCentroid>(topic::SPOT) {
            Ok(s) => Some(s),
            Err(e) => {
                tracing::warn!("no spot topic ({e}): frames are recorded whole");
                None
            }
        }
    } else {
        None
    };
    let tilts = topics
        .contains(&topic::TILT)
        .then(|| rt.attach_subscriber::<TiltSample>(topic::TILT))
        .transpose()?;
    let stations = topics
        .contains(&topic::STATION)
        .then(|| rt.attach_subscriber::<StationObservation>(topic::STATION))
        .transpose()?;
    let poses = topics
        .contains(&topic::POSE)
        .then(|| rt.attach_subscriber::<Pose>(topic::POSE))
        .transpose()?;
    let truths = topics
        .contains(&topic::TRUTH)
        .then(|| rt.attach_subscriber::<Truth>(topic::TRUTH))
        .transpose()?;
    let mb = |v: Option<f64>, name: &str| -> Result<Option<u64>> {
        match v {
            Some(v) if !(v > 0.0) || !v.is_finite() => bail!("--{name} must be > 0"),
            v => Ok(v.map(|v| (v * 1e6) as u64)),
        }
    };
    let rotate_bytes = mb(args.rotate_mb, "rotate-mb")?;
    let rotate_ns = mb(args.rotate_s, "rotate-s")?.map(|us| us * 1000);
    let keep_bytes = mb(args.keep_total_mb, "keep-total-mb")?;
    let rotating = rotate_bytes.is_some() || rotate_ns.is_some();
    anyhow::ensure!(
        keep_bytes.is_none() || rotating,
        "--keep-total-mb needs --rotate-mb or --rotate-s"
    );
    anyhow::ensure!(args.full_frame_every != Some(0), "--full-frame-every must be ≥ 1");
    anyhow::ensure!(args.flush_ms > 0, "--flush-ms must be ≥ 1");
    let mut output = Output {
        base: args.output.clone(),
        rotating,
        compress: args.compress,
        rotate_bytes,
        rotate_ns,
        keep_bytes,
        index: 0,
        finished: Default::default(),
        finished_bytes: 0,
        current: PathBuf::new(),
        current_size: Default::default(),
        current_start_ns: 0,
        written: Vec::new(),
        removed: Vec::new(),
        syncing: Vec::new(),
    };
    let (writer, channels) = output.open(&topics)?;
    let mut ls: Vec<tspose_node::Input<'_>> = Vec::new();
    ls.extend(frames.as_ref().map(|f| f.input()));
    ls.extend(spots.as_ref().map(|s| s.input()));
    ls.extend(tilts.as_ref().map(|s| s.input()));
    ls.extend(stations.as_ref().map(|s| s.input()));
    ls.extend(poses.as_ref().map(|s| s.input()));
    ls.extend(truths.as_ref().map(|s| s.input()));
    let mut rec = Recorder {
        writer: Some(writer),
        channels,
        topics: topics.clone(),
        output,
        reduction: args
            .full_frame_every
            .map(|every| Reduction::new(every, args.window_px)),
        windowed_frames: 0,
        malformed_frames: 0,
        frames: frames.as_ref(),
        spots: spots.as_ref(),
        tilts: tilts.as_ref(),
        stations: stations.as_ref(),
        poses: poses.as_ref(),
        truths: truths.as_ref(),
        counts: BTreeMap::new(),
        error: None,
        end_ns: args.duration.map(|d| monotonic_ns() + (d.max(0.0) * 1e9) as u64),
        flush_interval_ns: args.flush_ms.saturating_mul(1_000_000),
        next_flush_ns: monotonic_ns().saturating_add(args.flush_ms.saturating_mul(1_000_000)),
        buf: Vec::with_capacity(2 << 20),
    };
    eprintln!(
        "recording instance {} to {}",
        args.instance,
        rec.output.current.display()
    );
    rt.run(&ls, &mut rec)?;
    let finished = rec
        .writer
        .take()
        .map(|w| rec.output.finish(w).and_then(|()| rec.output.synced()));
    if let Some(e) = rec.error {
        let messages: u64 = rec.output.written.iter().map(|(_, n)| n).sum();
        return Err(e.context(format!(
            "recording to {} stopped after {messages} messages (a full disk? what was written before the last complete chunk stays readable)",
            rec.output.current.display()
        )));
    }
    if let Some(r) = finished {
        r?;
    }
    let lost = frames.as_ref().map_or(0, |f| f.lost());
    let messages: u64 = rec.output.written.iter().map(|(_, n)| n).sum();
    eprintln!(
        "recorded {:?} (frames lost: {lost}, windowed: {}, malformed and left out: {}); {messages} messages in {} file(s), {} removed, {} bytes kept",
        rec.counts,
        rec.windowed_frames,
        rec.malformed_frames,
        rec.output.written.len(),
        rec.output.removed.len(),
        rec.output.finished_bytes,
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_are_cut_inside_the_frame_and_keep_sensor_offsets() {
        // A 100×80 camera ROI at sensor (200, 100), stride 104.
        let h = FrameHeader {
            width_px: 100,
            height_px: 80,
            stride_bytes: 104,
            offset_x_px: 200,
            offset_y_px: 100,
            sequence: 7,
            ..Default::default()
        };
        let px: Vec<u8> = (0..104 * 80).map(|i| ((i % 104) + (i / 104) * 3) as u8).collect();
        // Centred on the spot.
        let w = window_header(&h, 250.2, 140.7, 16).unwrap();
        assert_eq!(
            (
                w.width_px,
                w.height_px,
                w.stride_bytes,
                w.offset_x_px,
                w.offset_y_px,
                w.sequence
            ),
            (16, 16, 16, 242, 133, 7)
        );
        let mut out = Vec::new();
        assert!(copy_window(&h, &px, &w, &mut out));
        assert_eq!(out.len(), 256);
        // Window pixel (x, y) is frame pixel (42 + x, 33 + y).
        assert_eq!(out[5 * 16 + 3], px[(33 + 5) * 104 + 42 + 3]);
        // Shifted, not cut, at the frame's edges.
        let w = window_header(&h, 201.0, 178.9, 16).unwrap();
        assert_eq!(
            (w.offset_x_px, w.offset_y_px, w.width_px, w.height_px),
            (200, 164, 16, 16)
        );
        // Larger than the frame in one direction: cut to it.
        let w = window_header(&h, 250.0, 140.0, 90).unwrap();
        assert_eq!(
            (w.offset_x_px, w.offset_y_px, w.width_px, w.height_px),
            (205, 100, 90, 80)
        );
        // Outside the frame, or as large as it: the whole frame.
        assert!(window_header(&h, 150.0, 140.0, 16).is_none());
        assert!(window_header(&h, f64::NAN, 140.0, 16).is_none());
        assert!(window_header(&h, 250.0, 140.0, 128).is_none());
    }

    /// Issue 34, defect 6: the recorder panicked (`range start index 26304 out of range for slice
    /// of length 100`) cutting the window of a frame whose header does not match its payload.
    #[test]
    fn a_frame_whose_header_does_not_match_its_payload_is_counted_and_skipped() {
        let mono8 = |width_px, height_px, stride_bytes, sequence| FrameHeader {
            width_px,
            height_px,
            stride_bytes,
            sequence,
            pixel_format: tspose_ipc_types::pixel_format::MONO8,
            ..Default::default()
        };
        // A 320×240 header over 100 bytes of pixels, to be windowed around (160, 82).
        let (h, px) = (mono8(320, 240, 320, 2), vec![7u8; 100]);
        let win = window_header(&h, 160.0, 82.0, 64).unwrap();
        let mut out = Vec::new();
        assert!(!copy_window(&h, &px, &win, &mut out));
        assert!(out.is_empty());
        let mut r = Reduction::new(10, 64);
        assert!(r.window(&mono8(320, 240, 320, 1)).is_none()); // the 1st frame: whole
        r.on_spot(&SpotCentroid {
            frame_sequence: 1,
            u_px: 160.0,
            v_px: 82.0,
            flags: tspose_ipc_types::spot_flags::VALID,
            ..Default::default()
        });
        assert!(matches!(
            frame_message(&h, &px, Some(&mut r), &mut out),
            FrameRecord::Malformed
        ));
        assert!(out.is_empty());
        // Whole, too: a stride shorter than a row, no rows, a last row past the pixels.
        for bad in [mono8(100, 1, 99, 3), mono8(0, 0, 0, 3), mono8(10, 10, 10, 3)] {
            assert!(matches!(
                frame_message(&bad, &px[..99], None, &mut out),
                FrameRecord::Malformed
            ));
        }
        // Frames that fit are recorded: the last row may stop at its width.
        let (fits, px) = (mono8(10, 10, 11, 4), vec![7u8; 9 * 11 + 10]);
        assert!(matches!(
            frame_message(&fits, &px, None, &mut out),
            FrameRecord::Whole
        ));
        assert_eq!(out.len(), std::mem::size_of::<FrameHeader>() + 9 * 11 + 10);
        let (h, px) = (mono8(320, 240, 320, 2), vec![7u8; 320 * 240]);
        assert!(matches!(
            frame_message(&h, &px, Some(&mut r), &mut out),
            FrameRecord::Window
        ));
        assert_eq!(out.len(), std::mem::size_of::<FrameHeader>() + 64 * 64);
    }

    #[test]
    fn every_nth_frame_is_whole_and_no_spot_means_whole() {
        let mut r = Reduction::new(3, 8);
        let h = |sequence| FrameHeader {
            width_px: 64,
            height_px: 64,
            stride_bytes: 64,
            pixel_format: tspose_ipc_types::pixel_format::MONO8,
            sequence,
            ..Default::default()
        };
        assert!(r.window(&h(1)).is_none()); // 1st: whole
        assert!(r.window(&h(2)).is_none()); // no spot known yet
        let spot = |frame_sequence, u_px, v_px| SpotCentroid {
            frame_sequence,
            u_px,
            v_px,
            flags: tspose_ipc_types::spot_flags::VALID,
            ..Default::default()
        };
        r.on_spot(&spot(2, 20.0, 30.0));
        r.on_spot(&spot(3, 40.0, 30.0));
        // Frame 3: centred on frame 2's centroid, the detector's prediction for frame 3.
        assert_eq!(
            r.window(&h(3)).map(|w| (w.offset_x_px, w.offset_y_px)),
            Some((16, 26))
        );
        assert!(r.window(&h(4)).is_none()); // every 3rd frame whole
        // Frame 5: the spot of frame 4 is not known (yet): whole.
        assert!(r.window(&h(5)).is_none());
        r.on_spot(&spot(5, 44.0, 30.0));
        assert_eq!(r.window(&h(6)).map(|w| w.offset_x_px), Some(40));
        assert!(r.window(&h(7)).is_none()); // every 3rd frame whole
        // An invalid centroid keeps the last good one as the prediction.
        r.on_spot(&SpotCentroid {
            flags: 0,
            ..spot(7, 10.0, 10.0)
        });
        assert_eq!(r.window(&h(8)).map(|w| w.offset_x_px), Some(40));
        assert!(r.window(&h(9)).is_none()); // frame 8 unknown
    }
}
