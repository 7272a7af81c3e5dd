//! An emulated Leica Nivel210/220 on an RS-485-style request/response link. It answers
//! `G A`, `G X`, `G Y`, `G T` and `G P` addressed to it (or to `N0`), measures once a
//! second, saturates at its range (answering status `F` beyond it), and does not check the
//! host's checksum, like the sensor.

use super::{DeviceLink, EmulatorHandle, Fault, FaultCounts, FaultPlan, Pacer, monotonic_ns, pty_pair};
use crate::scene::Scene;
use crate::sensors::{STREAM_INCLINOMETER, Schedule, sample_rng};
use rand::Rng;
use std::io;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

const SYN: u8 = 0x16;
const STX: u8 = 0x02;
const ETX: u8 = 0x03;
/// The sensor updates its inclinations once a second.
pub const MEASUREMENT_RATE_HZ: f64 = 1.0;

pub struct NivelOptions {
    pub baud: u32,
    /// `N1` … `NZ`.
    pub address: String,
    pub range_mrad: f64,
    /// (η, θ) in radians to the sensor's (X, Y) in radians.
    pub to_device: super::hca::ToDeviceAxes,
}

fn answer_frame(text: &str) -> Vec<u8> {
    let sum = text.bytes().fold(0u16, |s, b| s.wrapping_add(u16::from(b)));
    let mut f = vec![SYN, STX];
    f.extend_from_slice(text.as_bytes());
    f.push(ETX);
    f.extend_from_slice(&sum.to_be_bytes());
    f
}

pub fn spawn_pty(scene: Scene, epoch_ns: u64, options: NivelOptions) -> io::Result<EmulatorHandle> {
    let (link, slave, path) = pty_pair(options.baud)?;
    EmulatorHandle::spawn("nivel-emulator", path, Some(slave), move |stop, counts| {
        run(link, scene, epoch_ns, options, &stop, counts)
    })
}

fn run(
    mut link: DeviceLink,
    scene: Scene,
    epoch_ns: u64,
    options: NivelOptions,
    stop: &AtomicBool,
    counts: Arc<FaultCounts>,
) {
    let schedule = Schedule::new(epoch_ns, MEASUREMENT_RATE_HZ, 0.0);
    let mut plan = FaultPlan::new(scene.faults.inclinometer.clone(), |_| true);
    let late_ms = scene.faults.inclinometer.late_reply_ms;
    let mut rng = sample_rng(scene.seed, STREAM_INCLINOMETER + 200, 0);
    let mut pacer = Pacer::new(options.baud);
    let mut pending: Vec<u8> = Vec::new();
    let mut buf = [0u8; 256];
    while !stop.load(Ordering::Relaxed) {
        let n = match link.read(&mut buf, Duration::from_millis(5)) {
            Ok(n) => n,
            Err(_) => {
                std::thread::sleep(Duration::from_millis(5));
                continue;
            }
        };
        pending.extend_from_slice(buf.get(..n).unwrap_or(&[]));
        if pending.len() > 1024 {
            pending.clear();
        }
        while let Some(s) = pending.iter().position(|&b| b == STX) {
            let Some(e) = pending.iter().skip(s).position(|&b| b == ETX).map(|i| i + s) else {
                break;
            };
            let block: Vec<u8> = pending.drain(..=e).collect();
            let text = String::from_utf8_lossy(block.get(s + 1..e).unwrap_or(&[])).to_string();
            // "N1C1 G A": addressee, sender, command.
            let (Some(to), Some(from), Some(cmd)) = (text.get(..2), text.get(2..4), text.get(4..)) else {
                continue;
            };
            if to != options.address && to != "N0" {
                continue;
            }
            super::sleep_until(monotonic_ns() + block.len() as u64 * pacer.byte_ns());
            let now = monotonic_ns();
            let k = now.saturating_sub(epoch_ns) / schedule.period_ns;
            let sample = scene.tilt_sample(k, schedule.scene_time_s(k));
            let (x, y) = (options.to_device)(sample.reading.eta_rad, sample.reading.theta_rad);
            let r = options.range_mrad;
            let (xm, ym) = (x * 1e3, y * 1e3);
            let beyond = xm.abs() > r || ym.abs() > r;
            let (xm, ym) = (xm.clamp(-r, r), ym.clamp(-r, r));
            let t_c = 20.0 + 0.5 * (schedule.scene_time_s(k) * 0.01).sin();
            let info = match cmd.trim() {
                "G A" => format!("X:{xm:+.3} Y:{ym:+.3} T:{t_c:+.1}"),
                "G X" => format!("X:{xm:+.3}"),
                "G Y" => format!("Y:{ym:+.3}"),
                "G T" => format!("T:{t_c:+.1}"),
                "G P" => (if beyond { "F" } else { "OK" }).to_string(),
                _ => continue,
            };
            let address = if to == "N0" { options.address.as_str() } else { to };
            let frame = answer_frame(&format!("{from}{address} {info}"));
            counts.replies.fetch_add(1, Ordering::Relaxed);
            let fault = plan.next_fault();
            if let Some(f) = fault {
                counts.add(f);
            }
            let bytes = match fault {
                None => frame,
                Some(Fault::Timeout) => continue,
                Some(Fault::Late) => {
                    std::thread::sleep(Duration::from_secs_f64(late_ms * 1e-3));
                    frame
                }
                Some(Fault::Garbage) => {
                    let n = rng.random_range(1..=12);
                    let mut g: Vec<u8> = (0..n).map(|_| rng.random_range(0x20u8..0x7F)).collect();
                    g.extend(frame);
                    g
                }
                Some(Fault::Truncated) => {
                    let cut = rng.random_range(3..frame.len().saturating_sub(2).max(4));
                    frame.get(..cut).unwrap_or(&[]).to_vec()
                }
                Some(Fault::BadChecksum) => {
                    let mut f = frame;
                    if let Some(lo) = f.last_mut() {
                        *lo = lo.wrapping_add(1);
                    }
                    f
                }
            };
            let Some(w) = link.writer() else { break };
            if pacer.write(w, &bytes).is_err() {
                break;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn answer_checksum_as_in_the_manual() {
        let f = super::answer_frame("C1N1 X:-0.084 Y:+0.296 T:+24.4");
        assert_eq!(&f[f.len() - 3..], &[3, 6, 74]);
    }
}
