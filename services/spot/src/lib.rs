//! The spot service: subscribes to frames, finds the laser spot, publishes its centroid.
//!
//! The detector tracks the spot: it searches a window around the last good centroid first
//! (results flagged [`spot_flags::FROM_ROI`]) and the full frame when the spot is not cleanly
//! there; the threshold pass uses AVX2 when the CPU has it. See [`detect`].

pub mod detect;
#[cfg(test)]
mod detect_reference;

pub use detect::{BufferCapacities, Detection, Detector, DetectorConfig, FrameError, ScanKernel};

use serde::{Deserialize, Serialize};
use tspose_ipc_types::{SpotCentroid, pixel_format, spot_flags, stage, topic};
use tspose_node::{Counters, Flow, NodeError, OnInput, Runtime, monotonic_ns};

/// The spot service's `config` table in a launch file; every field is optional, e.g.
///
/// ```toml
/// [[service]]
/// name = "spot"
/// kind = "spot"
/// [service.config.detector]
/// threshold_sigma = 6.0     # threshold above background, in noise σ
/// min_threshold_dn = 10.0   # ... and at least this many DN
/// min_area_px = 3           # smaller components are noise
/// max_area_px = 400         # larger ones are stray light
/// max_elongation = 3.0      # so are more elongated ones
/// background_step = 61      # full-frame background: every 61st pixel of every 7th row
/// secondary_fraction = 0.2  # a second spot counts from this fraction of the brightest
/// roi_half_px = 32          # search 64×64 px around the last centroid first; 0: full frame
/// ```
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SpotServiceConfig {
    pub detector: DetectorConfig,
}

/// Turns one frame into the centroid message (bad frames give a flagged message, not an error).
pub fn centroid_message(
    detector: &mut Detector,
    header: &tspose_ipc_types::FrameHeader,
    pixels: &[u8],
    received_ns: u64,
) -> SpotCentroid {
    let mut msg = SpotCentroid {
        frame_sequence: header.sequence,
        time_ns: header.exposure_mid_time_ns,
        trail: header.trail,
        ..SpotCentroid::default()
    };
    msg.trail.stamp(stage::SPOT_RECEIVED, received_ns);
    let geometry_ok = header.pixel_format == pixel_format::MONO8;
    let det = if geometry_ok {
        detector.set_origin(header.offset_x_px, header.offset_y_px);
        detector.detect(
            pixels,
            header.width_px as usize,
            header.height_px as usize,
            header.stride_bytes as usize,
        )
    } else {
        Err(FrameError::BadGeometry {
            width: 0,
            height: 0,
            stride: 0,
        })
    };
    match det {
        Ok(d) => {
            msg.u_px = d.u_px + f64::from(header.offset_x_px);
            msg.v_px = d.v_px + f64::from(header.offset_y_px);
            msg.intensity_dn = d.intensity_dn;
            msg.background_dn = d.background_dn as f32;
            msg.peak_dn = u16::from(d.peak_dn);
            msg.area_px = d.area_px;
            msg.components = d.components;
            msg.flags = d.flags;
        }
        Err(e) => {
            tracing::warn!(frame = header.sequence, "bad frame: {e}");
            msg.u_px = f64::NAN;
            msg.v_px = f64::NAN;
            msg.flags = spot_flags::BAD_FRAME | spot_flags::NO_SPOT;
        }
    }
    if header.flags & tspose_ipc_types::frame_flags::CLOCK_RELOCKED != 0 {
        msg.flags |= spot_flags::CLOCK_RELOCKED;
    }
    msg
}

pub fn run(rt: &Runtime, config: &SpotServiceConfig) -> Result<(), NodeError> {
    let frames = rt.frame_subscriber()?;
    let spots = rt.publisher::<SpotCentroid>(topic::SPOT)?;
    let mut detector = Detector::new(config.detector.clone());
    tracing::info!(
        kernel = detector.kernel().name(),
        roi_half_px = config.detector.roi_half_px,
        "spot detector"
    );
    rt.signal_ready();
    let counters: &Counters = rt.counters();
    rt.run(
        &[frames.paced_input()],
        &mut OnInput(|_| {
            let lost = frames.drain(|header, pixels| {
                let msg = centroid_message(&mut detector, header, pixels, monotonic_ns());
                Counters::add(&counters.processed, 1);
                if msg.flags & spot_flags::BAD_FRAME != 0 {
                    Counters::add(&counters.errors, 1);
                }
                if let Err(e) = spots.publish(counters, stage::SPOT_PUBLISHED, msg) {
                    tracing::warn!("{e}");
                }
            });
            match lost {
                Ok(n) => Counters::add(&counters.lost_inputs, n),
                Err(e) => tracing::warn!("{e}"),
            }
            Flow::Continue
        }),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_without_the_new_fields_still_load() {
        let old: SpotServiceConfig = toml::from_str("[detector]\nthreshold_sigma = 5.0\n").unwrap();
        assert_eq!(old.detector.threshold_sigma, 5.0);
        assert_eq!(old.detector.roi_half_px, 32);
        let off: SpotServiceConfig = toml::from_str("[detector]\nroi_half_px = 0\n").unwrap();
        assert_eq!(off.detector.roi_half_px, 0);
        assert!(toml::from_str::<SpotServiceConfig>("[detector]\nroi = 3\n").is_err());
    }

    #[test]
    fn a_frame_on_a_relocking_camera_clock_gives_a_spot_that_says_so() {
        let cfg = tspose_sim::scene::CameraSim::default();
        let r = tspose_sim::FrameRenderer::new(320, 240, &cfg, 5);
        let mut f = vec![0; r.frame_bytes()];
        r.render(1, Some((100.0, 80.0)), &mut f);
        let relocked = tspose_ipc_types::frame_flags::CLOCK_RELOCKED;
        for (frame_flags, spot_flag) in [(0, 0), (relocked, spot_flags::CLOCK_RELOCKED)] {
            let header = tspose_ipc_types::FrameHeader {
                width_px: 320,
                height_px: 240,
                stride_bytes: 320,
                pixel_format: pixel_format::MONO8,
                flags: frame_flags,
                ..Default::default()
            };
            let msg = centroid_message(&mut Detector::new(DetectorConfig::default()), &header, &f, 0);
            assert_ne!(msg.flags & spot_flags::VALID, 0, "{msg:?}");
            assert_eq!(msg.flags & spot_flags::CLOCK_RELOCKED, spot_flag, "{msg:?}");
        }
    }

    #[test]
    fn centroids_are_in_sensor_pixels_when_the_camera_window_moves() {
        let cfg = tspose_sim::scene::CameraSim::default();
        let r = tspose_sim::FrameRenderer::new(320, 240, &cfg, 5);
        let mut d = Detector::new(DetectorConfig::default());
        let mut header = tspose_ipc_types::FrameHeader {
            width_px: 320,
            height_px: 240,
            stride_bytes: 320,
            pixel_format: pixel_format::MONO8,
            ..Default::default()
        };
        let mut f = vec![0; r.frame_bytes()];
        // The spot stays at sensor (500, 300) while the camera window moves.
        for (k, (ox, oy)) in [(300u32, 200u32), (310, 190), (250, 150)].into_iter().enumerate() {
            header.offset_x_px = ox;
            header.offset_y_px = oy;
            r.render(
                k as u64,
                Some((500.0 - f64::from(ox), 300.0 - f64::from(oy))),
                &mut f,
            );
            let msg = centroid_message(&mut d, &header, &f, 0);
            assert_ne!(msg.flags & spot_flags::VALID, 0, "{msg:?}");
            assert_eq!(msg.flags & spot_flags::FROM_ROI != 0, k > 0, "{msg:?}");
            assert!(
                (msg.u_px - 500.0).abs() < 0.2 && (msg.v_px - 300.0).abs() < 0.2,
                "{msg:?}"
            );
        }
    }

    #[test]
    fn a_window_cut_around_the_spot_gives_the_centroid_of_the_full_frame() {
        let cfg = tspose_sim::scene::CameraSim::default();
        let r = tspose_sim::FrameRenderer::new(320, 240, &cfg, 7);
        let full_header = tspose_ipc_types::FrameHeader {
            width_px: 320,
            height_px: 240,
            stride_bytes: 320,
            pixel_format: pixel_format::MONO8,
            ..Default::default()
        };
        let mut f = vec![0; r.frame_bytes()];
        let mut live = Detector::new(DetectorConfig::default());
        let mut windowed = Detector::new(DetectorConfig::default());
        let mut prev = centroid_message(
            &mut live,
            &full_header,
            &{
                r.render(0, Some((150.3, 120.7)), &mut f);
                f.clone()
            },
            0,
        );
        for k in 1..20u64 {
            let spot = (150.3 + 0.37 * k as f64, 120.7 - 0.21 * k as f64);
            r.render(k, Some(spot), &mut f);
            let whole = centroid_message(&mut live, &full_header, &f, 0);
            assert_ne!(whole.flags & spot_flags::FROM_ROI, 0, "{whole:?}");
            // The 64×64 window a recorder cuts around the previous centroid.
            let (x0, y0) = ((prev.u_px.round() as u32) - 32, (prev.v_px.round() as u32) - 32);
            let mut px = Vec::new();
            for y in y0..y0 + 64 {
                px.extend_from_slice(&f[(y * 320 + x0) as usize..(y * 320 + x0 + 64) as usize]);
            }
            let header = tspose_ipc_types::FrameHeader {
                width_px: 64,
                height_px: 64,
                stride_bytes: 64,
                offset_x_px: x0,
                offset_y_px: y0,
                ..full_header
            };
            let cut = centroid_message(&mut windowed, &header, &px, 0);
            assert_ne!(cut.flags & spot_flags::VALID, 0, "{cut:?}");
            assert!(
                (cut.u_px - whole.u_px).abs() < 1e-9 && (cut.v_px - whole.v_px).abs() < 1e-9,
                "frame {k}: window ({}, {}), full frame ({}, {})",
                cut.u_px,
                cut.v_px,
                whole.u_px,
                whole.v_px
            );
            prev = whole;
        }
    }
}
