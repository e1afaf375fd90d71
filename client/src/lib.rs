//! The library controllers link to get actions from an `srpo-server`.
//!
//! ```no_run
//! use srpo_client::{ClientOptions, PolicyClient};
//! let mut client = PolicyClient::connect("srpo/policy", &ClientOptions::default())?;
//! let obs = vec![0.0f32; client.obs_dim()];
//! let action = client.act(&obs)?;
//! println!("{:?} from model version {}", action.values, action.model_version);
//! # Ok::<(), srpo_client::ClientError>(())
//! ```
//!
//! Every answer carries the version of the model that computed it. A request that gets no
//! answer in time is a [`ClientError::Timeout`]; when the server is gone the client says so
//! ([`ClientError::ServerGone`]) and reconnects by itself on a later call once a server is back.
//! It depends only on the wire types and iceoryx2: no model or training code.
#![forbid(unsafe_code)]
#![deny(missing_docs)]

use std::path::PathBuf;
use std::time::{Duration, Instant};

use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::EventOpenError;
use iceoryx2::service::builder::request_response::RequestResponseOpenError;
use srpo_wire::{
    BatchHeader, BatchResponseHeader, ControlRequest, Doorbell, DoorbellNames, FLAG_DOORBELL,
    MAX_ACT, PROTOCOL_VERSION, PolicyResponse, RequestHeader, Ringer, ServiceNames, StatusRequest,
    attr, iceoryx_config,
};
pub use srpo_wire::{
    ControlOp, ControlResponse, ControlStatus, ServerStatus, Status, VersionState, WaitMode,
};
pub use srpo_wire::{MAX_BATCH, ObservationHeader};

pub mod stream;
pub use stream::{ActionSubscriber, ObservationPublisher, StreamAction};

/// Why a call failed. Controllers branch on these.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum ClientError {
    /// No answer within the timeout.
    #[error("no answer within {0:?}")]
    Timeout(Duration),
    /// No server is serving the service (never started, stopped or died); the client
    /// reconnects on a later call once one is back.
    #[error("no server on service {0:?}")]
    ServerGone(String),
    /// The observation or the service does not have the dims expected.
    #[error("dimension mismatch: {what} is {found}, expected {expected}")]
    DimMismatch {
        /// What was compared.
        what: &'static str,
        /// What the server (or caller) expects.
        expected: usize,
        /// What was found.
        found: usize,
    },
    /// The server answered with an error status.
    #[error("request rejected by the server: {}", .0.name())]
    Rejected(Status),
    /// The service speaks another protocol version.
    #[error("protocol mismatch: the server speaks {found:?}, this client {PROTOCOL_VERSION}")]
    Protocol {
        /// The server's protocol attribute.
        found: String,
    },
    /// The server refused an operator command.
    #[error("control: {0}")]
    Control(String),
    /// An iceoryx2 operation failed.
    #[error("iceoryx2: {0}")]
    Ipc(String),
}

fn ipc<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> ClientError {
    move |e| ClientError::Ipc(format!("{what}: {e:?}"))
}

/// How the client connects and waits.
#[derive(Debug, Clone)]
pub struct ClientOptions {
    /// Longest wait for one answer.
    pub timeout: Duration,
    /// How long `connect` waits for a server to appear.
    pub connect_timeout: Duration,
    /// Spin (lowest latency) or block (no CPU while waiting) for answers.
    pub wait: WaitMode,
    /// Block mode: sleep on this client's own doorbell, which the server rings for this
    /// client's answers only (see `srpo_wire::doorbell`). `false`: sleep on iceoryx2's
    /// `NAME/wake-clients` event as the Python client does, where every blocked client wakes on
    /// every answer; kept to compare the two.
    pub doorbell: bool,
    /// In block mode, while this client sends back to back (its previous request less than
    /// four windows ago), poll this long for the answer before sleeping: the server usually
    /// answers within microseconds, and a sleep costs a wake-up. A fixed-rate loop with larger
    /// gaps sleeps at once (polling there delays the server woken on this CPU). Zero: never.
    pub block_spin: Duration,
    /// The (observation, action) widths this controller is written for: `connect` fails with
    /// [`ClientError::DimMismatch`] if the service's differ. `None` accepts the service's.
    pub expect_dims: Option<(usize, usize)>,
    /// iceoryx2 domain; must match the server's.
    pub domain: Option<String>,
    /// iceoryx2 root directory; must match the server's.
    pub iox_root: Option<PathBuf>,
}

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions {
            timeout: Duration::from_secs(1),
            connect_timeout: Duration::from_secs(5),
            wait: WaitMode::Block,
            doorbell: true,
            block_spin: Duration::from_micros(20),
            expect_dims: None,
            domain: None,
            iox_root: None,
        }
    }
}

/// One answer: the action and which model computed it.
#[derive(Debug, Clone, PartialEq)]
pub struct Action {
    /// The action values.
    pub values: Vec<f32>,
    /// `model_version` of the model that computed them.
    pub model_version: u64,
    /// The request's sequence number.
    pub seq: u64,
    /// Server-side compute time.
    pub server_ns: u64,
}

/// What [`PolicyClient::act_into`] returns besides the action values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Answer {
    /// `model_version` of the model that computed the action.
    pub model_version: u64,
    /// The request's sequence number.
    pub seq: u64,
    /// Server-side compute time.
    pub server_ns: u64,
}

type PolicyPort = Client<ipc::Service, [f32], RequestHeader, PolicyResponse, ()>;
/// A client port of a side service (status, control): fixed request and response types.
type SidePort<Req, Resp> = Client<ipc::Service, Req, (), Resp, ()>;
type StatusPort = SidePort<StatusRequest, ServerStatus>;
type ControlPort = SidePort<ControlRequest, ControlResponse>;
type BatchPort = Client<ipc::Service, [f32], BatchHeader, [f32], BatchResponseHeader>;
/// The port of one request kind, opened on first use: `(connection, node, names, obs_dim)`.
type PortOpener<H, P, RH> =
    for<'a> fn(
        &'a mut Connection,
        &Node<ipc::Service>,
        &ServiceNames,
        usize,
    ) -> Result<&'a Client<ipc::Service, [f32], H, P, RH>, ClientError>;

/// What an answer of any kind says about itself.
struct Reply {
    seq: u64,
    status: Status,
    model_version: u64,
    compute_ns: u64,
}

fn policy_port<'a>(
    c: &'a mut Connection,
    _: &Node<ipc::Service>,
    _: &ServiceNames,
    _: usize,
) -> Result<&'a PolicyPort, ClientError> {
    Ok(&c.port)
}

/// The batch service's port, opened the first time a batch is sent.
fn batch_port<'a>(
    c: &'a mut Connection,
    node: &Node<ipc::Service>,
    names: &ServiceNames,
    obs_dim: usize,
) -> Result<&'a BatchPort, ClientError> {
    if c.batch.is_none() {
        let name: ServiceName = names
            .batch
            .as_str()
            .try_into()
            .map_err(ipc("service name"))?;
        let port = node
            .service_builder(&name)
            .request_response::<[f32], [f32]>()
            .request_user_header::<BatchHeader>()
            .response_user_header::<BatchResponseHeader>()
            .open()
            .map_err(ipc("opening the batch service"))?
            .client_builder()
            .initial_max_slice_len(MAX_BATCH * obs_dim)
            .create()
            .map_err(ipc("creating the batch port"))?;
        // the server rings the doorbell named by the requesting port: this one's is its own
        if matches!(c.sleep, Sleep::Doorbell(_)) {
            let doorbells = DoorbellNames::new(node.config(), &names.policy);
            c.batch_bell = Some(bind_doorbell(&doorbells, port.id().value())?);
        }
        c.batch = Some(port);
    }
    c.batch
        .as_ref()
        .ok_or_else(|| ClientError::Ipc("no batch port".into()))
}

/// Binds the doorbell the server rings for answers to the client port `port_id`.
fn bind_doorbell(doorbells: &DoorbellNames, port_id: u128) -> Result<Doorbell, ClientError> {
    doorbells
        .client(port_id)
        .and_then(|addr| Doorbell::bind(&addr))
        .map_err(ipc("binding the doorbell"))
}

/// Copies as many leading values of an answer as `out` holds (a longer answer than asked for
/// is cut, never a panic).
fn copy_prefix(values: &[f32], out: &mut [f32]) {
    let n = values.len().min(out.len());
    out[..n].copy_from_slice(&values[..n]);
}
type PolicyService = iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    [f32],
    RequestHeader,
    PolicyResponse,
    (),
>;

struct Connection {
    service: PolicyService,
    port: PolicyPort,
    status: Option<StatusPort>,
    control: Option<ControlPort>,
    batch: Option<BatchPort>,
    /// The batch port's doorbell (block mode with doorbells, once the port is open).
    batch_bell: Option<Doorbell>,
    wake_server_service: iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
    wake_server: Notifier<ipc::Service>,
    /// Rings the server's doorbell.
    ringer: Ringer,
    server_doorbell: std::os::unix::net::SocketAddr,
    sleep: Sleep,
}

/// What a blocking client sleeps on (spin mode: nothing).
enum Sleep {
    Spin,
    Doorbell(Doorbell),
    Event(Box<Listener<ipc::Service>>),
}

impl Connection {
    /// Polls `receive` until it yields, as the wait mode says (spin; or poll `block_spin`,
    /// then sleep on the doorbell, the batch port's for a batch, or the wake-clients listener);
    /// `None` after `timeout`.
    fn await_answer<R>(
        &self,
        batch: bool,
        timeout: Duration,
        block_spin: Duration,
        mut receive: impl FnMut() -> Result<Option<R>, ClientError>,
    ) -> Result<Option<R>, ClientError> {
        let start = Instant::now();
        let mut spins: u32 = 0;
        loop {
            if let Some(r) = receive()? {
                return Ok(Some(r));
            }
            let left = || timeout.saturating_sub(start.elapsed());
            match &self.sleep {
                Sleep::Doorbell(_) | Sleep::Event(_) if start.elapsed() < block_spin => {
                    core::hint::spin_loop()
                }
                _ if !matches!(self.sleep, Sleep::Spin) && left().is_zero() => return Ok(None),
                // a ring may be stale (an answer this client already polled): look again
                Sleep::Doorbell(bell) => {
                    let bell = match &self.batch_bell {
                        Some(b) if batch => b,
                        _ => bell,
                    };
                    bell.wait(left().min(Duration::from_millis(50)))
                        .map_err(ipc("waiting on the doorbell"))?;
                }
                // a wake-up may be for another client's answer: loop and look again
                Sleep::Event(listener) => {
                    listener
                        .timed_wait(|_| {}, left().min(Duration::from_millis(50)))
                        .map_err(ipc("waiting"))?;
                }
                Sleep::Spin => {
                    spins = spins.wrapping_add(1);
                    if spins.is_multiple_of(1024) && start.elapsed() >= timeout {
                        return Ok(None);
                    }
                    core::hint::spin_loop();
                }
            }
        }
    }

    /// Wakes the server if it blocks (a spinning server has no listener and needs no
    /// syscall): its doorbell, or iceoryx2's event when the doorbell is not there (a server
    /// that has not bound it yet, or one that predates doorbells).
    fn wake_server(&self) -> Result<(), ClientError> {
        if self
            .wake_server_service
            .dynamic_config()
            .number_of_listeners()
            > 0
            && self.ringer.ring(&self.server_doorbell).is_err()
        {
            self.wake_server
                .notify()
                .map_err(ipc("waking the server"))?;
        }
        Ok(())
    }

    /// The request flags that say how this client waits.
    fn flags(&self) -> u32 {
        match self.sleep {
            Sleep::Doorbell(_) => FLAG_DOORBELL,
            Sleep::Spin | Sleep::Event(_) => 0,
        }
    }
}

/// A connection to one `srpo-server`. Not thread-safe (iceoryx2 ports are `!Send`): one client
/// per controller thread.
pub struct PolicyClient {
    node: Node<ipc::Service>,
    names: ServiceNames,
    opts: ClientOptions,
    conn: Option<Connection>,
    obs_dim: usize,
    act_dim: usize,
    seq: u64,
    last_request: Option<Instant>,
}

impl std::fmt::Debug for PolicyClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PolicyClient")
            .field("service", &self.names.policy)
            .field("obs_dim", &self.obs_dim)
            .field("act_dim", &self.act_dim)
            .field("connected", &self.conn.is_some())
            .finish()
    }
}

impl PolicyClient {
    /// Connects to the server of `service`, waiting up to `opts.connect_timeout` for it.
    pub fn connect(service: &str, opts: &ClientOptions) -> Result<Self, ClientError> {
        let iox = iceoryx_config(opts.domain.as_deref(), opts.iox_root.as_deref())
            .map_err(ClientError::Ipc)?;
        let node = NodeBuilder::new()
            .config(&iox)
            .create::<ipc::Service>()
            .map_err(ipc("creating the node"))?;
        let mut client = PolicyClient {
            node,
            names: ServiceNames::new(service),
            opts: opts.clone(),
            conn: None,
            obs_dim: 0,
            act_dim: 0,
            seq: 0,
            last_request: None,
        };
        let deadline = Instant::now() + opts.connect_timeout;
        loop {
            match client.open() {
                Ok(()) => return Ok(client),
                Err(ClientError::ServerGone(_)) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(10));
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// Observation width the server takes.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    /// Action width the server returns.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    fn open(&mut self) -> Result<(), ClientError> {
        let gone = || ClientError::ServerGone(self.names.policy.clone());
        let name: ServiceName = self
            .names
            .policy
            .as_str()
            .try_into()
            .map_err(ipc("service name"))?;
        let service = self
            .node
            .service_builder(&name)
            .request_response::<[f32], PolicyResponse>()
            .request_user_header::<RequestHeader>()
            .open()
            .map_err(|e| match e {
                // no server now: never started, gone, or a replacement half way through
                // creating the service while the old one's is being removed
                RequestResponseOpenError::DoesNotExist
                | RequestResponseOpenError::IsMarkedForDestruction
                | RequestResponseOpenError::HangsInCreation => gone(),
                other => ClientError::Ipc(format!("opening {:?}: {other:?}", self.names.policy)),
            })?;
        let read = |key: &str| -> Option<String> {
            let k = key.try_into().ok()?;
            service.attributes().key_value(&k, 0).map(|v| v.to_string())
        };
        let protocol = read(attr::PROTOCOL).unwrap_or_default();
        if protocol != PROTOCOL_VERSION.to_string() {
            return Err(ClientError::Protocol { found: protocol });
        }
        let dim = |key: &'static str| -> Result<usize, ClientError> {
            read(key)
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| ClientError::Ipc(format!("service attribute {key} missing")))
        };
        let (obs_dim, act_dim) = (dim(attr::OBS_DIM)?, dim(attr::ACT_DIM)?);
        if let Some((want_obs, want_act)) = self.opts.expect_dims {
            if want_obs != obs_dim {
                return Err(ClientError::DimMismatch {
                    what: "the service's obs_dim",
                    expected: want_obs,
                    found: obs_dim,
                });
            }
            if want_act != act_dim {
                return Err(ClientError::DimMismatch {
                    what: "the service's act_dim",
                    expected: want_act,
                    found: act_dim,
                });
            }
        }
        if act_dim > MAX_ACT {
            return Err(ClientError::DimMismatch {
                what: "act_dim",
                expected: MAX_ACT,
                found: act_dim,
            });
        }
        if self.conn.is_none()
            && self.obs_dim != 0
            && (obs_dim, act_dim) != (self.obs_dim, self.act_dim)
        {
            return Err(ClientError::DimMismatch {
                what: "obs_dim of the restarted server",
                expected: self.obs_dim,
                found: obs_dim,
            });
        }
        if service.dynamic_config().number_of_servers() == 0 {
            return Err(gone());
        }
        let port = service
            .client_builder()
            .initial_max_slice_len(obs_dim.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ipc("creating the client port"))?;
        let event = |n: &str| -> Result<_, ClientError> {
            let name: ServiceName = n.try_into().map_err(ipc("event name"))?;
            self.node
                .service_builder(&name)
                .event()
                .open()
                .map_err(|e| match e {
                    // a server still starting (or one that died) has not got it yet
                    EventOpenError::DoesNotExist | EventOpenError::HangsInCreation => gone(),
                    other => ClientError::Ipc(format!("opening event {n:?}: {other:?}")),
                })
        };
        // the server may block while this client spins, or the other way round: wake it
        // whenever it listens, and listen only when this client blocks
        let wake_server_service = event(&self.names.wake_server)?;
        let wake_server = wake_server_service
            .notifier_builder()
            .create()
            .map_err(ipc("creating the notifier"))?;
        let doorbells = DoorbellNames::new(self.node.config(), &self.names.policy);
        let sleep = match (self.opts.wait, self.opts.doorbell) {
            (WaitMode::Spin, _) => Sleep::Spin,
            (WaitMode::Block, true) => {
                Sleep::Doorbell(bind_doorbell(&doorbells, port.id().value())?)
            }
            (WaitMode::Block, false) => Sleep::Event(Box::new(
                event(&self.names.wake_clients)?
                    .listener_builder()
                    .create()
                    .map_err(ipc("creating the listener"))?,
            )),
        };
        let ringer = Ringer::new().map_err(ipc("creating the ringer"))?;
        let server_doorbell = doorbells.server().map_err(ipc("the server's doorbell"))?;
        self.obs_dim = obs_dim;
        self.act_dim = act_dim;
        self.conn = Some(Connection {
            service,
            port,
            status: None,
            control: None,
            batch: None,
            batch_bell: None,
            wake_server_service,
            wake_server,
            ringer,
            server_doorbell,
            sleep,
        });
        Ok(())
    }

    fn connection(&mut self) -> Result<&Connection, ClientError> {
        if self.conn.is_none() {
            self.open()?;
        }
        self.conn
            .as_ref()
            .ok_or_else(|| ClientError::ServerGone(self.names.policy.clone()))
    }

    /// Forgets the connection if no server serves it any more (after a dead-node cleanup),
    /// so the next call reconnects.
    fn check_server(&mut self) -> ClientError {
        self.remove_dead_servers();
        let alive = self
            .conn
            .as_ref()
            .is_some_and(|c| c.service.dynamic_config().number_of_servers() > 0);
        if alive {
            ClientError::Timeout(self.opts.timeout)
        } else {
            self.conn = None;
            ClientError::ServerGone(self.names.policy.clone())
        }
    }

    /// Cleans up the dead nodes that hold a server port of the policy service, and no other:
    /// a dead client is the server's to clean (`srpo_wire::iceoryx_config`), and a dead server
    /// no living server cleans. Nodes another process is cleaning are left to it.
    fn remove_dead_servers(&self) {
        let Some(conn) = &self.conn else { return };
        let mut servers = Vec::new();
        conn.service.dynamic_config().list_servers(|s| {
            servers.push(s.node_id);
            CallbackProgression::Continue
        });
        if servers.is_empty() {
            return;
        }
        let _ = Node::<ipc::Service>::list(self.node.config(), |state| {
            if let NodeState::Dead(node) = state
                && servers.contains(node.id())
            {
                let _ = node.try_remove_stale_resources();
            }
            CallbackProgression::Continue
        });
    }

    /// One action for `obs`.
    pub fn act(&mut self, obs: &[f32]) -> Result<Action, ClientError> {
        let mut values = vec![0.0; self.act_dim.max(1)];
        let answer = self.act_into(obs, &mut values)?;
        values.truncate(self.act_dim);
        Ok(Action {
            values,
            model_version: answer.model_version,
            seq: answer.seq,
            server_ns: answer.server_ns,
        })
    }

    /// One action for `obs`, written into `action` (`act_dim` values); no allocation.
    pub fn act_into(&mut self, obs: &[f32], action: &mut [f32]) -> Result<Answer, ClientError> {
        self.request(obs, PROTOCOL_VERSION, 0, true, action)
    }

    /// Like [`act_into`](Self::act_into), with an absolute deadline (ns since the Unix epoch)
    /// after which the server must not compute the action.
    pub fn act_with_deadline(
        &mut self,
        obs: &[f32],
        deadline_unix_ns: u64,
        action: &mut [f32],
    ) -> Result<Answer, ClientError> {
        self.request(obs, PROTOCOL_VERSION, deadline_unix_ns, true, action)
    }

    /// Sends a request exactly as given, without the client-side checks: for tests of the
    /// server's validation.
    #[doc(hidden)]
    pub fn act_unchecked(
        &mut self,
        obs: &[f32],
        protocol: u32,
        action: &mut [f32],
    ) -> Result<Answer, ClientError> {
        self.request(obs, protocol, 0, false, action)
    }

    fn request(
        &mut self,
        obs: &[f32],
        protocol: u32,
        deadline_unix_ns: u64,
        checked: bool,
        action: &mut [f32],
    ) -> Result<Answer, ClientError> {
        self.connection()?;
        if checked && obs.len() != self.obs_dim {
            return Err(ClientError::DimMismatch {
                what: "observation length",
                expected: self.obs_dim,
                found: obs.len(),
            });
        }
        if action.len() < self.act_dim {
            return Err(ClientError::DimMismatch {
                what: "action buffer",
                expected: self.act_dim,
                found: action.len(),
            });
        }
        let header = |seq, flags| RequestHeader {
            protocol,
            flags,
            seq,
            deadline_unix_ns,
        };
        self.round_trip(false, policy_port, obs, header, |pending, seq| {
            let Some(r) = pending.receive().map_err(ipc("receiving"))? else {
                return Ok(None);
            };
            let response = r.payload();
            let status = Status::from_u32(response.status);
            if response.seq == seq && status == Status::Ok {
                copy_prefix(response.action(), action);
            }
            Ok(Some(Reply {
                seq: response.seq,
                status,
                model_version: response.model_version,
                compute_ns: response.compute_ns,
            }))
        })
    }

    /// The actions of up to [`MAX_BATCH`] observations in one request, evaluated by the server
    /// as one batch: `obs` is row-major `[count, obs_dim]`, `actions` receives
    /// `[count, act_dim]`. For multi-robot controllers and rollout-based planners.
    pub fn act_batch(&mut self, obs: &[f32], actions: &mut [f32]) -> Result<Answer, ClientError> {
        self.connection()?;
        let (o, a) = (self.obs_dim, self.act_dim);
        let count = obs.len() / o.max(1);
        if count == 0 || count > MAX_BATCH || count * o != obs.len() {
            return Err(ClientError::DimMismatch {
                what: "batched observations (a multiple of obs_dim, at most MAX_BATCH rows)",
                expected: o,
                found: obs.len(),
            });
        }
        if actions.len() < count * a {
            return Err(ClientError::DimMismatch {
                what: "batched action buffer",
                expected: count * a,
                found: actions.len(),
            });
        }
        // the server rings a batch's doorbell whether or not the client sleeps on one
        let header = |seq, _flags| BatchHeader {
            protocol: PROTOCOL_VERSION,
            count: count as u32,
            seq,
            deadline_unix_ns: 0,
        };
        self.round_trip(true, batch_port, obs, header, |pending, seq| {
            let Some(r) = pending.receive().map_err(ipc("receiving"))? else {
                return Ok(None);
            };
            let h = *r.user_header();
            let status = Status::from_u32(h.status);
            if h.seq == seq && status == Status::Ok {
                copy_prefix(r.payload(), actions);
            }
            Ok(Some(Reply {
                seq: h.seq,
                status,
                model_version: h.model_version,
                compute_ns: h.compute_ns,
            }))
        })
    }

    /// The round trip every request kind (single, batch) goes through: the next sequence
    /// number, the block mode's polling window (only while requests come back to back), send,
    /// wake a blocking server, await the answer as the wait mode says. No answer is a timeout
    /// or a gone server, an answer to another request an error, a rejection its status.
    /// `receive` polls for the answer (iceoryx2 receives sized and slice payloads with
    /// different methods) and copies out its values when they are this request's and good;
    /// `batch` says which port (and so which doorbell) the request goes through.
    fn round_trip<H, P, RH>(
        &mut self,
        batch: bool,
        port: PortOpener<H, P, RH>,
        obs: &[f32],
        header: impl FnOnce(u64, u32) -> H,
        mut receive: impl FnMut(
            &PendingResponse<ipc::Service, [f32], H, P, RH>,
            u64,
        ) -> Result<Option<Reply>, ClientError>,
    ) -> Result<Answer, ClientError>
    where
        H: std::fmt::Debug + Default + ZeroCopySend,
        P: std::fmt::Debug + IceoryxSend + ?Sized,
        RH: std::fmt::Debug + ZeroCopySend,
    {
        self.seq += 1;
        let seq = self.seq;
        let now = Instant::now();
        let back_to_back = self
            .last_request
            .is_some_and(|t| now.duration_since(t) < self.opts.block_spin * 4);
        self.last_request = Some(now);
        let block_spin = if back_to_back {
            self.opts.block_spin
        } else {
            Duration::ZERO
        };
        let (timeout, obs_dim) = (self.opts.timeout, self.obs_dim);
        let names = &self.names;
        let conn = self
            .conn
            .as_mut()
            .ok_or_else(|| ClientError::ServerGone(names.policy.clone()))?;
        let mut req = port(conn, &self.node, names, obs_dim)?
            .loan_slice_uninit(obs.len())
            .map_err(ipc("loaning a request"))?;
        *req.user_header_mut() = header(seq, conn.flags());
        let pending = req
            .write_from_slice(obs)
            .send()
            .map_err(ipc("sending the request"))?;
        if pending.number_of_server_connections() == 0 {
            drop(pending);
            return Err(self.check_server());
        }
        conn.wake_server()?;
        let reply = conn.await_answer(batch, timeout, block_spin, || receive(&pending, seq))?;
        drop(pending);
        let Some(reply) = reply else {
            return Err(self.check_server());
        };
        if reply.seq != seq {
            return Err(ClientError::Ipc(format!(
                "answer for request {} arrived for request {seq}",
                reply.seq
            )));
        }
        if reply.status != Status::Ok {
            return Err(ClientError::Rejected(reply.status));
        }
        Ok(Answer {
            model_version: reply.model_version,
            seq,
            server_ns: reply.compute_ns,
        })
    }

    /// The server's status: model version, dims, uptime, counters, service-time percentiles.
    pub fn status(&mut self) -> Result<ServerStatus, ClientError> {
        let req = StatusRequest {
            protocol: PROTOCOL_VERSION,
            flags: 0,
        };
        let name = self.names.status.clone();
        self.call(&name, |c| &mut c.status, req)
    }

    /// Sends an operator command to the server's control service; the answer lists the known
    /// versions either way.
    pub fn control(&mut self, op: ControlOp, version: u64) -> Result<ControlResponse, ClientError> {
        let req = ControlRequest {
            protocol: PROTOCOL_VERSION,
            op: op as u32,
            version,
        };
        let name = self.names.control.clone();
        let resp = self.call(&name, |c| &mut c.control, req)?;
        match ControlStatus::from_u32(resp.status) {
            Some(ControlStatus::Ok) => Ok(resp),
            Some(ControlStatus::UnknownVersion) => Err(ClientError::Control(format!(
                "version {version} is not a valid model in the server's directory"
            ))),
            Some(ControlStatus::NothingToRollBack) => Err(ClientError::Control(
                "no earlier version to roll back to".into(),
            )),
            Some(ControlStatus::BadRequest) | None => Err(ClientError::Control(format!(
                "refused (status {})",
                resp.status
            ))),
        }
    }

    /// One request on a side service (status, control) with its own lazily opened port.
    fn call<Req, Resp>(
        &mut self,
        service: &str,
        slot: fn(&mut Connection) -> &mut Option<SidePort<Req, Resp>>,
        req: Req,
    ) -> Result<Resp, ClientError>
    where
        Req: ZeroCopySend + std::fmt::Debug + Copy + 'static,
        Resp: ZeroCopySend + std::fmt::Debug + Copy + 'static,
    {
        let timeout = self.opts.timeout;
        self.connection()?;
        let node = &self.node;
        let conn = self
            .conn
            .as_mut()
            .ok_or_else(|| ClientError::ServerGone(service.to_string()))?;
        if slot(conn).is_none() {
            let name: ServiceName = service.try_into().map_err(ipc("service name"))?;
            let port = node
                .service_builder(&name)
                .request_response::<Req, Resp>()
                .open()
                .map_err(ipc("opening a side service"))?
                .client_builder()
                .create()
                .map_err(ipc("creating a side-service port"))?;
            *slot(conn) = Some(port);
        }
        let port = slot(conn)
            .as_ref()
            .ok_or_else(|| ClientError::Ipc("no side-service port".into()))?;
        let pending = port.send_copy(req).map_err(ipc("sending"))?;
        conn.wake_server()?;
        let start = Instant::now();
        loop {
            if let Some(r) = pending.receive().map_err(ipc("receiving"))? {
                return Ok(*r.payload());
            }
            if start.elapsed() >= timeout {
                return Err(ClientError::Timeout(timeout));
            }
            std::thread::sleep(Duration::from_micros(200));
        }
    }
}
