//! One of our recordings read by Python's `mcap` package (pip): other tools can read them.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

#[test]
fn python_mcap_reads_our_recording() {
    let pid = std::process::id();
    let inst = format!("t-pymcap-{pid}");
    let file = std::env::temp_dir().join(format!("tspose-py-{pid}.mcap"));
    let mut run = Command::new(env!("CARGO_BIN_EXE_tspose"))
        .arg("run")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("demo.toml"))
        .args(["--instance", &inst, "--quiet", "--duration", "5"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    let rec = Command::new(env!("CARGO_BIN_EXE_tspose"))
        .args(["record", "--instance", &inst, "--duration", "2", "--output"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(rec.status.success(), "{}", String::from_utf8_lossy(&rec.stderr));
    let _ = run.wait();
    let script = r#"
import sys, struct
from mcap.reader import make_reader
counts, last = {}, {}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f)
    for schema, channel, message in reader.iter_messages():
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        assert message.log_time > 1_600_000_000 * 10**9, "log time is wall clock"
        if channel.topic == "/pose":
            assert schema.name == "tspose::Pose" and len(message.data) == 584
            t_ns = struct.unpack_from("<Q", message.data, 8)[0]
            assert message.publish_time == t_ns, "publish time is the sensor time"
            assert t_ns > last.get("pose", 0); last["pose"] = t_ns
        if channel.topic == "/frames":
            w, h = struct.unpack_from("<II", message.data, 24)
            assert len(message.data) == 128 + w * h
for topic in ["/frames", "/spot", "/tilt", "/station", "/pose", "/pose_enu", "/truth"]:
    assert counts.get(topic, 0) > 0, (topic, counts)
assert 150 < counts["/frames"] < 250, counts
print(counts)
"#;
    let out = Command::new("python3")
        .arg("-c")
        .arg(script)
        .arg(&file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::remove_file(&file).ok();
}
