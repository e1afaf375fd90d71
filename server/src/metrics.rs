//! The Prometheus endpoint (`--metrics-addr`): a thread of its own answers `GET /metrics` in
//! the text exposition format, from what the serving path already keeps — the relaxed
//! atomics of [`Counters`] and the registry's counters — so a scrape never waits for the
//! serving thread and never makes it wait. The only lock a scrape takes is the registry's
//! map of rejected files by reason, which the reload thread holds just as briefly.
//!
//! The format is written by the `prometheus` crate's `TextEncoder` (classic text format
//! 0.0.4, which every Prometheus and `promtool check metrics` read), from metric families
//! built at scrape time.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use prometheus::proto::{
    Bucket, Counter, Gauge, Histogram, LabelPair, Metric, MetricFamily, MetricType,
};
use srpo_wire::Status;

use crate::ServeError;
use crate::registry::{Registry, RejectKind};
use crate::stats::{Counters, RequestKind, SERVICE_BUCKETS_NS};

/// What a scrape reads.
#[derive(Debug, Clone)]
pub struct Sources {
    /// The serving path's counters.
    pub counters: Arc<Counters>,
    /// The served model and the directory's counters.
    pub registry: Arc<Registry>,
    /// Constant labels of `srpo_server_info`: (name, value).
    pub info: Vec<(&'static str, String)>,
}

/// How often the endpoint thread looks at the stop flag while no scrape arrives.
const STOP_POLL: Duration = Duration::from_millis(100);

/// The bound endpoint; its thread answers scrapes until the stop flag is set.
#[derive(Debug)]
pub struct Endpoint {
    /// The address it listens on (the real port when `:0` was asked for).
    pub addr: SocketAddr,
    /// The thread answering scrapes.
    pub thread: JoinHandle<()>,
}

/// Binds `addr` (an error if it is taken, so the server does not start half-configured) and
/// starts the thread that answers scrapes from `sources` until `stop` is set.
pub fn spawn(
    addr: SocketAddr,
    sources: Sources,
    stop: Arc<AtomicBool>,
) -> Result<Endpoint, ServeError> {
    let server = tiny_http::Server::http(addr)
        .map_err(|e| ServeError::Config(format!("metrics endpoint {addr}: {e}")))?;
    let addr = server
        .server_addr()
        .to_ip()
        .ok_or_else(|| ServeError::Config(format!("metrics endpoint {addr}: not an IP socket")))?;
    let thread = std::thread::Builder::new()
        .name("srpo-metrics".into())
        .spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                match server.recv_timeout(STOP_POLL) {
                    Ok(Some(request)) => answer(request, &sources),
                    Ok(None) => {}
                    Err(e) => {
                        tracing::warn!(error = %e, "metrics endpoint: receiving a request failed");
                        std::thread::sleep(STOP_POLL);
                    }
                }
            }
        })
        .map_err(|e| ServeError::Config(format!("starting the metrics thread: {e}")))?;
    Ok(Endpoint { addr, thread })
}

fn answer(request: tiny_http::Request, sources: &Sources) {
    let get = matches!(
        request.method(),
        tiny_http::Method::Get | tiny_http::Method::Head
    );
    let path = request.url().split('?').next().unwrap_or_default();
    let response = match (get, path) {
        (true, "/metrics") => match exposition(sources) {
            Ok(text) => text_response(200, text, prometheus::TEXT_FORMAT),
            Err(e) => {
                tracing::error!(error = %e, "encoding the metrics failed");
                text_response(
                    500,
                    format!("encoding the metrics failed: {e}\n"),
                    "text/plain",
                )
            }
        },
        (true, "/") => text_response(
            200,
            "srpo-server: metrics at /metrics\n".into(),
            "text/plain",
        ),
        (true, _) => text_response(
            404,
            "not found; metrics are at /metrics\n".into(),
            "text/plain",
        ),
        (false, _) => text_response(405, "only GET\n".into(), "text/plain"),
    };
    if let Err(e) = request.respond(response) {
        tracing::debug!(error = %e, "metrics endpoint: the scraper went away");
    }
}

fn text_response(
    code: u16,
    body: String,
    content_type: &str,
) -> tiny_http::Response<std::io::Cursor<Vec<u8>>> {
    let mut r = tiny_http::Response::from_string(body).with_status_code(code);
    if let Ok(h) = tiny_http::Header::from_bytes("Content-Type", content_type) {
        r = r.with_header(h);
    }
    r
}

/// The metrics in the text exposition format.
pub fn exposition(sources: &Sources) -> Result<String, prometheus::Error> {
    prometheus::TextEncoder::new().encode_to_string(&families(sources))
}

fn labels(pairs: &[(&str, &str)]) -> Vec<LabelPair> {
    pairs
        .iter()
        .map(|(name, value)| {
            let mut l = LabelPair::default();
            l.set_name((*name).into());
            l.set_value((*value).into());
            l
        })
        .collect()
}

fn counter(label_pairs: &[(&str, &str)], value: u64) -> Metric {
    let mut c = Counter::default();
    c.set_value(value as f64);
    let mut m = Metric::from_label(labels(label_pairs));
    m.set_counter(c);
    m
}

fn gauge(label_pairs: &[(&str, &str)], value: f64) -> Metric {
    let mut g = Gauge::default();
    g.set_value(value);
    let mut m = Metric::from_gauge(g);
    m.set_label(labels(label_pairs));
    m
}

fn family(name: &str, help: &str, kind: MetricType, metrics: Vec<Metric>) -> MetricFamily {
    let mut f = MetricFamily::default();
    f.set_name(name.into());
    f.set_help(help.into());
    f.set_field_type(kind);
    f.set_metric(metrics);
    f
}

fn service_time(counters: &Counters) -> Metric {
    let (per_bucket, sum_ns) = counters.service_times();
    let mut cumulative = 0;
    let buckets = SERVICE_BUCKETS_NS
        .iter()
        .zip(per_bucket)
        .map(|(&bound_ns, n)| {
            cumulative += n;
            let mut b = Bucket::default();
            b.set_upper_bound(bound_ns as f64 / 1e9);
            b.set_cumulative_count(cumulative);
            b
        })
        .collect();
    let mut h = Histogram::default();
    h.set_bucket(buckets);
    // the encoder adds the +Inf bucket from the count
    h.set_sample_count(per_bucket.iter().sum());
    h.set_sample_sum(sum_ns as f64 / 1e9);
    let mut m = Metric::default();
    m.set_histogram(h);
    m
}

fn families(s: &Sources) -> Vec<MetricFamily> {
    use MetricType::{COUNTER, GAUGE, HISTOGRAM};
    let c = &*s.counters;
    let served = s.registry.current();
    let answers = RequestKind::ALL
        .iter()
        .flat_map(|&kind| {
            Status::ALL.map(|status| {
                counter(
                    &[("kind", kind.name()), ("status", status.name())],
                    c.answers(kind, status),
                )
            })
        })
        .collect();
    let observations = RequestKind::ALL
        .iter()
        .map(|&kind| counter(&[("kind", kind.name())], c.observations(kind)))
        .collect();
    let rejected = s.registry.rejected_by_reason();
    let rejected = RejectKind::ALL
        .iter()
        .map(|&kind| {
            counter(
                &[("reason", kind.name())],
                rejected.get(&kind).copied().unwrap_or(0),
            )
        })
        .collect();
    let info: Vec<(&str, &str)> = s.info.iter().map(|(k, v)| (*k, v.as_str())).collect();
    vec![
        family(
            "srpo_requests_total",
            "Requests answered, by how they arrived (single, batch, stream) and the answer's status (ok or the error).",
            COUNTER,
            answers,
        ),
        family(
            "srpo_observations_total",
            "Observations carried by the answered requests (a batch carries up to 64).",
            COUNTER,
            observations,
        ),
        family(
            "srpo_service_time_seconds",
            "Time from taking a request off the queue to sending its answer.",
            HISTOGRAM,
            vec![service_time(c)],
        ),
        family(
            "srpo_model_version",
            "model_version of the model being served.",
            GAUGE,
            vec![gauge(&[], served.version as f64)],
        ),
        family(
            "srpo_model_swaps_total",
            "Model versions swapped in since start (reloads, pins, rollbacks).",
            COUNTER,
            vec![counter(&[], s.registry.swaps())],
        ),
        family(
            "srpo_model_last_swap_seconds",
            "Time the last swap took to prepare, off the request path.",
            GAUGE,
            vec![gauge(&[], s.registry.last_swap_ns() as f64 / 1e9)],
        ),
        family(
            "srpo_rejected_files_total",
            "Model files refused since start, by reason (each content counted once).",
            COUNTER,
            rejected,
        ),
        family(
            "srpo_connected_clients",
            "Request-response clients connected (at the last housekeeping tick, every 10 ms).",
            GAUGE,
            vec![gauge(&[], c.clients() as f64)],
        ),
        family(
            "srpo_stream_full_drains_total",
            "Stream mode: drains that found the observation queue full (publishers were held back until the server caught up).",
            COUNTER,
            vec![counter(&[], c.stream_full_drains())],
        ),
        family(
            "srpo_stream_publish_failures_total",
            "Stream mode: actions that could not be published.",
            COUNTER,
            vec![counter(&[], c.stream_publish_failures())],
        ),
        family(
            "srpo_server_start_time_seconds",
            "Start time of the server since the Unix epoch.",
            GAUGE,
            vec![gauge(&[], c.started_unix_s())],
        ),
        family(
            "srpo_server_info",
            "Constant 1, labelled with the server's service name, policy kind and wait mode.",
            GAUGE,
            vec![gauge(&info, 1.0)],
        ),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every family encodes, counters by kind and status are separate series, and the
    /// histogram's buckets are cumulative with a +Inf bucket equal to the count.
    #[test]
    fn the_exposition_holds_every_series() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let registry = crate::registry::tests::registry_with_one_model(dir.path());
        let counters = Arc::new(Counters::new());
        let mut stats = crate::stats::Stats::new(counters.clone());
        stats.record(RequestKind::Single, Status::Ok, 1, 1_500);
        stats.record(RequestKind::Single, Status::Ok, 1, 1_500);
        stats.record(RequestKind::Batch, Status::WrongObsLen, 3, 40_000);
        let sources = Sources {
            counters,
            registry: Arc::new(registry),
            info: vec![("service", "robot\"1".into())],
        };
        let text = exposition(&sources).unwrap_or_else(|e| panic!("{e}"));
        for line in [
            "srpo_requests_total{kind=\"single\",status=\"ok\"} 2",
            "srpo_requests_total{kind=\"batch\",status=\"wrong_obs_len\"} 1",
            "srpo_requests_total{kind=\"stream\",status=\"ok\"} 0",
            "srpo_observations_total{kind=\"batch\"} 3",
            "srpo_service_time_seconds_bucket{le=\"0.000001\"} 0",
            "srpo_service_time_seconds_bucket{le=\"0.000002\"} 2",
            "srpo_service_time_seconds_bucket{le=\"0.00005\"} 3",
            "srpo_service_time_seconds_bucket{le=\"+Inf\"} 3",
            "srpo_service_time_seconds_count 3",
            "srpo_model_version 1",
            "srpo_rejected_files_total{reason=\"checksum\"} 0",
            "srpo_server_info{service=\"robot\\\"1\"} 1",
        ] {
            assert!(
                text.lines().any(|l| l == line),
                "no line {line:?} in\n{text}"
            );
        }
    }
}
