//! Spot detection against the memory-bandwidth floor: per 1280×1024 Mono8 frame of a ring
//! larger than the caches, (a) a plain read of every byte (row-wise maximum, the fastest
//! kernel this CPU has), (b) full-frame detection (window disabled), (c) window detection
//! with the spot tracked from frame to frame — interleaved pass by pass in one run.

use crate::Timing;
use std::hint::black_box;
use std::time::Instant;
use tspose_ipc_types::spot_flags;
use tspose_sim::FrameRenderer;
use tspose_sim::scene::CameraSim;
use tspose_spot::{Detection, Detector, DetectorConfig, ScanKernel};

/// What to run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpotBenchConfig {
    /// Frames in the ring (64 × 1.3 MB = 84 MB).
    pub frames: usize,
    pub width_px: usize,
    pub height_px: usize,
    /// Timed passes over the ring per variant (the median pass is reported).
    pub passes: usize,
    /// Search window half-size for (c).
    pub roi_half_px: u32,
    /// The spot moves on a circle of this radius, one turn per ring.
    pub path_radius_px: f64,
}

impl SpotBenchConfig {
    /// The full run (~15 s on 2 cores).
    pub fn full() -> Self {
        Self {
            frames: 64,
            width_px: 1280,
            height_px: 1024,
            passes: 150,
            roi_half_px: 32,
            path_radius_px: 100.0,
        }
    }

    /// A short run (~2 s).
    pub fn quick() -> Self {
        Self {
            passes: 15,
            ..Self::full()
        }
    }
}

/// The figures of one run (times per frame).
#[derive(Debug, Clone)]
pub struct SpotBenchResult {
    pub config: SpotBenchConfig,
    /// The detector's threshold kernel ("avx2" or "portable").
    pub kernel: &'static str,
    /// The kernel of the plain read ("avx2" or "portable").
    pub plain_kernel: &'static str,
    pub ring_mib: f64,
    pub plain_read: Timing,
    pub full_frame: Timing,
    /// Full frame with the portable kernel, for comparison.
    pub full_frame_portable: Timing,
    pub roi: Timing,
    /// Fraction of window-mode detections found in the window (`FROM_ROI`).
    pub roi_hit_fraction: f64,
    /// Fraction of full-frame detections that were `VALID`.
    pub full_valid_fraction: f64,
    /// Largest centroid difference between window and full-frame results (px).
    pub max_roi_vs_full_px: f64,
    /// Largest full-frame centroid error against the rendered spot (px).
    pub max_full_error_px: f64,
    /// 1-minute load average before and after the run (the machine may be shared).
    pub load_avg_1min: [Option<f64>; 2],
}

impl SpotBenchResult {
    pub fn plain_read_us(&self) -> f64 {
        self.plain_read.median_ns * 1e-3
    }
    pub fn full_frame_us(&self) -> f64 {
        self.full_frame.median_ns * 1e-3
    }
    pub fn roi_us(&self) -> f64 {
        self.roi.median_ns * 1e-3
    }
    /// Full-frame detection time over the plain read (target ≤ 1.5).
    pub fn full_over_plain(&self) -> f64 {
        self.full_frame.median_ns / self.plain_read.median_ns
    }
    /// Plain-read bandwidth, GB/s.
    pub fn plain_read_gb_per_s(&self) -> f64 {
        (self.config.width_px * self.config.height_px) as f64 / self.plain_read.median_ns
    }

    /// The `"spot"` object of the results JSON.
    pub fn to_json(&self) -> serde_json::Value {
        let t = |t: &Timing| serde_json::json!({"median_us": t.median_ns * 1e-3, "p10_us": t.p10_ns * 1e-3, "p90_us": t.p90_ns * 1e-3});
        serde_json::json!({
            "plain_read_us": self.plain_read_us(),
            "full_frame_us": self.full_frame_us(),
            "roi_us": self.roi_us(),
            "full_over_plain": self.full_over_plain(),
            "full_frame_portable_us": self.full_frame_portable.median_ns * 1e-3,
            "plain_read_gb_per_s": self.plain_read_gb_per_s(),
            "kernel": self.kernel,
            "plain_kernel": self.plain_kernel,
            "frames": self.config.frames,
            "width_px": self.config.width_px,
            "height_px": self.config.height_px,
            "ring_mib": self.ring_mib,
            "passes": self.config.passes,
            "roi_half_px": self.config.roi_half_px,
            "roi_hit_fraction": self.roi_hit_fraction,
            "full_valid_fraction": self.full_valid_fraction,
            "max_roi_vs_full_px": self.max_roi_vs_full_px,
            "max_full_error_px": self.max_full_error_px,
            "timings": {
                "plain_read": t(&self.plain_read),
                "full_frame": t(&self.full_frame),
                "full_frame_portable": t(&self.full_frame_portable),
                "roi": t(&self.roi),
            },
            "targets": {"full_over_plain_max": 1.5, "roi_us_max": 20.0},
            "load_avg_1min": self.load_avg_1min,
        })
    }

    /// The printed table.
    pub fn table(&self) -> String {
        let c = &self.config;
        let mut s = format!(
            "spot detection, {} frames of {}×{} Mono8 ({:.0} MiB ring), {} passes, median per frame\n",
            c.frames, c.width_px, c.height_px, self.ring_mib, c.passes
        );
        s += &format!(
            "{:<34} {:>10} {:>10} {:>10} {:>9}\n",
            "variant", "median µs", "p10 µs", "p90 µs", "× plain"
        );
        let plain = self.plain_read.median_ns;
        let mut row = |name: String, t: &Timing| {
            s += &format!(
                "{name:<34} {:>10.1} {:>10.1} {:>10.1} {:>9.2}\n",
                t.median_ns * 1e-3,
                t.p10_ns * 1e-3,
                t.p90_ns * 1e-3,
                t.median_ns / plain
            );
        };
        row(
            format!("(a) plain read ({})", self.plain_kernel),
            &self.plain_read,
        );
        row(format!("(b) full frame ({})", self.kernel), &self.full_frame);
        row("(b') full frame (portable)".into(), &self.full_frame_portable);
        row(
            format!("(c) {0}×{0} window ({1})", 2 * c.roi_half_px, self.kernel),
            &self.roi,
        );
        s += &format!(
            "plain read {:.1} GB/s; full/plain {:.2} (target ≤ 1.5): {}; window {:.1} µs (target ≤ 20): {}\n",
            self.plain_read_gb_per_s(),
            self.full_over_plain(),
            if self.full_over_plain() <= 1.5 {
                "met"
            } else {
                "MISSED"
            },
            self.roi_us(),
            if self.roi_us() <= 20.0 { "met" } else { "MISSED" },
        );
        s += &format!(
            "checks: window hits {:.1} %, full-frame valid {:.1} %, |window − full| ≤ {:.3} px, full-frame error ≤ {:.3} px; load average {} → {}\n",
            100.0 * self.roi_hit_fraction,
            100.0 * self.full_valid_fraction,
            self.max_roi_vs_full_px,
            self.max_full_error_px,
            crate::fmt_load(self.load_avg_1min[0]),
            crate::fmt_load(self.load_avg_1min[1]),
        );
        s
    }
}

/// Largest byte of the frame, row by row (the memory-bandwidth floor's work).
#[inline(always)]
fn frame_max_rows(frame: &[u8], width: usize, height: usize, stride: usize) -> u8 {
    let mut m = 0u8;
    for y in 0..height {
        let row = &frame[y * stride..y * stride + width];
        m = m.max(row.iter().fold(0u8, |a, &p| a.max(p)));
    }
    m
}

/// The same loop compiled for AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn frame_max_rows_avx2(frame: &[u8], width: usize, height: usize, stride: usize) -> u8 {
    frame_max_rows(frame, width, height, stride)
}

/// The plain read with the fastest kernel available.
fn plain_read(avx2: bool, frame: &[u8], width: usize, height: usize) -> u8 {
    #[cfg(target_arch = "x86_64")]
    if avx2 {
        // SAFETY: `avx2` is true only when the CPU was seen to support AVX2.
        return unsafe { frame_max_rows_avx2(frame, width, height, width) };
    }
    let _ = avx2;
    frame_max_rows(frame, width, height, width)
}

fn timing(mut ns: Vec<f64>) -> Timing {
    ns.sort_by(f64::total_cmp);
    let at = |q: f64| ns[((ns.len() - 1) as f64 * q).round() as usize];
    Timing {
        median_ns: at(0.5),
        p10_ns: at(0.1),
        p90_ns: at(0.9),
        batches: ns.len(),
    }
}

/// Renders the ring: the spot on a circle around the image centre, one turn per ring.
fn render_ring(cfg: &SpotBenchConfig) -> (Vec<Vec<u8>>, Vec<(f64, f64)>) {
    let camera = CameraSim::default();
    let renderer = FrameRenderer::new(cfg.width_px, cfg.height_px, &camera, 2016);
    let (cu, cv) = (cfg.width_px as f64 / 2.0, cfg.height_px as f64 / 2.0);
    let spots: Vec<(f64, f64)> = (0..cfg.frames)
        .map(|k| {
            let a = std::f64::consts::TAU * k as f64 / cfg.frames as f64;
            // Irrational-ish offsets so that centroids are not on pixel centres.
            (
                cu + cfg.path_radius_px * a.cos() + 0.31,
                cv + cfg.path_radius_px * a.sin() + 0.17,
            )
        })
        .collect();
    let frames = spots
        .iter()
        .enumerate()
        .map(|(k, &spot)| {
            let mut f = vec![0u8; renderer.frame_bytes()];
            renderer.render(k as u64, Some(spot), &mut f);
            f
        })
        .collect();
    (frames, spots)
}

/// Runs the benchmark.
pub fn run(cfg: &SpotBenchConfig) -> SpotBenchResult {
    let load_before = crate::load_average_1min();
    let (w, h) = (cfg.width_px, cfg.height_px);
    let (frames, spots) = render_ring(cfg);
    let n = frames.len().max(1) as f64;
    let avx2 = ScanKernel::Avx2.is_available();
    let full_cfg = DetectorConfig {
        roi_half_px: 0,
        ..DetectorConfig::default()
    };
    let mut full = Detector::new(full_cfg.clone());
    let mut full_portable = Detector::with_kernel(full_cfg, ScanKernel::Portable);
    let mut roi = Detector::new(DetectorConfig {
        roi_half_px: cfg.roi_half_px,
        ..DetectorConfig::default()
    });

    // Correctness pass (untimed); it also warms the detectors, the window one tracking the spot.
    let mut full_dets: Vec<Detection> = Vec::with_capacity(frames.len());
    let mut roi_dets: Vec<Detection> = Vec::with_capacity(frames.len());
    for _ in 0..2 {
        full_dets.clear();
        roi_dets.clear();
        for f in &frames {
            full_dets.push(full.detect(f, w, h, w).unwrap_or_default());
            roi_dets.push(roi.detect(f, w, h, w).unwrap_or_default());
            let _ = full_portable.detect(f, w, h, w);
        }
    }
    let hits = roi_dets
        .iter()
        .filter(|d| d.flags & spot_flags::FROM_ROI != 0)
        .count();
    let valid = full_dets
        .iter()
        .filter(|d| d.flags & spot_flags::VALID != 0)
        .count();
    let max_diff = full_dets
        .iter()
        .zip(&roi_dets)
        .map(|(a, b)| (a.u_px - b.u_px).hypot(a.v_px - b.v_px))
        .fold(0.0, f64::max);
    let max_err = full_dets
        .iter()
        .zip(&spots)
        .map(|(d, s)| (d.u_px - s.0).hypot(d.v_px - s.1))
        .fold(0.0, f64::max);

    // Timed passes, the variants interleaved so that they share the machine's conditions.
    let mut t_plain = Vec::with_capacity(cfg.passes);
    let mut t_full = Vec::with_capacity(cfg.passes);
    let mut t_portable = Vec::with_capacity(cfg.passes);
    let mut t_roi = Vec::with_capacity(cfg.passes);
    let mut sink = 0u64;
    for _ in 0..cfg.passes.max(1) {
        let t0 = Instant::now();
        for f in &frames {
            sink += u64::from(plain_read(avx2, black_box(f), w, h));
        }
        t_plain.push(t0.elapsed().as_nanos() as f64 / n);

        let t0 = Instant::now();
        for f in &frames {
            sink += u64::from(full.detect(black_box(f), w, h, w).map_or(0, |d| d.flags));
        }
        t_full.push(t0.elapsed().as_nanos() as f64 / n);

        let t0 = Instant::now();
        for f in &frames {
            sink += u64::from(roi.detect(black_box(f), w, h, w).map_or(0, |d| d.flags));
        }
        t_roi.push(t0.elapsed().as_nanos() as f64 / n);

        let t0 = Instant::now();
        for f in &frames {
            sink += u64::from(full_portable.detect(black_box(f), w, h, w).map_or(0, |d| d.flags));
        }
        t_portable.push(t0.elapsed().as_nanos() as f64 / n);
    }
    black_box(sink);
    SpotBenchResult {
        config: *cfg,
        kernel: full.kernel().name(),
        plain_kernel: if avx2 { "avx2" } else { "portable" },
        ring_mib: (frames.len() * w * h) as f64 / (1024.0 * 1024.0),
        plain_read: timing(t_plain),
        full_frame: timing(t_full),
        full_frame_portable: timing(t_portable),
        roi: timing(t_roi),
        roi_hit_fraction: hits as f64 / n,
        full_valid_fraction: valid as f64 / n,
        max_roi_vs_full_px: max_diff,
        max_full_error_px: max_err,
        load_avg_1min: [load_before, crate::load_average_1min()],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tiny_run_tracks_the_spot_and_reports_every_key() {
        let cfg = SpotBenchConfig {
            frames: 8,
            width_px: 320,
            height_px: 256,
            passes: 2,
            path_radius_px: 10.0,
            ..SpotBenchConfig::quick()
        };
        let r = run(&cfg);
        assert_eq!(r.roi_hit_fraction, 1.0);
        assert_eq!(r.full_valid_fraction, 1.0);
        assert!(r.max_roi_vs_full_px < 0.5 && r.max_full_error_px < 0.5, "{r:?}");
        let json = r.to_json();
        for key in ["plain_read_us", "full_frame_us", "roi_us", "full_over_plain"] {
            assert!(json[key].as_f64().is_some_and(|v| v > 0.0), "{key}: {json}");
        }
        assert!(r.table().contains("window"));
    }
}
