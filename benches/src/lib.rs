//! Helpers shared by the benchmarks: robust timing statistics and JSON results; and the
//! benchmarks themselves as library functions (each returns a result struct with a table and
//! a JSON form), so that `tspose bench` can run them too.

pub mod device_links;
pub mod estimator;
pub mod frame_hop;
pub mod spot;

use std::path::{Path, PathBuf};
use std::time::Instant;

/// Median and spread of repeated timings, nanoseconds per item.
#[derive(Debug, Clone, Copy)]
pub struct Timing {
    pub median_ns: f64,
    pub p10_ns: f64,
    pub p90_ns: f64,
    pub batches: usize,
}

/// Times `batches` runs of `batch(items)` and reports per-item nanoseconds.
pub fn time_per_item(batches: usize, items: usize, mut batch: impl FnMut()) -> Timing {
    batch(); // warm caches and branch predictors
    let mut ns: Vec<f64> = (0..batches)
        .map(|_| {
            let t0 = Instant::now();
            batch();
            t0.elapsed().as_nanos() as f64 / items as f64
        })
        .collect();
    ns.sort_by(f64::total_cmp);
    let at = |q: f64| ns[((ns.len() - 1) as f64 * q).round() as usize];
    Timing {
        median_ns: at(0.5),
        p10_ns: at(0.1),
        p90_ns: at(0.9),
        batches,
    }
}

/// Where benchmark JSON goes: `$TSPOSE_BENCH_DIR` or `default_dir`. The library bakes in
/// no source path (it ships inside `tspose`); bench targets use [`results_path!`].
pub fn results_path_in(name: &str, default_dir: &Path) -> PathBuf {
    let dir = std::env::var_os("TSPOSE_BENCH_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| default_dir.to_path_buf());
    let _ = std::fs::create_dir_all(&dir);
    dir.join(format!("{name}.json"))
}

/// In a bench target: [`results_path_in`] with the workspace's `target/bench-results`.
#[macro_export]
macro_rules! results_path {
    ($name:expr) => {
        $crate::results_path_in(
            $name,
            ::std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../target/bench-results")),
        )
    };
}

/// The 1-minute load average (`/proc/loadavg`): latency figures from a shared machine need it.
pub fn load_average_1min() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// The machine's CPU time so far (`/proc/stat`, all CPUs, clock ticks): the total and the
/// share a hypervisor gave to others while a vCPU wanted to run (steal).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CpuTimes {
    pub total_ticks: u64,
    pub stolen_ticks: u64,
}

impl CpuTimes {
    /// `None` where `/proc/stat` is missing or unreadable.
    pub fn now() -> Option<Self> {
        Self::parse(&std::fs::read_to_string("/proc/stat").ok()?)
    }

    /// The aggregate `cpu ` line: user nice system idle iowait irq softirq steal ….
    pub fn parse(proc_stat: &str) -> Option<Self> {
        let line = proc_stat.lines().find(|l| l.starts_with("cpu "))?;
        let ticks: Vec<u64> = line
            .split_whitespace()
            .skip(1)
            .map(str::parse)
            .collect::<Result<_, _>>()
            .ok()?;
        // guest and guest_nice (9th, 10th) are already counted in user and nice.
        Some(Self {
            total_ticks: ticks.iter().take(8).sum(),
            stolen_ticks: *ticks.get(7)?,
        })
    }

    /// The stolen share of all CPU time between `self` and `later` (%).
    pub fn stolen_percent_until(&self, later: &Self) -> f64 {
        let total = later.total_ticks.saturating_sub(self.total_ticks);
        let stolen = later.stolen_ticks.saturating_sub(self.stolen_ticks);
        if total == 0 {
            0.0
        } else {
            100.0 * stolen as f64 / total as f64
        }
    }
}

/// A load average for a table ("?" when unknown).
pub(crate) fn fmt_load(load: Option<f64>) -> String {
    load.map_or_else(|| "?".into(), |l| format!("{l:.2}"))
}

/// Prints `machine` facts worth quoting with a figure.
pub fn machine_description() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!("{cpu}, {cores} cores")
}

#[cfg(test)]
mod tests {
    use super::CpuTimes;

    #[test]
    fn stolen_time_is_the_steal_column_over_all_eight() {
        let a = CpuTimes::parse("cpu  100 0 10 880 0 0 0 10 5 0\ncpu0 50 0 5 440 0 0 0 5 0 0\n").unwrap();
        assert_eq!(a.total_ticks, 1000);
        assert_eq!(a.stolen_ticks, 10);
        let b = CpuTimes::parse("cpu  150 0 10 1780 0 0 0 60 5 0\n").unwrap();
        assert!((a.stolen_percent_until(&b) - 5.0).abs() < 1e-12);
        assert_eq!(a.stolen_percent_until(&a), 0.0);
    }

    #[test]
    fn a_stat_without_the_aggregate_line_or_steal_is_none() {
        assert_eq!(CpuTimes::parse("cpu0 1 2 3 4 5 6 7 8\n"), None);
        assert_eq!(CpuTimes::parse("cpu  1 2 3\n"), None);
        assert_eq!(CpuTimes::parse("cpu  1 x 3 4 5 6 7 8\n"), None);
    }
}
