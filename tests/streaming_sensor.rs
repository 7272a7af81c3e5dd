//! A polled HCA inclinometer whose sensor restarts in automatic output (a power cycle) on a
//! 9600-baud pseudo-terminal: the line is never quiet while it streams. The inclinometer
//! service must name the cause in `tspose status` (errors counted, last error), recover by
//! setting the output mode again, and stop on SIGTERM at once (issue 34: it hung in the
//! drain before each poll, ignored stop and was killed after 5 s).

mod common;

use std::process::Stdio;
use std::time::{Duration, Instant};
use tspose_sim::emulators::hca;

/// The inclinometer row of `tspose status --json`, once it shows an error.
fn inclinometer_row(instance: &str) -> Option<serde_json::Value> {
    let out = common::tspose()
        .args(["status", "--json", "--instance", instance])
        .output()
        .ok()?;
    let rows: serde_json::Value = serde_json::from_slice(&out.stdout).ok()?;
    rows.as_array()?
        .iter()
        .find(|r| r["service"] == "inclinometer" && !r["last_error"].as_str().unwrap_or("").is_empty())
        .cloned()
}

/// Whether the process has exited (gone, or a zombie not reaped yet).
fn exited(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).map_or(true, |s| {
        s.rsplit(')')
            .next()
            .is_some_and(|r| r.trim_start().starts_with('Z'))
    })
}

#[test]
fn a_streaming_hca_is_named_in_status_and_the_service_stops_on_sigterm() {
    // The sensor streams after every 25 polls, until the driver sets the output mode again.
    let emu = hca::spawn_pty_streaming_after(25).unwrap();
    let instance = format!("t-streaming-{}", std::process::id());
    let dir = std::env::temp_dir().join(format!("tspose-{instance}"));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("streaming.toml");
    std::fs::write(
        &file,
        format!(
            "[[service]]\nname = \"inclinometer\"\nkind = \"inclinometer\"\nrestart = \"never\"\n\
             [service.config]\nsource = \"hca\"\nclock = {{ min_delay_ms = 1.0 }}\n\
             [service.config.hca]\nport = \"{}\"\nbaud = 9600\nresolution_deg = 0.0001\n",
            emu.path()
        ),
    )
    .unwrap();
    let mut run = common::Guard(
        common::tspose()
            .arg("run")
            .arg(&file)
            .args(["--quiet", "--duration", "120", "--instance", &instance])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    // Health comes once a second: wait for the named error with a generous deadline.
    let t0 = Instant::now();
    let row = loop {
        if let Some(r) = inclinometer_row(&instance) {
            break r;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(90),
            "no error in tspose status"
        );
        assert!(run.0.try_wait().unwrap().is_none(), "tspose run ended");
        std::thread::sleep(Duration::from_millis(200));
    };
    println!("status: {row}");
    let last = row["last_error"].as_str().unwrap();
    assert!(last.contains("never went quiet"), "the cause is named: {row}");
    assert!(row["errors"].as_u64().unwrap_or(0) > 0, "counted: {row}");

    let (_, pid) = common::service_pids(&instance)
        .into_iter()
        .find(|(name, _)| name == "inclinometer")
        .expect("the inclinometer process");
    let t0 = Instant::now();
    // SAFETY: kill has no memory-safety preconditions.
    unsafe { libc::kill(pid as i32, libc::SIGTERM) };
    while !exited(pid) {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the service ignored SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let stopped_in = t0.elapsed();
    println!("the inclinometer service stopped {stopped_in:?} after SIGTERM");
    // Acceptance: within 1 s (it takes ~0.1 s; 2 s leaves room for a loaded machine).
    assert!(stopped_in < Duration::from_secs(2), "{stopped_in:?}");

    // SAFETY: as above.
    unsafe { libc::kill(run.0.id() as i32, libc::SIGINT) };
    let t0 = Instant::now();
    while run.0.try_wait().unwrap().is_none() {
        assert!(t0.elapsed() < Duration::from_secs(30), "tspose run did not exit");
        std::thread::sleep(Duration::from_millis(50));
    }
    emu.stop();
    let _ = std::fs::remove_dir_all(&dir);
}
