//! `tspose evaluate launch/dynamic.toml`: one run, three fusion processes (one per policy) on
//! the same inputs, errors against the simulator's truth.

mod common;
use std::ffi::OsStr;

#[test]
fn interpolation_beats_the_naive_baseline_on_a_moving_target() {
    let launch = common::launch("dynamic.toml");
    let args: Vec<&OsStr> = [OsStr::new("evaluate"), launch.as_os_str()]
        .into_iter()
        .chain(
            [
                "--duration",
                "4",
                // Under load the estimator can restart while the clock mappings settle (a slow CI
                // machine: at 1.5 s, its roll σ above the limit until 2.8 s).
                "--warmup",
                "3",
            ]
            .iter()
            .map(OsStr::new),
        )
        .collect();
    let (r, table) = common::run_with_json(&args, "eval");
    assert!(
        table.contains("interpolate") && table.contains("position RMS ratio"),
        "{table}"
    );
    for policy in [
        "latest",
        "interpolate",
        "extrapolate",
        "estimate",
        "estimate_smoothed",
    ] {
        for key in ["end_to_end_p99_us", "poses", "flagged", "unflagged_share"] {
            assert!(r[policy][key].as_f64().is_some(), "{policy}.{key} in {r}");
        }
        // `latest` may have no unflagged pose on a moving target (its covariance says so).
        if policy == "latest" {
            continue;
        }
        for key in ["position_rms_mm", "roll_rms_deg", "pitch_rms_deg", "yaw_rms_deg"] {
            assert!(r[policy][key].as_f64().is_some(), "{policy}.{key} in {r}");
        }
        for key in [
            "unflagged_share",
            "nees_outliers_unflagged",
            "nees_outliers_unflagged_count",
            "beyond_5sigma_unflagged",
        ] {
            assert!(r[policy][key].as_f64().is_some(), "{policy}.{key} in {r}");
        }
        for dof in ["x", "y", "z", "roll", "pitch", "yaw"] {
            let c = &r[policy]["consistency"][dof];
            assert!(
                c["coverage_3sigma"].as_f64().is_some(),
                "{policy}.consistency.{dof} in {r}"
            );
            assert!(
                c.get("normalised_rms").is_some(),
                "{policy}.consistency.{dof} in {r}"
            );
        }
    }
    let i = &r["interpolate"];
    assert!(i["position_rms_mm"].as_f64().unwrap() < 1.5, "{i}");
    assert!(i["yaw_rms_deg"].as_f64().unwrap() < 0.01, "{i}");
    assert!(
        i["roll_rms_deg"].as_f64().unwrap() < 0.01 && i["pitch_rms_deg"].as_f64().unwrap() < 0.01,
        "{i}"
    );
    assert!(
        r["position_ratio_latest_over_interpolate"].as_f64().unwrap() > 20.0,
        "{r}"
    );
    let e = &r["estimate"];
    assert!(e["unflagged_share"].as_f64().unwrap() > 0.9, "{e}");
    assert_eq!(e["beyond_5sigma_unflagged"].as_u64(), Some(0), "{e}");
    assert!(e["position_rms_mm"].as_f64().unwrap() < 1.0, "{e}");
    assert!(e["roll_rms_deg"].as_f64().unwrap() < 0.01, "{e}");
    assert!(e["yaw_rms_deg"].as_f64().unwrap() < 0.002, "{e}");
    assert!(
        r["extrapolate"]["position_rms_mm"].as_f64().unwrap() < 5.0,
        "{}",
        r["extrapolate"]
    );
}
