//! Issue 34: recordings under damage. Crafted compressed files end `tspose replay` with an error,
//! not an abort; a recorder killed with SIGKILL leaves what it recorded up to its last flush;
//! replay streams a recording from the file, its resident memory far below the file's size.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};
use tspose::record::read::{self, ReadLimits};
use tspose_ipc_types::{FrameHeader, Wire};

mod common;
use common::{spawn_run, tspose};

/// The tests that run processes of size: one at a time, on a 2-core machine.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn temp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("tspose-robust-{}-{name}", std::process::id()))
}

// ------------------------------------------------------------------------- MCAP, byte by byte

/// An MCAP record (mcap.dev/spec): opcode, u64 length, body.
fn record(opcode: u8, body: &[u8]) -> Vec<u8> {
    [&[opcode][..], &(body.len() as u64).to_le_bytes(), body].concat()
}

/// An MCAP string (or byte array): u32 length, bytes.
fn string(s: &[u8]) -> Vec<u8> {
    [&(s.len() as u32).to_le_bytes()[..], s].concat()
}

/// An LZ4 frame holding `data` in one uncompressed block (LZ4 frame format: magic; FLG 0x60
/// = version 01, independent blocks, no checksums, no content size; BD 0x40 = 64 KB blocks; header
/// checksum 0x82 = (xxh32(FLG BD) >> 8) & 0xff; block size with the high bit set = stored;
/// end mark).
fn lz4_stored(data: &[u8]) -> Vec<u8> {
    let size = 0x8000_0000u32 | data.len() as u32;
    [
        &[0x04, 0x22, 0x4d, 0x18, 0x60, 0x40, 0x82][..],
        &size.to_le_bytes(),
        data,
        &[0; 4],
    ]
    .concat()
}

/// Magic, header record (empty profile and library), a chunk of `records` (lz4) declaring
/// `uncompressed_bytes`, data end, footer, magic.
fn mcap_with_lz4_chunk(records: &[u8], uncompressed_bytes: u64) -> Vec<u8> {
    const MAGIC: &[u8] = b"\x89MCAP0\r\n";
    let compressed = lz4_stored(records);
    let chunk = [
        &0u64.to_le_bytes()[..], // message start time
        &0u64.to_le_bytes(),     // message end time
        &uncompressed_bytes.to_le_bytes(),
        &0u32.to_le_bytes(), // uncompressed crc (0: none)
        &string(b"lz4"),
        &(compressed.len() as u64).to_le_bytes(),
        &compressed,
    ]
    .concat();
    let footer = [0u64.to_le_bytes(), 0u64.to_le_bytes()].concat();
    [
        MAGIC,
        &record(0x01, &[string(b""), string(b"")].concat()),
        &record(0x06, &chunk),
        &record(0x0f, &0u32.to_le_bytes()),
        &record(0x02, &[&footer[..], &0u32.to_le_bytes()].concat()),
        MAGIC,
    ]
    .concat()
}

/// A message record's opcode and a length of `len`, then its 22 bytes of fields.
fn message_claiming(len: u64) -> Vec<u8> {
    let fields = [
        &1u16.to_le_bytes()[..], // channel id
        &0u32.to_le_bytes(),     // sequence
        &0u64.to_le_bytes(),     // log time
        &0u64.to_le_bytes(),     // publish time
    ]
    .concat();
    [&[0x05][..], &len.to_le_bytes(), &fields].concat()
}

/// Issue 34, defect 2: a 133-byte file (an lz4 chunk holding a message whose length is 2⁶², or a
/// chunk declaring 2⁴⁰ uncompressed bytes) ended `tspose replay` in `memory allocation of
/// 4611686018427387913 bytes failed`, exit 134.
#[test]
fn a_crafted_compressed_mcap_ends_replay_with_a_clear_error() {
    let crafted = [
        (
            "message-2-62",
            mcap_with_lz4_chunk(&message_claiming(1 << 62), 31),
            "of 4611686018427387904 bytes with 22 left",
        ),
        (
            "chunk-2-40",
            mcap_with_lz4_chunk(&message_claiming(22), 1 << 40),
            "declares 1099511627776 uncompressed bytes",
        ),
    ];
    for (name, bytes, said) in crafted {
        let path = temp(&format!("{name}.mcap"));
        std::fs::write(&path, &bytes).unwrap();
        let t0 = Instant::now();
        let mut child = tspose()
            .arg("replay")
            .arg(&path)
            .args(["--instance", &format!("t-crafted-{}", std::process::id())])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // A generous deadline: the point is an error, not a hang or an abort.
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break s;
            }
            if t0.elapsed() > Duration::from_secs(20) {
                let _ = child.kill();
                panic!("{name}: replay still running after 20 s");
            }
            std::thread::sleep(Duration::from_millis(10));
        };
        let elapsed = t0.elapsed();
        let mut stderr = String::new();
        std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut stderr).unwrap();
        std::fs::remove_file(&path).ok();
        assert_eq!(
            status.code(),
            Some(1),
            "{name} ({} bytes): {status}; {stderr}",
            bytes.len()
        );
        assert!(stderr.contains(said), "{name}: {stderr}");
        eprintln!(
            "{name} ({} bytes): exit 1 in {:.3} s: {}",
            bytes.len(),
            elapsed.as_secs_f64(),
            stderr.trim()
        );
    }
}

// -------------------------------------------------------------------------------- killed recorder

/// `tspose record` attached to `instance` (retried until the pipeline's topics exist), and the
/// instant it said it records.
fn start_recorder(instance: &str, out: &Path, topics: &str) -> (Child, Instant) {
    let t0 = Instant::now();
    loop {
        let mut c = tspose()
            .args(["record", "--instance", instance, "--topics", topics, "--output"])
            .arg(out)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let stderr = c.stderr.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if line.starts_with("recording instance") {
                    let _ = tx.send(Instant::now());
                }
            }
        });
        // The line, or the recorder's end (the topics are not there yet).
        match rx.recv() {
            Ok(started) => return (c, started),
            Err(_) => {
                let _ = c.wait();
                assert!(
                    t0.elapsed() < Duration::from_secs(60),
                    "the recorder cannot attach to {instance}"
                );
                std::thread::sleep(Duration::from_millis(200));
            }
        }
    }
}

/// Per topic: (messages, first and last log time) of a recording, read as replay reads it
/// (a file without its summary reads up to its last whole record).
fn spans(path: &Path) -> (BTreeMap<String, (u64, u64, u64)>, read::Ending) {
    let bytes = std::fs::read(path).unwrap();
    let mut out: BTreeMap<String, (u64, u64, u64)> = BTreeMap::new();
    let scanned = read::scan(&bytes, ReadLimits::default(), |m| {
        let e = out.entry(m.topic.to_string()).or_insert((0, u64::MAX, 0));
        *e = (e.0 + 1, e.1.min(m.log_time_ns), e.2.max(m.log_time_ns));
    })
    .unwrap();
    (out, scanned.ending)
}

/// Issue 34, defect 3: `tspose record` killed with SIGKILL after 5 s left a 0-byte file (its
/// 1 MiB buffer never flushed on a timer); flushed every 0.5 s, at least 4 s of every topic are
/// in the file.
#[test]
fn a_recorder_killed_after_5_s_leaves_at_least_4_s_of_every_topic() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let pid = std::process::id();
    let inst = format!("t-kill5-{pid}");
    let file = temp("killed.mcap");
    let _run = spawn_run("demo.toml", &inst, 60.0);
    let topics = "spot,tilt,station,pose,truth";
    let (mut rec, started) = start_recorder(&inst, &file, topics);
    // The file, flushed every 0.5 s, is read while it grows: the 5 s count from the recorder's
    // start, or from when every topic is in the file if the pipeline is slower to produce them
    // on a loaded machine (the 4 s asked of each topic are then still there to be kept).
    let deadline = Instant::now() + Duration::from_secs(60);
    let all_seen_at = loop {
        let seen = std::fs::read(&file).ok().and_then(|bytes| {
            let mut topics_seen = std::collections::BTreeSet::new();
            read::scan(&bytes, ReadLimits::default(), |m| {
                topics_seen.insert(m.topic.to_string());
            })
            .ok()
            .map(|_| topics_seen)
        });
        if seen.is_some_and(|seen| topics.split(',').all(|t| seen.contains(&format!("/{t}")))) {
            break Instant::now();
        }
        assert!(
            Instant::now() < deadline,
            "not every topic in {} after 60 s",
            file.display()
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    let kill_at = (started + Duration::from_secs(5)).max(all_seen_at + Duration::from_millis(4600));
    std::thread::sleep(kill_at.saturating_duration_since(Instant::now()));
    let killed_wall_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    rec.kill().unwrap(); // SIGKILL
    let status = rec.wait().unwrap();
    assert_eq!(
        std::os::unix::process::ExitStatusExt::signal(&status),
        Some(libc::SIGKILL)
    );
    let size = std::fs::metadata(&file).unwrap().len();
    let (spans, ending) = spans(&file);
    let seconds: BTreeMap<&str, f64> = spans
        .iter()
        .map(|(t, (_, first, last))| (t.as_str(), (last - first) as f64 / 1e9))
        .collect();
    for t in topics.split(',') {
        let s = seconds.get(format!("/{t}").as_str()).copied().unwrap_or(0.0);
        assert!(
            s >= 4.0,
            "/{t}: {s:.2} s in the {size} bytes of the killed recorder's file; {spans:?}"
        );
        // What the kill lost: at most the flush interval (0.5 s), plus 0.5 s for a loaded host.
        let last_ns = spans[&format!("/{t}")].2;
        let lost_s = killed_wall_ns.saturating_sub(last_ns) as f64 / 1e9;
        assert!(
            lost_s <= 1.0,
            "/{t}: the last {lost_s:.2} s before the kill are lost"
        );
    }
    eprintln!("killed after 5 s: {size} bytes, {ending:?}; seconds by topic {seconds:?}");
    std::fs::remove_file(&file).ok();
}

// ----------------------------------------------------------------------------- replay's memory

/// A recording of `frames` 1024×1024 frames (1 MiB each: a ramp with noise in every 16th pixel,
/// which lz4 compresses several-fold) 10 ms apart, as the recorder writes it.
fn synthetic_recording(path: &Path, frames: u64, compress: bool) {
    let out = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = mcap::WriteOptions::new()
        .use_chunks(compress)
        .compression(compress.then_some(mcap::Compression::Lz4))
        .chunk_size(Some(4 << 20))
        .create(out)
        .unwrap();
    let schema = w
        .add_schema(
            "tspose::FrameHeader",
            "tspose-layout",
            b"tspose::FrameHeader: ...; message = 128 header bytes then width\xc2\xb7height Mono8 pixels",
        )
        .unwrap();
    let channel = w
        .add_channel(schema, "/frames", "tspose-repr-c", &BTreeMap::new())
        .unwrap();
    let (width, height) = (1024u32, 1024u32);
    let mut data = Vec::new();
    for k in 0..frames {
        let t = 1_000_000_000 + k * 10_000_000;
        let h = FrameHeader {
            sequence: k,
            exposure_mid_time_ns: t,
            width_px: width,
            height_px: height,
            stride_bytes: width,
            pixel_format: tspose_ipc_types::pixel_format::MONO8,
            ..FrameHeader::default()
        };
        data.clear();
        data.extend_from_slice(h.as_bytes());
        let mut x = k.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        data.extend((0..width * height).map(|i| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let ramp = (i / 4096) as u8;
            if i % 16 == 0 {
                ramp.wrapping_add((x & 7) as u8)
            } else {
                ramp
            }
        }));
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: k as u32,
            log_time: t,
            publish_time: t,
        };
        w.write_to_known_channel(&header, &data).unwrap();
    }
    w.finish().unwrap();
    drop(w);
}

/// `tspose replay FILE --speed 0`: its peak resident memory (bytes, getrusage of the child).
#[expect(
    clippy::zombie_processes,
    reason = "reaped by wait4(2), for its resource usage"
)]
fn replay_peak_rss_bytes(file: &Path, instance: &str) -> u64 {
    let child = tspose()
        .arg("replay")
        .arg(file)
        .args(["--instance", instance, "--speed", "0"])
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut status = 0;
    // SAFETY: a zeroed rusage is a valid out-parameter; wait4 reaps our own child.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: wait4(2) on our child's pid with valid pointers.
    let pid = unsafe { libc::wait4(child.id() as i32, &mut status, 0, &mut usage) };
    assert_eq!(pid, child.id() as i32);
    assert!(
        libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0,
        "replay of {}: status {status}",
        file.display()
    );
    usage.ru_maxrss as u64 * 1024
}

/// Issue 34, defect 4: replay held every recorded frame on the heap and faulted the mapped file
/// in whole (a 197 MB recording: ≈ 194 MB anonymous + 202 MB file resident). Streamed from the
/// file, a recording 10 times longer adds a small fraction of its size to the replay's peak.
#[test]
fn replay_resident_memory_stays_far_below_the_recording_size() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let pid = std::process::id();
    for compress in [false, true] {
        let (short, long) = (
            temp(&format!("short-{compress}.mcap")),
            temp(&format!("long-{compress}.mcap")),
        );
        synthetic_recording(&short, 20, compress);
        synthetic_recording(&long, 200, compress);
        let (short_bytes, long_bytes) = (
            std::fs::metadata(&short).unwrap().len(),
            std::fs::metadata(&long).unwrap().len(),
        );
        let instance = format!("t-replay-mem-{pid}");
        let base = replay_peak_rss_bytes(&short, &instance);
        let peak = replay_peak_rss_bytes(&long, &instance);
        std::fs::remove_file(&short).ok();
        std::fs::remove_file(&long).ok();
        // 180 frames (189 MB of pixels) more.
        let more_pixels = 180u64 << 20;
        let grown = peak.saturating_sub(base);
        let mb = |b: u64| b as f64 / 1e6;
        eprintln!(
            "compress {compress}: {:.0} MB file: peak RSS {:.1} MB; {:.0} MB file: {:.1} MB (+{:.1} MB for {:.0} MB more pixels)",
            mb(short_bytes),
            mb(base),
            mb(long_bytes),
            mb(peak),
            mb(grown),
            mb(more_pixels)
        );
        assert!(
            grown < more_pixels / 8,
            "compress {compress}: replay's peak RSS grew {:.1} MB for {:.0} MB more pixels",
            mb(grown),
            mb(more_pixels)
        );
    }
    std::io::stderr().flush().ok();
}
