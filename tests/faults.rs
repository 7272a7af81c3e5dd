//! `tspose faults --quick --only …`: a device clock stepping forward and a short lock loss
//! on the 1 m/s line leave no unflagged pose outside its covariance, and the poses recover; so
//! do a SIGKILL of the fusion and a recorder on a full disk beside the pipeline.

mod common;
use std::ffi::OsStr;

fn faults_quick(only: &str, tag: &str) -> (serde_json::Value, String) {
    let launch = common::launch("dynamic.toml");
    let rest = ["--quick", "--only", only];
    let args: Vec<&OsStr> = ["faults", "--launch"]
        .iter()
        .map(OsStr::new)
        .chain([launch.as_os_str()])
        .chain(rest.iter().map(OsStr::new))
        .collect();
    common::run_with_json(&args, tag)
}

/// Every row of the matrix has no unflagged pose beyond 5σ and recovers within its limit (3 s
/// after a SIGKILL, 1 s after a sensor fault); `check` sees each row besides.
fn each_row_holds(j: &serde_json::Value, table: &str, mut check: impl FnMut(&str, &serde_json::Value)) {
    let rows = j["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 4, "{table}");
    for r in rows {
        let (fault, policy) = (r["fault"].as_str().unwrap(), r["policy"].as_str().unwrap());
        assert_eq!(
            r["beyond_5sigma_unflagged"].as_u64(),
            Some(0),
            "{fault} {policy}: {table}"
        );
        let limit_ms = if fault.starts_with("sigkill_") {
            3000.0
        } else {
            1000.0
        };
        let recovery = r["recovery_ms"].as_f64();
        assert!(
            recovery.is_some_and(|ms| ms <= limit_ms),
            "{fault} {policy}: {table}"
        );
        check(fault, r);
    }
}

#[test]
fn a_killed_fusion_recovers_in_3_s_and_a_full_disk_stops_only_the_recorder() {
    let (j, table) = faults_quick("sigkill_fusion,recorder_disk_full", "faults-kill");
    each_row_holds(&j, &table, |fault, r| {
        if fault == "recorder_disk_full" {
            // The pipeline did not notice; the recorder said why it stopped, and what it wrote
            // is readable.
            assert_eq!(r["lost"].as_u64(), Some(0), "{table}");
            let beside = r["beside"].as_str().unwrap();
            assert!(
                beside.contains("File too large") && beside.contains("readable"),
                "{beside}"
            );
        }
    });
}

#[test]
fn a_clock_step_and_a_lock_loss_leave_no_unflagged_pose_beyond_5_sigma() {
    let (j, table) = faults_quick("clock_step_forward,station_lock_loss_0.5s", "faults");
    each_row_holds(&j, &table, |fault, r| {
        assert!(r["unflagged"].as_u64().unwrap() > 200, "{fault}: {table}");
    });
    assert_eq!(j["not_run"].as_array().unwrap().len(), 0);
}
