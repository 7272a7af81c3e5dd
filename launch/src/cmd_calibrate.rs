//! `tspose calibrate …`.

use anyhow::Result;

use tspose_calibrate::cli;

#[derive(clap::Subcommand)]
pub enum CalibrateCommand {
    /// Level I (section 4.1): camera intrinsics from a rotary-table scan (ROTARY.csv).
    Camera(cli::CameraArgs),
    /// Level II (section 4.2): camera-to-inclinometer rotation and reference point (RIGID.csv).
    Mount(cli::MountArgs),
    /// Section 5.4: reference-point deviations predicted by the 6-DOF pose (VERIFY.csv).
    Verify(cli::VerifyArgs),
    /// Print a calibration file: `ideal` (design values) or `paper` (the paper's means).
    Preset {
        #[arg(value_enum)]
        which: Preset,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum Preset {
    Ideal,
    Paper,
}

/// `tspose sim …`: data for the calibration procedures.
#[derive(clap::Subcommand)]
pub enum SimCommand {
    /// The level-I rotary-table scan (15 × 13 positions) of a simulated sensor.
    RotaryTable(cli::RotaryTableArgs),
    /// Level-II rigid-bar poses (and verification poses) of a simulated sensor.
    RigidBody(cli::RigidBodyArgs),
}

pub fn run_sim(cmd: &SimCommand) -> Result<()> {
    match cmd {
        SimCommand::RotaryTable(a) => cli::run_rotary_table(a),
        SimCommand::RigidBody(a) => cli::run_rigid_body(a),
    }
}

pub fn run(cmd: &CalibrateCommand) -> Result<()> {
    match cmd {
        CalibrateCommand::Camera(a) => cli::run_camera(a)?,
        CalibrateCommand::Mount(a) => cli::run_mount(a)?,
        CalibrateCommand::Verify(a) => cli::run_verify(a)?,
        CalibrateCommand::Preset { which } => {
            let cal = match which {
                Preset::Ideal => tspose_model::Calibration::ideal(),
                Preset::Paper => tspose_model::Calibration::paper(),
            };
            print!("{}", cal.to_toml_string());
        }
    }
    Ok(())
}
