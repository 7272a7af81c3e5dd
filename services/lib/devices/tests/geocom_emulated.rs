//! The GeoCOM client and tracking session against the emulated instrument on a
//! pseudo-terminal pair (paced at the baud) and on TCP loopback. Assertions are on counts,
//! order and values, and on time pairs only where load cannot matter (a reply never arrives
//! before its measurement); runs last until enough happened, with generous deadlines.
//! Polling rates are in the `device_links` benchmark.

use std::path::Path;
use std::time::Duration;
use tspose_devices::geocom::{
    Client, ClientConfig, Observation, ObservationKind, RelockPolicy, SessionState, TrackingConfig,
    TrackingSession,
};
use tspose_devices::{LinkConfig, monotonic_ns};
use tspose_sim::Scene;
use tspose_sim::emulators::geocom::{GeocomOptions, POWER_ON_BEFORE_EPOCH_MS, spawn_pty, spawn_tcp};
use tspose_time::{ClockConfig, ClockMapper};

/// The emulated instrument measures every 50 ms (20 Hz).
const PERIOD_MS: u64 = 50;
const DEADLINE_NS: u64 = 60_000_000_000;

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
    TrackingSession::new(client, config)
}

#[derive(Default)]
struct Run {
    observations: Vec<Observation>,
    full: usize,
    angles_only: usize,
    lock_lost: usize,
    /// TMC_GetFullMeas calls (every call after start()).
    measurement_calls: u64,
    max_mapped_error_ms: f64,
}

/// Starts the session and steps until `done` (or the deadline); checks every observation
/// against the scene and the emulator's clock.
fn run(
    s: &mut TrackingSession,
    scene: &Scene,
    epoch_ns: u64,
    mut done: impl FnMut(&TrackingSession, &Run) -> bool,
) -> Run {
    s.start().unwrap();
    let calls0 = s.client().stats.calls;
    let mut mapper = ClockMapper::new(ClockConfig {
        device_clock: true,
        ..ClockConfig::default()
    });
    let mut r = Run::default();
    let deadline = monotonic_ns() + DEADLINE_NS;
    while !done(s, &r) && monotonic_ns() < deadline {
        let Some(o) = s.step().unwrap() else { continue };
        match o.kind {
            ObservationKind::AnglesOnly => r.angles_only += 1,
            _ => {
                r.full += 1;
                assert!(
                    (o.slope_distance_m - scene.truth(0.0).pose.position_m.norm()).abs() < 0.01,
                    "{o:?}"
                );
            }
        }
        r.lock_lost += usize::from(o.lock_lost);
        // DistTime is a measurement instant of the instrument: POWER_ON + 50·k ms.
        let since_power_on = u64::try_from(o.device_time_ms).unwrap() - POWER_ON_BEFORE_EPOCH_MS;
        assert_eq!(since_power_on % PERIOD_MS, 0, "{o:?}");
        let true_ns = epoch_ns + since_power_on * 1_000_000;
        // No reply before its measurement.
        assert!(o.receive_ns >= true_ns, "{o:?}");
        if let Some(prev) = r.observations.last() {
            assert!(o.device_time_ms > prev.device_time_ms && o.receive_ns > prev.receive_ns);
        }
        // Mapped from the raw pair (generous: a busy machine delays every reply).
        let mapped = mapper.map(u64::try_from(o.device_time_ms).unwrap() * 1_000_000, o.receive_ns);
        if !mapped.relocking {
            let e = (mapped.host_ns as f64 - true_ns as f64).abs() * 1e-6;
            r.max_mapped_error_ms = r.max_mapped_error_ms.max(e);
        }
        r.observations.push(o);
    }
    r.measurement_calls = s.client().stats.calls - calls0;
    r
}

fn calls_per_measurement(r: &Run) -> f64 {
    r.measurement_calls as f64 / r.observations.len().max(1) as f64
}

#[test]
fn pty_polling_at_115200_and_19200_baud_delivers_every_measurement_in_order() {
    let scene = scene("");
    for baud in [115_200, 19_200] {
        let epoch = monotonic_ns();
        let emu = spawn_pty(scene.clone(), epoch, GeocomOptions { baud }).unwrap();
        let link = LinkConfig::Serial {
            path: emu.path().to_string(),
            baud,
        };
        let mut s = session(&link, true, 2000);
        let r = run(&mut s, &scene, epoch, |_, r| r.observations.len() >= 30);
        println!(
            "{baud} baud: {} observations, {:.2} calls each, {} repeats, mapped time error ≤ {:.1} ms",
            r.observations.len(),
            calls_per_measurement(&r),
            s.repeats,
            r.max_mapped_error_ms
        );
        assert_eq!(r.observations.len(), 30, "progress");
        assert_eq!(s.errors(), 0);
        assert_eq!((r.angles_only, r.full), (0, 30));
        assert!(s.period_ns().is_some_and(|p| p >= PERIOD_MS * 1_000_000));
        // Paced: load only lowers the number of calls per measurement.
        assert!(calls_per_measurement(&r) <= 4.0, "{}", calls_per_measurement(&r));
        assert!(r.max_mapped_error_ms < 250.0, "{}", r.max_mapped_error_ms);
        drop(s);
        assert_eq!(emu.stop().total(), 0);
    }
}

#[test]
fn faults_are_counted_once_each_and_lock_loss_is_recovered() {
    // Late replies (600 ms) come after the 400 ms timeout and before the next call's timeout
    // ends: 200 ms of slack either side. The lock is lost at 1.5 s for 1 s.
    let faults = "[faults.station]\ngarbage_every = 7\nbad_checksum_every = 11\ntruncated_every = 13\n\
                  late_reply_every = 29\nlate_reply_ms = 600\ntimeout_every = 31\n\
                  [[faults.station.lock_loss]]\nat_s = 1.5\nduration_s = 1.0\n";
    let scene = scene(faults);
    let epoch = monotonic_ns();
    let emu = spawn_pty(scene.clone(), epoch, GeocomOptions { baud: 115_200 }).unwrap();
    let link = LinkConfig::Serial {
        path: emu.path().to_string(),
        baud: 115_200,
    };
    let mut s = session(&link, true, 400);
    let lock_back_ns = epoch + 2_500_000_000;
    let r = run(&mut s, &scene, epoch, |s, r| {
        monotonic_ns() > lock_back_ns
            && s.state() == SessionState::Tracking
            && r.full >= 40
            && s.client().stats.calls >= 200
    });
    let injected = emu.faults();
    println!(
        "injected {injected:?}; driver errors {} (lock losses {}, stale replies {}), {} calls",
        s.errors(),
        s.lock_losses,
        s.client().stats.stale_replies,
        s.client().stats.calls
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
        r.angles_only >= 1 && r.lock_lost >= r.angles_only,
        "{} {}",
        r.angles_only,
        r.lock_lost
    );
    assert!(r.full >= 40, "{}", r.full);
    drop(s);
    emu.stop();
}

#[test]
fn a_burst_of_line_noise_passes_no_reply_and_tracking_resumes_after_it() {
    // From 0.5 s for 1 s every reply comes after junk lines with characters of its own
    // replaced: with the CRC none of them may pass as an observation (`run` checks each
    // one's distance against the scene), and tracking goes on after the burst.
    let scene = scene("[[faults.station.garbage_burst]]\nat_s = 0.5\nduration_s = 1.0\n");
    let epoch = monotonic_ns();
    let emu = spawn_pty(scene.clone(), epoch, GeocomOptions { baud: 115_200 }).unwrap();
    let link = LinkConfig::Serial {
        path: emu.path().to_string(),
        baud: 115_200,
    };
    let (burst_start, burst_end) = (epoch + 500_000_000, epoch + 1_500_000_000);
    let mut s = session(&link, true, 400);
    let r = run(&mut s, &scene, epoch, |s, r| {
        s.state() == SessionState::Tracking
            && r.observations.iter().filter(|o| o.receive_ns > burst_end).count() >= 20
    });
    let injected = emu.faults();
    println!("injected {injected:?}; driver errors {}", s.errors());
    assert!(injected.garbage >= 10, "{injected:?}");
    // (the driver counts a run of corrupted replies as one corrupted stretch)
    assert!(s.errors() >= 1, "{injected:?}");
    // A reply answered just before the burst may arrive just after its start (≈ 9 ms on the
    // wire).
    let within: Vec<&Observation> = r
        .observations
        .iter()
        .filter(|o| o.receive_ns > burst_start + 30_000_000 && o.receive_ns < burst_end)
        .collect();
    assert!(within.is_empty(), "{within:?}");
    assert!(
        r.observations.iter().filter(|o| o.receive_ns > burst_end).count() >= 20,
        "tracking resumed"
    );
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
    let mut s = session(&link, false, 2000);
    let r = run(&mut s, &scene, epoch, |_, r| r.observations.len() >= 30);
    println!(
        "tcp: {} observations, {:.2} calls each, mapped time error ≤ {:.1} ms",
        r.observations.len(),
        calls_per_measurement(&r),
        r.max_mapped_error_ms
    );
    assert_eq!(r.observations.len(), 30, "progress");
    assert!(r.max_mapped_error_ms < 250.0, "{}", r.max_mapped_error_ms);
    let injected = emu.faults();
    assert_eq!(s.errors(), injected.total(), "{injected:?}");
    assert!(injected.total() > 4);
    drop(s);
    emu.stop();
}

#[test]
fn identification_and_a_line_at_another_rate() {
    use tspose_devices::geocom::{CallError, InfoError, instrument_info};
    use tspose_sim::emulators::geocom::{FIRMWARE, INSTRUMENT_NAME, INSTRUMENT_SERIAL};
    let emu = spawn_pty(scene(""), monotonic_ns(), GeocomOptions { baud: 115200 }).unwrap();
    let open = |baud| {
        let link = LinkConfig::Serial {
            path: emu.path().to_string(),
            baud,
        };
        Client::new(
            link.open(Duration::from_secs(2)).unwrap(),
            ClientConfig::default(),
        )
    };
    let timeout = Duration::from_secs(2);
    let info = instrument_info(&mut open(115200), timeout).unwrap();
    assert_eq!(info.name, INSTRUMENT_NAME);
    assert_eq!(info.serial_number, i64::from(INSTRUMENT_SERIAL));
    let (r, v, s) = FIRMWARE;
    assert_eq!(info.firmware, (i64::from(r), i64::from(v), i64::from(s)));
    // At another rate the instrument does not understand the request: no reply.
    let e = instrument_info(&mut open(9600), Duration::from_millis(300)).unwrap_err();
    assert!(
        matches!(
            e,
            InfoError::Call {
                source: CallError::Timeout(_),
                ..
            }
        ),
        "{e}"
    );
}
