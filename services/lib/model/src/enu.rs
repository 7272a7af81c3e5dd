//! Frame T (x north, y east, z up: left-handed) to a right-handed east-north-up frame, for
//! viewers (Foxglove) that assume right-handed frames and would otherwise show T mirrored.

use crate::rotation_from_rpy;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion};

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

#[cfg(test)]
mod tests {
    use super::*;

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
