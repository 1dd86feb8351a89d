//! tonic handlers for `gordon.v1.RewardService`.
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use super::batcher::Batcher;
use super::error::ServiceError;
use super::request::{ResumeJob, ScoreJob};
use super::scoring::Scorer;
use crate::proto::{self, reward_service_server::RewardService};

pub struct RewardApi {
    batcher: Batcher,
    /// Turns true when open streams must end (shutdown grace period over).
    close_streams: watch::Receiver<bool>,
}

impl RewardApi {
    pub fn new(batcher: Batcher, close_streams: watch::Receiver<bool>) -> Self {
        Self {
            batcher,
            close_streams,
        }
    }

    fn scorer(&self) -> &Arc<Scorer> {
        self.batcher.scorer()
    }
}

/// Records one message of a stream as a request (the unary methods are recorded by
/// [`super::telemetry`]; a stream's messages are visible only here).
fn observe<T>(scorer: &Scorer, method: &'static str, started: Instant, res: &Result<T, Status>) {
    let code = res.as_ref().map_or_else(|s| s.code(), |_| tonic::Code::Ok);
    scorer
        .metrics()
        .request(method, code, started.elapsed().as_secs_f64());
}

async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, ServiceError> + Send + 'static,
) -> Result<T, Status> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| Status::from(ServiceError::Internal(e.to_string())))?
        .map_err(Status::from)
}

type ResponseStream = Pin<Box<dyn Stream<Item = Result<proto::ScoreResponse, Status>> + Send>>;

#[tonic::async_trait]
impl RewardService for RewardApi {
    async fn score(
        &self,
        request: Request<proto::ScoreRequest>,
    ) -> Result<Response<proto::ScoreResponse>, Status> {
        let res = self
            .batcher
            .submit(ScoreJob::new(request.into_inner(), self.scorer().limits()))
            .await
            .map_err(Status::from);
        res.map(Response::new)
    }

    type ScoreStreamStream = ResponseStream;

    async fn score_stream(
        &self,
        request: Request<Streaming<proto::ScoreRequest>>,
    ) -> Result<Response<Self::ScoreStreamStream>, Status> {
        let mut inbound = request.into_inner();
        let batcher = self.batcher.clone();
        let mut closing = self.close_streams.clone();
        // Bounded: a slow reader pushes back on the stream instead of queueing results.
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(async move {
            loop {
                // A request already read is always answered; the stream ends between requests.
                let item = tokio::select! {
                    biased;
                    _ = async { closing.wait_for(|c| *c).await.map(|_| ()) } => {
                        let _ = tx.send(Err(Status::unavailable("server shutting down; reconnect (another replica or after restart)"))).await;
                        break;
                    }
                    item = inbound.next() => item,
                };
                let Some(item) = item else { break };
                let started = Instant::now();
                let out = match item {
                    Ok(req) => {
                        let job = ScoreJob::new(req, batcher.scorer().limits());
                        batcher.submit(job).await.map_err(Status::from)
                    }
                    Err(status)
                        if status.code() == tonic::Code::OutOfRange
                            && super::codec::is_size_limit(status.message()) =>
                    {
                        Err(Status::resource_exhausted(status.message().to_string()))
                    }
                    Err(status) => Err(status),
                };
                observe(batcher.scorer(), "ScoreStream", started, &out);
                let stop = out.is_err();
                if tx.send(out).await.is_err() || stop {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn describe_task(
        &self,
        request: Request<proto::DescribeTaskRequest>,
    ) -> Result<Response<proto::DescribeTaskResponse>, Status> {
        let res = self
            .scorer()
            .describe(&request.into_inner().task)
            .map_err(Status::from);
        res.map(Response::new)
    }

    async fn end_episodes(
        &self,
        request: Request<proto::EndEpisodesRequest>,
    ) -> Result<Response<proto::EndEpisodesResponse>, Status> {
        let scorer = self.scorer().clone();
        let req = request.into_inner();
        let res = blocking(move || scorer.end_episodes(&req.task, &req.episode_ids))
            .await
            .map(|ended| proto::EndEpisodesResponse { ended });
        res.map(Response::new)
    }

    async fn resume_episodes(
        &self,
        request: Request<proto::ResumeEpisodesRequest>,
    ) -> Result<Response<proto::ResumeEpisodesResponse>, Status> {
        let scorer = self.scorer().clone();
        let req = ResumeJob::from(request.into_inner());
        let res =
            blocking(move || scorer.resume(&req))
                .await
                .map(|errs| proto::ResumeEpisodesResponse {
                    errors: errs.into_iter().map(Option::unwrap_or_default).collect(),
                });
        res.map(Response::new)
    }
}
