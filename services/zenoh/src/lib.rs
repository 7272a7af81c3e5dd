//! The zenoh service: an instance's topics to and from other hosts over Zenoh.
//!
//! `direction = "publish"` subscribes to the instance's topics (pose by default) and puts
//! every sample on key `tspose/<instance>/<topic>`; `direction = "subscribe"` takes those keys
//! from a remote instance and republishes them into a local iceoryx2 instance, so local
//! subscribers (`PoseSubscriber`, the Python example, `tspose echo`) work unchanged.
//!
//! On the wire (see `ipc-types/README.md`, "Zenoh"):
//! - payload: exactly the `repr(C)` bytes of the `ipc-types` message, nothing prepended;
//! - encoding: `application/octet-stream;<type name>` (`tspose::Pose`, …);
//! - attachment: [`Attachment`], 24 bytes little-endian: the sample's time on the sender's
//!   wall clock, the sender's wall − monotonic offset, the layout version and the payload size.
//!
//! A reader refuses a sample whose type name, layout version or size differs from its own.
//! Monotonic times mean nothing on another host: the receiver re-expresses every host time of
//! a message (`time_ns`, the stage trail, receive times) in its own monotonic clock through
//! the two wall clocks, `t_local = t_sender + offset_sender − offset_local`. The accuracy is
//! the hosts' wall-clock agreement (NTP on a LAN: about a millisecond; PTP: microseconds) plus
//! ≈ 0.1 µs of offset measurement on each side; on one host the times come back unchanged
//! to within that 0.2 µs.

use iceoryx2::prelude::ZeroCopySend;
use serde::Deserialize;
use std::fmt::Debug;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;
use tspose_ipc_types::{
    POSE_LAYOUT_VERSION, Pose, ServiceStats, SpotCentroid, StageTrail, StationObservation, TiltSample, Wire,
    topic,
};
use tspose_node::source::{Backoff, Connect, DeviceError, DeviceSession, DeviceThread};
use tspose_node::{
    Counters, EventHandler, Flow, GapCounter, NodeError, Publisher, Runtime, Sequenced, ServiceContext,
    Subscriber,
};
use tspose_time::WallClock;
use zenoh::Wait;
use zenoh::bytes::{Encoding, ZBytes};
use zenoh::sample::{Sample, SampleKind};

/// Which way the bridge goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    /// This instance's topics out to Zenoh.
    Publish,
    /// A remote instance's keys into a local iceoryx2 instance.
    Subscribe,
}

/// Zenoh's session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    Peer,
    Client,
    Router,
}

impl Mode {
    fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

/// The service's config (`[[service]] kind = "zenoh"`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohConfig {
    pub direction: Direction,
    /// The topics bridged: `pose`, `spot`, `tilt`, `station`, `stats`.
    #[serde(default = "default_topics")]
    pub topics: Vec<String>,
    /// `subscribe`: the instance whose keys are taken (`tspose/<remote_instance>/<topic>`).
    #[serde(default)]
    pub remote_instance: Option<String>,
    /// `subscribe`: the iceoryx2 instance republished into (default: this run's instance).
    #[serde(default)]
    pub local_instance: Option<String>,
    #[serde(default = "default_mode")]
    pub mode: Mode,
    /// Zenoh endpoints to connect to, e.g. `tcp/10.0.0.2:7447`.
    #[serde(default)]
    pub connect: Vec<String>,
    /// Zenoh endpoints to listen on (default: loopback only, any free port).
    #[serde(default = "default_listen")]
    pub listen: Vec<String>,
    /// UDP multicast scouting (off by default: it reaches the whole network).
    #[serde(default)]
    pub multicast_scouting: bool,
    /// A Zenoh JSON5 config file read first (relative to the launch file).
    #[serde(default)]
    pub config_file: Option<String>,
    /// Zenoh settings passed through as they are, by their path in Zenoh's config
    /// (`"transport/link/tls/root_ca_certificate" = "ca.pem"`, or nested tables): TLS, access
    /// control, anything else. Applied last.
    #[serde(default)]
    pub session: toml::Table,
}

fn default_topics() -> Vec<String> {
    vec![topic::POSE.into()]
}
fn default_mode() -> Mode {
    Mode::Peer
}
fn default_listen() -> Vec<String> {
    vec!["tcp/127.0.0.1:0".into()]
}

/// The topics a bridge can carry.
pub const BRIDGEABLE: [&str; 5] = [
    topic::POSE,
    topic::SPOT,
    topic::TILT,
    topic::STATION,
    topic::STATS,
];

#[derive(Debug, thiserror::Error)]
pub enum ZenohError {
    #[error(transparent)]
    Node(#[from] NodeError),
    #[error("config: {0}")]
    Config(String),
    #[error("zenoh config `{key}`: {source}")]
    SessionConfig {
        key: String,
        #[source]
        source: zenoh::Error,
    },
    #[error("zenoh: {what}: {source}")]
    Zenoh {
        what: &'static str,
        #[source]
        source: zenoh::Error,
    },
}

impl ZenohConfig {
    /// Checks the config (and builds the Zenoh config once, so that a bad setting fails before
    /// any process starts).
    pub fn validate(&self, ctx: &ServiceContext) -> Result<(), ZenohError> {
        let bad = |m: String| Err(ZenohError::Config(m));
        if self.topics.is_empty() {
            return bad("topics is empty".into());
        }
        for (i, t) in self.topics.iter().enumerate() {
            if !BRIDGEABLE.contains(&t.as_str()) {
                return bad(format!(
                    "topic `{t}` cannot be bridged (known: {})",
                    BRIDGEABLE.join(", ")
                ));
            }
            if self.topics[..i].contains(t) {
                return bad(format!("topic `{t}` is listed twice"));
            }
        }
        match self.direction {
            Direction::Publish => {
                if self.remote_instance.is_some() || self.local_instance.is_some() {
                    return bad(
                        "remote_instance and local_instance are for direction = \"subscribe\"".into(),
                    );
                }
            }
            Direction::Subscribe => {
                let Some(remote) = &self.remote_instance else {
                    return bad("direction = \"subscribe\" needs remote_instance".into());
                };
                check_instance_name(remote).map_err(ZenohError::Config)?;
                if let Some(local) = &self.local_instance {
                    check_instance_name(local).map_err(ZenohError::Config)?;
                }
                if self.local_instance(ctx) == remote.as_str() {
                    return bad(format!(
                        "local instance `{remote}` is the remote one: the bridge would republish into the topics it reads"
                    ));
                }
            }
        }
        self.session_config(ctx).map(|_| ())
    }

    /// The iceoryx2 instance a `subscribe` bridge republishes into.
    pub fn local_instance<'a>(&'a self, ctx: &'a ServiceContext) -> &'a str {
        self.local_instance.as_deref().unwrap_or(&ctx.instance)
    }

    /// The Zenoh session config: the file, then mode, endpoints and scouting, then the
    /// pass-through settings.
    pub fn session_config(&self, ctx: &ServiceContext) -> Result<zenoh::Config, ZenohError> {
        let mut config = match &self.config_file {
            Some(f) => {
                let path = ctx.resolve(f);
                zenoh::Config::from_file(&path).map_err(|source| ZenohError::SessionConfig {
                    key: path.display().to_string(),
                    source,
                })?
            }
            None => zenoh::Config::default(),
        };
        // Unless the file says otherwise: Zenoh's own default would reassemble 1 GiB messages.
        let zenoh_default_max_message =
            config.get_json(MAX_MESSAGE_KEY).ok() == zenoh::Config::default().get_json(MAX_MESSAGE_KEY).ok();
        let mut set = |key: &str, value: serde_json::Value| {
            config
                .insert_json5(key, &value.to_string())
                .map_err(|source| ZenohError::SessionConfig {
                    key: key.into(),
                    source,
                })
        };
        set("mode", self.mode.as_str().into())?;
        set("connect/endpoints", self.connect.clone().into())?;
        set("listen/endpoints", self.listen.clone().into())?;
        set("scouting/multicast/enabled", self.multicast_scouting.into())?;
        if zenoh_default_max_message {
            set(MAX_MESSAGE_KEY, MAX_RECEIVED_MESSAGE_BYTES.into())?;
        }
        let mut leaves = Vec::new();
        flatten("", &toml::Value::Table(self.session.clone()), &mut leaves);
        for (key, value) in leaves {
            let json = serde_json::to_value(&value)
                .map_err(|e| ZenohError::Config(format!("session `{key}`: {e}")))?;
            set(&key, json)?;
        }
        Ok(config)
    }
}

/// The largest message Zenoh reassembles on receipt (per link): a bridged sample is under 1 KiB,
/// and Zenoh's own default (1 GiB) would let a remote make this host hold that much.
pub const MAX_RECEIVED_MESSAGE_BYTES: usize = 65_536;
const MAX_MESSAGE_KEY: &str = "transport/link/rx/max_message_size";

fn check_instance_name(name: &str) -> Result<(), String> {
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        return Err(format!("instance `{name}`: letters, digits, `-` and `_` only"));
    }
    Ok(())
}

/// The leaves of a TOML table with their `a/b/c` paths (arrays are leaves).
fn flatten(prefix: &str, value: &toml::Value, out: &mut Vec<(String, toml::Value)>) {
    match value {
        toml::Value::Table(t) => {
            for (k, v) in t {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}/{k}")
                };
                flatten(&key, v, out);
            }
        }
        leaf => out.push((prefix.to_string(), leaf.clone())),
    }
}

/// The Zenoh key of a topic of an instance.
pub fn key(instance: &str, topic: &str) -> String {
    format!("tspose/{instance}/{topic}")
}

/// The liveliness token a publishing bridge holds while it runs.
pub fn liveliness_key(instance: &str) -> String {
    format!("tspose/{instance}/@bridge")
}

/// The 24-byte attachment of every sample (little-endian).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attachment {
    /// The message's `time_ns` on the sender's wall clock (ns since the UNIX epoch).
    pub time_wall_ns: u64,
    /// The sender's wall − monotonic clock offset when it sent (ns).
    pub sender_wall_offset_ns: i64,
    pub layout_version: u32,
    pub payload_bytes: u32,
}

impl Attachment {
    pub const BYTES: usize = 24;

    pub fn to_bytes(&self) -> [u8; Self::BYTES] {
        let mut b = [0u8; Self::BYTES];
        b[0..8].copy_from_slice(&self.time_wall_ns.to_le_bytes());
        b[8..16].copy_from_slice(&self.sender_wall_offset_ns.to_le_bytes());
        b[16..20].copy_from_slice(&self.layout_version.to_le_bytes());
        b[20..24].copy_from_slice(&self.payload_bytes.to_le_bytes());
        b
    }

    pub fn from_bytes(b: &[u8]) -> Option<Self> {
        if b.len() != Self::BYTES {
            return None;
        }
        let u64_at = |i: usize| u64::from_le_bytes(b[i..i + 8].try_into().unwrap_or([0; 8]));
        let u32_at = |i: usize| u32::from_le_bytes(b[i..i + 4].try_into().unwrap_or([0; 4]));
        Some(Self {
            time_wall_ns: u64_at(0),
            sender_wall_offset_ns: u64_at(8) as i64,
            layout_version: u32_at(16),
            payload_bytes: u32_at(20),
        })
    }
}

/// A message type the bridge carries: its contract and its host times.
pub trait Bridged: Wire + ZeroCopySend + Sequenced + Debug + Copy + 'static {
    /// The `#[type_name]` of the type (the encoding's schema).
    const TYPE_NAME: &'static str;
    const LAYOUT_VERSION: u32;
    /// `application/octet-stream;<TYPE_NAME>`, made once.
    fn encoding() -> &'static Encoding;
    fn time_ns(&self) -> u64;
    /// Moves every host monotonic time of the message by `delta_ns` (zero stays zero: unset).
    fn shift_host_times(&mut self, delta_ns: i64);
}

fn shift(t: &mut u64, delta_ns: i64) {
    if *t != 0 {
        *t = t.saturating_add_signed(delta_ns);
    }
}

fn shift_trail(trail: &mut StageTrail, delta_ns: i64) {
    trail.stamps_ns.iter_mut().for_each(|t| shift(t, delta_ns));
}

/// `Bridged` for a type: its name, layout version and the host-time fields besides `time_ns`
/// and the trail (a device's own `device_time_ns` is not a host time: unchanged).
macro_rules! bridged {
    ($t:ty, $name:literal, $version:expr, [$($field:ident),*] $(, $trail:ident)?) => {
        impl Bridged for $t {
            const TYPE_NAME: &'static str = $name;
            const LAYOUT_VERSION: u32 = $version;
            fn encoding() -> &'static Encoding {
                static ENCODING: std::sync::LazyLock<Encoding> =
                    std::sync::LazyLock::new(|| Encoding::APPLICATION_OCTET_STREAM.with_schema($name));
                &ENCODING
            }
            fn time_ns(&self) -> u64 {
                self.time_ns
            }
            fn shift_host_times(&mut self, d: i64) {
                shift(&mut self.time_ns, d);
                $(shift(&mut self.$field, d);)*
                $(shift_trail(&mut self.$trail, d);)?
            }
        }
    };
}

bridged!(Pose, "tspose::Pose", POSE_LAYOUT_VERSION, [], trail);
bridged!(SpotCentroid, "tspose::SpotCentroid", 1, [], trail);
bridged!(TiltSample, "tspose::TiltSample", 1, [receive_time_ns], trail);
bridged!(
    StationObservation,
    "tspose::StationObservation",
    1,
    [receive_time_ns],
    trail
);
bridged!(ServiceStats, "tspose::ServiceStats", 1, []);

/// The encoding of a type: `application/octet-stream;<type name>`.
pub fn encoding_of<T: Bridged>() -> Encoding {
    T::encoding().clone()
}

/// Why a received sample was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refused {
    #[error("encoding `{found}`, expected `{expected}`")]
    Encoding { found: String, expected: String },
    #[error("no or malformed attachment")]
    Attachment,
    #[error("layout version {found}, this reader knows {expected}")]
    Layout { found: u32, expected: u32 },
    #[error("{found} payload bytes, expected {expected}")]
    Size { found: usize, expected: usize },
}

/// Encodes one message for the wire: payload bytes and attachment.
pub fn encode<T: Bridged>(msg: &T, clock: &WallClock) -> (Vec<u8>, [u8; Attachment::BYTES]) {
    let bytes = msg.as_bytes().to_vec();
    let attachment = Attachment {
        time_wall_ns: if msg.time_ns() == 0 {
            0
        } else {
            clock.wall_ns(msg.time_ns())
        },
        sender_wall_offset_ns: clock.offset_ns() as i64,
        layout_version: T::LAYOUT_VERSION,
        payload_bytes: bytes.len() as u32,
    };
    (bytes, attachment.to_bytes())
}

/// The checks of a received sample that read neither payload nor attachment: its encoding and
/// their sizes. Made on Zenoh's thread before a sample is queued (so the queue holds only
/// samples of a bridged type's size), and again by [`decode`].
pub fn check_shape<T: Bridged>(
    encoding: &Encoding,
    payload_bytes: usize,
    attachment_bytes: Option<usize>,
) -> Result<(), Refused> {
    // Compared with the type's own encoding, made once: no string per sample.
    if encoding != T::encoding() {
        return Err(Refused::Encoding {
            found: encoding.to_string(),
            expected: encoding_of::<T>().to_string(),
        });
    }
    if attachment_bytes != Some(Attachment::BYTES) {
        return Err(Refused::Attachment);
    }
    let size = std::mem::size_of::<T>();
    if payload_bytes != size {
        return Err(Refused::Size {
            found: payload_bytes,
            expected: size,
        });
    }
    Ok(())
}

/// [`check_shape`] of one bridged type.
type ShapeCheck = fn(&Encoding, usize, Option<usize>) -> Result<(), Refused>;

/// Decodes one received sample, its host times re-expressed in this host's monotonic clock.
pub fn decode<T: Bridged>(
    encoding: &Encoding,
    payload: &[u8],
    attachment: Option<&[u8]>,
    clock: &WallClock,
) -> Result<T, Refused> {
    check_shape::<T>(encoding, payload.len(), attachment.map(<[u8]>::len))?;
    let a = attachment
        .and_then(Attachment::from_bytes)
        .ok_or(Refused::Attachment)?;
    if a.layout_version != T::LAYOUT_VERSION {
        return Err(Refused::Layout {
            found: a.layout_version,
            expected: T::LAYOUT_VERSION,
        });
    }
    let size = std::mem::size_of::<T>();
    if a.payload_bytes as usize != size {
        return Err(Refused::Size {
            found: a.payload_bytes as usize,
            expected: size,
        });
    }
    let mut msg = T::from_bytes(payload).ok_or(Refused::Size {
        found: payload.len(),
        expected: size,
    })?;
    let delta =
        (a.sender_wall_offset_ns as i128 - clock.offset_ns()).clamp(i64::MIN as i128, i64::MAX as i128);
    msg.shift_host_times(delta as i64);
    Ok(msg)
}

fn zerr(what: &'static str) -> impl Fn(zenoh::Error) -> ZenohError {
    move |source| ZenohError::Zenoh { what, source }
}

/// The service: publishes or subscribes until SIGINT/SIGTERM.
pub fn run(rt: &Runtime, ctx: &ServiceContext, config: ZenohConfig) -> Result<(), ZenohError> {
    config.validate(ctx)?;
    match config.direction {
        Direction::Publish => run_publish(rt, ctx, &config),
        Direction::Subscribe => run_subscribe(rt, ctx, &config),
    }
}

// ---------------------------------------------------------------------------------------------
// publish

/// One bridged topic of the publishing side.
enum Outbound<'s> {
    Pose(Subscriber<Pose>, zenoh::pubsub::Publisher<'s>),
    Spot(Subscriber<SpotCentroid>, zenoh::pubsub::Publisher<'s>),
    Tilt(Subscriber<TiltSample>, zenoh::pubsub::Publisher<'s>),
    Station(Subscriber<StationObservation>, zenoh::pubsub::Publisher<'s>),
    Stats(Subscriber<ServiceStats>, zenoh::pubsub::Publisher<'s>),
}

fn outbound<'s>(rt: &Runtime, session: &'s zenoh::Session, t: &str) -> Result<Outbound<'s>, ZenohError> {
    fn publisher<'s, T: Bridged>(
        rt: &Runtime,
        session: &'s zenoh::Session,
        t: &str,
    ) -> Result<zenoh::pubsub::Publisher<'s>, ZenohError> {
        session
            .declare_publisher(key(rt.instance(), t))
            .encoding(encoding_of::<T>())
            // Each sample on its own at once (no batching): tens to hundreds a second.
            .express(true)
            .wait()
            .map_err(zerr("declare publisher"))
    }
    Ok(match t {
        topic::POSE => Outbound::Pose(rt.subscriber(t)?, publisher::<Pose>(rt, session, t)?),
        topic::SPOT => Outbound::Spot(rt.subscriber(t)?, publisher::<SpotCentroid>(rt, session, t)?),
        topic::TILT => Outbound::Tilt(rt.subscriber(t)?, publisher::<TiltSample>(rt, session, t)?),
        topic::STATION => Outbound::Station(
            rt.subscriber(t)?,
            publisher::<StationObservation>(rt, session, t)?,
        ),
        _ => Outbound::Stats(
            rt.attach_subscriber(t)?,
            publisher::<ServiceStats>(rt, session, t)?,
        ),
    })
}

impl Outbound<'_> {
    fn input(&self) -> tspose_node::Input<'_> {
        match self {
            Outbound::Pose(s, _) => s.input(),
            Outbound::Spot(s, _) => s.input(),
            Outbound::Tilt(s, _) => s.input(),
            Outbound::Station(s, _) => s.input(),
            Outbound::Stats(s, _) => s.input(),
        }
    }

    fn topic(&self) -> &str {
        match self {
            Outbound::Pose(s, _) => s.topic(),
            Outbound::Spot(s, _) => s.topic(),
            Outbound::Tilt(s, _) => s.topic(),
            Outbound::Station(s, _) => s.topic(),
            Outbound::Stats(s, _) => s.topic(),
        }
    }

    /// Puts every queued message; (sent, lost before them, put errors).
    fn forward(&self, clock: &WallClock) -> Result<(u64, u64, u64), NodeError> {
        fn go<T: Bridged>(
            s: &Subscriber<T>,
            p: &zenoh::pubsub::Publisher<'_>,
            clock: &WallClock,
        ) -> Result<(u64, u64, u64), NodeError> {
            let (mut sent, mut failed) = (0, 0);
            let lost = s.drain(|m| {
                let (bytes, attachment) = encode(m, clock);
                match p.put(bytes).attachment(ZBytes::from(attachment)).wait() {
                    Ok(()) => sent += 1,
                    Err(e) => {
                        failed += 1;
                        tracing::warn!("zenoh put on {}: {e}", p.key_expr());
                    }
                }
            })?;
            Ok((sent, lost, failed))
        }
        match self {
            Outbound::Pose(s, p) => go(s, p, clock),
            Outbound::Spot(s, p) => go(s, p, clock),
            Outbound::Tilt(s, p) => go(s, p, clock),
            Outbound::Station(s, p) => go(s, p, clock),
            Outbound::Stats(s, p) => go(s, p, clock),
        }
    }
}

struct PublishLoop<'a> {
    rt: &'a Runtime,
    outbound: &'a [Outbound<'a>],
    clock: WallClock,
}

impl EventHandler for PublishLoop<'_> {
    fn on_input(&mut self, input: &str) -> Flow {
        self.clock.refresh();
        let c = self.rt.counters();
        for o in self.outbound.iter().filter(|o| o.topic() == input) {
            match o.forward(&self.clock) {
                Ok((sent, lost, failed)) => {
                    Counters::add(&c.processed, sent + failed);
                    Counters::add(&c.published, sent);
                    Counters::add(&c.lost_inputs, lost);
                    Counters::add(&c.errors, failed);
                }
                Err(e) => {
                    Counters::add(&c.errors, 1);
                    tracing::warn!("zenoh: {input}: {e}");
                }
            }
        }
        Flow::Continue
    }
}

fn open_session(
    rt: &Runtime,
    ctx: &ServiceContext,
    config: &ZenohConfig,
) -> Result<zenoh::Session, ZenohError> {
    let session = zenoh::open(config.session_config(ctx)?)
        .wait()
        .map_err(zerr("open session"))?;
    tracing::info!(
        zid = %session.zid(),
        mode = config.mode.as_str(),
        listen = ?config.listen,
        connect = ?config.connect,
        "{}: zenoh session open",
        rt.service()
    );
    Ok(session)
}

fn run_publish(rt: &Runtime, ctx: &ServiceContext, config: &ZenohConfig) -> Result<(), ZenohError> {
    let session = open_session(rt, ctx, config)?;
    let _token = session
        .liveliness()
        .declare_token(liveliness_key(rt.instance()))
        .wait()
        .map_err(zerr("declare liveliness token"))?;
    let outbound = config
        .topics
        .iter()
        .map(|t| outbound(rt, &session, t))
        .collect::<Result<Vec<_>, _>>()?;
    for t in &config.topics {
        tracing::info!("{}: {} → zenoh key {}", rt.service(), t, key(rt.instance(), t));
    }
    rt.signal_ready();
    let inputs: Vec<_> = outbound.iter().map(Outbound::input).collect();
    let mut handler = PublishLoop {
        rt,
        outbound: &outbound,
        clock: WallClock::new(),
    };
    rt.run(&inputs, &mut handler)?;
    drop(outbound);
    if let Err(e) = session.close().wait() {
        tracing::debug!("zenoh close: {e}");
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// subscribe

/// What the Zenoh thread hands the loop (by value through a bounded queue: no allocation per
/// sample; the rare `Peer` message is as large as a sample).
#[allow(clippy::large_enum_variant)]
enum Received {
    Sample {
        topic: usize,
        sample: Sample,
    },
    /// The remote bridge's liveliness token appeared (`true`) or went away.
    Peer(bool),
}

/// Counters the Zenoh callbacks keep (they run on Zenoh's threads).
#[derive(Debug, Default)]
struct Shared {
    /// Samples dropped because the hand-over queue was full.
    dropped: AtomicU64,
    /// Samples refused before the queue ([`check_shape`]: encoding or sizes).
    refused: AtomicU64,
}

/// How many refusals before the queue are logged (by Zenoh's threads); all are counted.
const REFUSALS_LOGGED: u64 = 10;

impl Shared {
    /// Queues `sample` for the loop if its shape is that of the topic's type; counts a
    /// refusal or a full queue.
    fn offer(
        &self,
        tx: &crossbeam::channel::Sender<Received>,
        topic: usize,
        check: ShapeCheck,
        sample: Sample,
    ) {
        let shape = check(
            sample.encoding(),
            sample.payload().len(),
            sample.attachment().map(ZBytes::len),
        );
        if let Err(e) = shape {
            if self.refused.fetch_add(1, Ordering::Relaxed) < REFUSALS_LOGGED {
                tracing::warn!("{}: refused: {e}", sample.key_expr());
            }
            return;
        }
        if tx.try_send(Received::Sample { topic, sample }).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// Opens the session and declares the subscribers; samples go through a bounded queue.
struct ZenohConnect {
    config: zenoh::Config,
    remote: String,
    /// Each topic with the shape check of its type.
    topics: Vec<(String, ShapeCheck)>,
    shared: Arc<Shared>,
}

struct ZenohSession {
    session: zenoh::Session,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    _liveliness: zenoh::pubsub::Subscriber<()>,
    rx: crossbeam::channel::Receiver<Received>,
}

const QUEUE: usize = 1024;

/// The gap counter of one remote topic: the hand-over queue is what can pile up at once;
/// restarts go to the runtime's counters.
fn remote_gaps(rt: &Runtime) -> GapCounter {
    GapCounter::new(QUEUE as u64).summing_restarts_into(rt.counters().sender_restarts.clone())
}

impl Connect<Received> for ZenohConnect {
    fn connect(&mut self) -> Result<Box<dyn DeviceSession<Received>>, DeviceError> {
        let session = zenoh::open(self.config.clone())
            .wait()
            .map_err(|e| DeviceError::new("zenoh open", BoxedError(e)))?;
        let (tx, rx) = crossbeam::channel::bounded(QUEUE);
        let mut subscribers = Vec::new();
        for (i, (t, check)) in self.topics.iter().enumerate() {
            let (tx, shared, check) = (tx.clone(), self.shared.clone(), *check);
            let s = session
                .declare_subscriber(key(&self.remote, t))
                .callback(move |sample| shared.offer(&tx, i, check, sample))
                .wait()
                .map_err(|e| DeviceError::new("zenoh subscriber", BoxedError(e)))?;
            subscribers.push(s);
        }
        let liveliness = session
            .liveliness()
            .declare_subscriber(liveliness_key(&self.remote))
            .history(true)
            .callback(move |sample| {
                let _ = tx.try_send(Received::Peer(sample.kind() == SampleKind::Put));
            })
            .wait()
            .map_err(|e| DeviceError::new("zenoh liveliness subscriber", BoxedError(e)))?;
        tracing::info!(zid = %session.zid(), "zenoh session open, taking tspose/{}/…", self.remote);
        Ok(Box::new(ZenohSession {
            session,
            _subscribers: subscribers,
            _liveliness: liveliness,
            rx,
        }))
    }
}

impl DeviceSession<Received> for ZenohSession {
    fn next_sample(&mut self) -> Result<Option<Received>, DeviceError> {
        match self.rx.recv_timeout(Duration::from_millis(200)) {
            Ok(r) => Ok(Some(r)),
            Err(crossbeam::channel::RecvTimeoutError::Timeout) => Ok(None),
            Err(e) => Err(DeviceError::new("zenoh queue", e)),
        }
    }
    fn errors(&self) -> u64 {
        0
    }
    fn end(&mut self) {
        if let Err(e) = self.session.close().wait() {
            tracing::debug!("zenoh close: {e}");
        }
    }
}

/// `zenoh::Error` (a boxed error) as an `Error` of its own for [`DeviceError`].
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
struct BoxedError(zenoh::Error);

/// One bridged topic of the subscribing side.
enum Inbound {
    Pose(Publisher<Pose>),
    Spot(Publisher<SpotCentroid>),
    Tilt(Publisher<TiltSample>),
    Station(Publisher<StationObservation>),
    Stats(Publisher<ServiceStats>),
}

impl Inbound {
    fn create(rt: &Runtime, t: &str) -> Result<Self, NodeError> {
        Ok(match t {
            topic::POSE => Inbound::Pose(rt.publisher(t)?),
            topic::SPOT => Inbound::Spot(rt.publisher(t)?),
            topic::TILT => Inbound::Tilt(rt.publisher(t)?),
            topic::STATION => Inbound::Station(rt.publisher(t)?),
            _ => Inbound::Stats(rt.publisher(t)?),
        })
    }

    /// The shape check of the topic's type.
    fn shape_check(&self) -> ShapeCheck {
        match self {
            Inbound::Pose(_) => check_shape::<Pose>,
            Inbound::Spot(_) => check_shape::<SpotCentroid>,
            Inbound::Tilt(_) => check_shape::<TiltSample>,
            Inbound::Station(_) => check_shape::<StationObservation>,
            Inbound::Stats(_) => check_shape::<ServiceStats>,
        }
    }

    /// Decodes and republishes one sample; its sequence number, for gap counting.
    fn republish(&self, sample: &Sample, clock: &WallClock) -> Result<u64, String> {
        fn go<T: Bridged>(p: &Publisher<T>, sample: &Sample, clock: &WallClock) -> Result<u64, String> {
            let payload = sample.payload().to_bytes();
            let attachment = sample.attachment().map(|a| a.to_bytes());
            let msg: T = decode(sample.encoding(), &payload, attachment.as_deref(), clock)
                .map_err(|e| format!("{}: refused: {e}", sample.key_expr()))?;
            p.send(msg).map_err(|e| format!("{}: {e}", sample.key_expr()))?;
            Ok(msg.sequence())
        }
        match self {
            Inbound::Pose(p) => go(p, sample, clock),
            Inbound::Spot(p) => go(p, sample, clock),
            Inbound::Tilt(p) => go(p, sample, clock),
            Inbound::Station(p) => go(p, sample, clock),
            Inbound::Stats(p) => go(p, sample, clock),
        }
    }
}

struct SubscribeLoop<'a> {
    rt: &'a Runtime,
    remote: &'a str,
    device: DeviceThread<Received>,
    inbound: Vec<Inbound>,
    /// Per topic; a restarted remote restarts its numbering (counted apart, not as losses).
    gaps: Vec<GapCounter>,
    clock: WallClock,
    shared: Arc<Shared>,
    dropped_seen: u64,
    refused_seen: u64,
    peer_departures: u64,
    peer_arrivals: u64,
    refusals_logged: u64,
}

impl SubscribeLoop<'_> {
    fn drain(&mut self) {
        self.clock.refresh();
        let c = self.rt.counters();
        while let Some(r) = self.device.pop() {
            match r {
                Received::Sample { topic, sample } => {
                    Counters::add(&c.processed, 1);
                    let (Some(inbound), Some(gaps)) = (self.inbound.get(topic), self.gaps.get(topic)) else {
                        continue;
                    };
                    match inbound.republish(&sample, &self.clock) {
                        Ok(seq) => {
                            Counters::add(&c.published, 1);
                            Counters::add(&c.lost_inputs, gaps.count(seq));
                        }
                        Err(e) => {
                            Counters::add(&c.errors, 1);
                            self.rt.set_last_error(tspose_node::error_code::DEVICE, &e);
                            if self.refusals_logged < 10 {
                                self.refusals_logged += 1;
                                tracing::warn!("{e}");
                            }
                        }
                    }
                }
                Received::Peer(true) => {
                    self.peer_arrivals += 1;
                    tracing::info!(
                        "zenoh: the bridge of `{}` is there (seen {} times)",
                        self.remote,
                        self.peer_arrivals
                    );
                }
                Received::Peer(false) => {
                    self.peer_departures += 1;
                    let text = format!(
                        "the bridge of `{}` went away ({} times)",
                        self.remote, self.peer_departures
                    );
                    tracing::warn!("zenoh: {text}");
                    self.rt.set_last_error(tspose_node::error_code::DEVICE, &text);
                }
            }
        }
        let dropped = self.shared.dropped.load(Ordering::Relaxed);
        Counters::add(&c.lost_inputs, dropped - self.dropped_seen);
        self.dropped_seen = dropped;
        let refused = self.shared.refused.load(Ordering::Relaxed);
        if refused > self.refused_seen {
            Counters::add(&c.errors, refused - self.refused_seen);
            self.rt.set_last_error(
                tspose_node::error_code::DEVICE,
                &format!("{refused} samples refused (encoding or size)"),
            );
            self.refused_seen = refused;
        }
    }
}

impl EventHandler for SubscribeLoop<'_> {
    fn on_input(&mut self, _input: &str) -> Flow {
        self.drain();
        Flow::Continue
    }
    fn next_deadline_ns(&mut self) -> Option<u64> {
        use tspose_node::source::Acquisition;
        self.device.next_due_ns()
    }
    fn on_deadline(&mut self, _now_ns: u64) -> Flow {
        self.drain();
        Flow::Continue
    }
}

fn run_subscribe(rt: &Runtime, ctx: &ServiceContext, config: &ZenohConfig) -> Result<(), ZenohError> {
    let remote = config
        .remote_instance
        .as_deref()
        .ok_or_else(|| ZenohError::Config("remote_instance missing".into()))?;
    let local = config.local_instance(ctx);
    // Another instance's topics: a node of that instance of our own.
    let other;
    let target = if local == rt.instance() {
        rt
    } else {
        other = Runtime::new_tool(local, rt.service(), ctx.topics.clone())?;
        &other
    };
    let inbound = config
        .topics
        .iter()
        .map(|t| Inbound::create(target, t))
        .collect::<Result<Vec<_>, _>>()?;
    let shared = Arc::new(Shared::default());
    let connect = ZenohConnect {
        config: config.session_config(ctx)?,
        remote: remote.to_string(),
        topics: config
            .topics
            .iter()
            .cloned()
            .zip(inbound.iter().map(Inbound::shape_check))
            .collect(),
        shared: shared.clone(),
    };
    let device = DeviceThread::spawn(rt, "zenoh", connect, QUEUE, Backoff::default())?;
    for t in &config.topics {
        tracing::info!(
            "{}: zenoh key {} → tspose/{local}/{t}",
            rt.service(),
            key(remote, t)
        );
    }
    rt.signal_ready();
    let wake = {
        use tspose_node::source::Acquisition;
        device
            .wake()
            .ok_or_else(|| ZenohError::Config("device thread without wake channel".into()))?
    };
    let mut handler = SubscribeLoop {
        rt,
        remote,
        device,
        gaps: config.topics.iter().map(|_| remote_gaps(rt)).collect(),
        inbound,
        clock: WallClock::new(),
        shared,
        dropped_seen: 0,
        refused_seen: 0,
        peer_departures: 0,
        peer_arrivals: 0,
        refusals_logged: 0,
    };
    rt.run(&[wake.input()], &mut handler)?;
    tracing::info!(
        peer_arrivals = handler.peer_arrivals,
        peer_departures = handler.peer_departures,
        "{}: stopped",
        rt.service()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tspose_node::TopicsConfig;

    fn ctx(instance: &str) -> ServiceContext {
        ServiceContext {
            instance: instance.into(),
            name: "bridge".into(),
            epoch_ns: 0,
            scene_path: None,
            base_dir: ".".into(),
            topics: TopicsConfig::default(),
            config: toml::Table::new(),
        }
    }

    fn parse(text: &str) -> ZenohConfig {
        toml::from_str(text).unwrap()
    }

    #[test]
    fn config_defaults_checks_and_pass_through() {
        let c = parse(r#"direction = "publish""#);
        assert_eq!(c.topics, ["pose"]);
        assert_eq!(c.listen, ["tcp/127.0.0.1:0"]);
        assert_eq!(c.mode, Mode::Peer);
        c.validate(&ctx("a")).unwrap();
        let cfg = c.session_config(&ctx("a")).unwrap();
        assert_eq!(
            cfg.get_json("listen/endpoints").unwrap(),
            r#"["tcp/127.0.0.1:0"]"#
        );
        assert_eq!(cfg.get_json("scouting/multicast/enabled").unwrap(), "false");

        let bad = |t: &str| parse(t).validate(&ctx("a")).unwrap_err().to_string();
        assert!(bad("direction = \"publish\"\ntopics = [\"frames\"]").contains("cannot be bridged"));
        assert!(bad("direction = \"subscribe\"").contains("remote_instance"));
        assert!(bad("direction = \"publish\"\ntopics = [\"pose\", \"pose\"]").contains("twice"));
        assert!(bad("direction = \"subscribe\"\nremote_instance = \"a\"").contains("is the remote one"));
        assert!(bad("direction = \"publish\"\nremote_instance = \"b\"").contains("subscribe"));
        assert!(bad("direction = \"publish\"\nlisten = [\"nonsense\"]").contains("listen"));
        assert!(toml::from_str::<ZenohConfig>("direction = \"sideways\"").is_err());
        assert!(toml::from_str::<ZenohConfig>("direction = \"publish\"\nlisen = []").is_err());

        // Zenoh's own settings pass through, nested or by path; unknown ones are errors.
        let c = parse(
            r#"
            direction = "subscribe"
            remote_instance = "a"
            mode = "client"
            connect = ["tcp/127.0.0.1:7447"]
            [session]
            "transport/link/tx/lease" = 12000
            [session.transport.link.tls]
            enable_mtls = true
            "#,
        );
        c.validate(&ctx("b")).unwrap();
        let cfg = c.session_config(&ctx("b")).unwrap();
        assert_eq!(cfg.get_json("transport/link/tx/lease").unwrap(), "12000");
        assert_eq!(cfg.get_json("transport/link/tls/enable_mtls").unwrap(), "true");
        assert_eq!(cfg.get_json("mode").unwrap(), "\"client\"");
        let unknown = parse("direction = \"publish\"\n[session]\n\"no/such/key\" = 1");
        assert!(
            unknown
                .validate(&ctx("a"))
                .unwrap_err()
                .to_string()
                .contains("no/such/key")
        );
    }

    #[test]
    fn attachment_round_trips() {
        let a = Attachment {
            time_wall_ns: 1_765_000_000_123_456_789,
            sender_wall_offset_ns: -42,
            layout_version: 2,
            payload_bytes: 584,
        };
        assert_eq!(Attachment::from_bytes(&a.to_bytes()), Some(a));
        assert_eq!(Attachment::from_bytes(&[0; 23]), None);
    }

    #[test]
    fn decode_refuses_mismatches_and_moves_host_times() {
        let clock = WallClock::new();
        let mut p = Pose {
            sequence: 7,
            time_ns: 1_000_000_000,
            position_m: [20.0, 1.0, 2.0],
            ..Pose::default()
        };
        p.trail.stamps_ns[0] = 999_000_000;
        let (bytes, attachment) = encode(&p, &clock);
        assert_eq!(bytes.len(), 584);
        let enc = encoding_of::<Pose>();
        assert_eq!(enc.to_string(), "application/octet-stream;tspose::Pose");
        let same: Pose = decode(&enc, &bytes, Some(&attachment), &clock).unwrap();
        assert_eq!(same, p);

        // A sender whose wall clock is 5 ms ahead of its monotonic clock more than ours.
        let mut a = Attachment::from_bytes(&attachment).unwrap();
        a.sender_wall_offset_ns += 5_000_000;
        let moved: Pose = decode(&enc, &bytes, Some(&a.to_bytes()), &clock).unwrap();
        assert_eq!(moved.time_ns, p.time_ns + 5_000_000);
        assert_eq!(moved.trail.stamps_ns[0], p.trail.stamps_ns[0] + 5_000_000);
        assert_eq!(moved.trail.stamps_ns[1], 0, "unset stamps stay unset");
        assert_eq!(moved.position_m, p.position_m);

        let refused = |e: &Encoding, b: &[u8], a: Option<&[u8]>| decode::<Pose>(e, b, a, &clock).unwrap_err();
        assert!(matches!(
            refused(&encoding_of::<SpotCentroid>(), &bytes, Some(&attachment)),
            Refused::Encoding { .. }
        ));
        assert!(matches!(
            refused(&Encoding::TEXT_PLAIN, &bytes, Some(&attachment)),
            Refused::Encoding { .. }
        ));
        assert_eq!(refused(&enc, &bytes, None), Refused::Attachment);
        let mut old = a;
        old.layout_version = 1;
        assert!(matches!(
            refused(&enc, &bytes, Some(&old.to_bytes())),
            Refused::Layout {
                found: 1,
                expected: 2
            }
        ));
        assert!(matches!(
            refused(&enc, &bytes[..576], Some(&attachment)),
            Refused::Size { .. }
        ));
    }

    /// Issue 34, defect 13: one remote (or replayed) sample numbered `u64::MAX` added ≈ 1.8e19
    /// lost inputs; now it is a restart of the remote sender, counted apart.
    #[test]
    fn crafted_sequence_numbers_count_restarts_not_losses() {
        let rt = Runtime::new_tool(
            &format!("zgaps{}", std::process::id()),
            "bridge",
            TopicsConfig::default(),
        )
        .unwrap();
        let g = remote_gaps(&rt);
        assert_eq!(
            [1, 2, 5, 6, u64::MAX, u64::MAX, 7, 8].map(|s| g.count(s)),
            [0, 0, 2, 0, 0, 0, 0, 0]
        );
        assert_eq!((g.skipped(), g.restarts()), (2, 3));
        assert_eq!(rt.counters().sender_restarts.get(), 3);
    }

    fn sample(encoding: &Encoding, payload: Vec<u8>, attachment: Option<Vec<u8>>) -> Sample {
        let key = zenoh::key_expr::KeyExpr::try_from("tspose/a/pose").unwrap();
        let b = zenoh::sample::SampleBuilder::put(key, payload).encoding(encoding.clone());
        match attachment {
            Some(a) => b.attachment(a).into(),
            None => b.into(),
        }
    }

    /// Issue 34, defect 13: the hand-over queue was bounded by count, not bytes, and a sample's
    /// size was checked only after queueing: 1024 samples of a remote's choosing could be held.
    #[test]
    fn oversized_samples_are_refused_before_queueing() {
        let clock = WallClock::new();
        let (payload, attachment) = encode(&Pose::default(), &clock);
        let enc = encoding_of::<Pose>();
        let (tx, rx) = crossbeam::channel::bounded(QUEUE);
        let shared = Shared::default();
        let offer = |s: Sample| shared.offer(&tx, 0, check_shape::<Pose>, s);
        offer(sample(&enc, vec![0; 16 << 20], Some(attachment.to_vec())));
        offer(sample(&enc, payload.clone(), Some(vec![0; 1 << 20])));
        offer(sample(&enc, payload.clone(), None));
        offer(sample(
            &Encoding::TEXT_PLAIN,
            payload.clone(),
            Some(attachment.to_vec()),
        ));
        assert_eq!(shared.refused.load(Ordering::Relaxed), 4);
        assert!(rx.is_empty(), "nothing refused was queued");
        offer(sample(&enc, payload.clone(), Some(attachment.to_vec())));
        assert_eq!(rx.len(), 1);
        assert_eq!(shared.dropped.load(Ordering::Relaxed), 0);
    }

    #[test]
    fn zenoh_reassembles_small_messages_only_unless_told() {
        let key = MAX_MESSAGE_KEY;
        let c = parse(r#"direction = "publish""#);
        let cfg = c.session_config(&ctx("a")).unwrap();
        assert_eq!(cfg.get_json(key).unwrap(), MAX_RECEIVED_MESSAGE_BYTES.to_string());
        let c = parse("direction = \"publish\"\n[session]\n\"transport/link/rx/max_message_size\" = 1000000");
        assert_eq!(
            c.session_config(&ctx("a")).unwrap().get_json(key).unwrap(),
            "1000000"
        );
    }

    /// Bytes allocated by this thread (for the decoders' memory bound).
    mod counting_alloc {
        use std::alloc::{GlobalAlloc, Layout, System};
        use std::cell::Cell;

        thread_local! {
            static ALLOCATED_BYTES: Cell<usize> = const { Cell::new(0) };
        }

        pub struct Counting;

        // SAFETY: forwards to the system allocator; only counts on the side.
        unsafe impl GlobalAlloc for Counting {
            unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
                let _ = ALLOCATED_BYTES.try_with(|n| n.set(n.get() + layout.size()));
                // SAFETY: the caller's contract is `System.alloc`'s.
                unsafe { System.alloc(layout) }
            }
            unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
                // SAFETY: the caller's contract is `System.dealloc`'s.
                unsafe { System.dealloc(ptr, layout) }
            }
        }

        #[global_allocator]
        static GLOBAL: Counting = Counting;

        /// `f`'s result and the bytes this thread allocated while it ran.
        pub fn allocated_by<R>(f: impl FnOnce() -> R) -> (R, usize) {
            let before = ALLOCATED_BYTES.with(Cell::get);
            let r = f();
            (r, ALLOCATED_BYTES.with(Cell::get) - before)
        }
    }

    /// Bytes of about `size` (often exactly), or large: a random head, then `fill` repeated
    /// (made by [`Spec::bytes`]: a failing case prints short).
    fn bytes_near(size: usize) -> impl proptest::strategy::Strategy<Value = Spec> {
        use proptest::prelude::*;
        let len = prop_oneof![
            3 => Just(size),
            2 => 0..size + 16,
            1 => (1usize << 16)..(1 << 20),
        ];
        (proptest::collection::vec(any::<u8>(), 0..64), len, any::<u8>()).prop_map(|(head, len, fill)| Spec {
            head,
            len,
            fill,
        })
    }

    #[derive(Debug, Clone)]
    struct Spec {
        head: Vec<u8>,
        len: usize,
        fill: u8,
    }

    impl Spec {
        fn bytes(&self) -> Vec<u8> {
            let mut b = self.head.clone();
            b.resize(self.len, self.fill);
            b
        }
    }

    /// Issue 34: arbitrary payloads, attachments and encodings never panic the decoders, a
    /// sample is taken only at its exact sizes, decoding allocates a bounded amount whatever
    /// the input's size, and the hand-over queue holds only samples of the type's size.
    fn decoders_hold_on_arbitrary_bytes<T: Bridged + PartialEq>() {
        use proptest::prelude::*;
        let size = std::mem::size_of::<T>();
        let encodings = prop_oneof![
            3 => Just(encoding_of::<T>()),
            1 => "[ -~]{0,40}".prop_map(|s| Encoding::APPLICATION_OCTET_STREAM.with_schema(s)),
        ];
        let valid = (any::<u64>(), any::<i64>()).prop_map(move |(time_wall_ns, sender_wall_offset_ns)| {
            let a = Attachment {
                time_wall_ns,
                sender_wall_offset_ns,
                layout_version: T::LAYOUT_VERSION,
                payload_bytes: size as u32,
            };
            Spec {
                head: a.to_bytes().to_vec(),
                len: Attachment::BYTES,
                fill: 0,
            }
        });
        let attachments = proptest::option::weighted(0.9, prop_oneof![bytes_near(Attachment::BYTES), valid]);
        let strategy = (encodings, bytes_near(size), attachments);
        let clock = WallClock::new();
        let (tx, rx) = crossbeam::channel::bounded(QUEUE);
        let shared = Shared::default();
        let accepted = std::cell::Cell::new(0u32);
        tspose_testkit::seeded_runner(2000, 34)
            .run(&strategy, |(enc, payload, attachment)| {
                let (payload, attachment) = (payload.bytes(), attachment.as_ref().map(Spec::bytes));
                let parsed = attachment.as_deref().map(Attachment::from_bytes);
                if let Some(a) = &attachment {
                    prop_assert_eq!(parsed.flatten().is_some(), a.len() == Attachment::BYTES);
                }
                let (r, allocated_bytes) = counting_alloc::allocated_by(|| {
                    decode::<T>(&enc, &payload, attachment.as_deref(), &clock)
                });
                prop_assert!(
                    allocated_bytes <= 4096,
                    "{allocated_bytes} bytes for {} in",
                    payload.len()
                );
                if let Ok(msg) = &r {
                    accepted.set(accepted.get() + 1);
                    prop_assert_eq!(payload.len(), size);
                    prop_assert_eq!(attachment.as_ref().map(Vec::len), Some(Attachment::BYTES));
                    prop_assert_eq!(msg.as_bytes().len(), size);
                }
                shared.offer(&tx, 0, check_shape::<T>, sample(&enc, payload, attachment));
                for queued in rx.try_iter() {
                    let Received::Sample { sample, .. } = queued else {
                        continue;
                    };
                    prop_assert_eq!(sample.payload().len(), size);
                    prop_assert_eq!(sample.attachment().map(ZBytes::len), Some(Attachment::BYTES));
                }
                Ok(())
            })
            .unwrap();
        assert!(accepted.get() > 0, "no case reached the decoded path");
    }

    #[test]
    fn decoders_hold_on_arbitrary_bytes_pose() {
        decoders_hold_on_arbitrary_bytes::<Pose>();
    }

    #[test]
    fn decoders_hold_on_arbitrary_bytes_other_types() {
        decoders_hold_on_arbitrary_bytes::<SpotCentroid>();
        decoders_hold_on_arbitrary_bytes::<TiltSample>();
        decoders_hold_on_arbitrary_bytes::<StationObservation>();
        decoders_hold_on_arbitrary_bytes::<ServiceStats>();
    }
}
