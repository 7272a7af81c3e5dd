//! `tspose run` under a service manager: a real `NOTIFY_SOCKET` datagram listener gets
//! `EXTEND_TIMEOUT_USEC` while the services start, `READY=1` once when they are up (poses
//! flow), `WATCHDOG=1` pings that stop while a service is frozen (SIGSTOP) and resume after
//! SIGCONT, and `STOPPING=1` at the end; the services do not inherit `NOTIFY_SOCKET`.

use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::service_pids;

/// Every notification line received within `wait` (a datagram may hold several).
fn receive(socket: &UnixDatagram, wait: Duration) -> Vec<String> {
    let end = Instant::now() + wait;
    let mut lines = Vec::new();
    let mut buf = [0u8; 4096];
    while Instant::now() < end {
        if let Ok(n) = socket.recv(&mut buf) {
            let text = String::from_utf8_lossy(&buf[..n]).into_owned();
            lines.extend(text.lines().map(str::to_string));
        }
    }
    lines
}

/// Receives until a line equal to `wanted` arrives (or `limit` passes); every line received.
fn until(socket: &UnixDatagram, wanted: &str, limit: Duration) -> Vec<String> {
    let end = Instant::now() + limit;
    let mut lines = Vec::new();
    while Instant::now() < end && !lines.iter().any(|l| l == wanted) {
        lines.extend(receive(socket, Duration::from_millis(200)));
    }
    lines
}

#[test]
fn readiness_watchdog_and_stop_reach_the_service_manager() {
    let instance = format!("t-systemd-{}", std::process::id());
    let dir = std::env::temp_dir().join(format!("tspose-notify-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let socket_path = dir.join("notify.sock");
    let _ = std::fs::remove_file(&socket_path);
    let socket = UnixDatagram::bind(&socket_path).unwrap();
    socket.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
    let launch = Path::new(env!("CARGO_MANIFEST_DIR")).join("demo.toml");
    let mut launcher = Command::new(env!("CARGO_BIN_EXE_tspose"))
        .args(["run", "--quiet", "--duration", "120", "--instance", &instance])
        .arg(&launch)
        .env("NOTIFY_SOCKET", &socket_path)
        .env("WATCHDOG_USEC", "1000000")
        .env_remove("WATCHDOG_PID")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let stop = |launcher: &mut std::process::Child| {
        // SAFETY: kill has no memory-safety preconditions.
        unsafe { libc::kill(launcher.id() as i32, libc::SIGINT) };
    };

    let start = until(&socket, "READY=1", Duration::from_secs(90));
    let ready_at = start.iter().position(|l| l == "READY=1");
    let extend = start.iter().position(|l| l.starts_with("EXTEND_TIMEOUT_USEC="));
    assert!(ready_at.is_some(), "no READY=1: {start:?}");
    assert!(
        extend < ready_at,
        "start-up extends the timeout before READY: {start:?}"
    );
    // READY means up: poses flow now.
    let echo = Command::new(env!("CARGO_BIN_EXE_tspose"))
        .args(["echo", "pose", "--count", "1", "--instance", &instance])
        .output()
        .unwrap();
    assert!(
        echo.status.success() && !echo.stdout.is_empty(),
        "no pose after READY"
    );

    let pings = |lines: &[String]| lines.iter().filter(|l| *l == "WATCHDOG=1").count();
    let running = receive(&socket, Duration::from_secs(4));
    assert!(
        pings(&running) >= 2,
        "pings while every service runs: {running:?}"
    );
    assert!(
        running.iter().any(|l| l.starts_with("STATUS=t ")),
        "the status line: {running:?}"
    );

    let pids = service_pids(&instance);
    let spot = pids
        .iter()
        .find(|(n, _)| n == "spot")
        .map(|&(_, p)| p)
        .expect("spot runs");
    let environ = std::fs::read(format!("/proc/{spot}/environ")).unwrap();
    assert!(
        !String::from_utf8_lossy(&environ).contains("NOTIFY_SOCKET"),
        "a service inherited NOTIFY_SOCKET"
    );
    // SAFETY: kill has no memory-safety preconditions.
    unsafe { libc::kill(spot as i32, libc::SIGSTOP) };
    // The frozen service's stats stop; after the stall limit (3 s) no more pings.
    let _settling = receive(&socket, Duration::from_secs(5));
    let frozen = receive(&socket, Duration::from_secs(4));
    // SAFETY: as above.
    unsafe { libc::kill(spot as i32, libc::SIGCONT) };
    assert_eq!(pings(&frozen), 0, "pings while spot is stopped: {frozen:?}");
    let resumed = until(&socket, "WATCHDOG=1", Duration::from_secs(30));
    assert!(pings(&resumed) >= 1, "pings resume after SIGCONT: {resumed:?}");

    stop(&mut launcher);
    let end = until(&socket, "STOPPING=1", Duration::from_secs(60));
    let status = launcher.wait().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert!(end.iter().any(|l| l == "STOPPING=1"), "no STOPPING=1: {end:?}");
    assert!(status.success(), "launcher exit: {status}");
    let ready_count = start
        .iter()
        .chain(&running)
        .chain(&end)
        .filter(|l| *l == "READY=1")
        .count();
    assert_eq!(ready_count, 1, "READY=1 exactly once");
}
