//! Counters and the service-time histogram, reported in the log, over the status service and
//! on the metrics endpoint.
//!
//! The serving thread is the only writer. What the metrics endpoint reads lives in
//! [`Counters`], relaxed atomics it adds to (a few nanoseconds a request, no lock), so a scrape
//! never waits for the serving thread nor makes it wait. The percentiles of the status service
//! come from an HDR histogram only the serving thread touches.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use hdrhistogram::Histogram;
use srpo_wire::Status;

/// How a request arrived.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RequestKind {
    /// One observation, request-response.
    Single,
    /// Up to `MAX_BATCH` observations, request-response on `SERVICE/batch`.
    Batch,
    /// An observation sample of the stream mode's topic.
    Stream,
}

impl RequestKind {
    /// Every kind, in the order of their counters.
    pub const ALL: [RequestKind; 3] =
        [RequestKind::Single, RequestKind::Batch, RequestKind::Stream];

    /// The kind's label value on the metrics endpoint.
    pub fn name(self) -> &'static str {
        match self {
            RequestKind::Single => "single",
            RequestKind::Batch => "batch",
            RequestKind::Stream => "stream",
        }
    }
}

/// Upper bounds of the service-time histogram's buckets, ns: 1 µs to 1 s, so SRPO's forward
/// (µs) and the diffusion samplers (ms) both fall inside.
pub const SERVICE_BUCKETS_NS: [u64; 16] = [
    1_000,
    2_000,
    5_000,
    10_000,
    20_000,
    50_000,
    100_000,
    200_000,
    500_000,
    1_000_000,
    2_000_000,
    5_000_000,
    10_000_000,
    50_000_000,
    100_000_000,
    1_000_000_000,
];

const STATUSES: usize = Status::ALL.len();

/// Counters since start that other threads read (the metrics endpoint); the serving thread
/// writes them.
#[derive(Debug)]
pub struct Counters {
    started: Instant,
    started_unix_s: f64,
    /// Answers by request kind and status.
    answers: [[AtomicU64; STATUSES]; 3],
    /// Observations carried by the answered requests, by kind.
    observations: [AtomicU64; 3],
    /// Service times, one count per bucket of [`SERVICE_BUCKETS_NS`] plus one above the last.
    service_buckets: [AtomicU64; SERVICE_BUCKETS_NS.len() + 1],
    service_sum_ns: AtomicU64,
    clients: AtomicU64,
    stream_full_drains: AtomicU64,
    stream_publish_failures: AtomicU64,
}

impl Default for Counters {
    fn default() -> Self {
        Self::new()
    }
}

impl Counters {
    /// Zero counters, starting now.
    pub fn new() -> Self {
        Counters {
            started: Instant::now(),
            started_unix_s: SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map_or(0.0, |d| d.as_secs_f64()),
            answers: Default::default(),
            observations: Default::default(),
            service_buckets: Default::default(),
            service_sum_ns: AtomicU64::new(0),
            clients: AtomicU64::new(0),
            stream_full_drains: AtomicU64::new(0),
            stream_publish_failures: AtomicU64::new(0),
        }
    }

    fn add(counter: &AtomicU64, n: u64) {
        counter.fetch_add(n, Ordering::Relaxed);
    }

    /// Answers of `kind` with `status`.
    pub fn answers(&self, kind: RequestKind, status: Status) -> u64 {
        self.answers[kind as usize][status_index(status)].load(Ordering::Relaxed)
    }

    /// Observations carried by answered requests of `kind`.
    pub fn observations(&self, kind: RequestKind) -> u64 {
        self.observations[kind as usize].load(Ordering::Relaxed)
    }

    /// Service-time histogram: per-bucket counts (the last one above every bound), and the
    /// sum of all service times in ns.
    pub fn service_times(&self) -> ([u64; SERVICE_BUCKETS_NS.len() + 1], u64) {
        let buckets = std::array::from_fn(|i| self.service_buckets[i].load(Ordering::Relaxed));
        (buckets, self.service_sum_ns.load(Ordering::Relaxed))
    }

    /// Clients connected at the last housekeeping tick.
    pub fn clients(&self) -> u64 {
        self.clients.load(Ordering::Relaxed)
    }

    /// Notes the number of connected clients.
    pub fn set_clients(&self, n: usize) {
        self.clients.store(n as u64, Ordering::Relaxed);
    }

    /// Drains of the stream's observation queue that found it full: publishers were being
    /// held back (backpressure) until the server caught up.
    pub fn stream_full_drains(&self) -> u64 {
        self.stream_full_drains.load(Ordering::Relaxed)
    }

    /// Counts a drain that found the observation queue full.
    pub fn count_stream_full_drain(&self) {
        Self::add(&self.stream_full_drains, 1);
    }

    /// Actions the stream could not publish (no sample to loan, or the send failed).
    pub fn stream_publish_failures(&self) -> u64 {
        self.stream_publish_failures.load(Ordering::Relaxed)
    }

    /// Counts an action the stream could not publish.
    pub fn count_stream_publish_failure(&self) {
        Self::add(&self.stream_publish_failures, 1);
    }

    /// Seconds since the Unix epoch when the server started.
    pub fn started_unix_s(&self) -> f64 {
        self.started_unix_s
    }
}

fn status_index(status: Status) -> usize {
    (status as u32 as usize).min(STATUSES - 1)
}

/// The serving thread's statistics: the shared [`Counters`] and the service-time percentiles.
#[derive(Debug)]
pub struct Stats {
    counters: Arc<Counters>,
    service_ns: Histogram<u64>,
    last_report: Instant,
    requests_at_last_report: u64,
}

impl Default for Stats {
    fn default() -> Self {
        Self::new(Arc::new(Counters::new()))
    }
}

impl Stats {
    /// Statistics that count into `counters`.
    pub fn new(counters: Arc<Counters>) -> Self {
        Stats {
            counters,
            // 1 ns .. 60 s at 3 significant digits
            service_ns: Histogram::new_with_bounds(1, 60_000_000_000, 3)
                .expect("constant histogram bounds are valid"),
            last_report: Instant::now(),
            requests_at_last_report: 0,
        }
    }

    /// The shared counters.
    pub fn counters(&self) -> &Arc<Counters> {
        &self.counters
    }

    /// Counts one answered request of `kind` carrying `observations`.
    pub fn record(
        &mut self,
        kind: RequestKind,
        status: Status,
        observations: usize,
        service_ns: u64,
    ) {
        let c = &*self.counters;
        Counters::add(&c.answers[kind as usize][status_index(status)], 1);
        Counters::add(&c.observations[kind as usize], observations as u64);
        let bucket = SERVICE_BUCKETS_NS.partition_point(|&bound| bound < service_ns);
        Counters::add(&c.service_buckets[bucket], 1);
        Counters::add(&c.service_sum_ns, service_ns);
        self.service_ns.saturating_record(service_ns.max(1));
    }

    /// Requests answered, any kind and status.
    pub fn requests(&self) -> u64 {
        RequestKind::ALL
            .iter()
            .flat_map(|&k| Status::ALL.map(|s| self.counters.answers(k, s)))
            .sum()
    }

    /// Error answers with `status`, any kind.
    pub fn errors(&self, status: Status) -> u64 {
        RequestKind::ALL
            .iter()
            .map(|&k| self.counters.answers(k, status))
            .sum()
    }

    /// All error answers.
    pub fn total_errors(&self) -> u64 {
        Status::ALL[1..].iter().map(|&s| self.errors(s)).sum()
    }

    /// Service-time quantile in ns (0 before any request).
    pub fn quantile_ns(&self, q: f64) -> u64 {
        self.service_ns.value_at_quantile(q)
    }

    /// Time since start.
    pub fn uptime(&self) -> Duration {
        self.counters.started.elapsed()
    }

    /// Logs a report line if `interval` has passed since the last one.
    pub fn maybe_report(
        &mut self,
        interval: Duration,
        model_version: u64,
        clients: usize,
        reload: &crate::registry::Registry,
    ) {
        let elapsed = self.last_report.elapsed();
        if elapsed < interval {
            return;
        }
        let requests = self.requests();
        let n = requests - self.requests_at_last_report;
        tracing::info!(
            requests,
            rate_per_s = (n as f64 / elapsed.as_secs_f64()).round(),
            errors = self.total_errors(),
            bad_protocol = self.errors(Status::BadProtocol),
            wrong_obs_len = self.errors(Status::WrongObsLen),
            non_finite = self.errors(Status::NonFinite),
            deadline_expired = self.errors(Status::DeadlineExpired),
            p50_us = self.quantile_ns(0.5) as f64 / 1e3,
            p99_us = self.quantile_ns(0.99) as f64 / 1e3,
            p999_us = self.quantile_ns(0.999) as f64 / 1e3,
            model_version,
            clients,
            swaps = reload.swaps(),
            rejected_files = ?reload
                .rejected_by_reason()
                .into_iter()
                .map(|(kind, n)| (kind.name(), n))
                .collect::<BTreeMap<_, _>>(),
            last_swap_ms = reload.last_swap_ns() as f64 / 1e6,
            "stats"
        );
        self.last_report = Instant::now();
        self.requests_at_last_report = requests;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each answer lands in one kind × status cell and one service-time bucket (bounds
    /// inclusive, as Prometheus' `le`).
    #[test]
    fn answers_are_counted_by_kind_status_and_bucket() {
        let mut s = Stats::default();
        s.record(RequestKind::Single, Status::Ok, 1, 1_000);
        s.record(RequestKind::Single, Status::Ok, 1, 1_001);
        s.record(RequestKind::Batch, Status::Ok, 64, 3_000);
        s.record(RequestKind::Stream, Status::NonFinite, 2, 5_000_000_000);
        let c = s.counters();
        assert_eq!(c.answers(RequestKind::Single, Status::Ok), 2);
        assert_eq!(c.answers(RequestKind::Batch, Status::Ok), 1);
        assert_eq!(c.answers(RequestKind::Stream, Status::NonFinite), 1);
        assert_eq!(c.answers(RequestKind::Stream, Status::Ok), 0);
        assert_eq!(c.observations(RequestKind::Batch), 64);
        assert_eq!(s.requests(), 4);
        assert_eq!(s.total_errors(), 1);
        assert_eq!(s.errors(Status::NonFinite), 1);
        let (buckets, sum) = c.service_times();
        assert_eq!(buckets[0], 1, "1 µs is inside the 1 µs bucket");
        assert_eq!(buckets[1], 1, "1.001 µs is in the 2 µs bucket");
        assert_eq!(buckets[2], 1, "3 µs is in the 5 µs bucket");
        assert_eq!(
            buckets[SERVICE_BUCKETS_NS.len()],
            1,
            "5 s is above every bound"
        );
        assert_eq!(sum, 1_000 + 1_001 + 3_000 + 5_000_000_000);
    }
}
