//! `tspose run` checks every service's config before starting any process: a misspelt key
//! is reported with the file, the service and the key, at once, and nothing is spawned.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

#[test]
fn a_misspelt_key_stops_the_run_before_any_process_starts() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let demo = std::fs::read_to_string(root.join("demo.toml")).unwrap();
    let bad = demo.replace(
        "policy = \"estimate\", calibration",
        "polcy = \"estimate\", calibration",
    );
    assert_ne!(bad, demo, "the demo's fusion config has a policy key");
    let dir = std::env::temp_dir().join(format!("tspose-launch-check-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("calibration")).unwrap();
    std::fs::copy(
        root.join("calibration/paper.toml"),
        dir.join("calibration/paper.toml"),
    )
    .unwrap();
    let file = dir.join("typo.toml");
    std::fs::write(&file, bad).unwrap();
    let t0 = Instant::now();
    let out = Command::new(env!("CARGO_BIN_EXE_tspose"))
        .args(["run", "--duration", "5", "--instance"])
        .arg(format!("t-check-{}", std::process::id()))
        .arg(&file)
        .env("RUST_LOG", "debug")
        .output()
        .unwrap();
    let elapsed = t0.elapsed();
    let stderr = String::from_utf8_lossy(&out.stderr);
    let _ = std::fs::remove_dir_all(&dir);
    assert!(!out.status.success(), "{stderr}");
    for what in ["typo.toml", "service `fusion`", "`polcy`"] {
        assert!(stderr.contains(what), "the message names {what}: {stderr}");
    }
    // The supervisor logs every spawn ("started") and children's lines carry their name.
    assert!(!stderr.contains(" started"), "a process was started: {stderr}");
    assert!(
        !stderr.contains("[camera]") && !stderr.contains("[fusion]"),
        "{stderr}"
    );
    // Generous: the check itself takes milliseconds.
    assert!(elapsed < Duration::from_secs(30), "{elapsed:?}");
}
