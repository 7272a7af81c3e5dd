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
    Guard(
        tspose()
            .arg("run")
            .arg(launch(file))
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
