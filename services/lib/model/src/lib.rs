//! The measurement model of Gao, Lin, Yang and Zhu, *Development and calibration of an
//! accurate 6-degree-of-freedom measurement system with total station*, Meas. Sci. Technol.
//! 27 (2016) 125103: total station (Hz, V, d) + camera spot (u′, v′) + inclinometer (η, θ)
//! → position and roll/pitch/yaw of the target sensor.
//!
//! Pure functions on plain values: no IPC, no threads, no files (the TOML text of a
//! calibration is parsed here, reading it from disk is the caller's business).

pub mod attitude;
pub mod calibration;
pub mod camera;
pub mod domain;
pub mod enu;
pub mod inclinometer;
pub mod pose;
pub mod rotation;
pub mod station;

pub use attitude::{
    AttitudeConstraints, AttitudeError, AttitudeSolution, GRAVITY_M_S2, attitude_least_squares,
    attitude_sensitivity, exp_rotation, lever_arm_acceleration, log_rotation, rpy_jacobian, skew,
    spot_from_beam, spot_jacobian, spot_mount_jacobian, tilt_from_specific_force, tilt_jacobian,
};
pub use calibration::{
    Calibration, CalibrationError, CameraMount, InclinometerConfig, NoiseSection, ReferencePoint,
    UncertaintySection,
};
pub use camera::{CameraChecks, CameraError, CameraIntrinsics, PixelPoint, ProjectionJacobian};
pub use domain::OutOfDomain;
pub use inclinometer::{
    MAX_ABS_TILT_RAD, TiltError, TiltReading, pitch_roll_from_tilt, tilt_from_pitch_roll,
};
pub use nalgebra;
pub use pose::{
    ModelChecks, ObserveError, Pose, PoseError, PoseSolution, RawObservation, observe, observe_with,
    solve_pose, solve_pose_with, yaw_from_beams,
};
pub use rotation::{
    pitch_roll_matrix, rot_x, rot_y, rot_z, rotation_from_rpy, rotation_from_rpy_partials, rpy_from_rotation,
    wrap_pi,
};
pub use station::{
    MAX_ABS_HZ_RAD, MAX_SLOPE_DISTANCE_M, MAX_ZENITH_RAD, MIN_SLOPE_DISTANCE_M, StationMeasurement,
};
