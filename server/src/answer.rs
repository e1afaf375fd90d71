//! What every kind of request goes through, whichever way it arrived (request-response,
//! batched request, stream sample): the checks, then the actor, then a check of its output.

use srpo_wire::{PROTOCOL_VERSION, Status, unix_now_ns};

use crate::actor::Actor;

/// The header fields every request kind carries.
pub(crate) struct Request {
    pub protocol: u32,
    /// Observations in the payload.
    pub count: usize,
    /// 0: none.
    pub deadline_unix_ns: u64,
    pub seq: u64,
}

/// Checks `r` and its observations (`count × obs_dim` values), then computes the actions into
/// the front of `buf`, which has room for as many actions as a request may carry (one, or
/// `MAX_BATCH`). Returns the status and how many values of `buf` are the answer (0 unless
/// `Ok`).
pub(crate) fn answer(actor: &Actor, r: &Request, obs: &[f32], buf: &mut [f32]) -> (Status, usize) {
    let (obs_dim, act_dim) = (actor.obs_dim(), actor.act_dim());
    let status = if r.protocol != PROTOCOL_VERSION {
        Status::BadProtocol
    } else if r.count == 0 || r.count * act_dim > buf.len() || obs.len() != r.count * obs_dim {
        Status::WrongObsLen
    } else if !obs.iter().all(|v| v.is_finite()) {
        Status::NonFinite
    } else if r.deadline_unix_ns != 0 && unix_now_ns() > r.deadline_unix_ns {
        Status::DeadlineExpired
    } else {
        let actions = &mut buf[..r.count * act_dim];
        match actor.act_batch(obs, actions) {
            Ok(()) if actions.iter().all(|v| v.is_finite()) => {
                return (Status::Ok, actions.len());
            }
            // finite but huge inputs (say 3e38) overflow inside the network: a NaN action
            // must never reach a motor as an answer
            Ok(()) => Status::NonFinite,
            // sizes were checked: this is a bug, reported and survived
            Err(e) => {
                tracing::error!(seq = r.seq, error = %e, "computing the action failed");
                Status::Internal
            }
        }
    };
    (status, 0)
}

/// The item of a port's `receive`, or `None` (nothing waiting; a failure is logged).
pub(crate) fn received<T, E: std::fmt::Debug>(r: Result<Option<T>, E>, what: &str) -> Option<T> {
    match r {
        Ok(item) => item,
        Err(e) => {
            tracing::warn!(error = ?e, "receiving {what} failed");
            None
        }
    }
}
