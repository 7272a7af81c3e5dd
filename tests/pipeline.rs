//! Multi-process tests of the real pipeline: `tspose run launch/demo.toml` under a unique
//! instance, every service in its own process, talking over iceoryx2 shared memory.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

mod common;
use common::service_pids;
use std::time::{Duration, Instant};
use tspose_ipc_types::{Pose, pose_flags, topic};
use tspose_node::{NodeLiveness, Runtime, TopicsConfig, list_nodes};

fn launch_file(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(name)
}

fn instance(tag: &str) -> String {
    format!("t-{tag}-{}", std::process::id())
}

/// Kills the launcher (and so, through PR_SET_PDEATHSIG, its services) if a test panics.
struct Guard(Option<Child>);

impl Guard {
    fn child(&mut self) -> &mut Child {
        self.0.as_mut().unwrap()
    }
}

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(c) = &mut self.0
            && c.try_wait().ok().flatten().is_none()
        {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn start(instance: &str, duration_s: Option<f64>, summary: &Path) -> Guard {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_tspose"));
    cmd.arg("run")
        .arg(launch_file("demo.toml"))
        .args(["--instance", instance, "--quiet", "--summary-json"])
        .arg(summary);
    if let Some(d) = duration_s {
        cmd.args(["--duration", &d.to_string()]);
    }
    Guard(Some(
        cmd.stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("tspose runs"),
    ))
}

fn wait_exit(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        assert!(t0.elapsed() < limit, "tspose run did not exit");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn assert_clean_shutdown(instance: &str) {
    assert!(
        service_pids(instance).is_empty(),
        "service processes left: {:?}",
        service_pids(instance)
    );
    let nodes = list_nodes(instance, false).unwrap();
    assert!(
        nodes.iter().all(|(_, l)| *l != NodeLiveness::Alive),
        "nodes still alive: {nodes:?}"
    );
    assert!(nodes.is_empty(), "stale nodes left: {nodes:?}");
}

#[test]
fn demo_graph_gives_accurate_poses_and_stops_clean() {
    let inst = instance("demo");
    let summary = std::env::temp_dir().join(format!("{inst}.json"));
    let mut child = start(&inst, Some(4.0), &summary);
    let status = wait_exit(child.child(), Duration::from_secs(60));
    assert!(status.success(), "tspose run exited with {status}");
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    let frames = s["frames"].as_f64().unwrap();
    let poses = s["poses"].as_f64().unwrap();
    // Counts, not rates: a loaded machine slows the pipeline (the rate is a benchmark's).
    assert!(frames > 100.0, "{s}");
    assert!(poses >= 0.98 * frames, "poses {poses} of {frames} frames");
    assert!(s["clean_poses"].as_f64().unwrap() <= poses, "{s}");
    let rate = s["pose_rate_hz"].as_f64().unwrap();
    let duration = s["duration_s"].as_f64().unwrap();
    assert!(duration >= 4.0, "{s}");
    assert!(
        (rate * duration - poses).abs() < 1.0,
        "pose_rate_hz is poses / duration_s: {s}"
    );
    let e = &s["truth_error"];
    assert!(e["yaw_rms_deg"].as_f64().unwrap() < 0.01, "{e}");
    assert!(e["position_rms_mm"].as_f64().unwrap() < 3.0, "{e}");
    assert!(
        e["roll_rms_deg"].as_f64().unwrap() < 0.01 && e["pitch_rms_deg"].as_f64().unwrap() < 0.01,
        "{e}"
    );
    for key in ["spot", "fusion", "end_to_end", "camera_to_spot", "spot_to_fusion"] {
        for q in ["p50", "p99", "p999", "max"] {
            assert!(
                s["latency_us"][key][q].as_f64().is_some_and(|v| v > 0.0),
                "latency_us.{key}.{q} in {s}"
            );
        }
    }
    for svc in ["camera", "spot", "inclinometer", "station", "fusion"] {
        assert!(s["cpu_percent"][svc].as_f64().is_some(), "cpu_percent.{svc}");
    }
    assert!(s["render_cpu_percent"].as_f64().is_some());
    // Frames are only dropped when the spot service falls behind (a loaded machine).
    assert!(
        s["dropped"]["frames"].as_f64().unwrap() <= 0.02 * frames,
        "{}",
        s["dropped"]
    );
    assert_clean_shutdown(&inst);
    std::fs::remove_file(&summary).ok();
}

/// Waits for `n` valid poses that satisfy `fresh`; returns when it saw them and the newest
/// input sequence numbers seen.
fn wait_for_poses(
    sub: &tspose_node::Subscriber<Pose>,
    n: usize,
    fresh: impl Fn(&Pose) -> bool,
) -> (Instant, [u64; 3]) {
    let mut seen = 0;
    let mut newest = [0u64; 3];
    let t0 = Instant::now();
    loop {
        sub.drain(|p| {
            if p.flags & pose_flags::VALID != 0 && fresh(p) {
                seen += 1;
            }
            for (n, s) in newest.iter_mut().zip(p.input_sequence) {
                *n = (*n).max(s);
            }
        })
        .unwrap();
        if seen >= n {
            return (Instant::now(), newest);
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "poses did not resume");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn sigkill_of_any_service_is_restarted_and_poses_resume() {
    let inst = instance("kill");
    let summary = std::env::temp_dir().join(format!("{inst}.json"));
    let mut child = start(&inst, None, &summary);
    // Wait for the pipeline, then watch its poses from this process.
    let t0 = Instant::now();
    while service_pids(&inst).len() < 5 {
        assert!(t0.elapsed() < Duration::from_secs(60), "pipeline did not start");
        std::thread::sleep(Duration::from_millis(50));
    }
    let rt = Runtime::new_tool(&inst, "killtest", TopicsConfig::default()).unwrap();
    let sub = loop {
        match rt.attach_subscriber::<Pose>(topic::POSE) {
            Ok(s) => break s,
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    };
    let (_, mut newest) = wait_for_poses(&sub, 20, |_| true);
    let mut report = Vec::new();
    for victim in ["spot", "camera", "fusion", "station", "inclinometer"] {
        let (_, pid) = service_pids(&inst)
            .into_iter()
            .find(|(n, _)| n == victim)
            .expect("service running");
        let killed_at = Instant::now();
        let killed_ns = tspose_node::monotonic_ns();
        // SAFETY: plain kill(2) of a process of ours.
        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
        let before = newest;
        // Poses built from inputs the restarted service produced after the kill.
        let (resumed, n) = wait_for_poses(&sub, 10, |p| match victim {
            "station" => p.input_sequence[2] > before[2] + 2,
            "inclinometer" => p.input_sequence[1] > before[1] + 10,
            _ => p.time_ns > killed_ns,
        });
        newest = n;
        report.push(format!(
            "{victim}: fresh poses {:.0} ms after SIGKILL",
            (resumed - killed_at).as_secs_f64() * 1e3
        ));
        let t0 = Instant::now();
        while !service_pids(&inst).iter().any(|(n, p)| n == victim && *p != pid) {
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "{victim} was not restarted"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    eprintln!("{}", report.join("\n"));
    // SAFETY: SIGINT to the launcher: the Ctrl-C path.
    unsafe { libc::kill(child.child().id() as i32, libc::SIGINT) };
    let status = wait_exit(child.child(), Duration::from_secs(60));
    assert!(status.success(), "{status}");
    drop(sub);
    drop(rt);
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    for victim in ["spot", "camera", "fusion", "station", "inclinometer"] {
        assert!(
            s["restarts"][victim]["count"].as_u64().unwrap() >= 1,
            "{victim}: {}",
            s["restarts"]
        );
        eprintln!(
            "{victim}: ready {} ms after the exit was seen",
            s["restarts"][victim]["ready_ms"]
        );
    }
    assert_clean_shutdown(&inst);
    std::fs::remove_file(&summary).ok();
}
