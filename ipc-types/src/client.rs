//! A small client for any local Rust process: subscribe to the poses of a running pipeline.
//!
//! ```no_run
//! let poses = tspose_ipc_types::client::PoseSubscriber::connect("demo")?;
//! loop {
//!     let p = poses.next()?;
//!     println!("{:?} {}", p.position_m, p.yaw_rad);
//! }
//! # Ok::<(), tspose_ipc_types::client::ClientError>(())
//! ```

use crate::{Pose, service_name, topic};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("cannot subscribe to the poses of instance `{instance}` (is it running?): {detail}")]
    Connect { instance: String, detail: String },
    #[error("receive failed: {0}")]
    Receive(String),
    #[error("interrupted")]
    Interrupted,
}

/// Poses of one pipeline instance (`tspose/<instance>/pose`).
pub struct PoseSubscriber {
    _node: Node<ipc::Service>,
    subscriber: Subscriber<ipc::Service, Pose, ()>,
    listener: Listener<ipc::Service>,
}

impl PoseSubscriber {
    pub fn connect(instance: &str) -> Result<Self, ClientError> {
        let err = |d: String| ClientError::Connect {
            instance: instance.to_string(),
            detail: d,
        };
        let name = service_name(instance, topic::POSE);
        let sn: ServiceName = name.as_str().try_into().map_err(|e| err(format!("{e:?}")))?;
        let node = NodeBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| err(format!("{e:?}")))?;
        let subscriber = node
            .service_builder(&sn)
            .publish_subscribe::<Pose>()
            .open()
            .map_err(|e| err(format!("{e:?}")))?
            .subscriber_builder()
            .create()
            .map_err(|e| err(format!("{e:?}")))?;
        let listener = node
            .service_builder(&sn)
            .event()
            .open()
            .map_err(|e| err(format!("{e:?}")))?
            .listener_builder()
            .create()
            .map_err(|e| err(format!("{e:?}")))?;
        Ok(Self {
            _node: node,
            subscriber,
            listener,
        })
    }

    /// [`Self::connect`], retried every 50 ms for up to `within` while the pipeline starts
    /// (iceoryx2 announces no service creation to wait on); the last error after that.
    pub fn connect_within(instance: &str, within: Duration) -> Result<Self, ClientError> {
        let t0 = std::time::Instant::now();
        loop {
            match Self::connect(instance) {
                Err(_) if t0.elapsed() < within => std::thread::sleep(Duration::from_millis(50)),
                r => return r,
            }
        }
    }

    fn try_receive(&self) -> Result<Option<Pose>, ClientError> {
        Ok(self
            .subscriber
            .receive()
            .map_err(|e| ClientError::Receive(format!("{e:?}")))?
            .map(|s| *s.payload()))
    }

    /// The next pose, blocking until one arrives (no busy waiting).
    pub fn next(&self) -> Result<Pose, ClientError> {
        loop {
            if let Some(p) = self.next_timeout(Duration::from_secs(1))? {
                return Ok(p);
            }
        }
    }

    /// The next pose, or `None` after `timeout`.
    pub fn next_timeout(&self, timeout: Duration) -> Result<Option<Pose>, ClientError> {
        if let Some(p) = self.try_receive()? {
            return Ok(Some(p));
        }
        self.listener.timed_wait(|_| {}, timeout).map_err(|e| match e {
            iceoryx2::port::listener::ListenerWaitError::InterruptSignal => ClientError::Interrupted,
            e => ClientError::Receive(format!("{e:?}")),
        })?;
        self.try_receive()
    }

    /// The newest pose queued (older ones are discarded), or `None`.
    pub fn latest(&self) -> Result<Option<Pose>, ClientError> {
        let mut newest = None;
        while let Some(p) = self.try_receive()? {
            newest = Some(p);
        }
        Ok(newest)
    }
}
