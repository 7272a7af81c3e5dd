//! Helpers of the multi-process tests.

use std::path::Path;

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
