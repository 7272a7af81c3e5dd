//! Frame T (x north, y east, z up: left-handed) to a right-handed east-north-up frame, for
//! viewers (Foxglove) that assume right-handed frames and would otherwise show T mirrored.

use crate::rotation::{rot_y, rot_z};
use crate::rotation_from_rpy;
use nalgebra::{Matrix3, Matrix6, Rotation3, UnitQuaternion, Vector3};

/// A pose in ENU: position (m) and orientation as a unit quaternion `[x, y, z, w]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnuPose {
    pub position_m: [f64; 3],
    pub quaternion_xyzw: [f64; 4],
}

/// The pose of S in T (position, roll, pitch, yaw) in ENU: swap x and y of positions and
/// conjugate the rotation with that swap (`P·R_TS·P`, a proper rotation again).
pub fn pose_t_to_enu(position_m: [f64; 3], roll_rad: f64, pitch_rad: f64, yaw_rad: f64) -> EnuPose {
    let r = rotation_from_rpy(roll_rad, pitch_rad, yaw_rad);
    let swap = Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(swap * r * swap));
    EnuPose {
        position_m: [position_m[1], position_m[0], position_m[2]],
        quaternion_xyzw: [q.i, q.j, q.k, q.w],
    }
}

/// The Jacobian of [`pose_t_to_enu`] from the Pose's fields (x, y, z in m; roll, pitch, yaw
/// in rad, frame T) to ENU position and a rotation vector δφ about the ENU axes (a small
/// rotation applied on the left, `R' = exp([δφ]×)·R`: ROS's fixed-axis convention).
/// In T, `δφ_T = e_z·δyaw + Rz·e_y·δpitch + Rz·Ry·e_x·δroll`; the axis swap P is a reflection,
/// so `P·exp([w]×)·P = exp(−[P·w]×)` and `δφ_ENU = −P·δφ_T`.
pub fn pose_t_to_enu_jacobian(_roll_rad: f64, pitch_rad: f64, yaw_rad: f64) -> Matrix6<f64> {
    let swap = Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let rz = rot_z(yaw_rad);
    let axes = Matrix3::from_columns(&[
        rz * rot_y(pitch_rad) * Vector3::x(),
        rz * Vector3::y(),
        Vector3::z(),
    ]);
    let mut j = Matrix6::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&swap);
    j.fixed_view_mut::<3, 3>(3, 3).copy_from(&(-swap * axes));
    j
}

/// A Pose's row-major 6×6 covariance (x, y, z, roll, pitch, yaw in T) as the row-major
/// covariance of ENU position and the rotation vector about the ENU axes (ROS
/// `PoseWithCovariance`): `J·Σ·Jᵀ` with [`pose_t_to_enu_jacobian`].
pub fn pose_covariance_t_to_enu(
    roll_rad: f64,
    pitch_rad: f64,
    yaw_rad: f64,
    covariance: &[f64; 36],
) -> [f64; 36] {
    let j = pose_t_to_enu_jacobian(roll_rad, pitch_rad, yaw_rad);
    let sigma = Matrix6::from_row_slice(covariance);
    let enu = j * sigma * j.transpose();
    let mut out = [0.0; 36];
    for r in 0..6 {
        for c in 0..6 {
            out[r * 6 + c] = enu[(r, c)];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attitude::log_rotation;
    use proptest::prelude::*;

    fn enu_matrix(roll: f64, pitch: f64, yaw: f64) -> Matrix3<f64> {
        let q = pose_t_to_enu([0.0; 3], roll, pitch, yaw).quaternion_xyzw;
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]))
            .to_rotation_matrix()
            .into_inner()
    }

    proptest! {
        #[test]
        fn jacobian_matches_a_numeric_one(
            roll in -0.5f64..0.5, pitch in -0.5f64..0.5, yaw in -3.0f64..3.0, k in 0usize..6,
        ) {
            let j = pose_t_to_enu_jacobian(roll, pitch, yaw);
            let h = 1e-6;
            let mut d = [0.0; 6];
            d[k] = h;
            let pos = |x: [f64; 6]| pose_t_to_enu([x[0], x[1], x[2]], x[3], x[4], x[5]).position_m;
            let base = [1.0, 2.0, 3.0, roll, pitch, yaw];
            let moved: [f64; 6] = std::array::from_fn(|i| base[i] + d[i]);
            let (p0, p1) = (pos(base), pos(moved));
            let r0 = enu_matrix(roll, pitch, yaw);
            let r1 = enu_matrix(moved[3], moved[4], moved[5]);
            let phi = log_rotation(&(r1 * r0.transpose()));
            for i in 0..3 {
                prop_assert!(((p1[i] - p0[i]) / h - j[(i, k)]).abs() < 1e-6);
                prop_assert!((phi[i] / h - j[(3 + i, k)]).abs() < 1e-5, "{} {} {}", i, phi[i] / h, j[(3 + i, k)]);
            }
        }
    }

    #[test]
    fn covariance_is_symmetric_and_keeps_the_position_variances_swapped() {
        let mut c = [0.0; 36];
        for (i, s) in [1e-6, 4e-6, 9e-6, 1e-8, 2e-8, 3e-8].iter().enumerate() {
            c[i * 6 + i] = *s;
        }
        c[1] = 5e-7;
        c[6] = 5e-7;
        let e = pose_covariance_t_to_enu(0.01, -0.02, 0.3, &c);
        assert_eq!((e[0], e[7], e[14]), (4e-6, 1e-6, 9e-6));
        for r in 0..6 {
            for col in 0..6 {
                assert!((e[r * 6 + col] - e[col * 6 + r]).abs() < 1e-20);
            }
        }
        // Yaw about T's z is a rotation about ENU's z, of the opposite sense.
        let yaw_only = {
            let mut y = [0.0; 36];
            y[35] = 1e-8;
            pose_covariance_t_to_enu(0.0, 0.0, 0.0, &y)
        };
        assert!((yaw_only[35] - 1e-8).abs() < 1e-22);
    }

    #[test]
    fn north_is_enu_y_and_identity_stays() {
        let p = pose_t_to_enu([20.0, 1.0, 2.0], 0.0, 0.0, 0.0);
        assert_eq!(p.position_m, [1.0, 20.0, 2.0]);
        let q = p.quaternion_xyzw;
        assert!((q[3].abs() - 1.0).abs() < 1e-12, "{q:?}");
    }

    #[test]
    fn result_is_a_unit_quaternion() {
        let q = pose_t_to_enu([0.0; 3], 0.1, -0.2, 0.3).quaternion_xyzw;
        let n: f64 = q.iter().map(|c| c * c).sum();
        assert!((n - 1.0).abs() < 1e-12);
    }
}
