//! Sizes of the shared-memory services, the same for every process of an instance (they are
//! checked when a service is opened, so they come from the launch file, never from a service).

use crate::NodeError;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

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
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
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
    pub health: TopicSettings,
    /// Further topics by name (e.g. one pose topic per fusion process of `tspose evaluate`).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub extra: BTreeMap<String, TopicSettings>,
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
            health: TopicSettings {
                max_publishers: 16,
                buffer: 32,
                ..small
            },
            extra: BTreeMap::new(),
        }
    }
}

impl TopicsConfig {
    /// The sizes of a topic; a topic that is neither built in nor in `extra` is an error
    /// (it would otherwise get sizes no other process agrees on).
    pub fn get(&self, topic: &str) -> Result<TopicSettings, NodeError> {
        use tspose_ipc_types::topic::*;
        Ok(match topic {
            FRAMES => self.frames,
            SPOT => self.spot,
            TILT => self.tilt,
            STATION => self.station,
            POSE => self.pose,
            TRUTH => self.truth,
            STATS => self.stats,
            HEALTH => self.health,
            other => *self.extra.get(other).ok_or_else(|| NodeError::UnknownTopic {
                topic: other.to_string(),
                known: self.names(),
            })?,
        })
    }

    /// Every topic with sizes.
    pub fn names(&self) -> Vec<String> {
        tspose_ipc_types::topic::ALL
            .iter()
            .map(|t| t.to_string())
            .chain(self.extra.keys().cloned())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_topics_are_errors() {
        let mut t = TopicsConfig::default();
        assert!(t.get("pose").is_ok());
        let e = t.get("pose_latest").unwrap_err().to_string();
        assert!(e.contains("pose_latest") && e.contains("stats"), "{e}");
        t.extra.insert("pose_latest".into(), t.pose);
        assert_eq!(t.get("pose_latest").unwrap(), t.pose);
        let bad: Result<TopicsConfig, _> = toml::from_str("framez = { buffer = 2 }");
        assert!(bad.unwrap_err().to_string().contains("framez"));
    }
}
