//! Two instances on one machine bridged over Zenoh on loopback TCP (launch/bridges.toml and
//! launch/bridge-receive.toml): every pose of A arrives on B's iceoryx2 topic with equal values
//! (times re-expressed through the wall clocks: equal to within a microsecond on one host), and
//! killing either bridge process (the launcher restarts it) resumes the flow.

mod common;

use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use tspose_ipc_types::client::PoseSubscriber;
use tspose_ipc_types::{Pose, Wire};

fn connect(instance: &str) -> PoseSubscriber {
    PoseSubscriber::connect_within(instance, Duration::from_secs(30)).unwrap()
}

/// Poses of both instances for `span`, by sequence.
fn collect(
    a: &PoseSubscriber,
    b: &PoseSubscriber,
    span: Duration,
) -> (BTreeMap<u64, Pose>, BTreeMap<u64, Pose>) {
    let (mut ma, mut mb) = (BTreeMap::new(), BTreeMap::new());
    let t0 = Instant::now();
    while t0.elapsed() < span {
        while let Some(p) = a.next_timeout(Duration::from_millis(1)).unwrap() {
            ma.insert(p.sequence, p);
        }
        while let Some(p) = b.next_timeout(Duration::from_millis(1)).unwrap() {
            mb.insert(p.sequence, p);
        }
    }
    (ma, mb)
}

fn assert_same(a: &Pose, b: &Pose) {
    let close = |x: u64, y: u64| x.abs_diff(y) <= 1_000;
    assert!(close(a.time_ns, b.time_ns), "time {} vs {}", a.time_ns, b.time_ns);
    for (x, y) in a.trail.stamps_ns.iter().zip(&b.trail.stamps_ns) {
        assert_eq!(*x == 0, *y == 0);
        assert!(close(*x, *y), "trail {x} vs {y}");
    }
    let mut a2 = *a;
    a2.time_ns = b.time_ns;
    a2.trail = b.trail;
    // Byte for byte (NaN fields included).
    assert!(a2.as_bytes() == b.as_bytes(), "fields differ:\n{a2:?}\n{b:?}");
}

/// Waits until B receives a pose numbered above `after` (or panics after `limit`).
fn wait_flow(b: &PoseSubscriber, after: u64, limit: Duration, what: &str) -> u64 {
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        if let Some(p) = b.next_timeout(Duration::from_millis(50)).unwrap()
            && p.sequence > after
        {
            return t0.elapsed().as_millis() as u64;
        }
    }
    panic!("no pose on B within {limit:?} after {what}");
}

fn pid_of(instance: &str, service: &str) -> u32 {
    let t0 = Instant::now();
    loop {
        if let Some((_, pid)) = common::service_pids(instance)
            .into_iter()
            .find(|(n, _)| n == service)
        {
            return pid;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "no {service} process in {instance}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn poses_cross_between_instances_and_survive_bridge_restarts() {
    let pid = std::process::id();
    let (ia, ib) = (format!("t-zen-a-{pid}"), format!("t-zen-b-{pid}"));
    let port = common::free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    // A: the demo pipeline with the Zenoh bridge only (the ros2 service has tests of its own).
    let fa = common::launch_variant(
        "bridges.toml",
        "zenoh-a",
        &[
            ("tcp/127.0.0.1:7447", &endpoint),
            (
                "[[service]]\nname = \"ros2\"\nkind = \"ros2\"\nrestart = \"on-failure\"\nconfig = { frame_id = \"station_enu\" }\n",
                "",
            ),
        ],
    );
    let fb = common::launch_variant(
        "bridge-receive.toml",
        "zenoh-b",
        &[
            ("tcp/127.0.0.1:7447", &endpoint),
            (
                "remote_instance = \"bridges\"",
                &format!("remote_instance = \"{ia}\""),
            ),
        ],
    );
    let _a = common::spawn_run_file(&fa, &ia, 60.0);
    let _b = common::spawn_run_file(&fb, &ib, 60.0);
    let sa = connect(&ia);
    let sb = connect(&ib);
    wait_flow(&sb, 0, Duration::from_secs(30), "start");

    let (ma, mb) = collect(&sa, &sb, Duration::from_secs(3));
    assert!(mb.len() >= 250, "{} poses on B in 3 s", mb.len());
    for (seq, b) in &mb {
        if let Some(a) = ma.get(seq) {
            assert_same(a, b);
        }
    }
    // Every pose A published inside B's window arrived.
    let (first, last) = (*mb.keys().next().unwrap(), *mb.keys().last().unwrap());
    let missing: Vec<u64> = ma
        .keys()
        .filter(|s| (first..=last).contains(s) && !mb.contains_key(s))
        .copied()
        .collect();
    assert!(missing.is_empty(), "lost on the way: {missing:?}");
    let compared = mb.keys().filter(|s| ma.contains_key(s)).count();
    assert!(compared >= 250, "only {compared} poses seen on both");

    // Killing either bridge: the launcher restarts it and the flow resumes.
    for (instance, what) in [(&ia, "killing A's bridge"), (&ib, "killing B's bridge")] {
        let before = sb.latest().unwrap().map_or(last, |p| p.sequence);
        let victim = pid_of(instance, "zenoh");
        // SAFETY: SIGKILL to a service process of our own test instance.
        assert_eq!(unsafe { libc::kill(victim as i32, libc::SIGKILL) }, 0);
        let ms = wait_flow(&sb, before, Duration::from_secs(20), what);
        eprintln!("{what}: poses on B again after {ms} ms");
        assert_ne!(pid_of(instance, "zenoh"), victim);
    }
    let (ma, mb) = collect(&sa, &sb, Duration::from_secs(1));
    let both = mb.iter().filter(|(s, _)| ma.contains_key(s)).count();
    assert!(both >= 80, "after the restarts only {both} poses seen on both");
    for (seq, b) in &mb {
        if let Some(a) = ma.get(seq) {
            assert_same(a, b);
        }
    }
    for f in [&fa, &fb] {
        let _ = std::fs::remove_dir_all(f.parent().unwrap());
    }
}
