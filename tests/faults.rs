//! `tspose faults --quick --only …`: a device clock stepping forward and a short lock loss
//! on the 1 m/s line leave no unflagged pose outside its covariance, and the poses recover.

use std::path::Path;
use std::process::Command;

#[test]
fn a_clock_step_and_a_lock_loss_leave_no_unflagged_pose_beyond_5_sigma() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let json = std::env::temp_dir().join(format!("tspose-faults-{}.json", std::process::id()));
    let out = Command::new(env!("CARGO_BIN_EXE_tspose"))
        .arg("faults")
        .arg("--launch")
        .arg(root.join("dynamic.toml"))
        .args([
            "--quick",
            "--only",
            "clock_step_forward,station_lock_loss_0.5s",
            "--instance",
            &format!("t-faults-{}", std::process::id()),
            "--json",
        ])
        .arg(&json)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let table = String::from_utf8_lossy(&out.stdout);
    let j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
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
    assert_eq!(j["not_run"].as_array().unwrap().len(), 9);
    std::fs::remove_file(&json).ok();
}
