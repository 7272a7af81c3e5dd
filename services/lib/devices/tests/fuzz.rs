//! Bad input: no parser or framer panics, whatever the bytes. The default run fuzzes 20 000
//! inputs per parser; `cargo test -p tspose-devices --release --test fuzz -- --ignored` runs
//! a million each (so does `cargo run --release -p tspose-devices --example fuzz_parsers`).

mod fuzz_common;

use proptest::prelude::*;
use tspose_devices::{geocom, hca, nivel};

#[test]
fn twenty_thousand_inputs_per_parser() {
    for (name, st) in [
        ("geocom", fuzz_common::fuzz_geocom(20_000, 1)),
        ("hca", fuzz_common::fuzz_hca(20_000, 2)),
        ("nivel", fuzz_common::fuzz_nivel(20_000, 3)),
    ] {
        assert_eq!(st.inputs, 20_000);
        assert!(
            st.accepted > 100,
            "{name}: mutated seeds still parse sometimes ({st:?})"
        );
    }
}

#[test]
#[ignore = "a million inputs per parser; run with --release"]
fn a_million_inputs_per_parser() {
    for (name, st) in [
        ("geocom", fuzz_common::fuzz_geocom(1_000_000, 11)),
        ("hca", fuzz_common::fuzz_hca(1_000_000, 12)),
        ("nivel", fuzz_common::fuzz_nivel(1_000_000, 13)),
    ] {
        println!("{name}: {} inputs, {} accepted, no crash", st.inputs, st.accepted);
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn geocom_parser_total(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        let _ = geocom::parse_line(&bytes, false);
        let _ = geocom::parse_line(&bytes, true);
    }

    #[test]
    fn hca_framer_recovers_after_garbage(
        garbage in proptest::collection::vec(any::<u8>().prop_filter("no sync", |b| *b != hca::SYNC), 0..64),
        x in -15.0f64..15.0, y in -15.0f64..15.0,
    ) {
        let res = hca::Resolution::BCD4_DEG_0_0001;
        let mut data = hca::encode_bcd(x, res).unwrap();
        data.extend(hca::encode_bcd(y, res).unwrap());
        let frame = hca::encode_frame(0, hca::cmd::READ_ANGLES_REPLY, &data);
        let mut f = hca::Framer::default();
        f.push(&garbage);
        f.push(&frame);
        let mut got = None;
        while let Some(r) = f.next_frame() {
            if let Ok(fr) = r { got = Some(fr); }
        }
        let a = hca::parse_angles(&got.unwrap(), res).unwrap();
        prop_assert!((a.x_deg - x).abs() <= 0.00005 + 1e-12 && (a.y_deg - y).abs() <= 0.00005 + 1e-12);
        prop_assert_eq!(f.sync.errors, u64::from(!garbage.is_empty()));
    }

    #[test]
    fn nivel_framer_recovers_after_garbage(
        garbage in proptest::collection::vec(any::<u8>().prop_filter("no start", |b| *b != nivel::STX), 0..64),
        x in -1.5f64..1.5,
    ) {
        let text = format!("C1N1 X:{x:+.3} Y:+0.000 T:+20.0");
        let mut f = nivel::Framer::default();
        f.push(&garbage);
        f.push(&nivel::encode_answer(&text));
        let mut got = None;
        while let Some(r) = f.next_frame() {
            if let Ok(t) = r { got = Some(t); }
        }
        prop_assert_eq!(got.unwrap(), text.into_bytes());
    }
}
