//! The live view's WebSocket server: the Foxglove WebSocket protocol v1 (subprotocol
//! `foxglove.sdk.v1`, or its older name `foxglove.websocket.v1`) over the `foxglove` crate's
//! channels and message encoders, with what the crate's own server lacks:
//!
//! - An `Origin` allow-list. Browsers send `Origin` on every WebSocket handshake and let any
//!   page open `ws://127.0.0.1:…`, so a handshake with an origin not on the list is refused
//!   (403): a web page the operator opens cannot read the view. A handshake without `Origin`
//!   is not from a web page (tools, scripts, the tests' clients) and is accepted.
//! - A client cap: a handshake beyond `max_clients` is refused (503).
//! - Each client's backlog bounded in bytes ([`Outbox`]): a stalled client loses its oldest
//!   message data, not the service its memory.
//!
//! Why not the crate's server behind a gate: it only listens on TCP, so a gate in front of it
//! would leave that port open on loopback, reachable by any page that scans for it.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError, RwLock, RwLockReadGuard, RwLockWriteGuard, Weak};
use std::time::Duration;

use foxglove::ws_protocol::client::ClientMessage;
use foxglove::ws_protocol::server::advertise::advertise_channels;
use foxglove::ws_protocol::server::{MessageData, ServerInfo, Unadvertise};
use foxglove::ws_protocol::{BinaryMessage, JsonMessage};
use foxglove::{ChannelId, Context, FoxgloveError, Metadata, RawChannel, Sink, SinkId};
use futures_util::stream::{SplitSink, SplitStream};
use futures_util::{SinkExt, StreamExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Notify;
use tokio::task::{JoinHandle, JoinSet};
use tokio_tungstenite::WebSocketStream;
use tokio_tungstenite::tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tokio_tungstenite::tungstenite::http::{HeaderValue, StatusCode};
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tokio_tungstenite::tungstenite::{self, Message};
use tspose_node::monotonic_ns;

/// The subprotocols served, preferred first: the same v1 messages (inline schemas) under the
/// name the `foxglove` crate 0.30 negotiates and under the older one.
const SUBPROTOCOLS: [&str; 2] = ["foxglove.sdk.v1", "foxglove.websocket.v1"];
/// A client that has not completed its handshake by then is dropped.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);
/// Clients only send small JSON (subscribe, unsubscribe): larger messages end the connection.
const CLIENT_MESSAGE_MAX_BYTES: usize = 64 * 1024;
/// How long a stopping server waits for its clients to answer its close frame.
const CLOSE_TIMEOUT: Duration = Duration::from_secs(1);
/// At most one warning of a kind (refused origin, full, slow client…) this often.
const WARN_EVERY_NS: u64 = 10_000_000_000;

/// Who may connect and how much is held for each client.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Policy {
    /// Browser origins allowed besides none (`scheme://host[:port]`, ASCII case ignored).
    pub allowed_origins: Vec<String>,
    pub max_clients: usize,
    pub client_backlog_bytes: usize,
}

/// Whether a handshake with these `Origin` header values may proceed: none at all (not a web
/// page), or exactly one, on `allowed`. Several `Origin` headers, or one not UTF-8, are
/// refused.
pub fn origin_allowed(origins: &[&[u8]], allowed: &[String]) -> bool {
    match origins {
        [] => true,
        [origin] => std::str::from_utf8(origin)
            .is_ok_and(|o| allowed.iter().any(|a| a.eq_ignore_ascii_case(o.trim()))),
        _ => false,
    }
}

/// Checks an `allowed_origins` entry: `null`, or `scheme://host[:port]` without a path
/// (`file://` for pages loaded from files).
pub fn check_origin(origin: &str) -> Result<(), String> {
    if origin == "null" {
        return Ok(());
    }
    match origin.split_once("://") {
        Some((scheme, rest))
            if !scheme.is_empty()
                && scheme
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "+-.".contains(c))
                && !rest.contains(['/', ' ', '\t']) =>
        {
            Ok(())
        }
        _ => Err(format!(
            "allowed_origins: `{origin}` is not an origin (`scheme://host[:port]`, no path, or `null`)"
        )),
    }
}

/// Control messages beyond a client's backlog: the client cannot be kept in step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error(
    "{control_bytes} bytes of control messages queued, beyond the client's backlog of {budget_bytes} bytes"
)]
pub struct BacklogOverflow {
    pub control_bytes: usize,
    pub budget_bytes: usize,
}

/// A client's outgoing messages, at most `budget_bytes` of them (payload bytes) queued.
///
/// Message data (poses, images, …) makes room by dropping the oldest first: a stalled viewer
/// wants the newest data, and keeps its connection through a short stall (a background tab, a
/// slow link) instead of reconnecting and re-subscribing. A message that alone exceeds what
/// control messages leave of the budget is dropped itself. Control messages (server info,
/// advertisements) cannot be dropped without the client losing step: one beyond the budget,
/// even with no data left, is a [`BacklogOverflow`], and the server disconnects the client.
/// Control messages go out first; data only flows to subscriptions, which follow the
/// advertisement, so no data overtakes the advertisement it depends on.
#[derive(Debug)]
pub struct Outbox {
    control: VecDeque<Message>,
    data: VecDeque<Message>,
    control_bytes: usize,
    data_bytes: usize,
    budget_bytes: usize,
}

impl Outbox {
    pub fn new(budget_bytes: usize) -> Self {
        Self {
            control: VecDeque::new(),
            data: VecDeque::new(),
            control_bytes: 0,
            data_bytes: 0,
            budget_bytes,
        }
    }

    /// Queues message data; the number of messages dropped for it (older ones, or this one).
    pub fn push_data(&mut self, message: Message) -> usize {
        let n = message.len();
        if self.control_bytes + n > self.budget_bytes {
            return 1;
        }
        let dropped = self.make_room(n);
        self.data_bytes += n;
        self.data.push_back(message);
        dropped
    }

    /// Queues a control message, dropping the oldest data to make room; the number dropped.
    pub fn push_control(&mut self, message: Message) -> Result<usize, BacklogOverflow> {
        let n = message.len();
        if self.control_bytes + n > self.budget_bytes {
            return Err(BacklogOverflow {
                control_bytes: self.control_bytes + n,
                budget_bytes: self.budget_bytes,
            });
        }
        let dropped = self.make_room(n);
        self.control_bytes += n;
        self.control.push_back(message);
        Ok(dropped)
    }

    /// Drops the oldest data until `n` more bytes fit (the caller checked that they can).
    fn make_room(&mut self, n: usize) -> usize {
        let mut dropped = 0;
        while self.queued_bytes() + n > self.budget_bytes {
            let Some(old) = self.data.pop_front() else { break };
            self.data_bytes -= old.len();
            dropped += 1;
        }
        dropped
    }

    /// The next message to send: control first.
    pub fn pop(&mut self) -> Option<Message> {
        if let Some(m) = self.control.pop_front() {
            self.control_bytes -= m.len();
            return Some(m);
        }
        let m = self.data.pop_front()?;
        self.data_bytes -= m.len();
        Some(m)
    }

    pub fn queued_bytes(&self) -> usize {
        self.control_bytes + self.data_bytes
    }

    pub fn len(&self) -> usize {
        self.control.len() + self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}
fn read<T>(m: &RwLock<T>) -> RwLockReadGuard<'_, T> {
    m.read().unwrap_or_else(PoisonError::into_inner)
}
fn write<T>(m: &RwLock<T>) -> RwLockWriteGuard<'_, T> {
    m.write().unwrap_or_else(PoisonError::into_inner)
}

/// At most one `true` every [`WARN_EVERY_NS`] (the first call included).
#[derive(Debug, Default)]
struct Throttle(AtomicU64);

impl Throttle {
    fn ready(&self) -> bool {
        let now = monotonic_ns().max(1);
        let last = self.0.load(Ordering::Relaxed);
        (last == 0 || now.saturating_sub(last) >= WARN_EVERY_NS)
            && self
                .0
                .compare_exchange(last, now, Ordering::Relaxed, Ordering::Relaxed)
                .is_ok()
    }
}

struct Client {
    addr: SocketAddr,
    /// Channel id → the client's subscription id.
    subscriptions: Mutex<HashMap<u64, u32>>,
    outbox: Mutex<Outbox>,
    /// Wakes the client's writer: messages queued, or an overflow.
    wake: Notify,
    overflow: Mutex<Option<BacklogOverflow>>,
    dropped_messages: AtomicU64,
    /// Peak of the outbox's queued bytes.
    peak_queued_bytes: AtomicUsize,
}

/// Why a handshake was refused.
#[derive(Debug)]
enum Refusal {
    Origin(String),
    Subprotocol,
    Full,
}

/// The sink the channels log to: one outbox per client, filled for its subscriptions.
pub struct Hub {
    sink_id: SinkId,
    context: Weak<Context>,
    policy: Policy,
    session_id: String,
    channels: RwLock<BTreeMap<u64, Arc<RawChannel>>>,
    clients: RwLock<Vec<Arc<Client>>>,
    /// Serialises subscription changes with the context's (un)subscriptions.
    subscribing: Mutex<()>,
    /// Clients connected, or handshaking past the checks.
    slots: AtomicUsize,
    dropped_messages: AtomicU64,
    refused_origin: Throttle,
    refused_full: Throttle,
    oversized: Throttle,
    /// The server is stopping: writers send a close frame, the accept loop ends.
    closing: AtomicBool,
    shutdown: Notify,
}

/// A client slot, given back when dropped.
struct Slot(Arc<Hub>);

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.slots.fetch_sub(1, Ordering::AcqRel);
    }
}

impl Hub {
    fn notice(&self, client: &Client, dropped: usize) {
        if dropped == 0 {
            return;
        }
        self.dropped_messages.fetch_add(dropped as u64, Ordering::Relaxed);
        if client
            .dropped_messages
            .fetch_add(dropped as u64, Ordering::Relaxed)
            == 0
        {
            tracing::warn!(
                "foxglove: client {} is slow: dropping its oldest messages (client_backlog_bytes = {})",
                client.addr,
                self.policy.client_backlog_bytes
            );
        }
    }

    fn queue_control(&self, client: &Client, message: Message) {
        let pushed = {
            let mut outbox = lock(&client.outbox);
            let pushed = outbox.push_control(message);
            client
                .peak_queued_bytes
                .fetch_max(outbox.queued_bytes(), Ordering::Relaxed);
            pushed
        };
        match pushed {
            Ok(dropped) => self.notice(client, dropped),
            Err(e) => {
                lock(&client.overflow).get_or_insert(e);
            }
        }
        client.wake.notify_one();
    }

    fn try_slot(self: &Arc<Self>) -> Option<Slot> {
        let max = self.policy.max_clients;
        self.slots
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| {
                (n < max).then_some(n + 1)
            })
            .ok()
            .map(|_| Slot(self.clone()))
    }

    /// The checks of a handshake, in order: origin, subprotocol, room.
    fn admit(self: &Arc<Self>, req: &Request) -> Result<(Slot, &'static str), Refusal> {
        let origins: Vec<&[u8]> = req
            .headers()
            .get_all("origin")
            .iter()
            .map(|v| v.as_bytes())
            .collect();
        if !origin_allowed(&origins, &self.policy.allowed_origins) {
            let shown = origins
                .iter()
                .map(|o| String::from_utf8_lossy(o).into_owned())
                .collect::<Vec<_>>()
                .join(", ");
            return Err(Refusal::Origin(shown));
        }
        let offered: Vec<&str> = req
            .headers()
            .get_all("sec-websocket-protocol")
            .iter()
            .flat_map(|h| h.to_str().unwrap_or_default().split(','))
            .map(str::trim)
            .collect();
        let protocol = SUBPROTOCOLS
            .into_iter()
            .find(|p| offered.contains(p))
            .ok_or(Refusal::Subprotocol)?;
        let slot = self.try_slot().ok_or(Refusal::Full)?;
        Ok((slot, protocol))
    }

    fn refusal_response(&self, refusal: &Refusal, addr: SocketAddr) -> ErrorResponse {
        let (status, body) = match refusal {
            Refusal::Origin(origin) => {
                if self.refused_origin.ready() {
                    tracing::warn!(
                        "foxglove: refused {addr} from origin `{origin}`: not in allowed_origins {:?}",
                        self.policy.allowed_origins
                    );
                }
                (StatusCode::FORBIDDEN, "origin not allowed".to_string())
            }
            Refusal::Subprotocol => (
                StatusCode::BAD_REQUEST,
                format!("offer subprotocol {}", SUBPROTOCOLS[0]),
            ),
            Refusal::Full => {
                if self.refused_full.ready() {
                    tracing::warn!(
                        "foxglove: refused {addr}: {} clients already (max_clients)",
                        self.policy.max_clients
                    );
                }
                (
                    StatusCode::SERVICE_UNAVAILABLE,
                    format!("at most {} clients", self.policy.max_clients),
                )
            }
        };
        let mut response = ErrorResponse::new(Some(body));
        *response.status_mut() = status;
        response
    }

    /// A new client with the server info and the channels queued.
    fn connect(&self, addr: SocketAddr) -> Arc<Client> {
        let client = Arc::new(Client {
            addr,
            subscriptions: Mutex::new(HashMap::new()),
            outbox: Mutex::new(Outbox::new(self.policy.client_backlog_bytes)),
            wake: Notify::new(),
            overflow: Mutex::new(None),
            dropped_messages: AtomicU64::new(0),
            peak_queued_bytes: AtomicUsize::new(0),
        });
        let info = ServerInfo::new("tspose").with_session_id(self.session_id.clone());
        self.queue_control(&client, Message::text(info.to_string()));
        // Channels, then clients, as in `add_channels`: no channel is missed or told twice.
        let channels = read(&self.channels);
        let advertise = advertise_channels(channels.values());
        if !advertise.channels.is_empty() {
            self.queue_control(&client, Message::text(advertise.to_string()));
        }
        write(&self.clients).push(client.clone());
        drop(channels);
        tracing::info!("foxglove: client {addr} connected");
        client
    }

    fn disconnect(&self, client: &Arc<Client>) {
        let _guard = lock(&self.subscribing);
        write(&self.clients).retain(|c| !Arc::ptr_eq(c, client));
        let channels: Vec<u64> = lock(&client.subscriptions).drain().map(|(c, _)| c).collect();
        self.unsubscribe_unwanted(&channels);
        tracing::info!(
            "foxglove: client {} disconnected ({} messages dropped for it)",
            client.addr,
            client.dropped_messages.load(Ordering::Relaxed)
        );
    }

    /// Unsubscribes the context from those of `channels` no client subscribes to any more.
    fn unsubscribe_unwanted(&self, channels: &[u64]) {
        let clients = read(&self.clients);
        let unwanted: Vec<ChannelId> = channels
            .iter()
            .filter(|c| !clients.iter().any(|cl| lock(&cl.subscriptions).contains_key(c)))
            .map(|&c| ChannelId::new(c))
            .collect();
        drop(clients);
        if !unwanted.is_empty()
            && let Some(ctx) = self.context.upgrade()
        {
            ctx.unsubscribe_channels(self.sink_id, &unwanted);
        }
    }

    fn on_client_message(&self, client: &Client, text: &str) {
        let message = match ClientMessage::parse_json(text) {
            Ok(m) => m,
            Err(e) => {
                tracing::debug!("foxglove: client {}: {e}", client.addr);
                return;
            }
        };
        let _guard = lock(&self.subscribing);
        match message {
            ClientMessage::Subscribe(s) => {
                let channels = read(&self.channels);
                let mut subscriptions = lock(&client.subscriptions);
                let mut added = Vec::new();
                for sub in s.subscriptions {
                    let taken = subscriptions.values().any(|&id| id == sub.id);
                    if channels.contains_key(&sub.channel_id)
                        && !taken
                        && !subscriptions.contains_key(&sub.channel_id)
                    {
                        subscriptions.insert(sub.channel_id, sub.id);
                        added.push(ChannelId::new(sub.channel_id));
                    }
                }
                drop((subscriptions, channels));
                if !added.is_empty()
                    && let Some(ctx) = self.context.upgrade()
                {
                    ctx.subscribe_channels(self.sink_id, &added);
                }
            }
            ClientMessage::Unsubscribe(u) => {
                let removed: Vec<u64> = {
                    let mut subscriptions = lock(&client.subscriptions);
                    let removed: Vec<u64> = subscriptions
                        .iter()
                        .filter(|(_, id)| u.subscription_ids.contains(id))
                        .map(|(&c, _)| c)
                        .collect();
                    removed.iter().for_each(|c| {
                        subscriptions.remove(c);
                    });
                    removed
                };
                self.unsubscribe_unwanted(&removed);
            }
            // No capabilities are advertised: nothing else is served.
            other => tracing::debug!("foxglove: client {}: ignored {other:?}", client.addr),
        }
    }

    pub fn dropped_messages(&self) -> u64 {
        self.dropped_messages.load(Ordering::Relaxed)
    }

    pub fn client_count(&self) -> usize {
        read(&self.clients).len()
    }

    /// The largest backlog any client has had, in bytes.
    pub fn peak_queued_bytes(&self) -> usize {
        read(&self.clients)
            .iter()
            .map(|c| c.peak_queued_bytes.load(Ordering::Relaxed))
            .max()
            .unwrap_or(0)
    }
}

impl Sink for Hub {
    fn id(&self) -> SinkId {
        self.sink_id
    }

    fn auto_subscribe(&self) -> bool {
        false
    }

    fn add_channels(&self, added: &[&Arc<RawChannel>]) -> Option<Vec<ChannelId>> {
        let mut channels = write(&self.channels);
        for c in added {
            channels.insert(c.id().into(), Arc::clone(c));
        }
        let advertise = advertise_channels(added.iter().copied());
        if !advertise.channels.is_empty() {
            let text = advertise.to_string();
            for client in read(&self.clients).iter() {
                self.queue_control(client, Message::text(text.clone()));
            }
        }
        None
    }

    fn remove_channel(&self, channel: &RawChannel) {
        let id: u64 = channel.id().into();
        write(&self.channels).remove(&id);
        let text = Unadvertise::new([id]).to_string();
        for client in read(&self.clients).iter() {
            lock(&client.subscriptions).remove(&id);
            self.queue_control(client, Message::text(text.clone()));
        }
    }

    fn log(&self, channel: &RawChannel, msg: &[u8], metadata: &Metadata) -> Result<(), FoxgloveError> {
        let id: u64 = channel.id().into();
        for client in read(&self.clients).iter() {
            let Some(subscription) = lock(&client.subscriptions).get(&id).copied() else {
                continue;
            };
            let bytes = MessageData::new(subscription, metadata.log_time, msg).to_bytes();
            let n = bytes.len();
            let dropped = {
                let mut outbox = lock(&client.outbox);
                let dropped = outbox.push_data(Message::binary(bytes));
                client
                    .peak_queued_bytes
                    .fetch_max(outbox.queued_bytes(), Ordering::Relaxed);
                dropped
            };
            if n > self.policy.client_backlog_bytes && self.oversized.ready() {
                tracing::warn!(
                    "foxglove: a {n}-byte message on {} exceeds client_backlog_bytes ({}): \
                     dropped; raise client_backlog_bytes (or image_scale)",
                    channel.topic(),
                    self.policy.client_backlog_bytes
                );
            }
            self.notice(client, dropped);
            client.wake.notify_one();
        }
        Ok(())
    }
}

type Ws = WebSocketStream<TcpStream>;

/// Why a client's writer stopped.
#[derive(Debug, thiserror::Error)]
enum WriteEnd {
    #[error(transparent)]
    Overflow(#[from] BacklogOverflow),
    #[error(transparent)]
    WebSocket(#[from] tungstenite::Error),
}

async fn write_loop(hub: &Hub, client: &Client, mut tx: SplitSink<Ws, Message>) -> Result<(), WriteEnd> {
    loop {
        client.wake.notified().await;
        loop {
            if let Some(e) = *lock(&client.overflow) {
                return Err(e.into());
            }
            let next = lock(&client.outbox).pop();
            let Some(message) = next else { break };
            tx.feed(message).await?;
        }
        if hub.closing.load(Ordering::Acquire) {
            let close = tungstenite::protocol::CloseFrame {
                code: tungstenite::protocol::frame::coding::CloseCode::Away,
                reason: "tspose is stopping".into(),
            };
            tx.send(Message::Close(Some(close))).await?;
            // The reader ends the connection on the client's answer (or the server's timeout).
            return std::future::pending().await;
        }
        tx.flush().await?;
    }
}

async fn read_loop(hub: &Hub, client: &Client, mut rx: SplitStream<Ws>) {
    while let Some(message) = rx.next().await {
        match message {
            Ok(Message::Text(text)) => hub.on_client_message(client, text.as_str()),
            Ok(Message::Close(_)) => break,
            // Binary (client publishing) is not offered; pings are answered by tungstenite.
            Ok(_) => {}
            Err(e) => {
                tracing::debug!("foxglove: client {}: {e}", client.addr);
                break;
            }
        }
    }
}

async fn serve_connection(hub: Arc<Hub>, stream: TcpStream, addr: SocketAddr) {
    let mut slot = None;
    let callback = |req: &Request, mut res: Response| match hub.admit(req) {
        Ok((s, protocol)) => {
            res.headers_mut()
                .insert("sec-websocket-protocol", HeaderValue::from_static(protocol));
            slot = Some(s);
            Ok(res)
        }
        Err(refusal) => Err(hub.refusal_response(&refusal, addr)),
    };
    let config = WebSocketConfig::default()
        .max_message_size(Some(CLIENT_MESSAGE_MAX_BYTES))
        .max_frame_size(Some(CLIENT_MESSAGE_MAX_BYTES));
    let handshake = tokio_tungstenite::accept_hdr_async_with_config(stream, callback, Some(config));
    let ws = match tokio::time::timeout(HANDSHAKE_TIMEOUT, handshake).await {
        Ok(Ok(ws)) => ws,
        Ok(Err(e)) => {
            tracing::debug!("foxglove: handshake with {addr}: {e}");
            return;
        }
        Err(_) => {
            tracing::debug!("foxglove: handshake with {addr} timed out");
            return;
        }
    };
    let Some(_slot) = slot else { return };
    let client = hub.connect(addr);
    let (tx, rx) = ws.split();
    tokio::select! {
        () = read_loop(&hub, &client, rx) => {}
        r = write_loop(&hub, &client, tx) => {
            if let Err(e) = r {
                tracing::warn!("foxglove: client {addr} disconnected: {e}");
            }
        }
    }
    hub.disconnect(&client);
}

async fn accept_loop(hub: Arc<Hub>, listener: TcpListener) {
    let mut connections = JoinSet::new();
    let accept_failed = Throttle::default();
    loop {
        tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, addr)) => {
                    connections.spawn(serve_connection(hub.clone(), stream, addr));
                }
                // Out of descriptors, say: wait for some to free up.
                Err(e) => {
                    if accept_failed.ready() {
                        tracing::warn!("foxglove: accept: {e}");
                    }
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            },
            Some(_) = connections.join_next(), if !connections.is_empty() => {}
            () = hub.shutdown.notified() => break,
        }
    }
    while connections.join_next().await.is_some() {}
}

/// The running server; stops (connections closed) when dropped.
pub struct Server {
    hub: Arc<Hub>,
    runtime: tokio::runtime::Handle,
    context: Arc<Context>,
    accept: JoinHandle<()>,
    local_addr: SocketAddr,
}

impl Server {
    /// Binds `address:port` (port 0: any free one) and serves `context`'s channels on `runtime`.
    pub fn start(
        context: &Arc<Context>,
        runtime: &tokio::runtime::Handle,
        address: &str,
        port: u16,
        policy: Policy,
    ) -> std::io::Result<Self> {
        let listener = runtime.block_on(TcpListener::bind((address, port)))?;
        let local_addr = listener.local_addr()?;
        let session_id = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis())
            .to_string();
        let hub = Arc::new(Hub {
            sink_id: SinkId::next(),
            context: Arc::downgrade(context),
            policy,
            session_id,
            channels: RwLock::new(BTreeMap::new()),
            clients: RwLock::new(Vec::new()),
            subscribing: Mutex::new(()),
            slots: AtomicUsize::new(0),
            dropped_messages: AtomicU64::new(0),
            refused_origin: Throttle::default(),
            refused_full: Throttle::default(),
            oversized: Throttle::default(),
            closing: AtomicBool::new(false),
            shutdown: Notify::new(),
        });
        context.add_sink(hub.clone());
        let accept = runtime.spawn(accept_loop(hub.clone(), listener));
        Ok(Self {
            hub,
            runtime: runtime.clone(),
            context: context.clone(),
            accept,
            local_addr,
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    pub fn hub(&self) -> &Hub {
        &self.hub
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        // Each client gets a close frame (a client sees the server stop, not a reset); the
        // accept loop ends when their connections have, or is aborted, with them, after
        // CLOSE_TIMEOUT.
        self.hub.closing.store(true, Ordering::Release);
        for client in read(&self.hub.clients).iter() {
            client.wake.notify_one();
        }
        self.hub.shutdown.notify_one();
        if tokio::runtime::Handle::try_current().is_err() {
            let accept = &mut self.accept;
            let _ = self
                .runtime
                .block_on(async { tokio::time::timeout(CLOSE_TIMEOUT, accept).await });
        }
        self.accept.abort();
        self.context.remove_sink(self.hub.sink_id);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn data(n: usize, tag: u8) -> Message {
        Message::binary(vec![tag; n])
    }

    #[test]
    fn origins_checked_against_the_allow_list() {
        let allowed = vec!["https://app.foxglove.dev".to_string(), "file://".to_string()];
        assert!(origin_allowed(&[], &allowed));
        assert!(origin_allowed(&[b"https://app.foxglove.dev"], &allowed));
        assert!(origin_allowed(&[b"HTTPS://APP.FOXGLOVE.DEV"], &allowed));
        assert!(origin_allowed(&[b"file://"], &allowed));
        assert!(!origin_allowed(&[b"http://evil.example.com"], &allowed));
        assert!(!origin_allowed(
            &[b"https://app.foxglove.dev.evil.example.com"],
            &allowed
        ));
        assert!(!origin_allowed(&[b"null"], &allowed));
        assert!(!origin_allowed(&[b"\xff"], &allowed));
        assert!(!origin_allowed(
            &[b"https://app.foxglove.dev", b"http://evil.example.com"],
            &allowed
        ));
        assert!(!origin_allowed(&[b"https://app.foxglove.dev"], &[]));
        for good in [
            "https://app.foxglove.dev",
            "http://localhost:8080",
            "file://",
            "null",
        ] {
            check_origin(good).unwrap();
        }
        for bad in [
            "",
            "app.foxglove.dev",
            "https://app.foxglove.dev/",
            "*",
            "://x",
            "https://a b",
        ] {
            assert!(check_origin(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn client_backlog_is_bounded_in_bytes() {
        let mut outbox = Outbox::new(1000);
        assert_eq!(outbox.push_control(Message::text("i".repeat(100))), Ok(0));
        for tag in 0..9 {
            assert_eq!(outbox.push_data(data(100, tag)), 0);
        }
        assert_eq!(outbox.queued_bytes(), 1000);
        // Full: the oldest data makes room, never the control message.
        assert_eq!(outbox.push_data(data(250, 9)), 3);
        assert_eq!(outbox.queued_bytes(), 950);
        // A message that cannot fit beside the control messages is dropped itself.
        assert_eq!(outbox.push_data(data(901, 10)), 1);
        assert_eq!(outbox.queued_bytes(), 950);
        assert!(matches!(outbox.pop(), Some(Message::Text(_))));
        let tags: Vec<u8> = std::iter::from_fn(|| outbox.pop())
            .map(|m| m.into_data()[0])
            .collect();
        assert_eq!(tags, [3, 4, 5, 6, 7, 8, 9]);
        assert_eq!((outbox.queued_bytes(), outbox.is_empty()), (0, true));
        // Control messages beyond the budget: an overflow, whatever data there is to drop.
        assert_eq!(outbox.push_data(data(600, 0)), 0);
        assert_eq!(outbox.push_control(Message::text("c".repeat(500))), Ok(1));
        assert_eq!(
            outbox.push_control(Message::text("c".repeat(501))),
            Err(BacklogOverflow {
                control_bytes: 1001,
                budget_bytes: 1000
            })
        );
        assert_eq!(outbox.queued_bytes(), 500);
    }

    #[derive(Debug, Clone)]
    enum Op {
        Data(usize),
        Control(usize),
        Pop,
    }

    #[test]
    fn outbox_never_exceeds_its_budget() {
        let ops = prop::collection::vec(
            prop_oneof![
                6 => (0usize..400).prop_map(Op::Data),
                1 => (0usize..300).prop_map(Op::Control),
                3 => Just(Op::Pop),
            ],
            0..200,
        );
        let mut runner = tspose_testkit::seeded_runner(2000, 34);
        runner
            .run(&(100usize..2000, ops), |(budget, ops)| {
                let mut outbox = Outbox::new(budget);
                let (mut control_in, mut control_out) = (0usize, 0usize);
                for op in ops {
                    match op {
                        Op::Data(n) => {
                            let before = outbox.len();
                            let dropped = outbox.push_data(data(n, 0));
                            prop_assert!(dropped <= before + 1);
                        }
                        Op::Control(n) => {
                            if outbox.push_control(Message::text("c".repeat(n))).is_ok() {
                                control_in += 1;
                            }
                        }
                        Op::Pop => {
                            if let Some(Message::Text(_)) = outbox.pop() {
                                control_out += 1;
                            }
                        }
                    }
                    prop_assert!(outbox.queued_bytes() <= budget);
                }
                // Every control message queued comes out: none is ever dropped.
                while let Some(m) = outbox.pop() {
                    if let Message::Text(_) = m {
                        control_out += 1;
                    }
                }
                prop_assert_eq!(control_in, control_out);
                Ok(())
            })
            .unwrap();
    }
}
