//! The foxglove service: a live view of the pipeline in Foxglove over its WebSocket protocol
//! (`ws://ADDRESS:PORT`, loopback by default).
//!
//! It subscribes to poses, spots, tilts, station observations and camera frames through the
//! node runtime and logs each onto a Foxglove channel. The WebSocket server ([`live`]) runs on
//! its own small tokio runtime (one worker thread); logging only queues a message for each
//! subscribed client, so the event loop never blocks on the network, and nothing is encoded
//! for a channel no client subscribed to.
//!
//! Who may connect (see [`live`]): clients sending no `Origin` (not a web page: tools,
//! scripts), and browsers at an origin in `allowed_origins` (default: the Foxglove web app,
//! `https://app.foxglove.dev`, and `file://`, the origin Chromium-based desktop apps such as
//! Foxglove's Electron app send for pages loaded from files); any other origin gets 403.
//! `null` (sent by sandboxed frames of any site) is not allowed unless listed. At most
//! `max_clients` clients (503 beyond); each client's backlog holds at most
//! `client_backlog_bytes`, its oldest message data dropped (counted) when it is slow.
//!
//! | channel | schema (encoding) |
//! | --- | --- |
//! | `/tspose/pose` | `foxglove.PoseInFrame` (protobuf), the sensor in `station_enu` |
//! | `/tf` | `foxglove.FrameTransform` (protobuf), `station_enu` → `sensor` |
//! | `/tspose/image` | `foxglove.RawImage` (protobuf, `mono8`), down-scaled, spot marked |
//! | `/tspose/station` | `tspose.Station` (json) |
//! | `/tspose/tilt` | `tspose.Tilt` (json) |
//! | `/tspose/spot` | `tspose.Spot` (json) |
//! | `/tspose/latency` | `tspose.Latency` (json), µs from acquisition to each stage |
//! | `/tspose/sigma` | `tspose.Sigma` (json), the pose's standard uncertainties |
//!
//! Positions and orientations are converted from frame T (x north, y east, z up; left-handed)
//! to ENU with [`tspose_model::enu::pose_t_to_enu`], the conversion the recorder's
//! `/pose_enu` channel uses.

use foxglove::messages::{FrameTransform, PoseInFrame, Quaternion, RawImage, Timestamp, Vector3};
use foxglove::{Channel, Context, PartialMetadata, RawChannel, Schema};
use serde::Deserialize;
use serde_json::json;
use std::net::IpAddr;
use std::sync::Arc;
use tspose_ipc_types::{
    FrameHeader, Pose, SpotCentroid, StationObservation, TiltSample, pixel_format, pose_flags, spot_flags,
    stage, topic,
};
use tspose_node::{
    Counters, EventHandler, Flow, FrameSubscriber, NodeError, Runtime, ServiceContext, Subscriber,
    monotonic_ns,
};
use tspose_time::WallClock;

pub mod live;

/// The service's config (`[[service]] kind = "foxglove"`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FoxgloveConfig {
    /// The address the WebSocket server binds (loopback unless configured otherwise).
    #[serde(default = "default_address")]
    pub address: String,
    #[serde(default = "default_port")]
    pub port: u16,
    /// At most this many images a second on `/tspose/image`.
    #[serde(default = "default_image_hz")]
    pub image_hz: f64,
    /// The image is down-scaled by this factor (block mean of `image_scale²` pixels).
    #[serde(default = "default_image_scale")]
    pub image_scale: u32,
    /// Browser origins allowed to connect (`scheme://host[:port]`, or `null`); clients
    /// sending no `Origin` (not a web page) always may.
    #[serde(default = "default_allowed_origins")]
    pub allowed_origins: Vec<String>,
    /// At most this many clients at once.
    #[serde(default = "default_max_clients")]
    pub max_clients: usize,
    /// Each client's backlog of unsent messages, at most (its oldest data dropped beyond).
    #[serde(default = "default_client_backlog_bytes")]
    pub client_backlog_bytes: usize,
}

fn default_address() -> String {
    "127.0.0.1".into()
}
fn default_port() -> u16 {
    8765
}
fn default_image_hz() -> f64 {
    2.0
}
fn default_image_scale() -> u32 {
    4
}
fn default_allowed_origins() -> Vec<String> {
    vec!["https://app.foxglove.dev".into(), "file://".into()]
}
/// An operator's viewer or two, and a tool.
fn default_max_clients() -> usize {
    4
}
/// 8 MiB: six full 1280×1024 images (`image_scale = 1`, 1.3 MB each, 3 s at 2 Hz); at the
/// default `image_scale = 4` (80 kB images) about 30 s of every channel.
fn default_client_backlog_bytes() -> usize {
    8 << 20
}
/// Room for the server info, the channels' advertisement (schemas) and a few messages.
const MIN_CLIENT_BACKLOG_BYTES: usize = 256 << 10;
const MAX_CLIENT_BACKLOG_BYTES: usize = 1 << 30;

impl Default for FoxgloveConfig {
    fn default() -> Self {
        Self {
            address: default_address(),
            port: default_port(),
            image_hz: default_image_hz(),
            image_scale: default_image_scale(),
            allowed_origins: default_allowed_origins(),
            max_clients: default_max_clients(),
            client_backlog_bytes: default_client_backlog_bytes(),
        }
    }
}

impl FoxgloveConfig {
    pub fn validate(&self) -> Result<(), String> {
        self.address
            .parse::<IpAddr>()
            .map_err(|e| format!("address `{}`: {e}", self.address))?;
        if !(self.image_hz > 0.0) || !self.image_hz.is_finite() {
            return Err(format!("image_hz must be positive, not {}", self.image_hz));
        }
        if !(1..=64).contains(&self.image_scale) {
            return Err(format!("image_scale must be 1 to 64, not {}", self.image_scale));
        }
        self.allowed_origins
            .iter()
            .try_for_each(|o| live::check_origin(o))?;
        if self.max_clients == 0 {
            return Err("max_clients must be at least 1".into());
        }
        if !(MIN_CLIENT_BACKLOG_BYTES..=MAX_CLIENT_BACKLOG_BYTES).contains(&self.client_backlog_bytes) {
            return Err(format!(
                "client_backlog_bytes must be {MIN_CLIENT_BACKLOG_BYTES} to {MAX_CLIENT_BACKLOG_BYTES}, not {}",
                self.client_backlog_bytes
            ));
        }
        Ok(())
    }

    /// Who may connect and how much is held for each client.
    pub fn policy(&self) -> live::Policy {
        live::Policy {
            allowed_origins: self.allowed_origins.clone(),
            max_clients: self.max_clients,
            client_backlog_bytes: self.client_backlog_bytes,
        }
    }
}

/// The topics the service subscribes.
pub const SUBSCRIBES: [&str; 5] = [
    topic::POSE,
    topic::SPOT,
    topic::TILT,
    topic::STATION,
    topic::FRAMES,
];

#[derive(Debug, thiserror::Error)]
pub enum FoxgloveError {
    #[error(transparent)]
    Node(#[from] NodeError),
    #[error("config: {0}")]
    Config(String),
    #[error("foxglove server on {address}:{port}: {source}")]
    Server {
        address: String,
        port: u16,
        #[source]
        source: std::io::Error,
    },
    #[error("foxglove channel {topic}: {source}")]
    Channel {
        topic: String,
        #[source]
        source: foxglove::FoxgloveError,
    },
}

/// The server, its runtime and its channels.
pub struct View {
    // Dropped in this order: the server stops before its runtime goes.
    server: Option<live::Server>,
    runtime: Option<tokio::runtime::Runtime>,
    // The server and the channels hold it weakly: it lives as long as the view.
    _context: Arc<Context>,
    pose: Channel<PoseInFrame>,
    tf: Channel<FrameTransform>,
    image: Channel<RawImage>,
    station: Arc<RawChannel>,
    tilt: Arc<RawChannel>,
    spot: Arc<RawChannel>,
    latency: Arc<RawChannel>,
    sigma: Arc<RawChannel>,
}

const STATION_SCHEMA: &str = r#"{"title":"tspose.Station","type":"object","properties":{"sequence":{"type":"integer"},"time_ns":{"type":"integer"},"hz_rad":{"type":"number"},"zenith_rad":{"type":"number"},"slope_distance_m":{"type":"number"},"flags":{"type":"integer"},"return_code":{"type":"integer"}}}"#;
const TILT_SCHEMA: &str = r#"{"title":"tspose.Tilt","type":"object","properties":{"sequence":{"type":"integer"},"time_ns":{"type":"integer"},"eta_rad":{"type":"number"},"theta_rad":{"type":"number"},"temperature_c":{"type":["number","null"]},"flags":{"type":"integer"}}}"#;
const SPOT_SCHEMA: &str = r#"{"title":"tspose.Spot","type":"object","properties":{"sequence":{"type":"integer"},"frame_sequence":{"type":"integer"},"time_ns":{"type":"integer"},"u_px":{"type":"number"},"v_px":{"type":"number"},"intensity_dn":{"type":"number"},"background_dn":{"type":"number"},"peak_dn":{"type":"integer"},"area_px":{"type":"integer"},"components":{"type":"integer"},"flags":{"type":"integer"}}}"#;
const SIGMA_SCHEMA: &str = r#"{"title":"tspose.Sigma","type":"object","properties":{"sequence":{"type":"integer"},"x_m":{"type":"number"},"y_m":{"type":"number"},"z_m":{"type":"number"},"roll_rad":{"type":"number"},"pitch_rad":{"type":"number"},"yaw_rad":{"type":"number"},"flags":{"type":"integer"}}}"#;

fn latency_schema() -> String {
    let mut props: Vec<String> = stage::NAMES[1..]
        .iter()
        .map(|n| format!(r#""{n}_us":{{"type":["number","null"]}}"#))
        .collect();
    props.push(r#""sequence":{"type":"integer"}"#.into());
    props.push(r#""end_to_end_us":{"type":["number","null"]}"#.into());
    props.push(r#""view_us":{"type":["number","null"]}"#.into());
    format!(
        r#"{{"title":"tspose.Latency","type":"object","properties":{{{}}}}}"#,
        props.join(",")
    )
}

fn json_channel(
    ctx: &Arc<Context>,
    topic: &str,
    name: &str,
    schema: String,
) -> Result<Arc<RawChannel>, FoxgloveError> {
    ctx.channel_builder(topic)
        .message_encoding("json")
        .schema(Schema::new(name, "jsonschema", schema.into_bytes()))
        .build_raw()
        .map_err(|source| FoxgloveError::Channel {
            topic: topic.into(),
            source,
        })
}

impl View {
    /// Starts the server on `config.address:config.port` (port 0: any free one).
    pub fn start(config: &FoxgloveConfig) -> Result<Self, FoxgloveError> {
        let err = |source: std::io::Error| FoxgloveError::Server {
            address: config.address.clone(),
            port: config.port,
            source,
        };
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("foxglove-ws")
            .enable_all()
            .build()
            .map_err(err)?;
        let ctx = Context::new();
        let server = live::Server::start(
            &ctx,
            runtime.handle(),
            &config.address,
            config.port,
            config.policy(),
        )
        .map_err(err)?;
        let json = |topic: &str, name: &str, schema: String| json_channel(&ctx, topic, name, schema);
        Ok(Self {
            pose: ctx.channel_builder("/tspose/pose").build(),
            tf: ctx.channel_builder("/tf").build(),
            image: ctx.channel_builder("/tspose/image").build(),
            station: json("/tspose/station", "tspose.Station", STATION_SCHEMA.into())?,
            tilt: json("/tspose/tilt", "tspose.Tilt", TILT_SCHEMA.into())?,
            spot: json("/tspose/spot", "tspose.Spot", SPOT_SCHEMA.into())?,
            latency: json("/tspose/latency", "tspose.Latency", latency_schema())?,
            sigma: json("/tspose/sigma", "tspose.Sigma", SIGMA_SCHEMA.into())?,
            server: Some(server),
            runtime: Some(runtime),
            _context: ctx,
        })
    }

    /// The port the server listens on.
    pub fn port(&self) -> u16 {
        self.server.as_ref().map_or(0, |s| s.local_addr().port())
    }

    /// The server's clients and backlogs.
    pub fn hub(&self) -> Option<&live::Hub> {
        self.server.as_ref().map(live::Server::hub)
    }

    fn log_json(channel: &RawChannel, value: serde_json::Value, log_time: u64) {
        if let Ok(bytes) = serde_json::to_vec(&value) {
            channel.log_with_meta(
                &bytes,
                PartialMetadata {
                    log_time: Some(log_time),
                },
            );
        }
    }

    /// One pose: `/tspose/pose` and `/tf` when valid, `/tspose/latency` and `/tspose/sigma`.
    pub fn log_pose(&self, p: &Pose, clock: &WallClock) {
        let now = clock.now_wall_ns();
        if p.flags & pose_flags::VALID != 0 && (self.pose.has_sinks() || self.tf.has_sinks()) {
            let e = tspose_model::enu::pose_t_to_enu(p.position_m, p.roll_rad, p.pitch_rad, p.yaw_rad);
            let stamp = timestamp(clock.wall_ns(p.time_ns));
            let position = Vector3 {
                x: e.position_m[0],
                y: e.position_m[1],
                z: e.position_m[2],
            };
            let [qx, qy, qz, qw] = e.quaternion_xyzw;
            let orientation = Quaternion {
                x: qx,
                y: qy,
                z: qz,
                w: qw,
            };
            if self.pose.has_sinks() {
                let msg = PoseInFrame {
                    timestamp: Some(stamp),
                    frame_id: "station_enu".into(),
                    pose: Some(foxglove::messages::Pose {
                        position: Some(position),
                        orientation: Some(orientation),
                    }),
                };
                self.pose.log_with_time(&msg, now);
            }
            if self.tf.has_sinks() {
                let msg = FrameTransform {
                    timestamp: Some(stamp),
                    parent_frame_id: "station_enu".into(),
                    child_frame_id: "sensor".into(),
                    translation: Some(position),
                    rotation: Some(orientation),
                };
                self.tf.log_with_time(&msg, now);
            }
        }
        if self.latency.has_sinks() {
            let us = |from: usize, to: usize| p.trail.span_ns(from, to).map(|ns| ns as f64 * 1e-3);
            let mut m = serde_json::Map::new();
            m.insert("sequence".into(), json!(p.sequence));
            for (i, name) in stage::NAMES.iter().enumerate().skip(1) {
                m.insert(format!("{name}_us"), json!(us(stage::ACQUIRED, i)));
            }
            m.insert(
                "end_to_end_us".into(),
                json!(us(stage::ACQUIRED, stage::POSE_PUBLISHED)),
            );
            let published = p.trail.stamps_ns[stage::POSE_PUBLISHED];
            let mono = monotonic_ns();
            let view = (published != 0 && mono >= published).then(|| (mono - published) as f64 * 1e-3);
            m.insert("view_us".into(), json!(view));
            Self::log_json(&self.latency, serde_json::Value::Object(m), now);
        }
        if self.sigma.has_sinks() {
            let s = p.sigma;
            let v = json!({"sequence": p.sequence, "x_m": s[0], "y_m": s[1], "z_m": s[2],
                "roll_rad": s[3], "pitch_rad": s[4], "yaw_rad": s[5], "flags": p.flags});
            Self::log_json(&self.sigma, v, now);
        }
    }

    pub fn log_station(&self, s: &StationObservation, clock: &WallClock) {
        if self.station.has_sinks() {
            let v = json!({"sequence": s.sequence, "time_ns": s.time_ns, "hz_rad": s.hz_rad,
                "zenith_rad": s.zenith_rad, "slope_distance_m": s.slope_distance_m,
                "flags": s.flags, "return_code": s.return_code});
            Self::log_json(&self.station, v, clock.now_wall_ns());
        }
    }

    pub fn log_tilt(&self, t: &TiltSample, clock: &WallClock) {
        if self.tilt.has_sinks() {
            let temperature = t.temperature_c.is_finite().then_some(t.temperature_c);
            let v = json!({"sequence": t.sequence, "time_ns": t.time_ns, "eta_rad": t.eta_rad,
                "theta_rad": t.theta_rad, "temperature_c": temperature, "flags": t.flags});
            Self::log_json(&self.tilt, v, clock.now_wall_ns());
        }
    }

    pub fn log_spot(&self, s: &SpotCentroid, clock: &WallClock) {
        if self.spot.has_sinks() {
            let v = json!({"sequence": s.sequence, "frame_sequence": s.frame_sequence,
                "time_ns": s.time_ns, "u_px": s.u_px, "v_px": s.v_px,
                "intensity_dn": s.intensity_dn, "background_dn": s.background_dn,
                "peak_dn": s.peak_dn, "area_px": s.area_px, "components": s.components,
                "flags": s.flags});
            Self::log_json(&self.spot, v, clock.now_wall_ns());
        }
    }

    /// Whether anyone looks at `/tspose/image`.
    pub fn wants_image(&self) -> bool {
        self.image.has_sinks()
    }

    pub fn log_image(&self, image: RawImage, clock: &WallClock) {
        self.image.log_with_time(&image, clock.now_wall_ns());
    }
}

impl Drop for View {
    fn drop(&mut self) {
        drop(self.server.take());
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_background();
        }
    }
}

fn timestamp(wall_ns: u64) -> Timestamp {
    Timestamp::new((wall_ns / 1_000_000_000) as u32, (wall_ns % 1_000_000_000) as u32)
}

/// A mono8 frame down-scaled by `scale` (block mean; partial blocks at the right and bottom
/// edges dropped) with a cross at the spot (full-sensor pixel coordinates), if any.
pub fn downscale(
    header: &FrameHeader,
    pixels: &[u8],
    scale: u32,
    spot_px: Option<(f64, f64)>,
) -> Option<RawImage> {
    if header.pixel_format != pixel_format::MONO8 || scale == 0 {
        return None;
    }
    let (w, h, stride, s) = (
        header.width_px as usize,
        header.height_px as usize,
        header.stride_bytes as usize,
        scale as usize,
    );
    let (ow, oh) = (w / s, h / s);
    if ow == 0 || oh == 0 || stride < w || pixels.len() < stride * (h - 1) + w {
        return None;
    }
    let mut out = vec![0u8; ow * oh];
    let n = (s * s) as u32;
    let mut sums = vec![0u32; ow];
    for oy in 0..oh {
        sums.iter_mut().for_each(|x| *x = 0);
        for row in pixels[oy * s * stride..].chunks(stride).take(s) {
            for (ox, sum) in sums.iter_mut().enumerate() {
                *sum += row[ox * s..ox * s + s].iter().map(|&p| p as u32).sum::<u32>();
            }
        }
        for (o, sum) in out[oy * ow..(oy + 1) * ow].iter_mut().zip(&sums) {
            *o = (sum / n) as u8;
        }
    }
    if let Some((u, v)) = spot_px {
        let cu = (u - header.offset_x_px as f64) / s as f64;
        let cv = (v - header.offset_y_px as f64) / s as f64;
        if cu.is_finite() && cv.is_finite() {
            let (cu, cv) = (cu.round() as i64, cv.round() as i64);
            for d in -6i64..=6 {
                for (x, y) in [(cu + d, cv), (cu, cv + d)] {
                    if (0..ow as i64).contains(&x) && (0..oh as i64).contains(&y) && d.abs() >= 2 {
                        out[y as usize * ow + x as usize] = 255;
                    }
                }
            }
        }
    }
    Some(RawImage {
        timestamp: None,
        frame_id: "camera".into(),
        width: ow as u32,
        height: oh as u32,
        encoding: "mono8".into(),
        step: ow as u32,
        data: out.into(),
    })
}

struct ViewLoop<'a> {
    rt: &'a Runtime,
    view: View,
    clock: WallClock,
    poses: &'a Subscriber<Pose>,
    spots: &'a Subscriber<SpotCentroid>,
    tilts: &'a Subscriber<TiltSample>,
    stations: &'a Subscriber<StationObservation>,
    frames: &'a FrameSubscriber,
    scale: u32,
    image_period_ns: u64,
    next_image_ns: u64,
    last_spot: Option<(f64, f64)>,
    last_drain_ns: u64,
}

/// The loop wakes on poses only (and, without poses, every [`IDLE_DRAIN_NS`]): each wake-up
/// drains every topic. Waking on every frame, spot and tilt too would put four more context
/// switches per frame onto the pipeline's cores (measured: p50 +30 % on 2 cores).
const IDLE_DRAIN_NS: u64 = 100_000_000;

impl ViewLoop<'_> {
    fn drain_all(&mut self) {
        self.clock.refresh();
        // Spots before poses (the image's cross), frames last; the other topics' wake-ups are
        // consumed unseen, so that their listeners never fill.
        for t in [
            topic::SPOT,
            topic::TILT,
            topic::STATION,
            topic::FRAMES,
            topic::POSE,
        ] {
            let listener = match t {
                topic::SPOT => self.spots.listener(),
                topic::TILT => self.tilts.listener(),
                topic::STATION => self.stations.listener(),
                topic::FRAMES => self.frames.listener(),
                _ => self.poses.listener(),
            };
            if t != topic::POSE
                && let Err(e) = listener.try_wait(|_| {})
            {
                tracing::debug!("foxglove: {t} listener: {e:?}");
            }
            self.drain_topic(t);
        }
        self.last_drain_ns = monotonic_ns();
    }

    fn drain_topic(&mut self, input: &str) {
        let (view, clock) = (&self.view, &self.clock);
        let mut n = 0u64;
        let result = match input {
            topic::POSE => self.poses.drain(|p| {
                n += 1;
                view.log_pose(p, clock)
            }),
            topic::TILT => self.tilts.drain(|t| {
                n += 1;
                view.log_tilt(t, clock)
            }),
            topic::STATION => self.stations.drain(|s| {
                n += 1;
                view.log_station(s, clock)
            }),
            topic::SPOT => {
                let last = &mut self.last_spot;
                self.spots.drain(|s| {
                    n += 1;
                    if s.flags & spot_flags::VALID != 0 {
                        *last = Some((s.u_px, s.v_px));
                    }
                    view.log_spot(s, clock)
                })
            }
            topic::FRAMES => {
                let now = monotonic_ns();
                let due = view.wants_image() && now >= self.next_image_ns;
                let (scale, spot) = (self.scale, self.last_spot);
                let mut image = None;
                let r = self.frames.drain_latest(|h, px| {
                    n += 1;
                    if due {
                        image = downscale(h, px, scale, spot).map(|mut i| {
                            i.timestamp = Some(timestamp(clock.wall_ns(h.exposure_mid_time_ns)));
                            i
                        });
                    }
                });
                if let Some(i) = image {
                    view.log_image(i, clock);
                    self.next_image_ns = now + self.image_period_ns;
                }
                r.map(|(lost, _skipped)| lost)
            }
            _ => Ok(0),
        };
        let counters = self.rt.counters();
        Counters::add(&counters.processed, n);
        match result {
            Ok(lost) => Counters::add(&counters.lost_inputs, lost),
            Err(e) => {
                Counters::add(&counters.errors, 1);
                tracing::warn!("foxglove: {input}: {e}");
            }
        }
    }
}

impl EventHandler for ViewLoop<'_> {
    fn on_input(&mut self, _input: &str) -> Flow {
        self.drain_all();
        Flow::Continue
    }
    fn next_deadline_ns(&mut self) -> Option<u64> {
        Some(self.last_drain_ns + IDLE_DRAIN_NS)
    }
    fn on_deadline(&mut self, _now_ns: u64) -> Flow {
        self.drain_all();
        Flow::Continue
    }
}

/// The service: serves the live view until SIGINT/SIGTERM.
pub fn run(rt: &Runtime, _ctx: &ServiceContext, config: FoxgloveConfig) -> Result<(), FoxgloveError> {
    config.validate().map_err(FoxgloveError::Config)?;
    let poses = rt.subscriber::<Pose>(topic::POSE)?;
    let spots = rt.subscriber::<SpotCentroid>(topic::SPOT)?;
    let tilts = rt.subscriber::<TiltSample>(topic::TILT)?;
    let stations = rt.subscriber::<StationObservation>(topic::STATION)?;
    let frames = rt.frame_subscriber()?;
    let view = View::start(&config)?;
    tracing::info!("foxglove live view on ws://{}:{}", config.address, view.port());
    rt.signal_ready();
    let inputs = [poses.input()];
    let mut handler = ViewLoop {
        rt,
        view,
        clock: WallClock::new(),
        poses: &poses,
        spots: &spots,
        tilts: &tilts,
        stations: &stations,
        frames: &frames,
        scale: config.image_scale,
        image_period_ns: (1e9 / config.image_hz) as u64,
        next_image_ns: 0,
        last_spot: None,
        last_drain_ns: monotonic_ns(),
    };
    rt.run(&inputs, &mut handler)?;
    Ok(())
}

/// A Foxglove client for the tests.
#[cfg(test)]
mod live_test {
    use std::net::TcpStream;
    use tokio_tungstenite::tungstenite::{self, client::IntoClientRequest};
    pub use tokio_tungstenite::tungstenite::{Error, Message};

    pub type Ws = tungstenite::WebSocket<TcpStream>;

    pub fn client(port: u16) -> Ws {
        let stream = TcpStream::connect(("127.0.0.1", port)).unwrap();
        stream
            .set_read_timeout(Some(std::time::Duration::from_secs(30)))
            .unwrap();
        let mut request = format!("ws://127.0.0.1:{port}").into_client_request().unwrap();
        request
            .headers_mut()
            .insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().unwrap());
        tungstenite::client(request, stream).unwrap().0
    }

    /// Reads until the advertisement; the id of `topic`'s channel.
    pub fn channel_id(ws: &mut Ws, topic: &str) -> Option<u64> {
        loop {
            if let Message::Text(t) = ws.read().unwrap() {
                let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
                if v["op"] == "advertise" {
                    return v["channels"]
                        .as_array()?
                        .iter()
                        .find(|c| c["topic"] == topic)
                        .and_then(|c| c["id"].as_u64());
                }
            }
        }
    }

    pub fn subscribe(ws: &mut Ws, id: u32, channel: u64) {
        let sub = serde_json::json!({"op": "subscribe", "subscriptions": [{"id": id, "channelId": channel}]});
        ws.send(Message::text(sub.to_string())).unwrap();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_defaults_and_checks() {
        let c: FoxgloveConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(
            (c.address.as_str(), c.port, c.image_hz, c.image_scale),
            ("127.0.0.1", 8765, 2.0, 4)
        );
        c.validate().unwrap();
        let bad = FoxgloveConfig {
            address: "localhost:1".into(),
            ..c.clone()
        };
        assert!(bad.validate().is_err());
        assert!(
            FoxgloveConfig {
                image_scale: 0,
                ..c.clone()
            }
            .validate()
            .is_err()
        );
        assert!(
            FoxgloveConfig {
                image_hz: 0.0,
                ..c.clone()
            }
            .validate()
            .is_err()
        );
        assert_eq!(
            (
                c.allowed_origins.as_slice(),
                c.max_clients,
                c.client_backlog_bytes
            ),
            (
                &["https://app.foxglove.dev".to_string(), "file://".to_string()][..],
                4,
                8 << 20
            )
        );
        for bad in [
            FoxgloveConfig {
                allowed_origins: vec!["https://app.foxglove.dev/".into()],
                ..c.clone()
            },
            FoxgloveConfig {
                max_clients: 0,
                ..c.clone()
            },
            FoxgloveConfig {
                client_backlog_bytes: 1000,
                ..c.clone()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        assert!(serde_json::from_str::<FoxgloveConfig>(r#"{"prot": 1}"#).is_err());
    }

    /// The status code of a raw WebSocket handshake on `port` with `origin`, if any.
    fn handshake_status(port: u16, origin: Option<&str>) -> u16 {
        use std::io::{BufRead, BufReader, Write};
        let mut stream = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
        stream
            .set_read_timeout(Some(std::time::Duration::from_secs(30)))
            .unwrap();
        let origin = origin.map_or(String::new(), |o| format!("Origin: {o}\r\n"));
        write!(
            stream,
            "GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n\
             Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\
             Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n{origin}\r\n"
        )
        .unwrap();
        let mut status_line = String::new();
        BufReader::new(stream).read_line(&mut status_line).unwrap();
        status_line
            .split(' ')
            .nth(1)
            .and_then(|c| c.parse().ok())
            .unwrap_or_else(|| panic!("status line `{status_line}`"))
    }

    #[test]
    fn live_view_refuses_foreign_origins() {
        let view = View::start(&FoxgloveConfig {
            port: 0,
            ..FoxgloveConfig::default()
        })
        .unwrap();
        assert_eq!(
            handshake_status(view.port(), Some("http://evil.example.com")),
            403
        );
        assert_eq!(handshake_status(view.port(), None), 101);
        assert_eq!(
            handshake_status(view.port(), Some("https://app.foxglove.dev")),
            101
        );
    }

    type Ws = live_test::Ws;

    #[test]
    fn live_view_caps_its_clients() {
        let view = View::start(&FoxgloveConfig {
            port: 0,
            max_clients: 2,
            ..FoxgloveConfig::default()
        })
        .unwrap();
        let port = view.port();
        let first = live_test::client(port);
        let mut second = live_test::client(port);
        assert_eq!(handshake_status(port, None), 503);
        assert_eq!(handshake_status(port, Some("http://evil.example.com")), 403);
        // A slot comes back once the server has seen a client leave.
        drop(first);
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
        loop {
            match handshake_status(port, None) {
                101 => break,
                503 => assert!(std::time::Instant::now() < deadline, "the slot never came back"),
                other => panic!("status {other}"),
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        // The clients admitted are served.
        assert!(live_test::channel_id(&mut second, "/tspose/pose").is_some());
    }

    #[test]
    fn live_view_serves_subscribed_channels() {
        let view = View::start(&FoxgloveConfig {
            port: 0,
            ..FoxgloveConfig::default()
        })
        .unwrap();
        let mut ws = live_test::client(view.port());
        let channel = live_test::channel_id(&mut ws, "/tspose/station").unwrap();
        live_test::subscribe(&mut ws, 3, channel);
        let clock = WallClock::new();
        let station = StationObservation {
            sequence: 9,
            ..StationObservation::default()
        };
        // The subscription reaches the server asynchronously: log until a message arrives.
        ws.get_ref()
            .set_read_timeout(Some(std::time::Duration::from_millis(50)))
            .unwrap();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
        let payload = loop {
            assert!(std::time::Instant::now() < deadline, "no message data");
            view.log_station(&station, &clock);
            match ws.read() {
                Ok(live_test::Message::Binary(b)) => break b,
                Ok(_) => {}
                Err(live_test::Error::Io(e))
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) => {}
                Err(e) => panic!("{e}"),
            }
        };
        // Opcode 1, subscription id, log time, then the JSON.
        assert_eq!((payload[0], &payload[1..5]), (1, &3u32.to_le_bytes()[..]));
        let v: serde_json::Value = serde_json::from_slice(&payload[13..]).unwrap();
        assert_eq!(v["sequence"], 9);
    }

    /// A stopping live view closes its connections with a close frame: a client sees the
    /// server go away, not a connection reset (which `tspose bench`'s client took for an error).
    #[test]
    fn a_stopping_live_view_closes_its_clients_with_a_close_frame() {
        let view = View::start(&FoxgloveConfig {
            port: 0,
            ..FoxgloveConfig::default()
        })
        .unwrap();
        let mut ws = live_test::client(view.port());
        live_test::channel_id(&mut ws, "/tspose/station").unwrap();
        drop(view);
        ws.get_ref()
            .set_read_timeout(Some(std::time::Duration::from_secs(30)))
            .unwrap();
        let close = loop {
            match ws.read() {
                Ok(live_test::Message::Close(frame)) => break frame,
                Ok(_) => {}
                Err(e) => panic!("the connection ended without a close frame: {e}"),
            }
        };
        assert_eq!(
            close.map(|f| f.code),
            Some(tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode::Away)
        );
        // The client's answer completes the closing handshake.
        loop {
            match ws.read() {
                Ok(_) => {}
                Err(live_test::Error::ConnectionClosed) => break,
                Err(e) => panic!("after the close frame: {e}"),
            }
        }
    }

    #[test]
    fn stalled_client_backlog_stays_within_its_bytes() {
        let budget_bytes = 1 << 20;
        let view = View::start(&FoxgloveConfig {
            port: 0,
            client_backlog_bytes: budget_bytes,
            ..FoxgloveConfig::default()
        })
        .unwrap();
        let mut ws: Ws = live_test::client(view.port());
        let channel = live_test::channel_id(&mut ws, "/tspose/image").unwrap();
        live_test::subscribe(&mut ws, 1, channel);
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
        while !view.wants_image() {
            assert!(std::time::Instant::now() < deadline, "never subscribed");
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        // 150 MB to a client that reads nothing: far beyond the socket buffers (tens of MB).
        let image = RawImage {
            timestamp: None,
            frame_id: "camera".into(),
            width: 400,
            height: 250,
            encoding: "mono8".into(),
            step: 400,
            data: vec![7u8; 100_000].into(),
        };
        let clock = WallClock::new();
        for _ in 0..1500 {
            view.log_image(image.clone(), &clock);
        }
        let hub = view.hub().unwrap();
        assert_eq!(hub.client_count(), 1);
        assert!(hub.dropped_messages() > 0, "nothing dropped");
        assert!(
            hub.peak_queued_bytes() <= budget_bytes,
            "{} bytes queued",
            hub.peak_queued_bytes()
        );
        drop(ws);
    }

    #[test]
    fn downscale_averages_and_marks_the_spot() {
        let header = FrameHeader {
            width_px: 64,
            height_px: 32,
            stride_bytes: 64,
            pixel_format: pixel_format::MONO8,
            ..FrameHeader::default()
        };
        let pixels: Vec<u8> = (0..64 * 32)
            .map(|i| if (i % 64) % 2 == 0 { 10 } else { 20 })
            .collect();
        let img = downscale(&header, &pixels, 4, Some((32.0, 16.0))).unwrap();
        assert_eq!((img.width, img.height, img.step), (16, 8, 16));
        assert_eq!(img.data[0], 15);
        // The cross around (8, 4), its centre left open.
        assert_eq!(img.data[4 * 16 + 8 + 3], 255);
        assert_eq!(img.data[(4 + 2) * 16 + 8], 255);
        assert_eq!(img.data[4 * 16 + 8], 15);
    }
}
