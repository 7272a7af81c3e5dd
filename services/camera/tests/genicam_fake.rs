//! The `genicam` source against Aravis's fake GigE Vision camera on loopback
//! (`arv-fake-gv-camera-0.8 -i 127.0.0.1`, Debian `aravis-tools`; .ci/run installs it).
//! The fake camera binds the GigE Vision control port 3956 of 127.0.0.1, so the tests of this
//! file take turns.
#![cfg(feature = "genicam")]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};
use tspose_camera::genicam::{GenicamConfig, GenicamFrameSource, Trigger};
use tspose_ipc_types::{FrameHeader, pixel_format, stage};
use tspose_node::source::{Acquisition, FrameSource};
use tspose_node::{FrameBuf, Runtime, TopicsConfig, monotonic_ns};

/// The runtime a source wakes (each test its own instance).
fn runtime(name: &str) -> Runtime {
    let instance = format!("t-genicam-{name}-{}", std::process::id());
    Runtime::new_tool(&instance, "camera", TopicsConfig::default()).unwrap()
}

const FAKE: &str = "arv-fake-gv-camera-0.8";

static FAKE_CAMERA_PORT: Mutex<()> = Mutex::new(());

/// The fake camera process (killed on drop).
struct FakeCamera {
    child: Child,
    device_id: String,
}

impl FakeCamera {
    fn start(serial: &str) -> Self {
        let child = Command::new(FAKE)
            .args(["-i", "127.0.0.1", "-s", serial])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap_or_else(|e| {
                panic!(
                    "cannot start `{FAKE}` ({e}): it is in Debian's `aravis-tools` \
                     (apt-get install aravis-tools libaravis-dev libusb-1.0-0-dev)"
                )
            });
        // Aravis names GigE Vision cameras `<vendor>-<model>-<serial>`.
        Self {
            child,
            device_id: format!("Aravis-Fake-{serial}"),
        }
    }
}

impl Drop for FakeCamera {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Opens the source, retrying while the fake camera starts up.
fn open(rt: &Runtime, config: &GenicamConfig) -> GenicamFrameSource {
    let t0 = Instant::now();
    loop {
        match GenicamFrameSource::open(rt, config) {
            Ok(s) => return s,
            Err(e) if t0.elapsed() < Duration::from_secs(10) => {
                eprintln!("not yet: {e}");
                std::thread::sleep(Duration::from_millis(300));
            }
            Err(e) => panic!("the fake camera did not open: {e}"),
        }
    }
}

struct Received {
    headers: Vec<FrameHeader>,
    /// Distinct pixel values of the first frame (the fake renders a test pattern).
    first_levels: usize,
    errors: u64,
    elapsed_s: f64,
}

/// Takes `n` frames the way the camera loop does (poll `ready`, `fill` a slice).
fn receive(source: &mut GenicamFrameSource, n: usize, limit: Duration) -> Received {
    let (w, h) = source.size();
    let mut memory = vec![std::mem::MaybeUninit::<u8>::uninit(); w as usize * h as usize];
    let mut headers = Vec::new();
    let mut first_levels = 0;
    let mut errors = 0;
    let t0 = Instant::now();
    while headers.len() < n && t0.elapsed() < limit {
        errors += source.take_errors();
        if !source.ready() {
            std::thread::sleep(Duration::from_millis(2));
            continue;
        }
        let mut header = FrameHeader::default();
        let mut frame = FrameBuf::new(&mut memory);
        assert!(source.fill(&mut header, &mut frame).is_none(), "no truth");
        let pixels = frame.pixels_mut().expect("every byte written");
        if headers.is_empty() {
            let mut seen = [false; 256];
            for &p in pixels.iter() {
                seen[p as usize] = true;
            }
            first_levels = seen.iter().filter(|&&s| s).count();
        }
        headers.push(header);
    }
    errors += source.take_errors();
    Received {
        headers,
        first_levels,
        errors,
        elapsed_s: t0.elapsed().as_secs_f64(),
    }
}

/// Checks the headers and returns the frame rate in device time.
fn check_headers(r: &Received, w: u32, h: u32, offset: (u32, u32)) -> f64 {
    let now = monotonic_ns();
    for (i, hd) in r.headers.iter().enumerate() {
        assert_eq!(
            (hd.width_px, hd.height_px, hd.stride_bytes, hd.pixel_format),
            (w, h, w, pixel_format::MONO8),
            "frame {i}"
        );
        assert_eq!((hd.offset_x_px, hd.offset_y_px), offset, "frame {i}");
        assert!(hd.device_time_ns > 0, "frame {i} has a device timestamp");
        let acquired = hd.trail.stamps_ns[stage::ACQUIRED];
        assert!(
            acquired > 0 && acquired <= now && now - acquired < 30_000_000_000,
            "frame {i}: acquired {acquired}, now {now}"
        );
        if i > 0 {
            let prev = &r.headers[i - 1];
            assert!(
                hd.device_time_ns > prev.device_time_ns,
                "device time increases at frame {i}"
            );
            assert!(
                acquired >= prev.trail.stamps_ns[stage::ACQUIRED],
                "acquired stamps in order at frame {i}"
            );
        }
    }
    let (first, last) = (&r.headers[0], r.headers.last().unwrap());
    let span_s = (last.device_time_ns - first.device_time_ns) as f64 * 1e-9;
    let host_span_s =
        (last.trail.stamps_ns[stage::ACQUIRED] - first.trail.stamps_ns[stage::ACQUIRED]) as f64 * 1e-9;
    let fps = (r.headers.len() - 1) as f64 / span_s;
    let host_fps = (r.headers.len() - 1) as f64 / host_span_s;
    eprintln!(
        "{} frames of {w}×{h} in {:.2} s: {fps:.2} fps (device clock), {host_fps:.2} fps (host), \
         {} errors, {} grey levels in the first frame",
        r.headers.len(),
        r.elapsed_s,
        r.errors,
        r.first_levels
    );
    // The device clock and the host agree on the rate (no ticks/ns mix-up).
    assert!(
        (fps / host_fps - 1.0).abs() < 0.2,
        "device {fps} fps vs host {host_fps} fps"
    );
    fps
}

/// Opens the camera of `config` and takes `n` frames (the first within 5 s, all within 10 s).
fn frames_of(rt: &Runtime, config: &GenicamConfig, n: usize) -> (GenicamFrameSource, Received) {
    let mut source = open(rt, config);
    assert_eq!(Some(source.size()), config.width_px.zip(config.height_px));
    assert!(
        source.wait_first(Duration::from_secs(5)),
        "a first frame within 5 s"
    );
    let r = receive(&mut source, n, Duration::from_secs(10));
    assert_eq!(r.headers.len(), n, "{n} frames within 10 s ({} errors)", r.errors);
    (source, r)
}

#[test]
fn free_run_frames_arrive_with_plausible_headers() {
    let _port = FAKE_CAMERA_PORT.lock().unwrap_or_else(|e| e.into_inner());
    let fake = FakeCamera::start("TSPOSE1");
    let config = GenicamConfig {
        device_id: Some(fake.device_id.clone()),
        width_px: Some(640),
        height_px: Some(480),
        exposure_us: Some(2000.0),
        gain_db: Some(1.0),
        fps: Some(20.0),
        trigger: Trigger::FreeRun,
        buffers: 8,
        // `fill` (the copy) directly; the zero-copy path is tested below.
        zero_copy: false,
        ..GenicamConfig::default()
    };
    let rt = runtime("free-run");
    let (mut source, r) = frames_of(&rt, &config, 40);
    let fps = check_headers(&r, 640, 480, (0, 0));
    assert!((fps - 20.0).abs() < 2.0, "{fps} fps, 20 asked");
    assert!(r.first_levels > 8, "a test pattern, not a flat frame");
    let h = &r.headers[0];
    assert_eq!(h.exposure_us, 2000.0);
    assert_eq!(h.gain_db, 1.0);
    // A loaded machine can starve the stream thread now and then.
    assert!(r.errors <= 4, "{} incomplete frames on loopback", r.errors);
    source.stop();
    let (completed, failures, underruns) = source.statistics();
    eprintln!("aravis: {completed} completed, {failures} failures, {underruns} underruns");
    assert!(completed >= 40);
}

#[test]
fn software_trigger_and_roi() {
    let _port = FAKE_CAMERA_PORT.lock().unwrap_or_else(|e| e.into_inner());
    let fake = FakeCamera::start("TSPOSE2");
    let config = GenicamConfig {
        device_id: Some(fake.device_id.clone()),
        width_px: Some(320),
        height_px: Some(240),
        offset_x_px: 64,
        offset_y_px: 32,
        fps: Some(10.0),
        trigger: Trigger::Software,
        buffers: 4,
        zero_copy: false,
        ..GenicamConfig::default()
    };
    let rt = runtime("software");
    let (_source, r) = frames_of(&rt, &config, 15);
    let fps = check_headers(&r, 320, 240, (64, 32));
    assert!((fps - 10.0).abs() < 1.5, "{fps} fps, triggered at 10");
    assert!(r.errors <= 2, "{} errors", r.errors);
}

/// Zero copy: every frame is the shared memory the camera's stream wrote (the subscriber sees
/// the pixels at the address Aravis filled), no frame is copied, and stopping gives every
/// loaned frame back.
#[test]
fn zero_copy_frames_are_written_by_the_stream_into_shared_memory() {
    let _port = FAKE_CAMERA_PORT.lock().unwrap_or_else(|e| e.into_inner());
    let fake = FakeCamera::start("TSPOSE4");
    let config = GenicamConfig {
        device_id: Some(fake.device_id.clone()),
        width_px: Some(640),
        height_px: Some(480),
        fps: Some(30.0),
        buffers: 4,
        ..GenicamConfig::default()
    };
    assert!(config.zero_copy, "the default");
    let rt = runtime("zero-copy");
    let mut source = open(&rt, &config);
    assert_eq!(source.loaned_frames(), 4);
    let frames = rt
        .frame_publisher_with_loans(640 * 480, source.loaned_frames() + 2)
        .unwrap();
    let subscriber = rt.frame_subscriber().unwrap();
    source.lend(&frames);
    let counters = tspose_node::Counters::default();
    let (mut sent, mut received, mut levels) = (0, 0, 0);
    let t0 = Instant::now();
    while sent < 30 && t0.elapsed() < Duration::from_secs(10) {
        if !source.ready() {
            std::thread::sleep(Duration::from_millis(2));
            continue;
        }
        let written = source
            .take_written(&frames)
            .expect("a zero-copy frame, not one to copy");
        frames.send_written(&counters, written, |_| {}).unwrap();
        sent += 1;
        subscriber
            .drain(|h, px| {
                received += 1;
                assert_eq!((h.width_px, h.height_px, px.len()), (640, 480, 640 * 480));
                assert!(h.trail.stamps_ns[stage::ACQUIRED] > 0);
                assert_eq!(h.trail.stamps_ns[stage::COPY_STARTED], 0, "no copy");
                let mut seen = [false; 256];
                px.iter().for_each(|&p| seen[p as usize] = true);
                levels = levels.max(seen.iter().filter(|&&s| s).count());
            })
            .unwrap();
    }
    assert_eq!(sent, 30, "30 frames within 10 s");
    assert_eq!(received, 30);
    assert!(levels > 8, "the camera's test pattern arrived, not a flat frame");
    assert_eq!((source.frames_zero_copy(), source.frames_copied()), (30, 0));
    source.stop();
    // Every loaned frame came back: the publisher can loan its whole pool again.
    let again: Vec<_> = (0..6).map(|_| frames.loan_frame(640 * 480).unwrap()).collect();
    assert_eq!(again.len(), 6);
}

#[test]
fn a_missing_camera_is_a_clear_error() {
    let config = GenicamConfig {
        device_id: Some("tspose-no-such-camera".into()),
        ..GenicamConfig::default()
    };
    let rt = runtime("missing");
    let e = GenicamFrameSource::open(&rt, &config)
        .err()
        .expect("no such camera");
    assert!(e.to_string().contains("cannot open the camera"), "{e}");
}

/// The `tspose` binary next to this test (built with `cargo build -p tspose --features genicam`).
fn tspose_bin() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    // target/<profile>/deps/genicam_fake-<hash> → target/<profile>/tspose
    exe.parent().and_then(Path::parent).unwrap().join("tspose")
}

#[test]
fn frames_reach_the_spot_service() {
    use tspose_ipc_types::{SpotCentroid, topic};
    use tspose_node::{Runtime, TopicsConfig};
    let bin = tspose_bin();
    assert!(
        bin.exists(),
        "{} is missing: run `cargo build -p tspose --features genicam` first",
        bin.display()
    );
    let _port = FAKE_CAMERA_PORT.lock().unwrap_or_else(|e| e.into_inner());
    let _fake = FakeCamera::start("GV01");
    let launch = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../launch/genicam-fake.toml");
    let instance = format!("t-genicam-{}", std::process::id());
    let log = std::env::temp_dir().join(format!("{instance}.log"));
    let child = Command::new(&bin)
        .arg("run")
        .arg(&launch)
        .args(["--instance", &instance, "--quiet"])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .expect("tspose runs");
    struct Stop(Child);
    impl Drop for Stop {
        fn drop(&mut self) {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            // SIGINT: the launcher stops its services.
            let _ = Command::new("kill")
                .args(["-INT", &self.0.id().to_string()])
                .status();
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_secs(10) {
                if let Ok(Some(_)) = self.0.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut run = Stop(child);
    let rt = Runtime::new_tool(&instance, "test", TopicsConfig::default()).unwrap();
    let t0 = Instant::now();
    let mut spots: Vec<SpotCentroid> = Vec::new();
    let mut sub = None;
    while spots.len() < 20 && t0.elapsed() < Duration::from_secs(30) {
        if let Some(status) = run.0.try_wait().unwrap() {
            panic!(
                "tspose run exited with {status} (is {} built with `--features genicam`?):\n{}",
                bin.display(),
                std::fs::read_to_string(&log).unwrap_or_default()
            );
        }
        if sub.is_none() {
            sub = rt.subscriber::<SpotCentroid>(topic::SPOT).ok();
        }
        if let Some(s) = &sub {
            s.drain(|m| spots.push(*m)).unwrap();
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        spots.len() >= 20,
        "{} spot messages in 30 s (the pipeline's log: {})",
        spots.len(),
        log.display()
    );
    for m in &spots {
        assert!(m.frame_sequence > 0 && m.time_ns > 0, "{m:?}");
        assert!(m.trail.stamps_ns[stage::ACQUIRED] > 0, "{m:?}");
    }
    eprintln!(
        "{} spot messages in {:.1} s",
        spots.len(),
        t0.elapsed().as_secs_f64()
    );
    drop(run);
    std::fs::remove_file(&log).ok();
}
