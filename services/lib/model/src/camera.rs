//! The imaging model of eqs 1–3: beam unit vector in frame C ↔ distorted pixel.
//!
//! Pixel coordinates: the centre of the top-left pixel is (0, 0), u along a row, v down.

use nalgebra::{Matrix2x3, Matrix2x6, Vector3};
use serde::{Deserialize, Serialize};

/// Newton iterations allowed for the undistortion.
pub const MAX_UNDISTORT_ITERATIONS: usize = 30;
/// Convergence of the undistortion in normalised image coordinates.
pub const UNDISTORT_TOLERANCE: f64 = 1e-12;
/// How far outside the image an ideal projection may fall, as a fraction of its size.
pub const FOV_MARGIN_FRACTION: f64 = 0.1;

/// A spot centre in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelPoint {
    pub u_px: f64,
    pub v_px: f64,
}

/// Intrinsics of the target's camera: scale factors, principal point, radial distortion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraIntrinsics {
    pub width_px: u32,
    pub height_px: u32,
    pub ax_px: f64,
    pub ay_px: f64,
    pub u0_px: f64,
    pub v0_px: f64,
    pub k1: f64,
    pub k2: f64,
}

/// Derivatives of eqs 1–3 at one beam.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProjectionJacobian {
    /// ∂(u′, v′)/∂ᶜv (the beam need not be a unit vector).
    pub d_pixel_d_beam: Matrix2x3<f64>,
    /// ∂(u′, v′)/∂(a_x, a_y, u0, v0, k1, k2).
    pub d_pixel_d_intrinsics: Matrix2x6<f64>,
}

/// Why a beam has no pixel, or a pixel no beam.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CameraError {
    #[error("beam does not enter the lens (v_z = {v_z:.6} ≤ 0)")]
    BehindCamera { v_z: f64 },
    #[error("beam's ideal projection ({u_px:.1}, {v_px:.1}) px lies beyond the field of view")]
    OutsideFieldOfView { u_px: f64, v_px: f64 },
    #[error("pixel ({u_px:.3}, {v_px:.3}) lies outside the image")]
    OutsideImage { u_px: f64, v_px: f64 },
    #[error("undistortion did not converge at pixel ({u_px:.3}, {v_px:.3})")]
    NoConvergence { u_px: f64, v_px: f64 },
}

/// Which of the camera's validity rules apply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CameraChecks {
    /// Reject beams whose ideal projection is more than the margin outside the image.
    pub field_of_view: bool,
    /// Reject pixels (observed, or projected after distortion) outside the image.
    pub image_bounds: bool,
}

impl CameraChecks {
    /// No validity rule (linearisations, fits).
    pub const NONE: CameraChecks = CameraChecks {
        field_of_view: false,
        image_bounds: false,
    };
    /// Every validity rule.
    pub const ALL: CameraChecks = CameraChecks {
        field_of_view: true,
        image_bounds: true,
    };
}

impl CameraIntrinsics {
    /// The design values: 25 mm lens, 5.3 µm pixels, 1280×1024, no distortion (table 2).
    pub fn ideal() -> Self {
        let a = 25e-3 / 5.3e-6;
        Self {
            width_px: 1280,
            height_px: 1024,
            ax_px: a,
            ay_px: a,
            u0_px: 640.0,
            v0_px: 512.0,
            k1: 0.0,
            k2: 0.0,
        }
    }

    /// The paper's mean calibrated values (table 2).
    pub fn paper() -> Self {
        Self {
            width_px: 1280,
            height_px: 1024,
            ax_px: 4739.41,
            ay_px: 4739.77,
            u0_px: 628.18,
            v0_px: 510.67,
            k1: 0.039,
            k2: -1.106,
        }
    }

    /// True when the pixel lies on the sensor: [−0.5, W − 0.5] × [−0.5, H − 0.5].
    pub fn contains(&self, p: PixelPoint) -> bool {
        let w = f64::from(self.width_px);
        let h = f64::from(self.height_px);
        (-0.5..=w - 0.5).contains(&p.u_px) && (-0.5..=h - 0.5).contains(&p.v_px)
    }

    fn within_fov_margin(&self, p: PixelPoint) -> bool {
        let w = f64::from(self.width_px);
        let h = f64::from(self.height_px);
        let (mu, mv) = (FOV_MARGIN_FRACTION * w, FOV_MARGIN_FRACTION * h);
        (-0.5 - mu..=w - 0.5 + mu).contains(&p.u_px) && (-0.5 - mv..=h - 0.5 + mv).contains(&p.v_px)
    }

    /// eq 2: radial distortion factor `1 + k1 r² + k2 r⁴`.
    #[inline]
    pub fn distortion_factor(&self, r2: f64) -> f64 {
        1.0 + r2 * (self.k1 + self.k2 * r2)
    }

    /// eqs 1–3: beam ᶜv (light travelling station → prism) → distorted pixel (u′, v′).
    pub fn project(&self, beam_c: &Vector3<f64>, checks: CameraChecks) -> Result<PixelPoint, CameraError> {
        if !(beam_c.z > 0.0) {
            return Err(CameraError::BehindCamera { v_z: beam_c.z });
        }
        let x = beam_c.x / beam_c.z; // eq 1
        let y = beam_c.y / beam_c.z;
        if checks.field_of_view {
            let ideal = PixelPoint {
                u_px: self.u0_px + self.ax_px * x,
                v_px: self.v0_px + self.ay_px * y,
            };
            if !self.within_fov_margin(ideal) {
                return Err(CameraError::OutsideFieldOfView {
                    u_px: ideal.u_px,
                    v_px: ideal.v_px,
                });
            }
        }
        let f = self.distortion_factor(x * x + y * y); // eq 2
        let p = PixelPoint {
            u_px: self.u0_px + self.ax_px * x * f, // eq 3
            v_px: self.v0_px + self.ay_px * y * f,
        };
        if checks.image_bounds && !self.contains(p) {
            return Err(CameraError::OutsideImage {
                u_px: p.u_px,
                v_px: p.v_px,
            });
        }
        Ok(p)
    }

    /// Jacobian of [`Self::project`] (no validity checks but v_z > 0), for fits.
    pub fn project_jacobian(&self, beam_c: &Vector3<f64>) -> Result<ProjectionJacobian, CameraError> {
        if !(beam_c.z > 0.0) {
            return Err(CameraError::BehindCamera { v_z: beam_c.z });
        }
        let x = beam_c.x / beam_c.z; // eq 1
        let y = beam_c.y / beam_c.z;
        let r2 = x * x + y * y;
        let f = self.distortion_factor(r2); // eq 2
        let df_dr2 = self.k1 + 2.0 * self.k2 * r2;
        let d_xy = Matrix2x3::new(
            1.0 / beam_c.z,
            0.0,
            -x / beam_c.z,
            0.0,
            1.0 / beam_c.z,
            -y / beam_c.z,
        );
        let d_pixel_d_xy = nalgebra::Matrix2::new(
            self.ax_px * (f + 2.0 * x * x * df_dr2),
            self.ax_px * 2.0 * x * y * df_dr2,
            self.ay_px * 2.0 * x * y * df_dr2,
            self.ay_px * (f + 2.0 * y * y * df_dr2),
        );
        #[rustfmt::skip]
        let d_pixel_d_intrinsics = Matrix2x6::new(
            x * f, 0.0, 1.0, 0.0, self.ax_px * x * r2, self.ax_px * x * r2 * r2, // eq 3
            0.0, y * f, 0.0, 1.0, self.ay_px * y * r2, self.ay_px * y * r2 * r2,
        );
        Ok(ProjectionJacobian {
            d_pixel_d_beam: d_pixel_d_xy * d_xy,
            d_pixel_d_intrinsics,
        })
    }

    /// Inverse of eq 2 on the radius by Newton's method, staying on the monotone branch.
    pub fn undistort(&self, xd: f64, yd: f64) -> Option<(f64, f64)> {
        let rd = xd.hypot(yd);
        if rd == 0.0 || (self.k1 == 0.0 && self.k2 == 0.0) {
            return Some((xd, yd));
        }
        let mut r = rd;
        for _ in 0..MAX_UNDISTORT_ITERATIONS {
            let r2 = r * r;
            let f = r * self.distortion_factor(r2) - rd;
            let df = 1.0 + r2 * (3.0 * self.k1 + 5.0 * self.k2 * r2);
            if !(df > 0.0) {
                return None;
            }
            let step = f / df;
            r -= step;
            if !(r.is_finite() && r >= 0.0) {
                return None;
            }
            if step.abs() <= UNDISTORT_TOLERANCE {
                let r2 = r * r;
                if 1.0 + r2 * (3.0 * self.k1 + 5.0 * self.k2 * r2) <= 0.0 {
                    return None;
                }
                let s = r / rd;
                return Some((xd * s, yd * s));
            }
        }
        None
    }

    /// Inverse model: distorted pixel → normalised beam ᶜv = normalise(x, y, 1).
    pub fn unproject(&self, p: PixelPoint, checks: CameraChecks) -> Result<Vector3<f64>, CameraError> {
        if checks.image_bounds && !self.contains(p) {
            return Err(CameraError::OutsideImage {
                u_px: p.u_px,
                v_px: p.v_px,
            });
        }
        let xd = (p.u_px - self.u0_px) / self.ax_px;
        let yd = (p.v_px - self.v0_px) / self.ay_px;
        let (x, y) = self.undistort(xd, yd).ok_or(CameraError::NoConvergence {
            u_px: p.u_px,
            v_px: p.v_px,
        })?;
        Ok(Vector3::new(x, y, 1.0).normalize())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: CameraChecks = CameraChecks {
        field_of_view: true,
        image_bounds: true,
    };

    #[test]
    fn ideal_scale_factor() {
        assert!((CameraIntrinsics::ideal().ax_px - 4716.981132075472).abs() < 1e-9);
    }

    #[test]
    fn axis_beam_hits_principal_point() {
        let c = CameraIntrinsics::paper();
        let p = c.project(&Vector3::z(), ALL).unwrap();
        assert_eq!((p.u_px, p.v_px), (628.18, 510.67));
    }

    #[test]
    fn hand_checked_distortion() {
        // x = 0.1, y = 0.05: r² = 0.0125, factor = 1 + 0.039·0.0125 − 1.106·0.0125² = 1.000314687...
        let c = CameraIntrinsics::paper();
        let p = c.project(&Vector3::new(0.1, 0.05, 1.0).normalize(), ALL).unwrap();
        let f = 1.0 + 0.039 * 0.0125 - 1.106 * 0.0125 * 0.0125;
        assert!((p.u_px - (628.18 + 4739.41 * 0.1 * f)).abs() < 1e-9);
        assert!((p.v_px - (510.67 + 4739.77 * 0.05 * f)).abs() < 1e-9);
        let back = c.unproject(p, ALL).unwrap();
        assert!((back - Vector3::new(0.1, 0.05, 1.0).normalize()).norm() < 1e-13);
    }

    #[test]
    fn rejects_behind_fov_and_outside() {
        let c = CameraIntrinsics::paper();
        assert!(matches!(
            c.project(&-Vector3::z(), ALL),
            Err(CameraError::BehindCamera { .. })
        ));
        let far = Vector3::new(0.5, 0.0, 1.0).normalize();
        assert!(matches!(
            c.project(&far, ALL),
            Err(CameraError::OutsideFieldOfView { .. })
        ));
        let off = PixelPoint {
            u_px: 1280.0,
            v_px: 3.0,
        };
        assert!(matches!(
            c.unproject(off, ALL),
            Err(CameraError::OutsideImage { .. })
        ));
        let edge = PixelPoint {
            u_px: 1279.5,
            v_px: -0.5,
        };
        assert!(c.unproject(edge, ALL).is_ok());
    }

    #[test]
    fn projection_jacobian_matches_central_differences() {
        let c = CameraIntrinsics::paper();
        let none = CameraChecks {
            field_of_view: false,
            image_bounds: false,
        };
        let beam = Vector3::new(0.11, -0.07, 0.98);
        let jac = c.project_jacobian(&beam).unwrap();
        let pixel = |c: &CameraIntrinsics, b: &Vector3<f64>| {
            let p = c.project(b, none).unwrap();
            nalgebra::Vector2::new(p.u_px, p.v_px)
        };
        let h = 1e-7;
        for k in 0..3 {
            let mut step = Vector3::zeros();
            step[k] = h;
            let numeric = (pixel(&c, &(beam + step)) - pixel(&c, &(beam - step))) / (2.0 * h);
            assert!((jac.d_pixel_d_beam.column(k) - numeric).norm() < 1e-4, "beam {k}");
        }
        let fields: [fn(&mut CameraIntrinsics) -> &mut f64; 6] = [
            |c| &mut c.ax_px,
            |c| &mut c.ay_px,
            |c| &mut c.u0_px,
            |c| &mut c.v0_px,
            |c| &mut c.k1,
            |c| &mut c.k2,
        ];
        for (k, field) in fields.iter().enumerate() {
            let (mut plus, mut minus) = (c, c);
            *field(&mut plus) += 1e-6;
            *field(&mut minus) -= 1e-6;
            let numeric = (pixel(&plus, &beam) - pixel(&minus, &beam)) / 2e-6;
            assert!(
                (jac.d_pixel_d_intrinsics.column(k) - numeric).norm() < 1e-6,
                "intrinsic {k}"
            );
        }
        assert!(c.project_jacobian(&-Vector3::z()).is_err());
    }

    #[test]
    fn fold_back_is_no_convergence() {
        // With k2 < 0 the radial polynomial has a maximum; beyond it there is no inverse.
        let c = CameraIntrinsics {
            k1: 0.0,
            k2: -50.0,
            ..CameraIntrinsics::ideal()
        };
        let r_max = (1.0f64 / (5.0 * 50.0)).powf(0.25);
        let rd_max = r_max * (1.0 - 50.0 * r_max.powi(4));
        let u = c.u0_px + c.ax_px * rd_max * 1.01;
        let none = CameraChecks {
            field_of_view: false,
            image_bounds: false,
        };
        let err = c.unproject(
            PixelPoint {
                u_px: u,
                v_px: c.v0_px,
            },
            none,
        );
        assert!(matches!(err, Err(CameraError::NoConvergence { .. })), "{err:?}");
    }
}
