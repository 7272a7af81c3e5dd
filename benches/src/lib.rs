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
