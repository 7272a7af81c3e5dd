//! `tspose status`: the health of every service of a running pipeline, from its `health`
//! topic (each service sends one message a second), as a table or JSON.

use anyhow::Result;
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::Write;
use std::time::Duration;
use tspose_ipc_types::{ServiceHealth, clock_state, health_state, topic};
use tspose_node::{EventHandler, Flow, Runtime, TopicsConfig, monotonic_ns};

#[derive(clap::Args)]
pub struct StatusArgs {
    /// The pipeline's instance.
    #[arg(long, default_value = "demo")]
    pub instance: String,
    /// JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// How long to listen for the services' health messages (they come once a second).
    #[arg(long, default_value_t = 2.5)]
    pub listen_s: f64,
}

/// One service's row.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ServiceStatus {
    pub service: String,
    pub state: String,
    pub pid: u32,
    pub restarts: u32,
    pub input_rate_hz: f64,
    pub output_rate_hz: f64,
    /// `null`: the service does not know what its source should produce.
    pub expected_output_rate_hz: Option<f64>,
    pub errors: u64,
    pub lost_inputs: u64,
    /// Jumps of an input's sequence back or beyond what its rate allows: a sender restarted
    /// (or sent crafted numbers); not counted as lost inputs.
    pub sender_restarts: u32,
    pub clock: String,
    pub last_error_code: u32,
    pub last_error: String,
    /// Seconds since this health message was sent.
    pub age_s: f64,
}

fn name(names: &[&str], v: u32) -> String {
    names
        .get(v as usize)
        .map_or_else(|| format!("unknown({v})"), |n| n.to_string())
}

impl ServiceStatus {
    pub fn from_health(h: &ServiceHealth, now_ns: u64) -> Self {
        Self {
            service: h.service_name().to_string(),
            state: name(&health_state::NAMES, h.state),
            pid: h.pid,
            restarts: h.restarts,
            input_rate_hz: h.input_rate_hz,
            output_rate_hz: h.output_rate_hz,
            expected_output_rate_hz: h
                .expected_output_rate_hz
                .is_finite()
                .then_some(h.expected_output_rate_hz),
            errors: h.errors,
            lost_inputs: h.lost_inputs,
            sender_restarts: h.sender_restarts,
            clock: name(&clock_state::NAMES, h.clock_state),
            last_error_code: h.last_error_code,
            last_error: h.last_error_text().to_string(),
            age_s: now_ns.saturating_sub(h.time_ns) as f64 * 1e-9,
        }
    }
}

/// The table `tspose status` prints.
pub fn table(rows: &[ServiceStatus]) -> String {
    let mut out = format!(
        "{:<22} {:<9} {:>7} {:>4} {:>8} {:>8} {:>8} {:>7} {:>6} {:>7} {:<12} {:>5}  last error\n",
        "service",
        "state",
        "pid",
        "life",
        "in Hz",
        "out Hz",
        "expected",
        "errors",
        "lost",
        "senders",
        "clock",
        "age s"
    );
    for r in rows {
        let expected = r
            .expected_output_rate_hz
            .map_or_else(|| "-".to_string(), |e| format!("{e:.1}"));
        out += &format!(
            "{:<22} {:<9} {:>7} {:>4} {:>8.1} {:>8.1} {:>8} {:>7} {:>6} {:>7} {:<12} {:>5.1}  {}\n",
            r.service,
            r.state,
            r.pid,
            r.restarts,
            r.input_rate_hz,
            r.output_rate_hz,
            expected,
            r.errors,
            r.lost_inputs,
            r.sender_restarts,
            r.clock,
            r.age_s,
            r.last_error
        );
    }
    out
}

struct Listen<'a> {
    sub: &'a tspose_node::Subscriber<ServiceHealth>,
    latest: BTreeMap<String, ServiceHealth>,
    end_ns: u64,
}

impl EventHandler for Listen<'_> {
    fn on_input(&mut self, _input: &str) -> Flow {
        let latest = &mut self.latest;
        if let Err(e) = self.sub.drain(|h| {
            latest.insert(h.service_name().to_string(), *h);
        }) {
            tracing::warn!("{e}");
        }
        Flow::Continue
    }
    fn next_deadline_ns(&mut self) -> Option<u64> {
        Some(self.end_ns)
    }
    fn on_deadline(&mut self, _now_ns: u64) -> Flow {
        Flow::Stop
    }
}

pub fn run(args: &StatusArgs) -> Result<()> {
    crate::launchfile::check_instance(&args.instance)?;
    let rt = Runtime::new_tool(
        &args.instance,
        &format!("status-{}", std::process::id()),
        TopicsConfig::default(),
    )?;
    let sub = rt.attach_subscriber::<ServiceHealth>(topic::HEALTH)?;
    let listen = Duration::from_secs_f64(args.listen_s.clamp(0.1, 60.0));
    let mut handler = Listen {
        sub: &sub,
        latest: BTreeMap::new(),
        end_ns: monotonic_ns() + listen.as_nanos() as u64,
    };
    rt.run(&[sub.input()], &mut handler)?;
    let now = monotonic_ns();
    let rows: Vec<ServiceStatus> = handler
        .latest
        .values()
        .map(|h| ServiceStatus::from_health(h, now))
        .collect();
    if rows.is_empty() {
        anyhow::bail!(
            "no health message from instance `{}` within {:.1} s (is it running?)",
            args.instance,
            listen.as_secs_f64()
        );
    }
    let mut out = std::io::stdout().lock();
    if args.json {
        writeln!(out, "{}", serde_json::to_string_pretty(&rows)?)?;
    } else {
        write!(out, "{}", table(&rows))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_say_what_the_message_says() {
        let mut h = ServiceHealth {
            time_ns: 1_000_000_000,
            output_rate_hz: 20.0,
            state: health_state::DEGRADED,
            clock_state: clock_state::RELOCKING,
            last_error_code: 1,
            restarts: 2,
            ..ServiceHealth::default()
        };
        h.set_service("station");
        h.set_last_error("cannot open the link: no such file");
        let r = ServiceStatus::from_health(&h, 3_000_000_000);
        assert_eq!(
            (r.state.as_str(), r.clock.as_str(), r.restarts),
            ("degraded", "relocking", 2)
        );
        assert_eq!(r.expected_output_rate_hz, None);
        assert!((r.age_s - 2.0).abs() < 1e-9);
        let t = table(&[r]);
        assert!(
            t.contains("station") && t.contains("cannot open the link") && t.lines().count() == 2,
            "{t}"
        );
    }

    /// Sender restarts (sequences that jump back or beyond their rate) are shown apart from
    /// lost inputs, under their own column.
    #[test]
    fn sender_restarts_are_shown_apart_from_lost_inputs() {
        let mut h = ServiceHealth {
            lost_inputs: 3,
            sender_restarts: 7,
            ..ServiceHealth::default()
        };
        h.set_service("fusion");
        let r = ServiceStatus::from_health(&h, 0);
        assert_eq!((r.lost_inputs, r.sender_restarts), (3, 7));
        let t = table(&[r]);
        let mut lines = t.lines();
        let header: Vec<&str> = lines.next().unwrap_or_default().split_whitespace().collect();
        let row: Vec<&str> = lines.next().unwrap_or_default().split_whitespace().collect();
        let column = |name: &str| header.iter().position(|h| *h == name).map(|i| row[i - 2]);
        // "in Hz" and "out Hz" are two words each in the header, one value each in the row.
        assert_eq!((column("lost"), column("senders")), (Some("3"), Some("7")), "{t}");
    }
}
