//! A million inputs per parser (GeoCOM reply, 0x68 inclinometer, Nivel), bounded, no panic:
//! `cargo run --release -p tspose-devices --example fuzz_parsers [-- N]`.

#[path = "../tests/fuzz_common/mod.rs"]
mod fuzz_common;

fn main() {
    let n: u64 = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(1_000_000);
    for (name, f) in [
        (
            "geocom",
            fuzz_common::fuzz_geocom as fn(u64, u64) -> fuzz_common::FuzzStats,
        ),
        ("hca", fuzz_common::fuzz_hca),
        ("nivel", fuzz_common::fuzz_nivel),
    ] {
        let t0 = std::time::Instant::now();
        let st = f(n, 42);
        println!(
            "{name}: {} inputs ({} parsed as valid) in {:.1} s, no crash",
            st.inputs,
            st.accepted,
            t0.elapsed().as_secs_f64()
        );
    }
}
