//! The simulated world every service can be driven by: a scene (TOML) with the station at the
//! origin, the sensor's trajectory and orientation, the true calibration it is rendered with,
//! and models of the three instruments. Deterministic: the same seed gives the same samples,
//! and the ground truth at any instant is a pure function of the scene.

pub mod emulators;
pub mod render;
pub mod scene;
pub mod sensors;
pub mod sources;
pub mod stream;
pub mod trajectory;

pub use render::{FrameRenderer, RenderedSpot};
pub use scene::{
    CalibrationErrorSim, CalibrationOffsets, CalibrationSource, CameraFaults, CameraSim, ClockStep,
    DeviceClockSim, DeviceFaults, FaultInterval, Faults, InclinometerSim, Scene, SceneError, StationSim,
    TransportSim,
};
pub use sensors::{Schedule, SimStationSample, SimTiltSample, sample_rng};
pub use sources::{SimFrameSource, SimStationSource, SimTiltSource};
pub use trajectory::{Oscillation, Trajectory, TruthState};
