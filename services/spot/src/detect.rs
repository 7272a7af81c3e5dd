//! The detector: a robust background estimate from a sparse sample, a threshold pass over the
//! rows, connected components on the runs of candidate pixels only, and the
//! background-subtracted centre of gravity of each component.
//!
//! - Search window (ROI): the detector remembers the last good centroid and first searches a
//!   window of `2·roi_half_px` pixels around it (background from the window's border ring);
//!   when the spot is not found cleanly there (no spot, several spots, a component touching
//!   the window's border) it searches the full frame in the same call; after a frame without
//!   a clean spot it searches the full frame at once (the spot may have left the window, and a
//!   ghost of it be in it). Window results carry
//!   [`spot_flags::FROM_ROI`]: only the window was searched, so a second spot or stray light
//!   elsewhere in the frame is not seen (`STRAY_REJECTED`, `components` refer to the window).
//! - Threshold pass, at memory speed: one streaming pass takes each row's maximum (and the
//!   background sample while the row is in cache); then only the rows whose maximum is above
//!   the threshold are split into runs (still in cache). AVX2 intrinsics when the CPU has
//!   them (checked once in [`Detector::new`]), otherwise plain code the compiler vectorises;
//!   both give identical results.
//! - Buffers are kept between frames: no allocation per frame once warm
//!   ([`Detector::capacities`]).

use serde::{Deserialize, Serialize};
use std::ops::Range;
use tspose_ipc_types::spot_flags;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorConfig {
    /// Threshold above the background in units of the background noise σ.
    pub threshold_sigma: f64,
    /// The threshold is at least this far above the background (DN).
    pub min_threshold_dn: f64,
    /// Components smaller than this are noise (not counted as spots).
    pub min_area_px: u32,
    /// Components larger than this are stray light.
    pub max_area_px: u32,
    /// Components more elongated than this (ratio of principal σ) are stray light.
    pub max_elongation: f64,
    /// Full-frame background: every n-th pixel of every 7th row is sampled (a window search
    /// samples the window's 2-pixel border ring instead).
    pub background_step: usize,
    /// A second component counts as another spot only with at least this fraction of the
    /// brightest one's intensity (fainter ones are noise or halo fragments).
    pub secondary_fraction: f64,
    /// Half-size of the search window around the last good centroid (px): 32 searches
    /// 64×64 pixels first (clamped to the image). 0 disables the window: full frame always.
    pub roi_half_px: u32,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            threshold_sigma: 6.0,
            min_threshold_dn: 10.0,
            min_area_px: 3,
            max_area_px: 400,
            max_elongation: 3.0,
            background_step: 61,
            secondary_fraction: 0.2,
            roi_half_px: 32,
        }
    }
}

impl DetectorConfig {
    pub fn validate(&self) -> Result<(), String> {
        let positive = |name: &str, v: f64| {
            if v > 0.0 && v.is_finite() {
                Ok(())
            } else {
                Err(format!("detector.{name} must be positive, not {v}"))
            }
        };
        positive("threshold_sigma", self.threshold_sigma)?;
        positive("max_elongation", self.max_elongation)?;
        if !(self.min_threshold_dn >= 0.0 && self.min_threshold_dn.is_finite()) {
            return Err(format!(
                "detector.min_threshold_dn must be ≥ 0, not {}",
                self.min_threshold_dn
            ));
        }
        if self.min_area_px == 0 || self.min_area_px > self.max_area_px {
            return Err("detector: need 0 < min_area_px ≤ max_area_px".into());
        }
        if self.background_step == 0 {
            return Err("detector.background_step must be at least 1".into());
        }
        if !(0.0..=1.0).contains(&self.secondary_fraction) {
            return Err("detector.secondary_fraction must be within 0…1".into());
        }
        Ok(())
    }
}

/// What one frame gave.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Detection {
    pub u_px: f64,
    pub v_px: f64,
    pub intensity_dn: f64,
    pub background_dn: f64,
    pub noise_dn: f64,
    pub peak_dn: u8,
    pub area_px: u32,
    /// Components above threshold before rejection (noise-sized ones excluded).
    pub components: u32,
    pub flags: u32,
}

/// Which implementation runs the threshold pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScanKernel {
    /// Plain code the compiler vectorises for the build target (SSE2 on baseline x86-64).
    Portable,
    /// `core::arch::x86_64` AVX2 intrinsics, 32 pixels per instruction.
    Avx2,
}

impl ScanKernel {
    /// The fastest kernel this CPU can run (a run-time check).
    pub fn best_available() -> Self {
        if Self::Avx2.is_available() {
            Self::Avx2
        } else {
            Self::Portable
        }
    }

    /// Whether this CPU can run the kernel.
    pub fn is_available(self) -> bool {
        match self {
            Self::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Self::Avx2 => std::arch::is_x86_feature_detected!("avx2"),
            #[cfg(not(target_arch = "x86_64"))]
            Self::Avx2 => false,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Portable => "portable",
            Self::Avx2 => "avx2",
        }
    }
}

/// Capacities (elements) of the detector's per-frame buffers; they stop changing once warm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BufferCapacities {
    pub row_maxima: usize,
    pub runs: usize,
    pub components: usize,
    pub roots: usize,
    pub accepted: usize,
    pub stray_boxes: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Run {
    y: u32,
    x0: u32,
    x1: u32, // inclusive
    parent: u32,
}

#[derive(Debug, Clone, Copy, Default)]
struct Component {
    area: u32,
    peak: u8,
    w: f64,
    wx: f64,
    wy: f64,
    wxx: f64,
    wyy: f64,
    wxy: f64,
    min_x: u32,
    max_x: u32,
    min_y: u32,
    max_y: u32,
}

/// A rectangle of the frame, half-open: columns `x0..x1`, rows `y0..y1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Window {
    x0: usize,
    x1: usize,
    y0: usize,
    y1: usize,
}

/// One search's result, and whether a counted component touched a window edge that is not
/// an image edge (then the spot may extend beyond the window).
struct Search {
    det: Detection,
    touches_window_edge: bool,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error("frame of {len} bytes is too small for {width}×{height} with stride {stride}")]
    TooSmall {
        len: usize,
        width: usize,
        height: usize,
        stride: usize,
    },
    #[error("frame size {width}×{height} (stride {stride}) is not usable")]
    BadGeometry {
        width: usize,
        height: usize,
        stride: usize,
    },
}

pub struct Detector {
    config: DetectorConfig,
    kernel: ScanKernel,
    /// Maximum of each row of the searched window.
    maxima: Vec<u8>,
    runs: Vec<Run>,
    components: Vec<Component>,
    roots: Vec<u32>,
    accepted_w: Vec<f64>,
    stray_boxes: Vec<[u32; 4]>,
    /// Last good centroid in sensor pixels (frame pixel + origin).
    prediction_px: Option<(f64, f64)>,
    /// The previous frame gave that centroid (or it came from outside): only then is the
    /// window searched first. After a frame without a clean spot the spot may have left the
    /// window while something else (a ghost, a reflection) is in it.
    prediction_fresh: bool,
    /// Sensor position of the frame's top-left pixel (the camera's ROI offset).
    origin_px: (u32, u32),
}

impl Default for Detector {
    fn default() -> Self {
        Self::new(DetectorConfig::default())
    }
}

/// Components whose centre lies this close to a rejected blob's box are part of that blob.
const STRAY_MARGIN_PX: u32 = 6;
/// Width of the window's border ring sampled for the background in window mode.
const RING_PX: usize = 2;

fn find(runs: &mut [Run], mut i: u32) -> u32 {
    while runs[i as usize].parent != i {
        let p = runs[i as usize].parent;
        runs[i as usize].parent = runs[p as usize].parent;
        i = p;
    }
    i
}

fn union(runs: &mut [Run], a: u32, b: u32) {
    let (ra, rb) = (find(runs, a), find(runs, b));
    if ra != rb {
        let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
        runs[hi as usize].parent = lo;
    }
}

#[inline]
fn push_run(runs: &mut Vec<Run>, y: usize, x0: usize, x1: usize) {
    let idx = runs.len() as u32;
    runs.push(Run {
        y: y as u32,
        x0: x0 as u32,
        x1: x1 as u32,
        parent: idx,
    });
}

/// Joins the runs of one row with the 8-connected runs of the row above (both sorted by x).
#[inline]
fn connect_rows(runs: &mut [Run], prev: Range<usize>, cur: Range<usize>) {
    let mut first = prev.start;
    for i in cur {
        let (y, x0, x1) = (runs[i].y, runs[i].x0, runs[i].x1);
        // Runs of the row above that end left of this one end left of every later one too.
        while first < prev.end && runs[first].x1 + 1 < x0 {
            first += 1;
        }
        let mut j = first;
        while j < prev.end && runs[j].x0 <= x1 + 1 {
            if runs[j].y + 1 == y {
                union(runs, i as u32, j as u32);
            }
            j += 1;
        }
    }
}

/// Largest value of a row: written as a plain reduction so that it compiles to SIMD max.
#[inline]
fn row_max(row: &[u8]) -> u8 {
    row.iter().fold(0u8, |m, &p| m.max(p))
}

/// The background sample taken during the row pass: every `step`-th pixel of every
/// `BACKGROUND_ROW_STEP`-th row of the window.
struct Sample<'a> {
    hist: &'a mut [u32; 256],
    step: usize,
}

/// Rows of the full-frame background sample.
const BACKGROUND_ROW_STEP: usize = 7;

#[inline]
fn sample_row(sample: &mut Option<Sample<'_>>, k: usize, row: &[u8]) {
    if let Some(s) = sample
        && k.is_multiple_of(BACKGROUND_ROW_STEP)
    {
        for &p in row.iter().step_by(s.step) {
            s.hist[p as usize] += 1;
        }
    }
}

/// Pass 1, portable: the maximum of each row of `win` (and the background sample, while the
/// row is in cache).
fn row_maxima_portable(
    pixels: &[u8],
    stride: usize,
    win: Window,
    mut sample: Option<Sample<'_>>,
    maxima: &mut Vec<u8>,
) {
    maxima.clear();
    for (k, y) in (win.y0..win.y1).enumerate() {
        let row = &pixels[y * stride + win.x0..y * stride + win.x1];
        maxima.push(row_max(row));
        sample_row(&mut sample, k, row);
    }
}

/// Pass 2, portable: runs of pixels `> thr` on the rows whose maximum is above it, each
/// connected to the row above.
fn row_runs_portable(pixels: &[u8], stride: usize, win: Window, thr: u8, maxima: &[u8], runs: &mut Vec<Run>) {
    let mut prev = 0..0;
    for (y, &m) in (win.y0..win.y1).zip(maxima) {
        let start = runs.len();
        if m > thr {
            let row = &pixels[y * stride + win.x0..y * stride + win.x1];
            let mut x = 0;
            while x < row.len() {
                if row[x] > thr {
                    let x0 = x;
                    while x < row.len() && row[x] > thr {
                        x += 1;
                    }
                    push_run(runs, y, win.x0 + x0, win.x0 + x - 1);
                } else {
                    x += 1;
                }
            }
            let end = runs.len();
            connect_rows(runs, prev, start..end);
        }
        prev = start..runs.len();
    }
}

/// The AVX2 passes (same maxima, samples and runs as the portable ones).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Run, Sample, Window, connect_rows, push_run, sample_row};
    use core::arch::x86_64::*;

    /// Loads 32 bytes of `row` from `at`.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn load(row: &[u8], at: usize) -> __m256i {
        assert!(at + 32 <= row.len());
        // SAFETY: the 32 bytes at `at` are inside `row` (asserted); loadu has no alignment
        // requirement.
        unsafe { _mm256_loadu_si256(row.as_ptr().add(at) as *const __m256i) }
    }

    /// The largest byte of `row`.
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(super) fn row_max(row: &[u8]) -> u8 {
        let n = row.len();
        if n < 32 {
            return row.iter().fold(0u8, |m, &p| m.max(p));
        }
        let (mut a, mut b, mut c, mut d) = (
            _mm256_setzero_si256(),
            _mm256_setzero_si256(),
            _mm256_setzero_si256(),
            _mm256_setzero_si256(),
        );
        let mut i = 0;
        while i + 128 <= n {
            a = _mm256_max_epu8(a, load(row, i));
            b = _mm256_max_epu8(b, load(row, i + 32));
            c = _mm256_max_epu8(c, load(row, i + 64));
            d = _mm256_max_epu8(d, load(row, i + 96));
            i += 128;
        }
        while i + 32 <= n {
            a = _mm256_max_epu8(a, load(row, i));
            i += 32;
        }
        if i < n {
            // The last 32 bytes overlap what was seen: harmless for a maximum.
            b = _mm256_max_epu8(b, load(row, n - 32));
        }
        let m = _mm256_max_epu8(_mm256_max_epu8(a, b), _mm256_max_epu8(c, d));
        let m = _mm_max_epu8(_mm256_castsi256_si128(m), _mm256_extracti128_si256::<1>(m));
        let m = _mm_max_epu8(m, _mm_srli_si128::<8>(m));
        let m = _mm_max_epu8(m, _mm_srli_si128::<4>(m));
        let m = _mm_max_epu8(m, _mm_srli_si128::<2>(m));
        let m = _mm_max_epu8(m, _mm_srli_si128::<1>(m));
        (_mm_cvtsi128_si32(m) & 0xff) as u8
    }

    /// Bit i set ⇔ `row[at + i] > thr`, for the 32 bytes at `at` (`above` = thr + 1).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn mask32(row: &[u8], at: usize, above: __m256i) -> u32 {
        let v = load(row, at);
        // v ≥ thr + 1 ⇔ max(v, thr + 1) == v
        _mm256_movemask_epi8(_mm256_cmpeq_epi8(_mm256_max_epu8(v, above), v)) as u32
    }

    /// Appends the runs of pixels `> thr` of `row` (row `y`, starting at column `x_off`).
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(super) fn row_runs(row: &[u8], thr: u8, y: usize, x_off: usize, runs: &mut Vec<Run>) {
        if thr == u8::MAX {
            return;
        }
        let n = row.len();
        let above = _mm256_set1_epi8((thr + 1) as i8);
        let mut open: Option<usize> = None; // start of a run reaching the previous chunk's end
        let mut base = 0;
        while base < n {
            let bits = (n - base).min(32);
            let mut m = if bits == 32 {
                u64::from(mask32(row, base, above))
            } else {
                row[base..]
                    .iter()
                    .enumerate()
                    .fold(0u64, |m, (i, &p)| m | (u64::from(p > thr) << i))
            };
            if let Some(s) = open {
                let ones = (!m).trailing_zeros() as usize; // ≤ bits: bits ≥ `bits` are zero
                if ones >= bits {
                    base += bits;
                    continue;
                }
                push_run(runs, y, x_off + s, x_off + base + ones - 1);
                open = None;
                m &= !((1u64 << ones) - 1);
            }
            while m != 0 {
                let s = m.trailing_zeros() as usize;
                let end = s + (!(m >> s)).trailing_zeros() as usize; // exclusive
                if end >= bits {
                    open = Some(base + s);
                    break;
                }
                push_run(runs, y, x_off + base + s, x_off + base + end - 1);
                m &= !((1u64 << end) - 1);
            }
            base += bits;
        }
        if let Some(s) = open {
            push_run(runs, y, x_off + s, x_off + n - 1);
        }
    }

    /// Pass 1: the maximum of each row of `win`, and the background sample.
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn row_maxima(
        pixels: &[u8],
        stride: usize,
        win: Window,
        mut sample: Option<Sample<'_>>,
        maxima: &mut Vec<u8>,
    ) {
        maxima.clear();
        for (k, y) in (win.y0..win.y1).enumerate() {
            let row = &pixels[y * stride + win.x0..y * stride + win.x1];
            maxima.push(row_max(row));
            sample_row(&mut sample, k, row);
        }
    }

    /// Pass 2: the runs of the rows whose maximum is above `thr`.
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn row_runs_above(
        pixels: &[u8],
        stride: usize,
        win: Window,
        thr: u8,
        maxima: &[u8],
        runs: &mut Vec<Run>,
    ) {
        let mut prev = 0..0;
        for (y, &m) in (win.y0..win.y1).zip(maxima) {
            let start = runs.len();
            if m > thr {
                let row = &pixels[y * stride + win.x0..y * stride + win.x1];
                row_runs(row, thr, y, win.x0, runs);
                let end = runs.len();
                connect_rows(runs, prev, start..end);
            }
            prev = start..runs.len();
        }
    }
}

/// Background level and noise σ from a histogram (median; half the 15.9 %–84.1 % spread).
fn histogram_stats(hist: &[u32; 256]) -> (f64, f64) {
    let n: u32 = hist.iter().sum();
    let quantile = |q: f64| -> f64 {
        let target = (n as f64 * q).ceil().max(1.0) as u32;
        let mut acc = 0;
        for (v, &c) in hist.iter().enumerate() {
            acc += c;
            if acc >= target {
                return v as f64;
            }
        }
        255.0
    };
    let median = quantile(0.5);
    // σ from the 15.9 % / 84.1 % quantiles (robust, and not zero for integer data).
    let spread = (quantile(0.841) - quantile(0.159)) / 2.0;
    (median, spread.max(0.5))
}

impl Detector {
    /// A detector with the fastest threshold kernel this CPU has.
    pub fn new(config: DetectorConfig) -> Self {
        Self::with_kernel(config, ScanKernel::best_available())
    }

    /// A detector with the given kernel, or the portable one if this CPU cannot run it.
    pub fn with_kernel(config: DetectorConfig, kernel: ScanKernel) -> Self {
        let kernel = if kernel.is_available() {
            kernel
        } else {
            ScanKernel::Portable
        };
        Self {
            config,
            kernel,
            maxima: Vec::with_capacity(2048),
            runs: Vec::with_capacity(4096),
            components: Vec::with_capacity(256),
            roots: Vec::with_capacity(4096),
            accepted_w: Vec::with_capacity(64),
            stray_boxes: Vec::with_capacity(16),
            prediction_px: None,
            prediction_fresh: false,
            origin_px: (0, 0),
        }
    }

    pub fn config(&self) -> &DetectorConfig {
        &self.config
    }

    /// The threshold kernel in use.
    pub fn kernel(&self) -> ScanKernel {
        self.kernel
    }

    /// Current capacities of the per-frame buffers.
    pub fn capacities(&self) -> BufferCapacities {
        BufferCapacities {
            row_maxima: self.maxima.capacity(),
            runs: self.runs.capacity(),
            components: self.components.capacity(),
            roots: self.roots.capacity(),
            accepted: self.accepted_w.capacity(),
            stray_boxes: self.stray_boxes.capacity(),
        }
    }

    /// Where the next frames' top-left pixel sits on the sensor (a camera ROI's offset), so
    /// that the remembered centroid stays right when that offset changes.
    pub fn set_origin(&mut self, offset_x_px: u32, offset_y_px: u32) {
        self.origin_px = (offset_x_px, offset_y_px);
    }

    /// The centre of the next search window, frame pixels (`None`: full-frame search).
    pub fn prediction(&self) -> Option<(f64, f64)> {
        self.prediction_px
            .map(|(u, v)| (u - f64::from(self.origin_px.0), v - f64::from(self.origin_px.1)))
    }

    /// Replaces the remembered centroid (frame pixels) with an outside prediction.
    pub fn set_prediction(&mut self, u_px: f64, v_px: f64) {
        self.prediction_px = Some((
            u_px + f64::from(self.origin_px.0),
            v_px + f64::from(self.origin_px.1),
        ));
        self.prediction_fresh = true;
    }

    /// Forgets the remembered centroid: the next frame is searched in full.
    pub fn clear_prediction(&mut self) {
        self.prediction_px = None;
    }

    /// Pass 1 over `win`: each row's maximum into `self.maxima`, and the background sample
    /// if asked for.
    fn row_maxima(&mut self, pixels: &[u8], stride: usize, win: Window, sample: Option<Sample<'_>>) {
        match self.kernel {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `kernel` is Avx2 only after `is_available()` saw the CPU has AVX2.
            ScanKernel::Avx2 => unsafe { avx2::row_maxima(pixels, stride, win, sample, &mut self.maxima) },
            _ => row_maxima_portable(pixels, stride, win, sample, &mut self.maxima),
        }
    }

    /// Background level and noise σ from the window's border ring (the spot is inside).
    fn ring_background(pixels: &[u8], stride: usize, win: Window) -> (f64, f64) {
        let mut hist = [0u32; 256];
        let (w, h) = (win.x1 - win.x0, win.y1 - win.y0);
        for y in win.y0..win.y1 {
            let row = &pixels[y * stride + win.x0..y * stride + win.x1];
            if y < win.y0 + RING_PX || y + RING_PX >= win.y1 || w <= 2 * RING_PX || h <= 2 * RING_PX {
                for &p in row {
                    hist[p as usize] += 1;
                }
            } else {
                for &p in row[..RING_PX].iter().chain(&row[w - RING_PX..]) {
                    hist[p as usize] += 1;
                }
            }
        }
        histogram_stats(&hist)
    }

    /// The search window around the prediction, if it is smaller than the frame.
    fn roi_window(&self, width: usize, height: usize) -> Option<Window> {
        let half = self.config.roi_half_px as usize;
        if half == 0 || !self.prediction_fresh {
            return None;
        }
        let (u, v) = self.prediction()?;
        let inside = u >= -0.5 && u < width as f64 - 0.5 && v >= -0.5 && v < height as f64 - 0.5;
        if !inside {
            return None;
        }
        let (w, h) = ((2 * half).min(width), (2 * half).min(height));
        if w == width && h == height {
            return None;
        }
        // Centred on the predicted pixel, shifted (not cut) at the image edges.
        let x0 = (u.round() as usize).saturating_sub(half).min(width - w);
        let y0 = (v.round() as usize).saturating_sub(half).min(height - h);
        Some(Window {
            x0,
            x1: x0 + w,
            y0,
            y1: y0 + h,
        })
    }

    /// Finds the spot in a Mono8 frame: in the window around the last good centroid first,
    /// in the full frame when it is not found cleanly there.
    pub fn detect(
        &mut self,
        pixels: &[u8],
        width: usize,
        height: usize,
        stride: usize,
    ) -> Result<Detection, FrameError> {
        if width == 0 || height == 0 || stride < width {
            return Err(FrameError::BadGeometry {
                width,
                height,
                stride,
            });
        }
        if pixels.len() < (height - 1) * stride + width {
            return Err(FrameError::TooSmall {
                len: pixels.len(),
                width,
                height,
                stride,
            });
        }
        let full = Window {
            x0: 0,
            x1: width,
            y0: 0,
            y1: height,
        };
        // A frame no larger than the search window (a small camera ROI, a recording's window
        // around the spot) is searched as that window: background from its border ring, as
        // the window of a full frame would be, not from the sparse full-frame sample.
        let half = self.config.roi_half_px as usize;
        let small = half > 0 && width <= 2 * half && height <= 2 * half;
        let roi = self.roi_window(width, height);
        if let Some(win) = roi.or(small.then_some(full)) {
            let (bg, noise) = Self::ring_background(pixels, stride, win);
            self.row_maxima(pixels, stride, win, None);
            let found = self.search(pixels, width, height, stride, win, bg, noise);
            if found.det.flags & spot_flags::VALID != 0 && !found.touches_window_edge {
                let mut det = found.det;
                if roi.is_some() {
                    det.flags |= spot_flags::FROM_ROI;
                }
                self.remember(&det);
                return Ok(det);
            }
        }
        // One streaming pass: row maxima, and the background from every 7th row's every
        // `background_step`-th pixel while the row is in cache.
        let mut hist = [0u32; 256];
        let sample = Sample {
            hist: &mut hist,
            step: self.config.background_step.max(1),
        };
        self.row_maxima(pixels, stride, full, Some(sample));
        let (bg, noise) = histogram_stats(&hist);
        let det = self.search(pixels, width, height, stride, full, bg, noise).det;
        self.remember(&det);
        Ok(det)
    }

    /// Keeps a valid centroid as the next prediction; after any other result the next frame
    /// is searched in full.
    fn remember(&mut self, det: &Detection) {
        self.prediction_fresh = det.flags & spot_flags::VALID != 0;
        if det.flags & spot_flags::VALID != 0 {
            self.prediction_px = Some((
                det.u_px + f64::from(self.origin_px.0),
                det.v_px + f64::from(self.origin_px.1),
            ));
        }
    }

    /// Threshold (on the rows of `self.maxima` above it), components, classification inside
    /// `win` of a checked frame.
    #[allow(clippy::too_many_arguments)]
    fn search(
        &mut self,
        pixels: &[u8],
        width: usize,
        height: usize,
        stride: usize,
        win: Window,
        bg: f64,
        noise: f64,
    ) -> Search {
        let threshold =
            (bg + (self.config.threshold_sigma * noise).max(self.config.min_threshold_dn)).min(254.0);
        let thr = threshold as u8; // candidates are strictly above
        self.runs.clear();
        let (maxima, runs) = (&self.maxima, &mut self.runs);
        match self.kernel {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `kernel` is Avx2 only after `is_available()` saw the CPU has AVX2.
            ScanKernel::Avx2 => unsafe { avx2::row_runs_above(pixels, stride, win, thr, maxima, runs) },
            _ => row_runs_portable(pixels, stride, win, thr, maxima, runs),
        }
        // Accumulate moments per component root.
        self.components.clear();
        self.roots.clear();
        self.roots.resize(self.runs.len(), u32::MAX);
        for i in 0..self.runs.len() {
            let root = find(&mut self.runs, i as u32) as usize;
            if self.roots[root] == u32::MAX {
                self.roots[root] = self.components.len() as u32;
                self.components.push(Component {
                    min_x: u32::MAX,
                    min_y: u32::MAX,
                    ..Component::default()
                });
            }
            let c = &mut self.components[self.roots[root] as usize];
            let r = self.runs[i];
            let row = &pixels[r.y as usize * stride..];
            let yf = r.y as f64;
            for x in r.x0..=r.x1 {
                let p = row[x as usize];
                let w = p as f64 - bg;
                let xf = x as f64;
                c.area += 1;
                c.peak = c.peak.max(p);
                c.w += w;
                c.wx += w * xf;
                c.wy += w * yf;
                c.wxx += w * xf * xf;
                c.wyy += w * yf * yf;
                c.wxy += w * xf * yf;
            }
            c.min_x = c.min_x.min(r.x0);
            c.max_x = c.max_x.max(r.x1);
            c.min_y = c.min_y.min(r.y);
            c.max_y = c.max_y.max(r.y);
        }
        let mut det = Detection {
            background_dn: bg,
            noise_dn: noise,
            ..Detection::default()
        };
        // Window edges that are not image edges: a component touching one may continue outside.
        let (left, right) = (
            (win.x0 > 0).then_some(win.x0),
            (win.x1 < width).then(|| win.x1 - 1),
        );
        let (top, bottom) = (
            (win.y0 > 0).then_some(win.y0),
            (win.y1 < height).then(|| win.y1 - 1),
        );
        let mut touches_window_edge = false;
        // Classify: noise (too small), stray light (too large or elongated), candidate spot.
        let mut stray_boxes = std::mem::take(&mut self.stray_boxes);
        stray_boxes.clear();
        for c in self.components.iter_mut() {
            if c.area < self.config.min_area_px || c.w <= 0.0 {
                c.area = 0; // noise
                continue;
            }
            det.components += 1;
            touches_window_edge |= left == Some(c.min_x as usize)
                || right == Some(c.max_x as usize)
                || top == Some(c.min_y as usize)
                || bottom == Some(c.max_y as usize);
            let (mx, my) = (c.wx / c.w, c.wy / c.w);
            let sxx = (c.wxx / c.w - mx * mx).max(0.0);
            let syy = (c.wyy / c.w - my * my).max(0.0);
            let sxy = c.wxy / c.w - mx * my;
            let tr = sxx + syy;
            let disc = ((sxx - syy).powi(2) / 4.0 + sxy * sxy).sqrt();
            let (l1, l2) = (tr / 2.0 + disc, (tr / 2.0 - disc).max(1e-12));
            if c.area > self.config.max_area_px || (l1 / l2).sqrt() > self.config.max_elongation {
                det.flags |= spot_flags::STRAY_REJECTED;
                let m = STRAY_MARGIN_PX;
                stray_boxes.push([
                    c.min_x.saturating_sub(m),
                    c.max_x + m,
                    c.min_y.saturating_sub(m),
                    c.max_y + m,
                ]);
                c.area = 0;
            }
        }
        let mut best: Option<Component> = None;
        let mut accepted_w = std::mem::take(&mut self.accepted_w);
        accepted_w.clear();
        for c in &self.components {
            if c.area == 0 {
                continue;
            }
            // Fragments at the rim of a rejected blob belong to it.
            let (cx, cy) = ((c.min_x + c.max_x) / 2, (c.min_y + c.max_y) / 2);
            if stray_boxes
                .iter()
                .any(|b| (b[0]..=b[1]).contains(&cx) && (b[2]..=b[3]).contains(&cy))
            {
                continue;
            }
            accepted_w.push(c.w);
            if best.is_none_or(|b| c.w > b.w) {
                best = Some(*c);
            }
        }
        self.stray_boxes = stray_boxes;
        match best {
            None => det.flags |= spot_flags::NO_SPOT,
            Some(c) => {
                det.u_px = c.wx / c.w;
                det.v_px = c.wy / c.w;
                det.intensity_dn = c.w;
                det.peak_dn = c.peak;
                det.area_px = c.area;
                if c.peak == 255 {
                    det.flags |= spot_flags::SATURATED;
                }
                if c.min_x == 0
                    || c.min_y == 0
                    || c.max_x as usize == width - 1
                    || c.max_y as usize == height - 1
                {
                    det.flags |= spot_flags::AT_EDGE;
                }
                let floor = self.config.secondary_fraction * c.w;
                if accepted_w.iter().filter(|&&w| w >= floor).count() > 1 {
                    det.flags |= spot_flags::SEVERAL_SPOTS;
                } else {
                    det.flags |= spot_flags::VALID;
                }
            }
        }
        self.accepted_w = accepted_w;
        Search {
            det,
            touches_window_edge,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tspose_sim::FrameRenderer;
    use tspose_sim::scene::{CameraSim, StrayLight};

    fn frame(cfg: &CameraSim, k: u64, spot: Option<(f64, f64)>) -> Vec<u8> {
        let r = FrameRenderer::new(640, 480, cfg, 9);
        let mut f = vec![0; r.frame_bytes()];
        r.render(k, spot, &mut f);
        f
    }

    /// A small deterministic generator (xorshift64*).
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
        }
        fn below(&mut self, n: u64) -> u64 {
            self.next() % n
        }
    }

    #[test]
    fn finds_the_spot_to_a_few_hundredths_of_a_pixel() {
        let cfg = CameraSim::default();
        let mut d = Detector::new(DetectorConfig::default());
        let mut err2 = 0.0;
        let n = 200;
        for k in 0..n {
            let (u, v) = (100.0 + k as f64 * 2.137, 300.0 - k as f64 * 0.731);
            let det = d.detect(&frame(&cfg, k, Some((u, v))), 640, 480, 640).unwrap();
            // From the second frame on the spot is tracked in the window.
            let roi = if k == 0 { 0 } else { spot_flags::FROM_ROI };
            assert_eq!(det.flags, spot_flags::VALID | roi, "frame {k}: {det:?}");
            err2 += (det.u_px - u).powi(2) + (det.v_px - v).powi(2);
            assert!((det.background_dn - cfg.background_dn).abs() <= 1.0);
        }
        let rms = (err2 / (2 * n) as f64).sqrt();
        assert!(rms < 0.1, "centroid rms {rms} px per axis");
    }

    #[test]
    fn flags_no_spot_several_spots_saturation_and_stray_light() {
        let mut d = Detector::new(DetectorConfig::default());
        let cfg = CameraSim::default();
        let det = d.detect(&frame(&cfg, 0, None), 640, 480, 640).unwrap();
        assert_eq!(det.flags, spot_flags::NO_SPOT);

        let two = CameraSim {
            stray_light: vec![StrayLight {
                u_px: 400.0,
                v_px: 100.0,
                sigma_px: 1.5,
                peak_dn: 100.0,
            }],
            ..cfg.clone()
        };
        let det = d
            .detect(&frame(&two, 1, Some((200.0, 200.0))), 640, 480, 640)
            .unwrap();
        assert_ne!(det.flags & spot_flags::SEVERAL_SPOTS, 0);
        assert_eq!(det.flags & spot_flags::VALID, 0);

        let big = CameraSim {
            stray_light: vec![StrayLight {
                u_px: 400.0,
                v_px: 100.0,
                sigma_px: 15.0,
                peak_dn: 150.0,
            }],
            ..cfg.clone()
        };
        let det = d
            .detect(&frame(&big, 2, Some((200.0, 200.0))), 640, 480, 640)
            .unwrap();
        assert_eq!(
            det.flags,
            spot_flags::VALID | spot_flags::STRAY_REJECTED,
            "{det:?}"
        );
        assert!((det.u_px - 200.0).abs() < 0.2);

        let hot = CameraSim {
            spot_peak_dn: 600.0,
            ..cfg.clone()
        };
        let det = d
            .detect(&frame(&hot, 3, Some((200.0, 200.0))), 640, 480, 640)
            .unwrap();
        assert_ne!(det.flags & spot_flags::SATURATED, 0);

        let det = d
            .detect(&frame(&cfg, 4, Some((0.5, 200.0))), 640, 480, 640)
            .unwrap();
        assert_ne!(det.flags & spot_flags::AT_EDGE, 0);
    }

    #[test]
    fn bad_frames_are_errors() {
        let mut d = Detector::new(DetectorConfig::default());
        assert!(d.detect(&[0u8; 100], 20, 20, 20).is_err());
        assert!(d.detect(&[0u8; 100], 10, 10, 5).is_err());
        assert!(d.detect(&[], 0, 0, 0).is_err());
        // stride larger than width: the padding is ignored
        let mut f = vec![0u8; 64 * 10];
        f[5 * 64 + 70 % 64] = 200;
        assert!(d.detect(&f, 32, 10, 64).is_ok());
    }

    #[test]
    fn all_dark_or_all_bright_frames_do_not_panic() {
        let mut d = Detector::new(DetectorConfig::default());
        let det = d.detect(&vec![255u8; 640 * 480], 640, 480, 640).unwrap();
        assert_eq!(det.flags & spot_flags::VALID, 0);
        let det = d.detect(&vec![0u8; 640 * 480], 640, 480, 640).unwrap();
        assert_eq!(det.flags, spot_flags::NO_SPOT);
    }

    #[test]
    fn the_window_follows_the_spot_and_falls_back_to_the_full_frame() {
        let cfg = CameraSim::default();
        let mut d = Detector::new(DetectorConfig::default());
        let det = d
            .detect(&frame(&cfg, 0, Some((300.0, 200.0))), 640, 480, 640)
            .unwrap();
        assert_eq!(det.flags, spot_flags::VALID);
        let det = d
            .detect(&frame(&cfg, 1, Some((310.0, 195.0))), 640, 480, 640)
            .unwrap();
        assert_eq!(det.flags, spot_flags::VALID | spot_flags::FROM_ROI);
        assert!((det.u_px - 310.0).abs() < 0.2 && (det.v_px - 195.0).abs() < 0.2);

        // A jump out of the window: found in the same call in the full frame.
        let det = d
            .detect(&frame(&cfg, 2, Some((100.0, 400.0))), 640, 480, 640)
            .unwrap();
        assert_eq!(det.flags, spot_flags::VALID, "{det:?}");
        assert!((det.u_px - 100.0).abs() < 0.2);

        // On the window's edge (31 px right of the prediction at 100): full frame.
        let det = d
            .detect(&frame(&cfg, 3, Some((131.5, 400.0))), 640, 480, 640)
            .unwrap();
        assert_eq!(det.flags, spot_flags::VALID, "{det:?}");
        assert!((det.u_px - 131.5).abs() < 0.2);

        // Two spots inside the window: the full frame says so too.
        let two = CameraSim {
            stray_light: vec![StrayLight {
                u_px: 140.0,
                v_px: 400.0,
                sigma_px: 1.5,
                peak_dn: 100.0,
            }],
            ..cfg.clone()
        };
        let det = d
            .detect(&frame(&two, 4, Some((128.0, 400.0))), 640, 480, 640)
            .unwrap();
        assert_eq!(det.flags, spot_flags::SEVERAL_SPOTS, "{det:?}");
        // The last good centroid is kept.
        assert!((d.prediction().unwrap().0 - 131.5).abs() < 0.2);
        // The spot moved 40 px on, out of that centroid's window, a ghost 20 px behind it
        // within the window: after a frame without a clean spot the full frame is searched,
        // and both are seen (the window alone took the ghost for the spot).
        let ghost = CameraSim {
            stray_light: vec![StrayLight {
                u_px: 151.5,
                v_px: 400.0,
                sigma_px: 1.5,
                peak_dn: 150.0,
            }],
            ..cfg.clone()
        };
        let det = d
            .detect(&frame(&ghost, 40, Some((171.5, 400.0))), 640, 480, 640)
            .unwrap();
        assert_eq!(det.flags, spot_flags::SEVERAL_SPOTS, "{det:?}");
        d.set_prediction(131.5, 400.0);

        // No spot: the window finds nothing, nor does the full frame.
        let det = d.detect(&frame(&cfg, 5, None), 640, 480, 640).unwrap();
        assert_eq!(det.flags, spot_flags::NO_SPOT);

        // At the image corner: the window is shifted inside the image, AT_EDGE as before.
        d.set_prediction(1.0, 1.0);
        let det = d
            .detect(&frame(&cfg, 6, Some((0.5, 0.5))), 640, 480, 640)
            .unwrap();
        assert_ne!(det.flags & spot_flags::AT_EDGE, 0, "{det:?}");
        assert_ne!(det.flags & spot_flags::FROM_ROI, 0, "{det:?}");

        // A stray blob inside the window is rejected there as in the full frame.
        let big = CameraSim {
            stray_light: vec![StrayLight {
                u_px: 295.0,
                v_px: 300.0,
                sigma_px: 6.0,
                peak_dn: 200.0,
            }],
            ..cfg.clone()
        };
        d.set_prediction(310.0, 300.0);
        let det = d
            .detect(&frame(&big, 7, Some((325.0, 300.0))), 640, 480, 640)
            .unwrap();
        assert_eq!(
            det.flags,
            spot_flags::VALID | spot_flags::STRAY_REJECTED | spot_flags::FROM_ROI,
            "{det:?}"
        );
        assert!((det.u_px - 325.0).abs() < 0.3, "{det:?}");
    }

    #[test]
    fn the_window_is_disabled_by_roi_half_0_and_follows_the_camera_offset() {
        let cfg = CameraSim::default();
        let mut d = Detector::new(DetectorConfig {
            roi_half_px: 0,
            ..DetectorConfig::default()
        });
        for k in 0..5 {
            let det = d
                .detect(&frame(&cfg, k, Some((300.0, 200.0))), 640, 480, 640)
                .unwrap();
            assert_eq!(det.flags, spot_flags::VALID);
        }
        let mut d = Detector::new(DetectorConfig::default());
        d.detect(&frame(&cfg, 0, Some((300.0, 200.0))), 640, 480, 640)
            .unwrap();
        // The camera window moves by (+100, +50): the same sensor spot is at (200, 150).
        d.set_origin(100, 50);
        assert_eq!(
            d.prediction().map(|(u, v)| (u.round(), v.round())),
            Some((200.0, 150.0))
        );
        let det = d
            .detect(&frame(&cfg, 1, Some((200.0, 150.0))), 640, 480, 640)
            .unwrap();
        assert_eq!(det.flags, spot_flags::VALID | spot_flags::FROM_ROI);
        // A prediction off the frame searches the full frame.
        d.set_prediction(-50.0, 10.0);
        let det = d
            .detect(&frame(&cfg, 2, Some((20.0, 20.0))), 640, 480, 640)
            .unwrap();
        assert_eq!(det.flags, spot_flags::VALID);
    }

    #[test]
    fn window_background_is_robust() {
        let cfg = CameraSim::default();
        let mut d = Detector::new(DetectorConfig::default());
        for k in 0..100 {
            let (u, v) = (320.0 + (k % 7) as f64, 240.0);
            d.set_prediction(u, v);
            let det = d.detect(&frame(&cfg, k, Some((u, v))), 640, 480, 640).unwrap();
            assert_eq!(det.flags, spot_flags::VALID | spot_flags::FROM_ROI);
            assert!((det.background_dn - cfg.background_dn).abs() <= 1.0, "{det:?}");
            assert!((det.noise_dn - cfg.read_noise_dn).abs() <= 1.0, "{det:?}");
        }
    }

    /// Random rows: every byte value, long and short runs, runs across 32-byte chunks.
    fn random_frame(rng: &mut Rng, width: usize, height: usize, stride: usize) -> Vec<u8> {
        let mut f = vec![0u8; stride * height];
        let style = rng.below(4);
        for p in f.iter_mut() {
            *p = match style {
                0 => rng.below(256) as u8,
                1 => 10 + rng.below(8) as u8,
                _ => {
                    if rng.below(50) == 0 {
                        200
                    } else {
                        12
                    }
                }
            };
        }
        // blobs and long bright stretches
        for _ in 0..rng.below(6) {
            let (x, y) = (
                rng.below(width as u64) as usize,
                rng.below(height as u64) as usize,
            );
            let len = 1 + rng.below(80) as usize;
            for yy in y..(y + 1 + rng.below(6) as usize).min(height) {
                for xx in x..(x + len).min(width) {
                    f[yy * stride + xx] = 100 + rng.below(156) as u8;
                }
            }
        }
        f
    }

    #[test]
    fn the_kernels_find_the_same_runs() {
        if !ScanKernel::Avx2.is_available() {
            eprintln!("no AVX2 on this CPU: nothing to compare");
            return;
        }
        #[cfg(target_arch = "x86_64")]
        {
            let mut rng = Rng(0x1234_5678_9abc_def1);
            let (mut a, mut b) = (Vec::new(), Vec::new());
            let (mut max_a, mut max_b) = (Vec::new(), Vec::new());
            for case in 0..3000 {
                let width = 1 + rng.below(200) as usize;
                let height = 1 + rng.below(4) as usize;
                let stride = width + rng.below(40) as usize;
                let f = random_frame(&mut rng, width, height, stride);
                let thr = match case % 5 {
                    0 => 0,
                    1 => 254,
                    2 => 255,
                    _ => rng.below(256) as u8,
                };
                let x0 = rng.below(width as u64) as usize;
                let win = Window {
                    x0,
                    x1: x0 + 1 + rng.below((width - x0) as u64) as usize,
                    y0: 0,
                    y1: height,
                };
                let (mut hist_a, mut hist_b) = ([0u32; 256], [0u32; 256]);
                let step = 1 + rng.below(70) as usize;
                let (sa, sb) = (
                    Sample {
                        hist: &mut hist_a,
                        step,
                    },
                    Sample {
                        hist: &mut hist_b,
                        step,
                    },
                );
                row_maxima_portable(&f, stride, win, Some(sa), &mut max_a);
                // SAFETY: AVX2 availability was checked above.
                unsafe { avx2::row_maxima(&f, stride, win, Some(sb), &mut max_b) };
                let what = format!("case {case}: {width}×{height} stride {stride} thr {thr} {win:?}");
                assert_eq!(max_a, max_b, "{what}");
                assert_eq!(hist_a, hist_b, "{what}");
                a.clear();
                b.clear();
                row_runs_portable(&f, stride, win, thr, &max_a, &mut a);
                // SAFETY: AVX2 availability was checked above.
                unsafe { avx2::row_runs_above(&f, stride, win, thr, &max_b, &mut b) };
                assert_eq!(a, b, "{what}");
            }
        }
    }

    #[test]
    fn avx2_and_portable_detectors_agree_on_random_frames() {
        if !ScanKernel::Avx2.is_available() {
            eprintln!("no AVX2 on this CPU: nothing to compare");
            return;
        }
        let mut rng = Rng(42);
        let cfg = CameraSim::default();
        let mut fast = Detector::with_kernel(DetectorConfig::default(), ScanKernel::Avx2);
        let mut slow = Detector::with_kernel(DetectorConfig::default(), ScanKernel::Portable);
        assert_eq!(
            (fast.kernel(), slow.kernel()),
            (ScanKernel::Avx2, ScanKernel::Portable)
        );
        for k in 0..300 {
            let (f, w, h, s) = if k % 3 == 0 {
                let (w, h) = (1 + rng.below(300) as usize, 1 + rng.below(100) as usize);
                let s = w + rng.below(33) as usize;
                (random_frame(&mut rng, w, h, s), w, h, s)
            } else {
                let u = rng.below(640) as f64 + 0.37;
                let v = rng.below(480) as f64 + 0.61;
                (frame(&cfg, k, Some((u, v))), 640, 480, 640)
            };
            let (a, b) = (
                fast.detect(&f, w, h, s).unwrap(),
                slow.detect(&f, w, h, s).unwrap(),
            );
            assert_eq!(a, b, "frame {k} {w}×{h}");
            assert_eq!(fast.prediction(), slow.prediction());
        }
    }

    #[test]
    fn full_frame_results_equal_the_previous_detector() {
        let mut rng = Rng(7);
        let cfg = CameraSim::default();
        let stray = CameraSim {
            stray_light: vec![
                StrayLight {
                    u_px: 400.0,
                    v_px: 100.0,
                    sigma_px: 15.0,
                    peak_dn: 150.0,
                },
                StrayLight {
                    u_px: 500.0,
                    v_px: 300.0,
                    sigma_px: 1.5,
                    peak_dn: 80.0,
                },
            ],
            ..cfg.clone()
        };
        let config = DetectorConfig {
            roi_half_px: 0,
            ..DetectorConfig::default()
        };
        let mut new = Detector::new(config.clone());
        let mut old = crate::detect_reference::Detector::new(config);
        for k in 0..200 {
            let (f, w, h, s) = match k % 4 {
                0 => {
                    let (w, h) = (1 + rng.below(300) as usize, 1 + rng.below(100) as usize);
                    let s = w + rng.below(33) as usize;
                    (random_frame(&mut rng, w, h, s), w, h, s)
                }
                1 => (frame(&stray, k, Some((200.5, 200.25))), 640, 480, 640),
                _ => {
                    let u = rng.below(640) as f64 + 0.37;
                    (frame(&cfg, k, Some((u, 240.0))), 640, 480, 640)
                }
            };
            let a = new.detect(&f, w, h, s).unwrap();
            let b = old.detect(&f, w, h, s).unwrap();
            assert_eq!(
                (a.u_px, a.v_px, a.intensity_dn, a.background_dn, a.noise_dn),
                (b.u_px, b.v_px, b.intensity_dn, b.background_dn, b.noise_dn),
                "frame {k}"
            );
            assert_eq!(
                (a.peak_dn, a.area_px, a.components, a.flags),
                (b.peak_dn, b.area_px, b.components, b.flags),
                "frame {k}"
            );
        }
    }

    #[test]
    fn buffers_stop_growing_once_warm() {
        let cfg = CameraSim {
            stray_light: vec![StrayLight {
                u_px: 400.0,
                v_px: 100.0,
                sigma_px: 15.0,
                peak_dn: 150.0,
            }],
            ..CameraSim::default()
        };
        let r = FrameRenderer::new(640, 480, &cfg, 3);
        let frames: Vec<Vec<u8>> = (0..16)
            .map(|k| {
                let mut f = vec![0; r.frame_bytes()];
                let spot = (k % 5 != 4).then_some((100.0 + 30.0 * k as f64, 200.0 + 7.0 * k as f64));
                r.render(k, spot, &mut f);
                f
            })
            .collect();
        let mut d = Detector::new(DetectorConfig::default());
        for f in &frames {
            d.detect(f, 640, 480, 640).unwrap();
        }
        let warm = d.capacities();
        for _ in 0..20 {
            for f in &frames {
                d.detect(f, 640, 480, 640).unwrap();
            }
            assert_eq!(d.capacities(), warm);
        }
    }
}
