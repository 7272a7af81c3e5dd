//! The status line `tspose run` prints once a second: poses in the last second, the newest
//! pose, the end-to-end latency of the last second, the services not ready.

use crate::stats::{Latencies, is_clean};
use crate::supervisor::Observer;
use std::io::Write;
use tspose_ipc_types::{Pose, pose_flags};
use tspose_node::{Input, Subscriber};

/// One second of poses.
pub struct StatusLine<'s> {
    poses: &'s Subscriber<Pose>,
    window_poses: u64,
    latencies: Latencies,
    last_pose: Option<Pose>,
}

impl<'s> StatusLine<'s> {
    /// Watches `poses` (a subscription of its own, so it sees every pose).
    pub fn new(poses: &'s Subscriber<Pose>) -> Self {
        Self {
            poses,
            window_poses: 0,
            latencies: Latencies::default(),
            last_pose: None,
        }
    }

    /// The line for the window so far, and a new window.
    pub fn take_line(&mut self, elapsed_s: f64, down: &[&str]) -> String {
        let line = self.line(elapsed_s, down);
        self.window_poses = 0;
        self.latencies.reset();
        line
    }

    /// The line for the window so far, `elapsed_s` into the run.
    pub fn line(&self, elapsed_s: f64, down: &[&str]) -> String {
        let (p50, p99) = match self.latencies.get("end_to_end") {
            Some(h) if !h.is_empty() => (
                h.value_at_quantile(0.5) as f64 / 1e3,
                h.value_at_quantile(0.99) as f64 / 1e3,
            ),
            _ => (f64::NAN, f64::NAN),
        };
        let last = self
            .last_pose
            .map_or_else(|| "no pose yet".to_string(), |p| describe(&p));
        let down = if down.is_empty() {
            String::new()
        } else {
            format!(" | down: {}", down.join(","))
        };
        format!(
            "t {elapsed_s:6.1} s | {:5.1} poses/s | {last} | e2e p50 {p50:.0} µs p99 {p99:.0} µs{down}",
            self.window_poses as f64,
        )
    }
}

fn describe(p: &Pose) -> String {
    if p.flags & pose_flags::VALID == 0 {
        return format!("invalid pose, flags {:#x}", p.flags);
    }
    format!(
        "x {:.4} y {:.4} z {:.4} m, roll {:.4} pitch {:.4} yaw {:.4}°{}",
        p.position_m[0],
        p.position_m[1],
        p.position_m[2],
        p.roll_rad.to_degrees(),
        p.pitch_rad.to_degrees(),
        p.yaw_rad.to_degrees(),
        if is_clean(p) { "" } else { " (flagged)" }
    )
}

impl<'s> Observer<'s> for StatusLine<'s> {
    fn inputs(&self) -> Vec<Input<'s>> {
        vec![self.poses.input()]
    }

    fn on_input(&mut self, _input: &str) {
        let r = self.poses.drain(|p| {
            self.window_poses += 1;
            self.latencies.record(p);
            self.last_pose = Some(*p);
        });
        if let Err(e) = r {
            tracing::warn!("{e}");
        }
    }

    fn on_ready(&mut self, _now_ns: u64) {
        self.window_poses = 0;
        self.latencies.reset();
    }

    fn on_second(&mut self, elapsed_s: f64, down: &[&str]) {
        let line = self.take_line(elapsed_s, down);
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{line}");
        let _ = out.flush();
    }
}
