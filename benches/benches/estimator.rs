//! The state estimator's time per frame on a simulated 100 fps scene, filtered and smoothed.
//! Run: `cargo bench -p tspose-benches --bench estimator [-- --quick]`.

use tspose_benches::estimator::run;
use tspose_benches::machine_description;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.iter().any(|a| a == "--list") {
        println!("estimator: bench");
        return;
    }
    let seconds = if args.iter().any(|a| a == "--quick") {
        5.0
    } else {
        30.0
    };
    let filtered = run(seconds, false);
    let smoothed = run(seconds, true);
    println!("estimator on {}", machine_description());
    println!("{}\n{}", filtered.table(), smoothed.table());
    let json = serde_json::json!({
        "machine": machine_description(),
        "estimate": filtered.to_json(),
        "estimate_smoothed": smoothed.to_json(),
    });
    let path = tspose_benches::results_path!("estimator");
    if let Err(e) = std::fs::write(&path, serde_json::to_string_pretty(&json).unwrap_or_default()) {
        eprintln!("cannot write {}: {e}", path.display());
    }
}
