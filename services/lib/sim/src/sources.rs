//! Simulated acquisition sources: the scene's camera, inclinometer and total station behind
//! the node runtime's source traits, so that the launcher injects them into the production
//! services in place of devices (which never know the simulator).

use crate::{DeviceFaults, FrameRenderer, Scene, SceneError, Schedule};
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
    /// The first sample after start, which `first_sample_late_ms` delays.
    first_k: u64,
}

impl Arrivals {
    fn new(schedule: Schedule, now_ns: u64) -> Self {
        let next_k = schedule.next_after(now_ns);
        Self {
            schedule,
            next_k,
            first_k: next_k,
        }
    }

    /// Sample `k`'s arrival: due, plus its link delay, plus the fault's lateness if it is the
    /// first after start.
    fn arrival_ns(&self, k: u64, link_delay_ns: u64, faults: &DeviceFaults) -> u64 {
        let late_ns = if k == self.first_k {
            (faults.first_sample_late_ms * 1e6) as u64
        } else {
            0
        };
        self.schedule.due_ns(k) + link_delay_ns + late_ns
    }
}

/// A device clock's reading at scene time `t_s` with the faults' clock steps.
fn stepped_device_ns(clock_ns: u64, faults: &DeviceFaults, t_s: f64) -> u64 {
    let step_ns = (faults.clock_step_s(t_s) * 1e9).round() as i64;
    clock_ns.saturating_add_signed(step_ns)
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
        let link_ns = self.scene.inclinometer.transport.delay_ns(self.scene.seed, 2, k);
        self.arrivals
            .arrival_ns(k, link_ns, &self.scene.faults.inclinometer)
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
            let faults = &self.scene.faults.inclinometer;
            if faults.stall.iter().any(|f| f.contains(t_s)) {
                continue;
            }
            let mut s = self.scene.tilt_sample(k, t_s);
            if faults.out_of_range.iter().any(|f| f.contains(t_s)) {
                // Tipped past its range: the reading saturates beyond it.
                s.reading.theta_rad = (self.scene.inclinometer.range_deg + 1.0).to_radians();
                s.out_of_range = true;
            }
            let mut msg = TiltSample {
                sequence: k + 1,
                device_time_ns: stepped_device_ns(self.scene.inclinometer.clock.device_ns(t_s), faults, t_s),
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
        let link_ns = self.scene.station.transport.delay_ns(self.scene.seed, 3, k);
        self.arrivals.arrival_ns(k, link_ns, &self.scene.faults.station)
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
            let faults = &self.scene.faults.station;
            if faults.stall.iter().any(|f| f.contains(t_s)) {
                continue;
            }
            let s = self.scene.station_sample(k, t_s);
            let lost = faults.lock_loss.iter().any(|f| f.contains(t_s));
            let (hz_rad, zenith_rad, slope_distance_m) = if lost {
                (f64::NAN, f64::NAN, f64::NAN)
            } else {
                (
                    s.measurement.hz_rad,
                    s.measurement.zenith_rad,
                    s.measurement.slope_distance_m,
                )
            };
            let mut msg = StationObservation {
                sequence: k + 1,
                device_time_ns: stepped_device_ns(self.scene.station.clock.device_ns(t_s), faults, t_s),
                receive_time_ns: now_ns,
                hz_rad,
                zenith_rad,
                slope_distance_m,
                flags: if lost {
                    station_flags::LOCK_LOST
                } else {
                    station_flags::VALID
                },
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
    /// This frame's stray-light faults (kept: no allocation per frame).
    stray: Vec<crate::scene::StrayLight>,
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
            stray: Vec::new(),
        })
    }
}

impl Acquisition for SimFrameSource {
    fn next_due_ns(&mut self) -> Option<u64> {
        // A dropped frame never comes: the next one is due.
        while self
            .scene
            .faults
            .camera
            .frame_drop
            .iter()
            .any(|f| f.contains(self.schedule.scene_time_s(self.next_k)))
        {
            self.next_k += 1;
        }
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
        let occluded = self.scene.faults.camera.occlusion.iter().any(|f| f.contains(t_s));
        let spot = observe(&truth.pose, &self.calibration)
            .ok()
            .filter(|_| !occluded)
            .map(|o| (o.spot.u_px - f64::from(ox), o.spot.v_px - f64::from(oy)));
        // The frame is here; drawing it is the simulator's work, not the camera's delay.
        let arrived_ns = monotonic_ns();
        let cpu0 = thread_cpu_ns();
        self.stray.clear();
        self.stray.extend(
            self.scene
                .faults
                .camera
                .stray_light
                .iter()
                .filter(|f| f.interval().contains(t_s))
                .filter_map(|f| f.blob(spot)),
        );
        self.renderer.render_into_with(k, spot, &self.stray, pixels);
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

    /// The first `n` frames of the scene's camera (1280×1024), each looked at by `look`.
    fn frames<T>(s: Scene, n: usize, mut look: impl FnMut(&FrameHeader, &Truth, &[u8]) -> T) -> Vec<T> {
        let mut src = SimFrameSource::new(s, 0, 0).unwrap();
        let mut memory = vec![std::mem::MaybeUninit::<u8>::uninit(); 1280 * 1024];
        (0..n)
            .map(|_| {
                src.next_due_ns();
                let mut header = FrameHeader::default();
                let mut frame = FrameBuf::new(&mut memory);
                let truth = src.fill(&mut header, &mut frame).unwrap();
                look(&header, &truth, frame.pixels_mut().unwrap())
            })
            .collect()
    }

    const STILL: &str = "[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n";

    #[test]
    fn a_station_s_lock_loss_and_stall_are_in_its_samples() {
        let s = scene(&format!(
            "{STILL}[[faults.station.lock_loss]]\nat_s = 0.2\nduration_s = 0.2\n[[faults.station.stall]]\nat_s = 0.6\nduration_s = 0.2\n[[faults.station.clock_step]]\nat_s = 0.9\nstep_s = 0.3\n"
        ));
        let mut src = SimStationSource::new(s, 0, 0);
        let mut got = Vec::new();
        src.poll(2_000_000_000, &mut |m| got.push(m));
        // 20 Hz: samples 0.2–0.35 s lost, 0.6–0.75 s never sent.
        let lost: Vec<u64> = got
            .iter()
            .filter(|m| m.flags & station_flags::LOCK_LOST != 0)
            .map(|m| m.sequence)
            .collect();
        assert_eq!(lost, vec![5, 6, 7, 8]);
        assert!(
            got.iter()
                .filter(|m| m.flags & station_flags::LOCK_LOST != 0)
                .all(|m| m.flags & station_flags::VALID == 0 && m.hz_rad.is_nan())
        );
        assert!(got.iter().all(|m| !(13..=16).contains(&m.sequence)));
        assert_eq!(got.len(), 40 - 4);
        let at = |seq: u64| got.iter().find(|m| m.sequence == seq).unwrap().device_time_ns;
        assert_eq!(at(18), 850_000_000);
        assert_eq!(at(19), 900_000_000 + 300_000_000, "the clock stepped at 0.9 s");
    }

    #[test]
    fn a_tilt_drop_out_range_and_late_first_sample_are_in_its_samples() {
        let s = scene(&format!(
            "{STILL}[inclinometer]\nrate_hz = 10\nlatency_ms = 20\n[faults.inclinometer]\nfirst_sample_late_ms = 300\n[[faults.inclinometer.stall]]\nat_s = 0.5\nduration_s = 0.2\n[[faults.inclinometer.out_of_range]]\nat_s = 0.8\nduration_s = 0.1\n"
        ));
        let mut src = SimTiltSource::new(s, 0, 0);
        let mut got = Vec::new();
        // The first sample (0 s) is due at 20 ms but arrives 300 ms later; the second on time.
        src.poll(120_000_000, &mut |m| got.push(m));
        assert!(got.is_empty(), "the first sample holds the queue: {got:?}");
        src.poll(320_000_000, &mut |m| got.push(m));
        assert_eq!(
            got.iter().map(|m| m.sequence).collect::<Vec<_>>(),
            vec![1, 2, 3, 4]
        );
        src.poll(1_020_000_000, &mut |m| got.push(m));
        let seqs: Vec<u64> = got.iter().map(|m| m.sequence).collect();
        assert_eq!(seqs, vec![1, 2, 3, 4, 5, 8, 9, 10, 11]);
        let oor: Vec<u64> = got
            .iter()
            .filter(|m| m.flags & tilt_flags::OUT_OF_RANGE != 0)
            .map(|m| m.sequence)
            .collect();
        assert_eq!(oor, vec![9]);
        assert!(got[6].theta_rad > 15f64.to_radians());
    }

    #[test]
    fn a_camera_s_dropped_frames_never_come_and_occluded_ones_show_no_spot() {
        let s = scene(&format!(
            "{STILL}[[faults.camera.frame_drop]]\nat_s = 0.02\nduration_s = 0.02\n[[faults.camera.occlusion]]\nat_s = 0.05\nduration_s = 0.01\n"
        ));
        let seen = frames(s, 4, |header, truth, _| {
            (header.sequence, truth.spot_u_px.is_nan())
        });
        // 100 fps: frames at 20 and 30 ms dropped, the one at 50 ms occluded.
        assert_eq!(seen, vec![(1, false), (2, false), (5, false), (6, true)]);
    }

    #[test]
    fn stray_light_shines_within_its_interval_beside_the_spot() {
        let s = scene(&format!(
            "{STILL}[[faults.camera.stray_light]]\nat_s = 0.01\nduration_s = 0.01\nu_px = 30.0\nv_px = -20.0\nsigma_px = 1.5\npeak_dn = 180.0\nfollows_spot = true\n"
        ));
        let ghost = frames(s, 3, |_, truth, pixels| {
            let (u, v) = (
                (truth.spot_u_px + 30.0).round() as usize,
                (truth.spot_v_px - 20.0).round() as usize,
            );
            pixels[v * 1280 + u] > 120
        });
        assert_eq!(ghost, vec![false, true, false], "only the frame at 10 ms");
    }
}
