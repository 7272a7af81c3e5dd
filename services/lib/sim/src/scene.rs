//! The scene file (TOML): what is simulated, at which rates, with which noise.

use crate::trajectory::{Oscillation, Trajectory, TruthState, truth_at};
use rand_distr::Distribution;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tspose_model::{Calibration, CameraMount};

#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("scene {origin}: {message}")]
    Invalid { origin: String, message: String },
    #[error(transparent)]
    Calibration(#[from] tspose_model::CalibrationError),
}

/// Which calibration the simulated sensor is rendered with: `"paper"` (table 2/3 means),
/// `"ideal"`, or a path to a calibration TOML (relative to the scene's directory).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum CalibrationSource {
    Named(String),
}

impl Default for CalibrationSource {
    fn default() -> Self {
        Self::Named("paper".into())
    }
}

impl CalibrationSource {
    pub fn load(&self, base_dir: &Path) -> Result<Calibration, SceneError> {
        let Self::Named(name) = self;
        Ok(match name.as_str() {
            "paper" => Calibration::paper(),
            "ideal" => Calibration::ideal(),
            path => Calibration::load(&base_dir.join(path))?,
        })
    }
}

/// A bright blob of stray light (a reflection, a lamp) drawn into every frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StrayLight {
    pub u_px: f64,
    pub v_px: f64,
    pub sigma_px: f64,
    pub peak_dn: f64,
}

/// A device's own clock: `device = offset + (1 + drift)·(scene time)`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeviceClockSim {
    pub offset_s: f64,
    pub drift_ppm: f64,
}

impl DeviceClockSim {
    /// The device's clock reading (ns) at scene time `t_s`.
    pub fn device_ns(&self, t_s: f64) -> u64 {
        ((self.offset_s + t_s * (1.0 + self.drift_ppm * 1e-6)) * 1e9)
            .max(0.0)
            .round() as u64
    }
}

/// The link from the device to the host: serial time of the message plus jitter.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TransportSim {
    /// Message length; with `baud` > 0 it takes `bytes·10/baud` on the wire.
    pub bytes: u32,
    pub baud: f64,
    /// Uniform extra delay 0…jitter.
    pub jitter_ms: f64,
}

impl TransportSim {
    /// The fixed part of the delay, s.
    pub fn wire_s(&self) -> f64 {
        if self.baud > 0.0 {
            f64::from(self.bytes) * 10.0 / self.baud
        } else {
            0.0
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSim {
    pub fps: f64,
    pub exposure_us: f64,
    /// From the end of the exposure to the frame being complete in host memory.
    pub readout_latency_ms: f64,
    /// Gaussian spot: standard deviation and peak above background.
    pub spot_psf_sigma_px: f64,
    pub spot_peak_dn: f64,
    pub background_dn: f64,
    pub read_noise_dn: f64,
    /// Shot noise: variance (DN²) per DN of signal (the conversion gain, DN per electron).
    pub gain_dn_per_e: f64,
    pub stray_light: Vec<StrayLight>,
    /// The camera's timestamp counter (stamps the exposure start).
    pub clock: DeviceClockSim,
    pub transport: TransportSim,
    /// A region of interest `[offset_x, offset_y, width, height]` (px) read out instead of the
    /// whole sensor.
    pub roi_px: Option<[u32; 4]>,
}

impl Default for CameraSim {
    fn default() -> Self {
        Self {
            fps: 100.0,
            exposure_us: 2000.0,
            readout_latency_ms: 1.0,
            spot_psf_sigma_px: 1.5,
            spot_peak_dn: 120.0,
            background_dn: 12.0,
            read_noise_dn: 3.0,
            gain_dn_per_e: 0.5,
            stray_light: Vec::new(),
            clock: DeviceClockSim::default(),
            transport: TransportSim::default(),
            roi_px: None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InclinometerSim {
    pub rate_hz: f64,
    pub tilt_sigma_deg: f64,
    pub range_deg: f64,
    /// From the measurement instant to the sample being sent.
    pub latency_ms: f64,
    /// The sensor's low-pass filter: a reading shows the tilt of this long ago.
    pub filter_delay_ms: f64,
    /// First-order low-pass of the sensed specific force (−3 dB), Hz; 0: none.
    pub bandwidth_hz: f64,
    /// The inclinometer's offset from the prism, in frame S.
    pub lever_arm_m: [f64; 3],
    pub clock: DeviceClockSim,
    pub transport: TransportSim,
}

impl Default for InclinometerSim {
    fn default() -> Self {
        Self {
            rate_hz: 100.0,
            tilt_sigma_deg: 0.005,
            range_deg: 15.0,
            latency_ms: 5.0,
            filter_delay_ms: 0.0,
            bandwidth_hz: 0.0,
            lever_arm_m: [0.0; 3],
            clock: DeviceClockSim::default(),
            transport: TransportSim::default(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StationSim {
    pub rate_hz: f64,
    /// Standard deviation of each angle (Hz and V).
    pub station_angle_arcsec: f64,
    /// Distance σ = `distance_mm` + `distance_ppm`·d.
    pub distance_mm: f64,
    pub distance_ppm: f64,
    /// From the measurement instant to the observation being sent (the instrument's own
    /// measurement latency).
    pub latency_ms: f64,
    pub clock: DeviceClockSim,
    pub transport: TransportSim,
}

impl Default for StationSim {
    fn default() -> Self {
        Self {
            rate_hz: 20.0,
            station_angle_arcsec: 1.0,
            distance_mm: 1.0,
            distance_ppm: 1.5,
            latency_ms: 30.0,
            clock: DeviceClockSim::default(),
            transport: TransportSim::default(),
        }
    }
}

/// `[scene.calibration_error]`: how the true calibration the scene is rendered with differs
/// from its `calibration` (the fusion keeps its own file). Each angle is the fixed part plus a
/// per-seed Gaussian draw of the given σ.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationErrorSim {
    /// Added to the mount's (θx, θy, θz).
    pub camera_to_sensor_deg: [f64; 3],
    /// Added to every inclinometer reading (η, θ).
    pub inclinometer_zero_deg: [f64; 2],
    pub camera_to_sensor_sigma_deg: f64,
    pub inclinometer_zero_sigma_deg: f64,
}

/// The calibration error of one scene (seed): fixed part plus its random draw.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CalibrationOffsets {
    pub camera_to_sensor_deg: [f64; 3],
    pub inclinometer_zero_deg: [f64; 2],
}

/// A fault's interval: from scene time `at_s`, for `duration_s`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultInterval {
    pub at_s: f64,
    pub duration_s: f64,
}

impl FaultInterval {
    pub fn contains(&self, t_s: f64) -> bool {
        t_s >= self.at_s && t_s < self.at_s + self.duration_s
    }
}

/// A step of a device clock at scene time `at_s` by `step_s` (later readings jump by it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClockStep {
    pub at_s: f64,
    pub step_s: f64,
}

/// Faults a device emulator injects into its replies (or output frames). `*_every = N`: the
/// N-th, 2N-th … reply (0: never); at most one fault per reply, never two replies in a row.
/// Each injected fault is counted by the emulator so that tests compare it with the errors
/// the driver reports.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeviceFaults {
    /// Random bytes (no line end, no frame start) written before the reply.
    pub garbage_every: u32,
    /// The reply's checksum altered (GeoCOM: only when the request carried a CRC).
    pub bad_checksum_every: u32,
    /// The reply cut short (GeoCOM: still terminated, at least its last field missing).
    pub truncated_every: u32,
    /// The reply sent `late_reply_ms` late: longer than the driver's timeout (it times out and
    /// must drop the late reply by its transaction id), shorter than twice it (or the next
    /// request times out too).
    pub late_reply_every: u32,
    pub late_reply_ms: f64,
    /// No reply at all.
    pub timeout_every: u32,
    /// Lock losses (total station only): its samples say so and carry no measurement.
    pub lock_loss: Vec<FaultInterval>,
    /// Intervals without a sample at all (a stalled link, a sensor drop-out).
    pub stall: Vec<FaultInterval>,
    /// Intervals of line noise (GeoCOM emulator): every reply within them comes after junk
    /// lines, with some of its characters replaced.
    pub garbage_burst: Vec<FaultInterval>,
    /// Intervals whose readings lie beyond the sensor's range (inclinometer only).
    pub out_of_range: Vec<FaultInterval>,
    /// Steps of the device's clock.
    pub clock_step: Vec<ClockStep>,
    /// The first sample after start arrives this much later than its link delay (ms).
    pub first_sample_late_ms: f64,
}

impl DeviceFaults {
    /// The device clock's offset from its steps up to scene time `t_s` (s).
    pub fn clock_step_s(&self, t_s: f64) -> f64 {
        self.clock_step
            .iter()
            .filter(|c| t_s >= c.at_s)
            .map(|c| c.step_s)
            .sum()
    }
}

/// Faults of the simulated camera.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraFaults {
    /// Intervals without frames (a burst of dropped frames).
    pub frame_drop: Vec<FaultInterval>,
    /// Intervals whose frames show no spot (the beam blocked).
    pub occlusion: Vec<FaultInterval>,
    /// Blobs of stray light within an interval (a second spot: a reflection, a lamp).
    pub stray_light: Vec<StrayLightFault>,
}

/// A blob of stray light from scene time `at_s` for `duration_s`, at pixel (`u_px`, `v_px`)
/// or, `follows_spot`, that far from the spot (a lens ghost moves with it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StrayLightFault {
    pub at_s: f64,
    pub duration_s: f64,
    pub u_px: f64,
    pub v_px: f64,
    pub sigma_px: f64,
    pub peak_dn: f64,
    #[serde(default)]
    pub follows_spot: bool,
}

impl StrayLightFault {
    pub fn interval(&self) -> FaultInterval {
        FaultInterval {
            at_s: self.at_s,
            duration_s: self.duration_s,
        }
    }

    /// The blob in a frame whose spot is at `spot` (pixels; `None`: not on the sensor).
    pub fn blob(&self, spot: Option<(f64, f64)>) -> Option<StrayLight> {
        let (u_px, v_px) = match (self.follows_spot, spot) {
            (false, _) => (self.u_px, self.v_px),
            (true, Some((u, v))) => (u + self.u_px, v + self.v_px),
            (true, None) => return None,
        };
        Some(StrayLight {
            u_px,
            v_px,
            sigma_px: self.sigma_px,
            peak_dn: self.peak_dn,
        })
    }
}

/// The `[faults]` section: per device, for the simulated sources and the emulators alike.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Faults {
    pub station: DeviceFaults,
    pub inclinometer: DeviceFaults,
    pub camera: CameraFaults,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// The true calibration the sensor is rendered with.
    #[serde(default)]
    pub calibration: CalibrationSource,
    pub trajectory: Trajectory,
    #[serde(default)]
    pub oscillation: Oscillation,
    #[serde(default)]
    pub camera: CameraSim,
    #[serde(default)]
    pub inclinometer: InclinometerSim,
    #[serde(default)]
    pub station: StationSim,
    #[serde(default)]
    pub calibration_error: CalibrationErrorSim,
    /// Faults of the devices (simulated sources and emulators).
    #[serde(default)]
    pub faults: Faults,
    /// Directory that relative paths are resolved against (not in the file).
    #[serde(skip)]
    pub base_dir: PathBuf,
}

fn default_seed() -> u64 {
    1
}

fn check_intervals(key: &str, intervals: &[FaultInterval]) -> Result<(), String> {
    if intervals
        .iter()
        .any(|l| !(l.at_s.is_finite() && l.duration_s > 0.0 && l.duration_s.is_finite()))
    {
        return Err(format!("`{key}` needs finite `at_s` and positive `duration_s`"));
    }
    Ok(())
}

impl Scene {
    pub fn from_toml_str(text: &str, origin: &str, base_dir: &Path) -> Result<Self, SceneError> {
        let invalid = |message: String| SceneError::Invalid {
            origin: origin.to_string(),
            message,
        };
        let mut scene: Scene = toml::from_str(text).map_err(|e| invalid(e.to_string()))?;
        scene.base_dir = base_dir.to_path_buf();
        scene.validate().map_err(invalid)?;
        Ok(scene)
    }

    /// A scene file whose relative paths (its calibration) are resolved against `base_dir`
    /// (the launch file's directory, for a scene the launcher wrote to its run directory).
    pub fn load_relative_to(path: &Path, base_dir: &Path) -> Result<Self, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|e| SceneError::Invalid {
            origin: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_toml_str(&text, &path.display().to_string(), base_dir)
    }

    pub fn load(path: &Path) -> Result<Self, SceneError> {
        let text = std::fs::read_to_string(path).map_err(|e| SceneError::Invalid {
            origin: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_toml_str(
            &text,
            &path.display().to_string(),
            path.parent().unwrap_or(Path::new(".")),
        )
    }

    fn validate(&self) -> Result<(), String> {
        self.trajectory
            .validate()
            .map_err(|e| format!("trajectory: {e}"))?;
        if let Some([_, _, w, h]) = self.camera.roi_px
            && (w == 0 || h == 0)
        {
            return Err("`camera.roi_px`: width and height must be positive".into());
        }
        let positive = [
            ("camera.fps", self.camera.fps),
            ("camera.spot_psf_sigma_px", self.camera.spot_psf_sigma_px),
            ("inclinometer.rate_hz", self.inclinometer.rate_hz),
            ("inclinometer.range_deg", self.inclinometer.range_deg),
            ("station.rate_hz", self.station.rate_hz),
        ];
        for (key, v) in positive {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("`{key}` must be a positive number"));
            }
        }
        let non_negative = [
            ("camera.exposure_us", self.camera.exposure_us),
            ("camera.readout_latency_ms", self.camera.readout_latency_ms),
            ("camera.spot_peak_dn", self.camera.spot_peak_dn),
            ("camera.background_dn", self.camera.background_dn),
            ("camera.read_noise_dn", self.camera.read_noise_dn),
            ("camera.gain_dn_per_e", self.camera.gain_dn_per_e),
            ("inclinometer.tilt_sigma_deg", self.inclinometer.tilt_sigma_deg),
            ("inclinometer.latency_ms", self.inclinometer.latency_ms),
            ("station.station_angle_arcsec", self.station.station_angle_arcsec),
            ("station.distance_mm", self.station.distance_mm),
            ("station.distance_ppm", self.station.distance_ppm),
            ("station.latency_ms", self.station.latency_ms),
            ("inclinometer.filter_delay_ms", self.inclinometer.filter_delay_ms),
            ("inclinometer.bandwidth_hz", self.inclinometer.bandwidth_hz),
            (
                "calibration_error.camera_to_sensor_sigma_deg",
                self.calibration_error.camera_to_sensor_sigma_deg,
            ),
            (
                "calibration_error.inclinometer_zero_sigma_deg",
                self.calibration_error.inclinometer_zero_sigma_deg,
            ),
            ("camera.transport.jitter_ms", self.camera.transport.jitter_ms),
            (
                "inclinometer.transport.jitter_ms",
                self.inclinometer.transport.jitter_ms,
            ),
            ("station.transport.jitter_ms", self.station.transport.jitter_ms),
            ("camera.transport.baud", self.camera.transport.baud),
            ("inclinometer.transport.baud", self.inclinometer.transport.baud),
            ("station.transport.baud", self.station.transport.baud),
        ];
        for (key, v) in non_negative {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(format!("`{key}` must be a non-negative number"));
            }
        }
        let finite = [
            ("inclinometer.lever_arm_m", &self.inclinometer.lever_arm_m[..]),
            (
                "calibration_error.camera_to_sensor_deg",
                &self.calibration_error.camera_to_sensor_deg[..],
            ),
            (
                "calibration_error.inclinometer_zero_deg",
                &self.calibration_error.inclinometer_zero_deg[..],
            ),
        ];
        for (key, v) in finite {
            if !v.iter().all(|x| x.is_finite()) {
                return Err(format!("`{key}` must be finite"));
            }
        }
        for (device, f) in [
            ("station", &self.faults.station),
            ("inclinometer", &self.faults.inclinometer),
        ] {
            if !(f.late_reply_ms >= 0.0 && f.late_reply_ms.is_finite()) {
                return Err(format!(
                    "`faults.{device}.late_reply_ms` must be a non-negative number"
                ));
            }
            if !(f.first_sample_late_ms >= 0.0 && f.first_sample_late_ms.is_finite()) {
                return Err(format!(
                    "`faults.{device}.first_sample_late_ms` must be a non-negative number"
                ));
            }
            if f.clock_step
                .iter()
                .any(|c| !(c.at_s.is_finite() && c.step_s.is_finite()))
            {
                return Err(format!(
                    "`faults.{device}.clock_step` needs finite `at_s` and `step_s`"
                ));
            }
            for (key, intervals) in [
                ("lock_loss", &f.lock_loss),
                ("stall", &f.stall),
                ("out_of_range", &f.out_of_range),
                ("garbage_burst", &f.garbage_burst),
            ] {
                check_intervals(&format!("faults.{device}.{key}"), intervals)?;
            }
        }
        if !self.faults.inclinometer.garbage_burst.is_empty() {
            return Err(
                "`faults.inclinometer.garbage_burst`: only the GeoCOM emulator injects line noise".into(),
            );
        }
        check_intervals("faults.camera.frame_drop", &self.faults.camera.frame_drop)?;
        check_intervals("faults.camera.occlusion", &self.faults.camera.occlusion)?;
        let stray: Vec<FaultInterval> = self
            .faults
            .camera
            .stray_light
            .iter()
            .map(|f| f.interval())
            .collect();
        check_intervals("faults.camera.stray_light", &stray)?;
        if self.faults.camera.stray_light.iter().any(|f| {
            ![f.u_px, f.v_px].iter().all(|v| v.is_finite()) || !(f.sigma_px > 0.0) || !(f.peak_dn > 0.0)
        }) {
            return Err(
                "`faults.camera.stray_light` needs finite `u_px`, `v_px` and positive `sigma_px`, `peak_dn`"
                    .into(),
            );
        }
        Ok(())
    }

    /// The true calibration of the simulated sensor: `calibration` with the mount error of
    /// [`Scene::calibration_offsets`].
    pub fn true_calibration(&self) -> Result<Calibration, SceneError> {
        let nominal = self.calibration.load(&self.base_dir)?;
        let [dx, dy, dz] = self.calibration_offsets().camera_to_sensor_deg;
        if [dx, dy, dz] == [0.0; 3] {
            return Ok(nominal);
        }
        let m = nominal.mount();
        let mount = CameraMount {
            theta_x_deg: m.theta_x_deg + dx,
            theta_y_deg: m.theta_y_deg + dy,
            theta_z_deg: m.theta_z_deg + dz,
        };
        Ok(nominal.with_mount(mount)?)
    }

    /// The calibration error of this scene: the fixed part plus the seed's draw (its own random
    /// stream: the mount angles from sample 0, the zero offsets from sample 1).
    pub fn calibration_offsets(&self) -> CalibrationOffsets {
        let e = &self.calibration_error;
        let draw = |k: u64, sigma_deg: f64, fixed: &[f64]| -> Vec<f64> {
            let mut rng = crate::sensors::sample_rng(self.seed, crate::sensors::STREAM_CALIBRATION, k);
            fixed
                .iter()
                .map(|&f| {
                    if sigma_deg > 0.0 {
                        let z: f64 = rand_distr::StandardNormal.sample(&mut rng);
                        f + sigma_deg * z
                    } else {
                        f
                    }
                })
                .collect()
        };
        let m = draw(0, e.camera_to_sensor_sigma_deg, &e.camera_to_sensor_deg);
        let z = draw(1, e.inclinometer_zero_sigma_deg, &e.inclinometer_zero_deg);
        CalibrationOffsets {
            camera_to_sensor_deg: [m[0], m[1], m[2]],
            inclinometer_zero_deg: [z[0], z[1]],
        }
    }

    /// Ground truth at scene time `t_s` (seconds since the run's epoch).
    pub fn truth(&self, t_s: f64) -> TruthState {
        truth_at(&self.trajectory, &self.oscillation, t_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_a_minimal_scene() {
        let s = Scene::from_toml_str(
            "[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n",
            "t",
            Path::new("."),
        )
        .unwrap();
        assert_eq!(s.camera.fps, 100.0);
        assert_eq!(s.true_calibration().unwrap(), Calibration::paper());
    }

    #[test]
    fn faults_parse_and_default_to_none() {
        let s = Scene::from_toml_str(
            "[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n[faults.station]\ngarbage_every = 7\n[[faults.station.lock_loss]]\nat_s = 2.0\nduration_s = 0.5\n",
            "t",
            Path::new("."),
        )
        .unwrap();
        assert_eq!(s.faults.station.garbage_every, 7);
        assert_eq!(s.faults.station.lock_loss.len(), 1);
        assert_eq!(s.faults.inclinometer, DeviceFaults::default());
        let e = Scene::from_toml_str(
            "[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n[[faults.station.lock_loss]]\nat_s = 2.0\nduration_s = 0.0\n",
            "t",
            Path::new("."),
        )
        .unwrap_err();
        assert!(e.to_string().contains("lock_loss"), "{e}");
        for (faults, key) in [
            (
                "[[faults.inclinometer.stall]]\nat_s = 1.0\nduration_s = -1.0\n",
                "faults.inclinometer.stall",
            ),
            (
                "[[faults.camera.occlusion]]\nat_s = nan\nduration_s = 1.0\n",
                "faults.camera.occlusion",
            ),
            (
                "[[faults.station.clock_step]]\nat_s = 1.0\nstep_s = inf\n",
                "faults.station.clock_step",
            ),
            (
                "[faults.station]\nfirst_sample_late_ms = -5.0\n",
                "faults.station.first_sample_late_ms",
            ),
        ] {
            let e = Scene::from_toml_str(
                &format!("[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n{faults}"),
                "t",
                Path::new("."),
            )
            .unwrap_err();
            assert!(e.to_string().contains(key), "{key}: {e}");
        }
    }

    #[test]
    fn errors_name_the_problem() {
        let e = Scene::from_toml_str("[trajectory]\nkind = \"spiral\"\n", "t", Path::new(".")).unwrap_err();
        assert!(e.to_string().contains("spiral"), "{e}");
        let e = Scene::from_toml_str(
            "[trajectory]\nkind = \"static\"\nposition_m = [1.0, 0.0, 0.0]\n[camera]\nfps = 0\n",
            "t",
            Path::new("."),
        )
        .unwrap_err();
        assert!(e.to_string().contains("camera.fps"), "{e}");
        let e = Scene::from_toml_str(
            "[trajectory]\nkind = \"static\"\nposition_m = [1.0, 0.0, 0.0]\n[camera]\nfsp = 10\n",
            "t",
            Path::new("."),
        )
        .unwrap_err();
        assert!(e.to_string().contains("fsp"), "{e}");
        let base = "[trajectory]\nkind = \"static\"\nposition_m = [1.0, 0.0, 0.0]\n";
        for (text, key) in [
            (
                "[inclinometer]\nbandwidth_hz = -1.0\n",
                "inclinometer.bandwidth_hz",
            ),
            (
                "[calibration_error]\ninclinometer_zero_sigma_deg = -0.1\n",
                "inclinometer_zero_sigma_deg",
            ),
            (
                "[calibration_error]\ncamera_to_sensor_deg = [0.0, 1.0]\n",
                "camera_to_sensor_deg",
            ),
            ("[calibration_error]\nzero_deg = [0.0, 1.0]\n", "zero_deg"),
            (
                "[[faults.station.garbage_burst]]\nat_s = 1.0\nduration_s = -1.0\n",
                "faults.station.garbage_burst",
            ),
            (
                "[[faults.inclinometer.garbage_burst]]\nat_s = 1.0\nduration_s = 1.0\n",
                "faults.inclinometer.garbage_burst",
            ),
        ] {
            let e = Scene::from_toml_str(&format!("{base}{text}"), "t", Path::new(".")).unwrap_err();
            assert!(e.to_string().contains(key), "{key}: {e}");
        }
        let s = Scene::from_toml_str(
            &format!("{base}[inclinometer]\nlever_arm_m = [0.0, 0.0, -0.05]\nbandwidth_hz = 20.0\n[calibration_error]\ncamera_to_sensor_sigma_deg = 0.02\n"),
            "t",
            Path::new("."),
        )
        .unwrap();
        assert_eq!(s.inclinometer.lever_arm_m, [0.0, 0.0, -0.05]);
        assert_eq!(s.calibration_error.camera_to_sensor_sigma_deg, 0.02);
    }
}
