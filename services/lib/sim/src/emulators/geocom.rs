//! An emulated GeoCOM total station. It powered on some time before the run (its clock is
//! milliseconds since then, reported in DistTime), measures at `station.rate_hz` of the scene
//! while it tracks, and answers the RPCs a tracking client uses: COM_NullProc,
//! AUS_SetUserAtrState / AUS_SetUserLockState, TMC_SetEdmMode, AUT_FineAdjust, AUT_LockIn,
//! TMC_DoMeasure, MOT_ReadLockStatus, TMC_GetFullMeas and TMC_GetSimpleMea, and the
//! identification RPCs CSV_GetInstrumentName, CSV_GetInstrumentNo and CSV_GetSWVersion
//! (fixed values, [`INSTRUMENT_NAME`] and the like). Replies carry
//! a CRC-16/ARC field when the request did. Like the instrument it is synchronous: a request
//! is read, answered (paced at the baud), then the next one. Lock losses of the scene drop
//! the lock and stop the distance measurement until the client locks in again.

use super::{
    DeviceLink, EmulatorHandle, Fault, FaultCounts, FaultPlan, Pacer, monotonic_ns, pty_pair, tcp_link,
};
use crate::scene::Scene;
use crate::sensors::{STREAM_STATION, Schedule, sample_rng};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::io;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// The instrument was switched on this long before scene time 0 (its clock's origin).
pub const POWER_ON_BEFORE_EPOCH_MS: u64 = 3_723_000;
/// What CSV_GetInstrumentName (5004) answers.
pub const INSTRUMENT_NAME: &str = "TS30 0.5";
/// What CSV_GetInstrumentNo (5003) answers.
pub const INSTRUMENT_SERIAL: u32 = 362_042;
/// What CSV_GetSWVersion (5034) answers: release, version, subversion.
pub const FIRMWARE: (u32, u32, u32) = (3, 4, 1);
/// From the end of a measurement to its result being available.
const PROCESSING_NS: u64 = 2_000_000;

const RC_COM_CHECKSUM: u32 = 3101;
const RC_COM_PROC_UNAVAIL: u32 = 3081;

fn crc16_arc(data: &[u8]) -> u16 {
    let mut crc = 0u16;
    for &b in data {
        crc ^= u16::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xA001
            } else {
                crc >> 1
            };
        }
    }
    crc
}

struct Request {
    rpc: u32,
    trid: u32,
    crc: bool,
    params: Vec<String>,
}

/// `%R1Q,<rpc>[,<trid>[,<crc>]]:<params>`; `Err(trid)` when the CRC does not match.
fn parse_request(line: &str) -> Option<Result<Request, u32>> {
    let start = line.find("%R1Q")?;
    let line = line.get(start..)?;
    let (header, params) = line.split_once(':')?;
    let f: Vec<&str> = header.split(',').collect();
    let rpc = f.get(1)?.parse().ok()?;
    let trid = f.get(2).map_or(Some(0), |t| t.parse().ok())?;
    let crc = match f.get(3) {
        Some(c) => {
            let sent: u16 = c.parse().ok()?;
            let body = format!("%R1Q,{},{}:{params}", f.get(1)?, f.get(2)?);
            if crc16_arc(body.as_bytes()) != sent {
                return Some(Err(trid));
            }
            true
        }
        None => false,
    };
    let params = if params.is_empty() {
        Vec::new()
    } else {
        params.split(',').map(str::to_string).collect()
    };
    Some(Ok(Request {
        rpc,
        trid,
        crc,
        params,
    }))
}

fn reply_line(com_rc: u32, trid: u32, crc: bool, body: &str) -> String {
    if crc {
        let c = crc16_arc(format!("%R1P,{com_rc},{trid}:{body}").as_bytes());
        format!("%R1P,{com_rc},{trid},{c}:{body}")
    } else {
        format!("%R1P,{com_rc},{trid}:{body}")
    }
}

struct Instrument {
    scene: Scene,
    schedule: Schedule,
    epoch_ns: u64,
    atr: bool,
    lock_mode: bool,
    locked: bool,
    edm_running: bool,
    frozen: Option<(f64, f64)>,
    entered: Vec<bool>,
    plan: FaultPlan,
    counts: Arc<FaultCounts>,
    rng: ChaCha8Rng,
}

impl Instrument {
    fn scene_time_s(&self, now_ns: u64) -> f64 {
        (now_ns as f64 - self.epoch_ns as f64) * 1e-9
    }

    fn in_lock_loss(&self, t_s: f64) -> Option<usize> {
        self.plan.faults().lock_loss.iter().position(|l| l.contains(t_s))
    }

    /// Index of the newest measurement available at `now_ns`.
    fn latest_k(&self, now_ns: u64) -> u64 {
        let t = now_ns.saturating_sub(PROCESSING_NS);
        t.saturating_sub(self.schedule.epoch_ns) / self.schedule.period_ns
    }

    fn angles(&self, k: u64) -> (f64, f64, f64) {
        let m = self
            .scene
            .station_sample(k, self.schedule.scene_time_s(k))
            .measurement;
        (m.hz_rad, m.zenith_rad, m.slope_distance_m)
    }

    fn update_lock(&mut self, now_ns: u64) {
        if let Some(i) = self.in_lock_loss(self.scene_time_s(now_ns))
            && !self.entered.get(i).copied().unwrap_or(true)
        {
            if let Some(e) = self.entered.get_mut(i) {
                *e = true;
            }
            if self.locked {
                let (hz, v, _) = self.angles(self.latest_k(now_ns));
                self.frozen = Some((hz, v));
            }
            self.locked = false;
            self.edm_running = false;
            self.counts.lock_loss.fetch_add(1, Ordering::Relaxed);
        }
    }

    fn full_meas(&mut self, now_ns: u64) -> (u32, String) {
        let k = self.latest_k(now_ns);
        let (hz, v, d) = self.angles(k);
        let dist_time_ms =
            POWER_ON_BEFORE_EPOCH_MS + (self.schedule.time_ns(k).saturating_sub(self.epoch_ns)) / 1_000_000;
        let angle_acc = (self.scene.station.station_angle_arcsec / 3600.0).to_radians();
        if self.locked && self.edm_running {
            (
                0,
                format!(
                    "{hz:.10},{v:.10},{angle_acc:.10},0.0000000000,0.0000000000,0.0000048481,{d:.5},{dist_time_ms}"
                ),
            )
        } else {
            let (hz, v) = if self.locked {
                (hz, v)
            } else {
                self.frozen.unwrap_or((hz, v))
            };
            (
                1285,
                format!(
                    "{hz:.10},{v:.10},{angle_acc:.10},0.0000000000,0.0000000000,0.0000048481,0.00000,{dist_time_ms}"
                ),
            )
        }
    }

    /// The reply to one request (rc and values), or `None` for an unknown RPC.
    fn handle(&mut self, req: &Request, now_ns: u64) -> Option<(u32, String)> {
        self.update_lock(now_ns);
        let lost_now = self.in_lock_loss(self.scene_time_s(now_ns)).is_some();
        let p0 = req.params.first().map(String::as_str).unwrap_or("");
        let rc = |c: u32| Some((c, String::new()));
        match req.rpc {
            0 => rc(0),
            18005 => {
                self.atr = p0 == "1";
                rc(0)
            }
            18007 => {
                self.lock_mode = p0 == "1";
                rc(0)
            }
            2020 => rc(0),
            9037 => match (self.atr, lost_now) {
                (false, _) => rc(8714),
                (true, true) => rc(8710),
                (true, false) => rc(0),
            },
            9013 => match (self.atr && self.lock_mode, lost_now) {
                (false, _) => rc(8714),
                (true, true) => rc(8710),
                (true, false) => {
                    self.locked = true;
                    self.frozen = None;
                    rc(0)
                }
            },
            2008 => {
                self.edm_running = !matches!(p0, "0" | "3");
                rc(0)
            }
            6021 => Some((0, u8::from(self.locked).to_string())),
            5004 => Some((0, format!("\"{INSTRUMENT_NAME}\""))),
            5003 => Some((0, INSTRUMENT_SERIAL.to_string())),
            5034 => Some((0, format!("{},{},{}", FIRMWARE.0, FIRMWARE.1, FIRMWARE.2))),
            2167 => {
                let (c, values) = self.full_meas(now_ns);
                Some((c, values))
            }
            2108 => {
                let (hz, v, d) = self.angles(self.latest_k(now_ns));
                if self.locked && self.edm_running {
                    Some((0, format!("{hz:.10},{v:.10},{d:.5}")))
                } else {
                    Some((1285, format!("{hz:.10},{v:.10},0.00000")))
                }
            }
            _ => None,
        }
    }
}

/// Options of an emulated instrument.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeocomOptions {
    /// Pace replies at this baud (0: no pacing, e.g. on TCP).
    pub baud: u32,
}

/// Starts the instrument on a new pseudo-terminal pair; a driver opens [`EmulatorHandle::path`].
pub fn spawn_pty(scene: Scene, epoch_ns: u64, options: GeocomOptions) -> io::Result<EmulatorHandle> {
    let (link, slave, path) = pty_pair(options.baud)?;
    EmulatorHandle::spawn("geocom-emulator", path, Some(slave), move |stop, counts| {
        run(link, scene, epoch_ns, options, &stop, counts)
    })
}

/// Starts the instrument on a TCP listener (`127.0.0.1:0`: any free port).
pub fn spawn_tcp(
    scene: Scene,
    epoch_ns: u64,
    addr: &str,
    options: GeocomOptions,
) -> io::Result<EmulatorHandle> {
    let (link, local) = tcp_link(addr)?;
    EmulatorHandle::spawn("geocom-emulator", local, None, move |stop, counts| {
        run(link, scene, epoch_ns, options, &stop, counts)
    })
}

fn run(
    mut link: DeviceLink,
    scene: Scene,
    epoch_ns: u64,
    options: GeocomOptions,
    stop: &AtomicBool,
    counts: Arc<FaultCounts>,
) {
    let schedule = Schedule::new(epoch_ns, scene.station.rate_hz, 0.0);
    let faults = scene.faults.station.clone();
    let entered = vec![false; faults.lock_loss.len()];
    let rng = sample_rng(scene.seed, STREAM_STATION + 100, 0);
    let mut inst = Instrument {
        scene,
        schedule,
        epoch_ns,
        atr: false,
        lock_mode: false,
        locked: false,
        edm_running: false,
        frozen: None,
        entered,
        plan: FaultPlan::new(faults, |_| true),
        counts,
        rng,
    };
    let mut pacer = Pacer::new(options.baud);
    let mut pending: Vec<u8> = Vec::new();
    let mut buf = [0u8; 1024];
    while !stop.load(Ordering::Relaxed) {
        let n = match link.read(&mut buf, Duration::from_millis(5)) {
            Ok(n) => n,
            Err(_) => {
                std::thread::sleep(Duration::from_millis(5));
                continue;
            }
        };
        pending.extend_from_slice(buf.get(..n).unwrap_or(&[]));
        if pending.len() > 4096 {
            pending.clear();
        }
        while let Some(i) = pending.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = pending.drain(..=i).collect();
            // The request's own time on the wire, from its first byte.
            let received_ns = monotonic_ns() + line.len() as u64 * pacer.byte_ns();
            let text = String::from_utf8_lossy(&line);
            let text = text.trim_end();
            let reply = match parse_request(text) {
                None => continue,
                Some(Err(trid)) => reply_line(RC_COM_CHECKSUM, trid, true, ""),
                Some(Ok(req)) => {
                    super::sleep_until(received_ns);
                    let now = monotonic_ns();
                    let Some(out) = answer(&mut inst, &req, now) else {
                        continue;
                    };
                    out
                }
            };
            let Some(w) = link.writer() else { break };
            if pacer.write(w, reply.as_bytes()).is_err() {
                break;
            }
        }
    }
}

/// A printable character other than `%` (which starts a reply).
fn junk_char(rng: &mut ChaCha8Rng) -> char {
    let c = rng.random_range(0x21u8..=0x7E);
    char::from(if c == b'%' { b'#' } else { c })
}

/// A reply through line noise: one to three junk lines before it, and one to three of its
/// characters replaced by others.
fn line_noise(rng: &mut ChaCha8Rng, line: &str) -> String {
    let mut out = String::new();
    for _ in 0..rng.random_range(1..=3) {
        let n = rng.random_range(4..=40);
        out.extend((0..n).map(|_| junk_char(rng)));
        out.push_str("\r\n");
    }
    let mut reply: Vec<char> = line.chars().collect();
    for _ in 0..rng.random_range(1..=3) {
        let i = rng.random_range(0..reply.len().max(1));
        if let Some(c) = reply.get_mut(i) {
            let old = *c;
            while *c == old {
                *c = junk_char(rng);
            }
        }
    }
    out.extend(reply);
    out.push_str("\r\n");
    out
}

/// The reply text (with its terminator) to one request, faults applied; `None`: silence.
fn answer(inst: &mut Instrument, req: &Request, now_ns: u64) -> Option<String> {
    let line = match inst.handle(req, now_ns) {
        Some((rc, values)) => {
            let body = if values.is_empty() {
                rc.to_string()
            } else {
                format!("{rc},{values}")
            };
            reply_line(0, req.trid, req.crc, &body)
        }
        None => reply_line(RC_COM_PROC_UNAVAIL, req.trid, req.crc, ""),
    };
    inst.counts.replies.fetch_add(1, Ordering::Relaxed);
    let t_s = inst.scene_time_s(now_ns);
    if inst.plan.faults().garbage_burst.iter().any(|b| b.contains(t_s)) {
        inst.counts.add(Fault::Garbage);
        return Some(line_noise(&mut inst.rng, &line));
    }
    if req.rpc != 2167 {
        return Some(format!("{line}\r\n"));
    }
    let fault = inst.plan.next_fault();
    let fault = match fault {
        Some(Fault::BadChecksum) if !req.crc => None,
        f => f,
    };
    if let Some(f) = fault {
        inst.counts.add(f);
    }
    Some(match fault {
        None => format!("{line}\r\n"),
        Some(Fault::Timeout) => return None,
        Some(Fault::Late) => {
            std::thread::sleep(Duration::from_secs_f64(inst.plan.faults().late_reply_ms * 1e-3));
            format!("{line}\r\n")
        }
        Some(Fault::Garbage) => {
            let n = inst.rng.random_range(1..=16);
            let garbage: String = (0..n).map(|_| junk_char(&mut inst.rng)).collect();
            format!("{garbage}{line}\r\n")
        }
        Some(Fault::Truncated) => {
            // Keep the prefix, lose at least the last field.
            let last_comma = line.rfind(',').unwrap_or(line.len());
            let cut = inst.rng.random_range(5..last_comma.max(6));
            format!("{}\r\n", line.get(..cut).unwrap_or(&line))
        }
        Some(Fault::BadChecksum) => {
            let (head, body) = line.split_once(':').unwrap_or((&line, ""));
            let (pre, crc) = head.rsplit_once(',').unwrap_or((head, "0"));
            let bad = crc.parse::<u16>().unwrap_or(0).wrapping_add(1);
            format!("{pre},{bad}:{body}\r\n")
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn scene() -> Scene {
        Scene::from_toml_str(
            "[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n[[faults.station.lock_loss]]\nat_s = 1.0\nduration_s = 0.5\n",
            "t",
            Path::new("."),
        )
        .unwrap()
    }

    #[test]
    fn requests_crc_and_replies() {
        let r = parse_request("%R1Q,2167,5:0,1").unwrap().unwrap();
        assert_eq!((r.rpc, r.trid, r.crc, r.params.len()), (2167, 5, false, 2));
        let c = crc16_arc(b"%R1Q,0,11:");
        assert!(parse_request(&format!("%R1Q,0,11,{c}:")).unwrap().is_ok());
        assert_eq!(parse_request("%R1Q,0,11,1:").unwrap().err(), Some(11));
        assert!(parse_request("garbage").is_none());
        assert_eq!(crc16_arc(b"%R1P,0,11:0"), 22896);
        assert_eq!(reply_line(0, 11, true, "0"), "%R1P,0,11,22896:0");
    }

    #[test]
    fn tracks_loses_lock_and_relocks() {
        let epoch = 10_000_000_000;
        let mut inst = Instrument {
            schedule: Schedule::new(epoch, 20.0, 0.0),
            scene: scene(),
            epoch_ns: epoch,
            atr: false,
            lock_mode: false,
            locked: false,
            edm_running: false,
            frozen: None,
            entered: vec![false],
            plan: FaultPlan::new(scene().faults.station, |_| true),
            counts: Arc::new(FaultCounts::default()),
            rng: sample_rng(1, 9, 0),
        };
        let req = |rpc: u32, p: &[&str]| Request {
            rpc,
            trid: 1,
            crc: false,
            params: p.iter().map(|s| s.to_string()).collect(),
        };
        let t = epoch + 200_000_000;
        assert_eq!(inst.handle(&req(9013, &[]), t).unwrap().0, 8714);
        inst.handle(&req(18005, &["1"]), t);
        inst.handle(&req(18007, &["1"]), t);
        assert_eq!(inst.handle(&req(9013, &[]), t).unwrap().0, 0);
        assert_eq!(inst.handle(&req(2167, &["0", "1"]), t).unwrap().0, 1285);
        inst.handle(&req(2008, &["1", "1"]), t);
        let (rc, v) = inst.handle(&req(2167, &["0", "1"]), t).unwrap();
        assert_eq!(rc, 0);
        let f: Vec<&str> = v.split(',').collect();
        assert_eq!(f.len(), 8);
        // Measurement 3 (150 ms) is the newest at 200 ms; its time on the instrument's clock.
        assert_eq!(f[7].parse::<u64>().unwrap(), POWER_ON_BEFORE_EPOCH_MS + 150);
        assert!((f[6].parse::<f64>().unwrap() - 20.0).abs() < 0.01);
        let lost = epoch + 1_100_000_000;
        assert_eq!(inst.handle(&req(2167, &["0", "1"]), lost).unwrap().0, 1285);
        assert_eq!(inst.handle(&req(6021, &[]), lost).unwrap().1, "0");
        assert_eq!(inst.handle(&req(9013, &[]), lost).unwrap().0, 8710);
        let back = epoch + 1_600_000_000;
        assert_eq!(inst.handle(&req(9013, &[]), back).unwrap().0, 0);
        inst.handle(&req(2008, &["1", "1"]), back);
        assert_eq!(inst.handle(&req(2167, &["0", "1"]), back).unwrap().0, 0);
        assert_eq!(inst.counts.summary().lock_loss, 1);
        assert_eq!(inst.handle(&req(5004, &[]), back).unwrap().1, "\"TS30 0.5\"");
        assert_eq!(inst.handle(&req(5034, &[]), back).unwrap().1, "3,4,1");
    }
}
