//! `tspose doctor LAUNCH.toml`: what can be checked of a launch file's devices without
//! starting the pipeline. Every service's config is checked as `tspose run` checks it; then,
//! per device service, its serial port (exists, may be opened read/write, is a terminal) and
//! the instrument itself through the service's own driver (GeoCOM: name, serial number and
//! firmware; HCA / Nivel: one valid frame; GenICam: the camera opens with the configured pixel
//! format and region), each bounded in time; a warning for a live view served beyond loopback;
//! then the system: room in `/dev/shm` for the topics (the figure computed from the message
//! and frame sizes, [`crate::launchfile::shm`]), and the PM QoS request of `[realtime]`. One
//! table; every failure says the fix; warnings do not fail.
//!
//! Doctor has no run directory: `${run_dir}` expands to a temporary one, and a port there
//! (an emulator service's link) is reported as provided at run time.

use crate::launchfile::{LaunchFile, shm};
use crate::registry::Ports;
use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use tspose_camera::{CameraConfig, CameraSourceKind};
use tspose_devices::geocom::{CallError, Client, ClientConfig, InfoError, instrument_info};
use tspose_devices::{LinkConfig, TransportError};
use tspose_inclinometer::{InclinometerConfig, TiltSourceKind};
use tspose_node::ServiceContext;
use tspose_sim::emulators::service::EmulatorConfig;
use tspose_station::{StationConfig, StationSourceKind};

#[derive(clap::Args, Debug)]
pub struct DoctorArgs {
    /// The launch file to check.
    pub launch: PathBuf,
    /// Longest wait for one device's answer.
    #[arg(long, default_value_t = 3000)]
    pub device_timeout_ms: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Ok,
    Fail,
    /// Works, but think twice (the fix column says why); not a failure.
    Warn,
    /// Nothing to check (simulated, not configured, provided at run time).
    Skip,
}

impl Outcome {
    fn label(self) -> &'static str {
        match self {
            Self::Ok => "ok",
            Self::Fail => "FAIL",
            Self::Warn => "warn",
            Self::Skip => "skip",
        }
    }
}

/// One line of the table.
#[derive(Debug, Clone)]
pub struct Row {
    pub service: String,
    pub check: &'static str,
    pub outcome: Outcome,
    pub detail: String,
    /// What to do (failures only).
    pub fix: String,
}

/// A failed check: what was found and what to do.
struct Failure {
    detail: String,
    fix: String,
}

fn failure(detail: impl Into<String>, fix: impl Into<String>) -> Failure {
    Failure {
        detail: detail.into(),
        fix: fix.into(),
    }
}

struct Rows {
    rows: Vec<Row>,
}

impl Rows {
    fn push(&mut self, service: &str, check: &'static str, outcome: Outcome, detail: impl Into<String>) {
        self.rows.push(Row {
            service: service.to_string(),
            check,
            outcome,
            detail: detail.into(),
            fix: String::new(),
        });
    }

    fn fail(&mut self, service: &str, check: &'static str, f: Failure) {
        self.with_fix(service, check, Outcome::Fail, f);
    }

    fn with_fix(&mut self, service: &str, check: &'static str, outcome: Outcome, f: Failure) {
        self.rows.push(Row {
            service: service.to_string(),
            check,
            outcome,
            detail: f.detail,
            fix: f.fix,
        });
    }

    /// Ok or failed; true when ok.
    fn result(&mut self, service: &str, check: &'static str, r: Result<String, Failure>) -> bool {
        match r {
            Ok(detail) => {
                self.push(service, check, Outcome::Ok, detail);
                true
            }
            Err(f) => {
                self.fail(service, check, f);
                false
            }
        }
    }
}

pub fn run(args: &DoctorArgs) -> Result<()> {
    let lf = LaunchFile::load(&args.launch)?;
    let run_dir = std::env::temp_dir().join(format!("tspose-doctor-{}", std::process::id()));
    std::fs::create_dir_all(&run_dir).with_context(|| format!("cannot create {}", run_dir.display()))?;
    let rows = diagnose(&lf, &run_dir, Duration::from_millis(args.device_timeout_ms));
    let _ = std::fs::remove_dir_all(&run_dir);
    print!("{}", table(&rows));
    let failed = rows.iter().filter(|r| r.outcome == Outcome::Fail).count();
    if failed > 0 {
        bail!("{failed} check(s) failed");
    }
    match rows.iter().filter(|r| r.outcome == Outcome::Warn).count() {
        0 => println!("all checks passed"),
        n => println!("all checks passed, {n} warning(s)"),
    }
    Ok(())
}

/// Every check of the launch file, in order: per service, then the system.
pub fn diagnose(lf: &LaunchFile, run_dir: &Path, device_budget: Duration) -> Vec<Row> {
    let mut rows = Rows { rows: Vec::new() };
    let scene = match &lf.scene {
        None => None,
        Some(scene) => {
            let path = run_dir.join("scene.toml");
            match toml::to_string(scene)
                .map_err(|e| e.to_string())
                .and_then(|text| std::fs::write(&path, text).map_err(|e| e.to_string()))
            {
                Ok(()) => Some(path),
                Err(e) => {
                    rows.fail(
                        "(launch file)",
                        "scene",
                        failure(
                            format!("cannot write the scene to {}: {e}", path.display()),
                            "check the temporary directory ($TMPDIR)",
                        ),
                    );
                    None
                }
            }
        }
    };
    let contexts = lf.contexts(&lf.instance, run_dir, 0, scene);
    let emulators: Vec<(String, String)> = lf
        .services
        .iter()
        .zip(&contexts)
        .filter(|(s, _)| s.kind == "emulator")
        .filter_map(|(s, ctx)| {
            let c = ctx.config::<EmulatorConfig>().ok()?;
            Some((s.name.clone(), c.link.or(c.tcp)?))
        })
        .collect();
    let env = Env {
        run_dir,
        emulators: &emulators,
        budget: device_budget,
    };
    // The ports of the services whose config passed (for the shared memory).
    let mut checked_ports: Vec<(usize, Ports)> = Vec::new();
    for (i, (entry, ctx)) in lf.services.iter().zip(&contexts).enumerate() {
        let name = entry.name.as_str();
        match crate::registry::kind(&entry.kind).and_then(|k| k.check(ctx)) {
            Ok(ports) => checked_ports.push((i, ports)),
            Err(e) => {
                let genicam_missing = !tspose_camera::GENICAM_BUILT
                    && format!("{e:#}").contains(tspose_camera::GENICAM_MISSING);
                let fix = if genicam_missing {
                    "rebuild with the camera: `cargo build --release -p tspose --features genicam` \
                     (Debian libaravis-dev, libusb-1.0-0-dev)"
                } else {
                    "correct this service's config in the launch file (the message names the key)"
                };
                rows.fail(name, "config", failure(format!("{e:#}"), fix));
                continue;
            }
        }
        rows.push(
            name,
            "config",
            Outcome::Ok,
            "valid (checked as `tspose run` does)",
        );
        match entry.kind.as_str() {
            "station" => station(&mut rows, name, ctx, &env),
            "inclinometer" => inclinometer(&mut rows, name, ctx, &env),
            "camera" => camera(&mut rows, name, ctx),
            "foxglove" => live_view(&mut rows, name, ctx),
            "emulator" => {
                let what = ctx
                    .config::<EmulatorConfig>()
                    .map(|c| format!("simulated (emulates {:?})", c.device).to_lowercase())
                    .unwrap_or_else(|_| "simulated".into());
                rows.push(name, "device", Outcome::Skip, what);
            }
            _ => {}
        }
    }
    let services = checked_ports
        .iter()
        .map(|(i, ports)| (&lf.services[*i], &contexts[*i], ports));
    rows.result("(system)", "shared memory", shared_memory(lf, services));
    pm_qos(&mut rows, lf);
    rows.rows
}

/// What the device checks share.
struct Env<'a> {
    run_dir: &'a Path,
    /// Emulator services and where their port appears (link path or TCP address).
    emulators: &'a [(String, String)],
    budget: Duration,
}

impl Env<'_> {
    /// A port an emulator service provides at run time: Some(row) to report instead of
    /// checking it.
    fn provided(&self, target: &str) -> Option<Result<String, Failure>> {
        let run_dir = self.run_dir.to_string_lossy();
        // As the launch file says it (the temporary run directory means nothing to the reader).
        let shown = target.replace(run_dir.as_ref(), "${run_dir}");
        if let Some((emu, _)) = self.emulators.iter().find(|(_, t)| t == target) {
            return Some(Ok(format!(
                "{shown}: provided by emulator service `{emu}` at run time"
            )));
        }
        target.starts_with(run_dir.as_ref()).then(|| {
            Err(failure(
                format!("{shown} is in the run directory, but no emulator service provides it"),
                "add an emulator service whose `link` is this path, or point the port at the device",
            ))
        })
    }
}

fn simulated(rows: &mut Rows, service: &str) {
    rows.push(service, "device", Outcome::Skip, "simulated (source = \"sim\")");
}

fn station(rows: &mut Rows, service: &str, ctx: &ServiceContext, env: &Env) {
    let Ok(c) = ctx.config::<StationConfig>() else {
        return;
    };
    let g = match (c.source, &c.geocom) {
        (StationSourceKind::Geocom, Some(g)) => g,
        _ => return simulated(rows, service),
    };
    // The key of `tspose_station::GeocomSourceConfig::crc`.
    let crc = if g.crc {
        "on (geocom.crc = true): requests carry a CRC-16 and replies must; for an instrument \
         without CRC set `crc = false` in [config.geocom]"
    } else {
        "off (geocom.crc = false): a digit changed on the line passes unseen; if the instrument \
         supports it set `crc = true` in [config.geocom]"
    };
    rows.push(service, "crc", Outcome::Ok, format!("GeoCOM CRC-16 {crc}"));
    let link = g.link();
    let target = link_target(&link);
    if let Some(r) = env.provided(&target) {
        return match r {
            Ok(d) => rows.push(service, "port", Outcome::Skip, d),
            Err(f) => rows.fail(service, "port", f),
        };
    }
    if let LinkConfig::Serial { path, .. } = &link
        && !rows.result(service, "port", check_port(path))
    {
        return;
    }
    let per_call = Duration::from_millis(g.timeout_ms.max(1000)).min(env.budget);
    let connect = Duration::from_millis(g.connect_timeout_ms).min(env.budget);
    let result = link
        .open(connect)
        .map_err(|e| open_failure(&e, &link))
        .and_then(|transport| {
            let config = ClientConfig {
                reconnect_after_timeouts: 0,
                ..g.client()
            };
            let mut client = Client::new(transport, config);
            let info =
                instrument_info(&mut client, per_call).map_err(|e| geocom_failure(&e, &link, g.crc))?;
            Ok(format!("{info} ({})", client.describe()))
        });
    rows.result(service, "instrument", result);
}

fn inclinometer(rows: &mut Rows, service: &str, ctx: &ServiceContext, env: &Env) {
    let Ok(c) = ctx.config::<InclinometerConfig>() else {
        return;
    };
    if c.source == TiltSourceKind::Sim {
        return simulated(rows, service);
    }
    let table = if c.source == TiltSourceKind::Hca {
        "hca"
    } else {
        "nivel"
    };
    let (link, driver, _) = match tspose_inclinometer::device_link(&c) {
        Ok(x) => x,
        Err(e) => {
            return rows.fail(
                service,
                "config",
                failure(e.to_string(), "correct this service's config in the launch file"),
            );
        }
    };
    let target = link_target(&link);
    if let Some(r) = env.provided(&target) {
        return match r {
            Ok(d) => rows.push(service, "port", Outcome::Skip, d),
            Err(f) => rows.fail(service, "port", f),
        };
    }
    if !rows.result(service, "port", check_port(&target)) {
        return;
    }
    let baud = match &link {
        LinkConfig::Serial { baud, .. } => *baud,
        LinkConfig::Tcp { .. } => 0,
    };
    let silent_fix = format!(
        "check the sensor's power and cable, its address, and that it is set to {baud} baud 8N1 \
         like `{table}.baud` (a sensor at another rate does not answer)"
    );
    let result = link
        .open(Duration::from_secs(2).min(env.budget))
        .map_err(|e| open_failure(&e, &link))
        .and_then(|transport| {
            let mut d = driver.driver(transport);
            d.start()
                .map_err(|e| failure(format!("set-up: {e}"), silent_fix.clone()))?;
            let deadline = Instant::now() + env.budget;
            loop {
                match d.next_reading() {
                    Ok(Some(r)) => {
                        let t = if r.temperature_c.is_finite() {
                            format!(", {:.1} °C", r.temperature_c)
                        } else {
                            String::new()
                        };
                        return Ok(format!(
                            "one valid frame: η = {:.4}°, θ = {:.4}°{t}{} (at {baud} baud)",
                            r.eta_rad.to_degrees(),
                            r.theta_rad.to_degrees(),
                            if r.out_of_range { ", out of range" } else { "" }
                        ));
                    }
                    Ok(None) if Instant::now() < deadline => {}
                    Ok(None) => {
                        return Err(failure(
                            format!(
                                "no valid frame within {:.1} s at {baud} baud ({} bad frames or timeouts)",
                                env.budget.as_secs_f64(),
                                d.errors()
                            ),
                            silent_fix.clone(),
                        ));
                    }
                    Err(e) => return Err(failure(format!("link failed: {e}"), silent_fix.clone())),
                }
            }
        });
    rows.result(service, "sensor", result);
}

/// The live view's address: anything but loopback serves every frame and pose to the network.
fn live_view(rows: &mut Rows, service: &str, ctx: &ServiceContext) {
    let Ok(c) = ctx.config::<tspose_foxglove::FoxgloveConfig>() else {
        return;
    };
    let loopback = c
        .address
        .parse::<std::net::IpAddr>()
        .is_ok_and(|a| a.is_loopback());
    if loopback {
        return rows.push(
            service,
            "address",
            Outcome::Ok,
            format!("{}:{}: loopback only", c.address, c.port),
        );
    }
    rows.with_fix(
        service,
        "address",
        Outcome::Warn,
        failure(
            format!(
                "{}:{}: the live view (frames, poses, the pipeline's health) is served beyond this host",
                c.address, c.port
            ),
            format!(
                "bind `address = \"127.0.0.1\"` and reach it through a tunnel (`ssh -L {0}:127.0.0.1:{0} HOST`), \
                 or keep {1}:{0} behind a firewall",
                c.port, c.address
            ),
        ),
    );
}

fn camera(rows: &mut Rows, service: &str, ctx: &ServiceContext) {
    let Ok(c) = ctx.config::<CameraConfig>() else {
        return;
    };
    if c.source == CameraSourceKind::Sim {
        return simulated(rows, service);
    }
    let result = tspose_camera::probe(&c).map_err(|e| {
        failure(
            e.to_string(),
            "check that the camera is connected and powered (`arv-tool-0.8` lists it), \
             `genicam.device_id`, and that the region fits the sensor and its increments; \
             GigE Vision: the host's interface on the camera's subnet",
        )
    });
    rows.result(service, "camera", result);
}

fn link_target(link: &LinkConfig) -> String {
    match link {
        LinkConfig::Serial { path, .. } => path.clone(),
        LinkConfig::Tcp { addr } => addr.clone(),
    }
}

/// The port exists, this user may open it for reading and writing, and it is a terminal.
fn check_port(path: &str) -> Result<String, Failure> {
    use rustix::fs::{Mode, OFlags};
    use rustix::io::Errno;
    let flags = OFlags::RDWR | OFlags::NOCTTY | OFlags::NONBLOCK | OFlags::CLOEXEC;
    match rustix::fs::open(path, flags, Mode::empty()) {
        Err(Errno::NOENT) => Err(failure(
            format!("{path}: no such device"),
            "connect the device and check the path (`ls -l /dev/serial/by-id/`); a udev rule \
             gives it a stable name",
        )),
        Err(Errno::ACCESS | Errno::PERM) => Err(failure(
            format!("{path}: permission denied"),
            format!(
                "add the user to the port's group: `sudo usermod -aG dialout $USER`, then log in \
                 again (`ls -l {path}` shows the group)"
            ),
        )),
        Err(Errno::BUSY) => Err(failure(
            format!("{path}: in use"),
            format!("another process holds the port (a running `tspose run`? `fuser {path}`)"),
        )),
        Err(e) => Err(failure(
            format!("{path}: cannot open: {e}"),
            "check the path and the device",
        )),
        Ok(fd) if !rustix::termios::isatty(&fd) => Err(failure(
            format!("{path} is not a terminal"),
            "point `port` at the serial device (/dev/ttyUSB*, /dev/ttyS*, /dev/serial/by-id/…)",
        )),
        Ok(_) => Ok(format!("{path}: a terminal, read/write")),
    }
}

fn open_failure(e: &TransportError, link: &LinkConfig) -> Failure {
    let fix = match link {
        LinkConfig::Serial { path, .. } => {
            format!("another process may hold the port (`fuser {path}`); check the device")
        }
        LinkConfig::Tcp { addr } => format!(
            "check that the instrument (or its serial-to-TCP bridge) listens on {addr} and that \
             this host reaches it"
        ),
    };
    failure(format!("cannot open: {e}"), fix)
}

fn geocom_failure(e: &InfoError, link: &LinkConfig, crc: bool) -> Failure {
    let line = match link {
        LinkConfig::Serial { baud, .. } => format!(
            "that its GeoCOM interface is on this port at {baud} baud 8N1 like `geocom.baud` \
             (an instrument at another rate does not answer)"
        ),
        LinkConfig::Tcp { addr } => format!("that GeoCOM is served on {addr}"),
    };
    let fix = match e {
        InfoError::Call {
            source: CallError::Timeout(_),
            ..
        } => format!("check the instrument's power and cable, and {line}"),
        InfoError::Call {
            source: CallError::Corrupt(_),
            ..
        } => format!(
            "replies arrive corrupt: check {line}, and `geocom.crc` (now {crc}) against the instrument"
        ),
        InfoError::Call {
            source: CallError::Com(_),
            ..
        } => format!("the instrument rejected the request: check `geocom.crc` (now {crc}) and {line}"),
        InfoError::Call { .. } => "the link failed: check the cable and the device".into(),
        InfoError::ReturnCode { .. } | InfoError::Reply { .. } => {
            "not a GeoCOM instrument this client knows (TPS1200 / TS30 / TM30 or later), or its \
             firmware lacks the RPC"
                .into()
        }
    };
    failure(e.to_string(), fix)
}

/// The topics' shared memory as `tspose run` computes it (and refuses), against `/dev/shm`.
fn shared_memory<'a>(
    lf: &LaunchFile,
    services: impl IntoIterator<Item = (&'a crate::launchfile::ServiceEntry, &'a ServiceContext, &'a Ports)>,
) -> Result<String, Failure> {
    const MIB: f64 = 1_048_576.0;
    let fix = "enlarge /dev/shm (`sudo mount -o remount,size=2G /dev/shm`, a tmpfs line in /etc/fstab; \
               Docker: `--shm-size`), remove iceoryx2 files of crashed runs, or lower the named topic's \
               max_subscribers / buffer / history";
    let need = shm::need(lf, services).map_err(|e| failure(format!("{e:#}"), fix))?;
    let free = shm::free_bytes().map_err(|e| {
        failure(
            format!("{e:#}"),
            "mount a tmpfs on /dev/shm (iceoryx2 keeps its topics there)",
        )
    })?;
    let text = format!(
        "{}: {:.0} MiB free, the topics need {}",
        shm::SHM_DIR,
        free as f64 / MIB,
        need.describe()
    );
    match need.check_fits(free) {
        Ok(()) => Ok(text),
        Err(e) => Err(failure(format!("{e:#}"), fix)),
    }
}

fn pm_qos(rows: &mut Rows, lf: &LaunchFile) {
    const PATH: &str = "/dev/cpu_dma_latency";
    let Some(us) = lf.realtime.cpu_dma_latency_us else {
        return rows.push(
            "(system)",
            "PM QoS",
            Outcome::Skip,
            "not requested ([realtime] cpu_dma_latency_us unset)",
        );
    };
    let result = match std::fs::OpenOptions::new().write(true).open(PATH) {
        Ok(_) => Ok(format!("{PATH} writable ({us} µs can be requested)")),
        Err(e) if e.kind() == std::io::ErrorKind::PermissionDenied => Err(failure(
            format!("{PATH}: permission denied"),
            "run the launcher as root, or let its user write the file (udev rule \
             `KERNEL==\"cpu_dma_latency\", GROUP=\"tspose\", MODE=\"0660\"`), or remove \
             [realtime] cpu_dma_latency_us",
        )),
        Err(e) => Err(failure(
            format!("{PATH}: {e}"),
            "this kernel offers no PM QoS device: remove [realtime] cpu_dma_latency_us",
        )),
    };
    rows.result("(system)", "PM QoS", result);
}

/// The table: service, check, result, detail, and the fix of every failure.
pub fn table(rows: &[Row]) -> String {
    let header = ["SERVICE", "CHECK", "RESULT", "DETAIL", "FIX"];
    let cells: Vec<[&str; 5]> = rows
        .iter()
        .map(|r| {
            [
                r.service.as_str(),
                r.check,
                r.outcome.label(),
                r.detail.as_str(),
                r.fix.as_str(),
            ]
        })
        .collect();
    let mut width = header.map(|h| h.chars().count());
    for c in &cells {
        for (w, s) in width.iter_mut().zip(c) {
            *w = (*w).max(s.chars().count());
        }
    }
    let line = |c: [&str; 5]| {
        let mut out = String::new();
        for (i, (s, w)) in c.iter().zip(width).enumerate() {
            if i == 4 {
                out.push_str(s);
            } else {
                out.push_str(s);
                out.push_str(&" ".repeat(w - s.chars().count() + 2));
            }
        }
        out.trim_end().to_string() + "\n"
    };
    let mut out = line(header);
    for c in cells {
        out.push_str(&line(c));
    }
    out
}
