//! The beam-attitude relation for a moving sensor: what the camera and the inclinometer see
//! as functions of the attitude `R_TS`, their Jacobians, and the least-squares attitude from
//! the four constraints (u, v, η, θ).
//!
//! Small rotations are global: `R = Exp(δθ)·R̂` (δθ in frame T). The camera sees the station's
//! beam (two attitude DOF, free of acceleration); the inclinometer sees the specific force
//! `f = a + g·ẑ` in S (DESIGN.md, "Dynamic physics"), so only the rotation about the beam
//! needs gravity.

use crate::calibration::Calibration;
use crate::camera::{CameraChecks, CameraError, PixelPoint};
use crate::inclinometer::TiltReading;
use crate::rotation::{rot_y, rot_z};
use nalgebra::{Matrix2, Matrix2x3, Matrix3, Matrix4, Matrix4x3, Vector2, Vector3, Vector4};

/// Standard gravity (m/s²).
pub const GRAVITY_M_S2: f64 = 9.80665;

/// `[v]×`: `skew(v)·w = v × w`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Rotation by the rotation vector `phi` (Rodrigues).
pub fn exp_rotation(phi: &Vector3<f64>) -> Matrix3<f64> {
    let angle = phi.norm();
    let k = skew(phi);
    if angle < 1e-8 {
        return Matrix3::identity() + k + 0.5 * k * k;
    }
    let (s, c) = angle.sin_cos();
    Matrix3::identity() + (s / angle) * k + ((1.0 - c) / (angle * angle)) * k * k
}

/// Rotation vector of a proper rotation (inverse of [`exp_rotation`] for angles below π).
pub fn log_rotation(r: &Matrix3<f64>) -> Vector3<f64> {
    let cos = ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    let angle = cos.acos();
    let w = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    );
    if angle < 1e-8 {
        return 0.5 * w;
    }
    w * (angle / (2.0 * angle.sin()))
}

/// ∂(roll, pitch, yaw)/∂δθ at the angles of `R = Rz(α)·Ry(β)·Rx(γ)` (eq 5): the inverse of
/// `δθ = ẑ·dα + Rz(α)·ŷ·dβ + Rz(α)·Ry(β)·x̂·dγ`. `None` at pitch ±90° (gimbal lock).
pub fn rpy_jacobian(roll_rad: f64, pitch_rad: f64, yaw_rad: f64) -> Option<Matrix3<f64>> {
    let _ = roll_rad;
    let rz = rot_z(yaw_rad);
    let e = Matrix3::from_columns(&[
        rz * rot_y(pitch_rad) * Vector3::x(),
        rz * Vector3::y(),
        Vector3::z(),
    ]);
    e.try_inverse()
}

/// The acceleration of a point at `r` from the rotation centre of a body turning at `ω` with
/// angular acceleration `α` (all in one frame): `α × r + ω × (ω × r)`.
pub fn lever_arm_acceleration(omega: &Vector3<f64>, alpha: &Vector3<f64>, r: &Vector3<f64>) -> Vector3<f64> {
    alpha.cross(r) + omega.cross(&omega.cross(r))
}

/// What an inclinometer reads at attitude `R_TS` under the specific force `f_t` (frame T,
/// `a + g·ẑ`): the inclinations of its axes to the plane normal to `f` (η: depression of
/// +X_S, θ: elevation of +Y_S; at rest the forward form of eq 6).
pub fn tilt_from_specific_force(r_ts: &Matrix3<f64>, f_t: &Vector3<f64>) -> TiltReading {
    let up = f_t.normalize();
    TiltReading {
        eta_rad: (-r_ts.column(0).dot(&up)).clamp(-1.0, 1.0).asin(),
        theta_rad: r_ts.column(1).dot(&up).clamp(-1.0, 1.0).asin(),
    }
}

/// Derivatives of [`tilt_from_specific_force`]: by δθ, and by `f_t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TiltJacobian {
    pub d_tilt_d_attitude: Matrix2x3<f64>,
    pub d_tilt_d_force: Matrix2x3<f64>,
}

pub fn tilt_jacobian(r_ts: &Matrix3<f64>, f_t: &Vector3<f64>) -> TiltJacobian {
    let norm = f_t.norm();
    let up = f_t / norm;
    let d_up_d_f = (Matrix3::identity() - up * up.transpose()) / norm;
    let (x, y) = (r_ts.column(0).into_owned(), r_ts.column(1).into_owned());
    let (sx, sy) = (x.dot(&up), y.dot(&up));
    // d(x·up) = (δθ × x)·up = δθ·(x × up)
    let (kx, ky) = (
        -1.0 / (1.0 - sx * sx).max(1e-300).sqrt(),
        1.0 / (1.0 - sy * sy).max(1e-300).sqrt(),
    );
    let (xu, yu) = (x.cross(&up), y.cross(&up));
    let (dx_f, dy_f) = ((x.transpose() * d_up_d_f), (y.transpose() * d_up_d_f));
    TiltJacobian {
        d_tilt_d_attitude: Matrix2x3::new(kx * xu.x, kx * xu.y, kx * xu.z, ky * yu.x, ky * yu.y, ky * yu.z),
        d_tilt_d_force: Matrix2x3::new(
            kx * dx_f[0],
            kx * dx_f[1],
            kx * dx_f[2],
            ky * dy_f[0],
            ky * dy_f[1],
            ky * dy_f[2],
        ),
    }
}

/// The spot the camera sees of the station's beam `beam_t` (frame T, direction station →
/// prism, any length) at attitude `R_TS`: `ᶜv = R_SCᵀ·R_TSᵀ·ᵀv` through eqs 1–3.
pub fn spot_from_beam(
    cal: &Calibration,
    r_ts: &Matrix3<f64>,
    beam_t: &Vector3<f64>,
    checks: CameraChecks,
) -> Result<PixelPoint, CameraError> {
    cal.camera()
        .project(&(cal.r_sc().transpose() * r_ts.transpose() * beam_t), checks)
}

/// Derivatives of [`spot_from_beam`]: by δθ, and by the prism position `t` when
/// `beam_t = t` (the beam's length does not matter).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpotJacobian {
    pub d_spot_d_attitude: Matrix2x3<f64>,
    pub d_spot_d_position: Matrix2x3<f64>,
}

pub fn spot_jacobian(
    cal: &Calibration,
    r_ts: &Matrix3<f64>,
    position_t: &Vector3<f64>,
) -> Result<SpotJacobian, CameraError> {
    let m = cal.r_sc().transpose() * r_ts.transpose();
    let j = cal.camera().project_jacobian(&(m * position_t))?.d_pixel_d_beam;
    // R_TSᵀ = R̂ᵀ·(I − [δθ]×): ᶜv = M·(t + t × δθ)
    Ok(SpotJacobian {
        d_spot_d_attitude: j * m * skew(position_t),
        d_spot_d_position: j * m,
    })
}

/// The four attitude constraints of one instant: the station's beam in T, the spot with its
/// covariance, the tilt reading with its covariance and the specific force it senses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeConstraints {
    /// Direction station → prism in T (the prism position will do).
    pub beam_t: Vector3<f64>,
    pub spot: PixelPoint,
    pub spot_covariance_px2: Matrix2<f64>,
    pub tilt: TiltReading,
    pub tilt_covariance_rad2: Matrix2<f64>,
    /// `a + g·ẑ` at the inclinometer (at rest `g·ẑ`).
    pub specific_force_t: Vector3<f64>,
}

/// The least-squares attitude of [`attitude_least_squares`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeSolution {
    pub r_ts: Matrix3<f64>,
    /// Covariance of δθ (rad², frame T).
    pub covariance_rad2: Matrix3<f64>,
    /// Weighted squared residual (χ² with 1 degree of freedom for consistent constraints).
    pub chi2: f64,
    /// ∂δθ/∂(u, v, η, θ): how each constraint moves the solution.
    pub sensitivity: Matrix3x4,
}

pub type Matrix3x4 = nalgebra::Matrix3x4<f64>;

#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum AttitudeError {
    #[error(transparent)]
    Camera(#[from] CameraError),
    #[error("the four constraints do not fix the attitude (singular normal equations)")]
    Singular,
    #[error("the attitude iteration did not converge")]
    NoConvergence,
}

/// Residuals, Jacobian by δθ and weight of the four constraints.
type Linearised = (Vector4<f64>, Matrix4x3<f64>, Matrix4<f64>);

/// The linearised four constraints at attitude `r_ts`: residuals (u, v, η, θ), their Jacobian
/// by δθ and their weight (inverse covariance).
fn linearise(
    cal: &Calibration,
    c: &AttitudeConstraints,
    r_ts: &Matrix3<f64>,
) -> Result<Linearised, AttitudeError> {
    let w_spot = c
        .spot_covariance_px2
        .try_inverse()
        .ok_or(AttitudeError::Singular)?;
    let w_tilt = c
        .tilt_covariance_rad2
        .try_inverse()
        .ok_or(AttitudeError::Singular)?;
    let mut w = Matrix4::zeros();
    w.fixed_view_mut::<2, 2>(0, 0).copy_from(&w_spot);
    w.fixed_view_mut::<2, 2>(2, 2).copy_from(&w_tilt);
    let spot = spot_from_beam(cal, r_ts, &c.beam_t, CameraChecks::NONE)?;
    let tilt = tilt_from_specific_force(r_ts, &c.specific_force_t);
    let residual = Vector4::new(
        c.spot.u_px - spot.u_px,
        c.spot.v_px - spot.v_px,
        c.tilt.eta_rad - tilt.eta_rad,
        c.tilt.theta_rad - tilt.theta_rad,
    );
    let mut h = Matrix4x3::zeros();
    h.fixed_view_mut::<2, 3>(0, 0)
        .copy_from(&spot_jacobian(cal, r_ts, &c.beam_t)?.d_spot_d_attitude);
    h.fixed_view_mut::<2, 3>(2, 0)
        .copy_from(&tilt_jacobian(r_ts, &c.specific_force_t).d_tilt_d_attitude);
    Ok((residual, h, w))
}

/// How biases of (u, v, η, θ) move the least-squares attitude at `r_ts`: `∂δθ/∂(u, v, η, θ)`,
/// and the covariance of δθ the constraints give.
pub fn attitude_sensitivity(
    cal: &Calibration,
    c: &AttitudeConstraints,
    r_ts: &Matrix3<f64>,
) -> Result<(Matrix3x4, Matrix3<f64>), AttitudeError> {
    let (_, h, w) = linearise(cal, c, r_ts)?;
    let covariance = (h.transpose() * w * h)
        .try_inverse()
        .ok_or(AttitudeError::Singular)?;
    Ok((covariance * h.transpose() * w, covariance))
}

/// The attitude that best satisfies the camera's two and the inclinometer's two constraints
/// (Gauss–Newton on δθ from `initial`, weighted by the covariances): the paper's "double
/// pitch" redundancy made a least-squares problem.
pub fn attitude_least_squares(
    cal: &Calibration,
    c: &AttitudeConstraints,
    initial: &Matrix3<f64>,
) -> Result<AttitudeSolution, AttitudeError> {
    let mut r = *initial;
    for _ in 0..20 {
        let (residual, h, w) = linearise(cal, c, &r)?;
        let covariance = (h.transpose() * w * h)
            .try_inverse()
            .ok_or(AttitudeError::Singular)?;
        let sensitivity = covariance * h.transpose() * w;
        let step = sensitivity * residual;
        r = exp_rotation(&step) * r;
        if step.norm() < 1e-12 {
            return Ok(AttitudeSolution {
                r_ts: r,
                covariance_rad2: covariance,
                chi2: (residual.transpose() * w * residual)[0],
                sensitivity,
            });
        }
    }
    Err(AttitudeError::NoConvergence)
}

/// `∂ᶜv-spot/∂δm`: how a small rotation δm (frame S) of the camera mount, `R_SC = Exp(δm)·R̂_SC`,
/// moves the spot of the beam `beam_t` at attitude `r_ts`.
pub fn spot_mount_jacobian(
    cal: &Calibration,
    r_ts: &Matrix3<f64>,
    beam_t: &Vector3<f64>,
) -> Result<Matrix2x3<f64>, CameraError> {
    let beam_s = r_ts.transpose() * beam_t;
    let j = cal
        .camera()
        .project_jacobian(&(cal.r_sc().transpose() * beam_s))?
        .d_pixel_d_beam;
    Ok(j * cal.r_sc().transpose() * skew(&beam_s))
}

/// Residual `measured − predicted` of a tilt pair as a vector.
pub fn tilt_residual(measured: TiltReading, predicted: TiltReading) -> Vector2<f64> {
    Vector2::new(
        measured.eta_rad - predicted.eta_rad,
        measured.theta_rad - predicted.theta_rad,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::{Pose, observe};
    use crate::rotation::{rotation_from_rpy, rpy_from_rotation};
    use proptest::prelude::*;

    fn numeric<const M: usize>(
        f: impl Fn(&Vector3<f64>) -> nalgebra::SVector<f64, M>,
        h: f64,
    ) -> nalgebra::SMatrix<f64, M, 3> {
        let mut j = nalgebra::SMatrix::<f64, M, 3>::zeros();
        for k in 0..3 {
            let mut d = Vector3::zeros();
            d[k] = h;
            j.set_column(k, &((f(&d) - f(&-d)) / (2.0 * h)));
        }
        j
    }

    fn close<const M: usize>(
        a: &nalgebra::SMatrix<f64, M, 3>,
        b: &nalgebra::SMatrix<f64, M, 3>,
        tol: f64,
    ) -> bool {
        (a - b).abs().max() <= tol * (1.0 + b.abs().max())
    }

    proptest! {
        #[test]
        fn exp_and_log_are_inverse(x in -1.5..1.5f64, y in -1.5..1.5f64, z in -1.5..1.5f64) {
            let phi = Vector3::new(x, y, z);
            let r = exp_rotation(&phi);
            prop_assert!((r.determinant() - 1.0).abs() < 1e-12);
            prop_assert!((log_rotation(&r) - phi).norm() < 1e-9);
        }

        #[test]
        fn rpy_jacobian_matches_numeric(roll in -0.3..0.3f64, pitch in -0.3..0.3f64, yaw in -3.0..3.0f64) {
            let r = rotation_from_rpy(roll, pitch, yaw);
            let j = rpy_jacobian(roll, pitch, yaw).unwrap();
            let n = numeric(|d| {
                let (a, b, c) = rpy_from_rotation(&(exp_rotation(d) * r));
                Vector3::new(a - roll, b - pitch, crate::wrap_pi(c - yaw))
            }, 1e-6);
            prop_assert!(close(&j, &n, 1e-6), "{j} vs {n}");
        }

        #[test]
        fn tilt_jacobians_match_numeric(
            roll in -0.2..0.2f64, pitch in -0.2..0.2f64, yaw in -3.0..3.0f64,
            ax in -2.0..2.0f64, ay in -2.0..2.0f64, az in -2.0..2.0f64,
        ) {
            let r = rotation_from_rpy(roll, pitch, yaw);
            let f = Vector3::new(ax, ay, GRAVITY_M_S2 + az);
            let j = tilt_jacobian(&r, &f);
            let t0 = tilt_from_specific_force(&r, &f);
            let by_attitude = numeric(|d| tilt_residual(tilt_from_specific_force(&(exp_rotation(d) * r), &f), t0), 1e-6);
            let by_force = numeric(|d| tilt_residual(tilt_from_specific_force(&r, &(f + d)), t0), 1e-5);
            prop_assert!(close(&j.d_tilt_d_attitude, &by_attitude, 1e-6));
            prop_assert!(close(&j.d_tilt_d_force, &by_force, 1e-6));
        }

        #[test]
        fn spot_jacobians_match_numeric(
            roll in -0.2..0.2f64, pitch in -0.2..0.2f64, dyaw in -0.05..0.05f64,
            x in 5.0..60.0f64, y in -20.0..20.0f64, z in -3.0..3.0f64,
        ) {
            let cal = Calibration::paper();
            let t = Vector3::new(x, y, z);
            let r = rotation_from_rpy(roll, pitch, y.atan2(x) + dyaw);
            let p0 = spot_from_beam(&cal, &r, &t, CameraChecks::NONE).unwrap();
            let px = |p: PixelPoint| Vector2::new(p.u_px - p0.u_px, p.v_px - p0.v_px);
            let j = spot_jacobian(&cal, &r, &t).unwrap();
            let by_attitude = numeric(|d| px(spot_from_beam(&cal, &(exp_rotation(d) * r), &t, CameraChecks::NONE).unwrap()), 1e-7);
            let by_position = numeric(|d| px(spot_from_beam(&cal, &r, &(t + d), CameraChecks::NONE).unwrap()), 1e-5);
            prop_assert!(close(&j.d_spot_d_attitude, &by_attitude, 1e-5), "{} vs {}", j.d_spot_d_attitude, by_attitude);
            prop_assert!(close(&j.d_spot_d_position, &by_position, 1e-5));
        }

        #[test]
        fn least_squares_recovers_the_attitude_and_agrees_with_eq_6_to_10_at_rest(
            roll in -0.2..0.2f64, pitch in -0.2..0.2f64, dyaw in -0.05..0.05f64,
            x in 5.0..60.0f64, y in -20.0..20.0f64,
        ) {
            let cal = Calibration::paper();
            let truth = Pose { position_m: Vector3::new(x, y, 0.4), roll_rad: roll, pitch_rad: pitch, yaw_rad: y.atan2(x) + dyaw };
            let o = observe(&truth, &cal);
            prop_assume!(o.is_ok());
            let o = o.unwrap();
            let c = AttitudeConstraints {
                beam_t: truth.position_m,
                spot: o.spot,
                spot_covariance_px2: Matrix2::identity() * 0.01,
                tilt: o.tilt,
                tilt_covariance_rad2: Matrix2::identity() * 1e-8,
                specific_force_t: Vector3::new(0.0, 0.0, GRAVITY_M_S2),
            };
            let start = rotation_from_rpy(roll + 0.01, pitch - 0.01, truth.yaw_rad + 0.01);
            let s = attitude_least_squares(&cal, &c, &start).unwrap();
            prop_assert!(log_rotation(&(s.r_ts * truth.rotation().transpose())).norm() < 1e-9);
            prop_assert!(s.chi2 < 1e-12);
        }
    }

    #[test]
    fn mount_jacobian_matches_numeric() {
        let cal = Calibration::paper();
        let t: Vector3<f64> = Vector3::new(18.0, 3.0, 0.5);
        let r = rotation_from_rpy(0.05, -0.03, f64::atan2(t.y, t.x) + 0.01);
        let p0 = spot_from_beam(&cal, &r, &t, CameraChecks::NONE).unwrap();
        let j = spot_mount_jacobian(&cal, &r, &t).unwrap();
        let n = numeric(
            |d| {
                let (x, y, z) = rpy_from_rotation(&(exp_rotation(d) * cal.r_sc()));
                let moved = cal
                    .with_mount(crate::CameraMount {
                        theta_x_deg: x.to_degrees(),
                        theta_y_deg: y.to_degrees(),
                        theta_z_deg: z.to_degrees(),
                    })
                    .unwrap();
                let p = spot_from_beam(&moved, &r, &t, CameraChecks::NONE).unwrap();
                Vector2::new(p.u_px - p0.u_px, p.v_px - p0.v_px)
            },
            1e-7,
        );
        assert!(close(&j, &n, 1e-5), "{j} vs {n}");
    }

    #[test]
    fn the_camera_carries_pitch_and_yaw_and_the_tilt_roll() {
        // Beam along X_S: pitch and yaw σ follow the camera (σ/a_x), roll the inclinometer.
        let cal = Calibration::ideal();
        let truth = Pose {
            position_m: Vector3::new(20.0, 0.0, 0.0),
            roll_rad: 0.0,
            pitch_rad: 0.0,
            yaw_rad: 0.0,
        };
        let o = observe(&truth, &cal).unwrap();
        let (sp, st) = (0.05, 0.005f64.to_radians());
        let c = AttitudeConstraints {
            beam_t: truth.position_m,
            spot: o.spot,
            spot_covariance_px2: Matrix2::identity() * sp * sp,
            tilt: o.tilt,
            tilt_covariance_rad2: Matrix2::identity() * st * st,
            specific_force_t: Vector3::new(0.0, 0.0, GRAVITY_M_S2),
        };
        let s = attitude_least_squares(&cal, &c, &truth.rotation()).unwrap();
        let j = rpy_jacobian(0.0, 0.0, 0.0).unwrap();
        let cov = j * s.covariance_rad2 * j.transpose();
        let ax = cal.camera().ax_px;
        assert!(
            (cov[(0, 0)].sqrt() - st).abs() < 1e-3 * st,
            "roll {}",
            cov[(0, 0)].sqrt()
        );
        let camera = sp / ax;
        let pitch = 1.0 / (1.0 / (camera * camera) + 1.0 / (st * st));
        assert!((cov[(1, 1)] - pitch).abs() < 1e-3 * pitch);
        assert!((cov[(2, 2)].sqrt() - camera).abs() < 1e-3 * camera);
    }

    #[test]
    fn lever_arm_of_a_steady_turn_is_centripetal() {
        let (w, r) = (Vector3::new(0.0, 0.0, 2.0), Vector3::new(0.5, 0.0, 0.0));
        let a = lever_arm_acceleration(&w, &Vector3::zeros(), &r);
        assert!((a - Vector3::new(-2.0, 0.0, 0.0)).norm() < 1e-12);
        let a = lever_arm_acceleration(&Vector3::zeros(), &Vector3::new(0.0, 0.0, 1.0), &r);
        assert!((a - Vector3::new(0.0, 0.5, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn level_tilt_is_eq_6_forward_and_acceleration_tilts_it() {
        let r = rotation_from_rpy(0.01, -0.02, 0.3);
        let t = tilt_from_specific_force(&r, &Vector3::new(0.0, 0.0, GRAVITY_M_S2));
        let f = crate::tilt_from_pitch_roll(-0.02, 0.01);
        assert!((t.eta_rad - f.eta_rad).abs() < 1e-12 && (t.theta_rad - f.theta_rad).abs() < 1e-12);
        // 0.001 m/s² along +Y_S (level, yaw 0): θ reads 0.0058° of extra elevation.
        let t = tilt_from_specific_force(&Matrix3::identity(), &Vector3::new(0.0, 0.001, GRAVITY_M_S2));
        assert!((t.theta_rad - 0.001f64.atan2(GRAVITY_M_S2)).abs() < 1e-12);
    }
}
