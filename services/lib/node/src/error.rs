//! Errors of the node runtime. Each keeps iceoryx2's own (small, `Copy`) error type and names
//! the topic or port it concerns.

use iceoryx2::node::{NodeCreationFailure, NodeListFailure};
use iceoryx2::port::listener::ListenerCreateError;
use iceoryx2::port::notifier::{NotifierCreateError, NotifierNotifyError};
use iceoryx2::port::publisher::PublisherCreateError;
use iceoryx2::port::subscriber::SubscriberCreateError;
use iceoryx2::port::{LoanError, ReceiveError};
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::waitset::{WaitSetAttachmentError, WaitSetCreateError, WaitSetRunError};
use iceoryx2_bb_posix::socket_pair::{StreamingSocketPairCreationError, StreamingSocketPairSendError};

#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    #[error("`{name}` is not a valid iceoryx2 name")]
    InvalidName { name: String },
    #[error("cannot create the iceoryx2 node {name}: {source:?}")]
    CreateNode {
        name: String,
        source: NodeCreationFailure,
    },
    #[error("topic `{topic}` has no sizes: it is none of {known:?} (declare extra topics in [topics.extra])")]
    UnknownTopic { topic: String, known: Vec<String> },
    #[error("topic {topic}: {source:?}")]
    OpenOrCreateTopic {
        topic: String,
        source: PublishSubscribeOpenOrCreateError,
    },
    #[error("topic {topic} (is the pipeline of instance `{instance}` running?): {source:?}")]
    OpenTopic {
        topic: String,
        instance: String,
        source: PublishSubscribeOpenError,
    },
    #[error("event service of {topic}: {source:?}")]
    Event {
        topic: String,
        source: EventOpenOrCreateError,
    },
    #[error("publisher of {topic}: {source:?}")]
    Publisher {
        topic: String,
        source: PublisherCreateError,
    },
    #[error("subscriber of {topic}: {source:?}")]
    Subscriber {
        topic: String,
        source: SubscriberCreateError,
    },
    #[error("listener of {topic}: {source:?}")]
    Listener {
        topic: String,
        source: ListenerCreateError,
    },
    #[error("notifier of {topic}: {source:?}")]
    Notifier {
        topic: String,
        source: NotifierCreateError,
    },
    #[error("receive on {topic}: {source:?}")]
    Receive { topic: String, source: ReceiveError },
    #[error("waitset: {0:?}")]
    WaitSetCreate(WaitSetCreateError),
    #[error("waitset attachment: {0:?}")]
    WaitSetAttach(WaitSetAttachmentError),
    #[error("waitset wait: {0:?}")]
    WaitSetRun(WaitSetRunError),
    #[error("wake channel: {0:?}")]
    WakeChannel(StreamingSocketPairCreationError),
    #[error("list nodes: {0:?}")]
    ListNodes(NodeListFailure),
    #[error("the source ended: {0}")]
    SourceEnded(String),
    #[error("cannot start thread {name}: {source}")]
    Thread { name: String, source: std::io::Error },
}

/// Why a message was not sent.
#[derive(Debug, Clone, Copy, thiserror::Error)]
pub enum SendError {
    #[error("loan: {0:?}")]
    Loan(LoanError),
    #[error("send: {0:?}")]
    Send(iceoryx2::port::SendError),
    #[error("notify: {0:?}")]
    Notify(NotifierNotifyError),
    #[error("frame of {len} bytes not sent: its pixels were never written")]
    Unwritten { len: usize },
}

/// Why a wake-up was not delivered (the loop wakes on its deadline anyway).
pub type WakeError = StreamingSocketPairSendError;
