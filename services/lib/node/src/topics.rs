//! Sizes of the shared-memory services, the same for every process of an instance (they are
//! checked when a service is opened, so they come from the launch file, never from a service).

use serde::{Deserialize, Serialize};

/// Queue settings of one topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TopicSettings {
    pub max_publishers: usize,
    pub max_subscribers: usize,
    /// Samples queued per subscriber.
    pub buffer: usize,
    /// Samples kept for late joiners.
    pub history: usize,
}

impl Default for TopicSettings {
    fn default() -> Self {
        Self {
            max_publishers: 2,
            max_subscribers: 8,
            buffer: 16,
            history: 0,
        }
    }
}

/// The `[topics]` table of a launch file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TopicsConfig {
    /// `true`: a slow subscriber loses its oldest samples (counted by sequence gaps);
    /// `false`: lossless, a publisher waits for room (replay, benchmarks).
    pub safe_overflow: bool,
    pub frames: TopicSettings,
    pub spot: TopicSettings,
    pub tilt: TopicSettings,
    pub station: TopicSettings,
    pub pose: TopicSettings,
    pub truth: TopicSettings,
    pub stats: TopicSettings,
}

impl Default for TopicsConfig {
    fn default() -> Self {
        let small = TopicSettings::default();
        Self {
            safe_overflow: true,
            // 1.3 MB each: publisher memory = subscribers · (buffer + 2 borrowed) + 2 loaned chunks.
            frames: TopicSettings {
                max_publishers: 2,
                max_subscribers: 3,
                buffer: 2,
                history: 0,
            },
            spot: small,
            tilt: small,
            station: small,
            pose: TopicSettings { buffer: 64, ..small },
            truth: TopicSettings { buffer: 64, ..small },
            stats: TopicSettings {
                max_publishers: 16,
                buffer: 32,
                ..small
            },
        }
    }
}

impl TopicsConfig {
    pub fn get(&self, topic: &str) -> TopicSettings {
        use tspose_ipc_types::topic::*;
        match topic {
            FRAMES => self.frames,
            SPOT => self.spot,
            TILT => self.tilt,
            STATION => self.station,
            POSE => self.pose,
            TRUTH => self.truth,
            STATS => self.stats,
            _ => TopicSettings::default(),
        }
    }
}
