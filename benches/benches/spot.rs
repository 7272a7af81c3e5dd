//! Spot detection per 1280×1024 frame against a plain read of the same frames.
//! Run: `cargo bench -p tspose-benches --bench spot [-- --quick] [-- --frames N]`.

use tspose_benches::machine_description;
use tspose_benches::spot::{SpotBenchConfig, run};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.iter().any(|a| a == "--list") {
        println!("spot: bench");
        return;
    }
    let mut cfg = if args.iter().any(|a| a == "--quick") {
        SpotBenchConfig::quick()
    } else {
        SpotBenchConfig::full()
    };
    if let Some(n) = args
        .iter()
        .position(|a| a == "--frames")
        .and_then(|i| args.get(i + 1))
        .and_then(|n| n.parse().ok())
    {
        cfg.frames = n;
    }
    let result = run(&cfg);
    println!("spot on {}", machine_description());
    print!("{}", result.table());
    let json = serde_json::json!({"machine": machine_description(), "spot": result.to_json()});
    let path = tspose_benches::results_path!("spot");
    match std::fs::write(&path, serde_json::to_string_pretty(&json).unwrap_or_default()) {
        Ok(()) => println!("results: {}", path.display()),
        Err(e) => eprintln!("cannot write {}: {e}", path.display()),
    }
}
