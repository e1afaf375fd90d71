//! The C ABI of `srpo-client` (header: `include/srpo_client.h`, generated from this file by
//! cbindgen; C++ wrapper: `include/srpo_client.hpp`).
//!
//! Every call goes through the Rust client, so C and C++ controllers get its behaviour as is:
//! the checks before sending, reconnecting after a server is replaced, deadlines, batches.
//! Every function returns an [`SrpoCode`]; on failure [`srpo_last_error`] says why, per
//! thread. No panic crosses the boundary (each body runs under `catch_unwind` and a panic is
//! [`SrpoCode::Panic`]), and a request allocates nothing: the caller owns every buffer.
//!
//! `unsafe` is confined to reading the caller's pointers, each with its contract stated in
//! the function's documentation and a `SAFETY` comment where it is dereferenced.
#![deny(missing_docs)]

use std::cell::RefCell;
use std::ffi::{CStr, CString, c_char};
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::PathBuf;
use std::thread::ThreadId;
use std::time::Duration;

use client::{ClientError, ClientOptions, PolicyClient, WaitMode};
pub use srpo_wire::ServerStatus;

/// The result of every call. Mirrors the Rust client's `ClientError`, plus the failures only
/// a C caller can cause.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SrpoCode {
    /// Success.
    Ok = 0,
    /// No answer within the timeout (the server may be overloaded or stopped).
    Timeout = 1,
    /// No server on the service; the client reconnects by itself on a later call once a
    /// server is back.
    ServerGone = 2,
    /// The observation, the action buffer or the service's dims are not what was expected.
    DimMismatch = 3,
    /// The server answered with an error status: `SrpoAnswer::rejected` holds it
    /// (`SRPO_REJECTED_*`).
    Rejected = 4,
    /// The service speaks another protocol version.
    Protocol = 5,
    /// The server refused an operator command.
    Control = 6,
    /// An iceoryx2 operation failed.
    Ipc = 7,
    /// A NULL pointer where one is required, a string that is not UTF-8, an unknown wait mode.
    InvalidArgument = 8,
    /// The handle was used by another thread than the one that connected it.
    WrongThread = 9,
    /// A bug inside the library, caught before it crossed into C; the message says where.
    Panic = 10,
}

// The constants below are the wire's values written out (cbindgen copies a constant's
// expression into the header, and C knows no `WaitMode::Spin`); a test checks them against
// `srpo_wire`, where they are defined.

/// Wait mode: busy-poll for the answer (lowest latency, one core busy while waiting).
pub const SRPO_WAIT_SPIN: u32 = 0;
/// Wait mode: sleep until the server rings this client's doorbell (no CPU while idle).
pub const SRPO_WAIT_BLOCK: u32 = 1;

/// Server status `SrpoAnswer::rejected`: none (the request was answered).
pub const SRPO_REJECTED_NONE: u32 = 0;
/// Server status: the request's protocol version is not the server's.
pub const SRPO_REJECTED_BAD_PROTOCOL: u32 = 1;
/// Server status: the observation's length is not the model's obs_dim.
pub const SRPO_REJECTED_WRONG_OBS_LEN: u32 = 2;
/// Server status: NaN or infinity in the observation, or an action that would not be finite.
pub const SRPO_REJECTED_NON_FINITE: u32 = 3;
/// Server status: the request arrived after its deadline.
pub const SRPO_REJECTED_DEADLINE_EXPIRED: u32 = 4;
/// Server status: the server failed to compute the action (a bug, logged there).
pub const SRPO_REJECTED_INTERNAL: u32 = 5;

/// How a client connects and waits. Start from [`srpo_options_default`].
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct SrpoOptions {
    /// Longest wait for one answer, ns.
    pub timeout_ns: u64,
    /// How long connecting waits for a server to appear, ns.
    pub connect_timeout_ns: u64,
    /// `SRPO_WAIT_SPIN` or `SRPO_WAIT_BLOCK`.
    pub wait: u32,
    /// Block mode: while requests go back to back, poll this long for the answer before
    /// sleeping, ns.
    pub block_spin_ns: u64,
    /// The observation width this controller is written for (connect fails with
    /// `SRPO_CODE_DIM_MISMATCH` if the service's differs); 0 accepts the service's.
    pub expect_obs_dim: u32,
    /// The action width this controller is written for; 0 accepts the service's.
    pub expect_act_dim: u32,
    /// iceoryx2 domain (NUL-terminated); NULL: the default. Must match the server's.
    pub domain: *const c_char,
    /// iceoryx2 root directory (NUL-terminated); NULL: iceoryx2's. Must match the server's.
    pub iox_root: *const c_char,
}

/// What an answer says besides the action values: which model computed them, and the dims.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SrpoAnswer {
    /// `model_version` of the model that computed the action.
    pub model_version: u64,
    /// The request's sequence number.
    pub seq: u64,
    /// Server-side compute time, ns.
    pub server_ns: u64,
    /// Observation width of the service.
    pub obs_dim: u32,
    /// Action width of the service.
    pub act_dim: u32,
    /// Observations answered (1, or the batch's rows).
    pub count: u32,
    /// With `SRPO_CODE_REJECTED`: the server's status (`SRPO_REJECTED_*`); else
    /// `SRPO_REJECTED_NONE`.
    pub rejected: u32,
}

/// A connection to one srpo-server (opaque). Connect with [`srpo_client_connect`], free with
/// [`srpo_client_close`].
pub struct SrpoClient {
    inner: PolicyClient,
    owner: ThreadId,
}

/// Why a call failed, before it becomes a code and the thread's last error.
struct Failure(SrpoCode, String);

impl From<ClientError> for Failure {
    fn from(e: ClientError) -> Self {
        let code = match &e {
            ClientError::Timeout(_) => SrpoCode::Timeout,
            ClientError::ServerGone(_) => SrpoCode::ServerGone,
            ClientError::DimMismatch { .. } => SrpoCode::DimMismatch,
            ClientError::Rejected(_) => SrpoCode::Rejected,
            ClientError::Protocol { .. } => SrpoCode::Protocol,
            ClientError::Control(_) => SrpoCode::Control,
            _ => SrpoCode::Ipc,
        };
        Failure(code, e.to_string())
    }
}

fn invalid(message: impl Into<String>) -> Failure {
    Failure(SrpoCode::InvalidArgument, message.into())
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_last_error(message: &str) {
    // a message never holds NUL (they come from Display impls); cut it there if one did
    let bytes: Vec<u8> = message.bytes().take_while(|&b| b != 0).collect();
    let message = CString::new(bytes).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = message);
}

/// Runs `body`, turning its failure or panic into a code and the thread's last error.
fn guard(body: impl FnOnce() -> Result<(), Failure>) -> SrpoCode {
    match catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(())) => SrpoCode::Ok,
        Ok(Err(Failure(code, message))) => {
            set_last_error(&message);
            code
        }
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown".into());
            set_last_error(&format!(
                "internal error (a bug in srpo-client, please report): {what}"
            ));
            SrpoCode::Panic
        }
    }
}

/// The caller's string, or `None` for NULL.
///
/// # Safety
/// `p` is NULL or points to a NUL-terminated string that outlives the call.
unsafe fn opt_str(p: *const c_char, what: &str) -> Result<Option<String>, Failure> {
    if p.is_null() {
        return Ok(None);
    }
    // SAFETY: non-NULL and NUL-terminated by the caller's contract
    let s = unsafe { CStr::from_ptr(p) };
    s.to_str()
        .map(|s| Some(s.to_string()))
        .map_err(|e| invalid(format!("{what} is not UTF-8: {e}")))
}

/// The caller's `len` values at `p`.
///
/// # Safety
/// `p` is NULL with `len` 0, or points to `len` initialised values that outlive the call.
unsafe fn values<'a>(p: *const f32, len: usize, what: &str) -> Result<&'a [f32], Failure> {
    if p.is_null() {
        return if len == 0 {
            Ok(&[])
        } else {
            Err(invalid(format!("{what} is NULL")))
        };
    }
    // SAFETY: non-NULL, `len` readable values by the caller's contract
    Ok(unsafe { std::slice::from_raw_parts(p, len) })
}

/// The caller's writable buffer of `len` values at `p`.
///
/// # Safety
/// As [`values`], and nothing else reads or writes the buffer during the call.
unsafe fn values_mut<'a>(p: *mut f32, len: usize, what: &str) -> Result<&'a mut [f32], Failure> {
    if p.is_null() {
        return if len == 0 {
            Ok(&mut [])
        } else {
            Err(invalid(format!("{what} is NULL")))
        };
    }
    // SAFETY: non-NULL, `len` writable values, not aliased, by the caller's contract
    Ok(unsafe { std::slice::from_raw_parts_mut(p, len) })
}

/// The handle, on the thread that owns it.
///
/// # Safety
/// `client` is NULL or a handle from [`srpo_client_connect`] not yet closed.
unsafe fn handle<'a>(client: *mut SrpoClient) -> Result<&'a mut SrpoClient, Failure> {
    // SAFETY: NULL or a live handle, by the caller's contract; `as_mut` checks NULL
    let c = unsafe { client.as_mut() }.ok_or_else(|| invalid("client is NULL"))?;
    if c.owner != std::thread::current().id() {
        return Err(Failure(
            SrpoCode::WrongThread,
            "this client was connected by another thread; connect one client per thread".into(),
        ));
    }
    Ok(c)
}

/// Writes `answer` to `out` unless it is NULL.
///
/// # Safety
/// `out` is NULL or writable.
unsafe fn write_answer(out: *mut SrpoAnswer, answer: SrpoAnswer) {
    // SAFETY: NULL or writable by the contract; `as_mut` checks NULL
    if let Some(slot) = unsafe { out.as_mut() } {
        *slot = answer;
    }
}

/// The default options: 1 s timeout, 5 s to connect, block mode polling 20 µs while requests
/// go back to back, the service's dims, the default domain and root.
#[unsafe(no_mangle)]
pub extern "C" fn srpo_options_default() -> SrpoOptions {
    let d = ClientOptions::default();
    SrpoOptions {
        timeout_ns: d.timeout.as_nanos() as u64,
        connect_timeout_ns: d.connect_timeout.as_nanos() as u64,
        wait: d.wait as u32,
        block_spin_ns: d.block_spin.as_nanos() as u64,
        expect_obs_dim: 0,
        expect_act_dim: 0,
        domain: std::ptr::null(),
        iox_root: std::ptr::null(),
    }
}

/// Connects to the server of `service`, waiting up to `options->connect_timeout_ns` for one
/// to appear. On success `*out` is the handle (free it with [`srpo_client_close`]); on failure
/// `*out` is NULL.
///
/// # Safety
/// `service` is a NUL-terminated string; `options` is NULL (the defaults) or points to an
/// `SrpoOptions` whose strings are NULL or NUL-terminated; `out` is writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srpo_client_connect(
    service: *const c_char,
    options: *const SrpoOptions,
    out: *mut *mut SrpoClient,
) -> SrpoCode {
    guard(|| {
        // SAFETY: `out` is writable by the contract; `as_mut` checks NULL
        let out = unsafe { out.as_mut() }.ok_or_else(|| invalid("out is NULL"))?;
        *out = std::ptr::null_mut();
        // SAFETY: NUL-terminated by the contract
        let service =
            unsafe { opt_str(service, "service") }?.ok_or_else(|| invalid("service is NULL"))?;
        // SAFETY: NULL or a valid SrpoOptions by the contract
        let o = unsafe { options.as_ref() }
            .copied()
            .unwrap_or_else(|| srpo_options_default());
        let wait = WaitMode::from_u32(o.wait).ok_or_else(|| {
            invalid(format!(
                "wait mode {} is neither SRPO_WAIT_SPIN nor SRPO_WAIT_BLOCK",
                o.wait
            ))
        })?;
        let opts = ClientOptions {
            timeout: Duration::from_nanos(o.timeout_ns),
            connect_timeout: Duration::from_nanos(o.connect_timeout_ns),
            wait,
            block_spin: Duration::from_nanos(o.block_spin_ns),
            expect_dims: (o.expect_obs_dim != 0 || o.expect_act_dim != 0)
                .then_some((o.expect_obs_dim as usize, o.expect_act_dim as usize)),
            // SAFETY: NULL or NUL-terminated by the contract
            domain: unsafe { opt_str(o.domain, "options.domain") }?,
            // SAFETY: NULL or NUL-terminated by the contract
            iox_root: unsafe { opt_str(o.iox_root, "options.iox_root") }?.map(PathBuf::from),
            // the C ABI's clients always take targeted wake-ups
            ..ClientOptions::default()
        };
        let inner = PolicyClient::connect(&service, &opts)?;
        *out = Box::into_raw(Box::new(SrpoClient {
            inner,
            owner: std::thread::current().id(),
        }));
        Ok(())
    })
}

/// Closes a client and frees it; NULL is ignored. Must be called on the thread that connected
/// it (elsewhere the handle is leaked rather than touched from the wrong thread).
///
/// # Safety
/// `client` is NULL or a handle from [`srpo_client_connect`], not used after this call.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srpo_client_close(client: *mut SrpoClient) {
    if client.is_null() {
        return;
    }
    // SAFETY: a live handle by the contract
    let code = guard(|| unsafe { handle(client) }.map(|_| ()));
    if code == SrpoCode::Ok {
        // SAFETY: created by Box::into_raw in srpo_client_connect, closed once by the contract
        let boxed = unsafe { Box::from_raw(client) };
        let _ = catch_unwind(AssertUnwindSafe(move || drop(boxed)));
    }
}

/// Observation width of the client's service (0 for NULL).
///
/// # Safety
/// `client` is NULL or a live handle.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srpo_client_obs_dim(client: *const SrpoClient) -> u32 {
    // SAFETY: NULL or a live handle by the contract
    unsafe { client.as_ref() }.map_or(0, |c| c.inner.obs_dim() as u32)
}

/// Action width of the client's service (0 for NULL).
///
/// # Safety
/// `client` is NULL or a live handle.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srpo_client_act_dim(client: *const SrpoClient) -> u32 {
    // SAFETY: NULL or a live handle by the contract
    unsafe { client.as_ref() }.map_or(0, |c| c.inner.act_dim() as u32)
}

/// The action for one observation (`obs_len` must be the service's obs_dim) into `action`
/// (at least act_dim values). `answer` (may be NULL) receives the model version and dims.
/// With `deadline_unix_ns` non-zero, the server refuses to compute after that instant
/// (`SRPO_CODE_REJECTED`, `SRPO_REJECTED_DEADLINE_EXPIRED`); see [`srpo_unix_now_ns`].
///
/// # Safety
/// `client` is a live handle; `obs` points to `obs_len` floats and `action` to `action_len`
/// writable floats (either may be NULL with a length of 0); `answer` is NULL or writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srpo_client_act_with_deadline(
    client: *mut SrpoClient,
    obs: *const f32,
    obs_len: usize,
    deadline_unix_ns: u64,
    action: *mut f32,
    action_len: usize,
    answer: *mut SrpoAnswer,
) -> SrpoCode {
    guard(|| {
        // SAFETY: by the contract above
        let c = unsafe { handle(client) }?;
        // SAFETY: by the contract above
        let (obs, action) = unsafe {
            (
                values(obs, obs_len, "obs")?,
                values_mut(action, action_len, "action")?,
            )
        };
        let mut out = SrpoAnswer {
            obs_dim: c.inner.obs_dim() as u32,
            act_dim: c.inner.act_dim() as u32,
            count: 1,
            ..SrpoAnswer::default()
        };
        let result = c.inner.act_with_deadline(obs, deadline_unix_ns, action);
        finish(&result, &mut out);
        // SAFETY: NULL or writable by the contract
        unsafe { write_answer(answer, out) };
        result.map(|_| ()).map_err(Failure::from)
    })
}

/// The answer's fields from the client's result (the rejection's status too).
fn finish(result: &Result<client::Answer, ClientError>, out: &mut SrpoAnswer) {
    match result {
        Ok(a) => {
            out.model_version = a.model_version;
            out.seq = a.seq;
            out.server_ns = a.server_ns;
        }
        Err(ClientError::Rejected(status)) => out.rejected = *status as u32,
        Err(_) => {}
    }
}

/// [`srpo_client_act_with_deadline`] without a deadline.
///
/// # Safety
/// As [`srpo_client_act_with_deadline`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srpo_client_act(
    client: *mut SrpoClient,
    obs: *const f32,
    obs_len: usize,
    action: *mut f32,
    action_len: usize,
    answer: *mut SrpoAnswer,
) -> SrpoCode {
    // SAFETY: the same contract
    unsafe { srpo_client_act_with_deadline(client, obs, obs_len, 0, action, action_len, answer) }
}

/// The actions of up to 64 observations in one request: `obs` is row-major
/// `[count][obs_dim]` (`obs_len` = count × obs_dim), `actions` receives `[count][act_dim]`.
/// `answer->count` is the number of rows answered.
///
/// # Safety
/// As [`srpo_client_act_with_deadline`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srpo_client_act_batch(
    client: *mut SrpoClient,
    obs: *const f32,
    obs_len: usize,
    actions: *mut f32,
    actions_len: usize,
    answer: *mut SrpoAnswer,
) -> SrpoCode {
    guard(|| {
        // SAFETY: by the contract
        let c = unsafe { handle(client) }?;
        // SAFETY: by the contract
        let (obs, actions) = unsafe {
            (
                values(obs, obs_len, "obs")?,
                values_mut(actions, actions_len, "actions")?,
            )
        };
        let (o, a) = (c.inner.obs_dim(), c.inner.act_dim());
        let mut out = SrpoAnswer {
            obs_dim: o as u32,
            act_dim: a as u32,
            count: (obs.len() / o.max(1)) as u32,
            ..SrpoAnswer::default()
        };
        let result = c.inner.act_batch(obs, actions);
        finish(&result, &mut out);
        // SAFETY: NULL or writable by the contract
        unsafe { write_answer(answer, out) };
        result.map(|_| ()).map_err(Failure::from)
    })
}

/// The server's status (model version, dims, uptime, counters, service-time percentiles)
/// into `*out`.
///
/// # Safety
/// `client` is a live handle; `out` is writable.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn srpo_client_status(
    client: *mut SrpoClient,
    out: *mut ServerStatus,
) -> SrpoCode {
    guard(|| {
        // SAFETY: by the contract
        let c = unsafe { handle(client) }?;
        // SAFETY: writable by the contract; `as_mut` checks NULL
        let out = unsafe { out.as_mut() }.ok_or_else(|| invalid("out is NULL"))?;
        *out = c.inner.status()?;
        Ok(())
    })
}

/// Why the last failing call on this thread failed (an empty string before any failure).
/// Valid until the next failing call on this thread.
#[unsafe(no_mangle)]
pub extern "C" fn srpo_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// The name of a code (`"SRPO_CODE_TIMEOUT"`), or `"SRPO_CODE_UNKNOWN"`.
#[unsafe(no_mangle)]
pub extern "C" fn srpo_code_name(code: i32) -> *const c_char {
    let name: &CStr = match code {
        0 => c"SRPO_CODE_OK",
        1 => c"SRPO_CODE_TIMEOUT",
        2 => c"SRPO_CODE_SERVER_GONE",
        3 => c"SRPO_CODE_DIM_MISMATCH",
        4 => c"SRPO_CODE_REJECTED",
        5 => c"SRPO_CODE_PROTOCOL",
        6 => c"SRPO_CODE_CONTROL",
        7 => c"SRPO_CODE_IPC",
        8 => c"SRPO_CODE_INVALID_ARGUMENT",
        9 => c"SRPO_CODE_WRONG_THREAD",
        10 => c"SRPO_CODE_PANIC",
        _ => c"SRPO_CODE_UNKNOWN",
    };
    name.as_ptr()
}

/// Nanoseconds since the Unix epoch, the clock deadlines are on.
#[unsafe(no_mangle)]
pub extern "C" fn srpo_unix_now_ns() -> u64 {
    srpo_wire::unix_now_ns()
}

/// The library's version (`"0.1.0"`).
#[unsafe(no_mangle)]
pub extern "C" fn srpo_client_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn last_error() -> String {
        // SAFETY: srpo_last_error returns a NUL-terminated string owned by this thread
        unsafe { CStr::from_ptr(srpo_last_error()) }
            .to_string_lossy()
            .into_owned()
    }

    /// Bad arguments are codes with a message, never a crash.
    #[test]
    fn null_and_bad_arguments_are_codes_and_messages() {
        let mut out: *mut SrpoClient = std::ptr::dangling_mut();
        // SAFETY: every pointer is NULL or valid
        let code = unsafe { srpo_client_connect(std::ptr::null(), std::ptr::null(), &mut out) };
        assert_eq!(code, SrpoCode::InvalidArgument);
        assert!(out.is_null());
        assert_eq!(last_error(), "service is NULL");
        let mut opts = srpo_options_default();
        opts.wait = 7;
        // SAFETY: as above
        let code = unsafe { srpo_client_connect(c"x".as_ptr(), &opts, &mut out) };
        assert_eq!(code, SrpoCode::InvalidArgument);
        assert!(last_error().contains("wait mode 7"), "{}", last_error());
        let mut action = [0.0f32; 2];
        // SAFETY: a NULL client is refused before anything is read
        let code = unsafe {
            srpo_client_act(
                std::ptr::null_mut(),
                std::ptr::null(),
                0,
                action.as_mut_ptr(),
                2,
                std::ptr::null_mut(),
            )
        };
        assert_eq!(code, SrpoCode::InvalidArgument);
        assert_eq!(last_error(), "client is NULL");
        // SAFETY: NULL is ignored
        unsafe { srpo_client_close(std::ptr::null_mut()) };
    }

    /// No server: ServerGone after the connect timeout, with the service in the message.
    #[test]
    fn connecting_to_no_server_is_server_gone() {
        let dir = std::env::temp_dir().join(format!("srpo-ffi-{}", std::process::id()));
        let root = CString::new(dir.display().to_string()).unwrap_or_default();
        let mut opts = srpo_options_default();
        opts.connect_timeout_ns = 50_000_000;
        // a domain of this process alone: its leftovers are removed below
        let domain = format!("ffitest{}", std::process::id());
        let domain_c = CString::new(domain.as_str()).unwrap_or_default();
        opts.domain = domain_c.as_ptr();
        opts.iox_root = root.as_ptr();
        let mut out = std::ptr::null_mut();
        // SAFETY: valid strings and out pointer
        let code = unsafe { srpo_client_connect(c"nobody/here".as_ptr(), &opts, &mut out) };
        assert_eq!(code, SrpoCode::ServerGone, "{}", last_error());
        assert!(last_error().contains("nobody/here"), "{}", last_error());
        let _ = std::fs::remove_dir_all(dir);
        // iceoryx2 keeps the domain's management segment after its last process
        if let Ok(config) = srpo_wire::iceoryx_config(Some(&domain), None) {
            let _ = srpo_wire::leftovers::remove_domain_shm(&config);
        }
    }

    /// The header's constants are the wire's values.
    #[test]
    fn constants_are_the_wire_values() {
        use client::Status;
        assert_eq!(SRPO_WAIT_SPIN, WaitMode::Spin as u32);
        assert_eq!(SRPO_WAIT_BLOCK, WaitMode::Block as u32);
        for (c, s) in [
            (SRPO_REJECTED_NONE, Status::Ok),
            (SRPO_REJECTED_BAD_PROTOCOL, Status::BadProtocol),
            (SRPO_REJECTED_WRONG_OBS_LEN, Status::WrongObsLen),
            (SRPO_REJECTED_NON_FINITE, Status::NonFinite),
            (SRPO_REJECTED_DEADLINE_EXPIRED, Status::DeadlineExpired),
            (SRPO_REJECTED_INTERNAL, Status::Internal),
        ] {
            assert_eq!(c, s as u32, "{s:?}");
        }
        assert_eq!(
            Status::ALL.len(),
            6,
            "a new status needs its SRPO_REJECTED_ constant"
        );
    }

    /// Every code has its C name (the header's enumerator).
    #[test]
    fn code_names_match_the_enum() {
        for (code, name) in [
            (SrpoCode::Ok, "SRPO_CODE_OK"),
            (SrpoCode::ServerGone, "SRPO_CODE_SERVER_GONE"),
            (SrpoCode::Panic, "SRPO_CODE_PANIC"),
        ] {
            // SAFETY: static NUL-terminated names
            let got = unsafe { CStr::from_ptr(srpo_code_name(code as i32)) };
            assert_eq!(got.to_str().ok(), Some(name));
        }
        // SAFETY: as above
        let unknown = unsafe { CStr::from_ptr(srpo_code_name(99)) };
        assert_eq!(unknown.to_str().ok(), Some("SRPO_CODE_UNKNOWN"));
    }
}
