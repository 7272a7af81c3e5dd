//! The `tspose` command: parses the command line and dispatches to the library.

use clap::{Parser, Subcommand};
use tspose::{
    cmd_bench, cmd_calibrate, cmd_doctor, cmd_echo, cmd_evaluate, cmd_faults, cmd_montecarlo, cmd_pose,
    cmd_run, cmd_service, cmd_status, record,
};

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
    /// Simulated calibration data (rotary table, rigid bar).
    #[command(subcommand)]
    Sim(cmd_calibrate::SimCommand),
    /// Run a pipeline: every service of a launch file in its own process.
    Run(cmd_run::RunArgs),
    /// Run a scenario once with every alignment policy and compare them against truth.
    Evaluate(cmd_evaluate::EvaluateArgs),
    /// The fault matrix: a moving scenario with one fault at a time, scored against truth.
    Faults(cmd_faults::FaultsArgs),
    /// Print the messages of a topic of a running pipeline.
    Echo(cmd_echo::EchoArgs),
    /// Per-stage latency, rates and losses of a running pipeline, refreshed each second.
    Monitor(cmd_echo::MonitorArgs),
    /// The health of every service of a running pipeline (its `health` topic).
    Status(cmd_status::StatusArgs),
    /// Record an instance's topics to MCAP.
    Record(record::RecordArgs),
    /// Replay a recording's acquisition streams (frames, tilt, station) into an instance.
    Replay(record::ReplayArgs),
    /// Load and latency benchmarks on replayed streams, frame hop, spot detection.
    Bench(cmd_bench::BenchArgs),
    /// Check a launch file's devices and the system without starting the pipeline.
    Doctor(cmd_doctor::DoctorArgs),
    /// Run one service (started by `tspose run`).
    #[command(hide = true)]
    Service(cmd_service::ServiceArgs),
}

fn main() -> std::process::ExitCode {
    tspose_node::init_tracing();
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Pose(args) => cmd_pose::run(args),
        Command::Montecarlo(cmd) => cmd_montecarlo::run(cmd),
        Command::Calibrate(cmd) => cmd_calibrate::run(cmd),
        Command::Sim(cmd) => cmd_calibrate::run_sim(cmd),
        Command::Run(args) => cmd_run::run(args),
        Command::Evaluate(args) => cmd_evaluate::run(args),
        Command::Faults(args) => cmd_faults::run(args),
        Command::Echo(args) => cmd_echo::echo(args),
        Command::Monitor(args) => cmd_echo::monitor(args),
        Command::Status(args) => cmd_status::run(args),
        Command::Record(args) => record::record(args),
        Command::Replay(args) => record::replay(args),
        Command::Bench(args) => cmd_bench::run(args),
        Command::Doctor(args) => cmd_doctor::run(args),
        Command::Service(args) => cmd_service::run(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
