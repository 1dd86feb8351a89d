//! Request telemetry as a tower layer (as Qdrant's `tonic_telemetry`): every call of the
//! wrapped service is counted by method (from the HTTP/2 path) and gRPC status code (from
//! the `grpc-status` of a trailers-only answer; none means the handler answered OK), and
//! its latency observed, in `gordon_requests_total` / `gordon_request_duration_seconds`.
//!
//! Only the methods named are recorded, which keeps the labels bounded. A streaming method
//! is left to its handler: it records each message of the stream as one request, which
//! only the handler sees.
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Instant;

use tonic::server::NamedService;
use tonic::Code;
use tower::{Layer, Service};

use super::metrics::Metrics;

#[derive(Clone)]
pub struct TelemetryLayer {
    metrics: Arc<Metrics>,
    methods: &'static [&'static str],
}

impl TelemetryLayer {
    /// Records the calls of `methods` (method names, as in the path `/package.Service/Method`).
    pub fn new(metrics: Arc<Metrics>, methods: &'static [&'static str]) -> Self {
        Self { metrics, methods }
    }
}

impl<S> Layer<S> for TelemetryLayer {
    type Service = Telemetry<S>;

    fn layer(&self, inner: S) -> Telemetry<S> {
        Telemetry {
            inner,
            layer: self.clone(),
        }
    }
}

#[derive(Clone)]
pub struct Telemetry<S> {
    inner: S,
    layer: TelemetryLayer,
}

impl<S: NamedService> NamedService for Telemetry<S> {
    const NAME: &'static str = S::NAME;
}

type BoxFuture<T> = Pin<Box<dyn Future<Output = T> + Send>>;

impl<S, B, RB> Service<http::Request<B>> for Telemetry<S>
where
    S: Service<http::Request<B>, Response = http::Response<RB>>,
    S::Future: Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = BoxFuture<Result<S::Response, S::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let method = method(req.uri().path(), self.layer.methods);
        let started = Instant::now();
        let fut = self.inner.call(req);
        let metrics = self.layer.metrics.clone();
        Box::pin(async move {
            let res = fut.await;
            if let (Some(method), Ok(resp)) = (method, &res) {
                let seconds = started.elapsed().as_secs_f64();
                metrics.request(method, code(resp.headers()), seconds);
            }
            res
        })
    }
}

/// The method of a gRPC path (`/gordon.v1.RewardService/Score` → `Score`), if recorded.
fn method(path: &str, methods: &'static [&'static str]) -> Option<&'static str> {
    let name = path.rsplit('/').next()?;
    methods.iter().find(|m| **m == name).copied()
}

/// A trailers-only answer (an error) carries its code in the headers; an answer with a
/// body is the handler's OK.
fn code(headers: &http::HeaderMap) -> Code {
    headers
        .get("grpc-status")
        .map_or(Code::Ok, |v| Code::from_bytes(v.as_bytes()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn methods_come_from_the_path_and_stay_bounded() {
        const M: &[&str] = &["Score", "DescribeTask"];
        assert_eq!(method("/gordon.v1.RewardService/Score", M), Some("Score"));
        assert_eq!(method("/gordon.v1.RewardService/ScoreStream", M), None);
        assert_eq!(method("/gordon.v1.RewardService/Anything", M), None);
        assert_eq!(method("", M), None);
    }

    #[test]
    fn codes_come_from_grpc_status() {
        let mut h = http::HeaderMap::new();
        assert_eq!(code(&h), Code::Ok);
        h.insert("grpc-status", http::HeaderValue::from_static("5"));
        assert_eq!(code(&h), Code::NotFound);
    }
}
