//! The foxglove service's live view against a Python client speaking the Foxglove WebSocket
//! protocol (tests/foxglove_client.py): it subscribes to `/tspose/pose` and decodes live
//! PoseInFrame messages, the demo's sensor 20 m north of the station, so ENU y ≈ 20. Needs
//! `pip install websockets`; enabled by the `python` feature (`.ci/run` installs and runs it).

mod common;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

#[test]
fn python_client_decodes_live_poses() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let pid = std::process::id();
    let instance = format!("t-foxglove-{pid}");
    let port = common::free_port();
    let file = common::launch_variant(
        "foxglove.toml",
        "foxglove",
        &[("port = 8765", &format!("port = {port}"))],
    );
    let mut pipeline = common::spawn_run_file(&file, &instance, 30.0);
    // The server is up once the foxglove service is; retry the client until then.
    let t0 = Instant::now();
    let output = loop {
        let out = Command::new("python3")
            .arg(root.join("tests/foxglove_client.py"))
            .args([&port.to_string(), "20"])
            .output()
            .expect("python3 runs");
        if out.status.success() {
            break out;
        }
        if t0.elapsed() > Duration::from_secs(30) {
            // SAFETY: SIGINT to our child.
            unsafe { libc::kill(pipeline.0.id() as i32, libc::SIGINT) };
            let _ = pipeline.0.wait();
            panic!("foxglove client failed: {}", String::from_utf8_lossy(&out.stderr));
        }
        std::thread::sleep(Duration::from_millis(300));
    };
    // SAFETY: SIGINT to our child.
    unsafe { libc::kill(pipeline.0.id() as i32, libc::SIGINT) };
    let status = pipeline.0.wait().unwrap();
    let _ = std::fs::remove_dir_all(file.parent().unwrap());
    let text = String::from_utf8(output.stdout).unwrap();
    eprintln!("{}{text}", String::from_utf8_lossy(&output.stderr));
    assert!(status.success(), "tspose run: {status}");
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 20, "{text}");
    let mut last_log_time = 0;
    for l in &lines {
        let f: Vec<&str> = l.split(' ').collect();
        let v: Vec<f64> = f[..7].iter().map(|x| x.parse().unwrap()).collect();
        // ENU: x east ≈ 0, y north ≈ 20, z up ≈ 0; a unit quaternion.
        assert!(
            v[0].abs() < 0.05 && (v[1] - 20.0).abs() < 0.05 && v[2].abs() < 0.05,
            "{l}"
        );
        let norm: f64 = v[3..7].iter().map(|c| c * c).sum();
        assert!((norm - 1.0).abs() < 1e-6, "{l}");
        assert_eq!(f[7], "station_enu", "{l}");
        let log_time: u64 = f[8].parse().unwrap();
        assert!(log_time >= last_log_time, "{l}");
        last_log_time = log_time;
    }
}
