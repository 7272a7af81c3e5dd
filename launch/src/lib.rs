//! tspose as a library: the launcher (a launch file made a [`pipeline`], its processes under a
//! [`supervisor`], the [`monitor`], the [`status`] line and the run [`summary`]) and the
//! sub-commands of the `tspose` binary, each a module with its arguments and entry point.

pub mod bench_bridges;
#[cfg(feature = "genicam")]
pub mod bench_genicam;
pub mod bench_micro;
pub mod bench_scaling;
pub mod cmd_bench;
pub mod cmd_calibrate;
pub mod cmd_doctor;
pub mod cmd_echo;
pub mod cmd_evaluate;
pub mod cmd_faults;
pub mod cmd_montecarlo;
pub mod cmd_pose;
pub mod cmd_run;
pub mod cmd_service;
pub mod cmd_status;
pub mod csv_io;
pub mod eval_plot;
pub mod launchfile;
pub mod monitor;
pub mod pipeline;
pub mod record;
pub mod registry;
pub mod soak;
pub mod stats;
pub mod status;
pub mod summary;
pub mod supervisor;
pub mod systemd;
