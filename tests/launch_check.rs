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

/// The processes whose command line names a spec file under `run_dir` (a launcher's services).
fn processes_of_run_dir(run_dir: &Path) -> Vec<u32> {
    let needle = format!("{}/", run_dir.display());
    let mut found = Vec::new();
    for entry in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        if String::from_utf8_lossy(&cmdline).contains(&needle) {
            found.push(pid);
        }
    }
    found
}

/// Waits (generously) until `done` holds; false on the deadline.
fn wait_until(deadline: Duration, mut done: impl FnMut() -> bool) -> bool {
    let end = Instant::now() + deadline;
    while Instant::now() < end {
        if done() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    done()
}

/// A private run-directory base (`XDG_RUNTIME_DIR`) for one test.
fn runtime_dir(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("tspose-xdg-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `tspose run launch/demo.toml` under `instance` with run directories in `xdg`.
fn run_demo(instance: &str, xdg: &Path, duration_s: &str) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_tspose"));
    cmd.arg("run")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("demo.toml"))
        .args(["--quiet", "--instance", instance, "--duration", duration_s])
        .env("XDG_RUNTIME_DIR", xdg)
        .env("RUST_LOG", "debug");
    cmd
}

/// Kills a launcher if a test panics (its services follow it).
struct Launcher(std::process::Child);

impl Drop for Launcher {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn a_second_run_of_a_running_instance_is_refused_naming_it() {
    let instance = format!("t-twice-{}", std::process::id());
    let xdg = runtime_dir("twice");
    let first = Launcher(
        run_demo(&instance, &xdg, "120")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let first_pid = first.0.id();
    let first_dir = xdg.join(format!("tspose-{instance}-{first_pid}"));
    assert!(
        wait_until(Duration::from_secs(120), || processes_of_run_dir(&first_dir)
            .len()
            == 5),
        "the first run's five services did not start"
    );
    // Same run-directory base (the lock), then another base (the live launcher node).
    let other_xdg = runtime_dir("twice-other");
    for base in [&xdg, &other_xdg] {
        let t0 = Instant::now();
        let second = run_demo(&instance, base, "1")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let second_pid = second.id();
        let out = second.wait_with_output().unwrap();
        let elapsed = t0.elapsed();
        let stderr = String::from_utf8_lossy(&out.stderr);
        println!("second run (base {}): {elapsed:?}\n{stderr}", base.display());
        assert!(!out.status.success(), "the second run succeeded: {stderr}");
        assert!(
            stderr.contains(&instance) && stderr.contains(&first_pid.to_string()),
            "the message names the instance and the running launcher: {stderr}"
        );
        assert!(!stderr.contains(" started"), "a process was started: {stderr}");
        let second_dir = base.join(format!("tspose-{instance}-{second_pid}"));
        assert!(processes_of_run_dir(&second_dir).is_empty());
        // Generous (a loaded 2-core machine); the refusal itself takes milliseconds.
        assert!(elapsed < Duration::from_secs(20), "{elapsed:?}");
    }
    let mut first = first;
    assert!(
        first.0.try_wait().unwrap().is_none(),
        "the first run is untouched"
    );
    assert_eq!(processes_of_run_dir(&first_dir).len(), 5);
    drop(first);
    let _ = std::fs::remove_dir_all(&xdg);
    let _ = std::fs::remove_dir_all(&other_xdg);
}

#[test]
fn a_killed_launchers_run_directory_is_removed_by_the_next_launcher() {
    let instance = format!("t-leak-{}", std::process::id());
    let xdg = runtime_dir("leak");
    let mut killed = Launcher(
        run_demo(&instance, &xdg, "120")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let killed_dir = xdg.join(format!("tspose-{instance}-{}", killed.0.id()));
    assert!(
        wait_until(Duration::from_secs(120), || !processes_of_run_dir(&killed_dir)
            .is_empty()),
        "the first run's services did not start"
    );
    killed.0.kill().unwrap();
    killed.0.wait().unwrap();
    assert!(killed_dir.is_dir(), "SIGKILL leaves the run directory behind");
    // Its services follow it (SIGTERM on the launcher's death).
    assert!(
        wait_until(Duration::from_secs(60), || processes_of_run_dir(&killed_dir)
            .is_empty()),
        "the killed launcher's services are still alive"
    );
    let out = run_demo(&instance, &xdg, "0.5").output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        !killed_dir.exists(),
        "the dead launcher's run directory is still there: {stderr}"
    );
    let left: Vec<_> = std::fs::read_dir(&xdg)
        .unwrap()
        .flatten()
        .map(|e| e.file_name())
        .filter(|n| n.to_string_lossy().starts_with(&format!("tspose-{instance}-")))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    let _ = std::fs::remove_dir_all(&xdg);
}

#[test]
fn topics_too_big_for_shared_memory_stop_the_run_naming_the_key() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let demo = std::fs::read_to_string(root.join("demo.toml")).unwrap();
    // 64 subscribers · 65538 frames of 1.3 MB (a segment iceoryx2 can index): 5.5 TB, far
    // beyond any /dev/shm.
    let big = demo.replace(
        "[scene]\n",
        "[topics]\nframes = { max_subscribers = 64, buffer = 65536 }\n\n[scene]\n",
    );
    assert_ne!(big, demo);
    let dir = std::env::temp_dir().join(format!("tspose-launch-shm-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("calibration")).unwrap();
    std::fs::copy(
        root.join("calibration/paper.toml"),
        dir.join("calibration/paper.toml"),
    )
    .unwrap();
    let file = dir.join("big.toml");
    std::fs::write(&file, big).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tspose"))
        .args(["run", "--duration", "5", "--instance"])
        .arg(format!("t-shm-{}", std::process::id()))
        .arg(&file)
        .env("RUST_LOG", "debug")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    let _ = std::fs::remove_dir_all(&dir);
    assert!(!out.status.success(), "{stderr}");
    for what in [
        "big.toml",
        "[topics.frames]",
        "max_subscribers",
        "buffer",
        "/dev/shm",
    ] {
        assert!(stderr.contains(what), "the message names {what}: {stderr}");
    }
    assert!(!stderr.contains(" started"), "a process was started: {stderr}");
}
