//! The `tspose` command.

mod cmd_calibrate;
mod cmd_montecarlo;
mod cmd_pose;
mod csv_io;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "tspose",
    version,
    about = "6-DOF pose from a total station, a camera target and an inclinometer"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Offline poses from logged raw observations (CSV in, CSV out).
    Pose(cmd_pose::PoseArgs),
    /// The paper's section 5.1 Monte Carlo analyses (figs 6 and 7).
    #[command(subcommand)]
    Montecarlo(cmd_montecarlo::MontecarloCommand),
    /// Calibration files: presets, level I (camera), level II (mount), verification.
    #[command(subcommand)]
    Calibrate(cmd_calibrate::CalibrateCommand),
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

fn main() -> std::process::ExitCode {
    init_tracing();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Pose(args) => cmd_pose::run(args),
        Command::Montecarlo(cmd) => cmd_montecarlo::run(cmd),
        Command::Calibrate(cmd) => cmd_calibrate::run(cmd),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
