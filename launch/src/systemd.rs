//! The service manager's side of a run (`Type=notify` units): when `NOTIFY_SOCKET` is set,
//! `tspose run` sends `READY=1` once every service is ready, `STATUS=` with the status line
//! each second, `WATCHDOG=1` at half of `WATCHDOG_USEC` while every service is alive and
//! producing, `EXTEND_TIMEOUT_USEC` while a slow service starts (an instrument's lock-in),
//! and `STOPPING=1` when the run ends. The children never see `NOTIFY_SOCKET`.

use crate::status::StatusLine;
use crate::supervisor::{Observer, ServicePlan};
use sd_notify::NotifyState;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use tspose_ipc_types::{ServiceStats, topic};
use tspose_node::{Input, Subscriber};

/// How long a service may go without a stats message, or a producer without publishing,
/// before the watchdog pings stop (services send their stats once a second).
pub const STALL_LIMIT: Duration = Duration::from_secs(3);

/// Whether the launcher runs under a service manager that listens.
pub fn enabled() -> bool {
    std::env::var_os("NOTIFY_SOCKET").is_some()
}

/// What the watchdog knows of one service.
#[derive(Debug, Clone, Copy)]
struct Liveness {
    /// A stats message arrived.
    seen: Instant,
    /// The `published` count of the last stats message and when it last grew.
    published: u64,
    progressed: Instant,
}

/// The watchdog's judgement: every service heard from within [`STALL_LIMIT`], every one that
/// publishes data (anything but `stats`) publishing within it; `Err` names the first that is not.
fn healthy(
    plans: &[ServicePlan],
    alive: &BTreeMap<String, Liveness>,
    now: Instant,
    down: &[&str],
) -> Result<(), String> {
    for plan in plans {
        if down.contains(&plan.name.as_str()) {
            return Err(format!("{} is not ready", plan.name));
        }
        let Some(l) = alive.get(&plan.name) else {
            return Err(format!("{}: no stats yet", plan.name));
        };
        if now.duration_since(l.seen) > STALL_LIMIT {
            return Err(format!(
                "{}: no stats for {:?}",
                plan.name,
                now.duration_since(l.seen)
            ));
        }
        if !plan.publishes.is_empty() && now.duration_since(l.progressed) > STALL_LIMIT {
            return Err(format!(
                "{}: nothing published for {:?}",
                plan.name,
                now.duration_since(l.progressed)
            ));
        }
    }
    Ok(())
}

/// The notifier, an observer of the run.
pub struct Systemd<'s> {
    plans: Vec<ServicePlan>,
    stats: &'s Subscriber<ServiceStats>,
    status: StatusLine<'s>,
    alive: BTreeMap<String, Liveness>,
    watchdog_period: Option<Duration>,
    next_ping: Option<Instant>,
    ready: bool,
    /// The last reason the pings stopped (logged when it changes).
    unhealthy: Option<String>,
}

fn send(states: &[NotifyState]) {
    if let Err(e) = sd_notify::notify(states) {
        tracing::warn!("sd_notify: {e}");
    }
}

impl<'s> Systemd<'s> {
    /// `poses` and `stats` are subscriptions of its own (it sees every message).
    pub fn new(
        plans: &[ServicePlan],
        poses: &'s Subscriber<tspose_ipc_types::Pose>,
        stats: &'s Subscriber<ServiceStats>,
    ) -> Self {
        // Pings at half the interval systemd allows (sd_watchdog_enabled(3)).
        let watchdog_period = sd_notify::watchdog_enabled().map(|d| d / 2);
        tracing::info!(?watchdog_period, "notifying the service manager");
        Self {
            plans: plans.to_vec(),
            stats,
            status: StatusLine::new(poses),
            alive: BTreeMap::new(),
            watchdog_period,
            next_ping: None,
            ready: false,
            unhealthy: None,
        }
    }
}

impl<'s> Observer<'s> for Systemd<'s> {
    fn inputs(&self) -> Vec<Input<'s>> {
        let mut inputs = self.status.inputs();
        inputs.push(self.stats.input());
        inputs
    }

    fn on_input(&mut self, input: &str) {
        if input != topic::STATS {
            self.status.on_input(input);
            return;
        }
        let now = Instant::now();
        let alive = &mut self.alive;
        let r = self.stats.drain(|s| {
            let name = s.service_name().to_string();
            let e = alive.entry(name).or_insert(Liveness {
                seen: now,
                published: s.published,
                progressed: now,
            });
            e.seen = now;
            // A restarted life starts its count again: that is progress too.
            if s.published != e.published {
                e.published = s.published;
                e.progressed = now;
            }
        });
        if let Err(e) = r {
            tracing::warn!("{e}");
        }
    }

    fn on_starting(&mut self, service: &str, ready_timeout: Duration) {
        if self.ready {
            return;
        }
        // The unit's TimeoutStartSec is extended by this service's start-up allowance.
        let usec = u32::try_from(ready_timeout.as_micros()).unwrap_or(u32::MAX);
        let status = format!("starting {service}");
        send(&[NotifyState::ExtendTimeoutUsec(usec), NotifyState::Status(&status)]);
    }

    fn on_ready(&mut self, now_ns: u64) {
        self.status.on_ready(now_ns);
        if !self.ready {
            self.ready = true;
            send(&[NotifyState::Ready, NotifyState::Status("all services ready")]);
            self.next_ping = self.watchdog_period.map(|_| Instant::now());
        }
    }

    fn on_second(&mut self, elapsed_s: f64, down: &[&str]) {
        let line = self.status.take_line(elapsed_s, down);
        send(&[NotifyState::Status(&line)]);
    }

    fn on_supervise(&mut self, now: Instant, down: &[&str]) {
        let (Some(period), Some(next)) = (self.watchdog_period, self.next_ping) else {
            return;
        };
        if now < next {
            return;
        }
        match healthy(&self.plans, &self.alive, now, down) {
            Ok(()) => {
                if let Some(why) = self.unhealthy.take() {
                    tracing::info!("watchdog pings resume (was: {why})");
                }
                send(&[NotifyState::Watchdog]);
                self.next_ping = Some(now + period);
            }
            Err(why) => {
                if self.unhealthy.as_deref() != Some(why.as_str()) {
                    tracing::warn!("watchdog pings withheld: {why}");
                    self.unhealthy = Some(why);
                }
            }
        }
    }

    fn on_stopping(&mut self) {
        send(&[NotifyState::Stopping, NotifyState::Status("stopping")]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::launchfile::RestartPolicy;

    fn plan(name: &str, publishes: &[&str]) -> ServicePlan {
        ServicePlan {
            name: name.into(),
            spec_path: "x".into(),
            restart: RestartPolicy::OnFailure,
            start_rank: 0,
            publishes: publishes.iter().map(|t| t.to_string()).collect(),
            subscribes: vec![],
        }
    }

    #[test]
    fn stalled_or_silent_services_stop_the_pings() {
        let t0 = Instant::now();
        let plans = [plan("camera", &["frames"]), plan("emulator", &[])];
        let fresh = Liveness {
            seen: t0,
            published: 5,
            progressed: t0,
        };
        let mut alive = BTreeMap::from([("camera".to_string(), fresh), ("emulator".to_string(), fresh)]);
        let soon = t0 + Duration::from_secs(1);
        assert_eq!(healthy(&plans, &alive, soon, &[]), Ok(()));
        assert!(
            healthy(&plans, &alive, soon, &["camera"])
                .unwrap_err()
                .contains("not ready")
        );
        let later = t0 + STALL_LIMIT + Duration::from_secs(1);
        assert!(
            healthy(&plans, &alive, later, &[])
                .unwrap_err()
                .contains("no stats")
        );
        // Stats keep coming but nothing is published: a stalled producer.
        alive.get_mut("camera").unwrap().seen = later;
        alive.get_mut("emulator").unwrap().seen = later;
        assert!(
            healthy(&plans, &alive, later, &[])
                .unwrap_err()
                .contains("nothing published")
        );
        alive.get_mut("camera").unwrap().progressed = later;
        assert_eq!(healthy(&plans, &alive, later, &[]), Ok(()));
        alive.remove("emulator");
        assert!(
            healthy(&plans, &alive, later, &[])
                .unwrap_err()
                .contains("emulator")
        );
    }
}
