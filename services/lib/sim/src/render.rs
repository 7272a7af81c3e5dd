//! The camera: 8-bit Mono frames of the spot, rendered straight into a caller's buffer (the
//! loaned shared-memory slice). Background and read noise come from a precomputed noise tile
//! copied at a random offset; shot noise and the spot are drawn only near the spot.

use crate::scene::{CameraSim, StrayLight};
use crate::sensors::{STREAM_CAMERA, STREAM_TILES, sample_rng};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use tspose_node::FrameBuf;

/// Extra noise rows beyond one frame, so that random offsets give different noise.
const TILE_EXTRA_ROWS: usize = 61;

/// What the renderer drew.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderedSpot {
    /// Pixels clipped at 255.
    pub saturated_px: u32,
    pub peak_dn: u8,
}

pub struct FrameRenderer {
    width: usize,
    height: usize,
    config: CameraSim,
    seed: u64,
    tile: Vec<u8>,
}

impl FrameRenderer {
    pub fn new(width: usize, height: usize, config: &CameraSim, seed: u64) -> Self {
        let mut rng = sample_rng(seed, STREAM_TILES, 0);
        let n = width * (height + TILE_EXTRA_ROWS);
        let tile = (0..n)
            .map(|_| {
                let z: f64 = StandardNormal.sample(&mut rng);
                (config.background_dn + config.read_noise_dn * z)
                    .round()
                    .clamp(0.0, 255.0) as u8
            })
            .collect();
        Self {
            width,
            height,
            config: config.clone(),
            seed,
            tile,
        }
    }

    pub fn frame_bytes(&self) -> usize {
        self.width * self.height
    }

    /// Renders frame `k` into the loaned frame memory of a frame publisher (every byte is
    /// written: the noise tile first); a frame of another size is sent blank.
    pub fn render_into(&self, k: u64, spot: Option<(f64, f64)>, frame: &mut FrameBuf<'_>) -> RenderedSpot {
        self.render_into_with(k, spot, &[], frame)
    }

    /// [`FrameRenderer::render_into`] with `extra` blobs of stray light in this frame only.
    pub fn render_into_with(
        &self,
        k: u64,
        spot: Option<(f64, f64)>,
        extra: &[StrayLight],
        frame: &mut FrameBuf<'_>,
    ) -> RenderedSpot {
        let (tile, mut rng) = self.tile_of(k);
        match frame.write_from(tile) {
            Some(out) => self.draw(spot, extra, out, &mut rng),
            None => {
                frame.fill(0);
                RenderedSpot {
                    saturated_px: 0,
                    peak_dn: 0,
                }
            }
        }
    }

    /// Renders frame `k` with the spot centred at `spot` (pixel coordinates, `None`: no spot on
    /// the sensor) into `out` (`width·height` bytes, every byte written).
    pub fn render(&self, k: u64, spot: Option<(f64, f64)>, out: &mut [u8]) -> RenderedSpot {
        let (tile, mut rng) = self.tile_of(k);
        let out = &mut out[..tile.len()];
        out.copy_from_slice(tile);
        self.draw(spot, &[], out, &mut rng)
    }

    /// The noise of frame `k`: a window of the precomputed tile at a random offset.
    fn tile_of(&self, k: u64) -> (&[u8], rand_chacha::ChaCha8Rng) {
        let n = self.frame_bytes();
        let mut rng = sample_rng(self.seed, STREAM_CAMERA, k);
        let row = rng.random_range(0..TILE_EXTRA_ROWS) * self.width;
        let col = rng.random_range(0..self.width.min(64));
        let start = row + col;
        (&self.tile[start..start + n], rng)
    }

    fn draw(
        &self,
        spot: Option<(f64, f64)>,
        extra: &[StrayLight],
        out: &mut [u8],
        rng: &mut rand_chacha::ChaCha8Rng,
    ) -> RenderedSpot {
        let mut drawn = RenderedSpot {
            saturated_px: 0,
            peak_dn: 0,
        };
        let blobs = spot
            .map(|(u, v)| StrayLight {
                u_px: u,
                v_px: v,
                sigma_px: self.config.spot_psf_sigma_px,
                peak_dn: self.config.spot_peak_dn,
            })
            .into_iter()
            .chain(self.config.stray_light.iter().copied())
            .chain(extra.iter().copied());
        for blob in blobs {
            self.draw_gaussian(&blob, out, rng, &mut drawn);
        }
        drawn
    }

    fn draw_gaussian(&self, b: &StrayLight, out: &mut [u8], rng: &mut impl Rng, drawn: &mut RenderedSpot) {
        if !(b.u_px.is_finite() && b.v_px.is_finite() && b.sigma_px > 0.0) {
            return;
        }
        let r = (4.0 * b.sigma_px).ceil() + 1.0;
        let (w, h) = (self.width as f64, self.height as f64);
        let u0 = (b.u_px - r).floor().max(0.0) as usize;
        let u1 = ((b.u_px + r).ceil().min(w - 1.0)).max(-1.0);
        let v0 = (b.v_px - r).floor().max(0.0) as usize;
        let v1 = ((b.v_px + r).ceil().min(h - 1.0)).max(-1.0);
        if u1 < 0.0 || v1 < 0.0 {
            return;
        }
        let inv = 1.0 / (2.0 * b.sigma_px * b.sigma_px);
        for y in v0..=v1 as usize {
            let dy = y as f64 - b.v_px;
            for x in u0..=u1 as usize {
                let dx = x as f64 - b.u_px;
                let signal = b.peak_dn * (-(dx * dx + dy * dy) * inv).exp();
                if signal < 0.05 {
                    continue;
                }
                let z: f64 = StandardNormal.sample(rng);
                let shot = (signal * self.config.gain_dn_per_e).sqrt() * z;
                let idx = y * self.width + x;
                let value = (out[idx] as f64 + signal + shot).round();
                if value >= 255.0 {
                    drawn.saturated_px += 1;
                }
                let px = value.clamp(0.0, 255.0) as u8;
                drawn.peak_dn = drawn.peak_dn.max(px);
                out[idx] = px;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_background_and_spot() {
        let cfg = CameraSim::default();
        let r = FrameRenderer::new(320, 240, &cfg, 3);
        let mut frame = vec![0u8; r.frame_bytes()];
        let s = r.render(0, Some((100.3, 50.7)), &mut frame);
        assert!(s.peak_dn > 100 && s.saturated_px == 0);
        let mean = frame.iter().map(|&p| p as f64).sum::<f64>() / frame.len() as f64;
        assert!((mean - cfg.background_dn).abs() < 1.0, "{mean}");
        // centre of gravity of the background-subtracted window is the spot centre
        let (mut sw, mut su, mut sv) = (0.0, 0.0, 0.0);
        for y in 45..57 {
            for x in 95..106 {
                let w = frame[y * 320 + x] as f64 - cfg.background_dn;
                sw += w;
                su += w * x as f64;
                sv += w * y as f64;
            }
        }
        assert!(
            (su / sw - 100.3).abs() < 0.15 && (sv / sw - 50.7).abs() < 0.15,
            "{} {}",
            su / sw,
            sv / sw
        );
        let mut again = vec![0u8; r.frame_bytes()];
        r.render(0, Some((100.3, 50.7)), &mut again);
        assert_eq!(frame, again, "deterministic per frame index");
    }

    #[test]
    fn saturation_and_off_image() {
        let cfg = CameraSim {
            spot_peak_dn: 400.0,
            ..CameraSim::default()
        };
        let r = FrameRenderer::new(64, 48, &cfg, 1);
        let mut frame = vec![0u8; r.frame_bytes()];
        assert!(r.render(1, Some((30.0, 20.0)), &mut frame).saturated_px > 0);
        let s = r.render(2, Some((-500.0, 20.0)), &mut frame);
        assert_eq!(s.saturated_px, 0);
        r.render(3, Some((63.9, 47.9)), &mut frame); // at the corner: no panic
    }
}
