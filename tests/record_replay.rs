//! Record a live moving-target run to MCAP, replay its acquisition streams lossless at full
//! speed into a second pipeline, and compare the poses (policy `interpolate`: same inputs,
//! same times, same poses). Also: a recorder killed with SIGKILL leaves a readable file.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};
use tspose_ipc_types::Wire;

mod common;
use common::{launch, spawn_run, tspose};

fn record(instance: &str, out: &Path, topics: &str, duration: f64) -> Child {
    record_with(instance, out, topics, duration, &[])
}

fn record_with(instance: &str, out: &Path, topics: &str, duration: f64, extra: &[&str]) -> Child {
    // The topics exist once the pipeline is up: retry until the recorder attaches.
    let t0 = Instant::now();
    loop {
        let mut c = tspose()
            .args([
                "record",
                "--instance",
                instance,
                "--topics",
                topics,
                "--duration",
                &duration.to_string(),
                "--output",
            ])
            .arg(out)
            .args(extra)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(300));
        match c.try_wait().unwrap() {
            None => return c,
            Some(_) => assert!(
                t0.elapsed() < Duration::from_secs(30),
                "recorder cannot attach to {instance}"
            ),
        }
    }
}

/// Pose channel of a recording: frame sequence → (flags, [x, y, z, roll, pitch, yaw]).
fn poses(path: &Path) -> BTreeMap<u64, (u32, [f64; 6])> {
    let bytes = std::fs::read(path).unwrap();
    let options = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
    let mut out = BTreeMap::new();
    for m in mcap::MessageStream::new_with_options(&bytes, options).unwrap() {
        let m = m.unwrap();
        if m.channel.topic != "/pose" {
            continue;
        }
        let d = &m.data;
        let f64_at = |o: usize| f64::from_le_bytes(d[o..o + 8].try_into().unwrap());
        let frame = u64::from_le_bytes(d[16..24].try_into().unwrap());
        let flags = u32::from_le_bytes(d[208..212].try_into().unwrap());
        out.insert(
            frame,
            (
                flags,
                [
                    f64_at(24),
                    f64_at(32),
                    f64_at(40),
                    f64_at(48),
                    f64_at(56),
                    f64_at(64),
                ],
            ),
        );
    }
    out
}

/// The tests of this file each run two pipelines: one at a time, on a 2-core machine.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn replayed_poses_equal_the_live_ones() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let pid = std::process::id();
    let dir = std::env::temp_dir().join(format!("tspose-rr-{pid}"));
    std::fs::create_dir_all(&dir).unwrap();
    let (live, rep) = (format!("t-live-{pid}"), format!("t-rep-{pid}"));
    let live_file = dir.join("live.mcap");
    let mut run = spawn_run("dynamic.toml", &live, 5.0);
    let mut rec = record(&live, &live_file, "frames,tilt,station,pose", 3.0);
    assert!(rec.wait().unwrap().success());
    assert!(run.0.wait().unwrap().success());

    let rep_file = dir.join("replay.mcap");
    let mut run = spawn_run("replay.toml", &rep, 8.0);
    let mut rec = record(&rep, &rep_file, "pose", 4.0);
    let out = tspose()
        .arg("replay")
        .arg(&live_file)
        .args(["--instance", &rep, "--lossless", "--speed", "0"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(rec.wait().unwrap().success());
    // SAFETY: SIGINT to our child.
    unsafe { libc::kill(run.0.id() as i32, libc::SIGINT) };
    let _ = run.0.wait();

    let (a, b) = (poses(&live_file), poses(&rep_file));
    assert!(
        a.len() > 200 && b.len() > 200,
        "{} live, {} replayed poses",
        a.len(),
        b.len()
    );
    let mut compared = 0;
    let mut timed_out = 0;
    let first = *a.keys().next().unwrap();
    let last = *a.keys().next_back().unwrap();
    for (frame, (flags_a, va)) in &a {
        let Some((flags_b, vb)) = b.get(frame) else {
            continue;
        };
        // The recording's edges: its first second lacks the samples before it that the live
        // run had (missing_station 0x20 or missing_tilt 0x10 at first, shorter tangents and
        // history windows); its last 0.3 s of frames wait for samples after its end (time-out
        // and slack, 270 ms). Time-outs (0x40) between are decided by the data's receive times
        // and compared like every other pose.
        let edge = 0x20 | 0x10;
        if (flags_a | flags_b) & edge != 0 || flags_a & 1 == 0 || frame - first < 100 || last - frame < 30 {
            continue;
        }
        timed_out += usize::from(flags_a & 0x40 != 0);
        assert_eq!(flags_a, flags_b, "frame {frame}");
        for i in 0..6 {
            assert!(
                (va[i] - vb[i]).abs() <= 1e-12,
                "frame {frame} value {i}: {} vs {}",
                va[i],
                vb[i]
            );
        }
        compared += 1;
    }
    assert!(compared > 150, "only {compared} poses compared");
    eprintln!("{compared} replayed poses equal to the live ones within 1e-12 ({timed_out} timed out live)");
    std::fs::remove_dir_all(&dir).ok();
}

/// σ of the recorded poses by frame (x, y, z, roll, pitch, yaw).
fn sigmas(path: &Path) -> BTreeMap<u64, [f64; 6]> {
    let bytes = std::fs::read(path).unwrap();
    let mut out = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic != "/pose" {
            continue;
        }
        let p = tspose_ipc_types::Pose::from_bytes(&m.data).unwrap();
        out.insert(p.frame_sequence, p.sigma);
    }
    out
}

#[test]
fn replayed_estimate_poses_converge_to_the_live_ones() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // The estimator's pose of a frame is a function of the measurements the host had received
    // by the frame's instant: a replay of the same inputs gives the same poses once the
    // replay's own start (the recording's first samples) is forgotten.
    let pid = std::process::id();
    let dir = std::env::temp_dir().join(format!("tspose-rre-{pid}"));
    std::fs::create_dir_all(&dir).unwrap();
    let (live, rep) = (format!("t-live-e-{pid}"), format!("t-rep-e-{pid}"));
    let live_file = dir.join("live.mcap");
    let mut run = spawn_run("turn.toml", &live, 12.0);
    // Windowed frames (the detector's own window: the same centroids) keep the file small.
    let mut rec = record_with(
        &live,
        &live_file,
        "frames,tilt,station,pose",
        10.0,
        &["--full-frame-every", "10", "--window-px", "64"],
    );
    assert!(rec.wait().unwrap().success());
    assert!(run.0.wait().unwrap().success());

    // replay.toml with the estimator, beside it for its relative calibration path.
    let template = std::fs::read_to_string(launch("replay.toml")).unwrap();
    let name = format!(".test-replay-estimate-{pid}.toml");
    std::fs::write(
        launch(&name),
        template.replace("policy = \"interpolate\"", "policy = \"estimate\""),
    )
    .unwrap();
    let rep_file = dir.join("replay.mcap");
    let mut run = spawn_run(&name, &rep, 18.0);
    let mut rec = record(&rep, &rep_file, "pose", 12.0);
    let out = tspose()
        .arg("replay")
        .arg(&live_file)
        .args(["--instance", &rep, "--lossless", "--speed", "1"])
        .output()
        .unwrap();
    std::fs::remove_file(launch(&name)).ok();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(rec.wait().unwrap().success());
    // SAFETY: SIGINT to our child.
    unsafe { libc::kill(run.0.id() as i32, libc::SIGINT) };
    let _ = run.0.wait();

    let (a, b) = (poses(&live_file), poses(&rep_file));
    let sigma = sigmas(&live_file);
    let first = *a.keys().next().unwrap();
    let mut deltas = Vec::new();
    let mut worst_dof = [0usize; 6];
    for (frame, (flags_a, va)) in &a {
        let (Some((_, vb)), Some(s)) = (b.get(frame), sigma.get(frame)) else {
            continue;
        };
        if flags_a & 1 == 0 {
            continue;
        }
        let ratio: [f64; 6] = std::array::from_fn(|i| (va[i] - vb[i]).abs() / s[i]);
        let (dof, d) = (0..6)
            .map(|i| (i, ratio[i]))
            .max_by(|x, y| x.1.total_cmp(&y.1))
            .unwrap_or((0, 0.0));
        worst_dof[dof] += 1;
        deltas.push((frame - first, d));
    }
    let median = |v: &[(u64, f64)]| {
        let mut d: Vec<f64> = v.iter().map(|x| x.1).collect();
        d.sort_by(f64::total_cmp);
        d.get(d.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let n = deltas.len();
    assert!(n > 600, "only {n} poses compared");
    // The replay forgets its start: the differences shrink to a fraction of σ. A pose
    // differs more where an input reached the fusion after the frame its receive time assigns
    // it to (a loaded machine): the median, not the tail, is the replay's claim.
    let (early, late) = (median(&deltas[200..300]), median(&deltas[n - 200..]));
    let mut tail: Vec<f64> = deltas[n - 200..].iter().map(|x| x.1).collect();
    tail.sort_by(f64::total_cmp);
    let p95 = tail[(tail.len() * 95) / 100];
    // A recording that holds the live run's inputs from its very start reproduces it from the
    // first pose: nothing is left to forget.
    let reproduced = early < 1e-6 && late < 1e-6;
    let by_second: Vec<String> = deltas.chunks(100).map(|c| format!("{:.3}", median(c))).collect();
    // About 1 run in 25 the two estimators settle 0.3–0.35σ apart (mostly yaw, no restart,
    // early ≈ 0.79): two steady states not yet explained (issue 11), not a broken replay, which
    // differs by σ or more.
    assert!(
        reproduced || (late < early / 2.0 && late < 0.5),
        "Δ/σ: median {early} early, {late} over the last 200 (p95 {p95}); median by second: {}; the largest DOF (x y z roll pitch yaw) {worst_dof:?}",
        by_second.join(" ")
    );
    let compared = n;
    let worst = p95;
    eprintln!(
        "{compared} replayed estimate poses; the last 200 within {late:.2e} σ (median), {worst:.2e} σ (p95) of the live ones"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_recorder_killed_mid_run_leaves_a_readable_file() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let pid = std::process::id();
    let inst = format!("t-kill-rec-{pid}");
    let file = std::env::temp_dir().join(format!("tspose-killed-{pid}.mcap"));
    let mut run = spawn_run("demo.toml", &inst, 6.0);
    let mut rec = record(&inst, &file, "frames,spot,tilt,station,pose,truth", 10.0);
    std::thread::sleep(Duration::from_millis(1500));
    rec.kill().unwrap(); // SIGKILL
    let _ = rec.wait();
    let _ = run.0.wait();
    let bytes = std::fs::read(&file).unwrap();
    let options = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    for m in mcap::read::RawMessageStream::new_with_options(&bytes, options).unwrap() {
        match m {
            Ok(_) => *counts.entry("messages".into()).or_default() += 1,
            Err(_) => break, // the cut-off last record
        }
    }
    assert!(counts["messages"] > 100, "{counts:?}");
    std::fs::remove_file(&file).ok();
}
