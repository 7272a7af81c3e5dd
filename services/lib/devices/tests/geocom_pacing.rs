//! A polled session paces itself: against a GeoCOM peer written here (not the emulator of
//! tspose-sim) that answers every request at once and has a new TMC_GetFullMeas measurement
//! every 50 ms of its own clock, the same one in between. Without pacing such a peer drew
//! thousands of calls a second for 20 Hz of data.

use std::io::{BufRead, BufReader, Write};
use std::net::TcpListener;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use tspose_devices::geocom::{Client, ClientConfig, TrackingConfig, TrackingSession};
use tspose_devices::{LinkConfig, monotonic_ns};

const PERIOD_MS: u64 = 50;

/// Serves one connection: `%R1Q,<rpc>,<trid>:<params>` → `%R1P,0,<trid>:<rc>[,values]`.
/// Counts the TMC_GetFullMeas requests in `meas_calls`.
fn peer(listener: TcpListener, meas_calls: Arc<AtomicU64>) {
    let Ok((stream, _)) = listener.accept() else {
        return;
    };
    let _ = stream.set_nodelay(true);
    let Ok(mut out) = stream.try_clone() else { return };
    let t0 = Instant::now();
    for line in BufReader::new(stream).lines() {
        let Ok(line) = line else { return };
        let Some((header, _params)) = line.trim_end().split_once(':') else {
            continue;
        };
        let mut fields = header.split(',').skip(1);
        let (Some(rpc), Some(trid)) = (fields.next(), fields.next()) else {
            continue;
        };
        let body = match rpc {
            // MOT_ReadLockStatus: locked in.
            "6021" => "0,1".to_string(),
            "2167" => {
                meas_calls.fetch_add(1, Ordering::Relaxed);
                let k = t0.elapsed().as_millis() as u64 / PERIOD_MS;
                let dist_time_ms = 1_000_000 + k * PERIOD_MS;
                format!("0,0.5,1.5,0.000005,0.0,0.0,0.000005,20.0,{dist_time_ms}")
            }
            // The set-up calls of start(): COM_NullProc, ATR, LOCK, EDM mode, fine adjust,
            // lock-in, TMC_DoMeasure.
            _ => "0".to_string(),
        };
        if out
            .write_all(format!("%R1P,0,{trid}:{body}\r\n").as_bytes())
            .is_err()
        {
            return;
        }
    }
}

#[test]
fn repeats_do_not_make_the_session_ask_again_at_once() {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let meas_calls = Arc::new(AtomicU64::new(0));
    let counter = meas_calls.clone();
    let server = std::thread::spawn(move || peer(listener, counter));

    let transport = LinkConfig::Tcp { addr }.open(Duration::from_secs(2)).unwrap();
    let client = Client::new(
        transport,
        ClientConfig {
            crc: false,
            timeout: Duration::from_secs(2),
            reconnect_after_timeouts: 0,
        },
    );
    let mut s = TrackingSession::new(client, TrackingConfig::default());
    s.start().unwrap();
    // At least 1.5 s and 10 new measurements (a generous deadline for a busy machine).
    let t0 = monotonic_ns();
    let deadline = t0 + 60_000_000_000;
    let mut new = 0u64;
    while (monotonic_ns() < t0 + 1_500_000_000 || new < 10) && monotonic_ns() < deadline {
        if let Some(o) = s.step().unwrap() {
            assert_eq!(o.device_time_ms.rem_euclid(PERIOD_MS as i64), 0);
            new += 1;
        }
    }
    let calls = meas_calls.load(Ordering::Relaxed);
    println!(
        "{calls} TMC_GetFullMeas calls for {new} measurements, {} repeats, period {:?}",
        s.repeats,
        s.period_ns()
    );
    assert!(new >= 10, "progress: {new}");
    assert_eq!(calls, new + s.repeats, "every call a new measurement or a repeat");
    // Load only lowers this (a late request is more likely to find a new measurement).
    assert!(calls <= 4 * new, "{calls} calls for {new} measurements");
    // The peer's steps are multiples of 50 ms.
    assert!(s.period_ns().is_some_and(|p| p >= PERIOD_MS * 1_000_000));
    assert_eq!(s.errors(), 0);
    drop(s);
    server.join().unwrap();
}
