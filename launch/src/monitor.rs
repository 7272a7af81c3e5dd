//! What the launcher watches while a pipeline runs: the pose, truth, spot and stats topics,
//! and what it accumulates from them (latency histograms, error against truth, the stats of
//! each service life, pose counts).

use crate::stats::{Latencies, TruthError, is_clean};
use crate::supervisor::Observer;
use std::collections::BTreeMap;
use tspose_ipc_types::{Pose, ServiceStats, SpotCentroid, Truth, spot_flags, topic};
use tspose_node::{Input, NodeError, Runtime, Subscriber};

/// The launcher's subscriptions.
pub struct MonitorTopics {
    pub poses: Subscriber<Pose>,
    /// With a simulated scene only: the truth, and the spots to compare with it.
    pub truth: Option<(Subscriber<Truth>, Subscriber<SpotCentroid>)>,
    pub stats: Subscriber<ServiceStats>,
}

impl MonitorTopics {
    /// `with_truth`: the run has a simulated scene. Without one the launcher does not
    /// subscribe to the spots: it would wake between spot and fusion, on their cores, for
    /// nothing.
    pub fn open(rt: &Runtime, with_truth: bool) -> Result<Self, NodeError> {
        let truth = if with_truth {
            Some((rt.subscriber(topic::TRUTH)?, rt.subscriber(topic::SPOT)?))
        } else {
            None
        };
        Ok(Self {
            poses: rt.subscriber(topic::POSE)?,
            truth,
            stats: rt.subscriber(topic::STATS)?,
        })
    }
}

/// The stats of one process of a service (one life: restarts are new lives).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServiceLife {
    /// The newest stats when the run's clock started (none for lives begun later).
    pub at_ready: Option<ServiceStats>,
    /// The newest stats received (a service sends a last one when it stops).
    pub last: ServiceStats,
}

impl ServiceLife {
    /// How much `counter` grew over the run: since the run started, or over this whole life
    /// if it began later.
    pub fn during_run(&self, counter: impl Fn(&ServiceStats) -> u64) -> u64 {
        let base = self.at_ready.as_ref().map_or(0, &counter);
        counter(&self.last).saturating_sub(base)
    }

    /// The span of this life's stats timeline inside the run (ns), if it has two points.
    pub fn run_span_ns(&self) -> Option<u64> {
        let first = self.at_ready?;
        (self.last.time_ns > first.time_ns).then(|| self.last.time_ns - first.time_ns)
    }
}

/// What the monitor accumulated; plain data (the run summary is computed from it).
#[derive(Default)]
pub struct Observed {
    /// Per-span latency of every pose since the run started.
    pub latencies: Latencies,
    /// Clean poses and valid spots against the simulator's truth.
    pub truth_error: TruthError,
    /// Poses received since the run started.
    pub poses: u64,
    /// Of those, valid and without quality flags.
    pub clean_poses: u64,
    /// Poses the launcher missed (sequence gaps on its subscription).
    pub lost_poses: u64,
    /// Stats by (service name, pid).
    pub lives: BTreeMap<(String, u32), ServiceLife>,
}

impl Observed {
    /// The lives of one service.
    pub fn lives_of<'a>(&'a self, service: &'a str) -> impl Iterator<Item = &'a ServiceLife> + 'a {
        self.lives
            .iter()
            .filter(move |((name, _), _)| name == service)
            .map(|(_, life)| life)
    }

    /// A counter of a service summed over its lives, whole lives counted.
    pub fn total(&self, service: &str, counter: impl Fn(&ServiceStats) -> u64) -> u64 {
        self.lives_of(service).map(|l| counter(&l.last)).sum()
    }
}

/// The launcher's observer of a run.
pub struct Monitor<'s> {
    topics: &'s MonitorTopics,
    observed: Observed,
}

impl<'s> Monitor<'s> {
    pub fn new(topics: &'s MonitorTopics) -> Self {
        Self {
            topics,
            observed: Observed::default(),
        }
    }

    pub fn observed(&self) -> &Observed {
        &self.observed
    }
}

impl<'s> Observer<'s> for Monitor<'s> {
    fn inputs(&self) -> Vec<Input<'s>> {
        let t = self.topics;
        let mut inputs = vec![t.poses.input(), t.stats.input()];
        if let Some((truths, spots)) = &t.truth {
            inputs.extend([truths.input(), spots.input()]);
        }
        inputs
    }

    fn on_input(&mut self, input: &str) {
        let (t, o) = (self.topics, &mut self.observed);
        let r = match input {
            topic::POSE => t.poses.drain(|p| {
                o.poses += 1;
                o.latencies.record(p);
                if is_clean(p) {
                    o.clean_poses += 1;
                    o.truth_error.push_pose(p);
                }
            }),
            topic::TRUTH => t.truth.as_ref().map_or(Ok(0), |(truths, _)| {
                truths.drain(|truth| o.truth_error.push_truth(*truth))
            }),
            topic::SPOT => t.truth.as_ref().map_or(Ok(0), |(_, spots)| {
                spots.drain(|s| {
                    if s.flags & spot_flags::VALID != 0 {
                        o.truth_error.push_spot(s);
                    }
                })
            }),
            topic::STATS => t.stats.drain(|s| {
                o.lives
                    .entry((s.service_name().to_string(), s.pid))
                    .and_modify(|life| life.last = *s)
                    .or_insert(ServiceLife {
                        at_ready: None,
                        last: *s,
                    });
            }),
            _ => Ok(0),
        };
        if let Err(e) = r {
            tracing::warn!("{e}");
        }
        o.lost_poses = t.poses.lost();
    }

    fn on_ready(&mut self, _now_ns: u64) {
        let o = &mut self.observed;
        o.latencies.reset();
        o.poses = 0;
        o.clean_poses = 0;
        for life in o.lives.values_mut() {
            life.at_ready = Some(life.last);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn without_a_scene_the_launcher_wakes_for_no_spot() {
        let instance = format!("montopics{}", std::process::id());
        let rt = Runtime::new_tool(&instance, "launcher", tspose_node::TopicsConfig::default()).unwrap();
        let names = |t: &MonitorTopics| -> Vec<String> {
            Monitor::new(t)
                .inputs()
                .iter()
                .map(|i| i.name.to_string())
                .collect()
        };
        let live = MonitorTopics::open(&rt, false).unwrap();
        assert_eq!(names(&live), [topic::POSE, topic::STATS]);
        let simulated = MonitorTopics::open(&rt, true).unwrap();
        assert_eq!(
            names(&simulated),
            [topic::POSE, topic::STATS, topic::TRUTH, topic::SPOT]
        );
    }

    fn stats(time_ns: u64, published: u64) -> ServiceStats {
        ServiceStats {
            time_ns,
            published,
            ..ServiceStats::default()
        }
    }

    #[test]
    fn a_life_counts_from_the_run_start_or_from_its_own_start() {
        let old = ServiceLife {
            at_ready: Some(stats(1_000, 10)),
            last: stats(3_000, 30),
        };
        assert_eq!(old.during_run(|s| s.published), 20);
        assert_eq!(old.run_span_ns(), Some(2_000));
        let restarted = ServiceLife {
            at_ready: None,
            last: stats(3_000, 7),
        };
        assert_eq!(restarted.during_run(|s| s.published), 7);
        assert_eq!(restarted.run_span_ns(), None);
    }
}
