//! The wire protocol between `srpo-server` and its clients, defined once.
//!
//! Request-response over iceoryx2 shared memory:
//! - request: a [`RequestHeader`] (user header) and the observation as an `[f32]` slice;
//! - response: a fixed-size [`PolicyResponse`] (status, model version, action, compute time).
//!
//! The protocol version is part of every type name (`srpo.*.v1`), so iceoryx2 itself refuses a
//! client of another protocol at open time; the header's `protocol` field is checked again per
//! request. Static facts (observation and action widths) are service attributes, so a client
//! with the wrong dims fails at connect time.
//!
//! Services of one server named `NAME` (see [`ServiceNames`]):
//! - `NAME` — request-response, the policy;
//! - `NAME/status` — request-response, [`StatusRequest`] → [`ServerStatus`];
//! - `NAME/control` — request-response, [`ControlRequest`] → [`ControlResponse`] (versions,
//!   pin, unpin, rollback);
//! - `NAME/wake-server`, `NAME/wake-clients` — events for blocking waits.
#![forbid(unsafe_code)]
#![deny(missing_docs)]

use std::time::{SystemTime, UNIX_EPOCH};

use iceoryx2::prelude::*;

pub mod doorbell;
pub mod leftovers;
pub mod stream;
pub use doorbell::{Doorbell, DoorbellNames, RingError, Ringer};
pub use stream::{
    ACTION_REPLAY, ActionHeader, BatchHeader, BatchResponseHeader, MAX_BATCH, ObservationHeader,
    StreamNames,
};

/// The protocol this crate speaks.
pub const PROTOCOL_VERSION: u32 = 1;
/// Largest action the response carries.
pub const MAX_ACT: usize = 64;
/// Largest observation a request may carry.
pub const MAX_OBS: usize = 65_536;
/// The iceoryx2 node name of a server: a client that cannot list a service's server ports
/// (the Python binding) finds a dead server's node by it, to clean that node and no other.
pub const SERVER_NODE_NAME: &str = "srpo-server";

/// Service attribute keys.
pub mod attr {
    /// Observation width of the served model.
    pub const OBS_DIM: &str = "srpo.obs_dim";
    /// Action width of the served model.
    pub const ACT_DIM: &str = "srpo.act_dim";
    /// [`super::PROTOCOL_VERSION`].
    pub const PROTOCOL: &str = "srpo.protocol";
}

/// [`RequestHeader::flags`] bit: the client sleeps on its doorbell ([`doorbell`]) for this
/// answer; ring it after sending. Servers that predate doorbells ignore it (reserved bits).
pub const FLAG_DOORBELL: u32 = 1;

/// Request user header; the observation follows as the `[f32]` payload.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("srpo.RequestHeader.v1")]
#[repr(C)]
pub struct RequestHeader {
    /// Must be [`PROTOCOL_VERSION`].
    pub protocol: u32,
    /// [`FLAG_DOORBELL`] or zero; other bits are reserved, zero.
    pub flags: u32,
    /// Client-chosen sequence number, echoed in the response.
    pub seq: u64,
    /// Absolute deadline in ns since the Unix epoch (CLOCK_REALTIME); 0 means none. A request
    /// the server receives after its deadline is answered [`Status::DeadlineExpired`].
    pub deadline_unix_ns: u64,
}

/// The server's answer to one request.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("srpo.PolicyResponse.v1")]
#[repr(C)]
pub struct PolicyResponse {
    /// The request's sequence number.
    pub seq: u64,
    /// Version of the model that computed the action (0 if none did).
    pub model_version: u64,
    /// Server-side time from receive to send, ns.
    pub compute_ns: u64,
    /// A [`Status`] code.
    pub status: u32,
    /// Valid entries of `action`.
    pub act_len: u32,
    /// The action, `act_len` values.
    pub action: [f32; MAX_ACT],
}

impl Default for PolicyResponse {
    fn default() -> Self {
        PolicyResponse {
            seq: 0,
            model_version: 0,
            compute_ns: 0,
            status: Status::Ok as u32,
            act_len: 0,
            action: [0.0; MAX_ACT],
        }
    }
}

impl PolicyResponse {
    /// The valid part of the action.
    pub fn action(&self) -> &[f32] {
        &self.action[..(self.act_len as usize).min(MAX_ACT)]
    }
}

/// Outcome of one request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum Status {
    /// The action is valid.
    Ok = 0,
    /// `protocol` is not [`PROTOCOL_VERSION`].
    BadProtocol = 1,
    /// The observation's length is not the model's `obs_dim`.
    WrongObsLen = 2,
    /// The observation holds NaN or infinity, or values so large that the action computed
    /// from them is not finite.
    NonFinite = 3,
    /// The request arrived after its deadline.
    DeadlineExpired = 4,
    /// The server failed to compute the action (a bug, logged there); retrying may succeed.
    Internal = 5,
    /// A status code this client does not know (a newer server).
    Unknown = u32::MAX,
}

impl Status {
    /// Every status a server sends.
    pub const ALL: [Status; 6] = [
        Status::Ok,
        Status::BadProtocol,
        Status::WrongObsLen,
        Status::NonFinite,
        Status::DeadlineExpired,
        Status::Internal,
    ];

    /// Decodes a wire value.
    pub fn from_u32(v: u32) -> Status {
        match v {
            0 => Status::Ok,
            1 => Status::BadProtocol,
            2 => Status::WrongObsLen,
            3 => Status::NonFinite,
            4 => Status::DeadlineExpired,
            5 => Status::Internal,
            _ => Status::Unknown,
        }
    }

    /// A short name for logs and counters.
    pub fn name(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::BadProtocol => "bad_protocol",
            Status::WrongObsLen => "wrong_obs_len",
            Status::NonFinite => "non_finite",
            Status::DeadlineExpired => "deadline_expired",
            Status::Internal => "internal",
            Status::Unknown => "unknown",
        }
    }
}

/// Request of the status service.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("srpo.StatusRequest.v1")]
#[repr(C)]
pub struct StatusRequest {
    /// Must be [`PROTOCOL_VERSION`].
    pub protocol: u32,
    /// Reserved, zero.
    pub flags: u32,
}

/// What the server reports about itself.
#[derive(Debug, Default, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("srpo.ServerStatus.v1")]
#[repr(C)]
pub struct ServerStatus {
    /// The server's [`PROTOCOL_VERSION`].
    pub protocol: u32,
    /// A [`WaitMode`].
    pub wait_mode: u32,
    /// Version of the model being served.
    pub model_version: u64,
    /// Observation width.
    pub obs_dim: u32,
    /// Action width.
    pub act_dim: u32,
    /// Time since the server started, ns.
    pub uptime_ns: u64,
    /// Requests answered (all statuses).
    pub requests: u64,
    /// Requests answered with an error status.
    pub errors: u64,
    /// Of which [`Status::BadProtocol`].
    pub errors_bad_protocol: u64,
    /// Of which [`Status::WrongObsLen`].
    pub errors_wrong_obs_len: u64,
    /// Of which [`Status::NonFinite`].
    pub errors_non_finite: u64,
    /// Of which [`Status::DeadlineExpired`].
    pub errors_deadline: u64,
    /// Clients connected to the policy service.
    pub clients: u64,
    /// Median server-side service time, ns.
    pub p50_ns: u64,
    /// 99th percentile service time, ns.
    pub p99_ns: u64,
    /// 99.9th percentile service time, ns.
    pub p999_ns: u64,
    /// Model swaps since start.
    pub swaps: u64,
    /// Model files rejected since start.
    pub rejected_files: u64,
    /// Time from noticing the newest swapped-in file to the first answer it computed, ns.
    pub last_swap_ns: u64,
}

/// Largest number of model versions a [`ControlResponse`] lists.
pub const MAX_LISTED_VERSIONS: usize = 32;

/// Operator commands of the control service.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum ControlOp {
    /// List the known versions.
    List = 0,
    /// Serve `version` until unpinned, whatever newer files arrive.
    Pin = 1,
    /// Go back to serving the highest valid version.
    Unpin = 2,
    /// Pin the version served before the current one.
    Rollback = 3,
}

impl ControlOp {
    /// Decodes a wire value.
    pub fn from_u32(v: u32) -> Option<ControlOp> {
        match v {
            0 => Some(ControlOp::List),
            1 => Some(ControlOp::Pin),
            2 => Some(ControlOp::Unpin),
            3 => Some(ControlOp::Rollback),
            _ => None,
        }
    }
}

/// A request of the control service.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("srpo.ControlRequest.v1")]
#[repr(C)]
pub struct ControlRequest {
    /// Must be [`PROTOCOL_VERSION`].
    pub protocol: u32,
    /// A [`ControlOp`].
    pub op: u32,
    /// The version for [`ControlOp::Pin`].
    pub version: u64,
}

/// State of one model version the server knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum VersionState {
    /// Valid, not served.
    Valid = 0,
    /// Being served.
    Serving = 1,
    /// Failed validation or does not fit the service; see the server log for the reason.
    Rejected = 2,
}

impl VersionState {
    /// Decodes a wire value.
    pub fn from_u32(v: u32) -> VersionState {
        match v {
            0 => VersionState::Valid,
            1 => VersionState::Serving,
            _ => VersionState::Rejected,
        }
    }
    /// `valid`, `serving` or `rejected`.
    pub fn name(self) -> &'static str {
        match self {
            VersionState::Valid => "valid",
            VersionState::Serving => "serving",
            VersionState::Rejected => "rejected",
        }
    }
}

/// One row of a [`ControlResponse`].
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct VersionEntry {
    /// `model_version` (0 for a file whose version could not be read).
    pub version: u64,
    /// A [`VersionState`].
    pub state: u32,
    /// Reserved, zero.
    pub flags: u32,
}

/// The outcome of an operator command ([`ControlResponse::status`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum ControlStatus {
    /// Done.
    Ok = 0,
    /// An unknown op, or another protocol version.
    BadRequest = 1,
    /// The version to pin is not known or not a valid model.
    UnknownVersion = 2,
    /// No earlier version to roll back to.
    NothingToRollBack = 3,
}

impl ControlStatus {
    /// Decodes a wire value (`None`: a status this side does not know).
    pub fn from_u32(v: u32) -> Option<ControlStatus> {
        match v {
            0 => Some(ControlStatus::Ok),
            1 => Some(ControlStatus::BadRequest),
            2 => Some(ControlStatus::UnknownVersion),
            3 => Some(ControlStatus::NothingToRollBack),
            _ => None,
        }
    }
}

/// The answer of the control service: the outcome and the version table.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("srpo.ControlResponse.v1")]
#[repr(C)]
pub struct ControlResponse {
    /// A [`ControlStatus`].
    pub status: u32,
    /// Entries of `versions` in use.
    pub count: u32,
    /// The version being served.
    pub serving: u64,
    /// The pinned version, 0 when not pinned.
    pub pinned: u64,
    /// Model swaps since start.
    pub swaps: u64,
    /// Files rejected since start.
    pub rejected_files: u64,
    /// Up to [`MAX_LISTED_VERSIONS`] versions: rejected files first, then newest first.
    pub versions: [VersionEntry; MAX_LISTED_VERSIONS],
}

/// How a process waits for the other side (on the wire, in [`ServerStatus::wait_mode`], as
/// its `u32` value).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum WaitMode {
    /// Busy-poll: lowest latency, burns a core.
    Spin = 0,
    /// Block on iceoryx2 events: no CPU while idle.
    Block = 1,
}

impl WaitMode {
    /// Decodes a wire value (`None`: a mode this side does not know).
    pub fn from_u32(v: u32) -> Option<WaitMode> {
        match v {
            0 => Some(WaitMode::Spin),
            1 => Some(WaitMode::Block),
            _ => None,
        }
    }
    /// Parses `spin` or `block`.
    pub fn from_name(s: &str) -> Option<WaitMode> {
        match s {
            "spin" => Some(WaitMode::Spin),
            "block" => Some(WaitMode::Block),
            _ => None,
        }
    }
    /// `spin` or `block`.
    pub fn name(self) -> &'static str {
        match self {
            WaitMode::Spin => "spin",
            WaitMode::Block => "block",
        }
    }
}

#[cfg(feature = "clap")]
impl clap::ValueEnum for WaitMode {
    fn value_variants<'a>() -> &'a [Self] {
        &[WaitMode::Spin, WaitMode::Block]
    }
    fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
        Some(clap::builder::PossibleValue::new(self.name()))
    }
}

/// The iceoryx2 service names of a server called `base`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// The policy request-response service.
    pub policy: String,
    /// The status request-response service.
    pub status: String,
    /// Event: clients wake a blocking server.
    pub wake_server: String,
    /// Event: the server wakes blocking clients.
    pub wake_clients: String,
    /// The operator control request-response service.
    pub control: String,
    /// Batched requests (see [`stream`]).
    pub batch: String,
}

impl ServiceNames {
    /// The names for `base`.
    pub fn new(base: &str) -> Self {
        ServiceNames {
            policy: base.to_string(),
            status: format!("{base}/status"),
            wake_server: format!("{base}/wake-server"),
            wake_clients: format!("{base}/wake-clients"),
            control: format!("{base}/control"),
            batch: format!("{base}/batch"),
        }
    }
}

/// An iceoryx2 configuration for a *domain*: processes in different domains never see each
/// other's services (iceoryx2's file prefix), and `root` relocates its files (tests use a
/// private directory). `None` keeps iceoryx2's defaults.
///
/// No node of ours cleans dead nodes on its own creation, on opening a service or on its drop:
/// the server is the domain's cleaner (its cleanup thread). A cleaner killed inside iceoryx2
/// 0.10's cleanup can leave a dead client's port registered with its tag gone, and the next
/// cleanup then loses that slot for good; the server puts such tags back first
/// ([`leftovers::restore_port_tag`]), which a client starting up cannot do (it has not opened
/// the services yet), and controllers that crash-loop at start-up were the cleaners most often
/// killed (docs/RELIABILITY.md).
pub fn iceoryx_config(
    domain: Option<&str>,
    root: Option<&std::path::Path>,
) -> Result<Config, String> {
    let mut config = Config::default();
    config.global.node.cleanup_dead_nodes_on_creation = false;
    config.global.node.cleanup_dead_nodes_on_destruction = false;
    config.global.service.cleanup_dead_nodes_on_open = false;
    if let Some(d) = domain {
        config.global.prefix = format!("srpo_{d}_")
            .as_str()
            .try_into()
            .map_err(|e| format!("domain {d:?} is not a valid iceoryx2 prefix: {e:?}"))?;
    }
    if let Some(r) = root {
        let mut s = r.display().to_string();
        if !s.ends_with('/') {
            s.push('/');
        }
        let path = iceoryx2::prelude::Path::new(s.as_bytes())
            .map_err(|e| format!("root {s:?} is not a valid iceoryx2 path: {e:?}"))?;
        config.global.set_root_path(&path);
    }
    Ok(config)
}

/// The attributes a policy service is created with (and a server re-opening it must match):
/// observation and action widths and the protocol version.
pub fn policy_attributes(obs_dim: usize, act_dim: usize) -> Result<AttributeVerifier, String> {
    let mut v = AttributeVerifier::new();
    for (key, value) in [
        (attr::OBS_DIM, obs_dim.to_string()),
        (attr::ACT_DIM, act_dim.to_string()),
        (attr::PROTOCOL, PROTOCOL_VERSION.to_string()),
    ] {
        let k = key
            .try_into()
            .map_err(|e| format!("attribute key {key}: {e:?}"))?;
        let val = value
            .as_str()
            .try_into()
            .map_err(|e| format!("attribute value {value}: {e:?}"))?;
        v = v
            .require(&k, &val)
            .map_err(|e| format!("attribute {key}: {e:?}"))?;
    }
    Ok(v)
}

/// Now, in ns since the Unix epoch (the clock of [`RequestHeader::deadline_unix_ns`]).
pub fn unix_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

#[cfg(test)]
mod tests {
    use std::mem::{align_of, offset_of, size_of};

    use super::*;

    /// Every wire enum decodes what it encodes, and nothing else.
    #[test]
    fn enums_round_trip_through_their_wire_values() {
        for c in [
            ControlStatus::Ok,
            ControlStatus::BadRequest,
            ControlStatus::UnknownVersion,
            ControlStatus::NothingToRollBack,
        ] {
            assert_eq!(ControlStatus::from_u32(c as u32), Some(c));
        }
        for w in [WaitMode::Spin, WaitMode::Block] {
            assert_eq!(WaitMode::from_u32(w as u32), Some(w));
            assert_eq!(WaitMode::from_name(w.name()), Some(w));
        }
        for op in [
            ControlOp::List,
            ControlOp::Pin,
            ControlOp::Unpin,
            ControlOp::Rollback,
        ] {
            assert_eq!(ControlOp::from_u32(op as u32), Some(op));
        }
        assert_eq!(ControlStatus::from_u32(4), None);
        assert_eq!(WaitMode::from_u32(2), None);
        assert_eq!(ControlOp::from_u32(4), None);
    }

    /// The Python ctypes mirror depends on these exact layouts.
    #[test]
    fn layouts_are_pinned() {
        assert_eq!(
            (size_of::<RequestHeader>(), align_of::<RequestHeader>()),
            (24, 8)
        );
        assert_eq!(offset_of!(RequestHeader, seq), 8);
        assert_eq!(offset_of!(RequestHeader, deadline_unix_ns), 16);
        assert_eq!(
            (size_of::<PolicyResponse>(), align_of::<PolicyResponse>()),
            (32 + 4 * MAX_ACT, 8)
        );
        assert_eq!(offset_of!(PolicyResponse, status), 24);
        assert_eq!(offset_of!(PolicyResponse, act_len), 28);
        assert_eq!(offset_of!(PolicyResponse, action), 32);
        assert_eq!(
            (size_of::<StatusRequest>(), align_of::<StatusRequest>()),
            (8, 4)
        );
        assert_eq!(
            (size_of::<ServerStatus>(), align_of::<ServerStatus>()),
            (136, 8)
        );
        assert_eq!(
            (size_of::<ControlRequest>(), align_of::<ControlRequest>()),
            (16, 8)
        );
        assert_eq!(size_of::<VersionEntry>(), 16);
        assert_eq!(size_of::<ControlResponse>(), 40 + 16 * MAX_LISTED_VERSIONS);
    }

    #[test]
    fn status_codes_round_trip() {
        for s in Status::ALL {
            assert_eq!(Status::from_u32(s as u32), s);
        }
        assert_eq!(Status::from_u32(77), Status::Unknown);
    }
}
