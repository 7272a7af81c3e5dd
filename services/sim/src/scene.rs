//! The scene file (TOML): what is simulated, at which rates, with which noise.

use crate::trajectory::{Oscillation, Trajectory, TruthState, truth_at};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tspose_model::Calibration;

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

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSim {
    pub fps: f64,
    pub exposure_us: f64,
    /// From the end of the exposure to the frame being complete in host memory.
    pub readout_latency_ms: f64,
    /// Gaussian spot: standard deviation and peak above background.
    pub spot_sigma_px: f64,
    pub spot_peak_dn: f64,
    pub background_dn: f64,
    pub read_noise_dn: f64,
    /// Shot noise: variance (DN²) per DN of signal (the conversion gain, DN per electron).
    pub gain_dn_per_e: f64,
    pub stray_light: Vec<StrayLight>,
}

impl Default for CameraSim {
    fn default() -> Self {
        Self {
            fps: 100.0,
            exposure_us: 2000.0,
            readout_latency_ms: 1.0,
            spot_sigma_px: 1.5,
            spot_peak_dn: 120.0,
            background_dn: 12.0,
            read_noise_dn: 3.0,
            gain_dn_per_e: 0.5,
            stray_light: Vec::new(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InclinometerSim {
    pub rate_hz: f64,
    pub sigma_deg: f64,
    pub range_deg: f64,
    /// From the measurement instant to the sample reaching the host.
    pub latency_ms: f64,
}

impl Default for InclinometerSim {
    fn default() -> Self {
        Self {
            rate_hz: 100.0,
            sigma_deg: 0.005,
            range_deg: 15.0,
            latency_ms: 5.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StationSim {
    pub rate_hz: f64,
    /// Standard deviation of each angle (Hz and V).
    pub angle_sigma_arcsec: f64,
    /// Distance σ = `distance_sigma_mm` + `distance_ppm`·d.
    pub distance_sigma_mm: f64,
    pub distance_ppm: f64,
    /// From the measurement instant to the observation reaching the host.
    pub latency_ms: f64,
}

impl Default for StationSim {
    fn default() -> Self {
        Self {
            rate_hz: 20.0,
            angle_sigma_arcsec: 1.0,
            distance_sigma_mm: 1.0,
            distance_ppm: 1.5,
            latency_ms: 30.0,
        }
    }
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
    /// Directory that relative paths are resolved against (not in the file).
    #[serde(skip)]
    pub base_dir: PathBuf,
}

fn default_seed() -> u64 {
    1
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
        let positive = [
            ("camera.fps", self.camera.fps),
            ("camera.spot_sigma_px", self.camera.spot_sigma_px),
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
            ("inclinometer.sigma_deg", self.inclinometer.sigma_deg),
            ("inclinometer.latency_ms", self.inclinometer.latency_ms),
            ("station.angle_sigma_arcsec", self.station.angle_sigma_arcsec),
            ("station.distance_sigma_mm", self.station.distance_sigma_mm),
            ("station.distance_ppm", self.station.distance_ppm),
            ("station.latency_ms", self.station.latency_ms),
        ];
        for (key, v) in non_negative {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(format!("`{key}` must be a non-negative number"));
            }
        }
        Ok(())
    }

    /// The true calibration of the simulated sensor.
    pub fn true_calibration(&self) -> Result<Calibration, SceneError> {
        self.calibration.load(&self.base_dir)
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
    }
}
