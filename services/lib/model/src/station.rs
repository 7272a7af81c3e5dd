//! Total-station raw data (Hz, V, d) ↔ the prism position in frame T.

use nalgebra::Vector3;

/// One polar measurement of the prism: Hz clockwise from north (X_T towards Y_T), zenith V
/// from up, slope distance d.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StationMeasurement {
    pub hz_rad: f64,
    pub zenith_rad: f64,
    pub slope_distance_m: f64,
}

impl StationMeasurement {
    /// `t = d·[sin V cos Hz, sin V sin Hz, cos V]`: the translation of frame S in T.
    pub fn position_m(&self) -> Vector3<f64> {
        let (sv, cv) = self.zenith_rad.sin_cos();
        let (sh, ch) = self.hz_rad.sin_cos();
        self.slope_distance_m * Vector3::new(sv * ch, sv * sh, cv)
    }

    /// Inverse of [`Self::position_m`]; Hz in [0, 2π).
    pub fn from_position_m(p: &Vector3<f64>) -> Self {
        let horizontal = p.x.hypot(p.y);
        let mut hz = p.y.atan2(p.x);
        if hz < 0.0 {
            hz += std::f64::consts::TAU;
        }
        Self {
            hz_rad: hz,
            zenith_rad: horizontal.atan2(p.z),
            slope_distance_m: p.norm(),
        }
    }

    pub fn is_finite(&self) -> bool {
        self.hz_rad.is_finite() && self.zenith_rad.is_finite() && self.slope_distance_m.is_finite()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn east_is_hz_90() {
        let m = StationMeasurement {
            hz_rad: std::f64::consts::FRAC_PI_2,
            zenith_rad: std::f64::consts::FRAC_PI_2,
            slope_distance_m: 20.0,
        };
        let p = m.position_m();
        assert!((p - Vector3::new(0.0, 20.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn round_trip() {
        let p = Vector3::new(-12.5, -3.25, 4.0);
        let m = StationMeasurement::from_position_m(&p);
        assert!(m.hz_rad >= 0.0 && m.hz_rad < std::f64::consts::TAU);
        assert!((m.position_m() - p).norm() < 1e-12);
    }
}
