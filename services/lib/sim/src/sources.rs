//! Simulated acquisition sources: the scene's camera, inclinometer and total station behind
//! the node runtime's source traits, so that the launcher injects them into the production
//! services in place of devices (which never know the simulator).

use crate::{FrameRenderer, Scene, SceneError, Schedule};
use tspose_ipc_types::{
    FrameHeader, StationObservation, TiltSample, Truth, pixel_format, stage, station_flags, tilt_flags,
};
use tspose_model::{Calibration, observe};
use tspose_node::FrameBuf;
use tspose_node::source::{Acquisition, FrameSource, SampleSource};
use tspose_time::{monotonic_ns, thread_cpu_ns};

/// Samples of a schedule that reach the host after their transport delay.
struct Arrivals {
    schedule: Schedule,
    next_k: u64,
}

impl Arrivals {
    fn new(schedule: Schedule, now_ns: u64) -> Self {
        let next_k = schedule.next_after(now_ns);
        Self { schedule, next_k }
    }
}

/// The scene's inclinometer (specific force, noise, range, its clock and link).
pub struct SimTiltSource {
    scene: Scene,
    arrivals: Arrivals,
}

impl SimTiltSource {
    pub fn new(scene: Scene, epoch_ns: u64, now_ns: u64) -> Self {
        let i = &scene.inclinometer;
        let schedule = Schedule::new(epoch_ns, i.rate_hz, i.latency_ms * 1e-3);
        Self {
            arrivals: Arrivals::new(schedule, now_ns),
            scene,
        }
    }

    fn arrival_ns(&self, k: u64) -> u64 {
        self.arrivals.schedule.due_ns(k) + self.scene.inclinometer.transport.delay_ns(self.scene.seed, 2, k)
    }
}

impl Acquisition for SimTiltSource {
    fn next_due_ns(&mut self) -> Option<u64> {
        Some(self.arrival_ns(self.arrivals.next_k))
    }
    fn expected_rate_hz(&self) -> Option<f64> {
        Some(self.scene.inclinometer.rate_hz)
    }
}

impl SampleSource<TiltSample> for SimTiltSource {
    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(TiltSample)) {
        while self.arrival_ns(self.arrivals.next_k) <= now_ns {
            let k = self.arrivals.next_k;
            self.arrivals.next_k += 1;
            let t_s = self.arrivals.schedule.scene_time_s(k);
            let s = self.scene.tilt_sample(k, t_s);
            let mut msg = TiltSample {
                sequence: k + 1,
                device_time_ns: self.scene.inclinometer.clock.device_ns(t_s),
                receive_time_ns: now_ns,
                eta_rad: s.reading.eta_rad,
                theta_rad: s.reading.theta_rad,
                temperature_c: f64::NAN,
                flags: if s.out_of_range {
                    tilt_flags::OUT_OF_RANGE
                } else {
                    tilt_flags::VALID
                },
                ..TiltSample::default()
            };
            msg.trail.stamp(stage::ACQUIRED, now_ns);
            emit(msg);
        }
    }
}

/// The scene's total station (polar measurement with noise, latency, its clock and link).
pub struct SimStationSource {
    scene: Scene,
    arrivals: Arrivals,
}

impl SimStationSource {
    pub fn new(scene: Scene, epoch_ns: u64, now_ns: u64) -> Self {
        let s = &scene.station;
        let schedule = Schedule::new(epoch_ns, s.rate_hz, s.latency_ms * 1e-3);
        Self {
            arrivals: Arrivals::new(schedule, now_ns),
            scene,
        }
    }

    /// Measured at `t_k`, sent after the instrument's latency, on the wire for its transport time.
    fn arrival_ns(&self, k: u64) -> u64 {
        self.arrivals.schedule.due_ns(k) + self.scene.station.transport.delay_ns(self.scene.seed, 3, k)
    }
}

impl Acquisition for SimStationSource {
    fn next_due_ns(&mut self) -> Option<u64> {
        Some(self.arrival_ns(self.arrivals.next_k))
    }
    fn expected_rate_hz(&self) -> Option<f64> {
        Some(self.scene.station.rate_hz)
    }
}

impl SampleSource<StationObservation> for SimStationSource {
    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(StationObservation)) {
        while self.arrival_ns(self.arrivals.next_k) <= now_ns {
            let k = self.arrivals.next_k;
            self.arrivals.next_k += 1;
            let t_s = self.arrivals.schedule.scene_time_s(k);
            let s = self.scene.station_sample(k, t_s);
            let mut msg = StationObservation {
                sequence: k + 1,
                device_time_ns: self.scene.station.clock.device_ns(t_s),
                receive_time_ns: now_ns,
                hz_rad: s.measurement.hz_rad,
                zenith_rad: s.measurement.zenith_rad,
                slope_distance_m: s.measurement.slope_distance_m,
                flags: station_flags::VALID,
                ..StationObservation::default()
            };
            msg.trail.stamp(stage::ACQUIRED, now_ns);
            emit(msg);
        }
    }
}

/// Frames rendered from the scene (the ground truth of each goes out with it).
pub struct SimFrameSource {
    scene: Scene,
    calibration: Calibration,
    renderer: FrameRenderer,
    schedule: Schedule,
    next_k: u64,
    render_cpu_ns: u64,
    /// The region read out: offset x, y, width, height (px).
    roi: [u32; 4],
}

impl SimFrameSource {
    pub fn new(scene: Scene, epoch_ns: u64, now_ns: u64) -> Result<Self, SceneError> {
        let calibration = scene.true_calibration()?;
        let c = calibration.camera();
        let roi = match scene.camera.roi_px {
            Some([x, y, w, h]) => {
                if x.saturating_add(w) > c.width_px || y.saturating_add(h) > c.height_px {
                    return Err(SceneError::Invalid {
                        origin: "scene".into(),
                        message: format!(
                            "camera.roi_px {:?} reaches beyond the {}×{} px sensor",
                            [x, y, w, h],
                            c.width_px,
                            c.height_px
                        ),
                    });
                }
                [x, y, w, h]
            }
            None => [0, 0, c.width_px, c.height_px],
        };
        let renderer = FrameRenderer::new(roi[2] as usize, roi[3] as usize, &scene.camera, scene.seed);
        let latency_s = scene.camera.exposure_us * 0.5e-6 + scene.camera.readout_latency_ms * 1e-3;
        let schedule = Schedule::new(epoch_ns, scene.camera.fps, latency_s);
        let next_k = schedule.next_after(now_ns);
        Ok(Self {
            scene,
            calibration,
            renderer,
            schedule,
            next_k,
            render_cpu_ns: 0,
            roi,
        })
    }
}

impl Acquisition for SimFrameSource {
    fn next_due_ns(&mut self) -> Option<u64> {
        Some(
            self.schedule.due_ns(self.next_k)
                + self
                    .scene
                    .camera
                    .transport
                    .delay_ns(self.scene.seed, 1, self.next_k),
        )
    }

    fn take_simulation_cpu_ns(&mut self) -> u64 {
        std::mem::take(&mut self.render_cpu_ns)
    }

    fn expected_rate_hz(&self) -> Option<f64> {
        Some(self.scene.camera.fps)
    }
}

impl FrameSource for SimFrameSource {
    fn size(&self) -> (u32, u32) {
        (self.roi[2], self.roi[3])
    }

    fn fill(&mut self, header: &mut FrameHeader, pixels: &mut FrameBuf<'_>) -> Option<Truth> {
        let k = self.next_k;
        self.next_k += 1;
        let t_s = self.schedule.scene_time_s(k);
        let truth = self.scene.truth(t_s);
        let [ox, oy, _, _] = self.roi;
        let spot = observe(&truth.pose, &self.calibration)
            .ok()
            .map(|o| (o.spot.u_px - f64::from(ox), o.spot.v_px - f64::from(oy)));
        // The frame is here; drawing it is the simulator's work, not the camera's delay.
        let arrived_ns = monotonic_ns();
        let cpu0 = thread_cpu_ns();
        self.renderer.render_into(k, spot, pixels);
        self.render_cpu_ns += thread_cpu_ns().saturating_sub(cpu0);
        let (w, h) = self.size();
        *header = FrameHeader {
            sequence: k + 1,
            device_time_ns: self
                .scene
                .camera
                .clock
                .device_ns(t_s - self.scene.camera.exposure_us * 0.5e-6),
            width_px: w,
            height_px: h,
            stride_bytes: w,
            pixel_format: pixel_format::MONO8,
            offset_x_px: ox,
            offset_y_px: oy,
            exposure_us: self.scene.camera.exposure_us as f32,
            ..FrameHeader::default()
        };
        header.trail.stamp(stage::COPY_STARTED, arrived_ns);
        header.trail.stamp(stage::ACQUIRED, monotonic_ns());
        let p = truth.pose;
        Some(Truth {
            frame_sequence: k + 1,
            time_ns: self.schedule.time_ns(k),
            position_m: [p.position_m.x, p.position_m.y, p.position_m.z],
            roll_rad: p.roll_rad,
            pitch_rad: p.pitch_rad,
            yaw_rad: p.yaw_rad,
            spot_u_px: spot.map_or(f64::NAN, |s| s.0 + f64::from(ox)),
            spot_v_px: spot.map_or(f64::NAN, |s| s.1 + f64::from(oy)),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn scene(text: &str) -> Scene {
        Scene::from_toml_str(text, "t", Path::new(".")).unwrap()
    }

    #[test]
    fn tilt_samples_arrive_after_their_latency() {
        let s = scene(
            "[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n[inclinometer]\nrate_hz = 10\nlatency_ms = 20\n",
        );
        let mut src = SimTiltSource::new(s, 0, 0);
        let mut got = Vec::new();
        src.poll(19_999_999, &mut |m| got.push(m));
        assert!(got.is_empty());
        src.poll(120_000_000, &mut |m| got.push(m));
        assert_eq!(got.len(), 2);
        assert_eq!(
            (got[0].sequence, got[0].device_time_ns, got[1].device_time_ns),
            (1, 0, 100_000_000)
        );
        assert_eq!(got[0].flags, tilt_flags::VALID);
    }

    #[test]
    fn station_observations_follow_the_scene() {
        let s = scene("[trajectory]\nkind = \"static\"\nposition_m = [0.0, 20.0, 0.0]\n");
        let mut src = SimStationSource::new(s, 0, 0);
        let mut got = Vec::new();
        src.poll(1_000_000_000, &mut |m| got.push(m));
        assert_eq!(got.len(), 20);
        let m = got[3];
        assert!((m.hz_rad - std::f64::consts::FRAC_PI_2).abs() < 3e-5);
        assert!((m.slope_distance_m - 20.0).abs() < 0.006);
        assert_eq!(
            m.device_time_ns, 150_000_000,
            "device clock = scene time by default"
        );
    }

    #[test]
    fn frames_show_the_spot_where_the_model_puts_it() {
        let s = scene("[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n");
        let mut src = SimFrameSource::new(s, 1_000_000_000, 1_000_000_000).unwrap();
        assert_eq!(src.next_due_ns(), Some(1_000_000_000 + 2_000_000));
        let mut header = FrameHeader::default();
        let mut memory = vec![std::mem::MaybeUninit::<u8>::uninit(); 1280 * 1024];
        let mut frame = FrameBuf::new(&mut memory);
        let truth = src.fill(&mut header, &mut frame).unwrap();
        assert_eq!(
            (header.sequence, header.width_px, header.stride_bytes),
            (1, 1280, 1280)
        );
        let pixels = frame.pixels_mut().expect("every byte written");
        let (u, v) = (truth.spot_u_px.round() as usize, truth.spot_v_px.round() as usize);
        assert!(pixels[v * 1280 + u] > 80, "spot drawn at the truth pixel");
        assert_eq!(src.next_due_ns(), Some(1_000_000_000 + 12_000_000));
        assert!(src.take_simulation_cpu_ns() > 0 || cfg!(miri));
    }

    #[test]
    fn a_frame_arrives_before_it_is_drawn() {
        // The camera maps its clock with the receive time: with the drawing in it, frame times
        // ran 0.21 ms late (dynamic.toml on this machine).
        let s = scene("[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n");
        let mut src = SimFrameSource::new(s, 1_000_000_000, 1_000_000_000).unwrap();
        let mut header = FrameHeader::default();
        let mut memory = vec![std::mem::MaybeUninit::<u8>::uninit(); 1280 * 1024];
        let before = monotonic_ns();
        src.fill(&mut header, &mut FrameBuf::new(&mut memory)).unwrap();
        let t = header.trail.stamps_ns;
        assert!(before <= t[stage::COPY_STARTED] && t[stage::COPY_STARTED] <= t[stage::ACQUIRED]);
        assert!(t[stage::ACQUIRED] - t[stage::COPY_STARTED] >= src.take_simulation_cpu_ns() / 2);
    }

    #[test]
    fn a_region_of_interest_is_read_out_with_its_offset() {
        let s = scene(
            "[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n[camera]\nroi_px = [512, 384, 256, 256]\n",
        );
        let mut src = SimFrameSource::new(s, 1_000_000_000, 1_000_000_000).unwrap();
        assert_eq!(src.size(), (256, 256));
        let mut header = FrameHeader::default();
        let mut memory = vec![std::mem::MaybeUninit::<u8>::uninit(); 256 * 256];
        let mut frame = FrameBuf::new(&mut memory);
        let truth = src.fill(&mut header, &mut frame).unwrap();
        assert_eq!(
            (header.width_px, header.offset_x_px, header.offset_y_px),
            (256, 512, 384)
        );
        let pixels = frame.pixels_mut().expect("every byte written");
        let (u, v) = (
            truth.spot_u_px.round() as usize - 512,
            truth.spot_v_px.round() as usize - 384,
        );
        assert!(
            pixels[v * 256 + u] > 80,
            "spot drawn at the truth pixel, in the region"
        );
        let outside = scene(
            "[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n[camera]\nroi_px = [1200, 0, 256, 256]\n",
        );
        assert!(SimFrameSource::new(outside, 0, 0).is_err());
    }
}
