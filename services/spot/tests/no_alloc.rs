//! Once warm, the detector does not allocate: a counting global allocator proves it.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use tspose_sim::FrameRenderer;
use tspose_sim::scene::{CameraSim, StrayLight};
use tspose_spot::{Detector, DetectorConfig};

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator; only counts calls made on this thread while
// counting is on (const thread-locals without destructors are safe to touch here).
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            ALLOCATIONS.with(|a| a.set(a.get() + 1));
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            ALLOCATIONS.with(|a| a.set(a.get() + 1));
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

#[test]
fn detection_does_not_allocate_once_warm() {
    let cfg = CameraSim {
        stray_light: vec![StrayLight {
            u_px: 600.0,
            v_px: 100.0,
            sigma_px: 15.0,
            peak_dn: 150.0,
        }],
        ..CameraSim::default()
    };
    let r = FrameRenderer::new(1280, 1024, &cfg, 11);
    // A moving spot (window hits), jumps and gaps (full-frame fallbacks), stray light.
    let frames: Vec<Vec<u8>> = (0..24u64)
        .map(|k| {
            let mut f = vec![0; r.frame_bytes()];
            let spot = match k % 8 {
                7 => None,
                6 => Some((100.0 + 37.0 * k as f64, 900.0)),
                _ => Some((400.0 + 5.0 * k as f64, 500.0 - 3.0 * k as f64)),
            };
            r.render(k, spot, &mut f);
            f
        })
        .collect();
    let mut d = Detector::new(DetectorConfig::default());
    for f in &frames {
        d.detect(f, 1280, 1024, 1280).unwrap();
    }
    COUNTING.with(|c| c.set(true));
    let mut valid = 0;
    for _ in 0..5 {
        for f in &frames {
            let det = d.detect(f, 1280, 1024, 1280).unwrap();
            valid += u32::from(det.flags & tspose_ipc_types::spot_flags::VALID != 0);
        }
    }
    COUNTING.with(|c| c.set(false));
    assert!(valid > 80, "{valid} valid detections");
    assert_eq!(ALLOCATIONS.with(Cell::get), 0, "allocations while detecting");
}
