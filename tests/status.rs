//! `tspose status` on a running pipeline: every service's health message (state, rates
//! against the expected ones, clock mapping, last error), here with the demo's inclinometer
//! pointed at a serial port that does not exist.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn status_shows_every_service_and_names_a_broken_port() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let demo = std::fs::read_to_string(root.join("demo.toml")).unwrap();
    let sim = r#"config = { source = "sim", clock = { device_clock = true, min_delay_ms = 5.0 } }"#;
    assert!(demo.contains(sim), "the demo's inclinometer config");
    let broken = demo.replacen(
        sim,
        r#"config = { source = "hca", clock = { min_delay_ms = 1.0 }, hca = { port = "/nonexistent/tspose-tty" } }"#,
        1,
    );
    let dir = std::env::temp_dir().join(format!("tspose-status-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("calibration")).unwrap();
    std::fs::copy(
        root.join("calibration/paper.toml"),
        dir.join("calibration/paper.toml"),
    )
    .unwrap();
    std::fs::write(dir.join("broken.toml"), broken).unwrap();
    let instance = format!("t-status-{}", std::process::id());
    let mut run = Command::new(env!("CARGO_BIN_EXE_tspose"))
        .args(["run", "--quiet", "--duration", "60", "--instance", &instance])
        .arg(dir.join("broken.toml"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Every service sends its health once a second: poll until all five are there.
    let t0 = Instant::now();
    let rows = loop {
        let out = Command::new(env!("CARGO_BIN_EXE_tspose"))
            .args(["status", "--json", "--instance", &instance])
            .output()
            .unwrap();
        if out.status.success() {
            let rows: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
            let n = rows.as_array().map_or(0, Vec::len);
            let station_up = rows
                .as_array()
                .unwrap()
                .iter()
                .any(|r| r["service"] == "station" && r["output_rate_hz"].as_f64().unwrap_or(0.0) > 0.0);
            if n == 5 && station_up {
                break rows;
            }
        }
        assert!(t0.elapsed() < Duration::from_secs(90), "no full status");
        std::thread::sleep(Duration::from_millis(500));
    };
    let table = Command::new(env!("CARGO_BIN_EXE_tspose"))
        .args(["status", "--instance", &instance])
        .output()
        .unwrap();
    // SAFETY: kill has no memory-safety preconditions.
    unsafe { libc::kill(run.id() as i32, libc::SIGINT) };
    let status = run.wait().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let row = |name: &str| {
        rows.as_array()
            .unwrap()
            .iter()
            .find(|r| r["service"] == name)
            .unwrap_or_else(|| panic!("no {name}: {rows}"))
            .clone()
    };
    let station = row("station");
    assert_eq!(station["state"], "ready", "{station}");
    assert_eq!(station["expected_output_rate_hz"].as_f64(), Some(20.0));
    assert_eq!(station["clock"], "locked", "{station}");
    assert_eq!(row("camera")["expected_output_rate_hz"].as_f64(), Some(100.0));
    assert_eq!(row("fusion")["clock"], "none");
    let incl = row("inclinometer");
    assert_eq!(incl["state"], "degraded", "{incl}");
    assert!(incl["errors"].as_u64().unwrap() > 0, "{incl}");
    assert!(
        incl["last_error"]
            .as_str()
            .unwrap()
            .contains("/nonexistent/tspose-tty"),
        "the last error names the port: {incl}"
    );
    let text = String::from_utf8_lossy(&table.stdout);
    assert!(table.status.success(), "{text}");
    for name in [
        "camera",
        "spot",
        "inclinometer",
        "station",
        "fusion",
        "degraded",
        "last error",
    ] {
        assert!(text.contains(name), "the table shows {name}:\n{text}");
    }
    assert!(status.success(), "launcher exit: {status}");
}
