//! The hostile client: a process that speaks iceoryx2 directly (no `PolicyClient` checks) and
//! sends the server everything a broken or malicious controller could: random bytes in every
//! header field and in the payload, wrong protocol versions, every wrong length up to 4 MiB,
//! NaN and infinity, expired deadlines, floods past the per-client quota, and requests it
//! abandons before the answer. Every answer must carry a known status, echo the request's
//! sequence number and, for each deliberate fault, the status that names it.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use iceoryx2::port::client::Client;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};
use srpo_tests::Rng;
use srpo_wire::{
    MAX_OBS, PROTOCOL_VERSION, PolicyResponse, RequestHeader, ServiceNames, Status, attr,
    iceoryx_config, unix_now_ns,
};

type Port = Client<ipc::Service, [f32], RequestHeader, PolicyResponse, ()>;

/// A request header of a protocol that does not exist: iceoryx2 must refuse the service.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend)]
#[type_name("srpo.RequestHeader.v2")]
#[repr(C)]
struct FutureHeader {
    protocol: u32,
    flags: u32,
    seq: u64,
    deadline_unix_ns: u64,
    extra: u64,
}

/// One kind of attack.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Attack {
    /// Every header field and every payload bit random.
    RandomBytes,
    /// Protocol 0, 2, `u32::MAX` or random.
    WrongProtocol,
    /// Lengths 0, obs_dim ± 1, random up to 4096, `MAX_OBS + 1`, 1 Mi floats.
    WrongLength,
    /// A NaN or infinity somewhere.
    NonFinite,
    /// A deadline in the past.
    ExpiredDeadline,
    /// Reserved flags set, far-future deadline, zeros, subnormals: must be answered Ok.
    OddButValid,
    /// Finite values near `f32::MAX`: Ok with a finite action, or `NonFinite` if the network
    /// overflows — never a NaN action.
    Extreme,
    /// More requests in flight than the per-client quota.
    Flood,
    /// A request sent and its pending answer dropped at once (a client gone mid-request).
    Abandon,
}

impl Attack {
    const ALL: [Attack; 9] = [
        Attack::RandomBytes,
        Attack::WrongProtocol,
        Attack::WrongLength,
        Attack::NonFinite,
        Attack::ExpiredDeadline,
        Attack::OddButValid,
        Attack::Extreme,
        Attack::Flood,
        Attack::Abandon,
    ];
}

/// What one attack kind did.
#[derive(Debug, Default, Clone, Serialize, Deserialize)]
pub struct Tally {
    /// Requests handed to iceoryx2.
    pub sent: u64,
    /// Answers received, by status name.
    pub answered: BTreeMap<String, u64>,
    /// Sends iceoryx2 refused at the client (the quota).
    pub refused_by_iceoryx2: u64,
    /// Requests dropped on purpose before the answer.
    pub abandoned: u64,
    /// Answers with a wrong status, a wrong sequence number, or an unknown code: must be 0.
    pub unexpected: u64,
    /// Requests never answered (and not abandoned): must be 0.
    pub unanswered: u64,
}

/// The hostile client's report.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct HostileReport {
    /// By attack kind.
    pub attacks: BTreeMap<Attack, Tally>,
    /// Whether iceoryx2 refused a client of a future protocol at open time.
    pub future_protocol_refused: bool,
    /// Sum of `sent`.
    pub sent: u64,
    /// Sum of `unexpected` and `unanswered`.
    pub failures: u64,
}

struct Hostile {
    // ports before the node: fields drop in order
    port: Port,
    wake: Notifier<ipc::Service>,
    _node: Node<ipc::Service>,
    obs_dim: usize,
    act_dim: usize,
    rng: Rng,
    seq: u64,
}

/// What the answer to a request must be.
#[derive(Clone, Copy)]
enum Expect {
    Exactly(Status),
    /// One of these.
    OneOf(&'static [Status]),
    /// Any status the server sends (random input).
    AnyKnown,
}

impl Hostile {
    fn connect(
        service: &str,
        domain: Option<&str>,
        root: Option<&std::path::Path>,
    ) -> Result<(Self, bool), String> {
        let config = iceoryx_config(domain, root)?;
        let node = NodeBuilder::new()
            .config(&config)
            .create::<ipc::Service>()
            .map_err(|e| format!("node: {e:?}"))?;
        let names = ServiceNames::new(service);
        let name: ServiceName = names
            .policy
            .as_str()
            .try_into()
            .map_err(|e| format!("service name: {e:?}"))?;
        let future_refused = node
            .service_builder(&name)
            .request_response::<[f32], PolicyResponse>()
            .request_user_header::<FutureHeader>()
            .open()
            .is_err();
        let service = node
            .service_builder(&name)
            .request_response::<[f32], PolicyResponse>()
            .request_user_header::<RequestHeader>()
            .open()
            .map_err(|e| format!("opening {service:?}: {e:?}"))?;
        let dim = |key: &str| -> Result<usize, String> {
            let k = key.try_into().map_err(|e| format!("{e:?}"))?;
            service
                .attributes()
                .key_value(&k, 0)
                .and_then(|v| v.to_string().parse().ok())
                .ok_or(format!("attribute {key} missing"))
        };
        let (obs_dim, act_dim) = (dim(attr::OBS_DIM)?, dim(attr::ACT_DIM)?);
        let port = service
            .client_builder()
            .initial_max_slice_len(obs_dim)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| format!("client port: {e:?}"))?;
        let wake_name: ServiceName = names
            .wake_server
            .as_str()
            .try_into()
            .map_err(|e| format!("{e:?}"))?;
        let wake = node
            .service_builder(&wake_name)
            .event()
            .open()
            .map_err(|e| format!("wake event: {e:?}"))?
            .notifier_builder()
            .create()
            .map_err(|e| format!("notifier: {e:?}"))?;
        let h = Hostile {
            port,
            wake,
            _node: node,
            obs_dim,
            act_dim,
            rng: Rng(0),
            seq: 0,
        };
        Ok((h, future_refused))
    }

    fn good_obs(&mut self) -> Vec<f32> {
        self.rng.vec(self.obs_dim, 2.0)
    }

    /// Sends one request; `None` if iceoryx2 refused it.
    fn send(
        &mut self,
        header: RequestHeader,
        obs: &[f32],
    ) -> Option<
        iceoryx2::pending_response::PendingResponse<
            ipc::Service,
            [f32],
            RequestHeader,
            PolicyResponse,
            (),
        >,
    > {
        let mut req = self.port.loan_slice_uninit(obs.len()).ok()?;
        *req.user_header_mut() = header;
        let pending = req.write_from_slice(obs).send().ok()?;
        let _ = self.wake.notify();
        Some(pending)
    }

    fn header(&mut self) -> RequestHeader {
        self.seq += 1;
        RequestHeader {
            protocol: PROTOCOL_VERSION,
            flags: 0,
            seq: self.seq,
            deadline_unix_ns: 0,
        }
    }

    fn await_answer(
        pending: &iceoryx2::pending_response::PendingResponse<
            ipc::Service,
            [f32],
            RequestHeader,
            PolicyResponse,
            (),
        >,
    ) -> Option<PolicyResponse> {
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(2) {
            if let Ok(Some(r)) = pending.receive() {
                return Some(*r.payload());
            }
            std::thread::yield_now();
        }
        None
    }

    /// Checks an answer against what the request deserved.
    fn judge(&self, tally: &mut Tally, seq: u64, answer: Option<PolicyResponse>, expect: Expect) {
        let Some(r) = answer else {
            tally.unanswered += 1;
            return;
        };
        let status = Status::from_u32(r.status);
        *tally.answered.entry(status.name().to_string()).or_default() += 1;
        let status_ok = match expect {
            Expect::Exactly(s) => status == s,
            Expect::OneOf(set) => set.contains(&status),
            Expect::AnyKnown => status != Status::Unknown && status != Status::Internal,
        };
        let action_ok = status != Status::Ok
            || (r.act_len as usize == self.act_dim && r.action().iter().all(|v| v.is_finite()));
        if !status_ok || !action_ok || r.seq != seq {
            tally.unexpected += 1;
            eprintln!(
                "unexpected answer to request {seq}: status {} seq {} act_len {}",
                status.name(),
                r.seq,
                r.act_len
            );
        }
    }

    fn one(&mut self, attack: Attack, tally: &mut Tally) {
        let mut h = self.header();
        let mut obs = self.good_obs();
        let expect = match attack {
            Attack::RandomBytes => {
                h = RequestHeader {
                    protocol: if self.rng.below(2) == 0 {
                        PROTOCOL_VERSION
                    } else {
                        self.rng.next_u64() as u32
                    },
                    flags: self.rng.next_u64() as u32,
                    seq: self.rng.next_u64(),
                    deadline_unix_ns: match self.rng.below(3) {
                        0 => 0,
                        _ => self.rng.next_u64(),
                    },
                };
                let len = match self.rng.below(3) {
                    0 => self.obs_dim,
                    _ => self.rng.below(2 * self.obs_dim + 2),
                };
                obs = (0..len)
                    .map(|_| f32::from_bits(self.rng.next_u64() as u32))
                    .collect();
                Expect::AnyKnown
            }
            Attack::WrongProtocol => {
                h.protocol = [0, 2, u32::MAX, (self.rng.next_u64() as u32) | 2][self.rng.below(4)];
                Expect::Exactly(Status::BadProtocol)
            }
            Attack::WrongLength => {
                let len = match self.rng.below(6) {
                    0 => 0,
                    1 => self.obs_dim - 1,
                    2 => self.obs_dim + 1,
                    3 => MAX_OBS + 1,
                    4 => 1 << 20,
                    _ => self.rng.below(4096),
                };
                if len == self.obs_dim {
                    return;
                }
                obs = vec![0.5; len];
                Expect::Exactly(Status::WrongObsLen)
            }
            Attack::NonFinite => {
                let i = self.rng.below(self.obs_dim);
                obs[i] = [
                    f32::NAN,
                    f32::INFINITY,
                    f32::NEG_INFINITY,
                    f32::from_bits(0x7fc0_dead),
                ][self.rng.below(4)];
                Expect::Exactly(Status::NonFinite)
            }
            Attack::ExpiredDeadline => {
                h.deadline_unix_ns = match self.rng.below(2) {
                    0 => 1,
                    _ => unix_now_ns().saturating_sub(1_000_000),
                };
                Expect::Exactly(Status::DeadlineExpired)
            }
            Attack::OddButValid => {
                h.flags = self.rng.next_u64() as u32;
                h.deadline_unix_ns = u64::MAX;
                for v in obs.iter_mut() {
                    *v = [1e-45, f32::MIN_POSITIVE, 0.0, -0.0, 1e3, -1e3][self.rng.below(6)];
                }
                Expect::Exactly(Status::Ok)
            }
            Attack::Extreme => {
                for v in obs.iter_mut() {
                    *v = [f32::MAX, f32::MIN, 1e30, -1e30, 1.0][self.rng.below(5)];
                }
                Expect::OneOf(&[Status::Ok, Status::NonFinite])
            }
            Attack::Flood => {
                // twice the quota without reading an answer, then collect what was accepted
                let mut pending = Vec::new();
                for _ in 0..8 {
                    let h = self.header();
                    match self.send(h, &obs) {
                        Some(p) => {
                            tally.sent += 1;
                            pending.push((h.seq, p));
                        }
                        None => tally.refused_by_iceoryx2 += 1,
                    }
                }
                for (seq, p) in pending {
                    let answer = Self::await_answer(&p);
                    self.judge(tally, seq, answer, Expect::Exactly(Status::Ok));
                }
                return;
            }
            Attack::Abandon => {
                if self.send(h, &obs).is_some() {
                    tally.sent += 1;
                    tally.abandoned += 1;
                }
                return;
            }
        };
        match self.send(h, &obs) {
            Some(p) => {
                tally.sent += 1;
                let answer = Self::await_answer(&p);
                self.judge(tally, h.seq, answer, expect);
            }
            None => tally.refused_by_iceoryx2 += 1,
        }
    }
}

/// Runs the attacks round-robin for `seconds`, then exits with one request left in flight.
pub fn run(
    service: &str,
    domain: Option<&str>,
    root: Option<&std::path::Path>,
    seconds: f64,
    seed: u64,
) -> Result<HostileReport, String> {
    let (mut h, future_protocol_refused) = Hostile::connect(service, domain, root)?;
    h.rng = Rng(seed ^ 0x0405_711e);
    let mut report = HostileReport {
        future_protocol_refused,
        ..HostileReport::default()
    };
    let start = Instant::now();
    let mut i = 0;
    while start.elapsed().as_secs_f64() < seconds {
        let attack = Attack::ALL[i % Attack::ALL.len()];
        h.one(attack, report.attacks.entry(attack).or_default());
        i += 1;
    }
    // leave mid-request: the last request's answer has nowhere to go
    let last = h.header();
    let obs = h.good_obs();
    let _in_flight = h.send(last, &obs);
    for t in report.attacks.values() {
        report.sent += t.sent;
        report.failures += t.unexpected + t.unanswered;
    }
    Ok(report)
}
