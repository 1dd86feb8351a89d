//! tonic handlers for `gordon.v1.RewardService`.
use std::pin::Pin;
use std::sync::Arc;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use super::error::ServiceError;
use super::scoring::Scorer;
use crate::proto::{self, reward_service_server::RewardService};

pub struct RewardApi {
    scorer: Arc<Scorer>,
}

impl RewardApi {
    pub fn new(scorer: Arc<Scorer>) -> Self {
        Self { scorer }
    }
}

async fn score_blocking(scorer: Arc<Scorer>, req: proto::ScoreRequest) -> Result<proto::ScoreResponse, Status> {
    let frames = req.frames.len();
    let started = std::time::Instant::now();
    let res = tokio::task::spawn_blocking(move || scorer.score(&req))
        .await
        .map_err(|e| Status::from(ServiceError::Internal(e.to_string())))?
        .map_err(Status::from);
    tracing::debug!(frames, micros = started.elapsed().as_micros() as u64, ok = res.is_ok(), "scored");
    res
}

type ResponseStream = Pin<Box<dyn Stream<Item = Result<proto::ScoreResponse, Status>> + Send>>;

#[tonic::async_trait]
impl RewardService for RewardApi {
    async fn score(&self, request: Request<proto::ScoreRequest>) -> Result<Response<proto::ScoreResponse>, Status> {
        score_blocking(self.scorer.clone(), request.into_inner()).await.map(Response::new)
    }

    type ScoreStreamStream = ResponseStream;

    async fn score_stream(&self, request: Request<Streaming<proto::ScoreRequest>>) -> Result<Response<Self::ScoreStreamStream>, Status> {
        let mut inbound = request.into_inner();
        let scorer = self.scorer.clone();
        // Bounded: a slow reader pushes back on the stream instead of queueing results.
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(async move {
            while let Some(item) = inbound.next().await {
                let out = match item {
                    Ok(req) => score_blocking(scorer.clone(), req).await,
                    Err(status) => Err(status),
                };
                let stop = out.is_err();
                if tx.send(out).await.is_err() || stop {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn describe_task(&self, request: Request<proto::DescribeTaskRequest>) -> Result<Response<proto::DescribeTaskResponse>, Status> {
        self.scorer.describe(&request.into_inner().task).map(Response::new).map_err(Status::from)
    }
}
