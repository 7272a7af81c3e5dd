//! `tspose faults --quick --only …`: a device clock stepping forward and a short lock loss
//! on the 1 m/s line leave no unflagged pose outside its covariance, and the poses recover.

mod common;
use std::ffi::OsStr;

#[test]
fn a_clock_step_and_a_lock_loss_leave_no_unflagged_pose_beyond_5_sigma() {
    let launch = common::launch("dynamic.toml");
    let args: Vec<&OsStr> = ["faults", "--launch"]
        .iter()
        .map(OsStr::new)
        .chain([launch.as_os_str()])
        .chain(
            ["--quick", "--only", "clock_step_forward,station_lock_loss_0.5s"]
                .iter()
                .map(OsStr::new),
        )
        .collect();
    let (j, table) = common::run_with_json(&args, "faults");
    let rows = j["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 4, "{table}");
    for r in rows {
        let (fault, policy) = (r["fault"].as_str().unwrap(), r["policy"].as_str().unwrap());
        assert!(
            r["unflagged"].as_u64().unwrap() > 200,
            "{fault} {policy}: {table}"
        );
        assert_eq!(
            r["beyond_5sigma_unflagged"].as_u64(),
            Some(0),
            "{fault} {policy}: {table}"
        );
        let recovery = r["recovery_ms"].as_f64();
        assert!(
            recovery.is_some_and(|ms| ms <= 1000.0),
            "{fault} {policy}: {table}"
        );
    }
    assert_eq!(j["not_run"].as_array().unwrap().len(), 8);
}
