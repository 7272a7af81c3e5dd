//! The two calibration levels of Gao et al. 2016 (section 4) with uncertainties, their
//! simulators (section 5.2 and 5.3 set-ups) and the section 5.4 verification.
//!
//! - Level I ([`camera`]): camera intrinsics from a rotary-table scan, eqs 11–14.
//! - Level II ([`mount`]): R_SC and the reference point ˢp_r from a rigid bar, eqs 15–25.
//! - [`verify`]: the reference point predicted by the 6-DOF pose against the station.
//! - [`sim`]: deterministic simulated data; [`data`]: the CSV files; [`plot`]: residual SVG;
//!   [`report`]: the JSON report; [`cli`]: the `tspose calibrate …` / `tspose sim …` glue.
//!
//! Every model equation comes from `tspose_model`; this crate only fits and simulates.

// `!(x > 0.0)` is deliberate: it rejects NaN too.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod camera;
pub mod cli;
pub mod data;
pub mod mount;
pub mod plot;
pub mod report;
pub mod sim;
pub mod verify;

pub use camera::{
    CAMERA_PARAMETERS, CameraOptions, RotaryTableSetup, TableOrientation, calibrate_camera, predicted_spot,
    table_rotation,
};
pub use data::{DataError, RigidRow, RotaryRow};
pub use mount::{
    InstrumentNoise, MOUNT_PARAMETERS, MountOptions, NoiseGroup, VceStatistics, Weighting, calibrate_mount,
    eq25_covariance_m2, eq25_group_covariances_m2, eq25_residual_m, linear_mount_estimate, vce_statistics,
};
pub use plot::plot_residuals_svg;
pub use report::{NoiseGroupEstimate, NoiseKeys, NoiseReport, ParameterEstimate, Report};
pub use sim::{
    RigidBodyScene, RotaryNoise, RotaryTableTruth, SimError, simulate_rigid_body, simulate_rotary_table,
};
pub use verify::{Ablation, Verification, verify};

/// Why a calibration or verification cannot be done.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    #[error("too few usable rows: {used} for {parameters} parameters")]
    TooFewRows { used: usize, parameters: usize },
    #[error("data row {index} (0-based): {problem}")]
    Row { index: usize, problem: String },
    #[error("the fit failed: {0}")]
    Fit(String),
    #[error("the data do not determine every parameter (rank-deficient Jacobian)")]
    RankDeficient,
    #[error("the calibration has no [reference_point] (ˢp_r): run level II first")]
    NoReferencePoint,
    #[error(transparent)]
    Calibration(#[from] tspose_model::CalibrationError),
}
