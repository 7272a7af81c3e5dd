//! The calibration file: camera intrinsics (level I), camera-to-sensor mount (level II),
//! inclinometer range, and the optional reference point written by level II.

use crate::camera::CameraIntrinsics;
use crate::rotation::rotation_from_rpy;
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// `R_SC = Rz(θz)·Ry(θy)·Rx(θx)` (eq 5 order), angles in degrees as in the file.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraMount {
    pub theta_x_deg: f64,
    pub theta_y_deg: f64,
    pub theta_z_deg: f64,
}

impl CameraMount {
    /// The nominal mount (table 3, ideal): Z_C = +X_S, X_C = −Y_S, Y_C = −Z_S.
    pub fn ideal() -> Self {
        Self {
            theta_x_deg: -90.0,
            theta_y_deg: 0.0,
            theta_z_deg: -90.0,
        }
    }

    /// The paper's mean calibrated mount (table 3).
    pub fn paper() -> Self {
        Self {
            theta_x_deg: -89.7123,
            theta_y_deg: 0.0993,
            theta_z_deg: -90.3917,
        }
    }

    pub fn rotation(&self) -> Matrix3<f64> {
        rotation_from_rpy(
            self.theta_x_deg.to_radians(),
            self.theta_y_deg.to_radians(),
            self.theta_z_deg.to_radians(),
        )
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InclinometerConfig {
    pub range_deg: f64,
    /// The inclinometer's offset from the prism in frame S: rotations add `α × r + ω × (ω × r)`
    /// to the specific force it senses.
    #[serde(default, skip_serializing_if = "is_zero3")]
    pub lever_arm_m: [f64; 3],
}

fn is_zero3(v: &[f64; 3]) -> bool {
    v.iter().all(|x| *x == 0.0)
}

impl Default for InclinometerConfig {
    fn default() -> Self {
        Self {
            range_deg: 15.0,
            lever_arm_m: [0.0; 3],
        }
    }
}

impl InclinometerConfig {
    pub fn lever_arm(&self) -> Vector3<f64> {
        Vector3::new(self.lever_arm_m[0], self.lever_arm_m[1], self.lever_arm_m[2])
    }

    /// The frequency of rotation about X_S (roll) that the θ reading cannot see: mounted
    /// `r_z` below the prism it reads `γ·(1 + r_z·ω²/g)`, a pendulum of length −r_z, zero at
    /// `ω = √(g/−r_z)`; no motion the camera or the station sees tells roll there. `None` at
    /// or above the prism (the reading is never blind, it grows with ω²).
    pub fn roll_blind_frequency_hz(&self) -> Option<f64> {
        let below_m = -self.lever_arm_m[2];
        (below_m > 0.0).then(|| (crate::GRAVITY_M_S2 / below_m).sqrt() / std::f64::consts::TAU)
    }
}

/// ˢp_r: the reference prism in frame S (level-II calibration).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferencePoint {
    pub x_m: f64,
    pub y_m: f64,
    pub z_m: f64,
}

impl ReferencePoint {
    pub fn vector(&self) -> Vector3<f64> {
        Vector3::new(self.x_m, self.y_m, self.z_m)
    }
    pub fn from_vector(v: &Vector3<f64>) -> Self {
        Self {
            x_m: v.x,
            y_m: v.y,
            z_m: v.z,
        }
    }
}

/// `[noise]`: the instrument noise (σ) the calibration found (level II's variance component
/// estimation), with the fusion's key names; each key optional.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseSection {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub station_angle_arcsec: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distance_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distance_ppm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tilt_sigma_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spot_sigma_px: Option<f64>,
}

/// `[uncertainty]`: σ of the fitted parameters (level II): the mount angles, the reference
/// point and the inclinometer's zero offsets (η, θ); each key optional.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UncertaintySection {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub theta_x_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub theta_y_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub theta_z_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_x_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_y_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_z_m: Option<f64>,
    /// σ of the inclinometer's zero offsets (η, θ).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inclinometer_zero_eta_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inclinometer_zero_theta_deg: Option<f64>,
}

impl UncertaintySection {
    /// σ of the mount angles (θx, θy, θz), rad; unset keys 0.
    pub fn mount_sigma_rad(&self) -> [f64; 3] {
        [self.theta_x_deg, self.theta_y_deg, self.theta_z_deg].map(|s| s.unwrap_or(0.0).to_radians())
    }
    /// σ of the inclinometer's zero offsets (η, θ), rad; unset keys 0.
    pub fn inclinometer_zero_sigma_rad(&self) -> [f64; 2] {
        [self.inclinometer_zero_eta_deg, self.inclinometer_zero_theta_deg]
            .map(|s| s.unwrap_or(0.0).to_radians())
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CalibrationFile {
    camera: CameraIntrinsics,
    camera_to_sensor: CameraMount,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    inclinometer: Option<InclinometerConfig>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    reference_point: Option<ReferencePoint>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    noise: Option<NoiseSection>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    uncertainty: Option<UncertaintySection>,
}

#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error("cannot read calibration {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("calibration {origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("calibration {origin}: `{key}` {problem}")]
    Invalid {
        origin: String,
        key: &'static str,
        problem: String,
    },
}

/// A validated calibration with its mount rotation precomputed.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    camera: CameraIntrinsics,
    mount: CameraMount,
    inclinometer: InclinometerConfig,
    reference_point: Option<ReferencePoint>,
    noise: Option<NoiseSection>,
    uncertainty: Option<UncertaintySection>,
    r_sc: Matrix3<f64>,
    range_rad: f64,
}

impl Calibration {
    /// Builds a calibration, checking every value as a file would be checked.
    pub fn new(
        camera: CameraIntrinsics,
        mount: CameraMount,
        inclinometer: InclinometerConfig,
        reference_point: Option<ReferencePoint>,
    ) -> Result<Self, CalibrationError> {
        let file = CalibrationFile {
            camera,
            camera_to_sensor: mount,
            inclinometer: Some(inclinometer),
            reference_point,
            noise: None,
            uncertainty: None,
        };
        validate(&file, "(in memory)")?;
        Ok(Self::from_valid(file))
    }

    fn file(&self) -> CalibrationFile {
        CalibrationFile {
            camera: self.camera,
            camera_to_sensor: self.mount,
            inclinometer: Some(self.inclinometer),
            reference_point: self.reference_point,
            noise: self.noise,
            uncertainty: self.uncertainty,
        }
    }

    /// This calibration with one part changed, checked as a file would be.
    fn rebuild(&self, change: impl FnOnce(&mut CalibrationFile)) -> Result<Self, CalibrationError> {
        let mut file = self.file();
        change(&mut file);
        validate(&file, "(in memory)")?;
        Ok(Self::from_valid(file))
    }

    fn from_valid(file: CalibrationFile) -> Self {
        let inclinometer = file.inclinometer.unwrap_or_default();
        Self {
            camera: file.camera,
            mount: file.camera_to_sensor,
            r_sc: file.camera_to_sensor.rotation(),
            range_rad: inclinometer.range_deg.to_radians(),
            inclinometer,
            reference_point: file.reference_point,
            noise: file.noise,
            uncertainty: file.uncertainty,
        }
    }

    /// Table 2 ideal column and table 3 ideal mount.
    pub fn ideal() -> Self {
        Self::from_valid(CalibrationFile {
            camera: CameraIntrinsics::ideal(),
            camera_to_sensor: CameraMount::ideal(),
            inclinometer: None,
            reference_point: None,
            noise: None,
            uncertainty: None,
        })
    }

    /// The paper's mean calibrated values (tables 2 and 3).
    pub fn paper() -> Self {
        Self::from_valid(CalibrationFile {
            camera: CameraIntrinsics::paper(),
            camera_to_sensor: CameraMount::paper(),
            inclinometer: None,
            reference_point: None,
            noise: None,
            uncertainty: None,
        })
    }

    pub fn camera(&self) -> &CameraIntrinsics {
        &self.camera
    }
    pub fn mount(&self) -> &CameraMount {
        &self.mount
    }
    pub fn inclinometer(&self) -> &InclinometerConfig {
        &self.inclinometer
    }
    pub fn reference_point(&self) -> Option<&ReferencePoint> {
        self.reference_point.as_ref()
    }
    /// The `[noise]` the calibration found, if written.
    pub fn noise(&self) -> Option<&NoiseSection> {
        self.noise.as_ref()
    }
    /// The `[uncertainty]` of the fitted parameters, if written.
    pub fn uncertainty(&self) -> Option<&UncertaintySection> {
        self.uncertainty.as_ref()
    }
    /// `R_SC`, camera frame to sensor frame.
    pub fn r_sc(&self) -> &Matrix3<f64> {
        &self.r_sc
    }
    pub fn tilt_range_rad(&self) -> f64 {
        self.range_rad
    }

    pub fn with_camera(&self, camera: CameraIntrinsics) -> Result<Self, CalibrationError> {
        self.rebuild(|f| f.camera = camera)
    }
    pub fn with_inclinometer(&self, inclinometer: InclinometerConfig) -> Result<Self, CalibrationError> {
        self.rebuild(|f| f.inclinometer = Some(inclinometer))
    }
    pub fn with_mount(&self, mount: CameraMount) -> Result<Self, CalibrationError> {
        self.rebuild(|f| f.camera_to_sensor = mount)
    }
    pub fn with_reference_point(&self, p: Option<ReferencePoint>) -> Result<Self, CalibrationError> {
        self.rebuild(|f| f.reference_point = p)
    }
    pub fn with_noise(&self, noise: Option<NoiseSection>) -> Result<Self, CalibrationError> {
        self.rebuild(|f| f.noise = noise)
    }
    pub fn with_uncertainty(&self, u: Option<UncertaintySection>) -> Result<Self, CalibrationError> {
        self.rebuild(|f| f.uncertainty = u)
    }

    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, CalibrationError> {
        let file: CalibrationFile = toml::from_str(text).map_err(|e| CalibrationError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        validate(&file, origin)?;
        Ok(Self::from_valid(file))
    }

    pub fn load(path: &Path) -> Result<Self, CalibrationError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// The file form; `[inclinometer]` is always written, `[reference_point]`, `[noise]` and
    /// `[uncertainty]` when known.
    pub fn to_toml_string(&self) -> String {
        toml::to_string(&self.file()).unwrap_or_else(|e| unreachable!("plain tables serialise: {e}"))
    }
}

// The domains of the calibration's values (issue 34), from what a real camera and mount are.
/// A sensor side: 1..=65535 px. The largest sensors made are ~15k px a side, and a 65535²
/// Mono8 frame still fits the u32 sizes of the frame header.
pub const MAX_SENSOR_SIDE_PX: u32 = 65_535;
/// a_x, a_y = focal length / pixel pitch: from a 1 mm lens on 10 µm pixels (100 px) to a
/// 1 m lens on 1 µm pixels (1e6 px).
pub const MIN_SCALE_FACTOR_PX: f64 = 100.0;
pub const MAX_SCALE_FACTOR_PX: f64 = 1e6;
/// Mount angles: one turn either way reaches every rotation.
pub const MAX_ABS_MOUNT_ANGLE_DEG: f64 = 360.0;
/// Lever arm and reference point: parts of the one rigid target, within 100 m of the prism.
pub const MAX_TARGET_OFFSET_M: f64 = 100.0;

fn validate(file: &CalibrationFile, origin: &str) -> Result<(), CalibrationError> {
    let invalid = |key: &'static str, problem: &str| CalibrationError::Invalid {
        origin: origin.to_string(),
        key,
        problem: problem.to_string(),
    };
    let c = &file.camera;
    for (key, value) in [("camera.width_px", c.width_px), ("camera.height_px", c.height_px)] {
        if !(1..=MAX_SENSOR_SIDE_PX).contains(&value) {
            return Err(invalid(key, &format!("must lie in 1..={MAX_SENSOR_SIDE_PX} px")));
        }
    }
    let m = &file.camera_to_sensor;
    let mount_angles = [
        ("camera_to_sensor.theta_x_deg", m.theta_x_deg),
        ("camera_to_sensor.theta_y_deg", m.theta_y_deg),
        ("camera_to_sensor.theta_z_deg", m.theta_z_deg),
    ];
    let mut finite: Vec<(&'static str, f64)> = vec![
        ("camera.ax_px", c.ax_px),
        ("camera.ay_px", c.ay_px),
        ("camera.u0_px", c.u0_px),
        ("camera.v0_px", c.v0_px),
        ("camera.k1", c.k1),
        ("camera.k2", c.k2),
    ];
    finite.extend(mount_angles);
    let mut offsets: Vec<(&'static str, f64)> = Vec::new();
    if let Some(i) = &file.inclinometer {
        finite.push(("inclinometer.range_deg", i.range_deg));
        for (k, v) in i.lever_arm_m.iter().enumerate() {
            offsets.push((
                [
                    "inclinometer.lever_arm_m[0]",
                    "inclinometer.lever_arm_m[1]",
                    "inclinometer.lever_arm_m[2]",
                ][k],
                *v,
            ));
        }
    }
    // σ: finite and not negative.
    let mut sigmas: Vec<(&'static str, Option<f64>)> = Vec::new();
    if let Some(n) = &file.noise {
        sigmas.extend([
            ("noise.station_angle_arcsec", n.station_angle_arcsec),
            ("noise.distance_mm", n.distance_mm),
            ("noise.distance_ppm", n.distance_ppm),
            ("noise.tilt_sigma_deg", n.tilt_sigma_deg),
            ("noise.spot_sigma_px", n.spot_sigma_px),
        ]);
    }
    if let Some(u) = &file.uncertainty {
        sigmas.extend([
            ("uncertainty.theta_x_deg", u.theta_x_deg),
            ("uncertainty.theta_y_deg", u.theta_y_deg),
            ("uncertainty.theta_z_deg", u.theta_z_deg),
            ("uncertainty.reference_x_m", u.reference_x_m),
            ("uncertainty.reference_y_m", u.reference_y_m),
            ("uncertainty.reference_z_m", u.reference_z_m),
            (
                "uncertainty.inclinometer_zero_eta_deg",
                u.inclinometer_zero_eta_deg,
            ),
            (
                "uncertainty.inclinometer_zero_theta_deg",
                u.inclinometer_zero_theta_deg,
            ),
        ]);
    }
    for (key, sigma) in sigmas {
        if let Some(v) = sigma
            && !(v >= 0.0 && v.is_finite())
        {
            return Err(invalid(key, "must be a finite σ ≥ 0"));
        }
    }
    if let Some(p) = &file.reference_point {
        offsets.extend([
            ("reference_point.x_m", p.x_m),
            ("reference_point.y_m", p.y_m),
            ("reference_point.z_m", p.z_m),
        ]);
    }
    for (key, value) in finite.iter().chain(&offsets) {
        if !value.is_finite() {
            return Err(invalid(key, "must be a finite number"));
        }
    }
    for (key, value) in [("camera.ax_px", c.ax_px), ("camera.ay_px", c.ay_px)] {
        if !(MIN_SCALE_FACTOR_PX..=MAX_SCALE_FACTOR_PX).contains(&value) {
            return Err(invalid(
                key,
                "must lie in [100, 1e6] px (focal length / pixel pitch)",
            ));
        }
    }
    // The principal point lies on the sensor: [−0.5, W − 0.5] × [−0.5, H − 0.5].
    let (w, h) = (f64::from(c.width_px), f64::from(c.height_px));
    for (key, value, side) in [("camera.u0_px", c.u0_px, w), ("camera.v0_px", c.v0_px, h)] {
        if !(-0.5..=side - 0.5).contains(&value) {
            return Err(invalid(key, "must lie on the sensor, in [−0.5, size − 0.5] px"));
        }
    }
    // k1, k2: at the sensor's corner farthest from the principal point each term of
    // `k1 r² + k2 r⁴` moves the image by at most its own distance from the axis; a larger
    // term folds the image through the axis, which no lens does.
    let corner_x = (c.u0_px + 0.5).max(w - 0.5 - c.u0_px) / c.ax_px;
    let corner_y = (c.v0_px + 0.5).max(h - 0.5 - c.v0_px) / c.ay_px;
    let r2 = corner_x * corner_x + corner_y * corner_y;
    for (key, term) in [("camera.k1", c.k1 * r2), ("camera.k2", c.k2 * r2 * r2)] {
        if !(term.abs() <= 1.0) {
            return Err(invalid(
                key,
                "moves the sensor's corner by more than its distance from the axis (|k1|·r², |k2|·r⁴ ≤ 1)",
            ));
        }
    }
    for (key, value) in mount_angles {
        if !(value.abs() <= MAX_ABS_MOUNT_ANGLE_DEG) {
            return Err(invalid(key, "must lie in [−360, 360] degrees"));
        }
    }
    for (key, value) in offsets {
        if !(value.abs() <= MAX_TARGET_OFFSET_M) {
            return Err(invalid(key, "must lie within 100 m of the prism"));
        }
    }
    if let Some(i) = &file.inclinometer
        && !(i.range_deg > 0.0 && i.range_deg < 90.0)
    {
        return Err(invalid("inclinometer.range_deg", "must lie in (0, 90) degrees"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::PixelPoint;
    use proptest::prelude::*;
    use proptest::test_runner::TestCaseError;

    /// θ of an inclinometer `r` (in S) from the prism while the sensor rolls by
    /// `γ = a·sin(2π f t)` about X_S, level otherwise, at `t_s`: through the model's lever arm
    /// and specific force.
    fn rolling_theta(r: Vector3<f64>, amplitude_rad: f64, f_hz: f64, t_s: f64) -> f64 {
        let w = std::f64::consts::TAU * f_hz;
        let (g, g1, g2) = (
            amplitude_rad * (w * t_s).sin(),
            amplitude_rad * w * (w * t_s).cos(),
            -amplitude_rad * w * w * (w * t_s).sin(),
        );
        let r_ts = crate::rot_x(g);
        let f = crate::lever_arm_acceleration(&(Vector3::x() * g1), &(Vector3::x() * g2), &(r_ts * r))
            + Vector3::new(0.0, 0.0, crate::GRAVITY_M_S2);
        crate::tilt_from_specific_force(&r_ts, &f).theta_rad
    }

    proptest! {
        #[test]
        fn below_the_prism_the_roll_reading_is_blind_at_the_pendulum_frequency(
            below_m in 0.005..0.5f64,
            amplitude_deg in 0.005..0.2f64,
        ) {
            let cfg = InclinometerConfig { lever_arm_m: [0.0, 0.0, -below_m], ..Default::default() };
            let f0 = cfg.roll_blind_frequency_hz().unwrap();
            let a = amplitude_deg.to_radians();
            let peak = |f: f64| (0..400).map(|k| rolling_theta(cfg.lever_arm(), a, f, k as f64 * 0.0013)).fold(0.0, |m: f64, v| m.max(v.abs()));
            // γ·(1 + r_z·ω²/g): 0 at f0 (only the tiny ω × (ω × r) is left), −3γ at 2·f0.
            prop_assert!(peak(f0) <= 1e-3 * a, "at {} Hz θ peaks at {} of γ", f0, peak(f0) / a);
            prop_assert!((peak(2.0 * f0) / a - 3.0).abs() < 0.05, "at 2·f0: {}", peak(2.0 * f0) / a);
            let above = InclinometerConfig { lever_arm_m: [0.0, 0.0, below_m], ..cfg };
            prop_assert!(above.roll_blind_frequency_hz().is_none());
        }
    }

    const PAPER: &str = r#"
[camera]
width_px = 1280
height_px = 1024
ax_px = 4739.41
ay_px = 4739.77
u0_px = 628.18
v0_px = 510.67
k1 = 0.039
k2 = -1.106

[camera_to_sensor]
theta_x_deg = -89.7123
theta_y_deg = 0.0993
theta_z_deg = -90.3917

[inclinometer]
range_deg = 15.0

[reference_point]
x_m = 0.021
y_m = -1.598
z_m = 0.043
"#;

    fn err(text: &str) -> String {
        Calibration::from_toml_str(text, "test.toml")
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn parses_the_documented_form() {
        let c = Calibration::from_toml_str(PAPER, "test.toml").unwrap();
        assert_eq!(c.camera(), &CameraIntrinsics::paper());
        assert_eq!(c.mount(), &CameraMount::paper());
        assert_eq!(c.reference_point().unwrap().y_m, -1.598);
        let again = Calibration::from_toml_str(&c.to_toml_string(), "again").unwrap();
        assert_eq!(again, c);
    }

    #[test]
    fn optional_sections_default() {
        let text = PAPER.split("[inclinometer]").next().unwrap();
        let c = Calibration::from_toml_str(text, "t").unwrap();
        assert_eq!(c.inclinometer().range_deg, 15.0);
        assert!(c.reference_point().is_none());
    }

    #[test]
    fn missing_key_is_named() {
        let e = err(&PAPER.replace("k2 = -1.106\n", ""));
        assert!(e.contains("k2"), "{e}");
        let e = err(&PAPER.replace("theta_y_deg = 0.0993\n", ""));
        assert!(e.contains("theta_y_deg"), "{e}");
    }

    #[test]
    fn missing_section_is_named() {
        let text = PAPER.replace("[camera_to_sensor]", "").replace(
            "theta_x_deg = -89.7123\ntheta_y_deg = 0.0993\ntheta_z_deg = -90.3917\n",
            "",
        );
        let e = err(&text);
        assert!(e.contains("camera_to_sensor"), "{e}");
    }

    #[test]
    fn noise_and_uncertainty_sections_round_trip() {
        let text = format!(
            "{PAPER}\n[noise]\nstation_angle_arcsec = 0.8\ndistance_mm = 0.4\n\n[uncertainty]\ntheta_x_deg = 0.02\nreference_z_m = 0.0001\ninclinometer_zero_theta_deg = 0.01\n"
        );
        let c = Calibration::from_toml_str(&text, "t").unwrap();
        let n = c.noise().unwrap();
        assert_eq!(
            (n.station_angle_arcsec, n.distance_mm, n.tilt_sigma_deg),
            (Some(0.8), Some(0.4), None)
        );
        let u = c.uncertainty().unwrap();
        assert_eq!(u.theta_x_deg, Some(0.02));
        assert_eq!(u.inclinometer_zero_sigma_rad(), [0.0, 0.01f64.to_radians()]);
        assert_eq!(u.mount_sigma_rad()[1], 0.0);
        let again = Calibration::from_toml_str(&c.to_toml_string(), "again").unwrap();
        assert_eq!(again, c);
        assert_eq!(
            c.with_mount(CameraMount::ideal()).unwrap().noise(),
            c.noise(),
            "kept by with_*"
        );
        let e = err(&format!("{PAPER}\n[noise]\ndistance_mm = -1.0\n"));
        assert!(e.contains("noise.distance_mm") && e.contains("σ"), "{e}");
        let e = err(&format!(
            "{PAPER}\n[uncertainty]\ninclinometer_zero_eta_deg = -0.1\n"
        ));
        assert!(e.contains("uncertainty.inclinometer_zero_eta_deg"), "{e}");
        let e = err(&format!("{PAPER}\n[noise]\ndistance_sigma_mm = 1.0\n"));
        assert!(e.contains("distance_sigma_mm"), "{e}");
    }

    #[test]
    fn unknown_key_is_named() {
        let e = err(&PAPER.replace("k1 = 0.039", "k1 = 0.039\nk3 = 0.5"));
        assert!(e.contains("k3"), "{e}");
        let e = err(&format!("{PAPER}\n[extra]\na = 1\n"));
        assert!(e.contains("extra"), "{e}");
    }

    #[test]
    fn non_finite_is_named() {
        let e = err(&PAPER.replace("u0_px = 628.18", "u0_px = nan"));
        assert!(e.contains("camera.u0_px") && e.contains("finite"), "{e}");
        let e = err(&PAPER.replace("x_m = 0.021", "x_m = inf"));
        assert!(e.contains("reference_point.x_m"), "{e}");
    }

    #[test]
    fn non_positive_scales_and_sizes_are_named() {
        let e = err(&PAPER.replace("ay_px = 4739.77", "ay_px = -4739.77"));
        assert!(e.contains("camera.ay_px") && e.contains("[100, 1e6] px"), "{e}");
        let e = err(&PAPER.replace("width_px = 1280", "width_px = 0"));
        assert!(e.contains("camera.width_px"), "{e}");
        let e = err(&PAPER.replace("height_px = 1024", "height_px = -3"));
        assert!(e.contains("height_px"), "{e}");
        let e = err(&PAPER.replace("range_deg = 15.0", "range_deg = 0.0"));
        assert!(e.contains("inclinometer.range_deg"), "{e}");
    }

    #[test]
    fn wrong_type_is_named() {
        let e = err(&PAPER.replace("k1 = 0.039", "k1 = \"small\""));
        assert!(e.contains("k1"), "{e}");
    }

    /// Issue 34, defect 14: a value no camera or mount has is an error naming its key.
    #[test]
    fn garbage_calibration_values_are_rejected_with_the_key() {
        for (from, to, key) in [
            ("ax_px = 4739.41", "ax_px = 1e-300", "camera.ax_px"),
            ("ax_px = 4739.41", "ax_px = 99.0", "camera.ax_px"),
            ("ay_px = 4739.77", "ay_px = 2e6", "camera.ay_px"),
            ("width_px = 1280", "width_px = 4000000000", "camera.width_px"),
            ("height_px = 1024", "height_px = 65536", "camera.height_px"),
            ("u0_px = 628.18", "u0_px = 1279.6", "camera.u0_px"),
            ("v0_px = 510.67", "v0_px = -0.6", "camera.v0_px"),
            ("k1 = 0.039", "k1 = 1e300", "camera.k1"),
            ("k1 = 0.039", "k1 = -40.0", "camera.k1"),
            ("k2 = -1.106", "k2 = 1200.0", "camera.k2"),
            (
                "theta_x_deg = -89.7123",
                "theta_x_deg = 1e300",
                "camera_to_sensor.theta_x_deg",
            ),
            (
                "theta_z_deg = -90.3917",
                "theta_z_deg = -360.5",
                "camera_to_sensor.theta_z_deg",
            ),
            ("x_m = 0.021", "x_m = 1e300", "reference_point.x_m"),
            (
                "range_deg = 15.0",
                "range_deg = 15.0\nlever_arm_m = [0.0, 0.0, -1e9]",
                "inclinometer.lever_arm_m[2]",
            ),
        ] {
            assert!(PAPER.contains(from), "{from}");
            let e = err(&PAPER.replace(from, to));
            assert!(e.contains(&format!("`{key}`")), "{to}: {e}");
        }
        // The bounds themselves are values a camera has.
        for changes in [
            &[
                ("width_px = 1280", "width_px = 65535"),
                ("ax_px = 4739.41", "ax_px = 1e6"),
            ][..],
            &[
                ("ax_px = 4739.41", "ax_px = 100.0"),
                ("k1 = 0.039", "k1 = 0.0"),
                ("k2 = -1.106", "k2 = 0.0"),
            ],
            &[
                ("u0_px = 628.18", "u0_px = -0.5"),
                ("v0_px = 510.67", "v0_px = 1023.5"),
            ],
            &[("k2 = -1.106", "k2 = 1000.0")],
            &[("theta_y_deg = 0.0993", "theta_y_deg = 360.0")],
        ] {
            let text = changes
                .iter()
                .fold(PAPER.to_string(), |t, (from, to)| t.replace(from, to));
            assert!(
                Calibration::from_toml_str(&text, "t").is_ok(),
                "{changes:?}: {}",
                err(&text)
            );
        }
    }

    #[test]
    fn unreadable_file_names_the_path() {
        let path = std::env::temp_dir().join(format!("tspose-model-cal-{}.toml", std::process::id()));
        std::fs::write(&path, b"[camera]\nwidth_px = \xff\xfe\n").unwrap();
        let e = Calibration::load(&path).unwrap_err();
        std::fs::remove_file(&path).ok();
        assert!(matches!(e, CalibrationError::Io { .. }), "{e}");
        assert!(e.to_string().contains(&path.display().to_string()), "{e}");
    }

    /// The calibration files shipped with the launch files.
    const SHIPPED: [&str; 3] = [
        include_str!("../../../../launch/calibration/paper.toml"),
        include_str!("../../../../launch/calibration/paper-lever.toml"),
        include_str!("../../../../launch/calibration/paper-uncertain.toml"),
    ];

    /// What the loader must give for any text: a calibration every rule holds for, or an error
    /// naming the file (and, for a bad value, a key the text has).
    fn check_loader(text: &str) -> Result<(), TestCaseError> {
        match Calibration::from_toml_str(text, "fuzz.toml") {
            Ok(c) => {
                let again = Calibration::new(
                    *c.camera(),
                    *c.mount(),
                    *c.inclinometer(),
                    c.reference_point().copied(),
                );
                prop_assert!(again.is_ok(), "loaded but not valid: {:?}", again);
                let round = Calibration::from_toml_str(&c.to_toml_string(), "round");
                prop_assert_eq!(round.as_ref().ok(), Some(&c));
                let centre = PixelPoint {
                    u_px: c.camera().u0_px,
                    v_px: c.camera().v0_px,
                };
                prop_assert!(c.camera().unproject(centre, crate::CameraChecks::ALL).is_ok());
            }
            Err(e) => {
                let message = e.to_string();
                prop_assert!(message.starts_with("calibration fuzz.toml: "), "{}", message);
                if let CalibrationError::Invalid { key, .. } = e {
                    let name = key.rsplit('.').next().unwrap_or(key);
                    let name = name.split('[').next().unwrap_or(name);
                    prop_assert!(text.contains(name), "`{}` not in the text: {}", key, message);
                }
            }
        }
        Ok(())
    }

    /// A value for a key: numbers of every size and sign, TOML's specials, other types.
    fn any_value() -> impl Strategy<Value = String> {
        prop_oneof![
            any::<f64>().prop_map(|v| format!("{v:?}")),
            any::<f64>().prop_map(|v| format!("{v:e}")),
            any::<i64>().prop_map(|v| v.to_string()),
            any::<u64>().prop_map(|v| v.to_string()),
            (-1e7..1e7f64).prop_map(|v| v.to_string()),
            (-2.0..2.0f64).prop_map(|v| v.to_string()),
            prop::sample::select(vec![
                "nan",
                "-inf",
                "+inf",
                "1e309",
                "-0.0",
                "0",
                "4294967296",
                "\"4739\"",
                "[]",
                "[1.0, 2.0]",
                "{ a = 1 }",
                "true",
                "",
                "1979-05-27",
                "0x10",
                "1_000",
            ])
            .prop_map(str::to_string),
        ]
    }

    #[derive(Debug, Clone)]
    enum Mutation {
        /// A key's value replaced.
        Value(prop::sample::Index, String),
        /// A line removed or doubled.
        DropLine(prop::sample::Index),
        DoubleLine(prop::sample::Index),
        /// A byte replaced, bytes inserted, a range cut.
        Byte(prop::sample::Index, u8),
        Insert(prop::sample::Index, Vec<u8>),
        Cut(prop::sample::Index, usize),
    }

    fn any_mutation() -> impl Strategy<Value = Mutation> {
        let index = any::<prop::sample::Index>;
        prop_oneof![
            4 => (index(), any_value()).prop_map(|(i, v)| Mutation::Value(i, v)),
            1 => index().prop_map(Mutation::DropLine),
            1 => index().prop_map(Mutation::DoubleLine),
            1 => (index(), any::<u8>()).prop_map(|(i, b)| Mutation::Byte(i, b)),
            1 => (index(), prop::collection::vec(any::<u8>(), 1..12)).prop_map(|(i, b)| Mutation::Insert(i, b)),
            1 => (index(), 1..40usize).prop_map(|(i, n)| Mutation::Cut(i, n)),
        ]
    }

    fn mutate(text: &str, mutations: &[Mutation]) -> String {
        let mut bytes = text.as_bytes().to_vec();
        for m in mutations {
            let lines: Vec<&[u8]> = bytes.split_inclusive(|b| *b == b'\n').collect();
            bytes = match m {
                Mutation::Value(i, value) => {
                    let keyed: Vec<usize> = (0..lines.len()).filter(|&k| lines[k].contains(&b'=')).collect();
                    if keyed.is_empty() {
                        continue;
                    }
                    let k = keyed[i.index(keyed.len())];
                    let eq = lines[k].iter().position(|b| *b == b'=').unwrap_or(0);
                    let mut out = Vec::new();
                    for (j, line) in lines.iter().enumerate() {
                        if j == k {
                            out.extend_from_slice(&line[..=eq]);
                            out.extend_from_slice(format!(" {value}\n").as_bytes());
                        } else {
                            out.extend_from_slice(line);
                        }
                    }
                    out
                }
                Mutation::DropLine(i) | Mutation::DoubleLine(i) if !lines.is_empty() => {
                    let k = i.index(lines.len());
                    let copies = if matches!(m, Mutation::DropLine(_)) { 0 } else { 2 };
                    let mut out = Vec::new();
                    for (j, line) in lines.iter().enumerate() {
                        for _ in 0..if j == k { copies } else { 1 } {
                            out.extend_from_slice(line);
                        }
                    }
                    out
                }
                Mutation::Byte(i, b) if !bytes.is_empty() => {
                    let k = i.index(bytes.len());
                    bytes[k] = *b;
                    bytes
                }
                Mutation::Insert(i, b) => {
                    let k = i.index(bytes.len() + 1);
                    bytes.splice(k..k, b.iter().copied());
                    bytes
                }
                Mutation::Cut(i, n) if !bytes.is_empty() => {
                    let k = i.index(bytes.len());
                    bytes.drain(k..(k + n).min(bytes.len()));
                    bytes
                }
                _ => bytes,
            };
        }
        String::from_utf8_lossy(&bytes).into_owned()
    }

    /// Issue 34: random mutations of the shipped calibration files never panic the loader.
    #[test]
    fn mutated_calibration_files_load_or_fail_clearly() {
        let mut runner = tspose_testkit::seeded_runner(4000, 34);
        let files = prop::sample::select(SHIPPED.iter().chain([&PAPER]).copied().collect::<Vec<_>>());
        let strategy = (files, prop::collection::vec(any_mutation(), 1..4));
        runner
            .run(&strategy, |(text, mutations)| {
                check_loader(&mutate(text, &mutations))
            })
            .unwrap();
    }

    /// Issue 34: arbitrary bytes (and TOML's worst shapes) never panic the loader.
    #[test]
    fn arbitrary_bytes_load_or_fail_clearly() {
        let mut runner = tspose_testkit::seeded_runner(2000, 34);
        runner
            .run(&prop::collection::vec(any::<u8>(), 0..400), |bytes| {
                check_loader(&String::from_utf8_lossy(&bytes))
            })
            .unwrap();
        let deep = 20_000;
        for text in [
            format!("a = {}{}", "[".repeat(deep), "]".repeat(deep)),
            format!("a = {}1{}", "{ b = ".repeat(deep), " }".repeat(deep)),
            format!("[{}]", "a.".repeat(deep) + "b"),
            "\u{feff}".to_string(),
            "[camera]\n".repeat(1000),
        ] {
            check_loader(&text).unwrap();
        }
    }

    #[test]
    fn shipped_calibration_files_load() {
        for text in SHIPPED {
            Calibration::from_toml_str(text, "shipped").unwrap();
        }
    }
}
