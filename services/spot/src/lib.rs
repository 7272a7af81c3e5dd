//! The spot service: subscribes to frames, finds the laser spot, publishes its centroid.

pub mod detect;

pub use detect::{Detection, Detector, DetectorConfig, FrameError};

use serde::{Deserialize, Serialize};
use tspose_ipc_types::{SpotCentroid, pixel_format, spot_flags, stage, topic};
use tspose_node::{Counters, Flow, NodeError, OnInput, Runtime, monotonic_ns};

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
    msg
}

pub fn run(rt: &Runtime, config: &SpotServiceConfig) -> Result<(), NodeError> {
    let frames = rt.frame_subscriber()?;
    let spots = rt.publisher::<SpotCentroid>(topic::SPOT)?;
    let mut detector = Detector::new(config.detector.clone());
    rt.signal_ready();
    let counters: &Counters = rt.counters();
    rt.run(
        &[frames.listener()],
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
