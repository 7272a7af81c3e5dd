//! The bridges against real peers in Python (launch/bridges.toml): an `eclipse-zenoh` 1.10
//! subscriber decodes live poses from the documented layout
//! (examples/python/zenoh_pose_subscriber.py), and a `cyclonedds` DataReader of the ROS 2 type
//! (tests/ros2_reader.py) receives every pose with the right ENU values and covariance. Needs
//! `pip install eclipse-zenoh==1.10.2 cyclonedds==11.0.1`; enabled by the `python` feature
//! (`.ci/run` installs and runs it).

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};
use tspose_ipc_types::client::PoseSubscriber;
use tspose_ipc_types::{Pose, pose_flags};

/// One pipeline at a time: both tests run the demo pipeline at 100 fps.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn root() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Runs the Python script until it succeeds (the bridge comes up after the launcher starts).
fn python_until_ok(args: &[String], limit: Duration) -> String {
    let t0 = Instant::now();
    loop {
        let out = Command::new("python3").args(args).output().expect("python3 runs");
        if out.status.success() {
            return String::from_utf8(out.stdout).unwrap();
        }
        assert!(
            t0.elapsed() < limit,
            "{args:?} failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        std::thread::sleep(Duration::from_millis(300));
    }
}

#[test]
fn python_zenoh_subscriber_decodes_live_poses() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let instance = format!("t-zpy-{}", std::process::id());
    let endpoint = format!("tcp/127.0.0.1:{}", common::free_port());
    let file = common::launch_variant("bridges.toml", "zenoh-py", &[("tcp/127.0.0.1:7447", &endpoint)]);
    let _run = common::spawn_run_file(&file, &instance, 40.0);
    let script = root().join("examples/python/zenoh_pose_subscriber.py");
    let text = python_until_ok(
        &[
            script.display().to_string(),
            instance.clone(),
            endpoint,
            "300".into(),
        ],
        Duration::from_secs(30),
    );
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 300, "{text}");
    let mut last_seq = 0;
    for l in &lines[270..] {
        let seq: u64 = l.split(' ').next().unwrap().parse().unwrap();
        assert!(seq > last_seq, "{l}");
        last_seq = seq;
        assert!((common::field(l, "x=") - 20.0).abs() < 0.01, "{l}");
        let age_ms = common::field(l, "age=");
        assert!((0.0..1000.0).contains(&age_ms), "{l}");
    }
    let ok = lines[270..].iter().filter(|l| l.contains(" ok ")).count();
    assert!(ok >= 28, "{}", lines[270..].join("\n"));
    let _ = std::fs::remove_dir_all(file.parent().unwrap());
}

#[test]
fn cyclonedds_reader_receives_every_pose_as_ros2_message() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let instance = format!("t-ros2-{}", std::process::id());
    let endpoint = format!("tcp/127.0.0.1:{}", common::free_port());
    let file = common::launch_variant("bridges.toml", "ros2-py", &[("tcp/127.0.0.1:7447", &endpoint)]);
    let _run = common::spawn_run_file(&file, &instance, 40.0);
    let t0 = Instant::now();
    let poses = PoseSubscriber::connect_within(&instance, Duration::from_secs(30)).unwrap();
    let topic = format!("/tspose/{}/pose", instance.replace('-', "_"));
    // Its output goes to a file: 200 lines would fill a pipe nobody reads before it exits.
    let out_path = file.with_extension("dds.jsonl");
    let mut reader = Command::new("python3")
        .arg(root().join("tests/ros2_reader.py"))
        .args([&topic, "200"])
        .stdout(std::fs::File::create(&out_path).unwrap())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut seen: Vec<Pose> = Vec::new();
    let status = loop {
        while let Some(p) = poses.next_timeout(Duration::from_millis(5)).unwrap() {
            seen.push(p);
        }
        if let Some(status) = reader.try_wait().unwrap() {
            break status;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the DDS reader did not finish"
        );
    };
    let out = reader.wait_with_output().unwrap();
    assert!(status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let clock = tspose_time::WallClock::new();
    let text = std::fs::read_to_string(&out_path).unwrap();
    let mut matched = 0;
    for line in text.lines() {
        let m: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(m["frame_id"], "station_enu");
        let stamp = m["stamp_ns"].as_u64().unwrap();
        // The pose it came from: the same time on the wall clock (both sides measure the
        // offset to ≈ 0.1 µs).
        let Some(p) = seen
            .iter()
            .find(|p| clock.wall_ns(p.time_ns).abs_diff(stamp) < 5_000)
        else {
            continue;
        };
        assert!(p.flags & pose_flags::VALID != 0, "an invalid pose was published");
        matched += 1;
        let e = tspose_model::enu::pose_t_to_enu(p.position_m, p.roll_rad, p.pitch_rad, p.yaw_rad);
        let f = |k: &str, i: usize| m[k][i].as_f64().unwrap();
        // Python prints the shortest round-trip decimal; serde_json reads it to within an ulp.
        let same = |a: f64, b: f64| (a - b).abs() <= 4.0 * f64::EPSILON * b.abs();
        for i in 0..3 {
            assert!(same(f("position", i), e.position_m[i]), "{line}");
        }
        for i in 0..4 {
            assert!(same(f("orientation", i), e.quaternion_xyzw[i]), "{line}");
        }
        let cov =
            tspose_model::enu::pose_covariance_t_to_enu(p.roll_rad, p.pitch_rad, p.yaw_rad, &p.covariance);
        for (i, c) in cov.iter().enumerate() {
            assert!(same(f("covariance", i), *c), "covariance[{i}]: {line}");
        }
        // ENU: the sensor 20 m north is y ≈ 20 (a clean pose: the estimator's first ones, flagged
        // while it converges, may be centimetres off, as their covariance says); the
        // covariance is a real one.
        if p.flags & pose_flags::QUALITY_MASK == 0 {
            assert!(
                (e.position_m[1] - 20.0).abs() < 0.01,
                "{:?} flags {:#x} frame {}",
                e.position_m,
                p.flags,
                p.frame_sequence
            );
        }
        assert!(cov[0] > 0.0 && cov[35] > 0.0);
    }
    assert!(matched >= 190, "only {matched} of 200 DDS samples matched a pose");
    let _ = std::fs::remove_dir_all(file.parent().unwrap());
}
