//! An emulated `0x68`-family two-axis inclinometer (Rion HCA726S-class). It measures at the
//! scene's `inclinometer.rate_hz`, answers command 0x04 (read angles, reply 0x84) and 0x0C
//! (output mode, reply 0x8C), and in automatic mode sends every measurement on its own
//! (0x04 is answered in answer mode only). The angles are the scene's (η, θ) turned into the sensor's own axes (the inverse of the
//! driver's mapping), in packed BCD of the configured resolution, followed by a
//! temperature group (±XXX.XX °C, 3 bytes).

use super::{DeviceLink, EmulatorHandle, Fault, FaultCounts, FaultPlan, Pacer, monotonic_ns, pty_pair};
use crate::scene::Scene;
use crate::sensors::{STREAM_INCLINOMETER, Schedule, sample_rng};
use rand::Rng;
use std::io;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

const SYNC: u8 = 0x68;
const TEMPERATURE_C: f64 = 25.0;

/// (η, θ) in radians to the sensor's (x, y) in radians.
pub type ToDeviceAxes = Box<dyn Fn(f64, f64) -> (f64, f64) + Send>;

pub struct HcaOptions {
    pub baud: u32,
    pub address: u8,
    /// 4 (±XXX.XXXX°) or 3 bytes an angle.
    pub angle_bytes: usize,
    pub decimals: u32,
    pub to_device: ToDeviceAxes,
    /// Start in automatic output (else in answer mode until command 0x0C says otherwise).
    pub auto_at_start: bool,
}

fn checksum(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0u8, |s, &b| s.wrapping_add(b))
}

fn frame(addr: u8, cmd: u8, data: &[u8]) -> Vec<u8> {
    let mut f = vec![SYNC, 4 + data.len() as u8, addr, cmd];
    f.extend_from_slice(data);
    let cs = checksum(f.get(1..).unwrap_or(&[]));
    f.push(cs);
    f
}

/// Sign nibble then digits, saturating at the largest value the format holds.
fn bcd(value: f64, bytes: usize, decimals: u32) -> Vec<u8> {
    let digits = bytes as u32 * 2 - 1;
    let max = 10u64.pow(digits) - 1;
    let scaled = (value.abs() * 10f64.powi(decimals as i32)).round();
    let mut v = if scaled.is_finite() {
        (scaled as u64).min(max)
    } else {
        max
    };
    let negative = value < 0.0 && v > 0;
    let mut nibbles = vec![0u8; bytes * 2];
    for n in nibbles.iter_mut().skip(1).rev() {
        *n = (v % 10) as u8;
        v /= 10;
    }
    if let Some(first) = nibbles.first_mut() {
        *first = u8::from(negative);
    }
    nibbles.chunks(2).map(|c| (c[0] << 4) | c[1]).collect()
}

pub fn spawn_pty(scene: Scene, epoch_ns: u64, options: HcaOptions) -> io::Result<EmulatorHandle> {
    spawn(scene, epoch_ns, options, None)
}

/// A sensor on a loose power connector: after every `polls` read requests it answers, it
/// restarts in automatic output (as a sensor configured so does); a polled driver then finds
/// the line busy until it sets the output mode again.
pub fn spawn_pty_power_cycling(
    scene: Scene,
    epoch_ns: u64,
    options: HcaOptions,
    polls: u64,
) -> io::Result<EmulatorHandle> {
    spawn(scene, epoch_ns, options, Some(polls))
}

/// A line that is busy for good once the sensor streams: a static target 20 m out read at
/// 100 Hz, 4-byte angles at 9600 baud (16-byte frames take 16.7 ms, one is due every 10 ms),
/// restarting in automatic output after every `polls` polls.
pub fn spawn_pty_streaming_after(polls: u64) -> io::Result<EmulatorHandle> {
    let scene = Scene::from_toml_str(
        "[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n[inclinometer]\nrate_hz = 100.0\n",
        "streaming sensor",
        std::path::Path::new("."),
    )
    .map_err(io::Error::other)?;
    let options = HcaOptions {
        baud: 9600,
        address: 0,
        angle_bytes: 4,
        decimals: 4,
        to_device: Box::new(|eta, theta| (eta, theta)),
        auto_at_start: false,
    };
    spawn_pty_power_cycling(scene, monotonic_ns(), options, polls)
}

fn spawn(
    scene: Scene,
    epoch_ns: u64,
    options: HcaOptions,
    auto_after_polls: Option<u64>,
) -> io::Result<EmulatorHandle> {
    let (link, slave, path) = pty_pair(options.baud)?;
    EmulatorHandle::spawn("hca-emulator", path, Some(slave), move |stop, counts| {
        run(link, scene, epoch_ns, options, auto_after_polls, &stop, counts)
    })
}

struct Sensor {
    scene: Scene,
    schedule: Schedule,
    options: HcaOptions,
}

impl Sensor {
    fn angles_frame(&self, k: u64) -> Vec<u8> {
        let s = self.scene.tilt_sample(k, self.schedule.scene_time_s(k));
        let (x, y) = (self.options.to_device)(s.reading.eta_rad, s.reading.theta_rad);
        let (n, d) = (self.options.angle_bytes, self.options.decimals);
        let mut data = bcd(x.to_degrees(), n, d);
        data.extend(bcd(y.to_degrees(), n, d));
        data.extend(bcd(TEMPERATURE_C, 3, 2));
        frame(self.options.address, 0x84, &data)
    }

    fn latest_k(&self, now_ns: u64) -> u64 {
        now_ns.saturating_sub(self.schedule.epoch_ns) / self.schedule.period_ns
    }
}

struct Out {
    rng: rand_chacha::ChaCha8Rng,
    pacer: Pacer,
    counts: Arc<FaultCounts>,
}

impl Out {
    /// Sends one angle frame with the plan's fault; false if the link failed.
    fn send(&mut self, link: &mut DeviceLink, plan: &mut FaultPlan, frame: Vec<u8>, late_ms: f64) -> bool {
        self.counts.replies.fetch_add(1, Ordering::Relaxed);
        let fault = plan.next_fault();
        if let Some(f) = fault {
            self.counts.add(f);
        }
        let bytes = match fault {
            None => frame,
            Some(Fault::Timeout) => return true,
            Some(Fault::Late) => {
                std::thread::sleep(Duration::from_secs_f64(late_ms * 1e-3));
                frame
            }
            Some(Fault::Garbage) => {
                let n = self.rng.random_range(1..=12);
                let mut g: Vec<u8> = (0..n)
                    .map(|_| {
                        let b: u8 = self.rng.random();
                        if b == SYNC { 0x69 } else { b }
                    })
                    .collect();
                g.extend(frame);
                g
            }
            Some(Fault::Truncated) => {
                let cut = self.rng.random_range(2..frame.len().saturating_sub(1).max(3));
                frame.get(..cut).unwrap_or(&[]).to_vec()
            }
            Some(Fault::BadChecksum) => {
                let mut f = frame;
                if let Some(cs) = f.last_mut() {
                    *cs = cs.wrapping_add(1);
                }
                f
            }
        };
        match link.writer() {
            Some(w) => self.pacer.write(w, &bytes).is_ok(),
            None => true,
        }
    }
}

fn run(
    mut link: DeviceLink,
    scene: Scene,
    epoch_ns: u64,
    options: HcaOptions,
    auto_after_polls: Option<u64>,
    stop: &AtomicBool,
    counts: Arc<FaultCounts>,
) {
    let faults = scene.faults.inclinometer.clone();
    let mut polls = 0u64;
    let mut auto = options.auto_at_start;
    let sensor = Sensor {
        schedule: Schedule::new(epoch_ns, scene.inclinometer.rate_hz, 0.0),
        scene,
        options,
    };
    // Automatic output cannot show a missing or late reply: those faults are polled-mode only.
    let mut auto_plan = FaultPlan::new(faults.clone(), |f| !matches!(f, Fault::Timeout | Fault::Late));
    let mut polled_plan = FaultPlan::new(faults, |_| true);
    let mut out = Out {
        rng: sample_rng(sensor.scene.seed, STREAM_INCLINOMETER + 100, 0),
        pacer: Pacer::new(sensor.options.baud),
        counts,
    };
    let mut next_k = sensor.latest_k(monotonic_ns()) + 1;
    let mut pending: Vec<u8> = Vec::new();
    let mut buf = [0u8; 256];
    let late_ms = sensor.scene.faults.inclinometer.late_reply_ms;
    while !stop.load(Ordering::Relaxed) {
        let now = monotonic_ns();
        if now >= sensor.schedule.time_ns(next_k) {
            let k = sensor.latest_k(now);
            if auto && !out.send(&mut link, &mut auto_plan, sensor.angles_frame(k), late_ms) {
                std::thread::sleep(Duration::from_millis(5));
            }
            next_k = k + 1;
        }
        // Commands are read between frames even when the output cannot keep up with the
        // rate (a slow line): the sensor's receiver works while it sends.
        let due = sensor.schedule.time_ns(next_k);
        let wait = Duration::from_nanos(due.saturating_sub(monotonic_ns()).min(5_000_000));
        let n = match link.read(&mut buf, wait) {
            Ok(n) => n,
            Err(_) => {
                std::thread::sleep(Duration::from_millis(5));
                continue;
            }
        };
        pending.extend_from_slice(buf.get(..n).unwrap_or(&[]));
        loop {
            let Some(start) = pending.iter().position(|&b| b == SYNC) else {
                pending.clear();
                break;
            };
            pending.drain(..start);
            let Some(&len) = pending.get(1) else { break };
            if !(4..=28).contains(&len) {
                pending.drain(..1);
                continue;
            }
            let total = usize::from(len) + 1;
            if pending.len() < total {
                break;
            }
            let f: Vec<u8> = pending.drain(..total).collect();
            let body = f.get(1..usize::from(len)).unwrap_or(&[]);
            if checksum(body) != f.get(usize::from(len)).copied().unwrap_or(0) {
                continue;
            }
            let (addr, cmd) = (f.get(2).copied().unwrap_or(0), f.get(3).copied().unwrap_or(0));
            if addr != sensor.options.address {
                continue;
            }
            // A reply follows the command's own time on the wire (the output stream does not
            // wait for it: the receiver works while the sensor sends).
            let received_ns = monotonic_ns() + total as u64 * out.pacer.byte_ns();
            match cmd {
                // In automatic output the stream carries the angles: no separate answer.
                0x04 if auto => {}
                0x04 => {
                    super::sleep_until(received_ns);
                    let k = sensor.latest_k(monotonic_ns());
                    out.send(&mut link, &mut polled_plan, sensor.angles_frame(k), late_ms);
                    polls += 1;
                    if auto_after_polls.is_some_and(|n| n > 0 && polls.is_multiple_of(n)) {
                        tracing::info!(polls, "hca emulator: power cycle, back in automatic output");
                        auto = true;
                    }
                }
                0x0C => {
                    super::sleep_until(received_ns);
                    auto = f.get(4).copied().unwrap_or(0) != 0;
                    let reply = frame(sensor.options.address, 0x8C, &[0x00]);
                    if let Some(w) = link.writer() {
                        let _ = out.pacer.write(w, &reply);
                    }
                }
                _ => {}
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn bcd_and_frames() {
        assert_eq!(super::bcd(-26.876, 4, 4), [0x10, 0x26, 0x87, 0x60]);
        assert_eq!(super::bcd(-2.87, 3, 2), [0x10, 0x02, 0x87]);
        assert_eq!(super::bcd(1000.0, 3, 3), [0x09, 0x99, 0x99]);
        assert_eq!(super::bcd(-0.00001, 3, 3), [0, 0, 0]);
        assert_eq!(super::frame(0, 0x04, &[]), [0x68, 0x04, 0x00, 0x04, 0x08]);
    }
}
