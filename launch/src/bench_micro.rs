//! The frame-hop, spot-detection and estimator micro-benchmarks of `tspose bench` (from
//! tspose-benches).

use anyhow::Result;
use serde_json::Value;
use tspose_benches::{frame_hop, spot};

pub fn run(quick: bool, out: &mut Value) -> Result<()> {
    let base = if quick {
        frame_hop::FrameHopConfig::quick()
    } else {
        frame_hop::FrameHopConfig::full()
    };
    // Measured as the pipeline runs (launch/replay.toml holds the same PM QoS wake-latency
    // request), and once without it: on a VM an idle core's wake-up dominates either hop.
    let tuned = frame_hop::run(&frame_hop::FrameHopConfig {
        cpu_latency_zero: true,
        ..base
    });
    let plain = frame_hop::run(&frame_hop::FrameHopConfig {
        cpu_latency_zero: false,
        ..base
    })?;
    let s = spot::run(&if quick {
        spot::SpotBenchConfig::quick()
    } else {
        spot::SpotBenchConfig::full()
    });
    if let Value::Object(m) = out {
        match tuned {
            Ok(t) => {
                println!(
                    "\nframe hop with a 0 µs CPU wake-latency request (as the pipeline runs)\n{}",
                    t.table()
                );
                m.insert("frame_hop".into(), t.to_json());
                println!("\nframe hop without it\n{}", plain.table());
                m.insert("frame_hop_without_latency_request".into(), plain.to_json());
            }
            Err(e) => {
                println!(
                    "\nframe hop (no CPU wake-latency request: {e})\n{}",
                    plain.table()
                );
                m.insert("frame_hop".into(), plain.to_json());
            }
        }
        println!("\n{}", s.table());
        m.insert("spot".into(), s.to_json());
        let seconds = if quick { 5.0 } else { 30.0 };
        let (filtered, smoothed) = (
            tspose_benches::estimator::run(seconds, false),
            tspose_benches::estimator::run(seconds, true),
        );
        println!("\n{}\n{}", filtered.table(), smoothed.table());
        m.insert(
            "estimator".into(),
            serde_json::json!({"estimate": filtered.to_json(), "estimate_smoothed": smoothed.to_json()}),
        );
    }
    Ok(())
}
