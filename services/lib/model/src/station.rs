//! Total-station raw data (Hz, V, d) ↔ the prism position in frame T.

use nalgebra::{Matrix3, Vector3};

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

    /// ∂(Hz, V, d)/∂(x, y, z) at the prism position `p` (T); `None` on the vertical axis.
    pub fn jacobian_of_position(p: &Vector3<f64>) -> Option<Matrix3<f64>> {
        let rho2 = p.x * p.x + p.y * p.y;
        if !(rho2 > 1e-12) {
            return None;
        }
        let r2 = rho2 + p.z * p.z;
        let (rho, r) = (rho2.sqrt(), r2.sqrt());
        #[rustfmt::skip]
        let d = Matrix3::new(
            -p.y / rho2, p.x / rho2, 0.0,
            p.z * p.x / (rho * r2), p.z * p.y / (rho * r2), -rho / r2,
            p.x / r, p.y / r, p.z / r,
        );
        Some(d)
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
    fn the_jacobian_of_the_polar_form_matches_central_differences() {
        let p = Vector3::new(-12.5, 3.25, 4.0);
        let j = StationMeasurement::jacobian_of_position(&p).unwrap();
        let h = 1e-6;
        for k in 0..3 {
            let mut dp = Vector3::zeros();
            dp[k] = h;
            let (a, b) = (
                StationMeasurement::from_position_m(&(p + dp)),
                StationMeasurement::from_position_m(&(p - dp)),
            );
            let numeric = Vector3::new(
                (a.hz_rad - b.hz_rad) / (2.0 * h),
                (a.zenith_rad - b.zenith_rad) / (2.0 * h),
                (a.slope_distance_m - b.slope_distance_m) / (2.0 * h),
            );
            assert!((j.column(k) - numeric).norm() < 1e-7, "column {k}");
        }
        assert!(StationMeasurement::jacobian_of_position(&Vector3::new(0.0, 0.0, 5.0)).is_none());
    }

    #[test]
    fn round_trip() {
        let p = Vector3::new(-12.5, -3.25, 4.0);
        let m = StationMeasurement::from_position_m(&p);
        assert!(m.hz_rad >= 0.0 && m.hz_rad < std::f64::consts::TAU);
        assert!((m.position_m() - p).norm() < 1e-12);
    }
}
