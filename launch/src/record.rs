//! `tspose record` and `tspose replay`: MCAP recordings of an instance's topics, and their
//! replay into a pipeline's acquisition topics.
//!
//! Channels carry the raw little-endian `repr(C)` bytes of the ipc-types messages (message
//! encoding `tspose-repr-c`), each with a schema naming the type and describing its layout;
//! the frame channel's message is the `FrameHeader` bytes followed by the pixels. `log_time`
//! is the recorder's wall-clock receive time, `publish_time` the sensor time (host monotonic;
//! the monotonic times stay in the payload). A `/pose_enu` channel carries each valid pose as
//! `foxglove.PoseInFrame` JSON in a right-handed east-north-up frame, for viewing.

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
}

fn schema_text(name: &str) -> String {
    format!(
        "{name}: little-endian #[repr(C)] struct, layout in ipc-types/README.md of tspose \
         (type name `{name}`){}",
        if name == "tspose::FrameHeader" {
            "; message = 120 header bytes then width·height Mono8 pixels"
        } else {
            ""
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

struct Recorder<'a, W: Write + Seek> {
    writer: mcap::Writer<W>,
    channels: Channels,
    frames: Option<&'a tspose_node::FrameSubscriber>,
    spots: Option<&'a tspose_node::Subscriber<SpotCentroid>>,
    tilts: Option<&'a tspose_node::Subscriber<TiltSample>>,
    stations: Option<&'a tspose_node::Subscriber<StationObservation>>,
    poses: Option<&'a tspose_node::Subscriber<Pose>>,
    truths: Option<&'a tspose_node::Subscriber<Truth>>,
    counts: BTreeMap<&'static str, u64>,
    error: Option<anyhow::Error>,
    end_ns: Option<u64>,
    buf: Vec<u8>,
}

impl<W: Write + Seek> Recorder<'_, W> {
    fn write(&mut self, topic: &'static str, sequence: u64, sensor_ns: u64, data: &[u8]) {
        let Some(&channel_id) = self.channels.ids.get(topic) else {
            return;
        };
        let header = MessageHeader {
            channel_id,
            sequence: sequence as u32,
            log_time: clock::realtime_ns(),
            publish_time: sensor_ns,
        };
        if let Err(e) = self.writer.write_to_known_channel(&header, data) {
            self.error.get_or_insert(e.into());
        }
        *self.counts.entry(topic).or_default() += 1;
    }
}

impl<W: Write + Seek> EventHandler for Recorder<'_, W> {
    fn on_input(&mut self, input: &str) -> Flow {
        let Some(topic) = topic::ALL.iter().copied().find(|t| *t == input) else {
            return Flow::Continue;
        };
        let mut batch: Vec<(u64, u64, Vec<u8>)> = Vec::new();
        let r = match topic {
            topic::FRAMES => self.frames.map(|s| {
                let buf = &mut self.buf;
                s.drain(|h, px| {
                    buf.clear();
                    buf.extend_from_slice(h.as_bytes());
                    buf.extend_from_slice(px);
                    batch.push((h.sequence, h.exposure_mid_time_ns, std::mem::take(buf)));
                })
            }),
            topic::SPOT => self
                .spots
                .map(|s| s.drain(|m| batch.push((m.sequence, m.time_ns, m.as_bytes().to_vec())))),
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
                if let Some(id) = self.channels.pose_enu {
                    for (seq, t, json) in enu {
                        let header = MessageHeader {
                            channel_id: id,
                            sequence: seq as u32,
                            log_time: clock::realtime_ns(),
                            publish_time: t,
                        };
                        if let Err(e) = self.writer.write_to_known_channel(&header, json.as_bytes()) {
                            self.error.get_or_insert(e.into());
                        }
                    }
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
    let spots = topics
        .contains(&topic::SPOT)
        .then(|| rt.attach_subscriber::<SpotCentroid>(topic::SPOT))
        .transpose()?;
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
    let file = std::fs::File::create(&args.output)
        .with_context(|| format!("cannot create {}", args.output.display()))?;
    // Uncompressed: no chunks, every message is written through (bounded memory, a file cut
    // short stays readable up to its last whole record, replay maps the pixels in place).
    // Compressed: LZ4 chunks of ~4 MB (readable up to the last whole chunk).
    let options = mcap::WriteOptions::new()
        .use_chunks(args.compress)
        .compression(args.compress.then_some(mcap::Compression::Lz4))
        .chunk_size(Some(4 << 20))
        .profile("tspose")
        .library(concat!("tspose ", env!("CARGO_PKG_VERSION")));
    let mut writer = options.create(BufWriter::with_capacity(1 << 20, file))?;
    let channels = add_channels(&mut writer, &topics)?;
    let mut ls: Vec<tspose_node::Input<'_>> = Vec::new();
    ls.extend(frames.as_ref().map(|f| f.input()));
    ls.extend(spots.as_ref().map(|s| s.input()));
    ls.extend(tilts.as_ref().map(|s| s.input()));
    ls.extend(stations.as_ref().map(|s| s.input()));
    ls.extend(poses.as_ref().map(|s| s.input()));
    ls.extend(truths.as_ref().map(|s| s.input()));
    let mut rec = Recorder {
        writer,
        channels,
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
        args.output.display()
    );
    rt.run(&ls, &mut rec)?;
    let summary = rec.writer.finish()?;
    if let Some(e) = rec.error {
        return Err(e.context("recording"));
    }
    let lost = frames.as_ref().map_or(0, |f| f.lost());
    eprintln!(
        "recorded {:?} (frames lost: {lost}); {} messages",
        rec.counts,
        summary.stats.map_or(0, |s| s.message_count)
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
    /// Write `{"frames": …, "seconds": …, "frames_per_s": …}` here at the end.
    #[arg(long)]
    report_json: Option<PathBuf>,
}

/// One acquisition message of a recording (pixels borrowed from the mapped file when the
/// recording is uncompressed).
pub enum Replayed<'a> {
    Frame(FrameHeader, std::borrow::Cow<'a, [u8]>),
    Tilt(TiltSample),
    Station(StationObservation),
}

/// The acquisition messages of a recording, in file (receive) order, with their log times.
pub fn read_acquisition(bytes: &[u8]) -> Result<Vec<(u64, Replayed<'_>)>> {
    let options = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
    let stream = mcap::read::RawMessageStream::new_with_options(bytes, options)?;
    let mut stream = stream;
    let mut out = Vec::new();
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
            if msg.data.len() >= 120
                && let Some(h) = FrameHeader::from_bytes(&msg.data[..120])
            {
                let pixels = match msg.data {
                    std::borrow::Cow::Borrowed(b) => std::borrow::Cow::Borrowed(&b[120..]),
                    std::borrow::Cow::Owned(v) => std::borrow::Cow::Owned(v[120..].to_vec()),
                };
                out.push((log, Replayed::Frame(h, pixels)));
            }
            continue;
        }
        let data: &[u8] = &msg.data;
        match ch.topic.as_str() {
            "/tilt" => {
                if let Some(t) = TiltSample::from_bytes(data) {
                    out.push((log, Replayed::Tilt(t)));
                }
            }
            "/station" => {
                if let Some(s) = StationObservation::from_bytes(data) {
                    out.push((log, Replayed::Station(s)));
                }
            }
            _ => {}
        }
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
                    if pixels.write_from(px).is_none() {
                        return false;
                    }
                    // Complete in (shared) host memory now, as a camera frame would be.
                    header.trail = Default::default();
                    header.trail.stamp(stage::ACQUIRED, monotonic_ns());
                    true
                });
                if let Err(e) = r {
                    tracing::warn!("{e}");
                }
                self.published_frames += 1;
                self.frames_left = self.frames_left.saturating_sub(1);
            }
            Replayed::Tilt(t) => {
                let mut t = *t;
                t.sequence += ds(1);
                t.time_ns += dt;
                fresh(&mut t.trail);
                let _ = self.tilts.publish(counters, stage::SOURCE_PUBLISHED, t);
            }
            Replayed::Station(s) => {
                let mut s = *s;
                s.sequence += ds(2);
                s.time_ns += dt;
                fresh(&mut s.trail);
                let _ = self.stations.publish(counters, stage::SOURCE_PUBLISHED, s);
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
    anyhow::ensure!(args.speed >= 0.0 && args.speed.is_finite(), "--speed must be ≥ 0");
    let file =
        std::fs::File::open(&args.file).with_context(|| format!("cannot open {}", args.file.display()))?;
    // SAFETY: the recording is only read; a file truncated while mapped would fault, which a
    // replay of a finished recording does not meet.
    let map = unsafe { memmap2::Mmap::map(&file) }
        .with_context(|| format!("cannot map {}", args.file.display()))?;
    let items = read_acquisition(&map).with_context(|| format!("reading {}", args.file.display()))?;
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
    let (first_log, last_log) = (items[0].0, items[items.len() - 1].0);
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
    let n_frames = frame_times.len() as u64;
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
        frames_left: args
            .frames
            .unwrap_or(if args.r#loop { u64::MAX } else { n_frames }),
        frames,
        tilts,
        stations,
        published_frames: 0,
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
        let j = serde_json::json!({"frames": player.published_frames, "seconds": s, "frames_per_s": fps});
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
