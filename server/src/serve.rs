//! The request loop: iceoryx2 ports, validation, the forward pass, spin and block waiting.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::request_response::Builder as RequestResponseBuilder;
use iceoryx2::waitset::WaitSetRunResult;
use srpo_wire::{
    BatchHeader, BatchResponseHeader, ControlOp, ControlRequest, ControlResponse, ControlStatus,
    Doorbell, DoorbellNames, FLAG_DOORBELL, MAX_ACT, MAX_BATCH, MAX_LISTED_VERSIONS, MAX_OBS,
    PROTOCOL_VERSION, PolicyResponse, RequestHeader, RingError, Ringer, ServerStatus, ServiceNames,
    Status, StatusRequest, VersionEntry, WaitMode, iceoryx_config, policy_attributes,
};

use crate::answer::{Request, answer, received};
use crate::registry::Registry;
use crate::stats::{Counters, RequestKind, Stats};
use crate::{Config, ServeError};

type PolicyServer = Server<ipc::Service, [f32], RequestHeader, PolicyResponse, ()>;
type StatusServer = Server<ipc::Service, StatusRequest, (), ServerStatus, ()>;
type ControlServer = Server<ipc::Service, ControlRequest, (), ControlResponse, ()>;
type BatchServer = Server<ipc::Service, [f32], BatchHeader, [f32], BatchResponseHeader>;
type PolicyService = iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    [f32],
    RequestHeader,
    PolicyResponse,
    (),
>;

fn ipc<E: std::fmt::Debug>(what: &str) -> impl FnOnce(E) -> ServeError + '_ {
    move |e| ServeError::Ipc(format!("{what}: {e:?}"))
}

/// How often the spin loop looks at the clock for housekeeping.
const SPIN_CHECK_EVERY: u32 = 1024;
/// Housekeeping period: status requests, stop flag, signals.
const TICK: Duration = Duration::from_millis(10);
/// Longest housekeeping period of a blocked server (status and control requests ring it).
const IDLE_TICK: Duration = Duration::from_millis(100);
/// Requests closer than this many polling windows count as back to back (block mode).
const BACK_TO_BACK_FACTOR: u32 = 4;

/// A computed answer: its status, how many values of `State::actions` it is, the version that
/// computed it, when its request arrived.
struct Computed {
    seq: u64,
    status: Status,
    len: usize,
    version: u64,
    t0: Instant,
}

struct State {
    registry: Arc<Registry>,
    /// Version of the last answer, to notice the first answer of a new model.
    answered_version: u64,
    control_server: ControlServer,
    stats: Stats,
    obs_dim: usize,
    act_dim: usize,
    wait: WaitMode,
    policy_service: Arc<PolicyService>,
    server: PolicyServer,
    batch_server: BatchServer,
    /// The answer's values, for every request kind: `MAX_BATCH × act_dim`.
    actions: Vec<f32>,
    stream: Option<crate::stream::Stream>,
    status_server: StatusServer,
    wake_clients: Notifier<ipc::Service>,
    wake_clients_service: Arc<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>>,
    doorbells: DoorbellNames,
    ringer: Ringer,
    /// Time between the last two requests.
    request_gap: Duration,
    last_request: Instant,
    /// How often dead clients are cleaned up; the client count is refreshed as often.
    cleanup_interval: Duration,
    stats_interval: Option<Duration>,
}

/// Who to wake once an answer is sent.
#[derive(Clone, Copy)]
enum Wake {
    /// The client's doorbell ([`FLAG_DOORBELL`]).
    Doorbell(u128),
    /// The client's doorbell if it has one, else the broadcast event (batched requests carry
    /// no flags).
    DoorbellOrBroadcast(u128),
    /// Every listener of `NAME/wake-clients` (clients that predate doorbells, Python).
    Broadcast,
}

/// A request kind's server port: how its request reads and how its answer goes out. The one
/// serve step, [`State::step`], runs every kind through the same checks, actor and counters.
trait Endpoint {
    type Active;
    const KIND: RequestKind;
    const WHAT: &'static str;
    fn next_request(&self) -> Result<Option<Self::Active>, String>;
    /// The request's fields, its observations and whom its answer wakes.
    fn request(a: &Self::Active) -> (Request, &[f32], Wake);
    /// Sends the answer (`values`: the actions, empty unless `c.status` is Ok); a failure
    /// means the client died mid-request, so it is only logged.
    fn respond(a: Self::Active, c: &Computed, values: &[f32], act_dim: usize);
}

impl Endpoint for PolicyServer {
    type Active = iceoryx2::active_request::ActiveRequest<
        ipc::Service,
        [f32],
        RequestHeader,
        PolicyResponse,
        (),
    >;
    const KIND: RequestKind = RequestKind::Single;
    const WHAT: &'static str = "a request";
    fn next_request(&self) -> Result<Option<Self::Active>, String> {
        self.receive().map_err(|e| format!("{e:?}"))
    }
    fn request(a: &Self::Active) -> (Request, &[f32], Wake) {
        let h = a.user_header();
        let wake = if h.flags & FLAG_DOORBELL != 0 {
            Wake::Doorbell(a.origin().value())
        } else {
            Wake::Broadcast
        };
        let r = Request {
            protocol: h.protocol,
            count: 1,
            deadline_unix_ns: h.deadline_unix_ns,
            seq: h.seq,
        };
        (r, a.payload(), wake)
    }
    fn respond(a: Self::Active, c: &Computed, values: &[f32], _: usize) {
        let mut response = PolicyResponse {
            seq: c.seq,
            model_version: c.version,
            status: c.status as u32,
            act_len: values.len() as u32,
            ..PolicyResponse::default()
        };
        response.action[..values.len()].copy_from_slice(values);
        response.compute_ns = c.t0.elapsed().as_nanos() as u64;
        match a.loan_uninit() {
            Ok(r) => {
                if let Err(e) = r.write_payload(response).send() {
                    tracing::debug!(error = ?e, seq = c.seq, "response not delivered");
                }
            }
            Err(e) => tracing::debug!(error = ?e, seq = c.seq, "no response slot"),
        }
    }
}

impl Endpoint for BatchServer {
    type Active = iceoryx2::active_request::ActiveRequest<
        ipc::Service,
        [f32],
        BatchHeader,
        [f32],
        BatchResponseHeader,
    >;
    const KIND: RequestKind = RequestKind::Batch;
    const WHAT: &'static str = "a batched request";
    fn next_request(&self) -> Result<Option<Self::Active>, String> {
        self.receive().map_err(|e| format!("{e:?}"))
    }
    fn request(a: &Self::Active) -> (Request, &[f32], Wake) {
        let h = a.user_header();
        let r = Request {
            protocol: h.protocol,
            count: h.count as usize,
            deadline_unix_ns: h.deadline_unix_ns,
            seq: h.seq,
        };
        (
            r,
            a.payload(),
            Wake::DoorbellOrBroadcast(a.origin().value()),
        )
    }
    fn respond(a: Self::Active, c: &Computed, values: &[f32], act_dim: usize) {
        match a.loan_slice_uninit(values.len()) {
            Ok(r) => {
                let mut r = r.write_from_slice(values);
                *r.user_header_mut() = BatchResponseHeader {
                    seq: c.seq,
                    model_version: c.version,
                    compute_ns: c.t0.elapsed().as_nanos() as u64,
                    status: c.status as u32,
                    count: (values.len() / act_dim.max(1)) as u32,
                };
                if let Err(e) = r.send() {
                    tracing::debug!(error = ?e, seq = c.seq, "batched response not delivered");
                }
            }
            Err(e) => tracing::debug!(error = ?e, seq = c.seq, "no batched response slot"),
        }
    }
}

impl State {
    /// The serve step of every request kind: answers one request waiting on `port` if there
    /// is one, wakes its client, and returns whether it did.
    fn step<E: Endpoint>(&mut self, port: fn(&State) -> &E) -> bool {
        let Some(active) = received(port(self).next_request(), E::WHAT) else {
            return false;
        };
        let (request, obs, wake) = E::request(&active);
        let c = self.compute(&request, obs);
        E::respond(active, &c, &self.actions[..c.len], self.act_dim);
        self.stats.record(
            E::KIND,
            c.status,
            request.count,
            c.t0.elapsed().as_nanos() as u64,
        );
        self.wake(wake);
        true
    }

    /// Wakes the client of an answer just sent.
    fn wake(&self, wake: Wake) {
        let addr = |id| self.doorbells.client(id).ok();
        let rung = match wake {
            Wake::Doorbell(id) | Wake::DoorbellOrBroadcast(id) => {
                addr(id).map(|a| self.ringer.ring(&a))
            }
            Wake::Broadcast => None,
        };
        match (wake, rung) {
            (Wake::Doorbell(_), Some(Ok(()) | Err(RingError::NoDoorbell))) => {}
            (Wake::DoorbellOrBroadcast(_), Some(Ok(()))) => {}
            (Wake::Doorbell(_), _) => {
                tracing::debug!(result = ?rung, "ringing a client's doorbell failed");
            }
            _ => self.notify_clients(),
        }
    }

    /// What every request kind's step shares before it answers its own way: the arrival (for
    /// block mode's polling window), the checks and the actor into `self.actions`, a
    /// rejection logged, the first answer of a new version noted.
    fn compute(&mut self, request: &Request, obs: &[f32]) -> Computed {
        let t0 = Instant::now();
        self.arrived(t0);
        let served = self.registry.current();
        let (status, len) = answer(&served.actor, request, obs, &mut self.actions);
        if status != Status::Ok {
            tracing::debug!(
                seq = request.seq,
                status = status.name(),
                protocol = request.protocol,
                obs_len = obs.len(),
                "rejected request"
            );
        }
        if served.version != self.answered_version {
            if self.answered_version != 0 {
                self.registry.record_first_answer(&served);
            }
            self.answered_version = served.version;
        }
        Computed {
            seq: request.seq,
            status,
            len,
            version: served.version,
            t0,
        }
    }

    /// Notes a request's arrival: the gap to the previous one decides whether block mode
    /// keeps polling after an answer.
    fn arrived(&mut self, t: Instant) {
        self.request_gap = t.duration_since(self.last_request);
        self.last_request = t;
    }

    /// Drains the policy, batch and stream queues.
    fn serve_all(&mut self) -> usize {
        let mut n = 0;
        while self.step(|s| &s.server) {
            n += 1;
        }
        while self.step(|s| &s.batch_server) {
            n += 1;
        }
        if let Some(stream) = &mut self.stream {
            let samples = stream.serve_all(&self.registry, &mut self.stats);
            if samples > 0 {
                self.arrived(Instant::now());
                n += samples;
            }
        }
        n
    }

    fn notify_clients(&self) {
        if self
            .wake_clients_service
            .dynamic_config()
            .number_of_listeners()
            > 0
            && let Err(e) = self.wake_clients.notify()
        {
            tracing::debug!(error = ?e, "waking clients failed");
        }
    }

    fn serve_status(&mut self) {
        loop {
            let Some(active) = received(self.status_server.receive(), "a status request") else {
                return;
            };
            let status = ServerStatus {
                protocol: PROTOCOL_VERSION,
                wait_mode: self.wait as u32,
                model_version: self.registry.current().version,
                obs_dim: self.obs_dim as u32,
                act_dim: self.act_dim as u32,
                uptime_ns: self.stats.uptime().as_nanos() as u64,
                requests: self.stats.requests(),
                errors: self.stats.total_errors(),
                errors_bad_protocol: self.stats.errors(Status::BadProtocol),
                errors_wrong_obs_len: self.stats.errors(Status::WrongObsLen),
                errors_non_finite: self.stats.errors(Status::NonFinite),
                errors_deadline: self.stats.errors(Status::DeadlineExpired),
                clients: self.policy_service.dynamic_config().number_of_clients() as u64,
                p50_ns: self.stats.quantile_ns(0.5),
                p99_ns: self.stats.quantile_ns(0.99),
                p999_ns: self.stats.quantile_ns(0.999),
                swaps: self.registry.swaps(),
                rejected_files: self.registry.rejected(),
                last_swap_ns: self.registry.last_swap_ns(),
            };
            if let Err(e) = active.send_copy(status) {
                tracing::debug!(error = ?e, "status response not delivered");
            }
            self.notify_clients();
        }
    }

    /// Operator commands: list versions, pin, unpin, rollback.
    fn serve_control(&mut self) {
        loop {
            let Some(active) = received(self.control_server.receive(), "a control request") else {
                return;
            };
            let req = *active.payload();
            let status = match (req.protocol, ControlOp::from_u32(req.op)) {
                (PROTOCOL_VERSION, Some(ControlOp::List)) => ControlStatus::Ok,
                (PROTOCOL_VERSION, Some(ControlOp::Pin)) => match self.registry.pin(req.version) {
                    Ok(()) => ControlStatus::Ok,
                    Err(e) => {
                        tracing::warn!(error = %e, "pin refused");
                        ControlStatus::UnknownVersion
                    }
                },
                (PROTOCOL_VERSION, Some(ControlOp::Unpin)) => {
                    self.registry.unpin();
                    ControlStatus::Ok
                }
                (PROTOCOL_VERSION, Some(ControlOp::Rollback)) => match self.registry.rollback() {
                    Ok(v) => {
                        tracing::info!(model_version = v, "rolled back");
                        ControlStatus::Ok
                    }
                    Err(e) => {
                        tracing::warn!(error = %e, "rollback refused");
                        ControlStatus::NothingToRollBack
                    }
                },
                _ => ControlStatus::BadRequest,
            };
            let rows = self.registry.versions(MAX_LISTED_VERSIONS);
            let mut resp = ControlResponse {
                status: status as u32,
                count: rows.len() as u32,
                serving: self.registry.current().version,
                pinned: self.registry.pinned().unwrap_or(0),
                swaps: self.registry.swaps(),
                rejected_files: self.registry.rejected(),
                ..ControlResponse::default()
            };
            for (slot, row) in resp.versions.iter_mut().zip(&rows) {
                *slot = VersionEntry {
                    version: row.version,
                    state: row.state as u32,
                    flags: 0,
                };
            }
            if let Err(e) = active.send_copy(resp) {
                tracing::debug!(error = ?e, "control response not delivered");
            }
            self.notify_clients();
        }
    }

    /// Periodic work off the request path: status, stats, the client count (dead clients'
    /// slots are freed by [`crate::cleanup`]'s thread).
    fn housekeeping(&mut self) {
        self.serve_status();
        self.serve_control();
        if let Some(stream) = &mut self.stream {
            stream.replay_for_new_subscribers();
        }
        let clients = self.policy_service.dynamic_config().number_of_clients();
        self.stats.counters().set_clients(clients);
        if let Some(every) = self.stats_interval {
            let version = self.registry.current().version;
            self.stats
                .maybe_report(every, version, clients, &self.registry);
        }
    }
}

/// Serves until SIGINT/SIGTERM or until `stop` is set.
pub fn run_until(config: &Config, stop: Arc<AtomicBool>) -> Result<(), ServeError> {
    let access = crate::access::Access::new(&config.models, config.allow_foreign_files).map_err(
        |error| crate::registry::LoadError::Dir {
            path: config.models.clone(),
            error,
        },
    )?;
    let registry = Arc::new(Registry::open(&config.models, access, config.actor)?);
    let served = registry.current();
    let (obs_dim, act_dim) = (served.actor.obs_dim(), served.actor.act_dim());
    if act_dim > MAX_ACT || obs_dim > MAX_OBS {
        return Err(ServeError::Config(format!(
            "model {} has obs_dim {obs_dim} / act_dim {act_dim}; the wire protocol carries at most {MAX_OBS} / {MAX_ACT}",
            served.path.display()
        )));
    }
    tracing::info!(
        file = %served.path.display(),
        model_version = served.version,
        obs_dim,
        act_dim,
        policy = %served.actor.describe(),
        "loaded model"
    );
    let first_version = served.version;
    drop(served);
    let counters = Arc::new(Counters::new());
    // bound before any iceoryx2 port: a taken address stops the start, nothing half-open
    let metrics = config
        .metrics_addr
        .map(|addr| {
            let sources = crate::metrics::Sources {
                counters: counters.clone(),
                registry: registry.clone(),
                info: vec![
                    ("service", config.service.clone()),
                    ("policy", config.actor.kind.name().into()),
                    ("wait", config.wait.name().into()),
                    ("version", env!("CARGO_PKG_VERSION").into()),
                ],
            };
            crate::metrics::spawn(addr, sources, stop.clone())
        })
        .transpose()?;
    if let Some(m) = &metrics {
        tracing::info!(url = %format!("http://{}/metrics", m.addr), "metrics endpoint");
    }
    let iox = iceoryx_config(config.domain.as_deref(), config.iox_root.as_deref())
        .map_err(ServeError::Config)?;
    let node = NodeBuilder::new()
        .name(
            &srpo_wire::SERVER_NODE_NAME
                .try_into()
                .map_err(ipc("node name"))?,
        )
        .config(&iox)
        .create::<ipc::Service>()
        .map_err(ipc("creating the node"))?;
    // the services open before the first cleanup, so that it can put back the port tags a
    // cleaner killed mid-way took (docs/RELIABILITY.md); if dead nodes hold slots the services
    // need (a server killed again and again), those are removed first and the opening retried
    let ports = match Ports::open(&node, config, (obs_dim, act_dim), &counters) {
        Ok(ports) => ports,
        Err(e) => {
            tracing::info!(error = %e, "could not open the services; removing dead nodes and trying again");
            crate::cleanup::clean_before_opening(node.config());
            Ports::open(&node, config, (obs_dim, act_dim), &counters)?
        }
    };
    let services = crate::cleanup::Services::default();
    ports.watched.publish(&services);
    let cleaner = crate::cleanup::start(
        node.config().clone(),
        config.cleanup_interval,
        services,
        stop.clone(),
    );
    let watcher = config
        .reload_poll
        .map(|poll| crate::reload::spawn(registry.clone(), poll, stop.clone()));
    let mut state = State {
        registry,
        answered_version: first_version,
        control_server: ports.control_server,
        stats: Stats::new(counters),
        obs_dim,
        act_dim,
        wait: config.wait,
        policy_service: ports.policy_service,
        server: ports.server,
        batch_server: ports.batch_server,
        actions: vec![0.0; MAX_BATCH * act_dim],
        stream: ports.stream,
        status_server: ports.status_server,
        wake_clients: ports.wake_clients,
        wake_clients_service: ports.wake_clients_service,
        doorbells: DoorbellNames::new(&iox, &config.service),
        ringer: Ringer::new().map_err(|e| ServeError::Ipc(format!("creating the ringer: {e}")))?,
        request_gap: Duration::MAX,
        last_request: Instant::now(),
        cleanup_interval: config.cleanup_interval,
        stats_interval: config.stats_interval,
    };
    if let Some(cpu) = config.pin_cpu {
        pin_to(cpu);
    }
    tracing::info!(service = %config.service, wait = config.wait.name(), max_clients = config.max_clients, "serving");
    let result = match config.wait {
        WaitMode::Spin => spin_loop(&node, &mut state, &stop),
        WaitMode::Block => {
            let listener = ports
                .wake_server_service
                .listener_builder()
                .create()
                .map_err(ipc("creating the wake-server listener"))?;
            let stream_listener = state.stream.as_ref().map(|s| s.listener()).transpose()?;
            let listeners: Vec<&Listener<ipc::Service>> = std::iter::once(&listener)
                .chain(stream_listener.as_ref())
                .collect();
            block_loop(&node, &mut state, &listeners, config.block_spin, &stop)
        }
    };
    stop.store(true, Ordering::Relaxed);
    if let Some(c) = &cleaner {
        c.thread().unpark();
    }
    for thread in [watcher, cleaner].into_iter().flatten() {
        let _ = thread.join();
    }
    if let Some(m) = metrics {
        let _ = m.thread.join();
    }
    result?;
    tracing::info!(
        requests = state.stats.requests(),
        errors = state.stats.total_errors(),
        "stopped"
    );
    Ok(())
}

/// Every service and port the server opens, in the order clients rely on (the policy server
/// port last), and the services collected for the cleanup thread to watch.
struct Ports {
    policy_service: Arc<PolicyService>,
    server: PolicyServer,
    batch_server: BatchServer,
    stream: Option<crate::stream::Stream>,
    status_server: StatusServer,
    control_server: ControlServer,
    wake_server_service: Arc<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>>,
    wake_clients_service: Arc<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>>,
    wake_clients: Notifier<ipc::Service>,
    watched: crate::cleanup::Watched,
}

impl Ports {
    /// Opens (or creates) every service of `config.service` for a model of `dims` and
    /// creates the server's ports on them.
    fn open(
        node: &Node<ipc::Service>,
        config: &Config,
        (obs_dim, act_dim): (usize, usize),
        counters: &Arc<Counters>,
    ) -> Result<Self, ServeError> {
        let mut watched = crate::cleanup::Watched::default();
        let names = ServiceNames::new(&config.service);
        let name = |s: &str| -> Result<ServiceName, ServeError> {
            s.try_into()
                .map_err(|e| ServeError::Config(format!("service name {s:?}: {e:?}")))
        };
        let attrs = policy_attributes(obs_dim, act_dim).map_err(ServeError::Config)?;
        let policy_service = watched.add(
            one_in_flight(
                node.service_builder(&name(&names.policy)?)
                    .request_response::<[f32], PolicyResponse>()
                    .request_user_header::<RequestHeader>(),
                config.max_clients,
            )
            .open_or_create_with_attributes(&attrs)
            .map_err(|e| {
                ServeError::Ipc(format!(
                    "opening service {:?} (a service of that name with other dims or another protocol may still be held by clients): {e:?}",
                    names.policy
                ))
            })?,
        );
        let batch_service = watched.add(
            one_in_flight(
                node.service_builder(&name(&names.batch)?)
                    .request_response::<[f32], [f32]>()
                    .request_user_header::<BatchHeader>()
                    .response_user_header::<BatchResponseHeader>(),
                config.max_clients,
            )
            .open_or_create_with_attributes(&attrs)
            .map_err(ipc("opening the batch service"))?,
        );
        let batch_server = batch_service
            .server_builder()
            .initial_max_slice_len(MAX_BATCH * act_dim)
            .create()
            .map_err(ipc("creating the batch server port"))?;
        let stream = match &config.stream {
            Some(sc) => {
                let s = crate::stream::Stream::open(
                    node,
                    sc,
                    obs_dim,
                    act_dim,
                    counters.clone(),
                    &mut watched,
                )?;
                tracing::info!(obs_topic = %sc.obs_topic, action_topic = %sc.action_topic, history = sc.history, "streaming");
                Some(s)
            }
            None => None,
        };
        let status_server: StatusServer = side_server(
            node,
            &name(&names.status)?,
            config.max_clients,
            "status",
            &mut watched,
        )?;
        let control_server: ControlServer = side_server(
            node,
            &name(&names.control)?,
            config.max_clients,
            "control",
            &mut watched,
        )?;
        let peers = max_nodes(config.max_clients);
        let wake_server_service = watched.add(event_service(
            node,
            &name(&names.wake_server)?,
            (peers, 4, peers),
            "the wake-server event",
        )?);
        let wake_clients_service = watched.add(event_service(
            node,
            &name(&names.wake_clients)?,
            (4, peers, peers),
            "the wake-clients event",
        )?);
        let wake_clients = wake_clients_service
            .notifier_builder()
            .create()
            .map_err(ipc("creating the wake-clients notifier"))?;
        // the policy port last: a client that sees a server may rely on every side service
        let server = policy_service
            .server_builder()
            .create()
            .map_err(ipc("creating the policy server port"))?;
        Ok(Ports {
            policy_service,
            server,
            batch_server,
            stream,
            status_server,
            control_server,
            wake_server_service,
            wake_clients_service,
            wake_clients,
            watched,
        })
    }
}

/// Nodes a service of ours has room for: one per client, and eight for servers (a new one
/// beside a dead predecessor), observers and tools.
fn max_nodes(max_clients: usize) -> usize {
    max_clients + 8
}

/// The room every request-response service of ours has: `max_clients` clients, two servers
/// (a dead predecessor's port does not keep a new server out) and [`max_nodes`] nodes.
fn with_room<Req, ReqH, Resp, RespH>(
    builder: RequestResponseBuilder<Req, ReqH, Resp, RespH, ipc::Service>,
    max_clients: usize,
) -> RequestResponseBuilder<Req, ReqH, Resp, RespH, ipc::Service>
where
    Req: std::fmt::Debug + IceoryxSend + ?Sized,
    ReqH: std::fmt::Debug + ZeroCopySend,
    Resp: std::fmt::Debug + IceoryxSend + ?Sized,
    RespH: std::fmt::Debug + ZeroCopySend,
{
    builder
        .max_clients(max_clients)
        .max_servers(2)
        .max_nodes(max_nodes(max_clients))
}

/// [`with_room`] for the policy and batch services, with their queues: two active and two
/// loaned requests per client, two buffered responses, and no fire-and-forget requests (a
/// client always waits for its answer).
fn one_in_flight<Req, ReqH, Resp, RespH>(
    builder: RequestResponseBuilder<Req, ReqH, Resp, RespH, ipc::Service>,
    max_clients: usize,
) -> RequestResponseBuilder<Req, ReqH, Resp, RespH, ipc::Service>
where
    Req: std::fmt::Debug + IceoryxSend + ?Sized,
    ReqH: std::fmt::Debug + ZeroCopySend,
    Resp: std::fmt::Debug + IceoryxSend + ?Sized,
    RespH: std::fmt::Debug + ZeroCopySend,
{
    with_room(builder, max_clients)
        .max_active_requests_per_client(2)
        .max_loaned_requests(2)
        .max_response_buffer_size(2)
        .enable_fire_and_forget_requests(false)
}

/// The server port of a side service (status, control): fixed-size request and response.
fn side_server<Req, Resp>(
    node: &Node<ipc::Service>,
    name: &ServiceName,
    max_clients: usize,
    what: &str,
    watched: &mut crate::cleanup::Watched,
) -> Result<Server<ipc::Service, Req, (), Resp, ()>, ServeError>
where
    Req: std::fmt::Debug + ZeroCopySend + Copy + 'static,
    Resp: std::fmt::Debug + ZeroCopySend + Copy + 'static,
{
    let service = with_room(
        node.service_builder(name).request_response::<Req, Resp>(),
        max_clients,
    )
    .open_or_create()
    .map_err(|e| ServeError::Ipc(format!("opening the {what} service: {e:?}")))?;
    watched
        .add(service)
        .server_builder()
        .create()
        .map_err(|e| ServeError::Ipc(format!("creating the {what} server port: {e:?}")))
}

/// An event service with room for `notifiers`, `listeners` and `nodes`; `what` names it in
/// the error.
pub(crate) fn event_service(
    node: &Node<ipc::Service>,
    name: &ServiceName,
    (notifiers, listeners, nodes): (usize, usize, usize),
    what: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, ServeError> {
    node.service_builder(name)
        .event()
        .max_notifiers(notifiers)
        .max_listeners(listeners)
        .max_nodes(nodes)
        .open_or_create()
        .map_err(|e| ServeError::Ipc(format!("opening {what}: {e:?}")))
}

fn spin_loop(
    node: &Node<ipc::Service>,
    s: &mut State,
    stop: &AtomicBool,
) -> Result<(), ServeError> {
    let mut last_tick = Instant::now();
    let mut n: u32 = 0;
    loop {
        if s.serve_all() == 0 {
            core::hint::spin_loop();
        }
        n = n.wrapping_add(1);
        if n.is_multiple_of(SPIN_CHECK_EVERY) && last_tick.elapsed() >= TICK {
            s.housekeeping();
            // node.wait returns an error once SIGINT/SIGTERM arrived
            if stop.load(Ordering::Relaxed) || node.wait(Duration::ZERO).is_err() {
                return Ok(());
            }
            last_tick = Instant::now();
        }
    }
}

/// How one waitset's life ended.
enum BlockExit {
    Stopped,
    /// The doorbell became free (a replaced server exited): wait on it too from now on.
    Bound(Doorbell),
}

/// Block mode: sleeps on the doorbell (clients ring it after each request), on iceoryx2's
/// wake-server event (clients without doorbells, stream publishers) and a housekeeping tick.
fn block_loop(
    node: &Node<ipc::Service>,
    s: &mut State,
    listeners: &[&Listener<ipc::Service>],
    spin: Duration,
    stop: &AtomicBool,
) -> Result<(), ServeError> {
    let addr = s
        .doorbells
        .server()
        .map_err(|e| ServeError::Ipc(format!("the doorbell's name: {e}")))?;
    let mut bell = match bind_doorbell(&addr) {
        Ok(b) => Some(b),
        Err(e) => {
            tracing::info!(
                error = %e,
                "the doorbell is taken (a server being replaced?); clients wake this one through iceoryx2 events until it is free"
            );
            None
        }
    };
    loop {
        match wait_loop(node, s, listeners, bell.as_ref(), &addr, spin, stop)? {
            BlockExit::Stopped => return Ok(()),
            BlockExit::Bound(b) => {
                tracing::info!("bound the doorbell");
                bell = Some(b);
            }
        }
    }
}

fn bind_doorbell(addr: &std::os::unix::net::SocketAddr) -> std::io::Result<Doorbell> {
    Doorbell::bind(addr)?.for_waitset()
}

fn wait_loop(
    node: &Node<ipc::Service>,
    s: &mut State,
    listeners: &[&Listener<ipc::Service>],
    bell: Option<&Doorbell>,
    addr: &std::os::unix::net::SocketAddr,
    spin: Duration,
    stop: &AtomicBool,
) -> Result<BlockExit, ServeError> {
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(ipc("creating the waitset"))?;
    let wakes = listeners
        .iter()
        .map(|l| waitset.attach_notification(*l))
        .collect::<Result<Vec<_>, _>>()
        .map_err(ipc("attaching the listeners"))?;
    let rung = bell
        .map(|b| waitset.attach_notification(b))
        .transpose()
        .map_err(ipc("attaching the doorbell"))?;
    // asleep, the server wakes only for housekeeping (dead-client cleanup, stats): no more
    // often than the cleanup needs, at most every IDLE_TICK
    let tick = waitset
        .attach_interval(s.cleanup_interval.clamp(TICK, IDLE_TICK))
        .map_err(ipc("attaching the interval"))?;
    let mut bound = None;
    loop {
        let result = waitset
            .wait_and_process_once(|id| {
                let by_bell = rung.as_ref().is_some_and(|g| id.has_event_from(g));
                let by_event = wakes.iter().position(|w| id.has_event_from(w));
                if by_bell || by_event.is_some() {
                    // consume the wake-up before draining, so none is lost; only the one
                    // that fired (each look at an empty listener is a syscall)
                    if let (true, Some(b)) = (by_bell, bell) {
                        let _ = b.take();
                    }
                    if let Some(l) = by_event.and_then(|i| listeners.get(i)) {
                        let _ = l.try_wait(|_| {});
                    }
                    s.serve_all();
                    s.serve_status();
                    s.serve_control();
                    // while requests come back to back, stay awake briefly to catch the next
                    // one without a wake-up; a fixed-rate loop (gaps well above the window)
                    // gets none, since polling there only delays the woken client. At most a
                    // TICK in all, as in spin mode: under unbroken load it would never close,
                    // and status, control and housekeeping wait for the waitset (the clients'
                    // rings stay queued on the doorbell meanwhile, so none is lost)
                    let entered = Instant::now();
                    let mut last = entered;
                    let back_to_back = s.request_gap < spin * BACK_TO_BACK_FACTOR;
                    while back_to_back && last.elapsed() < spin && entered.elapsed() < TICK {
                        if s.serve_all() > 0 {
                            last = Instant::now();
                        } else {
                            // yield, not spin: a client woken onto this CPU must not wait
                            // for the end of our polling window
                            std::thread::yield_now();
                        }
                    }
                } else if id.has_event_from(&tick) {
                    s.serve_all();
                    s.housekeeping();
                    if bell.is_none() {
                        bound = bind_doorbell(addr).ok();
                        if bound.is_some() {
                            return CallbackProgression::Stop;
                        }
                    }
                }
                CallbackProgression::Continue
            })
            .map_err(ipc("waiting"))?;
        if let Some(b) = bound.take() {
            return Ok(BlockExit::Bound(b));
        }
        match result {
            WaitSetRunResult::TerminationRequest => return Ok(BlockExit::Stopped),
            // any signal interrupts the wait (a debugger attaching, SIGCONT after a stop):
            // only SIGINT and SIGTERM stop the server, and node.wait tells those
            WaitSetRunResult::Interrupt if node.wait(Duration::ZERO).is_err() => {
                return Ok(BlockExit::Stopped);
            }
            _ if stop.load(Ordering::Relaxed) => return Ok(BlockExit::Stopped),
            _ => {}
        }
    }
}

#[cfg(target_os = "linux")]
fn pin_to(cpu: usize) {
    // any CPU the kernel allows, not only those of the inherited mask: get_core_ids lists only
    // the latter, so a server started by a process pinned elsewhere could never be pinned
    if core_affinity::set_for_current(core_affinity::CoreId { id: cpu }) {
        tracing::info!(cpu, "pinned the serving thread");
    } else {
        tracing::warn!(cpu, "could not pin the serving thread; running unpinned");
    }
}

#[cfg(not(target_os = "linux"))]
fn pin_to(cpu: usize) {
    tracing::warn!(
        cpu,
        "CPU pinning is only supported on Linux; running unpinned"
    );
}
