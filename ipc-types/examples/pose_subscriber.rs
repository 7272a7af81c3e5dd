//! Subscribe to the poses of a running pipeline from any Rust process:
//! `cargo run --release -p tspose-ipc-types --example pose_subscriber -- demo`

use tspose_ipc_types::client::PoseSubscriber;
use tspose_ipc_types::pose_flags;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let instance = std::env::args().nth(1).unwrap_or_else(|| "demo".into());
    let count: usize = std::env::args()
        .nth(2)
        .and_then(|n| n.parse().ok())
        .unwrap_or(usize::MAX);
    let poses = PoseSubscriber::connect(&instance)?;
    for _ in 0..count {
        let p = poses.next()?;
        let ok = p.flags & pose_flags::VALID != 0 && p.flags & pose_flags::QUALITY_MASK == 0;
        println!(
            "{} x={:.4} y={:.4} z={:.4} m roll={:.4} pitch={:.4} yaw={:.4} deg {}",
            p.time_ns,
            p.position_m[0],
            p.position_m[1],
            p.position_m[2],
            p.roll_rad.to_degrees(),
            p.pitch_rad.to_degrees(),
            p.yaw_rad.to_degrees(),
            if ok { "ok" } else { "flagged" }
        );
    }
    Ok(())
}
