//! `tspose echo TOPIC` and `tspose monitor`: attach to a running pipeline.

use crate::stats::Latencies;
use anyhow::Result;
use std::io::Write;
use std::time::Duration;
use tspose_ipc_types::{Pose, ServiceStats, SpotCentroid, StationObservation, TiltSample, topic};
use tspose_node::{EventHandler, Flow, OnInput, Runtime, TopicsConfig, monotonic_ns};

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum EchoTopic {
    Pose,
    Spot,
    Tilt,
    Station,
}

#[derive(clap::Args)]
pub struct EchoArgs {
    #[arg(value_enum)]
    topic: EchoTopic,
    #[arg(long, default_value = "demo")]
    instance: String,
    /// Stop after this many messages.
    #[arg(long)]
    count: Option<u64>,
}

#[derive(clap::Args)]
pub struct MonitorArgs {
    #[arg(long, default_value = "demo")]
    instance: String,
    /// Stop after this many seconds.
    #[arg(long)]
    duration: Option<f64>,
}

/// Each stage's stamp after `acquired` (µs), e.g. `source_published +12.0`.
fn trail_after_acquired(p: &Pose) -> String {
    let stamps = &p.trail.stamps_ns;
    let acquired = stamps[tspose_ipc_types::stage::ACQUIRED];
    tspose_ipc_types::stage::NAMES
        .iter()
        .zip(stamps)
        .skip(1)
        .filter(|(_, t)| **t != 0 && acquired != 0)
        .map(|(name, t)| format!("{name} +{:.1}", (*t as i64 - acquired as i64) as f64 * 1e-3))
        .collect::<Vec<_>>()
        .join(" ")
}

fn line_pose(p: &Pose) -> String {
    format!(
        "pose seq {} frame {} t {} ns | x {:.5} y {:.5} z {:.5} m | roll {:.5} pitch {:.5} yaw {:.5}° | σ yaw {:.5}° | ages spot/tilt/station {:.1}/{:.1}/{:.1} ms | flags {:#06x} policy {} status {} | µs after acquired: {}",
        p.sequence,
        p.frame_sequence,
        p.time_ns,
        p.position_m[0],
        p.position_m[1],
        p.position_m[2],
        p.roll_rad.to_degrees(),
        p.pitch_rad.to_degrees(),
        p.yaw_rad.to_degrees(),
        p.sigma[5].to_degrees(),
        p.input_age_ns[0] as f64 / 1e6,
        p.input_age_ns[1] as f64 / 1e6,
        p.input_age_ns[2] as f64 / 1e6,
        p.flags,
        p.policy,
        tspose_ipc_types::model_status::NAMES
            .get(p.model_status as usize)
            .unwrap_or(&"?"),
        trail_after_acquired(p),
    )
}

pub fn echo(args: &EchoArgs) -> Result<()> {
    crate::launchfile::check_instance(&args.instance)?;
    let rt = Runtime::new_tool(
        &args.instance,
        &format!("echo-{}", std::process::id()),
        TopicsConfig::default(),
    )?;
    let mut n = 0u64;
    let limit = args.count.unwrap_or(u64::MAX);
    let mut out = std::io::stdout().lock();
    macro_rules! echo_topic {
        ($t:ty, $name:expr, $fmt:expr) => {{
            let sub = rt.attach_subscriber::<$t>($name)?;
            rt.run(
                &[sub.input()],
                &mut OnInput(|_| {
                    let _ = sub.drain(|m| {
                        if n < limit {
                            let _ = writeln!(out, "{}", $fmt(m));
                            n += 1;
                        }
                    });
                    if n >= limit { Flow::Stop } else { Flow::Continue }
                }),
            )?;
        }};
    }
    match args.topic {
        EchoTopic::Pose => echo_topic!(Pose, topic::POSE, line_pose),
        EchoTopic::Spot => echo_topic!(SpotCentroid, topic::SPOT, |s: &SpotCentroid| format!(
            "spot seq {} frame {} t {} ns | u {:.3} v {:.3} px | intensity {:.0} DN peak {} area {} comps {} | flags {:#06x}",
            s.sequence,
            s.frame_sequence,
            s.time_ns,
            s.u_px,
            s.v_px,
            s.intensity_dn,
            s.peak_dn,
            s.area_px,
            s.components,
            s.flags
        )),
        EchoTopic::Tilt => echo_topic!(TiltSample, topic::TILT, |s: &TiltSample| format!(
            "tilt seq {} t {} ns | eta {:.5}° theta {:.5}° | flags {:#06x}",
            s.sequence,
            s.time_ns,
            s.eta_rad.to_degrees(),
            s.theta_rad.to_degrees(),
            s.flags
        )),
        EchoTopic::Station => echo_topic!(
            StationObservation,
            topic::STATION,
            |s: &StationObservation| format!(
                "station seq {} t {} ns | hz {:.7} V {:.7} rad d {:.5} m | flags {:#06x} rc {}",
                s.sequence, s.time_ns, s.hz_rad, s.zenith_rad, s.slope_distance_m, s.flags, s.return_code
            )
        ),
    }
    Ok(())
}

struct MonitorLoop<'a> {
    poses: &'a tspose_node::Subscriber<Pose>,
    stats: &'a tspose_node::Subscriber<ServiceStats>,
    window: Latencies,
    poses_in_window: u64,
    last: std::collections::BTreeMap<String, (ServiceStats, ServiceStats)>,
    next_print_ns: u64,
    end_ns: Option<u64>,
}

impl EventHandler for MonitorLoop<'_> {
    fn on_input(&mut self, input: &str) -> Flow {
        let r = if input == topic::POSE {
            self.poses.drain(|p| {
                self.poses_in_window += 1;
                self.window.record(p);
            })
        } else {
            self.stats.drain(|s| {
                let e = self.last.entry(s.service_name().to_string()).or_insert((*s, *s));
                e.0 = e.1;
                e.1 = *s;
            })
        };
        if let Err(e) = r {
            tracing::warn!("{e}");
        }
        Flow::Continue
    }
    fn next_deadline_ns(&mut self) -> Option<u64> {
        Some(
            self.end_ns
                .map_or(self.next_print_ns, |e| e.min(self.next_print_ns)),
        )
    }
    fn on_deadline(&mut self, now_ns: u64) -> Flow {
        if now_ns >= self.next_print_ns {
            let mut text = String::from("\x1b[2J\x1b[H");
            text += &format!(
                "tspose monitor: {:.0} poses/s, pose losses {}\n\n",
                self.poses_in_window as f64,
                self.poses.lost()
            );
            text += &self.window.table();
            text += &format!(
                "\n{:<14} {:>10} {:>10} {:>10} {:>8} {:>8}\n",
                "service", "in/s", "out/s", "lost", "errors", "cpu %"
            );
            for (name, (a, b)) in &self.last {
                let dt = (b.time_ns.saturating_sub(a.time_ns)) as f64 * 1e-9;
                let rate = |x: u64, y: u64| {
                    if dt > 0.0 {
                        y.saturating_sub(x) as f64 / dt
                    } else {
                        0.0
                    }
                };
                let cpu = if dt > 0.0 {
                    100.0 * b.process_cpu_ns.saturating_sub(a.process_cpu_ns) as f64 * 1e-9 / dt
                } else {
                    0.0
                };
                text += &format!(
                    "{name:<14} {:>10.1} {:>10.1} {:>10} {:>8} {:>8.1}\n",
                    rate(a.processed, b.processed),
                    rate(a.published, b.published),
                    b.lost_inputs,
                    b.errors,
                    cpu
                );
            }
            let mut out = std::io::stdout().lock();
            let _ = out.write_all(text.as_bytes());
            let _ = out.flush();
            self.window.reset();
            self.poses_in_window = 0;
            self.next_print_ns += 1_000_000_000;
        }
        if self.end_ns.is_some_and(|e| now_ns >= e) {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }
}

pub fn monitor(args: &MonitorArgs) -> Result<()> {
    crate::launchfile::check_instance(&args.instance)?;
    let rt = Runtime::new_tool(
        &args.instance,
        &format!("monitor-{}", std::process::id()),
        TopicsConfig::default(),
    )?;
    let poses = rt.attach_subscriber::<Pose>(topic::POSE)?;
    let stats = rt.attach_subscriber::<ServiceStats>(topic::STATS)?;
    let now = monotonic_ns();
    let mut handler = MonitorLoop {
        poses: &poses,
        stats: &stats,
        window: Latencies::default(),
        poses_in_window: 0,
        last: Default::default(),
        next_print_ns: now + 1_000_000_000,
        end_ns: args
            .duration
            .map(|d| now + Duration::from_secs_f64(d.max(0.0)).as_nanos() as u64),
    };
    rt.run(&[poses.input(), stats.input()], &mut handler)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tspose_ipc_types::stage;

    #[test]
    fn a_pose_line_shows_each_stage_after_acquired() {
        let mut p = Pose::default();
        p.trail.stamp(stage::ACQUIRED, 1_000_000);
        p.trail.stamp(stage::SOURCE_PUBLISHED, 1_012_000);
        p.trail.stamp(stage::SPOT_RECEIVED, 1_020_500);
        p.trail.stamp(stage::POSE_PUBLISHED, 1_060_000);
        let line = line_pose(&p);
        assert!(
            line.ends_with(
                "µs after acquired: source_published +12.0 spot_received +20.5 pose_published +60.0"
            ),
            "{line}"
        );
        assert!(trail_after_acquired(&Pose::default()).is_empty());
    }
}
