//! A line that never goes quiet: a pseudo-terminal on which bytes arrive all the time,
//! whatever the driver sends (a sensor streaming on its own at another rate, line noise, the
//! wrong device on the port). What a driver writes is read and dropped, so that its writes
//! never block.

use super::{EmulatorHandle, pty_pair};
use std::io;
use std::sync::atomic::Ordering;
use std::time::Duration;

/// Writes `chunk` every `every` (counted in the handle's `replies`) until stopped.
pub fn spawn_pty(chunk: Vec<u8>, every: Duration) -> io::Result<EmulatorHandle> {
    let (mut link, slave, path) = pty_pair(0)?;
    EmulatorHandle::spawn("chatter", path, Some(slave), move |stop, counts| {
        let mut buf = [0u8; 256];
        while !stop.load(Ordering::Relaxed) {
            // Also the pacing: waits up to `every` for the driver's bytes.
            if link.read(&mut buf, every).is_err() {
                std::thread::sleep(every);
            }
            // Bounded by the port's timeout (set by the read): a full buffer only drops.
            if let Some(w) = link.writer()
                && w.write_all(&chunk).is_ok()
            {
                counts.replies.fetch_add(1, Ordering::Relaxed);
            }
        }
    })
}
