//! Property tests over arbitrary bytes, seeded (the same cases every run, a few seconds in
//! CI): the GeoCOM, 0x68-inclinometer and Nivel framers and parsers never panic, and a framer
//! holds no more than one partial frame or line once it has handed out what it can, whatever
//! arrives and however it is cut into reads. The random-seed fuzzing is `tests/fuzz.rs`.

use proptest::prelude::*;
use tspose_devices::geocom::frame::MAX_LINE_BYTES;
use tspose_devices::geocom::{FullMeasurement, LineEvent, LineFramer, parse_line};
use tspose_devices::{hca, nivel};

const CASES: u32 = 3000;

fn runner(seed: u8) -> proptest::test_runner::TestRunner {
    tspose_testkit::seeded_runner(CASES, seed)
}

/// Bytes of any value, with the ones the protocols give a meaning to over-represented (so
/// that frames start, end and nearly parse more often than in uniform noise).
fn byte(special: &'static [u8]) -> impl Strategy<Value = u8> {
    prop_oneof![3 => any::<u8>(), 2 => proptest::sample::select(special)]
}

/// What arrives: a few reads of arbitrary bytes, some of them whole valid frames.
fn reads(
    special: &'static [u8],
    frame: impl Strategy<Value = Vec<u8>> + Clone,
) -> impl Strategy<Value = Vec<Vec<u8>>> {
    let read = prop_oneof![
        3 => proptest::collection::vec(byte(special), 0..300),
        1 => frame,
    ];
    proptest::collection::vec(read, 1..10)
}

const GEOCOM_BYTES: &[u8] = b"%R1P,:0123456789.-\"\\\r\n";

#[test]
fn geocom_framer_and_parser_on_arbitrary_bytes() {
    let valid = (any::<u16>(), proptest::collection::vec(-1e4f64..1e4, 0..10)).prop_map(|(trid, v)| {
        let body: Vec<String> = v.iter().map(|x| format!("{x:.6}")).collect();
        format!("%R1P,0,{trid}:0,{}\r\n", body.join(",")).into_bytes()
    });
    runner(1)
        .run(&reads(GEOCOM_BYTES, valid), |reads| {
            let mut f = LineFramer::default();
            for r in &reads {
                f.push(r);
                while let Some(e) = f.next_event() {
                    if let LineEvent::Line(line) = e {
                        prop_assert!(line.len() <= MAX_LINE_BYTES);
                        for crc in [false, true] {
                            if let Ok(p) = parse_line(&line, crc)
                                && let Ok(m) = FullMeasurement::from_reply(&p.reply)
                            {
                                let _ = m.check(true, 3500.0);
                            }
                        }
                        let _ = tspose_devices::geocom::frame::peek_trid(&line);
                    }
                }
                prop_assert!(f.pending() <= MAX_LINE_BYTES, "{} bytes pending", f.pending());
            }
            Ok(())
        })
        .unwrap();
}

const HCA_BYTES: &[u8] = &[hca::SYNC, 0x04, 0x0D, 0x10, 0x84, 0x8C, 0x00, 0x99];

#[test]
fn hca_framer_and_parser_on_arbitrary_bytes() {
    let valid = (
        any::<u8>(),
        proptest::collection::vec(any::<u8>(), 0..=hca::MAX_DATA),
    )
        .prop_map(|(cmd, data)| hca::encode_frame(0, cmd, &data));
    let resolutions = [
        hca::Resolution::BCD4_DEG_0_0001,
        hca::Resolution::BCD3_DEG_0_001,
        hca::Resolution::BCD3_DEG_0_01,
    ];
    runner(2)
        .run(&reads(HCA_BYTES, valid), |reads| {
            let mut f = hca::Framer::default();
            for r in &reads {
                f.push(r);
                while let Some(next) = f.next_frame() {
                    if let Ok(frame) = next {
                        prop_assert!(frame.data.len() <= hca::MAX_DATA);
                        for res in resolutions {
                            if let Ok(a) = hca::parse_angles(&frame, res) {
                                prop_assert!(
                                    a.x_deg.abs() <= res.max_deg() && a.y_deg.abs() <= res.max_deg()
                                );
                            }
                        }
                    }
                }
                // At most one partial frame (sync, length, address, command, data, checksum).
                prop_assert!(f.pending() <= hca::MAX_DATA + 5, "{} bytes pending", f.pending());
            }
            Ok(())
        })
        .unwrap();
}

const NIVEL_BYTES: &[u8] = &[
    nivel::SYN,
    nivel::STX,
    nivel::ETX,
    b'C',
    b'1',
    b'N',
    b'X',
    b':',
    b' ',
    b'+',
    b'0',
];

#[test]
fn nivel_framer_and_parser_on_arbitrary_bytes() {
    let valid = proptest::collection::vec(0x20u8..=0x7E, 0..=nivel::MAX_TEXT)
        .prop_map(|text| nivel::encode_answer(&String::from_utf8_lossy(&text)));
    runner(3)
        .run(&reads(NIVEL_BYTES, valid), |reads| {
            let mut f = nivel::Framer::default();
            for r in &reads {
                let _ = nivel::parse_answer(r, "C1", "N1");
                f.push(r);
                while let Some(next) = f.next_frame() {
                    if let Ok(text) = next {
                        prop_assert!(text.len() <= nivel::MAX_TEXT + 1);
                        let _ = nivel::parse_answer(&text, "C1", "N1");
                    }
                }
                // At most one partial answer (STX, text, ETX, two checksum bytes).
                prop_assert!(
                    f.pending() <= nivel::MAX_TEXT + 3,
                    "{} bytes pending",
                    f.pending()
                );
            }
            Ok(())
        })
        .unwrap();
}
