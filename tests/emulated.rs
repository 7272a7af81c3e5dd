//! The whole pipeline through the device emulators (`launch/emulated.toml`): GeoCOM over a
//! 115200-baud pseudo-terminal, the 0x68-family inclinometer over another, the simulated
//! camera; the emulators run as services of their own (`kind = "emulator"`). Checks that every
//! stream flows, the poses against the truth, that every fault the emulators injected while
//! the device services read is counted once in the run summary's `device_errors`, and that
//! the forwarded logs are plain text (no colour codes: stderr is a pipe).

use std::io::Read;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// `total=N` of the emulator's "faults injected" line of a service.
fn injected(log: &str, service: &str) -> Option<u64> {
    log.lines().find_map(|l| {
        if !l.starts_with(&format!("[{service}]")) || !l.contains("faults injected") {
            return None;
        }
        let rest = l.split("total=").nth(1)?;
        rest.split_whitespace().next()?.parse().ok()
    })
}

#[test]
fn emulated_devices_pipeline_meets_the_acceptance_numbers() {
    let instance = format!("t-emulated-{}", std::process::id());
    let summary_path = std::env::temp_dir().join(format!("{instance}.json"));
    let launch = Path::new(env!("CARGO_MANIFEST_DIR")).join("emulated.toml");
    let mut child = Command::new(env!("CARGO_BIN_EXE_tspose"))
        .arg("run")
        .arg(&launch)
        .args([
            "--duration",
            "8",
            "--instance",
            &instance,
            "--quiet",
            "--summary-json",
        ])
        .arg(&summary_path)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("tspose runs");
    let mut stderr = child.stderr.take().expect("stderr");
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stderr.read_to_string(&mut s);
        s
    });
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(90), "tspose run did not exit");
        std::thread::sleep(Duration::from_millis(50));
    };
    let log = reader.join().unwrap();
    assert!(status.success(), "tspose run exited with {status}\n{log}");
    assert!(!log.contains('\u{1b}'), "colour codes in a piped log:\n{log}");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary_path).unwrap()).unwrap();
    let _ = std::fs::remove_file(&summary_path);

    let rates = &s["rates_hz"];
    let frames = s["frames"].as_f64().unwrap();
    let poses = s["poses"].as_f64().unwrap();
    let e = &s["truth_error"];
    println!(
        "emulated run: station {:.2} Hz, tilt {:.2} Hz, frames {:.2} Hz; poses {poses} of {frames} frames; \
         yaw rms {:.5}°, position rms {:.3} mm; device_errors {}",
        rates["station"].as_f64().unwrap(),
        rates["tilt"].as_f64().unwrap(),
        rates["frames"].as_f64().unwrap(),
        e["yaw_rms_deg"].as_f64().unwrap(),
        e["position_rms_mm"].as_f64().unwrap(),
        s["device_errors"]
    );
    // Every stream flows; the rates themselves are a benchmark's figures (load changes them).
    for stream in ["station", "tilt", "frames"] {
        assert!(rates[stream].as_f64().unwrap() > 0.0, "{rates}");
    }
    assert!(
        poses >= 0.95 * frames && frames > 100.0,
        "poses {poses} of {frames} frames"
    );
    assert!(e["yaw_rms_deg"].as_f64().unwrap() < 0.01, "{e}");
    assert!(e["position_rms_mm"].as_f64().unwrap() < 3.0, "{e}");
    // The scene's 0.4 s lock loss flags its poses `missing_station` until the station reports
    // again (≈ 0.5 s of frames); the estimator's start flags about a second (tilt σ), more on
    // a loaded machine.
    let lock_loss_frames = 0.5 * rates["frames"].as_f64().unwrap();
    assert!(
        e["poses_compared"].as_f64().unwrap() > 0.75 * frames - lock_loss_frames,
        "{e}"
    );

    // The emulators are services of their own and stop after the device services: faults
    // they inject in that last moment (auto-output keeps going) reach nobody. Every fault a
    // device service could see is counted once, and none is counted twice.
    for (service, emulator) in [
        ("station", "station-emulator"),
        ("inclinometer", "inclinometer-emulator"),
    ] {
        let injected =
            injected(&log, emulator).unwrap_or_else(|| panic!("no fault count from {emulator}\n{log}"));
        let counted = s["device_errors"][service].as_u64().unwrap();
        println!("{service}: {injected} faults injected, {counted} device errors counted");
        assert!(injected > 5, "{service}: faults were injected");
        assert!(
            counted <= injected && counted + 3 >= injected,
            "{service}: {counted} counted of {injected} injected"
        );
    }
    assert_eq!(s["device_errors"]["camera"].as_u64(), Some(0));
}
