//! Helpers of the multi-process tests (each test file uses some of them).
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// PIDs of this instance's service processes, by service name (from /proc cmdlines).
pub fn service_pids(instance: &str) -> Vec<(String, u32)> {
    let mut found = Vec::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return found;
    };
    for entry in dir.flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmdline
            .split(|&b| b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        if let Some(spec) = args
            .iter()
            .find(|a| a.contains(&format!("tspose-{instance}-")) && a.ends_with(".spec.toml"))
        {
            let name = Path::new(spec)
                .file_name()
                .unwrap()
                .to_string_lossy()
                .trim_end_matches(".spec.toml")
                .to_string();
            found.push((name, pid));
        }
    }
    found
}

pub fn tspose() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tspose"))
}

pub fn launch(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(name)
}

/// `tspose <args> --instance t-<tag>-<pid> --json <temp file>`, which must succeed: its JSON
/// and its standard output.
#[allow(dead_code)]
pub fn run_with_json(args: &[&std::ffi::OsStr], tag: &str) -> (serde_json::Value, String) {
    let json = std::env::temp_dir().join(format!("tspose-{tag}-{}.json", std::process::id()));
    let out = tspose()
        .args(args)
        .arg("--instance")
        .arg(format!("t-{tag}-{}", std::process::id()))
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let j = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    std::fs::remove_file(&json).ok();
    (j, String::from_utf8_lossy(&out.stdout).into_owned())
}

/// Kills the process if a test panics (services follow their launcher).
pub struct Guard(pub Child);

impl Drop for Guard {
    fn drop(&mut self) {
        if self.0.try_wait().ok().flatten().is_none() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

pub fn spawn_run(file: &str, instance: &str, duration: f64) -> Guard {
    spawn_run_file(&launch(file), instance, duration)
}

/// A free loopback TCP port (closed again before a service binds it).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `launch/<file>` with each `(from, to)` replaced (each must occur), written to a directory
/// of its own under the temp dir with the launch directory's calibration files beside it.
pub fn launch_variant(file: &str, tag: &str, edits: &[(&str, &str)]) -> PathBuf {
    let mut text = std::fs::read_to_string(launch(file)).unwrap();
    for (from, to) in edits {
        assert!(text.contains(from), "launch/{file} has no `{from}`");
        text = text.replace(from, to);
    }
    let dir = std::env::temp_dir().join(format!("tspose-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("calibration")).unwrap();
    for entry in std::fs::read_dir(launch("calibration")).unwrap().flatten() {
        std::fs::copy(entry.path(), dir.join("calibration").join(entry.file_name())).unwrap();
    }
    let path = dir.join(file);
    std::fs::write(&path, text).unwrap();
    path
}

/// `tspose run FILE` (any path) under `instance` for `duration` s, output discarded.
pub fn spawn_run_file(file: &Path, instance: &str, duration: f64) -> Guard {
    Guard(
        tspose()
            .arg("run")
            .arg(file)
            .args([
                "--instance",
                instance,
                "--quiet",
                "--duration",
                &duration.to_string(),
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

/// The number after `key` in a line of `key=value` words (`x=20.0001 …`, `age=3.1ms`).
pub fn field(line: &str, key: &str) -> f64 {
    let rest = line
        .split(key)
        .nth(1)
        .unwrap_or_else(|| panic!("no `{key}` in {line}"));
    let number: String = rest
        .chars()
        .take_while(|c| c.is_ascii_digit() || matches!(c, '.' | '-' | '+' | 'e'))
        .collect();
    number.parse().unwrap_or_else(|_| panic!("`{key}` in {line}"))
}
