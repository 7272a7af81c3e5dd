//! Waking a service's event loop from another thread of the same process (a device reader
//! handing samples over an `rtrb` ring): a non-blocking socket pair whose reading end is
//! attached to the loop's WaitSet. No second iceoryx2 node, no event service.

use crate::NodeError;
use iceoryx2_bb_posix::socket_pair::StreamingSocket;

/// The thread's end: `wake()` after pushing into the ring.
#[derive(Debug)]
pub struct Waker {
    socket: StreamingSocket,
}

/// The loop's end: pass it to [`crate::Runtime::run`] as an input.
#[derive(Debug)]
pub struct WakeReceiver {
    label: String,
    socket: StreamingSocket,
}

pub(crate) fn channel(label: &str) -> Result<(WakeReceiver, Waker), NodeError> {
    let (a, b) = StreamingSocket::create_pair().map_err(NodeError::WakeChannel)?;
    Ok((
        WakeReceiver {
            label: label.to_string(),
            socket: a,
        },
        Waker { socket: b },
    ))
}

impl Waker {
    /// Wakes the loop. A full socket buffer means a wake-up is already pending: nothing lost.
    pub fn wake(&self) {
        if let Err(e) = self.socket.try_send(&[1]) {
            tracing::trace!("wake: {e:?}");
        }
    }
}

impl WakeReceiver {
    pub fn label(&self) -> &str {
        &self.label
    }

    /// This channel as an input of [`crate::Runtime::run`], named by its label.
    pub fn input(&self) -> crate::Input<'_> {
        crate::Input {
            name: &self.label,
            wake: crate::InputWake::Thread(self),
            paced: None,
        }
    }

    pub(crate) fn socket(&self) -> &StreamingSocket {
        &self.socket
    }

    /// Blocks until a wake-up arrives or `timeout` passes; whether one came (and was read).
    /// For a thread that waits on this channel alone (benchmarks), not for a WaitSet input.
    pub fn wait_timeout(&self, timeout: std::time::Duration) -> bool {
        let mut buf = [0u8; 64];
        matches!(self.socket.timed_receive(&mut buf, timeout), Ok(n) if n > 0)
    }

    /// Reads every pending wake-up byte.
    pub(crate) fn drain(&self) {
        let mut buf = [0u8; 256];
        while matches!(self.socket.try_receive(&mut buf), Ok(n) if n > 0) {}
    }
}

#[cfg(test)]
mod tests {
    use crate::{EventHandler, Flow, Runtime, TopicsConfig};

    #[test]
    fn a_thread_wakes_the_loop() {
        let instance = format!("waketest{}", std::process::id());
        let rt = Runtime::new_tool(&instance, "svc", TopicsConfig::default()).unwrap();
        let (receiver, waker) = rt.wake_channel("dev").unwrap();
        let (tx, rx) = std::sync::mpsc::channel::<()>();
        let t = std::thread::spawn(move || {
            for _ in 0..3 {
                if rx.recv().is_err() {
                    return;
                }
                // Several wake-ups before the loop runs count as one.
                waker.wake();
                waker.wake();
            }
        });
        struct H {
            woken: u32,
            names_ok: bool,
            tx: std::sync::mpsc::Sender<()>,
        }
        impl EventHandler for H {
            fn on_input(&mut self, input: &str) -> Flow {
                self.names_ok &= input == "dev";
                self.woken += 1;
                if self.woken == 3 {
                    return Flow::Stop;
                }
                std::thread::sleep(std::time::Duration::from_millis(5));
                let _ = self.tx.send(());
                Flow::Continue
            }
        }
        let mut h = H {
            woken: 0,
            names_ok: true,
            tx: tx.clone(),
        };
        tx.send(()).unwrap();
        rt.run(&[receiver.input()], &mut h).unwrap();
        let (woken, names_ok) = (h.woken, h.names_ok);
        drop(tx);
        drop(h);
        t.join().unwrap();
        assert_eq!(woken, 3);
        assert!(names_ok);
    }
}
