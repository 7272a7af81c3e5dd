//! The Monte Carlo simulations of section 5.1: t = (15 m, 0, 0), yaw 0, ideal calibration,
//! zero-mean Gaussian noise on each image axis (fig 7) or each inclinometer axis (fig 6).
//! The field-of-view rule, the image bounds and the configured tilt range are off; eq 6's own
//! domain is still checked and failed trials are counted.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use tspose_model::nalgebra::Vector3;
use tspose_model::{Calibration, ModelChecks, Pose, RawObservation, observe_with, solve_pose_with};

/// Standard deviation and mean of the successful trials, and how many failed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct McSummary {
    pub yaw_sigma_deg: f64,
    pub yaw_mean_deg: f64,
    pub ok: usize,
    pub failed: usize,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpotPoint {
    pub sigma_px: f64,
    pub summary: McSummary,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InclinometerCell {
    pub roll_deg: f64,
    pub pitch_deg: f64,
    pub summary: McSummary,
}

fn section_5_1_pose(roll_deg: f64, pitch_deg: f64) -> Pose {
    Pose {
        position_m: Vector3::new(15.0, 0.0, 0.0),
        roll_rad: roll_deg.to_radians(),
        pitch_rad: pitch_deg.to_radians(),
        yaw_rad: 0.0,
    }
}

/// One independent random stream per analysis point, so the result does not depend on how
/// the points are shared between threads.
fn rng_for(seed: u64, index: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index as u64);
    rng
}

fn run_trials(
    truth: &RawObservation,
    cal: &Calibration,
    trials: usize,
    mut perturb: impl FnMut(&mut RawObservation),
) -> McSummary {
    let mut yaws = Vec::with_capacity(trials);
    for _ in 0..trials {
        let mut obs = *truth;
        perturb(&mut obs);
        if let Ok(s) = solve_pose_with(&obs, cal, ModelChecks::ANALYSIS) {
            yaws.push(tspose_model::wrap_pi(s.pose.yaw_rad).to_degrees());
        }
    }
    let ok = yaws.len();
    let mean = yaws.iter().sum::<f64>() / ok.max(1) as f64;
    let var = yaws.iter().map(|y| (y - mean).powi(2)).sum::<f64>() / (ok.max(2) - 1) as f64;
    McSummary {
        yaw_sigma_deg: if ok >= 2 { var.sqrt() } else { f64::NAN },
        yaw_mean_deg: mean,
        ok,
        failed: trials - ok,
    }
}

/// Runs `f` over `items` on all cores, keeping the input order.
fn par_map<T: Sync, R: Send>(items: &[T], f: impl Fn(usize, &T) -> R + Sync) -> Vec<R> {
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(items.len().max(1));
    let chunk = items.len().div_ceil(threads.max(1)).max(1);
    std::thread::scope(|scope| {
        let handles: Vec<_> = items
            .chunks(chunk)
            .enumerate()
            .map(|(c, part)| {
                let f = &f;
                scope.spawn(move || {
                    part.iter()
                        .enumerate()
                        .map(|(i, x)| f(c * chunk + i, x))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect()
    })
}

/// Fig 7: yaw σ against spot noise σ (pixels, per image axis), level sensor.
pub fn spot_yaw_sigma(sigmas_px: &[f64], trials: usize, seed: u64) -> Vec<SpotPoint> {
    let cal = Calibration::ideal();
    let Ok(truth) = observe_with(&section_5_1_pose(0.0, 0.0), &cal, ModelChecks::ANALYSIS) else {
        unreachable!("the section 5.1 pose is observable")
    };
    par_map(sigmas_px, |i, &sigma_px| {
        let mut rng = rng_for(seed, i);
        let noise = Normal::new(0.0, sigma_px.abs()).unwrap_or_else(|_| unreachable!("finite σ"));
        let summary = run_trials(&truth, &cal, trials, |o| {
            o.spot.u_px += noise.sample(&mut rng);
            o.spot.v_px += noise.sample(&mut rng);
        });
        SpotPoint { sigma_px, summary }
    })
}

/// Fig 6: yaw σ over a grid of roll × pitch, noise σ (degrees) on η and θ.
pub fn inclinometer_yaw_sigma(
    rolls_deg: &[f64],
    pitches_deg: &[f64],
    sigma_deg: f64,
    trials: usize,
    seed: u64,
    progress: &(dyn Fn() + Sync),
) -> Vec<InclinometerCell> {
    let cal = Calibration::ideal();
    let cells: Vec<(f64, f64)> = rolls_deg
        .iter()
        .flat_map(|&r| pitches_deg.iter().map(move |&p| (r, p)))
        .collect();
    let noise = Normal::new(0.0, sigma_deg.abs().to_radians()).unwrap_or_else(|_| unreachable!("finite σ"));
    par_map(&cells, |i, &(roll_deg, pitch_deg)| {
        let summary = match observe_with(
            &section_5_1_pose(roll_deg, pitch_deg),
            &cal,
            ModelChecks::ANALYSIS,
        ) {
            Ok(truth) => {
                let mut rng = rng_for(seed, i);
                run_trials(&truth, &cal, trials, |o| {
                    o.tilt.eta_rad += noise.sample(&mut rng);
                    o.tilt.theta_rad += noise.sample(&mut rng);
                })
            }
            Err(_) => McSummary {
                yaw_sigma_deg: f64::NAN,
                yaw_mean_deg: f64::NAN,
                ok: 0,
                failed: trials,
            },
        };
        progress();
        InclinometerCell {
            roll_deg,
            pitch_deg,
            summary,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spot_noise_gives_sigma_over_ax() {
        let pts = spot_yaw_sigma(&[0.5, 1.0], 20_000, 7);
        let model = (0.5 / Calibration::ideal().camera().ax_px).to_degrees();
        let s = pts[0].summary.yaw_sigma_deg;
        assert!((s / model - 1.0).abs() < 0.03, "{s} vs {model}");
        let ratio = pts[1].summary.yaw_sigma_deg / s;
        assert!((ratio - 2.0).abs() < 0.08, "{ratio}");
        assert_eq!(pts[0].summary.failed, 0);
    }

    #[test]
    fn inclinometer_noise_grows_with_pitch() {
        let cells = inclinometer_yaw_sigma(&[0.0], &[0.0, 15.0], 0.005, 20_000, 3, &|| {});
        assert!(cells[0].summary.yaw_sigma_deg < 1e-4, "{:?}", cells[0]);
        let expected = 0.005 * 15f64.to_radians().tan();
        let s = cells[1].summary.yaw_sigma_deg;
        assert!((s / expected - 1.0).abs() < 0.05, "{s} vs {expected}");
    }

    #[test]
    fn same_seed_same_result() {
        let a = spot_yaw_sigma(&[0.3, 0.7, 0.9], 500, 11);
        let b = spot_yaw_sigma(&[0.3, 0.7, 0.9], 500, 11);
        assert_eq!(a, b);
        let c = spot_yaw_sigma(&[0.3], 500, 11);
        assert_eq!(a[0], c[0]);
    }
}
