//! Total-station raw data (Hz, V, d) ↔ the prism position in frame T.

use crate::domain::OutOfDomain;
use nalgebra::{Matrix3, Vector3};
use std::f64::consts::TAU;

// The domain of the raw data (issue 34): what a total station reports at all.
/// |Hz| ≤ two turns: a station reports [0, 2π); a log that unwraps Hz stays within this, while
/// degrees logged as radians or garbage do not.
pub const MAX_ABS_HZ_RAD: f64 = 2.0 * TAU;
/// V ∈ [0, 2π]: face I gives (0, π), face II (π, 2π) with Hz turned by π, and
/// [`StationMeasurement::position_m`] gives the same point on both faces.
pub const MAX_ZENITH_RAD: f64 = TAU;
/// d ∈ [0.5 m, 10 km]: Leica TS16/MS60/TS60 measure 1.5 m to 3.5 km to a circular prism and
/// up to 10 km in long-range mode; 0.5 m leaves room below the shortest distance.
pub const MIN_SLOPE_DISTANCE_M: f64 = 0.5;
pub const MAX_SLOPE_DISTANCE_M: f64 = 10_000.0;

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

    /// Checks each finite value against what a station reports. Not checked here: non-finite
    /// values and d ≤ 0 (GeoCOM's distance when it measured angles only), which mark a
    /// missing measurement and give the model's `non_finite_input` and `invalid_distance`.
    pub fn check_domain(&self) -> Result<(), OutOfDomain> {
        let out = |field, value, domain| Err(OutOfDomain { field, value, domain });
        let (hz, v, d) = (self.hz_rad, self.zenith_rad, self.slope_distance_m);
        if hz.is_finite() && !(hz.abs() <= MAX_ABS_HZ_RAD) {
            return out("hz_rad", hz, "|Hz| ≤ 4π rad (two turns)");
        }
        if v.is_finite() && !(0.0..=MAX_ZENITH_RAD).contains(&v) {
            return out("zenith_rad", v, "[0, 2π] rad");
        }
        if d.is_finite() && d > 0.0 && !(MIN_SLOPE_DISTANCE_M..=MAX_SLOPE_DISTANCE_M).contains(&d) {
            return out(
                "slope_distance_m",
                d,
                "a station's range [0.5, 10000] m (≤ 0: no distance)",
            );
        }
        Ok(())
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

    /// Issue 34, defect 14: garbage station data is out of domain, naming the field; the
    /// markers of a missing measurement are left to the model.
    #[test]
    fn garbage_station_values_are_out_of_domain() {
        let good = StationMeasurement {
            hz_rad: 6.0,
            zenith_rad: 1.5,
            slope_distance_m: 15.0,
        };
        assert_eq!(good.check_domain(), Ok(()));
        let with = |f: &dyn Fn(&mut StationMeasurement)| {
            let mut m = good;
            f(&mut m);
            m.check_domain().map_err(|e| e.field)
        };
        assert_eq!(with(&|m| m.hz_rad = 1e300), Err("hz_rad"));
        assert_eq!(with(&|m| m.hz_rad = -12.6), Err("hz_rad"));
        assert_eq!(with(&|m| m.hz_rad = -12.5), Ok(()));
        assert_eq!(with(&|m| m.zenith_rad = 90.0), Err("zenith_rad"));
        assert_eq!(with(&|m| m.zenith_rad = -1e-9), Err("zenith_rad"));
        assert_eq!(with(&|m| m.zenith_rad = 4.5), Ok(()), "face II");
        assert_eq!(with(&|m| m.slope_distance_m = 1e-300), Err("slope_distance_m"));
        assert_eq!(with(&|m| m.slope_distance_m = 10_000.1), Err("slope_distance_m"));
        assert_eq!(with(&|m| m.slope_distance_m = 10_000.0), Ok(()));
        assert_eq!(with(&|m| m.slope_distance_m = 0.0), Ok(()), "no distance");
        assert_eq!(with(&|m| m.hz_rad = f64::NAN), Ok(()), "not a reading");
    }

    #[test]
    fn face_two_gives_the_face_one_position() {
        let face_one = StationMeasurement {
            hz_rad: 0.7,
            zenith_rad: 1.4,
            slope_distance_m: 25.0,
        };
        let face_two = StationMeasurement {
            hz_rad: 0.7 + std::f64::consts::PI,
            zenith_rad: TAU - 1.4,
            ..face_one
        };
        assert!((face_one.position_m() - face_two.position_m()).norm() < 1e-12);
    }

    #[test]
    fn round_trip() {
        let p = Vector3::new(-12.5, -3.25, 4.0);
        let m = StationMeasurement::from_position_m(&p);
        assert!(m.hz_rad >= 0.0 && m.hz_rad < std::f64::consts::TAU);
        assert!((m.position_m() - p).norm() < 1e-12);
    }
}
