//! Streaming mode (publish-subscribe) and batched requests.
//!
//! Streaming: a state estimator publishes [`ObservationHeader`] + `count × obs_dim` floats on
//! the observation topic; the server publishes [`ActionHeader`] + `count × act_dim` floats on
//! the action topic with the same source id and sequence number. Nobody asks: a motor driver
//! subscribes to actions. Several sources share one topic, kept apart by `source_id`. A late
//! subscriber is sent the last action of every source (flag [`ACTION_REPLAY`]).
//!
//! Batched requests: the request-response service `NAME/batch` takes a [`BatchHeader`] and
//! `count × obs_dim` floats and answers a [`BatchResponseHeader`] and `count × act_dim` floats,
//! one batched evaluation for up to [`MAX_BATCH`] observations.

use iceoryx2::prelude::*;

/// Most observations one batched request or one observation sample carries.
pub const MAX_BATCH: usize = 64;

/// [`ActionHeader::flags`]: the sample is a replay of the source's last action for a
/// subscriber that joined late, not a new answer.
pub const ACTION_REPLAY: u32 = 1;

/// User header of an observation sample; `count × obs_dim` floats follow.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("srpo.ObservationHeader.v1")]
#[repr(C)]
pub struct ObservationHeader {
    /// Must be [`crate::PROTOCOL_VERSION`].
    pub protocol: u32,
    /// Observations in the payload, 1 to [`MAX_BATCH`].
    pub count: u32,
    /// Who published it (an estimator, a robot of a fleet): echoed in the action.
    pub source_id: u64,
    /// The source's sequence number: echoed in the action.
    pub seq: u64,
    /// When the source took the observation, ns since the Unix epoch: echoed.
    pub timestamp_unix_ns: u64,
}

/// User header of an action sample; `count × act_dim` floats follow (none on an error).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("srpo.ActionHeader.v1")]
#[repr(C)]
pub struct ActionHeader {
    /// The observation's source.
    pub source_id: u64,
    /// The observation's sequence number.
    pub seq: u64,
    /// The observation's timestamp.
    pub timestamp_unix_ns: u64,
    /// Version of the model that computed the actions (0 if none did).
    pub model_version: u64,
    /// Server-side time from receiving the observation to publishing the action, ns.
    pub server_ns: u64,
    /// A [`crate::Status`] code.
    pub status: u32,
    /// Actions in the payload.
    pub count: u32,
    /// Width of one action.
    pub act_dim: u32,
    /// [`ACTION_REPLAY`] or 0.
    pub flags: u32,
}

/// User header of a batched request; `count × obs_dim` floats follow.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("srpo.BatchHeader.v1")]
#[repr(C)]
pub struct BatchHeader {
    /// Must be [`crate::PROTOCOL_VERSION`].
    pub protocol: u32,
    /// Observations in the payload, 1 to [`MAX_BATCH`].
    pub count: u32,
    /// Client-chosen sequence number, echoed.
    pub seq: u64,
    /// Absolute deadline, ns since the Unix epoch; 0: none.
    pub deadline_unix_ns: u64,
}

/// User header of a batched answer; `count × act_dim` floats follow (none on an error).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("srpo.BatchResponseHeader.v1")]
#[repr(C)]
pub struct BatchResponseHeader {
    /// The request's sequence number.
    pub seq: u64,
    /// Version of the model that computed the actions (0 if none did).
    pub model_version: u64,
    /// Server-side time from receive to send, ns.
    pub compute_ns: u64,
    /// A [`crate::Status`] code.
    pub status: u32,
    /// Actions in the payload.
    pub count: u32,
}

/// The iceoryx2 services of a stream: the two topics and the events that wake a blocking
/// server (`OBS/wake`) and blocking subscribers (`ACTIONS/wake`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamNames {
    /// Observation topic.
    pub obs: String,
    /// Action topic.
    pub actions: String,
    /// Event: publishers wake a blocking server.
    pub obs_wake: String,
    /// Event: the server wakes blocking subscribers.
    pub actions_wake: String,
}

impl StreamNames {
    /// The names for the two topics.
    pub fn new(obs: &str, actions: &str) -> Self {
        StreamNames {
            obs: obs.to_string(),
            actions: actions.to_string(),
            obs_wake: Self::wake(obs),
            actions_wake: Self::wake(actions),
        }
    }

    /// The event that wakes the readers of `topic`.
    pub fn wake(topic: &str) -> String {
        format!("{topic}/wake")
    }

    /// The default topics of a server called `base`: `base/obs` and `base/actions`.
    pub fn for_service(base: &str) -> Self {
        Self::new(&format!("{base}/obs"), &format!("{base}/actions"))
    }
}

#[cfg(test)]
mod tests {
    use std::mem::{align_of, offset_of, size_of};

    use super::*;

    /// The Python ctypes mirror depends on these exact layouts.
    #[test]
    fn layouts_are_pinned() {
        assert_eq!(
            (
                size_of::<ObservationHeader>(),
                align_of::<ObservationHeader>()
            ),
            (32, 8)
        );
        assert_eq!(offset_of!(ObservationHeader, source_id), 8);
        assert_eq!(offset_of!(ObservationHeader, timestamp_unix_ns), 24);
        assert_eq!(
            (size_of::<ActionHeader>(), align_of::<ActionHeader>()),
            (56, 8)
        );
        assert_eq!(offset_of!(ActionHeader, status), 40);
        assert_eq!(offset_of!(ActionHeader, flags), 52);
        assert_eq!(
            (size_of::<BatchHeader>(), align_of::<BatchHeader>()),
            (24, 8)
        );
        assert_eq!(
            (
                size_of::<BatchResponseHeader>(),
                align_of::<BatchResponseHeader>()
            ),
            (32, 8)
        );
    }
}
