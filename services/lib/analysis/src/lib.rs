//! Section 5.1 of the paper: Monte Carlo analysis of the yaw uncertainty caused by spot noise
//! (fig 7) and by inclinometer noise (fig 6), plus the number lists and plots of the CLI.

pub mod list;
pub mod montecarlo;
pub mod plot;

pub use list::{ListError, parse_list};
pub use montecarlo::{InclinometerCell, McSummary, SpotPoint, inclinometer_yaw_sigma, spot_yaw_sigma};
