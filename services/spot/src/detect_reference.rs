//! The detector as it was before the search window and the AVX2 kernel: tests compare the
//! full-frame results with it.

use crate::detect::{Detection, DetectorConfig, FrameError};
use tspose_ipc_types::spot_flags;

#[derive(Debug, Clone, Copy)]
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

#[derive(Default)]
pub struct Detector {
    config: DetectorConfig,
    runs: Vec<Run>,
    components: Vec<Component>,
    roots: Vec<u32>,
    accepted_w: Vec<f64>,
    stray_boxes: Vec<[u32; 4]>,
}

/// Components whose centre lies this close to a rejected blob's box are part of that blob.
const STRAY_MARGIN_PX: u32 = 6;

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

/// Largest value of a row: written as a plain reduction so that it compiles to SIMD max.
#[inline]
fn row_max(row: &[u8]) -> u8 {
    row.iter().fold(0u8, |m, &p| m.max(p))
}

impl Detector {
    pub fn new(config: DetectorConfig) -> Self {
        Self {
            config,
            runs: Vec::with_capacity(4096),
            components: Vec::with_capacity(256),
            roots: Vec::with_capacity(4096),
            accepted_w: Vec::with_capacity(64),
            stray_boxes: Vec::with_capacity(16),
        }
    }

    /// Background level and noise σ from a histogram of every `step`-th pixel (median, MAD).
    fn background(&self, pixels: &[u8], width: usize, height: usize, stride: usize) -> (f64, f64) {
        let mut hist = [0u32; 256];
        let step = self.config.background_step.max(1);
        let mut n = 0u32;
        for y in (0..height).step_by(7) {
            let row = &pixels[y * stride..y * stride + width];
            for &p in row.iter().step_by(step) {
                hist[p as usize] += 1;
                n += 1;
            }
        }
        let quantile = |h: &[u32; 256], q: f64| -> f64 {
            let target = (n as f64 * q).ceil().max(1.0) as u32;
            let mut acc = 0;
            for (v, &c) in h.iter().enumerate() {
                acc += c;
                if acc >= target {
                    return v as f64;
                }
            }
            255.0
        };
        let median = quantile(&hist, 0.5);
        // σ from the 15.9 % / 84.1 % quantiles (robust, and not zero for integer data).
        let spread = (quantile(&hist, 0.841) - quantile(&hist, 0.159)) / 2.0;
        (median, spread.max(0.5))
    }

    /// Finds the spot in a Mono8 frame.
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
        let (bg, noise) = self.background(pixels, width, height, stride);
        let threshold =
            (bg + (self.config.threshold_sigma * noise).max(self.config.min_threshold_dn)).min(254.0);
        let thr = threshold as u8; // candidates are strictly above
        self.runs.clear();
        let mut prev_row_runs = 0..0;
        for y in 0..height {
            let row = &pixels[y * stride..y * stride + width];
            let this_start = self.runs.len();
            if row_max(row) > thr {
                let mut x = 0;
                while x < width {
                    if row[x] > thr {
                        let x0 = x;
                        while x < width && row[x] > thr {
                            x += 1;
                        }
                        let idx = self.runs.len() as u32;
                        self.runs.push(Run {
                            y: y as u32,
                            x0: x0 as u32,
                            x1: (x - 1) as u32,
                            parent: idx,
                        });
                        // 8-connectivity with the previous row's runs
                        for j in prev_row_runs.clone() {
                            let r = self.runs[j];
                            if r.y + 1 == y as u32 && r.x0 <= x as u32 && r.x1 + 1 >= x0 as u32 {
                                union(&mut self.runs, idx, j as u32);
                            }
                        }
                    } else {
                        x += 1;
                    }
                }
            }
            prev_row_runs = this_start..self.runs.len();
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
        // Classify: noise (too small), stray light (too large or elongated), candidate spot.
        let mut stray_boxes = std::mem::take(&mut self.stray_boxes);
        stray_boxes.clear();
        for c in self.components.iter_mut() {
            if c.area < self.config.min_area_px || c.w <= 0.0 {
                c.area = 0; // noise
                continue;
            }
            det.components += 1;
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
        Ok(det)
    }
}
