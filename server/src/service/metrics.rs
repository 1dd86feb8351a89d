//! Prometheus metrics (prometheus-client) and their `/metrics` endpoint on its own port.
//! Labels are bounded: methods, gRPC codes, tasks, versions and a fixed set of frame-error
//! reasons.
use std::net::SocketAddr;
use std::sync::atomic::AtomicU64;
use std::sync::Arc;

use anyhow::Context;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::Registry;

use super::episodes::EpisodeStore;
use super::registry::LoadedModel;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RequestLabels {
    pub method: &'static str,
    pub code: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct MethodLabels {
    pub method: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ModelLabels {
    pub task: String,
    pub version: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ErrorLabels {
    pub task: String,
    pub reason: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ReasonLabels {
    pub reason: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct SwapLabels {
    pub task: String,
    pub op: &'static str,
}

type HistogramFamily<L> = Family<L, Histogram, fn() -> Histogram>;

pub struct Metrics {
    registry: Registry,
    pub requests: Family<RequestLabels, Counter>,
    pub request_seconds: HistogramFamily<MethodLabels>,
    pub frames: Family<ModelLabels, Counter>,
    pub frame_errors: Family<ErrorLabels, Counter>,
    pub rewards: HistogramFamily<ModelLabels>,
    pub batch_frames: Histogram,
    pub batch_requests: Histogram,
    pub queue_frames: Gauge,
    pub live_episodes: Gauge,
    pub episode_bytes: Gauge,
    pub evictions: Family<ReasonLabels, Counter>,
    pub swaps: Family<SwapLabels, Counter>,
    pub overloaded: Counter<u64, AtomicU64>,
}

fn latency() -> Histogram {
    Histogram::new(exponential_buckets(25e-6, 2.0, 18))
}

fn reward() -> Histogram {
    // Rewards are -s·d + β·goal: mostly in [-2, 1].
    Histogram::new((0..=24).map(|i| -2.0 + 0.125 * i as f64))
}

impl Default for Metrics {
    fn default() -> Self {
        let mut m = Self {
            registry: Registry::with_prefix("gordon"),
            requests: Family::default(),
            request_seconds: HistogramFamily::new_with_constructor(latency as fn() -> Histogram),
            frames: Family::default(),
            frame_errors: Family::default(),
            rewards: HistogramFamily::new_with_constructor(reward as fn() -> Histogram),
            batch_frames: Histogram::new(exponential_buckets(1.0, 2.0, 14)),
            batch_requests: Histogram::new(exponential_buckets(1.0, 2.0, 10)),
            queue_frames: Gauge::default(),
            live_episodes: Gauge::default(),
            episode_bytes: Gauge::default(),
            evictions: Family::default(),
            swaps: Family::default(),
            overloaded: Counter::default(),
        };
        m.register_scoring();
        m.register_state();
        m
    }
}

impl Metrics {
    /// Requests, frames and batches (registered in this order).
    fn register_scoring(&mut self) {
        let r = &mut self.registry;
        r.register(
            "requests",
            "gRPC requests by method and status code",
            self.requests.clone(),
        );
        r.register(
            "request_duration_seconds",
            "Request latency, queueing included",
            self.request_seconds.clone(),
        );
        r.register(
            "frames_scored",
            "Frames scored by task and model version",
            self.frames.clone(),
        );
        r.register(
            "frame_errors",
            "Frames refused, by task and offending field",
            self.frame_errors.clone(),
        );
        r.register(
            "reward",
            "Rewards returned, by task and model version",
            self.rewards.clone(),
        );
        r.register(
            "batch_frames",
            "Frames per batch (of the merged requests, refused frames included)",
            self.batch_frames.clone(),
        );
        r.register(
            "batch_requests",
            "Requests merged into one batch",
            self.batch_requests.clone(),
        );
    }

    /// The queue, episodes, model changes and refusals.
    fn register_state(&mut self) {
        let r = &mut self.registry;
        r.register(
            "queue_frames",
            "Frames queued or being scored",
            self.queue_frames.clone(),
        );
        r.register(
            "live_episodes",
            "Episodes held by the server",
            self.live_episodes.clone(),
        );
        r.register(
            "episode_bytes",
            "Bytes charged for live episodes",
            self.episode_bytes.clone(),
        );
        r.register(
            "episode_evictions",
            "Episodes evicted, by reason (idle, capacity)",
            self.evictions.clone(),
        );
        r.register(
            "model_changes",
            "Admin model changes (load, activate, rollback, unload)",
            self.swaps.clone(),
        );
        r.register(
            "overloaded",
            "Requests refused with RESOURCE_EXHAUSTED (queue full)",
            self.overloaded.clone(),
        );
    }

    pub fn request(&self, method: &'static str, code: tonic::Code, seconds: f64) {
        self.requests
            .get_or_create(&RequestLabels {
                method,
                code: code_name(code),
            })
            .inc();
        self.request_seconds
            .get_or_create(&MethodLabels { method })
            .observe(seconds);
    }

    /// Counts scored frames and their rewards, once per model per batch.
    pub fn record_frames<M: AsRef<LoadedModel>>(
        &self,
        batches: &[M],
        rewards: impl Iterator<Item = (usize, f32)>,
    ) {
        let mut per: Vec<Option<(Counter, Histogram)>> = vec![None; batches.len()];
        for (b, r) in rewards {
            let (c, h) = per[b].get_or_insert_with(|| {
                let l = ModelLabels {
                    task: batches[b].as_ref().task.clone(),
                    version: batches[b].as_ref().version.clone(),
                };
                (
                    self.frames.get_or_create(&l).clone(),
                    self.rewards.get_or_create(&l).clone(),
                )
            });
            c.inc();
            h.observe(r as f64);
        }
    }

    pub fn frame_error(&self, task: &str, reason: &'static str) {
        self.frame_errors
            .get_or_create(&ErrorLabels {
                task: task.to_string(),
                reason,
            })
            .inc();
    }

    pub fn episodes_changed(&self, store: &mut EpisodeStore) {
        self.live_episodes.set(store.len() as i64);
        self.episode_bytes.set(store.bytes() as i64);
        let [idle, cap] = store.take_evictions();
        if idle > 0 {
            self.evictions
                .get_or_create(&ReasonLabels { reason: "idle" })
                .inc_by(idle);
        }
        if cap > 0 {
            self.evictions
                .get_or_create(&ReasonLabels { reason: "capacity" })
                .inc_by(cap);
        }
    }

    pub fn swap(&self, task: &str, op: &'static str) {
        self.swaps
            .get_or_create(&SwapLabels {
                task: task.to_string(),
                op,
            })
            .inc();
    }

    pub fn encode(&self) -> String {
        let mut s = String::new();
        prometheus_client::encoding::text::encode(&mut s, &self.registry)
            .expect("writing to a String");
        s
    }
}

pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}

/// Serves `GET /metrics` on its own listener until `shutdown` resolves.
pub async fn serve(
    listener: tokio::net::TcpListener,
    metrics: Arc<Metrics>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    use axum::routing::get;
    let app = axum::Router::new().route(
        "/metrics",
        get(move || {
            let m = metrics.clone();
            async move {
                (
                    [(
                        "content-type",
                        "application/openmetrics-text; version=1.0.0; charset=utf-8",
                    )],
                    m.encode(),
                )
            }
        }),
    );
    axum::serve(listener, app)
        .with_graceful_shutdown(shutdown)
        .await
        .context("metrics server")
}

pub fn local_addr(l: &tokio::net::TcpListener) -> SocketAddr {
    l.local_addr().expect("bound listener")
}
