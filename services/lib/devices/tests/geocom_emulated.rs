//! The GeoCOM client and tracking session against the emulated instrument on a
//! pseudo-terminal pair (paced at the baud) and on TCP loopback.

use std::path::Path;
use std::time::Duration;
use tspose_devices::geocom::{
    Client, ClientConfig, ObservationKind, RelockPolicy, SessionState, TrackingConfig, TrackingSession,
};
use tspose_devices::{LinkConfig, MinDelayOffset, monotonic_ns};
use tspose_sim::Scene;
use tspose_sim::emulators::geocom::{GeocomOptions, POWER_ON_BEFORE_EPOCH_MS, spawn_pty, spawn_tcp};

fn scene(faults: &str) -> Scene {
    let text = format!(
        "seed = 7\n[trajectory]\nkind = \"static\"\nposition_m = [20.0, 3.0, 1.0]\n[station]\nrate_hz = 20.0\n{faults}"
    );
    Scene::from_toml_str(&text, "test", Path::new(".")).unwrap()
}

fn session(link: &LinkConfig, crc: bool, timeout_ms: u64) -> TrackingSession {
    let transport = link.open(Duration::from_secs(2)).unwrap();
    let client = Client::new(
        transport,
        ClientConfig {
            crc,
            timeout: Duration::from_millis(timeout_ms),
            reconnect_after_timeouts: 0,
        },
    );
    let config = TrackingConfig {
        relock: RelockPolicy {
            interval: Duration::from_millis(100),
            max_attempts: 0,
        },
        ..TrackingConfig::default()
    };
    TrackingSession::new(client, config, Box::new(MinDelayOffset::default()))
}

struct Run {
    rate_hz: f64,
    full: usize,
    angles_only: usize,
    lock_lost: usize,
    max_time_error_ms: f64,
}

/// Polls for `seconds` after a 0.5 s warm-up; checks each observation against the scene.
fn run(s: &mut TrackingSession, scene: &Scene, epoch_ns: u64, seconds: f64) -> Run {
    s.start().unwrap();
    let warm_until = monotonic_ns() + 500_000_000;
    while monotonic_ns() < warm_until {
        s.step().unwrap();
    }
    let (mut full, mut angles_only, mut lock_lost) = (0, 0, 0);
    let mut max_time_error_ms: f64 = 0.0;
    let t0 = monotonic_ns();
    let end = t0 + (seconds * 1e9) as u64;
    let mut n = 0;
    while monotonic_ns() < end {
        let Some(o) = s.step().unwrap() else { continue };
        n += 1;
        match o.kind {
            ObservationKind::AnglesOnly => angles_only += 1,
            _ => {
                full += 1;
                assert!(
                    (o.slope_distance_m - scene.truth(0.0).pose.position_m.norm()).abs() < 0.01,
                    "{o:?}"
                );
            }
        }
        lock_lost += usize::from(o.lock_lost);
        // The instrument's clock: measurement k at POWER_ON + 50·k ms; mapped to the host.
        let k = (o.device_time_ms as u64 - POWER_ON_BEFORE_EPOCH_MS) / 50;
        let true_ns = epoch_ns + k * 50_000_000;
        max_time_error_ms = max_time_error_ms.max((o.time_ns as f64 - true_ns as f64).abs() * 1e-6);
    }
    Run {
        rate_hz: n as f64 / ((monotonic_ns() - t0) as f64 * 1e-9),
        full,
        angles_only,
        lock_lost,
        max_time_error_ms,
    }
}

#[test]
fn polling_at_115200_baud_keeps_up_with_the_instrument_and_19200_is_reported() {
    let scene = scene("");
    let mut rates = Vec::new();
    for baud in [115_200, 19_200] {
        let epoch = monotonic_ns();
        let emu = spawn_pty(scene.clone(), epoch, GeocomOptions { baud }).unwrap();
        let link = LinkConfig::Serial {
            path: emu.path().to_string(),
            baud,
        };
        let mut s = session(&link, true, 300);
        let r = run(&mut s, &scene, epoch, 3.0);
        println!(
            "GeoCOM TMC_GetFullMeas over a {baud}-baud PTY, CRC on: {:.2} Hz of the instrument's 20 Hz \
             (time error ≤ {:.1} ms, {} repeats, {} errors)",
            r.rate_hz,
            r.max_time_error_ms,
            s.repeats,
            s.errors()
        );
        assert_eq!(s.errors(), 0);
        assert_eq!(r.angles_only, 0);
        rates.push(r.rate_hz);
        drop(s);
        assert_eq!(emu.stop().total(), 0);
    }
    assert!(rates[0] >= 0.95 * 20.0, "115200 baud: {} Hz", rates[0]);
    assert!(
        rates[1] > 5.0 && rates[1] < rates[0],
        "19200 baud: {} Hz",
        rates[1]
    );
}

#[test]
fn faults_are_counted_once_each_and_lock_loss_is_recovered() {
    let faults = "[faults.station]\ngarbage_every = 7\nbad_checksum_every = 11\ntruncated_every = 13\n\
                  late_reply_every = 29\nlate_reply_ms = 300\ntimeout_every = 31\n\
                  [[faults.station.lock_loss]]\nat_s = 1.5\nduration_s = 0.6\n";
    let scene = scene(faults);
    let epoch = monotonic_ns();
    let emu = spawn_pty(scene.clone(), epoch, GeocomOptions { baud: 115_200 }).unwrap();
    let link = LinkConfig::Serial {
        path: emu.path().to_string(),
        baud: 115_200,
    };
    let mut s = session(&link, true, 200);
    let r = run(&mut s, &scene, epoch, 3.0);
    let injected = emu.faults();
    println!(
        "injected {injected:?}; driver errors {} (lock losses {}, stale replies {})",
        s.errors(),
        s.lock_losses,
        s.client().stats.stale_replies
    );
    assert!(
        injected.garbage > 3 && injected.bad_checksum > 2 && injected.truncated > 2,
        "{injected:?}"
    );
    assert!(
        injected.late > 0 && injected.timeout > 0 && injected.lock_loss == 1,
        "{injected:?}"
    );
    assert_eq!(s.errors(), injected.total(), "{injected:?}");
    assert_eq!(s.lock_losses, 1);
    assert!(s.relocks >= 1, "re-locked");
    assert_eq!(s.state(), SessionState::Tracking);
    // (the last late reply may still be on its way when the run ends)
    assert!(
        s.client().stats.stale_replies + 1 >= injected.late,
        "late replies recognised"
    );
    assert!(
        r.angles_only > 3 && r.lock_lost >= r.angles_only,
        "{} {}",
        r.angles_only,
        r.lock_lost
    );
    assert!(r.full > 15, "{}", r.full);
    drop(s);
    emu.stop();
}

#[test]
fn tcp_loopback_without_crc() {
    let scene = scene("[faults.station]\ngarbage_every = 5\ntruncated_every = 9\n");
    let epoch = monotonic_ns();
    let emu = spawn_tcp(scene.clone(), epoch, "127.0.0.1:0", GeocomOptions { baud: 0 }).unwrap();
    let link = LinkConfig::Tcp {
        addr: emu.path().to_string(),
    };
    let mut s = session(&link, false, 200);
    let r = run(&mut s, &scene, epoch, 1.5);
    assert!(r.rate_hz > 19.0, "{}", r.rate_hz);
    // On TCP the reply is instantaneous: the measurement time is within a few ms.
    assert!(r.max_time_error_ms < 10.0, "{}", r.max_time_error_ms);
    let injected = emu.faults();
    assert_eq!(s.errors(), injected.total(), "{injected:?}");
    assert!(injected.total() > 4);
    drop(s);
    emu.stop();
}
