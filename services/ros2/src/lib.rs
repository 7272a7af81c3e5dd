//! The ros2 service: every valid pose as a ROS 2 `geometry_msgs/msg/PoseWithCovarianceStamped`
//! over DDS (RustDDS through `ros2-client`; no ROS installation needed).
//!
//! - Topic `/tspose/<instance>/pose` (DDS topic `rt/tspose/<instance>/pose`, type
//!   `geometry_msgs::msg::dds_::PoseWithCovarianceStamped_`), domain `ROS_DOMAIN_ID` (0 when
//!   unset), QoS reliable, volatile, keep last 10 unless configured.
//! - The pose in ENU (x east, y north, z up: right-handed, as the recording's `/pose_enu`),
//!   `frame_id` configurable (`station_enu`); the covariance over ENU position and the rotation
//!   vector about the ENU axes (ROS's fixed-axis convention), converted from the Pose's
//!   Euler-angle covariance in T through the conversion's Jacobian
//!   ([`tspose_model::enu::pose_covariance_t_to_enu`]).
//! - `header.stamp`: the pose's time (`time_ns`) on the wall clock.
//! - Invalid poses are not published (ROS 2 messages have no flags to say so); they are counted.
//!
//! To see it on a ROS 2 machine of the same network and domain:
//! `ros2 topic echo /tspose/<instance>/pose geometry_msgs/msg/PoseWithCovarianceStamped`.

use ros2_client::QosProfile;
use ros2_client::dds::rustdds::mio1;
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{Context, ContextOptions, MessageTypeName, Name, NodeName, NodeOptions};
use serde::de::{SeqAccess, Visitor};
use serde::ser::SerializeTuple;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::time::Duration;
use tspose_ipc_types::{Pose, pose_flags, topic};
use tspose_node::{Counters, EventHandler, Flow, NodeError, Runtime, ServiceContext, Subscriber};
use tspose_time::WallClock;

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// Wall-clock ns since the UNIX epoch (saturating at the i32 seconds of the message).
    pub fn from_wall_ns(wall_ns: u64) -> Self {
        Self {
            sec: (wall_ns / 1_000_000_000).min(i32::MAX as u64) as i32,
            nanosec: (wall_ns % 1_000_000_000) as u32,
        }
    }
    pub fn wall_ns(&self) -> u64 {
        self.sec.max(0) as u64 * 1_000_000_000 + self.nanosec as u64
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `geometry_msgs/msg/Point`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

/// `geometry_msgs/msg/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct RosPose {
    pub position: Point,
    pub orientation: Quaternion,
}

/// `double[36]`, row-major (serde's own arrays stop at 32).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Covariance(pub [f64; 36]);

impl Default for Covariance {
    fn default() -> Self {
        Self([0.0; 36])
    }
}

impl Serialize for Covariance {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut t = s.serialize_tuple(36)?;
        for v in &self.0 {
            t.serialize_element(v)?;
        }
        t.end()
    }
}

impl<'de> Deserialize<'de> for Covariance {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Covariance;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("36 doubles")
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Covariance, A::Error> {
                let mut c = [0.0; 36];
                for (i, v) in c.iter_mut().enumerate() {
                    *v = seq
                        .next_element()?
                        .ok_or_else(|| serde::de::Error::invalid_length(i, &self))?;
                }
                Ok(Covariance(c))
            }
        }
        d.deserialize_tuple(36, V)
    }
}

/// `geometry_msgs/msg/PoseWithCovariance`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct PoseWithCovariance {
    pub pose: RosPose,
    pub covariance: Covariance,
}

/// `geometry_msgs/msg/PoseWithCovarianceStamped`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct PoseWithCovarianceStamped {
    pub header: Header,
    pub pose: PoseWithCovariance,
}

impl ros2_client::Message for PoseWithCovarianceStamped {}

/// The ROS 2 type name.
pub fn message_type() -> MessageTypeName {
    MessageTypeName::new("geometry_msgs", "PoseWithCovarianceStamped")
}

/// A valid pose as the ROS 2 message (ENU), `None` for an invalid one.
pub fn to_message(p: &Pose, frame_id: &str, clock: &WallClock) -> Option<PoseWithCovarianceStamped> {
    if p.flags & pose_flags::VALID == 0 {
        return None;
    }
    let e = tspose_model::enu::pose_t_to_enu(p.position_m, p.roll_rad, p.pitch_rad, p.yaw_rad);
    let [x, y, z] = e.position_m;
    let [qx, qy, qz, qw] = e.quaternion_xyzw;
    let covariance =
        tspose_model::enu::pose_covariance_t_to_enu(p.roll_rad, p.pitch_rad, p.yaw_rad, &p.covariance);
    Some(PoseWithCovarianceStamped {
        header: Header {
            stamp: Time::from_wall_ns(clock.wall_ns(p.time_ns)),
            frame_id: frame_id.into(),
        },
        pose: PoseWithCovariance {
            pose: RosPose {
                position: Point { x, y, z },
                orientation: Quaternion {
                    x: qx,
                    y: qy,
                    z: qz,
                    w: qw,
                },
            },
            covariance: Covariance(covariance),
        },
    })
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReliabilityKind {
    Reliable,
    BestEffort,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DurabilityKind {
    Volatile,
    TransientLocal,
}

/// The service's config (`[[service]] kind = "ros2"`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ros2Config {
    /// The ROS 2 topic (default `/tspose/<instance>/pose`).
    #[serde(default)]
    pub topic: Option<String>,
    /// The iceoryx2 pose topic read (the fusion's `output_topic`).
    #[serde(default = "default_input")]
    pub input_topic: String,
    #[serde(default = "default_frame_id")]
    pub frame_id: String,
    /// DDS domain; default `ROS_DOMAIN_ID`, else 0.
    #[serde(default)]
    pub domain_id: Option<u16>,
    #[serde(default = "default_reliability")]
    pub reliability: ReliabilityKind,
    #[serde(default = "default_durability")]
    pub durability: DurabilityKind,
    #[serde(default = "default_depth")]
    pub history_depth: usize,
    /// Every n-th valid pose (1: every one).
    #[serde(default = "default_decimation")]
    pub decimation: u32,
}

fn default_input() -> String {
    topic::POSE.into()
}
fn default_frame_id() -> String {
    "station_enu".into()
}
fn default_reliability() -> ReliabilityKind {
    ReliabilityKind::Reliable
}
fn default_durability() -> DurabilityKind {
    DurabilityKind::Volatile
}
fn default_depth() -> usize {
    10
}
fn default_decimation() -> u32 {
    1
}

#[derive(Debug, thiserror::Error)]
pub enum Ros2Error {
    #[error(transparent)]
    Node(#[from] NodeError),
    #[error("config: {0}")]
    Config(String),
    #[error("ros2 {what}: {message}")]
    Dds { what: &'static str, message: String },
}

impl Ros2Config {
    pub fn validate(&self, ctx: &ServiceContext) -> Result<(), Ros2Error> {
        let bad = |m: String| Err(Ros2Error::Config(m));
        let name = self.topic_name(ctx);
        ros2_name(&name).map_err(|e| Ros2Error::Config(format!("topic `{name}`: {e}")))?;
        if self.frame_id.is_empty() {
            return bad("frame_id is empty".into());
        }
        if self.history_depth == 0 {
            return bad("history_depth must be at least 1".into());
        }
        if self.decimation == 0 {
            return bad("decimation must be at least 1".into());
        }
        let domain = self.domain()?;
        if domain > 232 {
            return bad(format!("domain {domain}: DDS domains are 0 to 232"));
        }
        Ok(())
    }

    /// The ROS 2 topic name.
    pub fn topic_name(&self, ctx: &ServiceContext) -> String {
        self.topic
            .clone()
            .unwrap_or_else(|| format!("/tspose/{}/pose", ctx.instance.replace('-', "_")))
    }

    /// The configured domain, else `ROS_DOMAIN_ID`, else 0.
    pub fn domain(&self) -> Result<u16, Ros2Error> {
        if let Some(d) = self.domain_id {
            return Ok(d);
        }
        match std::env::var("ROS_DOMAIN_ID") {
            Ok(v) if !v.trim().is_empty() => v
                .trim()
                .parse()
                .map_err(|_| Ros2Error::Config(format!("ROS_DOMAIN_ID `{v}` is not a domain number"))),
            _ => Ok(0),
        }
    }

    pub fn qos(&self) -> QosProfile {
        let reliability = match self.reliability {
            // Never block the pose loop: a full send window drops the sample (counted).
            ReliabilityKind::Reliable => Reliability::Reliable {
                when_full: WhenFull::Fail,
            },
            ReliabilityKind::BestEffort => Reliability::BestEffort,
        };
        let durability = match self.durability {
            DurabilityKind::Volatile => Durability::Volatile,
            DurabilityKind::TransientLocal => Durability::TransientLocal,
        };
        QosProfile::publisher_default()
            .reliability(reliability)
            .durability(durability)
            .history(History::KeepLast {
                depth: self.history_depth,
            })
    }
}

/// A ROS 2 topic name split into namespace and base name.
fn ros2_name(full: &str) -> Result<Name, String> {
    Name::parse(full).map_err(|e| format!("{e:?}"))
}

fn dds(what: &'static str) -> impl Fn(String) -> Ros2Error {
    move |message| Ros2Error::Dds { what, message }
}

struct PoseLoop<'a> {
    rt: &'a Runtime,
    poses: &'a Subscriber<Pose>,
    publisher: ros2_client::Publisher<PoseWithCovarianceStamped>,
    frame_id: String,
    decimation: u32,
    valid_seen: u64,
    invalid: u64,
    clock: WallClock,
}

impl EventHandler for PoseLoop<'_> {
    fn on_input(&mut self, _input: &str) -> Flow {
        self.clock.refresh();
        let c = self.rt.counters();
        let (mut sent, mut failed, mut seen, mut invalid) = (0u64, 0u64, 0u64, 0u64);
        let (publisher, frame_id, clock, decimation, valid_seen) = (
            &self.publisher,
            &self.frame_id,
            &self.clock,
            self.decimation,
            &mut self.valid_seen,
        );
        let result = self.poses.drain(|p| {
            seen += 1;
            let Some(msg) = to_message(p, frame_id, clock) else {
                invalid += 1;
                return;
            };
            *valid_seen += 1;
            if (*valid_seen - 1) % decimation as u64 != 0 {
                return;
            }
            match publisher.publish(msg) {
                Ok(()) => sent += 1,
                Err(e) => {
                    failed += 1;
                    tracing::debug!("ros2 publish: {e:?}");
                }
            }
        });
        self.invalid += invalid;
        Counters::add(&c.processed, seen);
        Counters::add(&c.published, sent);
        Counters::add(&c.errors, failed);
        match result {
            Ok(lost) => Counters::add(&c.lost_inputs, lost),
            Err(e) => {
                Counters::add(&c.errors, 1);
                tracing::warn!("ros2: {e}");
            }
        }
        Flow::Continue
    }
}

/// A ROS 2 node with one topic of [`PoseWithCovarianceStamped`].
struct PoseTopic {
    // Dropped after the endpoints made from it.
    node: ros2_client::Node,
    topic: ros2_client::dds::rustdds::Topic,
    _context: Context,
}

impl PoseTopic {
    fn new(domain: u16, node_name: &str, topic_name: &str, qos: &QosProfile) -> Result<Self, Ros2Error> {
        let context = Context::with_options(ContextOptions::new().domain_id(domain))
            .map_err(|e| dds("context")(format!("{e:?}")))?;
        let node = context
            .new_node(
                NodeName::new("/", node_name).map_err(|e| dds("node name")(format!("{e:?}")))?,
                NodeOptions::new().enable_rosout(false),
            )
            .map_err(|e| dds("node")(format!("{e:?}")))?;
        let topic = node
            .create_topic(
                &ros2_name(topic_name).map_err(dds("topic name"))?,
                message_type(),
                qos,
            )
            .map_err(|e| dds("topic")(format!("{e:?}")))?;
        Ok(Self {
            node,
            topic,
            _context: context,
        })
    }
}

/// A DDS reader of the poses (benchmarks, tests, any Rust program without ROS).
pub struct PoseReader {
    subscription: ros2_client::Subscription<PoseWithCovarianceStamped>,
    poll: mio1::Poll,
    events: mio1::Events,
    _topic: PoseTopic,
}

impl PoseReader {
    /// A reader of `topic_name` (e.g. `/tspose/demo/pose`) in `domain`, reliable, keep last 10.
    pub fn new(domain: u16, topic_name: &str) -> Result<Self, Ros2Error> {
        let qos = QosProfile::publisher_default().history(History::KeepLast { depth: 10 });
        let mut t = PoseTopic::new(
            domain,
            &format!("tspose_reader_{}", std::process::id()),
            topic_name,
            &qos,
        )?;
        let mut subscription = t
            .node
            .create_subscription::<PoseWithCovarianceStamped>(&t.topic, None)
            .map_err(|e| dds("subscription")(format!("{e:?}")))?;
        let poll = mio1::Poll::new().map_err(|e| dds("poll")(e.to_string()))?;
        poll.registry()
            .register(&mut subscription, mio1::Token(0), mio1::Interest::READABLE)
            .map_err(|e| dds("poll")(e.to_string()))?;
        Ok(Self {
            subscription,
            poll,
            events: mio1::Events::with_capacity(4),
            _topic: t,
        })
    }

    /// The next message, waiting up to `timeout` (no polling: the reader's own wake-up).
    pub fn next_timeout(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<PoseWithCovarianceStamped>, Ros2Error> {
        let deadline = std::time::Instant::now() + timeout;
        loop {
            if let Some((m, _)) = self
                .subscription
                .take()
                .map_err(|e| dds("take")(format!("{e:?}")))?
            {
                return Ok(Some(m));
            }
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            match self.poll.poll(&mut self.events, Some(left)) {
                Ok(()) => {}
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(dds("poll")(e.to_string())),
            }
        }
    }
}

/// The service: publishes poses until SIGINT/SIGTERM.
pub fn run(rt: &Runtime, ctx: &ServiceContext, config: Ros2Config) -> Result<(), Ros2Error> {
    config.validate(ctx)?;
    let poses = rt.subscriber::<Pose>(&config.input_topic)?;
    let domain = config.domain()?;
    let name = config.topic_name(ctx);
    let mut t = PoseTopic::new(
        domain,
        &format!("tspose_{}", ctx.instance.replace('-', "_")),
        &name,
        &config.qos(),
    )?;
    let publisher = t
        .node
        .create_publisher::<PoseWithCovarianceStamped>(&t.topic, None)
        .map_err(|e| dds("publisher")(format!("{e:?}")))?;
    tracing::info!(
        domain,
        "{}: ROS 2 topic {name} (DDS rt{name}, geometry_msgs/msg/PoseWithCovarianceStamped, {:?})",
        rt.service(),
        config.reliability
    );
    rt.signal_ready();
    let mut handler = PoseLoop {
        rt,
        poses: &poses,
        publisher,
        frame_id: config.frame_id.clone(),
        decimation: config.decimation,
        valid_seen: 0,
        invalid: 0,
        clock: WallClock::new(),
    };
    rt.run(&[poses.input()], &mut handler)?;
    tracing::info!(
        invalid_not_published = handler.invalid,
        "{}: stopped",
        rt.service()
    );
    drop(handler);
    drop(t);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tspose_node::TopicsConfig;

    fn ctx() -> ServiceContext {
        ServiceContext {
            instance: "demo-1".into(),
            name: "ros2".into(),
            epoch_ns: 0,
            scene_path: None,
            base_dir: ".".into(),
            topics: TopicsConfig::default(),
            config: toml::Table::new(),
        }
    }

    #[test]
    fn config_defaults_and_checks() {
        let c: Ros2Config = toml::from_str("").unwrap();
        c.validate(&ctx()).unwrap();
        assert_eq!(c.topic_name(&ctx()), "/tspose/demo_1/pose");
        assert_eq!(c.qos().history, History::KeepLast { depth: 10 });
        assert!(matches!(c.qos().reliability, Reliability::Reliable { .. }));
        let bad = |t: &str| toml::from_str::<Ros2Config>(t).unwrap().validate(&ctx()).is_err();
        assert!(bad("topic = \"no//slashes\""));
        assert!(bad("history_depth = 0"));
        assert!(bad("decimation = 0"));
        assert!(bad("domain_id = 300"));
        assert!(bad("frame_id = \"\""));
        assert!(toml::from_str::<Ros2Config>("reliability = \"sometimes\"").is_err());
        assert!(toml::from_str::<Ros2Config>("topik = \"/a\"").is_err());
    }

    #[test]
    fn message_is_enu_with_a_converted_covariance_and_invalid_poses_are_dropped() {
        let clock = WallClock::new();
        let mut p = Pose {
            time_ns: 5_000_000_000,
            position_m: [20.0, 1.0, 2.0],
            yaw_rad: 0.1,
            flags: pose_flags::VALID,
            ..Pose::default()
        };
        p.covariance[0] = 1e-6; // x (north)
        p.covariance[7] = 4e-6; // y (east)
        p.covariance[35] = 1e-8; // yaw
        let m = to_message(&p, "station_enu", &clock).unwrap();
        assert_eq!(
            (
                m.pose.pose.position.x,
                m.pose.pose.position.y,
                m.pose.pose.position.z
            ),
            (1.0, 20.0, 2.0)
        );
        let c = m.pose.covariance.0;
        assert_eq!((c[0], c[7]), (4e-6, 1e-6));
        assert!((c[35] - 1e-8).abs() < 1e-20);
        assert_eq!(m.header.stamp.wall_ns(), clock.wall_ns(p.time_ns));
        // Yaw in T (clockwise from north seen from above) is a negative rotation about ENU z.
        let q = m.pose.pose.orientation;
        assert!(q.z < 0.0 && (q.z + (0.05f64).sin()).abs() < 1e-12, "{q:?}");
        p.flags = 0;
        assert!(to_message(&p, "station_enu", &clock).is_none());
    }

    #[test]
    fn covariance_serialises_as_36_doubles() {
        let mut c = Covariance::default();
        c.0[35] = 2.5;
        let json = serde_json::to_string(&c).unwrap();
        assert_eq!(json.matches(',').count(), 35);
        let back: Covariance = serde_json::from_str(&json).unwrap();
        assert_eq!(back, c);
        assert!(serde_json::from_str::<Covariance>("[1.0, 2.0]").is_err());
    }

    /// Over real DDS (RustDDS discovery on this host): what the service's publisher sends, a
    /// reader receives field for field.
    #[test]
    fn a_dds_reader_receives_the_published_message() {
        let domain = 100 + (std::process::id() % 100) as u16;
        let topic = format!("/tspose/unit_{}/pose", std::process::id());
        let config: Ros2Config = toml::from_str("").unwrap();
        let mut t = PoseTopic::new(domain, "tspose_unit_writer", &topic, &config.qos()).unwrap();
        let publisher = t
            .node
            .create_publisher::<PoseWithCovarianceStamped>(&t.topic, None)
            .unwrap();
        let mut reader = PoseReader::new(domain, &topic).unwrap();
        let clock = WallClock::new();
        let mut p = Pose {
            time_ns: tspose_time::monotonic_ns(),
            position_m: [20.0, 1.0, 2.0],
            roll_rad: 0.001,
            flags: pose_flags::VALID,
            ..Pose::default()
        };
        p.covariance[0] = 1e-6;
        let sent = to_message(&p, "station_enu", &clock).unwrap();
        // Discovery takes a moment: publish until the reader has one.
        let t0 = std::time::Instant::now();
        let got = loop {
            publisher.publish(sent.clone()).unwrap();
            if let Some(m) = reader.next_timeout(Duration::from_millis(200)).unwrap() {
                break m;
            }
            assert!(t0.elapsed() < Duration::from_secs(20), "no DDS sample");
        };
        assert_eq!(got, sent);
    }
}
