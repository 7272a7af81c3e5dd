//! `tspose faults --soak MINUTES`: a long run on the emulated devices with faults injected
//! throughout (the launch file's reply faults, plus a lock loss and a burst of line noise on
//! the station every minute), scored by `estimate` against the truth. What it measures of the
//! service processes at the start (a minute in, or a quarter of the run if shorter) and at the
//! end: resident memory, open file descriptors, the entries of /dev/shm, and the frames of the
//! first and the last minute without a valid pose.

use crate::cmd_evaluate::{PolicyReport, run_once_with, with_fusion_per_policy};
use crate::launchfile::LaunchFile;
use crate::stats::ErrorRow;
use crate::supervisor::Observer;
use anyhow::{Context, Result, bail};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use tspose_fusion::Policy;
use tspose_node::monotonic_ns;

/// The faults added every minute (s into each minute, duration s).
const LOCK_LOSS_AT_S: f64 = 30.0;
const GARBAGE_BURST_AT_S: f64 = 45.0;
const FAULT_DURATION_S: f64 = 0.5;

/// One service process as /proc shows it.
#[derive(Debug, Clone, Serialize)]
pub struct ProcessSample {
    pub pid: u32,
    pub rss_kb: u64,
    pub fds: usize,
}

/// The service processes (children of this one, by service name), and /dev/shm.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Snapshot {
    pub at_s: f64,
    pub services: BTreeMap<String, ProcessSample>,
    pub dev_shm_entries: usize,
}

/// A field of /proc/PID/status in kB.
fn status_kb(pid: u32, key: &str) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = text.lines().find(|l| l.starts_with(key))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// The service name of a `tspose service --spec DIR/NAME.spec.toml` process.
fn service_name(pid: u32) -> Option<String> {
    let cmdline = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
    let args: Vec<&[u8]> = cmdline.split(|&b| b == 0).collect();
    let spec = args.iter().position(|a| *a == b"--spec")?;
    let path = Path::new(std::str::from_utf8(args.get(spec + 1)?).ok()?);
    let file = path.file_name()?.to_str()?;
    file.strip_suffix(".spec.toml").map(String::from)
}

/// The parent of a process (the field after the command's closing parenthesis).
fn parent_pid(pid: u32) -> Option<u32> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = stat.rsplit_once(')')?.1;
    after.split_whitespace().nth(1)?.parse().ok()
}

impl Snapshot {
    pub fn take(at_s: f64) -> Self {
        let me = std::process::id();
        let mut services = BTreeMap::new();
        for entry in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
            let Some(pid) = entry.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else {
                continue;
            };
            if parent_pid(pid) != Some(me) {
                continue;
            }
            let Some(name) = service_name(pid) else { continue };
            let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).map_or(0, |d| d.count());
            let rss_kb = status_kb(pid, "VmRSS:").unwrap_or(0);
            services.insert(name, ProcessSample { pid, rss_kb, fds });
        }
        let dev_shm_entries = std::fs::read_dir("/dev/shm").map_or(0, |d| d.count());
        Self {
            at_s,
            services,
            dev_shm_entries,
        }
    }
}

/// Takes the snapshots while the run lasts, and shows its progress.
struct Probe {
    ready_ns: u64,
    start_after_s: f64,
    start: Option<Snapshot>,
    end: Option<Snapshot>,
    bar: indicatif::ProgressBar,
}

impl Observer<'_> for Probe {
    fn on_ready(&mut self, now_ns: u64) {
        self.ready_ns = now_ns;
    }
    fn on_second(&mut self, elapsed_s: f64, down: &[&str]) {
        self.bar.set_position(elapsed_s as u64);
        self.bar.set_message(if down.is_empty() {
            String::new()
        } else {
            format!("down: {}", down.join(", "))
        });
    }
    fn on_supervise(&mut self, _now: std::time::Instant, _down: &[&str]) {
        let elapsed_s = monotonic_ns().saturating_sub(self.ready_ns) as f64 * 1e-9;
        if self.start.is_none() && self.ready_ns > 0 && elapsed_s >= self.start_after_s {
            self.start = Some(Snapshot::take(elapsed_s));
        }
    }
    fn on_stopping(&mut self) {
        let elapsed_s = monotonic_ns().saturating_sub(self.ready_ns) as f64 * 1e-9;
        self.end = Some(Snapshot::take(elapsed_s));
        self.bar.finish_and_clear();
    }
}

/// Per service: memory and descriptors at the start and the end.
#[derive(Debug, Serialize)]
pub struct ServiceGrowth {
    pub service: String,
    pub rss_start_kb: u64,
    pub rss_end_kb: u64,
    pub rss_growth_kb: i64,
    pub fds_start: usize,
    pub fds_end: usize,
    /// A different process at the end (restarted meanwhile).
    pub restarted: bool,
}

#[derive(Debug, Serialize)]
pub struct SoakReport {
    pub launch: String,
    pub minutes: f64,
    pub start: Snapshot,
    pub end: Snapshot,
    pub services: Vec<ServiceGrowth>,
    /// Frames of the first and the last minute (or quarter) scored without a valid pose.
    pub lost_first: u64,
    pub lost_last: u64,
    pub window_s: f64,
    pub poses: u64,
    pub flagged: u64,
    pub unflagged: usize,
    pub nees_outliers_unflagged: usize,
    pub beyond_5sigma_unflagged: usize,
}

/// The scene's faults plus a lock loss and a burst of line noise on the station every minute.
fn with_periodic_faults(mut lf: LaunchFile, file: &Path, seconds: f64) -> Result<LaunchFile> {
    let Some(scene) = lf.scene.as_mut() else {
        bail!("{}: no [scene] to put faults into", file.display());
    };
    let faults = scene
        .entry("faults")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()))
        .as_table_mut()
        .context("[scene.faults] is not a table")?;
    let station = faults
        .entry("station")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()))
        .as_table_mut()
        .context("[scene.faults.station] is not a table")?;
    for (key, at) in [
        ("lock_loss", LOCK_LOSS_AT_S),
        ("garbage_burst", GARBAGE_BURST_AT_S),
    ] {
        let list = station
            .entry(key)
            .or_insert_with(|| toml::Value::Array(Vec::new()))
            .as_array_mut()
            .with_context(|| format!("[scene.faults.station] {key} is not a list"))?;
        let mut minute = 0.0;
        while minute + at < seconds {
            let mut t = toml::Table::new();
            t.insert("at_s".into(), toml::Value::Float(minute + at));
            t.insert("duration_s".into(), toml::Value::Float(FAULT_DURATION_S));
            list.push(toml::Value::Table(t));
            minute += 60.0;
        }
    }
    Ok(lf)
}

/// Frames of [from, to) (ns) without a valid pose.
fn lost_in(rows: &[ErrorRow], from_ns: u64, to_ns: u64, frame_period_ns: u64) -> u64 {
    let valid = rows
        .iter()
        .filter(|r| r.time_ns >= from_ns && r.time_ns < to_ns)
        .count() as u64;
    (to_ns.saturating_sub(from_ns) / frame_period_ns.max(1)).saturating_sub(valid)
}

pub fn run(launch: &Path, minutes: f64, instance: &str, json: Option<&PathBuf>) -> Result<()> {
    if !(minutes > 0.0 && minutes.is_finite()) {
        bail!("--soak needs a positive number of minutes, not {minutes}");
    }
    let seconds = minutes * 60.0;
    let warmup_s = 2.0;
    let lf = LaunchFile::load(launch)?;
    let fps = lf.scene.as_ref().map_or(100.0, crate::cmd_faults::camera_fps);
    let lf = with_periodic_faults(lf, launch, seconds + warmup_s + 5.0)?;
    let policies = [Policy::Estimate];
    let lf = with_fusion_per_policy(lf, launch, &policies)?;
    let window_s = (seconds / 4.0).min(60.0);
    tracing::info!(
        "soak: {minutes} min of {} (lock loss and line noise every minute)",
        launch.display()
    );
    let bar = indicatif::ProgressBar::new((seconds + warmup_s) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("soak {elapsed_precise} [{bar:40}] {pos}/{len} s {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let (streams, _epoch_ns, probe) =
        run_once_with(&lf, instance, &policies, seconds, warmup_s, &[], |_| Probe {
            ready_ns: 0,
            start_after_s: warmup_s + window_s,
            start: None,
            end: None,
            bar,
        })?;
    let (Some(start), Some(end)) = (probe.start, probe.end) else {
        bail!("the run ended before the soak's first snapshot");
    };
    let s = &streams[0];
    let r = PolicyReport::of(s);
    let rows = s.error_rows();
    let period_ns = (1e9 / fps) as u64;
    let first = rows.iter().map(|r| r.time_ns).min().unwrap_or(0);
    let last = rows.iter().map(|r| r.time_ns).max().unwrap_or(0);
    let window_ns = (window_s * 1e9) as u64;
    let services = start
        .services
        .iter()
        .map(|(name, a)| {
            let b = end.services.get(name);
            ServiceGrowth {
                service: name.clone(),
                rss_start_kb: a.rss_kb,
                rss_end_kb: b.map_or(0, |b| b.rss_kb),
                rss_growth_kb: b.map_or(0, |b| b.rss_kb as i64 - a.rss_kb as i64),
                fds_start: a.fds,
                fds_end: b.map_or(0, |b| b.fds),
                restarted: b.is_none_or(|b| b.pid != a.pid),
            }
        })
        .collect();
    let report = SoakReport {
        launch: launch.display().to_string(),
        minutes,
        lost_first: lost_in(rows, first, first + window_ns, period_ns),
        lost_last: lost_in(rows, last.saturating_sub(window_ns), last, period_ns),
        window_s,
        poses: r.poses,
        flagged: r.flagged,
        unflagged: r.unflagged.n,
        nees_outliers_unflagged: r.nees_outliers_unflagged_count,
        beyond_5sigma_unflagged: r.beyond_5sigma_unflagged,
        services,
        start,
        end,
    };
    print_report(&report);
    if let Some(path) = json {
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

fn print_report(r: &SoakReport) {
    println!(
        "soak: {} min of {}; snapshots at {:.0} s and {:.0} s",
        r.minutes, r.launch, r.start.at_s, r.end.at_s
    );
    println!(
        "{:<24} {:>10} {:>10} {:>10} {:>6} {:>6}",
        "service", "RSS kB", "at end", "growth", "fds", "at end"
    );
    for s in &r.services {
        println!(
            "{:<24} {:>10} {:>10} {:>+10} {:>6} {:>6}{}",
            s.service,
            s.rss_start_kb,
            s.rss_end_kb,
            s.rss_growth_kb,
            s.fds_start,
            s.fds_end,
            if s.restarted { " (restarted)" } else { "" }
        );
    }
    println!(
        "/dev/shm entries: {} at the start, {} at the end",
        r.start.dev_shm_entries, r.end.dev_shm_entries
    );
    println!(
        "frames without a valid pose: {} in the first {:.0} s, {} in the last",
        r.lost_first, r.window_s, r.lost_last
    );
    println!(
        "poses {} (flagged {}), unflagged {}: NEES > 19.8 {}, beyond 5σ {}",
        r.poses, r.flagged, r.unflagged, r.nees_outliers_unflagged, r.beyond_5sigma_unflagged
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_periodic_faults_join_the_scene_s_own() {
        let text = "[scene]\n[scene.trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n\
                    [[scene.faults.station.lock_loss]]\nat_s = 3.0\nduration_s = 0.4\n\
                    [[service]]\nname = \"camera\"\nkind = \"camera\"\n";
        let dir = std::env::temp_dir().join(format!("tspose-soak-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("soak.toml");
        std::fs::write(&file, text).unwrap();
        let lf = with_periodic_faults(LaunchFile::load(&file).unwrap(), &file, 150.0).unwrap();
        std::fs::remove_dir_all(&dir).ok();
        let station = &lf.scene.unwrap()["faults"]["station"];
        let at = |key: &str| -> Vec<f64> {
            station[key]
                .as_array()
                .unwrap()
                .iter()
                .map(|f| f["at_s"].as_float().unwrap())
                .collect()
        };
        assert_eq!(at("lock_loss"), [3.0, 30.0, 90.0]);
        assert_eq!(at("garbage_burst"), [45.0, 105.0]);
    }

    #[test]
    fn this_process_is_no_service_and_a_frame_without_a_pose_is_lost() {
        assert_eq!(service_name(std::process::id()), None);
        assert_eq!(
            parent_pid(std::process::id()),
            Some(std::os::unix::process::parent_id())
        );
        let rows: Vec<ErrorRow> = [0, 10, 20, 50, 60].map(|t| ErrorRow::at_ms(t, true)).to_vec();
        assert_eq!(lost_in(&rows, 0, 70_000_000, 10_000_000), 2);
    }
}
