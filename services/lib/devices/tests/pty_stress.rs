//! Stress: 10 000 malformed, truncated and random lines (or frames) through a pseudo-terminal,
//! each followed by a good one, into the real drivers. No panic; every bad item is counted
//! once; the warnings stay at about one a second; the stream recovers on the next good frame.
//! A bad item and its good successor go out in one write, and timeouts are seconds: a driver
//! cutting its wait short after a corrupt frame must not depend on the writer's scheduling.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serialport::{SerialPort, TTYPort};
use std::io::{Read, Write};
use std::time::{Duration, Instant};
use tspose_devices::geocom::{Client, ClientConfig, crc16_arc};
use tspose_devices::hca::{self, HcaConfig, HcaDriver, OutputMode, Resolution};
use tspose_devices::nivel::{self, NivelConfig, NivelDriver};
use tspose_devices::{AxisMapping, SerialTransport, TiltDriver};

const N: usize = 10_000;

fn pty() -> (TTYPort, TTYPort, String) {
    let (master, slave) = TTYPort::pair().unwrap();
    let path = slave.name().unwrap();
    (master, slave, path)
}

/// Random printable bytes without `skip`.
fn noise(rng: &mut ChaCha8Rng, skip: &[u8], printable: bool) -> Vec<u8> {
    let n = rng.random_range(1..40);
    (0..n)
        .map(|_| {
            loop {
                let b: u8 = if printable {
                    rng.random_range(0x20..0x7F)
                } else {
                    rng.random()
                };
                if !skip.contains(&b) {
                    break b;
                }
            }
        })
        .collect()
}

/// Reads one request line from the master (the responder's side).
fn read_request(master: &mut TTYPort, pending: &mut Vec<u8>, end: u8) -> Option<Vec<u8>> {
    let mut buf = [0u8; 256];
    loop {
        if let Some(i) = pending.iter().position(|&b| b == end) {
            return Some(pending.drain(..=i).collect());
        }
        match master.read(&mut buf) {
            Ok(n) => pending.extend_from_slice(&buf[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => return None,
            Err(_) => return None,
        }
    }
}

#[test]
fn geocom_client_survives_ten_thousand_bad_lines() {
    let (mut master, _slave, path) = pty();
    master.set_timeout(Duration::from_secs(10)).unwrap();
    let responder = std::thread::spawn(move || {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut pending = Vec::new();
        for i in 0..N {
            let Some(req) = read_request(&mut master, &mut pending, b'\n') else {
                return master;
            };
            let text = String::from_utf8_lossy(&req);
            let trid: u32 = text
                .split(',')
                .nth(2)
                .and_then(|t| t.split([':', ',']).next()?.parse().ok())
                .unwrap();
            let body = format!("0,{}.5,1.0,0.0,0.0,0.0,0.0,20.0,{i}", i % 7);
            let good = format!("%R1P,0,{trid}:{body}");
            let good = format!("%R1P,0,{trid},{}:{body}\r\n", crc16_arc(good.as_bytes()));
            // Bad lines never carry this request's id: the client must wait for the good one.
            let stale = format!("%R1P,0,0:{body}");
            let bad: Vec<u8> = match i % 4 {
                0 => noise(&mut rng, b"\r\n%", true)
                    .into_iter()
                    .chain(*b"\r\n")
                    .collect(),
                1 => {
                    let cut = rng.random_range(5..stale.len() - 2);
                    format!("{}\r\n", &stale[..cut]).into_bytes()
                }
                2 => format!(
                    "%R1P,0,0,{}:{body}\r\n",
                    crc16_arc(stale.as_bytes()).wrapping_add(1)
                )
                .into_bytes(),
                _ => noise(&mut rng, b"\n%", false).into_iter().chain(*b"\n").collect(),
            };
            master.write_all(&[bad, good.into_bytes()].concat()).unwrap();
        }
        master
    });
    let t = SerialTransport::open(&path, 115_200).unwrap();
    let mut c = Client::new(
        Box::new(t),
        ClientConfig {
            crc: true,
            timeout: Duration::from_secs(5),
            reconnect_after_timeouts: 0,
        },
    );
    let t0 = Instant::now();
    let mut ok = 0;
    for i in 0..N {
        let r = c.call(2167, "0,1").unwrap_or_else(|e| panic!("call {i}: {e}"));
        assert_eq!(
            r.reply.values.last().map(String::as_str),
            Some(i.to_string().as_str())
        );
        ok += 1;
    }
    let _master = responder.join().unwrap();
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "geocom: {ok} good replies, {} errors, {} warnings in {secs:.1} s",
        c.errors(),
        c.warnings_emitted()
    );
    assert_eq!(c.errors(), N as u64, "one error per bad line");
    assert!(c.warnings_emitted() as f64 <= secs + 2.0, "rate-limited");
}

#[test]
fn hca_driver_survives_ten_thousand_bad_frames() {
    let (mut master, _slave, path) = pty();
    let res = Resolution::BCD4_DEG_0_0001;
    let writer = std::thread::spawn(move || {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        // Frames without 0x68 past the sync byte: no false frame start inside them.
        let frame = |rng: &mut ChaCha8Rng| loop {
            let mut data = hca::encode_bcd(rng.random_range(-15.0..15.0), res).unwrap();
            data.extend(hca::encode_bcd(rng.random_range(-15.0..15.0), res).unwrap());
            let f = hca::encode_frame(0, hca::cmd::READ_ANGLES_REPLY, &data);
            if !f[1..].contains(&hca::SYNC) {
                break f;
            }
        };
        for i in 0..N {
            let good = frame(&mut rng);
            let bad: Vec<u8> = match i % 4 {
                0 => noise(&mut rng, &[hca::SYNC], false),
                1 => {
                    let f = frame(&mut rng);
                    f[..rng.random_range(1..f.len() - 1)].to_vec()
                }
                2 => {
                    let mut f = frame(&mut rng);
                    *f.last_mut().unwrap() ^= 0x5A;
                    f
                }
                // A well-framed reply with impossible BCD digits.
                _ => hca::encode_frame(0, hca::cmd::READ_ANGLES_REPLY, &[0x0A; 8]),
            };
            master.write_all(&[bad, good].concat()).unwrap();
        }
        master
    });
    let t = SerialTransport::open(&path, 115_200).unwrap();
    let config = HcaConfig {
        address: 0,
        resolution: res,
        mode: OutputMode::Auto,
        poll_rate_hz: 1.0,
        auto_code: 1,
        timeout: Duration::from_secs(3),
        mapping: AxisMapping::default(),
        range_deg: 15.0,
    };
    let mut d = HcaDriver::new(Box::new(t), config);
    let t0 = Instant::now();
    let mut good = 0;
    // Until the writer is done and the line has gone quiet (a timeout), or a generous deadline.
    while good < N && d.timeouts == 0 && t0.elapsed() < Duration::from_secs(300) {
        if d.next_reading().unwrap().is_some() {
            good += 1;
        }
    }
    let _master = writer.join().unwrap();
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "hca: {good} good frames, {} errors (framing {}, bad frames {}, timeouts {}), {} warnings in {secs:.1} s",
        d.errors(),
        d.framer.sync.errors,
        d.bad_frames,
        d.timeouts,
        d.warnings_emitted()
    );
    // One error per bad frame (the final timeout ends the run). With an 8-bit sum, a frame cut
    // short and glued to the next one passes the checksum about once in 256 cuts: its angles
    // then fail the BCD check (a bad frame, still one error) and the good frame it swallowed
    // is lost.
    assert_eq!(d.errors() - d.timeouts, N as u64, "one error per bad frame");
    assert!(
        good as f64 >= 0.998 * N as f64,
        "recovered on the next good frame: {good}"
    );
    assert!(d.warnings_emitted() as f64 <= secs + 2.0);
}

#[test]
fn nivel_driver_survives_ten_thousand_bad_answers() {
    let (mut master, _slave, path) = pty();
    master.set_timeout(Duration::from_secs(10)).unwrap();
    let responder = std::thread::spawn(move || {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut pending = Vec::new();
        for i in 0..N {
            let Some(_req) = read_request(&mut master, &mut pending, b'\n') else {
                return master;
            };
            let x = (i % 1000) as f64 * 0.001;
            let good = nivel::encode_answer(&format!("C1N1 X:{x:+.3} Y:-0.100 T:+21.5"));
            let bad: Vec<u8> = match i % 4 {
                0 => noise(&mut rng, &[nivel::STX, nivel::SYN], false),
                1 => {
                    let g = nivel::encode_answer("C1N1 X:+0.001 Y:+0.002 T:+20.0");
                    g[..rng.random_range(2..g.len() - 3)].to_vec()
                }
                2 => {
                    let mut g = nivel::encode_answer("C1N1 X:+0.001 Y:+0.002 T:+20.0");
                    *g.last_mut().unwrap() ^= 0x01;
                    g
                }
                _ => noise(&mut rng, &[nivel::STX, nivel::SYN], true),
            };
            master.write_all(&[bad, good].concat()).unwrap();
        }
        master
    });
    let t = SerialTransport::open(&path, 115_200).unwrap();
    let config = NivelConfig {
        sensor_address: "N1".into(),
        host_address: "C1".into(),
        poll_period: Duration::ZERO,
        timeout: Duration::from_secs(5),
        range_mrad: 1.51,
        status_every: 0,
        mapping: AxisMapping::default(),
    };
    let mut d = NivelDriver::new(Box::new(t), config);
    let t0 = Instant::now();
    let mut good = 0;
    for i in 0..N {
        let s = d.next_reading().unwrap().unwrap_or_else(|| panic!("sample {i}"));
        // The default mapping: η is the device's X.
        assert!((s.eta_rad * 1e3 - (i % 1000) as f64 * 0.001).abs() < 1e-9);
        good += 1;
    }
    let _master = responder.join().unwrap();
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "nivel: {good} good answers, {} errors, {} warnings in {secs:.1} s",
        d.errors(),
        d.warnings_emitted()
    );
    assert_eq!(d.errors(), N as u64);
    assert!(d.warnings_emitted() as f64 <= secs + 2.0);
}
