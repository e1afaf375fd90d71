//! Counters and the service-time histogram, reported in the log and over the status service.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use srpo_wire::Status;

/// Server-side counters since start.
#[derive(Debug)]
pub struct Stats {
    started: Instant,
    /// Requests answered, any status.
    pub requests: u64,
    errors: [u64; 6],
    service_ns: Histogram<u64>,
    last_report: Instant,
    requests_at_last_report: u64,
}

impl Default for Stats {
    fn default() -> Self {
        Self::new()
    }
}

impl Stats {
    /// Empty counters, starting now.
    pub fn new() -> Self {
        let now = Instant::now();
        Stats {
            started: now,
            requests: 0,
            errors: [0; 6],
            // 1 ns .. 60 s at 3 significant digits
            service_ns: Histogram::new_with_bounds(1, 60_000_000_000, 3)
                .expect("constant histogram bounds are valid"),
            last_report: now,
            requests_at_last_report: 0,
        }
    }

    /// Counts one answered request.
    pub fn record(&mut self, status: Status, service_ns: u64) {
        self.requests += 1;
        if status != Status::Ok {
            let i = (status as u32 as usize).min(self.errors.len() - 1);
            self.errors[i] += 1;
        }
        self.service_ns.saturating_record(service_ns.max(1));
    }

    /// Errors of one kind.
    pub fn errors(&self, status: Status) -> u64 {
        self.errors[(status as u32 as usize).min(self.errors.len() - 1)]
    }

    /// All error answers.
    pub fn total_errors(&self) -> u64 {
        self.errors[1..].iter().sum()
    }

    /// Service-time quantile in ns (0 before any request).
    pub fn quantile_ns(&self, q: f64) -> u64 {
        self.service_ns.value_at_quantile(q)
    }

    /// Time since start.
    pub fn uptime(&self) -> Duration {
        self.started.elapsed()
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
        let n = self.requests - self.requests_at_last_report;
        tracing::info!(
            requests = self.requests,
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
        self.requests_at_last_report = self.requests;
    }
}
