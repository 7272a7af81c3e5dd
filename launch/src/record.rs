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

use anyhow::{Context, Result, bail};
use mcap::records::MessageHeader;
use std::collections::BTreeMap;
use std::io::{BufWriter, Seek, Write};
use std::path::PathBuf;
use tspose_ipc_types::{
    FrameHeader, Pose, SpotCentroid, StationObservation, TiltSample, Truth, Wire, pose_flags, stage, topic,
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
        // Uncompressed: no chunks, every message is written through (bounded memory, a file
        // cut short stays readable up to its last whole record, replay maps the pixels in
        // place). Compressed: LZ4 chunks of ~4 MB (readable up to the last whole chunk).
        let options = mcap::WriteOptions::new()
            .use_chunks(self.compress)
            .compression(self.compress.then_some(mcap::Compression::Lz4))
            .chunk_size(Some(4 << 20))
            .profile("tspose")
            .library(concat!("tspose ", env!("CARGO_PKG_VERSION")));
        let mut writer = options.create(Counting {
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

    /// Finishes the current file (summary written, flushed to the file).
    fn finish(&mut self, mut writer: FileWriter) -> Result<()> {
        writer.finish()?;
        drop(writer); // flushes the buffer
        let size = self.current_bytes();
        self.finished.push_back((self.current.clone(), size));
        self.finished_bytes += size;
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

/// Copies the pixels of window `win` (from [`window_header`]) out of frame `h`'s pixels.
pub fn copy_window(h: &FrameHeader, pixels: &[u8], win: &FrameHeader, out: &mut Vec<u8>) {
    let (x0, y0) = (
        (win.offset_x_px - h.offset_x_px) as usize,
        (win.offset_y_px - h.offset_y_px) as usize,
    );
    let (w, stride) = (win.width_px as usize, h.stride_bytes as usize);
    for y in y0..y0 + win.height_px as usize {
        let row = &pixels[y * stride + x0..y * stride + x0 + w];
        out.extend_from_slice(row);
    }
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
    error: Option<anyhow::Error>,
    end_ns: Option<u64>,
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
                s.drain(|h, px| {
                    buf.clear();
                    match reduction.as_mut().and_then(|r| r.window(h)) {
                        Some(win) => {
                            buf.extend_from_slice(win.as_bytes());
                            copy_window(h, px, &win, buf);
                            *windowed += 1;
                        }
                        None => {
                            buf.extend_from_slice(h.as_bytes());
                            buf.extend_from_slice(px);
                        }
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
        self.end_ns
    }
    fn on_deadline(&mut self, _now: u64) -> Flow {
        Flow::Stop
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
        frames: frames.as_ref(),
        spots: spots.as_ref(),
        tilts: tilts.as_ref(),
        stations: stations.as_ref(),
        poses: poses.as_ref(),
        truths: truths.as_ref(),
        counts: BTreeMap::new(),
        error: None,
        end_ns: args.duration.map(|d| monotonic_ns() + (d.max(0.0) * 1e9) as u64),
        buf: Vec::with_capacity(2 << 20),
    };
    eprintln!(
        "recording instance {} to {}",
        args.instance,
        rec.output.current.display()
    );
    rt.run(&ls, &mut rec)?;
    let finished = rec.writer.take().map(|w| rec.output.finish(w));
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
        "recorded {:?} (frames lost: {lost}, windowed: {}); {messages} messages in {} file(s), {} removed, {} bytes kept",
        rec.counts,
        rec.windowed_frames,
        rec.output.written.len(),
        rec.output.removed.len(),
        rec.output.finished_bytes,
    );
    Ok(())
}

// ---------------------------------------------------------------------------------------- replay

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
    /// Write `{"frames": …, "recorded_frame_gaps": …, "seconds": …, "frames_per_s": …}` here at
    /// the end (`recorded_frame_gaps`: frame sequence numbers the recording itself lacks).
    #[arg(long)]
    report_json: Option<PathBuf>,
    /// What paces the messages at `--speed` > 0.
    #[arg(long, value_enum, default_value_t = Pace::Log)]
    pace: Pace,
    /// Keep the replay to these CPUs (`0` or `0,1`), as a camera's reader thread would be.
    #[arg(long, value_delimiter = ',')]
    cpus: Vec<usize>,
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

/// Replaces each item's log time by its pacing time; `log` where a message lacks the stamp.
fn pace_items(items: &mut [(u64, Replayed<'_>)], pace: Pace) {
    if pace == Pace::Log {
        return;
    }
    let published = |r: &Replayed<'_>| match r {
        Replayed::Frame(h, _) => h.trail.stamps_ns[stage::SOURCE_PUBLISHED],
        Replayed::Tilt(t) => t.trail.stamps_ns[stage::SOURCE_PUBLISHED],
        Replayed::Station(s) => s.trail.stamps_ns[stage::SOURCE_PUBLISHED],
    };
    if items.iter().any(|(_, r)| published(r) == 0) {
        tracing::warn!("--pace {pace:?}: some messages carry no source_published stamp; pacing by log times");
        return;
    }
    let mut delays: Vec<u64> = items
        .iter()
        .filter_map(|(_, r)| match r {
            Replayed::Frame(h, _) => Some(published(r).saturating_sub(h.exposure_mid_time_ns)),
            _ => None,
        })
        .collect();
    delays.sort_unstable();
    let delay = delays.get(delays.len() / 2).copied().unwrap_or(0);
    for (t, r) in items.iter_mut() {
        *t = match (pace, &*r) {
            (Pace::Exposure, Replayed::Frame(h, _)) => h.exposure_mid_time_ns + delay,
            _ => published(r),
        };
    }
    // Published in the order of their new times (a sample logged before a frame may now be due
    // after it).
    items.sort_by_key(|i| i.0);
}

/// One acquisition message of a recording (pixels borrowed from the mapped file when the
/// recording is uncompressed).
pub enum Replayed<'a> {
    Frame(FrameHeader, std::borrow::Cow<'a, [u8]>),
    Tilt(TiltSample),
    Station(StationObservation),
}

/// The frame header's size in a recording, from its frame channel's schema ("message = N
/// header bytes …"): 120 before the header gained its flags, the current size if unsaid.
fn recorded_frame_header_len(schema: Option<&[u8]>) -> usize {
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
fn zero_extended<T: Wire>(data: &[u8], n: usize) -> Option<T> {
    if n == std::mem::size_of::<T>() {
        return T::from_bytes(data.get(..n)?);
    }
    let mut bytes = T::default().as_bytes().to_vec();
    bytes.get_mut(..n)?.copy_from_slice(data.get(..n)?);
    T::from_bytes(&bytes)
}

/// `tspose::StationObservation` was 128 bytes before it gained `time_shift_ns`.
const STATION_OBSERVATION_V1_LEN: usize = 128;

/// The acquisition messages of a recording, in file (receive) order, with their log times.
pub fn read_acquisition(bytes: &[u8]) -> Result<Vec<(u64, Replayed<'_>)>> {
    let options = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
    let stream = mcap::read::RawMessageStream::new_with_options(bytes, options)?;
    let mut stream = stream;
    let mut out = Vec::new();
    let mut header_len: BTreeMap<u16, usize> = BTreeMap::new();
    let mut unreadable = 0usize;
    loop {
        let next = stream.next();
        let Some(item) = next else { break };
        let msg = match item {
            Ok(m) => m,
            // A recording cut short (crash, SIGKILL): keep what came before.
            Err(e) => {
                tracing::warn!("recording ends early: {e}");
                break;
            }
        };
        let Some(ch) = stream.get_channel(msg.header.channel_id) else {
            continue;
        };
        let log = msg.header.log_time;
        if ch.topic == "/frames" {
            let n = *header_len
                .entry(msg.header.channel_id)
                .or_insert_with(|| recorded_frame_header_len(ch.schema.as_deref().map(|s| &s.data[..])));
            if let Some(h) = zero_extended::<FrameHeader>(&msg.data, n) {
                let pixels = match msg.data {
                    std::borrow::Cow::Borrowed(b) => std::borrow::Cow::Borrowed(&b[n..]),
                    std::borrow::Cow::Owned(v) => std::borrow::Cow::Owned(v[n..].to_vec()),
                };
                out.push((log, Replayed::Frame(h, pixels)));
            } else {
                unreadable += 1;
            }
            continue;
        }
        let data: &[u8] = &msg.data;
        match ch.topic.as_str() {
            "/tilt" => match TiltSample::from_bytes(data) {
                Some(t) => out.push((log, Replayed::Tilt(t))),
                None => unreadable += 1,
            },
            "/station" => {
                let known = data.len() == STATION_OBSERVATION_V1_LEN
                    || data.len() == std::mem::size_of::<StationObservation>();
                match zero_extended::<StationObservation>(data, data.len()).filter(|_| known) {
                    Some(s) => out.push((log, Replayed::Station(s))),
                    None => unreadable += 1,
                }
            }
            _ => {}
        }
    }
    if unreadable > 0 {
        tracing::warn!("{unreadable} recorded messages of an unknown size were left out");
    }
    Ok(out)
}

struct Player<'a> {
    rt: &'a Runtime,
    items: Vec<(u64, Replayed<'a>)>,
    next: usize,
    lap: u64,
    lap_span_ns: u64,
    /// Per topic (frames, tilt, station): sequences per lap, so laps continue without gaps.
    seq_span: [u64; 3],
    start_wall_ns: u64,
    first_log: u64,
    speed: f64,
    looping: bool,
    frames_left: u64,
    frames: tspose_node::FramePublisher,
    tilts: tspose_node::Publisher<TiltSample>,
    stations: tspose_node::Publisher<StationObservation>,
    published_frames: u64,
    /// Frame sequence numbers missing from the recording itself (the live camera's losses).
    recorded_frame_gaps: tspose_node::ports::GapCounter,
}

impl Player<'_> {
    fn due_ns(&self) -> u64 {
        if self.speed <= 0.0 {
            return 0;
        }
        let log = self.items[self.next].0.saturating_sub(self.first_log) + self.lap * self.lap_span_ns;
        self.start_wall_ns + (log as f64 / self.speed) as u64
    }

    fn publish_one(&mut self) {
        let dt = self.lap * self.lap_span_ns;
        let ds = |i: usize| self.lap * self.seq_span[i];
        let counters = self.rt.counters();
        let now = monotonic_ns();
        let fresh = |trail: &mut tspose_ipc_types::StageTrail| {
            *trail = Default::default();
            trail.stamp(stage::ACQUIRED, now);
        };
        match &self.items[self.next].1 {
            Replayed::Frame(h, px) => {
                let mut h = *h;
                h.sequence += ds(0);
                h.exposure_mid_time_ns += dt;
                let r = self.frames.publish(counters, px.len(), |header, pixels| {
                    *header = h;
                    let copy_started_ns = monotonic_ns();
                    if pixels.write_from(px).is_none() {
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
                self.recorded_frame_gaps.count(h.sequence);
                self.frames_left = self.frames_left.saturating_sub(1);
            }
            Replayed::Tilt(t) => {
                let mut t = *t;
                t.sequence += ds(1);
                t.time_ns += dt;
                fresh(&mut t.trail);
                if let Err(e) = self.tilts.publish(counters, stage::SOURCE_PUBLISHED, t) {
                    tracing::warn!("tilt {}: {e}", t.sequence);
                }
            }
            Replayed::Station(s) => {
                let mut s = *s;
                s.sequence += ds(2);
                s.time_ns += dt;
                fresh(&mut s.trail);
                if let Err(e) = self.stations.publish(counters, stage::SOURCE_PUBLISHED, s) {
                    tracing::warn!("station {}: {e}", s.sequence);
                }
            }
        }
        self.next += 1;
        if self.next == self.items.len() && self.looping {
            self.next = 0;
            self.lap += 1;
        }
    }
}

impl EventHandler for Player<'_> {
    fn next_deadline_ns(&mut self) -> Option<u64> {
        (self.next < self.items.len() && self.frames_left > 0).then(|| self.due_ns())
    }
    fn on_deadline(&mut self, now_ns: u64) -> Flow {
        while self.next < self.items.len() && self.frames_left > 0 && self.due_ns() <= now_ns {
            self.publish_one();
        }
        if self.next >= self.items.len() || self.frames_left == 0 {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }
}

pub fn replay(args: &ReplayArgs) -> Result<()> {
    crate::launchfile::check_instance(&args.instance)?;
    if !args.cpus.is_empty() {
        tspose_node::affinity::pin_to(&args.cpus).context("--cpus")?;
    }
    anyhow::ensure!(args.speed >= 0.0 && args.speed.is_finite(), "--speed must be ≥ 0");
    let file =
        std::fs::File::open(&args.file).with_context(|| format!("cannot open {}", args.file.display()))?;
    // SAFETY: the recording is only read; a file truncated while mapped would fault, which a
    // replay of a finished recording does not meet.
    // Populated: the page tables are set up front, so that a frame's copy at its due time does
    // not fault in its pages one by one.
    let map = unsafe { memmap2::MmapOptions::new().populate().map(&file) }
        .with_context(|| format!("cannot map {}", args.file.display()))?;
    let mut items = read_acquisition(&map).with_context(|| format!("reading {}", args.file.display()))?;
    pace_items(&mut items, args.pace);
    if items.is_empty() {
        bail!("{}: no frames, tilt or station messages", args.file.display());
    }
    let max_frame = items
        .iter()
        .filter_map(|(_, r)| {
            if let Replayed::Frame(_, px) = r {
                Some(px.len())
            } else {
                None
            }
        })
        .max()
        .unwrap_or(1);
    let first_log = items.iter().map(|i| i.0).min().unwrap_or(0);
    let last_log = items.iter().map(|i| i.0).max().unwrap_or(0);
    let mut ranges = [(u64::MAX, 0u64); 3];
    for (_, r) in &items {
        let (i, seq) = match r {
            Replayed::Frame(h, _) => (0, h.sequence),
            Replayed::Tilt(t) => (1, t.sequence),
            Replayed::Station(s) => (2, s.sequence),
        };
        ranges[i] = (ranges[i].0.min(seq), ranges[i].1.max(seq));
    }
    let seq_span = ranges.map(|(lo, hi)| if hi >= lo { hi - lo + 1 } else { 0 });
    // Times advance by the recording's span plus one frame period per lap.
    let frame_times: Vec<u64> = items
        .iter()
        .filter_map(|(_, r)| {
            if let Replayed::Frame(h, _) = r {
                Some(h.exposure_mid_time_ns)
            } else {
                None
            }
        })
        .collect();
    let period = if frame_times.len() > 1 {
        (frame_times[frame_times.len() - 1] - frame_times[0]) / (frame_times.len() as u64 - 1)
    } else {
        10_000_000
    };
    let sensor_span = items.iter().map(|(_, r)| sensor_time(r)).max().unwrap_or(0)
        - items.iter().map(|(_, r)| sensor_time(r)).min().unwrap_or(0);
    let topics = TopicsConfig {
        safe_overflow: !args.lossless,
        ..TopicsConfig::default()
    };
    let rt = Runtime::new(&args.instance, &format!("replay-{}", std::process::id()), topics)?;
    let frames = rt.frame_publisher(max_frame)?;
    let tilts = rt.publisher::<TiltSample>(topic::TILT)?;
    let stations = rt.publisher::<StationObservation>(topic::STATION)?;
    let mut player = Player {
        rt: &rt,
        lap_span_ns: (last_log - first_log).max(sensor_span) + period,
        items,
        next: 0,
        lap: 0,
        seq_span,
        start_wall_ns: monotonic_ns(),
        first_log,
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
    };
    let t0 = std::time::Instant::now();
    rt.run(&[], &mut player)?;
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
        });
        std::fs::write(path, j.to_string()).with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

fn sensor_time(r: &Replayed<'_>) -> u64 {
    match r {
        Replayed::Frame(h, _) => h.exposure_mid_time_ns,
        Replayed::Tilt(t) => t.time_ns,
        Replayed::Station(s) => s.time_ns,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        copy_window(&h, &px, &w, &mut out);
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
