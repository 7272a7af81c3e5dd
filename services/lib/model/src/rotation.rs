//! Rotations in the paper's convention: X-Y-Z fixed angles, `R = Rz(α)·Ry(β)·Rx(γ)` (eq 5).
//!
//! All frames of the paper are left-handed; the matrices stay proper rotations (det +1) and
//! are used unchanged, only the sense of positive angles differs from the right-handed habit.

use nalgebra::Matrix3;

/// Rotation about X: `[[1,0,0],[0,c,-s],[0,s,c]]`.
pub fn rot_x(angle_rad: f64) -> Matrix3<f64> {
    let (s, c) = angle_rad.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

/// Rotation about Y: `[[c,0,s],[0,1,0],[-s,0,c]]`.
pub fn rot_y(angle_rad: f64) -> Matrix3<f64> {
    let (s, c) = angle_rad.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

/// Rotation about Z: `[[c,-s,0],[s,c,0],[0,0,1]]`.
pub fn rot_z(angle_rad: f64) -> Matrix3<f64> {
    let (s, c) = angle_rad.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// `Ry(β)·Rx(γ)` written out: the levelling part of eq 5 (the matrix of eqs 9 and 16).
pub fn pitch_roll_matrix(pitch_rad: f64, roll_rad: f64) -> Matrix3<f64> {
    let (sb, cb) = pitch_rad.sin_cos();
    let (sg, cg) = roll_rad.sin_cos();
    Matrix3::new(cb, sb * sg, sb * cg, 0.0, cg, -sg, -sb, cb * sg, cb * cg)
}

/// eq 5: `R_TS = Rz(α)·Ry(β)·Rx(γ)` from roll γ, pitch β, yaw α.
pub fn rotation_from_rpy(roll_rad: f64, pitch_rad: f64, yaw_rad: f64) -> Matrix3<f64> {
    rot_z(yaw_rad) * pitch_roll_matrix(pitch_rad, roll_rad)
}

fn d_rot_x(angle_rad: f64) -> Matrix3<f64> {
    let (s, c) = angle_rad.sin_cos();
    Matrix3::new(0.0, 0.0, 0.0, 0.0, -s, -c, 0.0, c, -s)
}

fn d_rot_y(angle_rad: f64) -> Matrix3<f64> {
    let (s, c) = angle_rad.sin_cos();
    Matrix3::new(-s, 0.0, c, 0.0, 0.0, 0.0, -c, 0.0, -s)
}

fn d_rot_z(angle_rad: f64) -> Matrix3<f64> {
    let (s, c) = angle_rad.sin_cos();
    Matrix3::new(-s, -c, 0.0, c, -s, 0.0, 0.0, 0.0, 0.0)
}

/// Partial derivatives of eq 5's `Rz(α)·Ry(β)·Rx(γ)` by roll γ, pitch β and yaw α (in that
/// order), for Jacobians of fits that parameterise a rotation by these angles.
pub fn rotation_from_rpy_partials(roll_rad: f64, pitch_rad: f64, yaw_rad: f64) -> [Matrix3<f64>; 3] {
    let (rx, ry, rz) = (rot_x(roll_rad), rot_y(pitch_rad), rot_z(yaw_rad));
    [
        rz * ry * d_rot_x(roll_rad),
        rz * d_rot_y(pitch_rad) * rx,
        d_rot_z(yaw_rad) * ry * rx,
    ]
}

/// Inverse of eq 5 for a proper rotation: `(roll, pitch, yaw)` with pitch in [−π/2, π/2].
pub fn rpy_from_rotation(r: &Matrix3<f64>) -> (f64, f64, f64) {
    let pitch = (-r[(2, 0)]).atan2(r[(0, 0)].hypot(r[(1, 0)]));
    let roll = r[(2, 1)].atan2(r[(2, 2)]);
    let yaw = r[(1, 0)].atan2(r[(0, 0)]);
    (roll, pitch, yaw)
}

/// Wraps an angle into (−π, π].
pub fn wrap_pi(angle_rad: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let mut a = angle_rad % two_pi;
    if a <= -std::f64::consts::PI {
        a += two_pi;
    } else if a > std::f64::consts::PI {
        a -= two_pi;
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn positive_pitch_tips_x_down() {
        let r = rotation_from_rpy(0.0, 10f64.to_radians(), 0.0);
        let x = r * Vector3::x();
        assert!((x.z + 10f64.to_radians().sin()).abs() < 1e-15);
    }

    #[test]
    fn pitch_roll_matrix_is_ry_rx() {
        let m = pitch_roll_matrix(0.3, -0.2);
        assert!((m - rot_y(0.3) * rot_x(-0.2)).norm() < 1e-15);
    }

    #[test]
    fn rpy_round_trip_and_proper() {
        for &(g, b, a) in &[
            (0.1, -0.2, 3.0),
            (-0.26, 0.26, -3.1),
            (0.0, 0.0, 0.0),
            (1.0, 1.2, -0.5),
        ] {
            let r = rotation_from_rpy(g, b, a);
            assert!((r.determinant() - 1.0).abs() < 1e-14);
            let (g2, b2, a2) = rpy_from_rotation(&r);
            assert!((g - g2).abs() < 1e-13 && (b - b2).abs() < 1e-13 && (a - a2).abs() < 1e-13);
        }
    }

    #[test]
    fn nominal_mount_matrix() {
        let r = rotation_from_rpy((-90f64).to_radians(), 0.0, (-90f64).to_radians());
        let expected = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        assert!((r - expected).norm() < 1e-15, "{r}");
    }

    #[test]
    fn rpy_partials_match_central_differences() {
        let (g, b, a) = (0.3, -0.2, 1.9);
        let partials = rotation_from_rpy_partials(g, b, a);
        let h = 1e-6;
        let numeric = [
            (rotation_from_rpy(g + h, b, a) - rotation_from_rpy(g - h, b, a)) / (2.0 * h),
            (rotation_from_rpy(g, b + h, a) - rotation_from_rpy(g, b - h, a)) / (2.0 * h),
            (rotation_from_rpy(g, b, a + h) - rotation_from_rpy(g, b, a - h)) / (2.0 * h),
        ];
        for (analytic, numeric) in partials.iter().zip(numeric.iter()) {
            assert!((analytic - numeric).norm() < 1e-9, "{analytic} vs {numeric}");
        }
    }

    #[test]
    fn wrap() {
        assert!((wrap_pi(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_pi(-0.5) + 0.5).abs() < 1e-15);
    }
}
