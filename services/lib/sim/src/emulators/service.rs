//! The emulator service (`kind = "emulator"`): one emulated instrument in a process of its
//! own, answering from the scene (faults from `[scene.faults.*]`). Its serial port appears at
//! `link` (a symbolic link to its pseudo-terminal) or, for GeoCOM, on a TCP address; the
//! device service opens that exactly as it opens a real port.

use super::{EmulatorHandle, FaultSummary, geocom, hca, nivel};
use crate::{Scene, SceneError};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use tspose_node::{EventHandler, NodeError, Runtime, ServiceContext};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EmulatedDevice {
    Geocom,
    Hca,
    Nivel,
}

/// How the emulated sensor is mounted: which of its axes shows η and θ, with which sign and
/// zero offset (the mounting the device service's `mapping` has to undo).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Mounting {
    pub eta: AxisName,
    pub theta: AxisName,
    pub zero_eta_deg: f64,
    pub zero_theta_deg: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum AxisName {
    #[serde(rename = "+x")]
    PlusX,
    #[serde(rename = "-x")]
    MinusX,
    #[serde(rename = "+y")]
    PlusY,
    #[serde(rename = "-y")]
    MinusY,
}

impl Default for Mounting {
    fn default() -> Self {
        Self {
            eta: AxisName::PlusX,
            theta: AxisName::PlusY,
            zero_eta_deg: 0.0,
            zero_theta_deg: 0.0,
        }
    }
}

impl Mounting {
    /// (η, θ) in radians to the sensor's (x, y): the reading a driver maps back with
    /// `η = s·axis − zero_η`.
    fn to_device(self) -> hca::ToDeviceAxes {
        Box::new(move |eta_rad, theta_rad| {
            let sign = |a: AxisName| match a {
                AxisName::PlusX | AxisName::PlusY => 1.0,
                AxisName::MinusX | AxisName::MinusY => -1.0,
            };
            let a = (eta_rad + self.zero_eta_deg.to_radians()) * sign(self.eta);
            let b = (theta_rad + self.zero_theta_deg.to_radians()) * sign(self.theta);
            if matches!(self.eta, AxisName::PlusX | AxisName::MinusX) {
                (a, b)
            } else {
                (b, a)
            }
        })
    }

    fn validate(&self) -> Result<(), String> {
        let is_x = |a: AxisName| matches!(a, AxisName::PlusX | AxisName::MinusX);
        if is_x(self.eta) == is_x(self.theta) {
            return Err("mounting: eta and theta must come from different axes".into());
        }
        if !(self.zero_eta_deg.is_finite() && self.zero_theta_deg.is_finite()) {
            return Err("mounting: zero offsets must be finite".into());
        }
        Ok(())
    }
}

/// The emulator service's config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmulatorConfig {
    pub device: EmulatedDevice,
    /// Where the emulated serial port appears (a symbolic link to its pseudo-terminal), e.g.
    /// `"${run_dir}/station.tty"`.
    #[serde(default)]
    pub link: Option<String>,
    /// GeoCOM only: listen on this TCP address instead (no pacing).
    #[serde(default)]
    pub tcp: Option<String>,
    /// Serial rate the replies are paced at.
    #[serde(default = "default_baud")]
    pub baud: u32,
    /// HCA: the sensor's address and angle resolution (0.0001, 0.001 or 0.01°).
    #[serde(default)]
    pub address: u8,
    #[serde(default = "default_resolution")]
    pub resolution_deg: f64,
    /// Nivel: the sensor's address (`N1` …) and range (mrad).
    #[serde(default = "default_nivel_address")]
    pub sensor_address: String,
    #[serde(default = "default_range")]
    pub range_mrad: f64,
    /// Inclinometers: how the sensor is mounted.
    #[serde(default)]
    pub mounting: Mounting,
}

fn default_baud() -> u32 {
    115_200
}
fn default_resolution() -> f64 {
    0.0001
}
fn default_nivel_address() -> String {
    "N1".into()
}
fn default_range() -> f64 {
    1.51
}

#[derive(Debug, thiserror::Error)]
pub enum EmulatorServiceError {
    #[error("emulator config: {0}")]
    Config(String),
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error("cannot start the emulator: {0}")]
    Start(std::io::Error),
    #[error("cannot link {link} to the emulated port: {source}")]
    Link { link: PathBuf, source: std::io::Error },
    #[error(
        "{link} is {found}, not a link to a pseudo-terminal an emulator made: not replaced (remove it, or choose another `link`)"
    )]
    LinkOccupied { link: PathBuf, found: String },
    #[error(transparent)]
    Node(#[from] NodeError),
}

impl EmulatorConfig {
    /// HCA angle format: (bytes an angle, decimals).
    fn hca_format(&self) -> Option<(usize, u32)> {
        [(0.0001, (4, 4)), (0.001, (3, 3)), (0.01, (3, 2))]
            .into_iter()
            .find(|(r, _)| (self.resolution_deg - r).abs() < 1e-12)
            .map(|(_, f)| f)
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.baud == 0 {
            return Err("baud must be positive".into());
        }
        match (self.device, &self.link, &self.tcp) {
            (EmulatedDevice::Geocom, None, None) => return Err("give `link` or `tcp`".into()),
            (EmulatedDevice::Geocom, Some(_), Some(_)) => return Err("give `link` or `tcp`, not both".into()),
            (EmulatedDevice::Hca | EmulatedDevice::Nivel, None, _) => {
                return Err("an inclinometer emulator needs `link`".into());
            }
            (EmulatedDevice::Hca | EmulatedDevice::Nivel, _, Some(_)) => {
                return Err("`tcp` is for GeoCOM only".into());
            }
            _ => {}
        }
        if let Some(link) = &self.link
            && !Path::new(link).is_absolute()
        {
            return Err(format!(
                "link `{link}` must be an absolute path (e.g. \"${{run_dir}}/station.tty\"): the device service opens it as its port"
            ));
        }
        if self.device == EmulatedDevice::Hca && self.hca_format().is_none() {
            return Err(format!(
                "resolution_deg {} is not 0.0001, 0.001 or 0.01",
                self.resolution_deg
            ));
        }
        if self.device == EmulatedDevice::Nivel && !(self.range_mrad > 0.0) {
            return Err("range_mrad must be positive".into());
        }
        self.mounting.validate()
    }

    fn spawn(&self, scene: Scene, epoch_ns: u64) -> Result<EmulatorHandle, EmulatorServiceError> {
        let io = EmulatorServiceError::Start;
        match self.device {
            EmulatedDevice::Geocom => match &self.tcp {
                Some(addr) => geocom::spawn_tcp(scene, epoch_ns, addr, geocom::GeocomOptions { baud: 0 }),
                None => geocom::spawn_pty(scene, epoch_ns, geocom::GeocomOptions { baud: self.baud }),
            }
            .map_err(io),
            EmulatedDevice::Hca => {
                let (angle_bytes, decimals) = self
                    .hca_format()
                    .ok_or_else(|| EmulatorServiceError::Config("resolution_deg".into()))?;
                let options = hca::HcaOptions {
                    baud: self.baud,
                    address: self.address,
                    angle_bytes,
                    decimals,
                    to_device: self.mounting.to_device(),
                    auto_at_start: false,
                };
                hca::spawn_pty(scene, epoch_ns, options).map_err(io)
            }
            EmulatedDevice::Nivel => {
                let options = nivel::NivelOptions {
                    baud: self.baud,
                    address: self.sensor_address.clone(),
                    range_mrad: self.range_mrad,
                    to_device: self.mounting.to_device(),
                };
                nivel::spawn_pty(scene, epoch_ns, options).map_err(io)
            }
        }
    }
}

/// Where the pseudo-terminals an emulator links to live: a symbolic link into it is one an
/// emulator made (left by a run that was killed), anything else at `link` is not ours.
const PTY_DIR: &str = "/dev/pts/";

/// A symbolic link to the emulated port, removed again when dropped (if it is still ours).
struct PortLink {
    link: PathBuf,
    target: PathBuf,
}

impl PortLink {
    /// Links `link` to `target`, replacing only a stale link to a pseudo-terminal; a device
    /// node, a file, a directory or any other link is refused and left as it is.
    fn create(link: &Path, target: &str) -> Result<Self, EmulatorServiceError> {
        let err = |source| EmulatorServiceError::Link {
            link: link.to_path_buf(),
            source,
        };
        match std::fs::symlink_metadata(link) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(err(e)),
            Ok(m) => {
                let to_pty =
                    m.file_type().is_symlink() && std::fs::read_link(link).map_err(err)?.starts_with(PTY_DIR);
                if !to_pty {
                    return Err(EmulatorServiceError::LinkOccupied {
                        link: link.to_path_buf(),
                        found: describe_file_type(&m, link),
                    });
                }
                // Removes the link itself, never what it points to.
                std::fs::remove_file(link).map_err(err)?;
            }
        }
        // Fails (EEXIST) rather than replacing anything that appeared meanwhile.
        std::os::unix::fs::symlink(target, link).map_err(err)?;
        Ok(Self {
            link: link.to_path_buf(),
            target: PathBuf::from(target),
        })
    }
}

/// What is at a path, in words.
fn describe_file_type(m: &std::fs::Metadata, path: &Path) -> String {
    use std::os::unix::fs::FileTypeExt;
    let t = m.file_type();
    if t.is_symlink() {
        match std::fs::read_link(path) {
            Ok(to) => format!("a symbolic link to {}", to.display()),
            Err(_) => "a symbolic link".into(),
        }
    } else if t.is_dir() {
        "a directory".into()
    } else if t.is_char_device() || t.is_block_device() {
        "a device node".into()
    } else if t.is_file() {
        "a regular file".into()
    } else {
        "a socket or FIFO".into()
    }
}

impl Drop for PortLink {
    fn drop(&mut self) {
        if std::fs::read_link(&self.link).is_ok_and(|to| to == self.target) {
            let _ = std::fs::remove_file(&self.link);
        }
    }
}

struct Idle;
impl EventHandler for Idle {}

/// Runs the emulator until SIGTERM, then logs what it injected.
pub fn run(rt: &Runtime, ctx: &ServiceContext, config: &EmulatorConfig) -> Result<(), EmulatorServiceError> {
    config.validate().map_err(EmulatorServiceError::Config)?;
    let scene_path = ctx
        .scene_path
        .as_ref()
        .ok_or_else(|| EmulatorServiceError::Config("an emulator needs the launch file's [scene]".into()))?;
    let handle = config.spawn(Scene::load_relative_to(scene_path, &ctx.base_dir)?, ctx.epoch_ns)?;
    let _link = match &config.link {
        Some(link) => Some(PortLink::create(Path::new(link), handle.path())?),
        None => None,
    };
    tracing::info!(device = ?config.device, port = handle.path(), link = ?config.link, "emulator");
    rt.signal_ready();
    let result = rt.run(&[], &mut Idle);
    log_faults(config.device, &handle.stop());
    Ok(result?)
}

/// The scene's faults that only the simulated sources inject, refused (with the launch file,
/// before any process starts) rather than ignored.
pub fn unemulated_faults(device: EmulatedDevice, scene: &Scene) -> Result<(), String> {
    let (key, f) = match device {
        EmulatedDevice::Geocom => ("station", &scene.faults.station),
        _ => ("inclinometer", &scene.faults.inclinometer),
    };
    for (name, set) in [
        ("stall", !f.stall.is_empty()),
        ("out_of_range", !f.out_of_range.is_empty()),
        ("clock_step", !f.clock_step.is_empty()),
        ("first_sample_late_ms", f.first_sample_late_ms > 0.0),
    ] {
        if set {
            return Err(format!(
                "`faults.{key}.{name}` is injected by the simulated source (`source = \"sim\"`), not by the {device:?} emulator"
            ));
        }
    }
    Ok(())
}

fn log_faults(device: EmulatedDevice, f: &FaultSummary) {
    tracing::info!(
        total = f.total(),
        garbage = f.garbage,
        bad_checksum = f.bad_checksum,
        truncated = f.truncated,
        late = f.late,
        timeout = f.timeout,
        lock_loss = f.lock_loss,
        replies = f.replies,
        "{device:?} emulator: faults injected"
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_are_checked() {
        let ok: EmulatorConfig =
            toml::from_str("device = \"hca\"\nlink = \"/x\"\nmounting = { eta = \"-y\", theta = \"+x\" }\n")
                .unwrap();
        ok.validate().unwrap();
        let (x, y) = ok.mounting.to_device()(0.1, 0.2);
        assert_eq!((x, y), (0.2, -0.1));
        for bad in [
            "device = \"geocom\"\n",
            "device = \"hca\"\ntcp = \"127.0.0.1:1\"\nlink = \"/x\"\n",
            "device = \"hca\"\nlink = \"/x\"\nresolution_deg = 0.5\n",
            "device = \"hca\"\nlink = \"relative.tty\"\n",
            "device = \"nivel\"\nlink = \"/x\"\nmounting = { eta = \"+x\", theta = \"-x\" }\n",
        ] {
            let c: EmulatorConfig = toml::from_str(bad).unwrap();
            assert!(c.validate().is_err(), "{bad}");
        }
        assert!(toml::from_str::<EmulatorConfig>("device = \"geocom\"\nlnk = \"x\"\n").is_err());
    }

    /// A fresh directory under the temp dir.
    fn temp_dir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("tspose-portlink-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn emulator_link_refuses_to_delete_what_it_did_not_make() {
        let d = temp_dir("refuse");
        let file = d.join("ttyUSB0");
        std::fs::write(&file, b"not ours").unwrap();
        let e = PortLink::create(&file, "/dev/pts/7")
            .err()
            .expect("a regular file is refused");
        assert!(matches!(e, EmulatorServiceError::LinkOccupied { .. }), "{e}");
        assert!(e.to_string().contains("a regular file"), "{e}");
        assert_eq!(std::fs::read(&file).unwrap(), b"not ours", "untouched");
        let dir = d.join("dir.tty");
        std::fs::create_dir(&dir).unwrap();
        std::fs::write(dir.join("inside"), b"x").unwrap();
        let e = PortLink::create(&dir, "/dev/pts/7")
            .err()
            .expect("a directory is refused");
        assert!(e.to_string().contains("a directory"), "{e}");
        assert!(dir.join("inside").exists(), "untouched");
        // A link somewhere else (e.g. /dev/serial/by-id/… to a real port) is not ours either.
        let other = d.join("by-id");
        std::os::unix::fs::symlink(&file, &other).unwrap();
        let e = PortLink::create(&other, "/dev/pts/7")
            .err()
            .expect("another link is refused");
        assert!(e.to_string().contains("a symbolic link to"), "{e}");
        assert_eq!(std::fs::read_link(&other).unwrap(), file);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn emulator_link_replaces_a_stale_link_to_a_pty() {
        let d = temp_dir("stale");
        let link = d.join("station.tty");
        // Left by a killed run: dangling, to a pseudo-terminal that is gone.
        std::os::unix::fs::symlink("/dev/pts/4096", &link).unwrap();
        let made = PortLink::create(&link, "/dev/pts/5").unwrap();
        assert_eq!(std::fs::read_link(&link).unwrap(), Path::new("/dev/pts/5"));
        drop(made);
        assert!(std::fs::symlink_metadata(&link).is_err(), "removed on drop");
        // Drop leaves a link that is no longer its own.
        let made = PortLink::create(&link, "/dev/pts/5").unwrap();
        std::fs::remove_file(&link).unwrap();
        std::fs::write(&link, b"someone else's").unwrap();
        drop(made);
        assert_eq!(std::fs::read(&link).unwrap(), b"someone else's");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn faults_only_the_simulated_sources_inject_are_refused() {
        let scene = |faults: &str| {
            Scene::from_toml_str(
                &format!("[trajectory]\nkind = \"static\"\nposition_m = [20.0, 0.0, 0.0]\n{faults}"),
                "t",
                Path::new("."),
            )
            .unwrap()
        };
        let stall = scene("[[faults.station.stall]]\nat_s = 1.0\nduration_s = 1.0\n");
        let e = unemulated_faults(EmulatedDevice::Geocom, &stall).unwrap_err();
        assert!(e.contains("faults.station.stall"), "{e}");
        assert!(unemulated_faults(EmulatedDevice::Hca, &stall).is_ok());
        let lock_loss = scene("[[faults.station.lock_loss]]\nat_s = 1.0\nduration_s = 1.0\n");
        assert!(unemulated_faults(EmulatedDevice::Geocom, &lock_loss).is_ok());
    }
}
