//! `tspose calibrate …`.

use anyhow::Result;

#[derive(clap::Subcommand)]
pub enum CalibrateCommand {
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

pub fn run(cmd: &CalibrateCommand) -> Result<()> {
    match cmd {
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
