//! What every kind of request goes through, whichever way it arrived (request-response,
//! batched request, stream sample): the checks, then the actor, then a check of its output.

use srpo_wire::{PROTOCOL_VERSION, Status, unix_now_ns};

use crate::actor::Actor;

/// Checks a request of `count` observations (`obs` holds `count × obs_dim` values) before
/// the actor sees it.
pub(crate) fn validate(
    protocol: u32,
    obs: &[f32],
    count: usize,
    obs_dim: usize,
    deadline_unix_ns: u64,
) -> Result<(), Status> {
    if protocol != PROTOCOL_VERSION {
        Err(Status::BadProtocol)
    } else if count == 0 || obs.len() != count * obs_dim {
        Err(Status::WrongObsLen)
    } else if !obs.iter().all(|v| v.is_finite()) {
        Err(Status::NonFinite)
    } else if deadline_unix_ns != 0 && unix_now_ns() > deadline_unix_ns {
        Err(Status::DeadlineExpired)
    } else {
        Ok(())
    }
}

/// Computes the actions of validated observations into `actions` (`count × act_dim`).
pub(crate) fn compute(actor: &Actor, obs: &[f32], actions: &mut [f32], seq: u64) -> Status {
    match actor.act_batch(obs, actions) {
        Ok(()) if actions.iter().all(|v| v.is_finite()) => Status::Ok,
        // finite but huge inputs (say 3e38) overflow inside the network: a NaN action must
        // never reach a motor as an answer
        Ok(()) => {
            actions.fill(0.0);
            Status::NonFinite
        }
        // sizes were checked: this is a bug, reported and survived
        Err(e) => {
            tracing::error!(seq, error = %e, "computing the action failed");
            Status::Internal
        }
    }
}
