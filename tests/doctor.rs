//! `tspose doctor` against the emulators of tspose-sim on pseudo-terminal pairs: a good GeoCOM
//! instrument and a good HCA sensor, a missing port, a wrong baud (the emulators ignore a line
//! set to another rate than theirs, as a UART at the wrong rate would), a port with nothing
//! behind it, and the shipped emulated launch file (its ports exist only at run time).
//! Assertions are on table rows and exit codes, never on timings.

use serialport::{SerialPort, TTYPort};
use std::path::{Path, PathBuf};
use std::process::Command;
use tspose_sim::Scene;
use tspose_sim::emulators::geocom::{self, GeocomOptions, INSTRUMENT_NAME, INSTRUMENT_SERIAL};
use tspose_sim::emulators::{EmulatorHandle, hca};

fn scene() -> Scene {
    let text = "seed = 5\n[trajectory]\nkind = \"static\"\nposition_m = [20.0, 3.0, 1.0]\n\
                [oscillation.pitch]\noffset_deg = 2.0\n[station]\nrate_hz = 20.0\n\
                [inclinometer]\nrate_hz = 100.0\ntilt_sigma_deg = 0.0\n";
    Scene::from_toml_str(text, "test", Path::new(".")).unwrap()
}

fn geocom_emulator(baud: u32) -> EmulatorHandle {
    geocom::spawn_pty(scene(), tspose_devices::monotonic_ns(), GeocomOptions { baud }).unwrap()
}

fn hca_emulator(baud: u32) -> EmulatorHandle {
    let options = hca::HcaOptions {
        baud,
        address: 0,
        angle_bytes: 4,
        decimals: 4,
        to_device: Box::new(|eta, theta| (eta, theta)),
        auto_at_start: false,
    };
    hca::spawn_pty(scene(), tspose_devices::monotonic_ns(), options).unwrap()
}

fn station(port: &str, baud: u32) -> String {
    format!(
        "[[service]]\nname = \"station\"\nkind = \"station\"\n\
         config = {{ source = \"geocom\", geocom = {{ port = \"{port}\", baud = {baud} }} }}\n"
    )
}

fn tilt(port: &str, baud: u32) -> String {
    format!(
        "[[service]]\nname = \"tilt\"\nkind = \"inclinometer\"\n\
         config = {{ source = \"hca\", hca = {{ port = \"{port}\", baud = {baud} }} }}\n"
    )
}

struct Doctor {
    ok: bool,
    stdout: String,
}

impl Doctor {
    /// The row of this service and check.
    fn row(&self, service: &str, check: &str) -> &str {
        self.stdout
            .lines()
            .find(|l| {
                let mut cols = l.split_whitespace();
                cols.next() == Some(service) && l.contains(&format!("  {check}  "))
            })
            .unwrap_or_else(|| panic!("no row {service} / {check} in\n{}", self.stdout))
    }
}

fn doctor_file(path: &Path) -> Doctor {
    let out = Command::new(env!("CARGO_BIN_EXE_tspose"))
        .arg("doctor")
        .arg(path)
        .args(["--device-timeout-ms", "1500"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    println!("{stdout}{}", String::from_utf8_lossy(&out.stderr));
    Doctor {
        ok: out.status.success(),
        stdout,
    }
}

fn doctor(name: &str, services: &str) -> Doctor {
    let dir = std::env::temp_dir().join(format!("tspose-doctor-test-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path: PathBuf = dir.join("launch.toml");
    std::fs::write(&path, format!("instance = \"doctor\"\n{services}")).unwrap();
    let d = doctor_file(&path);
    let _ = std::fs::remove_dir_all(&dir);
    d
}

#[test]
fn good_instruments_pass() {
    let station_emu = geocom_emulator(115200);
    let tilt_emu = hca_emulator(115200);
    let d = doctor(
        "good",
        &(station(station_emu.path(), 115200) + &tilt(tilt_emu.path(), 115200)),
    );
    assert!(d.ok, "{}", d.stdout);
    assert!(d.row("station", "port").contains(" ok "));
    let instrument = d.row("station", "instrument");
    assert!(
        instrument.contains(" ok ")
            && instrument.contains(INSTRUMENT_NAME)
            && instrument.contains(&INSTRUMENT_SERIAL.to_string())
            && instrument.contains("firmware 3.4.1"),
        "{instrument}"
    );
    let sensor = d.row("tilt", "sensor");
    assert!(
        sensor.contains(" ok ") && sensor.contains("one valid frame"),
        "{sensor}"
    );
    assert!(d.row("(system)", "shared memory").contains(" ok "));
    assert!(d.row("(system)", "PM QoS").contains("skip"));
}

#[test]
fn a_missing_port_names_the_path_and_the_fix() {
    let d = doctor("missing", &station("/dev/tspose-doctor-no-such-port", 19200));
    assert!(!d.ok);
    let row = d.row("station", "port");
    assert!(
        row.contains("FAIL")
            && row.contains("/dev/tspose-doctor-no-such-port: no such device")
            && row.contains("/dev/serial/by-id"),
        "{row}"
    );
}

#[test]
fn a_wrong_baud_gets_no_answer() {
    let station_emu = geocom_emulator(115200);
    let tilt_emu = hca_emulator(115200);
    let d = doctor(
        "baud",
        &(station(station_emu.path(), 19200) + &tilt(tilt_emu.path(), 9600)),
    );
    assert!(!d.ok);
    assert!(d.row("station", "port").contains(" ok "));
    let instrument = d.row("station", "instrument");
    assert!(
        instrument.contains("FAIL") && instrument.contains("no reply") && instrument.contains("19200 baud"),
        "{instrument}"
    );
    let sensor = d.row("tilt", "sensor");
    assert!(
        sensor.contains("FAIL") && sensor.contains("9600 baud") && sensor.contains("hca.baud"),
        "{sensor}"
    );
}

#[test]
fn a_silent_port_is_reported_not_waited_for() {
    // Pseudo-terminals with nothing behind them: the masters stay open and silent.
    let (_master_a, slave_a) = TTYPort::pair().unwrap();
    let (_master_b, slave_b) = TTYPort::pair().unwrap();
    let (a, b) = (slave_a.name().unwrap(), slave_b.name().unwrap());
    let d = doctor("silent", &(station(&a, 19200) + &tilt(&b, 9600)));
    assert!(!d.ok);
    let instrument = d.row("station", "instrument");
    assert!(
        instrument.contains("FAIL") && instrument.contains("no reply") && instrument.contains("power"),
        "{instrument}"
    );
    let sensor = d.row("tilt", "sensor");
    assert!(sensor.contains("FAIL") && sensor.contains("power"), "{sensor}");
}

#[test]
fn a_non_terminal_is_not_a_port() {
    let d = doctor("notty", &station("/dev/null", 19200));
    assert!(!d.ok);
    assert!(d.row("station", "port").contains("/dev/null is not a terminal"));
}

#[test]
fn emulator_ports_exist_at_run_time() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("emulated.toml");
    let d = doctor_file(&path);
    assert!(d.ok, "{}", d.stdout);
    let row = d.row("station", "port");
    assert!(
        row.contains("provided by emulator service `station-emulator` at run time"),
        "{row}"
    );
    assert!(d.row("camera", "device").contains("simulated"));
    assert!(d.row("station-emulator", "device").contains("simulated"));
}

/// `tspose doctor` on a launch file of this text: success, stdout, stderr.
fn doctor_text(name: &str, text: &str) -> (bool, String, String) {
    let dir = std::env::temp_dir().join(format!("tspose-doctor-test-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("launch.toml");
    std::fs::write(&path, text).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tspose"))
        .arg("doctor")
        .arg(&path)
        .output()
        .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout).to_string(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    );
    println!("{stdout}{stderr}");
    (out.status.success(), stdout, stderr)
}

#[test]
fn doctor_prints_the_computed_shared_memory_figure() {
    let spot = "[[service]]\nname = \"spot\"\nkind = \"spot\"\n";
    // The spot topic: 8 subscribers · (60000 queued + 2 borrowed) centroids, each at least
    // its message size, for the spot service's publisher.
    let text = format!("instance = \"doctor\"\n[topics.spot]\nbuffer = 60000\n{spot}");
    let (ok, stdout, _) = doctor_text("shm", &text);
    assert!(ok, "{stdout}");
    let d = Doctor { ok, stdout };
    let row = d.row("(system)", "shared memory");
    let need_mib: f64 = row
        .split("need ≈ ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no figure in {row}"));
    let lower_bytes = 8 * 60_002 * std::mem::size_of::<tspose_ipc_types::SpotCentroid>();
    assert!(
        need_mib * 1_048_576.0 >= lower_bytes as f64,
        "{need_mib} MiB < {lower_bytes} bytes: {row}"
    );
    // Sizes past any machine are the launch file's error, naming the key.
    let text = format!(
        "instance = \"doctor\"\n[topics.frames]\nbuffer = 1000000000\nmax_subscribers = 100000\n{spot}"
    );
    let (ok, _, stderr) = doctor_text("shm-huge", &text);
    assert!(!ok);
    assert!(
        stderr.contains("[topics.frames]") && stderr.contains("buffer"),
        "{stderr}"
    );
}

#[test]
fn doctor_warns_on_a_non_loopback_live_view_address() {
    let view = |address: &str| {
        format!(
            "instance = \"doctor\"\n[[service]]\nname = \"view\"\nkind = \"foxglove\"\n\
             config = {{ address = \"{address}\" }}\n"
        )
    };
    let (ok, stdout, _) = doctor_text("view-any", &view("0.0.0.0"));
    assert!(ok, "a warning is not a failure: {stdout}");
    let d = Doctor { ok, stdout };
    let row = d.row("view", "address");
    assert!(
        row.contains("warn") && row.contains("0.0.0.0") && row.contains("127.0.0.1"),
        "{row}"
    );
    let (ok, stdout, _) = doctor_text("view-loopback", &view("127.0.0.1"));
    let d = Doctor { ok, stdout };
    assert!(d.ok && d.row("view", "address").contains(" ok "), "{}", d.stdout);
}

#[test]
fn doctor_says_how_to_turn_the_geocom_crc_off() {
    // Whatever the default, a station with the CRC on is told how to turn it off.
    let with_crc = station("/dev/null", 19200).replace("baud = 19200", "baud = 19200, crc = true");
    let d = doctor("crc", &with_crc);
    let row = d.row("station", "crc");
    assert!(
        row.contains("[config.geocom]") && row.contains("crc = false"),
        "{row}"
    );
}
