//! The shared memory a pipeline's topics take. iceoryx2 makes (and zeroes) each publisher's
//! data segment when the publisher is created: `max_subscribers · (buffer + borrowed) +
//! history + loaned` samples of the topic's chunk (its iceoryx2 header, user header and
//! payload, aligned as iceoryx2 aligns them), and per subscriber connection two index queues
//! and a used-chunk list. Computed with checked arithmetic from the message types and the
//! cameras' frame sizes, before any process starts; `tspose run` refuses a pipeline that does
//! not fit in `/dev/shm`, `tspose doctor` prints the figure.

use super::{LaunchFile, LimitError, MAX_SEGMENT_SAMPLES, SampleCount, ServiceEntry, topic_table};
use crate::registry::Ports;
use std::alloc::Layout;
use tspose_camera::{CameraConfig, CameraSourceKind};
use tspose_ipc_types::{
    FrameHeader, Pose, ServiceHealth, ServiceStats, SpotCentroid, StationObservation, TiltSample, Truth,
    topic,
};
use tspose_node::{ServiceContext, TopicSettings};

/// Where iceoryx2 keeps its shared memory (POSIX `shm_open`).
pub const SHM_DIR: &str = "/dev/shm";

/// A GenICam camera without a configured region keeps its own: this sensor is assumed.
pub const GENICAM_ASSUMED_SIZE_PX: (u32, u32) = (1280, 1024);

const MIB: f64 = 1_048_576.0;

#[derive(Debug, thiserror::Error)]
pub enum ShmError {
    #[error(
        "{table}: the shared memory of topic `{topic}` for service `{service}` is more than 2^64 bytes \
         (max_subscribers = {max_subscribers}, buffer = {buffer}, history = {history}, samples of {sample} bytes)"
    )]
    Overflow {
        table: String,
        topic: String,
        service: String,
        max_subscribers: usize,
        buffer: usize,
        history: usize,
        /// One sample's bytes (None: more than 2^64).
        sample: SampleBytes,
    },
    #[error("service `{service}`: {source}")]
    Segment {
        service: String,
        #[source]
        source: LimitError,
    },
    #[error(
        "{table} max_publishers = {max_publishers}, but the pipeline has {count} publishers of topic `{topic}` ({services})"
    )]
    TooManyPublishers {
        table: String,
        topic: String,
        max_publishers: usize,
        count: usize,
        services: String,
    },
    #[error(
        "the topics need {need_mib:.1} MiB of shared memory and {dir} has {free_mib:.1} MiB free; the largest is \
         {table} (max_subscribers = {max_subscribers}, buffer = {buffer}, history = {history}): {largest_mib:.1} MiB. \
         Lower these, or enlarge {dir}"
    )]
    DoesNotFit {
        need_mib: f64,
        free_mib: f64,
        dir: &'static str,
        table: String,
        max_subscribers: usize,
        buffer: usize,
        history: usize,
        largest_mib: f64,
    },
    #[error("cannot read the free space of {dir}")]
    FreeSpace {
        dir: &'static str,
        #[source]
        source: std::io::Error,
    },
}

/// Bytes of one sample, or more than a `u64` holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleBytes(pub Option<u64>);

impl std::fmt::Display for SampleBytes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0 {
            Some(n) => write!(f, "{n}"),
            None => f.write_str("more than 2^64"),
        }
    }
}

/// One topic's share.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicMemory {
    pub topic: String,
    pub settings: TopicSettings,
    /// The services publishing it.
    pub publishers: Vec<String>,
    /// The largest data segment's samples and one of its samples' bytes.
    pub samples: usize,
    pub sample_bytes: u64,
    pub bytes: u64,
}

/// The pipeline's shared memory, by topic.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SharedMemoryNeed {
    pub topics: Vec<TopicMemory>,
    pub total_bytes: u64,
    /// What the figure assumes (a camera's unconfigured region).
    pub assumptions: Vec<String>,
}

/// What one publisher sends.
#[derive(Debug, Clone, Copy)]
struct Payload {
    /// One element and how many a sample holds (a frame: its bytes).
    element: Layout,
    elements: u64,
    user_header: Layout,
    /// Samples the publisher may loan at once.
    loaned: usize,
}

/// The message each topic carries (further topics: fusion's pose outputs).
fn message_layout(topic: &str) -> Layout {
    match topic {
        topic::SPOT => Layout::new::<SpotCentroid>(),
        topic::TILT => Layout::new::<TiltSample>(),
        topic::STATION => Layout::new::<StationObservation>(),
        topic::TRUTH => Layout::new::<Truth>(),
        topic::STATS => Layout::new::<ServiceStats>(),
        topic::HEALTH => Layout::new::<ServiceHealth>(),
        _ => Layout::new::<Pose>(),
    }
}

fn align_up(n: u64, align: usize) -> Option<u64> {
    let a = align as u64;
    n.checked_add(a - 1).map(|n| n / a * a)
}

/// One sample's bytes as iceoryx2 0.10 lays it out (`MessageTypeDetails::chunk_layout`).
fn sample_bytes(p: &Payload) -> Option<u64> {
    let header = Layout::new::<iceoryx2::service::header::publish_subscribe::Header>();
    let headers = align_up(
        align_up(header.size() as u64, p.user_header.align())?.checked_add(p.user_header.size() as u64)?,
        p.element.align(),
    )?;
    let element = align_up(p.element.size() as u64, p.element.align())?;
    let max_align = header.align().max(p.user_header.align()).max(p.element.align());
    align_up(headers.checked_add(element.checked_mul(p.elements)?)?, max_align)
}

/// One publisher's bytes: its data segment and its connections (a submission queue of
/// `buffer + 1` and a completion queue of `buffer + borrowed + 1` u64 indices, one used flag a
/// sample), None on overflow.
fn publisher_bytes(s: &TopicSettings, samples: usize, sample: u64, borrowed: usize) -> Option<u64> {
    let samples = samples as u64;
    let buffer = s.buffer as u64;
    let queues = buffer
        .checked_add(1)?
        .checked_add(buffer.checked_add(borrowed as u64)?.checked_add(1)?)?
        .checked_mul(8)?;
    let connection = queues.checked_add(samples)?;
    samples
        .checked_mul(sample)?
        .checked_add(connection.checked_mul(s.max_subscribers as u64)?)
}

/// A camera service's frames: Mono8 bytes and the frames it loans at once; an assumption made,
/// if any. None: unknown (a scene that does not load: the config check reports it).
fn camera_frames(c: &CameraConfig, ctx: &ServiceContext) -> Option<(u64, usize, Option<String>)> {
    // The camera service loans its device's buffers and two frames for copies.
    const COPIES_LOANED: usize = 2;
    match c.source {
        CameraSourceKind::Sim => {
            let scene = tspose_sim::Scene::load_relative_to(ctx.scene_path.as_ref()?, &ctx.base_dir).ok()?;
            let cal = scene.true_calibration().ok()?;
            let camera = cal.camera();
            let bytes = u64::from(camera.width_px) * u64::from(camera.height_px);
            Some((bytes, COPIES_LOANED, None))
        }
        CameraSourceKind::Genicam => {
            let g = c.genicam.as_ref()?;
            let (w, h) = (
                g.width_px.unwrap_or(GENICAM_ASSUMED_SIZE_PX.0),
                g.height_px.unwrap_or(GENICAM_ASSUMED_SIZE_PX.1),
            );
            let assumed = (g.width_px.is_none() || g.height_px.is_none())
                .then(|| format!("camera `{}`: genicam region unset, {w}×{h} assumed", ctx.name));
            // Zero copy: every Aravis buffer is a loaned frame, and two more for copies.
            let loaned = if g.zero_copy {
                g.buffers.saturating_add(COPIES_LOANED)
            } else {
                COPIES_LOANED
            };
            Some((u64::from(w) * u64::from(h), loaned, assumed))
        }
    }
}

/// The shared memory of these services' publishers (each publishes its ports' topics, its
/// stats and its health), with the instance's `[topics]` sizes. Also checks that no topic has
/// more publishers than its `max_publishers`, and that every data segment can be indexed.
pub fn need<'a>(
    lf: &LaunchFile,
    services: impl IntoIterator<Item = (&'a ServiceEntry, &'a ServiceContext, &'a Ports)>,
) -> Result<SharedMemoryNeed, ShmError> {
    let (borrowed, message_loaned) = super::iceoryx2_port_defaults();
    let mut out = SharedMemoryNeed::default();
    for (entry, ctx, ports) in services {
        let camera = if entry.kind == "camera" {
            ctx.config::<CameraConfig>()
                .ok()
                .and_then(|c| camera_frames(&c, ctx))
        } else {
            None
        };
        let topics = ports
            .publishes
            .iter()
            .map(String::as_str)
            .chain([topic::STATS, topic::HEALTH]);
        for topic in topics {
            // An unknown topic fails its service's check (and its port at run time).
            let Ok(s) = lf.topics.get(topic) else { continue };
            let payload = if topic == topic::FRAMES {
                let Some((bytes, loaned, assumed)) = &camera else {
                    continue;
                };
                out.assumptions.extend(assumed.clone());
                Payload {
                    element: Layout::new::<u8>(),
                    elements: *bytes,
                    user_header: Layout::new::<FrameHeader>(),
                    loaned: *loaned,
                }
            } else {
                Payload {
                    element: message_layout(topic),
                    elements: 1,
                    user_header: Layout::new::<()>(),
                    loaned: message_loaned,
                }
            };
            let samples = super::segment_samples(&s, borrowed, payload.loaned);
            if samples.is_none_or(|n| n > MAX_SEGMENT_SAMPLES) {
                return Err(ShmError::Segment {
                    service: entry.name.clone(),
                    source: LimitError::SegmentSamples {
                        table: topic_table(topic),
                        max_subscribers: s.max_subscribers,
                        buffer: s.buffer,
                        history: s.history,
                        borrowed,
                        loaned: payload.loaned,
                        samples: SampleCount(samples),
                        max: MAX_SEGMENT_SAMPLES,
                    },
                });
            }
            let samples = samples.unwrap_or(usize::MAX);
            let sample = sample_bytes(&payload);
            let bytes = sample.and_then(|b| publisher_bytes(&s, samples, b, borrowed));
            let overflow = || ShmError::Overflow {
                table: topic_table(topic),
                topic: topic.to_string(),
                service: entry.name.clone(),
                max_subscribers: s.max_subscribers,
                buffer: s.buffer,
                history: s.history,
                sample: SampleBytes(sample),
            };
            let bytes = bytes.ok_or_else(overflow)?;
            out.total_bytes = out.total_bytes.checked_add(bytes).ok_or_else(overflow)?;
            let t = match out.topics.iter_mut().find(|t| t.topic == topic) {
                Some(t) => t,
                None => {
                    out.topics.push(TopicMemory {
                        topic: topic.to_string(),
                        settings: s,
                        publishers: Vec::new(),
                        samples: 0,
                        sample_bytes: 0,
                        bytes: 0,
                    });
                    out.topics.last_mut().expect("just pushed")
                }
            };
            t.publishers.push(entry.name.clone());
            t.samples = t.samples.max(samples);
            t.sample_bytes = t.sample_bytes.max(sample.unwrap_or(u64::MAX));
            t.bytes = t.bytes.saturating_add(bytes);
        }
    }
    for t in &out.topics {
        if t.publishers.len() > t.settings.max_publishers {
            return Err(ShmError::TooManyPublishers {
                table: topic_table(&t.topic),
                topic: t.topic.clone(),
                max_publishers: t.settings.max_publishers,
                count: t.publishers.len(),
                services: t.publishers.join(", "),
            });
        }
    }
    out.topics.sort_by_key(|t| std::cmp::Reverse(t.bytes));
    Ok(out)
}

/// Free bytes of [`SHM_DIR`] for this user.
pub fn free_bytes() -> Result<u64, ShmError> {
    let st = rustix::fs::statvfs(SHM_DIR).map_err(|e| ShmError::FreeSpace {
        dir: SHM_DIR,
        source: e.into(),
    })?;
    Ok(st.f_bavail.saturating_mul(st.f_frsize))
}

impl SharedMemoryNeed {
    /// Fails when the topics need more than `free_bytes`, naming the largest topic's keys.
    pub fn check_fits(&self, free_bytes: u64) -> Result<(), ShmError> {
        if self.total_bytes <= free_bytes {
            return Ok(());
        }
        let largest = self.topics.first();
        let s = largest.map(|t| t.settings).unwrap_or_default();
        Err(ShmError::DoesNotFit {
            need_mib: self.total_bytes as f64 / MIB,
            free_mib: free_bytes as f64 / MIB,
            dir: SHM_DIR,
            table: largest.map_or_else(|| "[topics]".into(), |t| topic_table(&t.topic)),
            max_subscribers: s.max_subscribers,
            buffer: s.buffer,
            history: s.history,
            largest_mib: largest.map_or(0.0, |t| t.bytes as f64 / MIB),
        })
    }

    /// `≈ N MiB (frames 18.7 MiB: 1 publisher × 14 samples of 1.2 MiB; 9 other topics 0.3 MiB)`.
    pub fn describe(&self) -> String {
        let mut parts = Vec::new();
        if let Some(big) = self.topics.first() {
            parts.push(format!(
                "{} {:.1} MiB: {} publisher{} × {} samples of {}",
                big.topic,
                big.bytes as f64 / MIB,
                big.publishers.len(),
                if big.publishers.len() == 1 { "" } else { "s" },
                big.samples,
                bytes_text(big.sample_bytes),
            ));
        }
        if self.topics.len() > 1 {
            let rest: u64 = self.topics[1..]
                .iter()
                .map(|t| t.bytes)
                .fold(0, u64::saturating_add);
            parts.push(format!(
                "{} other topics {:.1} MiB",
                self.topics.len() - 1,
                rest as f64 / MIB
            ));
        }
        parts.extend(self.assumptions.iter().cloned());
        let detail = if parts.is_empty() {
            "no publishers".to_string()
        } else {
            parts.join("; ")
        };
        format!("≈ {:.1} MiB ({detail})", self.total_bytes as f64 / MIB)
    }
}

fn bytes_text(b: u64) -> String {
    if b >= 1 << 20 {
        format!("{:.1} MiB", b as f64 / MIB)
    } else {
        format!("{b} B")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn launch(text: &str) -> LaunchFile {
        LaunchFile::parse(text, Path::new("/tmp/shm-test.toml")).unwrap()
    }

    fn need_of(lf: &LaunchFile) -> Result<SharedMemoryNeed, ShmError> {
        let contexts = lf.contexts("shm", Path::new("/tmp/run"), 0, None);
        let ports = lf.check_services(&contexts).unwrap();
        need(
            lf,
            lf.services
                .iter()
                .zip(&contexts)
                .zip(&ports)
                .map(|((e, c), p)| (e, c, p)),
        )
    }

    const GENICAM: &str = "[[service]]\nname = \"camera\"\nkind = \"camera\"\n\
                           config = { source = \"genicam\", genicam = { width_px = 2048, height_px = 1536, zero_copy = false } }\n";
    const SPOT: &str = "[[service]]\nname = \"spot\"\nkind = \"spot\"\n";

    #[test]
    fn shared_memory_need_is_computed_from_the_message_sizes() {
        let lf = launch(&format!("[topics.spot]\nbuffer = 1000\n{SPOT}"));
        let n = need_of(&lf).unwrap();
        let spot = n.topics.iter().find(|t| t.topic == "spot").unwrap();
        // 8 subscribers · (1000 queued + 2 borrowed) + 2 loaned centroids, each larger than
        // the message (iceoryx2's header), none larger than the message and 256 bytes.
        assert_eq!(spot.samples, 8 * 1002 + 2);
        let size = std::mem::size_of::<SpotCentroid>() as u64;
        assert!(
            spot.sample_bytes > size && spot.sample_bytes <= size + 256,
            "{spot:?}"
        );
        assert!(spot.bytes >= spot.samples as u64 * spot.sample_bytes);
        assert_eq!(spot.publishers, ["spot"]);
        // Stats and health of the one service beside it.
        assert_eq!(n.topics.len(), 3);
        assert_eq!(n.total_bytes, n.topics.iter().map(|t| t.bytes).sum::<u64>());
        assert!(n.describe().starts_with("≈ "), "{}", n.describe());
    }

    #[test]
    fn a_genicam_camera_counts_its_region_and_the_figure_is_checked_against_free_space() {
        if !tspose_camera::GENICAM_BUILT {
            // The config check refuses the source in this build; the frame size is still
            // computed from the config.
            let lf = launch(GENICAM);
            let contexts = lf.contexts("shm", Path::new("/tmp/run"), 0, None);
            let ports = Ports {
                publishes: vec!["frames".into()],
                subscribes: vec![],
            };
            let n = need(&lf, [(&lf.services[0], &contexts[0], &ports)]).unwrap();
            check_frames(&n);
            return;
        }
        check_frames(&need_of(&launch(GENICAM)).unwrap());
    }

    fn check_frames(n: &SharedMemoryNeed) {
        let frames = n.topics.first().unwrap();
        assert_eq!(frames.topic, "frames");
        // 3 subscribers · (2 + 2) + 2 loaned frames of 2048 · 1536 bytes and a header.
        assert_eq!(frames.samples, 14);
        assert!(frames.sample_bytes > 2048 * 1536 && frames.sample_bytes < 2048 * 1536 + 1024);
        assert!(n.check_fits(n.total_bytes).is_ok());
        let e = n.check_fits(n.total_bytes - 1).unwrap_err().to_string();
        assert!(
            e.contains("[topics.frames]") && e.contains("max_subscribers = 3") && e.contains("/dev/shm"),
            "{e}"
        );
    }

    #[test]
    fn sizes_past_64_bits_or_the_segment_index_name_the_key() {
        // A region of 4 G × 4 G pixels: one frame is nearly 2^64 bytes, 14 of them are more.
        let huge = GENICAM
            .replace("width_px = 2048", "width_px = 4294967295")
            .replace("height_px = 1536", "height_px = 4294967295");
        let lf = launch(&huge);
        let contexts = lf.contexts("shm", Path::new("/tmp/run"), 0, None);
        let ports = Ports {
            publishes: vec!["frames".into()],
            subscribes: vec![],
        };
        let e = need(&lf, [(&lf.services[0], &contexts[0], &ports)]).unwrap_err();
        assert!(matches!(e, ShmError::Overflow { .. }), "{e}");
        assert!(e.to_string().contains("[topics.frames]"), "{e}");
        // Zero copy with a pool of buffers the segment cannot index.
        let pool = GENICAM.replace("zero_copy = false", "zero_copy = true, buffers = 16777215");
        let lf = launch(&pool);
        let contexts = lf.contexts("shm", Path::new("/tmp/run"), 0, None);
        let e = need(&lf, [(&lf.services[0], &contexts[0], &ports)]).unwrap_err();
        let text = format!("{e:#}");
        assert!(
            text.contains("[topics.frames]") && text.contains("camera"),
            "{text}"
        );
    }

    #[test]
    fn more_publishers_than_a_topic_takes_name_the_key() {
        let services: String = (0..3)
            .map(|i| format!("[[service]]\nname = \"spot{i}\"\nkind = \"spot\"\n"))
            .collect();
        let lf = launch(&format!("[topics.spot]\nmax_publishers = 2\n{services}"));
        let e = need_of(&lf).unwrap_err().to_string();
        assert!(
            e.contains("[topics.spot] max_publishers = 2") && e.contains("spot0, spot1, spot2"),
            "{e}"
        );
    }
}
