//! Bounded fuzzing of the three parsers and their framers: random bytes and mutations of
//! valid frames (flipped, inserted, deleted bytes, cut short, glued together). Shared by the
//! test suite and `examples/fuzz_parsers.rs`.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tspose_devices::geocom::{FullMeasurement, LineEvent, LineFramer, encode_request, parse_line};
use tspose_devices::{hca, nivel};

#[derive(Debug, Default, Clone, Copy)]
pub struct FuzzStats {
    pub inputs: u64,
    pub accepted: u64,
}

fn geocom_seeds() -> Vec<Vec<u8>> {
    let body = "0,1.2345678901,1.5707963268,0.0000048481,0.0,0.0,0.0000048481,20.12345,3723150";
    let c = tspose_devices::geocom::crc16_arc(format!("%R1P,0,17:{body}").as_bytes());
    vec![
        format!("%R1P,0,17:{body}\r\n").into_bytes(),
        format!("%R1P,0,17,{c}:{body}\r\n").into_bytes(),
        b"%R1P,0,3:1285,\"a,b\",0.5\r\n".to_vec(),
        encode_request(2167, 9, "0,1", true),
    ]
}

fn hca_seeds() -> Vec<Vec<u8>> {
    let mut v = Vec::new();
    for res in [hca::Resolution::BCD4_DEG_0_0001, hca::Resolution::BCD3_DEG_0_001] {
        let mut data = hca::encode_bcd(-12.3456, res).unwrap_or_default();
        data.extend(hca::encode_bcd(3.21, res).unwrap_or_default());
        data.extend([0x00, 0x25, 0x00]);
        v.push(hca::encode_frame(0, hca::cmd::READ_ANGLES_REPLY, &data));
    }
    v.push(hca::encode_frame(0, hca::cmd::SET_OUTPUT_MODE_REPLY, &[0]));
    v
}

fn nivel_seeds() -> Vec<Vec<u8>> {
    vec![
        nivel::encode_answer("C1N1 X:-0.084 Y:+0.296 T:+24.4"),
        nivel::encode_answer("C1N1 OK"),
        nivel::encode_answer("C1N1 T: +24.2"),
    ]
}

/// A random input: pure noise, or a mutated (and possibly glued) seed.
fn input(rng: &mut ChaCha8Rng, seeds: &[Vec<u8>]) -> Vec<u8> {
    if rng.random_bool(0.3) {
        let n = rng.random_range(0..300);
        return (0..n).map(|_| rng.random()).collect();
    }
    let mut v = seeds[rng.random_range(0..seeds.len())].clone();
    if rng.random_bool(0.3) {
        v.extend_from_slice(&seeds[rng.random_range(0..seeds.len())]);
    }
    for _ in 0..rng.random_range(0..6) {
        if v.is_empty() {
            break;
        }
        let i = rng.random_range(0..v.len());
        match rng.random_range(0..4) {
            0 => v[i] = rng.random(),
            1 => v.insert(i, rng.random()),
            2 => {
                v.remove(i);
            }
            _ => v.truncate(i),
        }
    }
    v
}

pub fn fuzz_geocom(n: u64, seed: u64) -> FuzzStats {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let seeds = geocom_seeds();
    let mut st = FuzzStats::default();
    let mut framer = LineFramer::default();
    for _ in 0..n {
        let v = input(&mut rng, &seeds);
        st.inputs += 1;
        for crc in [false, true] {
            if let Ok(p) = parse_line(&v, crc) {
                st.accepted += 1;
                let _ = FullMeasurement::from_reply(&p.reply);
            }
        }
        let _ = tspose_devices::geocom::frame::peek_trid(&v);
        framer.push(&v);
        while let Some(e) = framer.next_event() {
            if let LineEvent::Line(l) = e {
                let _ = parse_line(&l, false);
            }
        }
        assert!(framer.pending() <= tspose_devices::geocom::frame::MAX_LINE_BYTES + 400);
    }
    st
}

pub fn fuzz_hca(n: u64, seed: u64) -> FuzzStats {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let seeds = hca_seeds();
    let mut st = FuzzStats::default();
    let mut framer = hca::Framer::default();
    let resolutions = [
        hca::Resolution::BCD4_DEG_0_0001,
        hca::Resolution::BCD3_DEG_0_001,
        hca::Resolution::BCD3_DEG_0_01,
    ];
    for _ in 0..n {
        let v = input(&mut rng, &seeds);
        st.inputs += 1;
        framer.push(&v);
        while let Some(r) = framer.next_frame() {
            if let Ok(f) = r {
                for res in resolutions {
                    if parse_angles_ok(&f, res) {
                        st.accepted += 1;
                    }
                }
            }
        }
        for res in resolutions {
            let _ = hca::decode_bcd(v.get(..res.bytes.min(v.len())).unwrap_or(&[]), res);
        }
        assert!(framer.pending() <= 300 + hca::MAX_DATA + 5);
    }
    st
}

fn parse_angles_ok(f: &hca::Frame, res: hca::Resolution) -> bool {
    match hca::parse_angles(f, res) {
        Ok(a) => {
            assert!(a.x_deg.abs() <= res.max_deg() && a.y_deg.abs() <= res.max_deg());
            true
        }
        Err(_) => false,
    }
}

pub fn fuzz_nivel(n: u64, seed: u64) -> FuzzStats {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let seeds = nivel_seeds();
    let mut st = FuzzStats::default();
    let mut framer = nivel::Framer::default();
    for _ in 0..n {
        let v = input(&mut rng, &seeds);
        st.inputs += 1;
        let _ = nivel::parse_answer(&v, "C1", "N1");
        framer.push(&v);
        while let Some(r) = framer.next_frame() {
            if let Ok(text) = r
                && nivel::parse_answer(&text, "C1", "N1").is_ok()
            {
                st.accepted += 1;
            }
        }
        assert!(framer.pending() <= 300 + nivel::MAX_TEXT + 8);
    }
    st
}
