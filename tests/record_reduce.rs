//! `tspose record` rotation (`--rotate-mb`, `--keep-total-mb`) and frame reduction
//! (`--full-frame-every`, `--window-px`): rotated files are complete MCAPs whose messages add
//! up to what was published; the oldest files go past the total; windowed frames replay into
//! `launch/replay.toml` and give the spot service the centroids of the full frames.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Output, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{spawn_run, tspose};
use tspose_ipc_types::{FrameHeader, SpotCentroid, Wire, spot_flags};

/// Starts a recorder once the instance's topics exist (retries until it attaches).
fn record(instance: &str, out: &Path, args: &[&str]) -> Child {
    let t0 = Instant::now();
    loop {
        let mut c = tspose()
            .args(["record", "--instance", instance, "--output"])
            .arg(out)
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(400));
        match c.try_wait().unwrap() {
            None => return c,
            Some(_) => assert!(
                t0.elapsed() < Duration::from_secs(30),
                "recorder cannot attach to {instance}"
            ),
        }
    }
}

fn finished(c: Child) -> Output {
    let out = c.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    out
}

/// (topic, data) of every message of a complete MCAP (end magic and summary required).
fn messages(path: &Path) -> Vec<(String, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .unwrap_or_else(|| panic!("{}: no summary", path.display()));
    let out: Vec<(String, Vec<u8>)> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            (m.channel.topic.clone(), m.data.into_owned())
        })
        .collect();
    assert_eq!(
        summary.stats.unwrap().message_count,
        out.len() as u64,
        "{}",
        path.display()
    );
    out
}

fn counts(msgs: &[(String, Vec<u8>)]) -> BTreeMap<String, u64> {
    let mut c = BTreeMap::new();
    for (t, _) in msgs {
        *c.entry(t.clone()).or_default() += 1;
    }
    c
}

/// The files `<stem>-NNNN.mcap` in `dir`, by index.
fn rotated(dir: &Path, stem: &str) -> BTreeMap<u32, PathBuf> {
    let mut out = BTreeMap::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        if let Some(i) = name
            .strip_prefix(&format!("{stem}-"))
            .and_then(|r| r.strip_suffix(".mcap"))
            .and_then(|n| n.parse().ok())
        {
            out.insert(i, p);
        }
    }
    out
}

fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("tspose-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A short live demo recording of `topics` with extra recorder args.
fn live_recording(instance: &str, out: &Path, topics: &str, extra: &[&str]) {
    let run = spawn_run("demo.toml", instance, 20.0);
    let mut args = vec!["--topics", topics, "--duration", "1.5"];
    args.extend_from_slice(extra);
    finished(record(instance, out, &args));
    drop(run);
}

#[test]
fn rotated_files_are_complete_and_add_up_to_what_was_published() {
    let pid = std::process::id();
    let dir = temp_dir("rot");
    let src = dir.join("src.mcap");
    live_recording(&format!("t-rot-src-{pid}"), &src, "frames,tilt,station", &[]);
    let published = counts(&messages(&src));
    assert!(published["/frames"] > 50, "{published:?}");

    // Replay it (lossless, at the recorded pace: at full speed iceoryx2 drops samples for a
    // subscriber whose used-chunk list is full) into the processing pipeline and record
    // that with rotation.
    let inst = format!("t-rot-{pid}");
    let _run = spawn_run("replay.toml", &inst, 30.0);
    let rec = record(
        &inst,
        &dir.join("rot.mcap"),
        &[
            "--topics",
            "frames,spot,tilt,station",
            "--rotate-mb",
            "30",
            "--duration",
            "6",
        ],
    );
    let out = tspose()
        .arg("replay")
        .arg(&src)
        .args(["--instance", &inst, "--lossless", "--speed", "1"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    finished(rec);

    let files = rotated(&dir, "rot");
    assert!(files.len() >= 3, "{files:?}");
    assert_eq!(
        files.keys().copied().collect::<Vec<_>>(),
        (1..=files.len() as u32).collect::<Vec<_>>()
    );
    let mut total: BTreeMap<String, u64> = BTreeMap::new();
    for (i, path) in &files {
        let c = counts(&messages(path));
        // Each file has its own schemas and channels.
        let bytes = std::fs::read(path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        assert_eq!(summary.channels.len(), 4, "file {i}");
        for (t, n) in c {
            *total.entry(t).or_default() += n;
        }
    }
    for t in ["/frames", "/tilt", "/station"] {
        assert_eq!(total[t], published[t], "{t}: {total:?} vs {published:?}");
    }
    assert_eq!(total["/spot"], published["/frames"], "one centroid per frame");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn keep_total_removes_the_oldest_files() {
    let pid = std::process::id();
    let dir = temp_dir("keep");
    let inst = format!("t-keep-{pid}");
    let run = spawn_run("demo.toml", &inst, 20.0);
    let out = finished(record(
        &inst,
        &dir.join("keep.mcap"),
        &["--rotate-mb", "10", "--keep-total-mb", "30", "--duration", "1.5"],
    ));
    drop(run);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let files = rotated(&dir, "keep");
    let (first, last) = (*files.keys().next().unwrap(), *files.keys().last().unwrap());
    // ≥ 1.3 MB per frame, ≥ 100 frames: more than 10 files were written.
    assert!(last > 10, "{files:?}\n{stderr}");
    assert!(first > 1, "the oldest file is still there: {files:?}");
    assert_eq!(
        files.keys().copied().collect::<Vec<_>>(),
        (first..=last).collect::<Vec<_>>(),
        "the newest files are kept"
    );
    let sizes: u64 = files.values().map(|p| std::fs::metadata(p).unwrap().len()).sum();
    assert!(sizes <= 30_000_000, "{sizes} bytes kept");
    assert!(files.len() >= 2, "{files:?}");
    for p in files.values() {
        assert!(!messages(p).is_empty());
    }
    assert!(
        stderr.contains(&format!("in {last} file(s), {} removed", first - 1)),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Spot centroids of a recording by frame sequence: (u, v, flags).
fn spots(msgs: &[(String, Vec<u8>)]) -> BTreeMap<u64, (f64, f64, u32)> {
    msgs.iter()
        .filter(|(t, _)| t == "/spot")
        .map(|(_, d)| {
            let s = SpotCentroid::from_bytes(d).unwrap();
            (s.frame_sequence, (s.u_px, s.v_px, s.flags))
        })
        .collect()
}

#[test]
fn windowed_frames_replay_into_the_spot_service_with_the_full_frame_centroids() {
    let pid = std::process::id();
    let dir = temp_dir("reduce");
    let red = dir.join("reduced.mcap");
    live_recording(
        &format!("t-red-src-{pid}"),
        &red,
        "frames,spot,tilt,station",
        &["--full-frame-every", "10", "--window-px", "64"],
    );
    let msgs = messages(&red);
    let live = spots(&msgs);
    let mut windowed = Vec::new();
    // Whole frames, and those once a spot is known (before it, every frame is whole by design).
    let (mut whole, mut whole_after_window) = (0, 0);
    for (k, (_, d)) in msgs.iter().filter(|(t, _)| t == "/frames").enumerate() {
        let n = std::mem::size_of::<FrameHeader>();
        let h = FrameHeader::from_bytes(&d[..n]).unwrap();
        assert_eq!(d.len() - n, (h.stride_bytes * h.height_px) as usize);
        if h.width_px == 64 && h.height_px == 64 {
            assert_ne!(k % 10, 0, "frame {} (the {k}th) is due whole", h.sequence);
            windowed.push(h.sequence);
        } else {
            assert_eq!(
                (h.width_px, h.height_px, h.offset_x_px, h.offset_y_px),
                (1280, 1024, 0, 0)
            );
            whole += 1;
            whole_after_window += usize::from(!windowed.is_empty());
        }
    }
    // Every 10th frame is whole by schedule; others are whole when the previous frame's spot
    // had not reached the recorder yet, which depends on the machine's load (7–22 in 150 seen).
    assert!(
        whole_after_window >= 5 && windowed.len() >= 3 * whole_after_window,
        "{whole_after_window} whole after the first windowed frame, {} windowed",
        windowed.len()
    );

    let inst = format!("t-red-{pid}");
    let _run = spawn_run("replay.toml", &inst, 30.0);
    let rep = dir.join("replayed.mcap");
    let rec = record(&inst, &rep, &["--topics", "spot", "--duration", "5"]);
    let out = tspose()
        .arg("replay")
        .arg(&red)
        .args(["--instance", &inst, "--lossless", "--speed", "1"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    finished(rec);
    let replayed = spots(&messages(&rep));
    assert_eq!(
        replayed.len(),
        whole + windowed.len(),
        "one centroid per replayed frame"
    );

    let mut compared = 0;
    let mut worst: f64 = 0.0;
    for seq in &windowed {
        let (Some(&(ua, va, fa)), Some(&(ub, vb, fb))) = (live.get(seq), replayed.get(seq)) else {
            continue;
        };
        // A windowed frame is the live search window (centred on the previous centroid):
        // compare with the live centroids found in that window; a live full-frame search
        // (acquisition, re-acquisition) estimates the background from sampled rows instead.
        if fa & spot_flags::VALID == 0 || fa & spot_flags::FROM_ROI == 0 {
            continue;
        }
        assert_ne!(fb & spot_flags::VALID, 0, "frame {seq}: {fb:#x}");
        let d = (ua - ub).abs().max((va - vb).abs());
        worst = worst.max(d);
        assert!(d <= 1e-9, "frame {seq}: live ({ua}, {va}), windowed ({ub}, {vb})");
        compared += 1;
    }
    assert!(
        compared as f64 >= 0.8 * windowed.len() as f64,
        "{compared} of {} compared",
        windowed.len()
    );
    eprintln!("{compared} windowed centroids within {worst:.4} px of the full-frame ones");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_rotating_recorder_killed_mid_run_leaves_finished_files_and_a_readable_last_one() {
    let pid = std::process::id();
    let dir = temp_dir("rotkill");
    let inst = format!("t-rotkill-{pid}");
    let run = spawn_run("demo.toml", &inst, 20.0);
    let mut rec = record(
        &inst,
        &dir.join("k.mcap"),
        &["--rotate-mb", "20", "--duration", "30"],
    );
    // Until a few files are finished (not a timing assertion: waits for the files).
    let t0 = Instant::now();
    while rotated(&dir, "k").len() < 4 {
        assert!(t0.elapsed() < Duration::from_secs(30), "no rotation");
        std::thread::sleep(Duration::from_millis(50));
    }
    rec.kill().unwrap(); // SIGKILL
    let _ = rec.wait();
    drop(run);
    let files = rotated(&dir, "k");
    let last = *files.keys().last().unwrap();
    for (i, path) in &files {
        if *i < last {
            assert!(messages(path).len() > 10, "file {i}"); // complete, summary included
        } else {
            let bytes = std::fs::read(path).unwrap();
            let options = enumset::enum_set!(mcap::read::Options::IgnoreEndMagic);
            let n = mcap::read::RawMessageStream::new_with_options(&bytes, options)
                .unwrap()
                .take_while(Result::is_ok)
                .count();
            assert!(n > 0 || bytes.len() < 2_000_000, "file {i}: {n} messages");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}
