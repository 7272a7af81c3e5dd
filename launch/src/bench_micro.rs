//! The frame-hop and spot-detection micro-benchmarks of `tspose bench` (from tspose-benches).

use anyhow::Result;
use serde_json::Value;
use tspose_benches::{frame_hop, spot};

pub fn run(quick: bool, out: &mut Value) -> Result<()> {
    let hop = frame_hop::run(&if quick {
        frame_hop::FrameHopConfig::quick()
    } else {
        frame_hop::FrameHopConfig::full()
    })?;
    println!("\n{}", hop.table());
    let s = spot::run(&if quick {
        spot::SpotBenchConfig::quick()
    } else {
        spot::SpotBenchConfig::full()
    });
    println!("\n{}", s.table());
    if let Value::Object(m) = out {
        m.insert("frame_hop".into(), hop.to_json());
        m.insert("spot".into(), s.to_json());
    }
    Ok(())
}
