//! The Python example subscriber (examples/python/pose_subscriber.py) against a live pipeline:
//! proof that the ctypes layout in ipc-types/README.md matches. Needs `pip install
//! iceoryx2==0.10.0`; enabled by the `python` feature (`.ci/run` installs and runs it).

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn python_subscriber_reads_live_poses() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let instance = format!("t-python-{}", std::process::id());
    let mut pipeline = Command::new(env!("CARGO_BIN_EXE_tspose"))
        .arg("run")
        .arg(root.join("launch/demo.toml"))
        .args(["--instance", &instance, "--quiet", "--duration", "30"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // The pose service exists once fusion is up; retry the subscriber until then.
    let t0 = Instant::now();
    let output = loop {
        let out = Command::new("python3")
            .arg(root.join("examples/python/pose_subscriber.py"))
            .args([&instance, "400"])
            .output()
            .expect("python3 runs");
        if out.status.success() {
            break out;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "python subscriber failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    // SAFETY: SIGINT to our child.
    unsafe { libc::kill(pipeline.id() as i32, libc::SIGINT) };
    let _ = pipeline.wait();
    let text = String::from_utf8(output.stdout).unwrap();
    let all: Vec<&str> = text.lines().collect();
    assert_eq!(all.len(), 400, "{text}");
    // The estimator's first poses are flagged while it converges (σ above the limits): judge
    // the last 30, after 4 s.
    let lines = &all[370..];
    let ok = lines.iter().filter(|l| l.ends_with(" ok")).count();
    assert!(ok >= 28, "{}", lines.join("\n"));
    for l in lines {
        let x = common::field(l, "x=");
        assert!((x - 20.0).abs() < 0.01, "{l}");
    }
}
