//! A tilt sensor's axes onto the paper's (η, θ): which device axis (x or y) with which sign
//! gives η (the depression of +X_S) and θ (the elevation of +Y_S), and the zero offsets
//! subtracted after the sign: `η = s·axis − zero_η`.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum AxisSource {
    #[serde(rename = "+x")]
    PlusX,
    #[serde(rename = "-x")]
    MinusX,
    #[serde(rename = "+y")]
    PlusY,
    #[serde(rename = "-y")]
    MinusY,
}

impl AxisSource {
    fn is_x(self) -> bool {
        matches!(self, Self::PlusX | Self::MinusX)
    }
    fn sign(self) -> f64 {
        match self {
            Self::PlusX | Self::PlusY => 1.0,
            Self::MinusX | Self::MinusY => -1.0,
        }
    }
    fn pick(self, x: f64, y: f64) -> f64 {
        self.sign() * if self.is_x() { x } else { y }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AxisMapping {
    pub eta: AxisSource,
    pub theta: AxisSource,
    pub zero_eta_deg: f64,
    pub zero_theta_deg: f64,
}

impl Default for AxisMapping {
    fn default() -> Self {
        Self {
            eta: AxisSource::PlusX,
            theta: AxisSource::PlusY,
            zero_eta_deg: 0.0,
            zero_theta_deg: 0.0,
        }
    }
}

impl AxisMapping {
    pub fn validate(&self) -> Result<(), String> {
        if self.eta.is_x() == self.theta.is_x() {
            return Err("mapping: `eta` and `theta` must use different device axes".into());
        }
        if !(self.zero_eta_deg.is_finite() && self.zero_theta_deg.is_finite()) {
            return Err("mapping: zero offsets must be finite".into());
        }
        Ok(())
    }

    /// Device axes (radians) to (η, θ) (radians).
    pub fn apply(&self, x_rad: f64, y_rad: f64) -> (f64, f64) {
        (
            self.eta.pick(x_rad, y_rad) - self.zero_eta_deg.to_radians(),
            self.theta.pick(x_rad, y_rad) - self.zero_theta_deg.to_radians(),
        )
    }

    /// (η, θ) to the device axes a sensor mounted this way reads (for emulators).
    pub fn invert(&self, eta_rad: f64, theta_rad: f64) -> (f64, f64) {
        let a = (eta_rad + self.zero_eta_deg.to_radians()) * self.eta.sign();
        let b = (theta_rad + self.zero_theta_deg.to_radians()) * self.theta.sign();
        if self.eta.is_x() { (a, b) } else { (b, a) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_validation() {
        let m = AxisMapping {
            eta: AxisSource::MinusY,
            theta: AxisSource::PlusX,
            zero_eta_deg: 0.01,
            zero_theta_deg: -0.02,
        };
        m.validate().unwrap();
        let (x, y) = m.invert(0.1, -0.05);
        let (eta, theta) = m.apply(x, y);
        assert!((eta - 0.1).abs() < 1e-15 && (theta + 0.05).abs() < 1e-15);
        assert!((y - -(0.1 + 0.01f64.to_radians())).abs() < 1e-15);
        let bad = AxisMapping {
            theta: AxisSource::MinusX,
            eta: AxisSource::PlusX,
            ..m
        };
        assert!(bad.validate().is_err());
        let t: AxisMapping = toml::from_str("eta = \"-y\"\ntheta = \"+x\"\nzero_eta_deg = 0.5\n").unwrap();
        assert_eq!(t.eta, AxisSource::MinusY);
        assert!(toml::from_str::<AxisMapping>("eta = \"z\"\n").is_err());
    }
}
