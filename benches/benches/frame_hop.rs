//! A 1.3 MB frame from one thread to another: iceoryx2 frame topic vs a Unix socket copy.
//! Run: `cargo bench -p tspose-benches --bench frame_hop [-- --quick --gap-us N --cpu-latency-zero]`.

use tspose_benches::frame_hop::{FrameHopConfig, run};
use tspose_benches::machine_description;

fn main() {
    if std::env::args().any(|a| a == "--list") {
        println!("frame_hop: bench");
        return;
    }
    let args: Vec<String> = std::env::args().collect();
    let mut cfg = if args.iter().any(|a| a == "--quick") {
        FrameHopConfig::quick()
    } else {
        FrameHopConfig::full()
    };
    if let Some(gap) = args
        .iter()
        .position(|a| a == "--gap-us")
        .and_then(|i| args.get(i + 1))
        .and_then(|n| n.parse().ok())
    {
        cfg.gap_us = gap;
    }
    cfg.cpu_latency_zero = args.iter().any(|a| a == "--cpu-latency-zero");
    let result = match run(&cfg) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("frame_hop failed: {e}");
            std::process::exit(1);
        }
    };
    println!("frame_hop on {}", machine_description());
    print!("{}", result.table());
    let json = serde_json::json!({"machine": machine_description(), "frame_hop": result.to_json()});
    let path = tspose_benches::results_path!("frame_hop");
    match std::fs::write(&path, serde_json::to_string_pretty(&json).unwrap_or_default()) {
        Ok(()) => println!("results: {}", path.display()),
        Err(e) => eprintln!("cannot write {}: {e}", path.display()),
    }
}
