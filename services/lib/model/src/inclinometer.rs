//! The biaxial inclinometer: readings (η, θ) ↔ pitch β and roll γ (eq 6, appendix A).
//!
//! η is the depression of +X_S below the horizontal, θ the elevation of +Y_S.

use crate::domain::OutOfDomain;

/// The domain of a reading (issue 34): η and θ are elevations of a sensor axis, |·| ≤ 90°.
/// Within it, a reading beyond the configured range is a real over-range reading (the model's
/// `tilt_out_of_range`); beyond it the value is no tilt (degrees logged as radians, garbage).
pub const MAX_ABS_TILT_RAD: f64 = std::f64::consts::FRAC_PI_2;

/// One reading of the two inclinometer axes, already mapped onto the paper's (η, θ).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TiltReading {
    pub eta_rad: f64,
    pub theta_rad: f64,
}

impl TiltReading {
    /// Checks each finite value against [`MAX_ABS_TILT_RAD`] (non-finite values are the
    /// model's `non_finite_input`).
    pub fn check_domain(&self) -> Result<(), OutOfDomain> {
        for (field, value) in [("eta_rad", self.eta_rad), ("theta_rad", self.theta_rad)] {
            if value.is_finite() && !(value.abs() <= MAX_ABS_TILT_RAD) {
                return Err(OutOfDomain {
                    field,
                    value,
                    domain: "|tilt| ≤ π/2 rad",
                });
            }
        }
        Ok(())
    }
}

/// Why a reading gives no pitch/roll.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum TiltError {
    #[error("tilt reading (η {eta_deg:.4}°, θ {theta_deg:.4}°) beyond the range ±{range_deg}°")]
    OutOfRange {
        eta_deg: f64,
        theta_deg: f64,
        range_deg: f64,
    },
    #[error("tilt reading (η {eta_deg:.4}°, θ {theta_deg:.4}°) outside the domain of eq 6")]
    OutsideDomain { eta_deg: f64, theta_deg: f64 },
}

/// eq 6: `β = η`, `γ = asin(sin θ / cos η)`. `range_rad` is the configured sensor range
/// (`None`: no range check; eq 6's own domain is always checked).
pub fn pitch_roll_from_tilt(tilt: TiltReading, range_rad: Option<f64>) -> Result<(f64, f64), TiltError> {
    let TiltReading { eta_rad, theta_rad } = tilt;
    if let Some(range) = range_rad
        && (eta_rad.abs() > range || theta_rad.abs() > range)
    {
        return Err(TiltError::OutOfRange {
            eta_deg: eta_rad.to_degrees(),
            theta_deg: theta_rad.to_degrees(),
            range_deg: range.to_degrees(),
        });
    }
    let cos_eta = eta_rad.cos();
    let ratio = theta_rad.sin() / cos_eta;
    if eta_rad.abs() >= std::f64::consts::FRAC_PI_2 || !(ratio.abs() <= 1.0) {
        return Err(TiltError::OutsideDomain {
            eta_deg: eta_rad.to_degrees(),
            theta_deg: theta_rad.to_degrees(),
        });
    }
    Ok((eta_rad, ratio.asin())) // eq 6
}

/// Forward form of eq 6 (for simulation): `η = β`, `θ = asin(cos β · sin γ)`.
pub fn tilt_from_pitch_roll(pitch_rad: f64, roll_rad: f64) -> TiltReading {
    TiltReading {
        eta_rad: pitch_rad,
        theta_rad: (pitch_rad.cos() * roll_rad.sin()).asin(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::rotation_from_rpy;
    use nalgebra::Vector3;

    #[test]
    fn theta_is_elevation_of_y_axis() {
        let (b, g) = (0.2, -0.15);
        let r = rotation_from_rpy(g, b, 0.7);
        let y = r * Vector3::y();
        let t = tilt_from_pitch_roll(b, g);
        assert!((y.z.asin() - t.theta_rad).abs() < 1e-14);
        let x = r * Vector3::x();
        assert!(((-x.z).asin() - t.eta_rad).abs() < 1e-14);
    }

    #[test]
    fn eq6_inverts_forward() {
        let t = tilt_from_pitch_roll(0.25, 0.2);
        let (b, g) = pitch_roll_from_tilt(t, Some(15f64.to_radians())).unwrap();
        assert!((b - 0.25).abs() < 1e-15 && (g - 0.2).abs() < 1e-14);
    }

    #[test]
    fn range_and_domain() {
        let r = Some(15f64.to_radians());
        let t = TiltReading {
            eta_rad: 16f64.to_radians(),
            theta_rad: 0.0,
        };
        assert!(matches!(
            pitch_roll_from_tilt(t, r),
            Err(TiltError::OutOfRange { .. })
        ));
        assert!(pitch_roll_from_tilt(t, None).is_ok());
        let t = TiltReading {
            eta_rad: 60f64.to_radians(),
            theta_rad: 45f64.to_radians(),
        };
        assert!(matches!(
            pitch_roll_from_tilt(t, None),
            Err(TiltError::OutsideDomain { .. })
        ));
    }

    /// Issue 34, defect 14: a tilt beyond ±90° is no reading.
    #[test]
    fn garbage_tilt_is_out_of_domain() {
        let t = |eta_rad, theta_rad| {
            TiltReading { eta_rad, theta_rad }
                .check_domain()
                .map_err(|e| e.field)
        };
        assert_eq!(t(0.3, -1.5), Ok(()), "over-range, still a tilt");
        assert_eq!(t(f64::NAN, 0.0), Ok(()), "not a reading");
        assert_eq!(t(5.0, 0.0), Err("eta_rad"));
        assert_eq!(t(0.0, -1e300), Err("theta_rad"));
    }
}
