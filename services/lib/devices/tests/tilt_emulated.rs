//! The inclinometer drivers against the emulated sensors on pseudo-terminal pairs: values
//! mapped back onto the scene's (η, θ), every injected fault counted once, no frame lost.
//! Assertions are on counts and values; timeouts are far from the emulators' reply times
//! (and late replies halfway between a timeout and two) so that a busy machine passes too.
//! Rates are in the `device_links` benchmark.

use std::path::Path;
use std::time::Duration;
use tspose_devices::hca::{HcaConfig, HcaDriver, OutputMode, Resolution};
use tspose_devices::nivel::{NivelConfig, NivelDriver};
use tspose_devices::{AxisMapping, AxisSource, SerialTransport, TiltDriver, TransportError, monotonic_ns};
use tspose_model::tilt_from_pitch_roll;
use tspose_sim::Scene;
use tspose_sim::emulators::{hca, nivel};

const MAPPING: AxisMapping = AxisMapping {
    eta: AxisSource::MinusY,
    theta: AxisSource::PlusX,
    zero_eta_deg: 0.02,
    zero_theta_deg: -0.01,
};

fn scene(pitch_deg: f64, roll_deg: f64, sigma_deg: f64, faults: &str) -> Scene {
    let text = format!(
        "seed = 3\n[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n\
         [oscillation.pitch]\noffset_deg = {pitch_deg}\n[oscillation.roll]\noffset_deg = {roll_deg}\n\
         [inclinometer]\nrate_hz = 100.0\ntilt_sigma_deg = {sigma_deg}\n{faults}"
    );
    Scene::from_toml_str(&text, "test", Path::new(".")).unwrap()
}

fn hca_config(mode: OutputMode, res: Resolution, timeout_ms: u64) -> HcaConfig {
    HcaConfig {
        address: 0,
        resolution: res,
        mode,
        poll_rate_hz: 50.0,
        auto_code: 0x06,
        timeout: Duration::from_millis(timeout_ms),
        mapping: MAPPING,
        range_deg: 15.0,
    }
}

fn hca_emulator(scene: &Scene, baud: u32, res: Resolution) -> tspose_sim::emulators::EmulatorHandle {
    let options = hca::HcaOptions {
        baud,
        address: 0,
        angle_bytes: res.bytes,
        decimals: res.decimals,
        to_device: Box::new(|eta, theta| MAPPING.invert(eta, theta)),
        auto_at_start: false,
    };
    hca::spawn_pty(scene.clone(), monotonic_ns(), options).unwrap()
}

#[test]
fn hca_automatic_output_maps_onto_eta_theta_and_counts_faults() {
    let faults = "[faults.inclinometer]\ngarbage_every = 17\nbad_checksum_every = 19\ntruncated_every = 23\n";
    let s = scene(5.0, -3.0, 0.0, faults);
    let truth = s.truth(0.0).pose;
    let expect = tilt_from_pitch_roll(truth.pitch_rad, truth.roll_rad);
    let res = Resolution::BCD4_DEG_0_0001;
    let emu = hca_emulator(&s, 115_200, res);
    let t = SerialTransport::open(emu.path(), 115_200).unwrap();
    // Auto mode: a timeout would mean the emulator stalled for a second.
    let mut d = HcaDriver::new(Box::new(t), hca_config(OutputMode::Auto, res, 1000));
    d.start().unwrap();
    // 200 frames (2 s at 100 Hz), or what came in a generous deadline.
    let deadline = monotonic_ns() + 30_000_000_000;
    let mut n = 0;
    while n < 200 && monotonic_ns() < deadline {
        if let Some(x) = d.next_reading().unwrap() {
            n += 1;
            assert!((x.eta_rad - expect.eta_rad).abs().to_degrees() < 6e-5, "{x:?}");
            assert!(
                (x.theta_rad - expect.theta_rad).abs().to_degrees() < 6e-5,
                "{x:?}"
            );
            assert!(!x.out_of_range && x.temperature_c.is_nan());
        }
    }
    // Back to answer mode: once acknowledged, every frame the sensor sent has been read.
    d.set_output_mode(0).unwrap();
    let injected = emu.stop();
    let errors = d.errors();
    println!(
        "hca auto 115200 baud: {n} readings, {} good frames, errors {errors}, injected {injected:?}",
        d.framer.sync.good
    );
    assert_eq!(n, 200, "progress");
    assert!(injected.total() > 15, "{injected:?}");
    assert_eq!(errors, injected.total(), "{injected:?}");
    // No frame lost: every frame sent whole was read (plus the two acknowledgements).
    assert_eq!(
        d.framer.sync.good,
        injected.replies - injected.truncated - injected.bad_checksum + 2,
        "{injected:?}"
    );
}

#[test]
fn hca_polled_with_timeouts_and_late_replies() {
    // Late replies come after the 200 ms timeout and before the line has been quiet for
    // another 200 ms: 100 ms of slack either side.
    let faults = "[faults.inclinometer]\ngarbage_every = 7\nbad_checksum_every = 9\ntruncated_every = 11\n\
                  timeout_every = 13\nlate_reply_every = 17\nlate_reply_ms = 300\n";
    let s = scene(-10.0, 12.0, 0.005, faults);
    let res = Resolution::BCD3_DEG_0_001;
    let emu = hca_emulator(&s, 9600, res);
    let t = SerialTransport::open(emu.path(), 9600).unwrap();
    let mut d = HcaDriver::new(Box::new(t), hca_config(OutputMode::Polled, res, 200));
    d.start().unwrap();
    let mut n = 0;
    for _ in 0..120 {
        if d.next_reading().unwrap().is_some() {
            n += 1;
        }
    }
    let errors = d.errors();
    let (d_framing, d_timeouts, d_bad) = (d.framer.sync.errors, d.timeouts, d.bad_frames);
    drop(d);
    let injected = emu.stop();
    println!(
        "hca polled 9600 baud: {n} samples of 120 polls, errors {errors} (framing {} timeouts {} bad {}), injected {injected:?}",
        d_framing, d_timeouts, d_bad
    );
    assert_eq!(errors, injected.total(), "{injected:?}");
    assert!(
        injected.timeout > 3 && injected.late > 2 && injected.truncated > 3,
        "{injected:?}"
    );
    // Each fault costs at most one reading.
    assert!(n as u64 + injected.total() >= 120, "{n} {injected:?}");
}

#[test]
fn nivel_maps_flags_saturation_and_counts_faults() {
    let faults = "[faults.inclinometer]\ngarbage_every = 5\nbad_checksum_every = 7\ntruncated_every = 9\n\
                  timeout_every = 11\nlate_reply_every = 13\nlate_reply_ms = 375\n";
    // Near level: 0.03° = 0.52 mrad of pitch.
    let s = scene(0.03, -0.02, 0.0, faults);
    let truth = s.truth(0.0).pose;
    let expect = tilt_from_pitch_roll(truth.pitch_rad, truth.roll_rad);
    let options = nivel::NivelOptions {
        baud: 38_400,
        address: "N1".into(),
        range_mrad: 1.51,
        to_device: Box::new(|eta, theta| MAPPING.invert(eta, theta)),
    };
    let emu = nivel::spawn_pty(s.clone(), monotonic_ns(), options).unwrap();
    let t = SerialTransport::open(emu.path(), 38_400).unwrap();
    let config = NivelConfig {
        sensor_address: "N1".into(),
        host_address: "C1".into(),
        poll_period: Duration::from_millis(20),
        // Late answers (375 ms) fall between the timeout and twice it.
        timeout: Duration::from_millis(250),
        range_mrad: 1.51,
        status_every: 4,
        mapping: MAPPING,
    };
    let mut d = NivelDriver::new(Box::new(t), config);
    let mut n = 0;
    for _ in 0..80 {
        if let Some(x) = d.next_reading().unwrap() {
            n += 1;
            // Resolution 0.001 mrad.
            assert!((x.eta_rad - expect.eta_rad).abs() < 1.5e-6, "{x:?} {expect:?}");
            assert!((x.theta_rad - expect.theta_rad).abs() < 1.5e-6, "{x:?}");
            assert!(x.temperature_c.is_finite() && !x.out_of_range);
        }
    }
    let errors = d.errors();
    drop(d);
    let injected = emu.stop();
    println!("nivel: {n} samples, errors {errors}, injected {injected:?}");
    assert_eq!(errors, injected.total(), "{injected:?}");
    assert!(n > 30);

    // Beyond its range (0.2° ≈ 3.5 mrad) the sensor saturates and says F: flagged.
    let s = scene(0.2, 0.0, 0.0, "");
    let options = nivel::NivelOptions {
        baud: 38_400,
        address: "N1".into(),
        range_mrad: 1.51,
        to_device: Box::new(|eta, theta| MAPPING.invert(eta, theta)),
    };
    let emu = nivel::spawn_pty(s, monotonic_ns(), options).unwrap();
    let t = SerialTransport::open(emu.path(), 38_400).unwrap();
    let config = NivelConfig {
        sensor_address: "N1".into(),
        host_address: "C1".into(),
        poll_period: Duration::from_millis(20),
        timeout: Duration::from_millis(1000),
        range_mrad: 1.51,
        status_every: 1,
        mapping: MAPPING,
    };
    let mut d = NivelDriver::new(Box::new(t), config);
    let x = (0..5).find_map(|_| d.next_reading().unwrap()).unwrap();
    assert!(x.out_of_range && !d.status_ok(), "{x:?}");
    drop(d);
    emu.stop();
}

/// Runs `body` on a thread of its own: a driver that hangs fails the test (after `limit`)
/// instead of hanging it.
fn within<T: Send + 'static>(limit: Duration, body: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(body());
    });
    rx.recv_timeout(limit).expect("the driver returned in time")
}

#[test]
fn hca_power_cycled_into_automatic_output_is_named_and_recovers() {
    // 4-byte angles: 16-byte frames take 16.7 ms at 9600 baud, the sensor sends one every
    // 10 ms: once it restarts in automatic output the line is never quiet. A poll may still
    // take a streamed frame for its reply (no transaction ids); the first drain that finds
    // the stream running (bytes arrive while the driver waits for its next poll) gives up.
    let s = scene(2.0, -1.0, 0.0, "");
    let res = Resolution::BCD4_DEG_0_0001;
    let options = hca::HcaOptions {
        baud: 9600,
        address: 0,
        angle_bytes: res.bytes,
        decimals: res.decimals,
        to_device: Box::new(|eta, theta| MAPPING.invert(eta, theta)),
        auto_at_start: false,
    };
    let emu = hca::spawn_pty_power_cycling(s, monotonic_ns(), options, 20).unwrap();
    let t = SerialTransport::open(emu.path(), 9600).unwrap();
    let mut d = HcaDriver::new(Box::new(t), hca_config(OutputMode::Polled, res, 200));
    let (before, error, error_after_ms, never_quiet, errors, after) =
        within(Duration::from_secs(60), move || {
            d.start().unwrap();
            let mut before = 0;
            let mut last_ns = monotonic_ns();
            let error = loop {
                match d.next_reading() {
                    Ok(Some(_)) => {
                        before += 1;
                        last_ns = monotonic_ns();
                    }
                    Ok(None) => {}
                    Err(e) => break e,
                }
                assert!(before < 1000, "the line never went busy");
            };
            let error_after_ms = (monotonic_ns() - last_ns) / 1_000_000;
            let (never_quiet, errors) = (d.never_quiet, d.errors());
            // What the device thread does next: the link reopened, the output mode set again
            // (15 polls: the sensor restarts again after 20).
            d.start().unwrap();
            let after = (0..15)
                .filter(|_| matches!(d.next_reading(), Ok(Some(_))))
                .count();
            (before, error, error_after_ms, never_quiet, errors, after)
        });
    println!(
        "hca power-cycled: {before} readings, then `{error}` {error_after_ms} ms after the last; {after} of 15 polls after set-up"
    );
    emu.stop();
    assert!(matches!(error, TransportError::LineNeverQuiet { .. }), "{error}");
    // Acceptance: an error naming the cause within 2 s.
    assert!(error_after_ms < 2000, "{error_after_ms} ms");
    assert!(before >= 20, "{before}");
    assert_eq!(never_quiet, 1);
    assert!(errors >= 1, "counted");
    assert!(after >= 13, "back to polled output: {after} of 15");
}

#[test]
fn nivel_on_a_line_that_never_goes_quiet_names_it() {
    let line = tspose_sim::emulators::chatter::spawn_pty(vec![0x16; 8], Duration::from_millis(1)).unwrap();
    let t = SerialTransport::open(line.path(), 9600).unwrap();
    let config = NivelConfig {
        sensor_address: "N1".into(),
        host_address: "C1".into(),
        poll_period: Duration::from_millis(20),
        timeout: Duration::from_millis(250),
        range_mrad: 1.51,
        status_every: 0,
        mapping: MAPPING,
    };
    let mut d = NivelDriver::new(Box::new(t), config);
    let (r, took_ms, never_quiet) = within(Duration::from_secs(30), move || {
        let t0 = monotonic_ns();
        let r = d.next_reading();
        (r, (monotonic_ns() - t0) / 1_000_000, d.never_quiet)
    });
    line.stop();
    println!("nivel on a chattering line: {r:?} after {took_ms} ms");
    assert!(matches!(r, Err(TransportError::LineNeverQuiet { .. })), "{r:?}");
    assert!(took_ms < 2000, "{took_ms} ms");
    assert_eq!(never_quiet, 1);
}
