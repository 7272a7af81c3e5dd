//! Device links against the emulators: GeoCOM polling rate and calls per measurement through
//! a PTY at 115200 and 19200 baud and over TCP, HCA automatic output, emulator pacing.
//! Run: `cargo bench -p tspose-benches --bench device_links [-- --quick]`.

use tspose_benches::device_links::{DeviceLinksConfig, run};
use tspose_benches::machine_description;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.iter().any(|a| a == "--list") {
        println!("device_links: bench");
        return;
    }
    let cfg = if args.iter().any(|a| a == "--quick") {
        DeviceLinksConfig::quick()
    } else {
        DeviceLinksConfig::full()
    };
    let result = match run(&cfg) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("device_links failed: {e}");
            std::process::exit(1);
        }
    };
    println!("device_links on {}", machine_description());
    print!("{}", result.table());
    let json = serde_json::json!({"machine": machine_description(), "device_links": result.to_json()});
    let path = tspose_benches::results_path!("device_links");
    match std::fs::write(&path, serde_json::to_string_pretty(&json).unwrap_or_default()) {
        Ok(()) => println!("results: {}", path.display()),
        Err(e) => eprintln!("cannot write {}: {e}", path.display()),
    }
}
