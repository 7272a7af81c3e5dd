//! The run summary `tspose run --summary-json` writes (schema in README.md, "Run summary"):
//! counts, rates, losses, CPU, restarts, latency and the error against truth, computed from
//! what the monitor observed and the services' plans (which topics each publishes and
//! subscribes), never from service kinds.

use crate::monitor::Observed;
use crate::stats::SpanLatency;
use crate::supervisor::{Restarts, ServicePlan};
use serde::Serialize;
use std::collections::BTreeMap;
use tspose_ipc_types::{ServiceStats, topic};

/// Topics fed by acquisition devices: their publishers' errors are device errors.
const ACQUISITION_TOPICS: [&str; 3] = [topic::FRAMES, topic::TILT, topic::STATION];

/// Monte Carlo trials for the yaw σ predicted from the measured spot noise.
const MONTECARLO_TRIALS: usize = 4000;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunSummary {
    pub instance: String,
    pub duration_s: f64,
    pub frames: u64,
    pub poses: u64,
    pub clean_poses: u64,
    pub pose_rate_hz: f64,
    pub dropped: Dropped,
    pub truth_error: TruthErrorSummary,
    pub latency_us: BTreeMap<String, SpanLatency>,
    pub cpu_percent: BTreeMap<String, f64>,
    pub render_cpu_percent: f64,
    pub pipeline_cpu_percent_without_render: f64,
    pub restarts: BTreeMap<String, Restarts>,
    pub rates_hz: Rates,
    pub device_errors: BTreeMap<String, u64>,
}

/// Messages lost on the way (sequence gaps seen by the subscribers).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Dropped {
    pub frames: u64,
    pub spots: u64,
    pub poses: u64,
}

/// Publishing rates of the acquisition streams.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Rates {
    pub frames: f64,
    pub tilt: f64,
    pub station: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TruthErrorSummary {
    pub position_rms_mm: f64,
    pub roll_rms_deg: f64,
    pub pitch_rms_deg: f64,
    pub yaw_rms_deg: f64,
    pub poses_compared: u64,
    /// Compared poses more than 50 ms from their frame's true instant (a timing failure).
    pub poses_time_off_50ms: u64,
    /// Clean poses whose frame's truth never came (not compared).
    pub poses_without_truth: u64,
    pub spot_rms_px: SpotRms,
    /// What `tspose montecarlo spot` predicts for the measured spot noise (fig 7 set-up).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub montecarlo_yaw_sigma_deg: Option<f64>,
}

/// Centroid error against the rendered spot centre, per image axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SpotRms {
    pub u: f64,
    pub v: f64,
    pub n: u64,
}

/// What a run of `elapsed_s` seconds gave.
pub fn summarize(
    instance: &str,
    elapsed_s: f64,
    plans: &[ServicePlan],
    observed: &Observed,
    restarts: BTreeMap<String, Restarts>,
) -> RunSummary {
    let elapsed_ns = (elapsed_s * 1e9).max(1.0);
    let percent = |ns: u64| 100.0 * ns as f64 / elapsed_ns;
    let publishing = |t: &'static str| plans.iter().filter(move |p| p.publishes(t));
    let lost_inputs_of_subscribers = |t: &str| -> u64 {
        plans
            .iter()
            .filter(|p| p.subscribes(t))
            .map(|p| observed.total(&p.name, |s| s.lost_inputs))
            .sum()
    };
    let frames = publishing(topic::FRAMES)
        .flat_map(|p| observed.lives_of(&p.name))
        .map(|l| l.during_run(|s| s.published))
        .sum();
    let rate_hz = |t: &'static str| rate_hz(publishing(t), observed, elapsed_s);
    let device_errors = plans
        .iter()
        .filter(|p| ACQUISITION_TOPICS.iter().any(|t| p.publishes(t)))
        .map(|p| (p.name.clone(), observed.total(&p.name, |s| s.errors)))
        .collect();
    let cpu_ns = |p: &ServicePlan, counter: fn(&ServiceStats) -> u64| -> u64 {
        observed.lives_of(&p.name).map(|l| l.during_run(counter)).sum()
    };
    let cpu_percent: BTreeMap<String, f64> = plans
        .iter()
        .map(|p| (p.name.clone(), percent(cpu_ns(p, |s| s.process_cpu_ns))))
        .collect();
    let render_cpu_percent = percent(plans.iter().map(|p| cpu_ns(p, |s| s.sim_cpu_ns)).sum());
    let pipeline_cpu_percent = cpu_percent.values().sum::<f64>();
    RunSummary {
        instance: instance.to_string(),
        duration_s: elapsed_s,
        frames,
        poses: observed.poses,
        clean_poses: observed.clean_poses,
        pose_rate_hz: observed.poses as f64 / elapsed_s.max(1e-9),
        dropped: Dropped {
            frames: lost_inputs_of_subscribers(topic::FRAMES),
            spots: lost_inputs_of_subscribers(topic::SPOT),
            poses: observed.lost_poses,
        },
        truth_error: truth_error(observed),
        latency_us: observed.latencies.summary_us(),
        cpu_percent,
        render_cpu_percent,
        pipeline_cpu_percent_without_render: pipeline_cpu_percent - render_cpu_percent,
        restarts,
        rates_hz: Rates {
            frames: rate_hz(topic::FRAMES),
            tilt: rate_hz(topic::TILT),
            station: rate_hz(topic::STATION),
        },
        device_errors,
    }
}

/// Messages a second published by these services over each process's own stats timeline
/// (the last stats before the run against the last one received), so that samples published
/// before the run or while the pipeline stops are not counted. Lives begun during the run
/// count whole, over the run's duration.
fn rate_hz<'a>(
    publishers: impl Iterator<Item = &'a ServicePlan>,
    observed: &Observed,
    elapsed_s: f64,
) -> f64 {
    let (mut published, mut span_ns) = (0u64, 0u64);
    for life in publishers.flat_map(|p| observed.lives_of(&p.name)) {
        published += life.during_run(|s| s.published);
        if let Some(ns) = life.run_span_ns() {
            span_ns = span_ns.max(ns);
        }
    }
    let span_s = if span_ns > 0 {
        span_ns as f64 * 1e-9
    } else {
        elapsed_s
    };
    published as f64 / span_s.max(1e-9)
}

fn truth_error(observed: &Observed) -> TruthErrorSummary {
    let e = &observed.truth_error;
    let rms = e.rms();
    let (u, v) = e.spot.rms_px();
    let sigma_px = ((u * u + v * v) / 2.0).sqrt();
    let montecarlo_yaw_sigma_deg = (e.spot.n > 0 && sigma_px.is_finite()).then(|| {
        tspose_analysis::spot_yaw_sigma(&[sigma_px], MONTECARLO_TRIALS, 1)[0]
            .summary
            .yaw_sigma_deg
    });
    TruthErrorSummary {
        position_rms_mm: rms.position_mm,
        roll_rms_deg: rms.roll_deg,
        pitch_rms_deg: rms.pitch_deg,
        yaw_rms_deg: rms.yaw_deg,
        poses_compared: e.n,
        poses_time_off_50ms: e.time_off,
        poses_without_truth: e.unmatched,
        spot_rms_px: SpotRms { u, v, n: e.spot.n },
        montecarlo_yaw_sigma_deg,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::launchfile::RestartPolicy;
    use crate::monitor::ServiceLife;
    use std::path::PathBuf;
    use tspose_ipc_types::{Pose, SpotCentroid, Truth, stage};

    /// The key paths of `tspose run launch/demo.toml --summary-json` (scripts read them; new
    /// keys are added here, none may go).
    const DEMO_KEYS: &str = "
        clean_poses cpu_percent.camera cpu_percent.fusion cpu_percent.inclinometer
        cpu_percent.spot cpu_percent.station device_errors.camera device_errors.inclinometer
        device_errors.station dropped.frames dropped.poses dropped.spots duration_s frames
        instance pipeline_cpu_percent_without_render pose_rate_hz poses rates_hz.frames
        rates_hz.station rates_hz.tilt render_cpu_percent restarts.camera.count
        restarts.camera.ready_ms restarts.fusion.count restarts.fusion.ready_ms
        restarts.inclinometer.count restarts.inclinometer.ready_ms restarts.spot.count
        restarts.spot.ready_ms restarts.station.count restarts.station.ready_ms
        truth_error.montecarlo_yaw_sigma_deg truth_error.pitch_rms_deg
        truth_error.poses_compared truth_error.poses_time_off_50ms truth_error.poses_without_truth
        truth_error.position_rms_mm truth_error.roll_rms_deg
        truth_error.spot_rms_px.n truth_error.spot_rms_px.u truth_error.spot_rms_px.v
        truth_error.yaw_rms_deg";

    fn key_paths(v: &serde_json::Value, prefix: &str, out: &mut Vec<String>) {
        match v {
            serde_json::Value::Object(m) => {
                for (k, x) in m {
                    let path = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    key_paths(x, &path, out);
                }
            }
            _ => out.push(prefix.to_string()),
        }
    }

    fn demo_plans() -> Vec<ServicePlan> {
        use tspose_ipc_types::topic::{FRAMES, POSE, SPOT, STATION, TILT, TRUTH};
        let owned = |topics: &[&str]| topics.iter().map(|t| t.to_string()).collect();
        let demo: [(&str, &[&str], &[&str]); 5] = [
            ("camera", &[FRAMES, TRUTH], &[]),
            ("spot", &[SPOT], &[FRAMES]),
            ("inclinometer", &[TILT], &[]),
            ("station", &[STATION], &[]),
            ("fusion", &[POSE], &[SPOT, TILT, STATION]),
        ];
        demo.into_iter()
            .map(|(name, publishes, subscribes)| ServicePlan {
                name: name.into(),
                spec_path: PathBuf::from(format!("{name}.spec.toml")),
                restart: RestartPolicy::OnFailure,
                start_rank: crate::registry::kind(name).unwrap().start_rank(),
                publishes: owned(publishes),
                subscribes: owned(subscribes),
            })
            .collect()
    }

    fn life(
        name: &str,
        pid: u32,
        at_ready: Option<ServiceStats>,
        last: ServiceStats,
    ) -> ((String, u32), ServiceLife) {
        let mut last = last;
        last.set_service(name);
        ((name.to_string(), pid), ServiceLife { at_ready, last })
    }

    /// A demo-like run: every span measured, one truth-matched pose and spot, stats of each
    /// service (the camera restarted once).
    fn observed() -> Observed {
        let mut o = Observed::default();
        let mut p = Pose {
            frame_sequence: 1,
            time_ns: 10,
            ..Pose::default()
        };
        for (i, s) in [
            stage::ACQUIRED,
            stage::SOURCE_PUBLISHED,
            stage::SPOT_RECEIVED,
            stage::SPOT_PUBLISHED,
            stage::FUSION_RECEIVED,
            stage::POSE_PUBLISHED,
        ]
        .into_iter()
        .enumerate()
        {
            p.trail.stamp(s, 1_000 * (i as u64 + 1));
        }
        o.latencies.record(&p);
        o.truth_error.push_pose(&p);
        o.truth_error.push_spot(&SpotCentroid {
            frame_sequence: 1,
            u_px: 640.5,
            v_px: 512.0,
            ..SpotCentroid::default()
        });
        o.truth_error.push_truth(Truth {
            frame_sequence: 1,
            time_ns: 10,
            spot_u_px: 640.0,
            spot_v_px: 512.0,
            ..Truth::default()
        });
        o.poses = 100;
        o.clean_poses = 99;
        let stats = |time_ns: u64, published: u64, cpu_ms: u64, errors: u64| ServiceStats {
            time_ns,
            published,
            errors,
            lost_inputs: 1,
            process_cpu_ns: cpu_ms * 1_000_000,
            sim_cpu_ns: cpu_ms * 500_000,
            ..ServiceStats::default()
        };
        for (i, name) in ["camera", "spot", "inclinometer", "station", "fusion"]
            .iter()
            .enumerate()
        {
            let pid = 100 + i as u32;
            let (k, l) = life(
                name,
                pid,
                Some(stats(1_000_000_000, 10, 10, 0)),
                stats(2_000_000_000, 110, 20, 2),
            );
            o.lives.insert(k, l);
        }
        let (k, l) = life("camera", 200, None, stats(1_500_000_000, 50, 5, 1));
        o.lives.insert(k, l);
        o
    }

    fn summary() -> RunSummary {
        let mut restarts = BTreeMap::new();
        for p in demo_plans() {
            restarts.insert(p.name.clone(), Restarts::default());
        }
        summarize("demo", 1.0, &demo_plans(), &observed(), restarts)
    }

    #[test]
    fn keys_are_those_scripts_read() {
        let json = serde_json::to_value(summary()).unwrap();
        let mut keys = Vec::new();
        key_paths(&json, "", &mut keys);
        for span in [
            "acquired_to_published",
            "camera_to_spot",
            "end_to_end",
            "fusion",
            "spot",
            "spot_to_fusion",
        ] {
            for q in ["count", "max", "p50", "p99", "p999"] {
                let key = format!("latency_us.{span}.{q}");
                assert!(keys.contains(&key), "{key} missing in {json}");
                keys.retain(|k| *k != key);
            }
        }
        keys.sort();
        let mut expected: Vec<String> = DEMO_KEYS.split_whitespace().map(String::from).collect();
        expected.sort();
        assert_eq!(keys, expected);
    }

    #[test]
    fn counts_follow_the_plans_topics() {
        let s = summary();
        // Two camera lives: 100 frames during the run from the first, 50 from the restart.
        assert_eq!(s.frames, 150);
        assert!((s.rates_hz.frames - 150.0).abs() < 1e-9, "{:?}", s.rates_hz);
        assert!((s.rates_hz.tilt - 100.0).abs() < 1e-9);
        // Lost inputs of the frame subscriber (spot), of the spot subscriber (fusion).
        assert_eq!((s.dropped.frames, s.dropped.spots), (1, 1));
        // Device errors: acquisition publishers only, over all their lives.
        assert_eq!(
            s.device_errors.keys().collect::<Vec<_>>(),
            ["camera", "inclinometer", "station"]
        );
        assert_eq!(s.device_errors["camera"], 3);
        // CPU from the stats: 10 ms over 1 s, plus the restarted camera's 5 ms.
        assert!((s.cpu_percent["spot"] - 1.0).abs() < 1e-9);
        assert!((s.cpu_percent["camera"] - 1.5).abs() < 1e-9);
        assert!(
            (s.render_cpu_percent - 0.5 * 5.5).abs() < 1e-9,
            "{}",
            s.render_cpu_percent
        );
        assert!((s.pipeline_cpu_percent_without_render - (5.5 - 2.75)).abs() < 1e-9);
        assert!((s.truth_error.spot_rms_px.u - 0.5).abs() < 1e-9);
        assert!(s.truth_error.montecarlo_yaw_sigma_deg.is_some_and(|v| v > 0.0));
    }
}
