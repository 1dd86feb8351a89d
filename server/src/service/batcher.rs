//! Cross-request batching (TEI-style): handlers put requests on a queue; one batching task
//! drains it into batches of at most `max_batch_frames` frames, waiting at most
//! `max_delay` for companions, and scores each batch in one pass on a blocking thread.
//! The queue is bounded in frames: a request that does not fit is refused with
//! RESOURCE_EXHAUSTED and retry info, before it touches any episode. Requests are scored
//! in arrival order and every accepted request is answered.
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{mpsc, oneshot, OwnedSemaphorePermit, Semaphore};
use tokio::time::Instant;

use super::error::ServiceError;
use super::request::ScoreJob;
use super::scoring::Scorer;
use crate::proto;

#[derive(Debug, Clone)]
pub struct BatcherConfig {
    /// Frames per forward batch (a larger single request is scored alone).
    pub max_batch_frames: usize,
    /// How long the first request of a batch waits for others (0: never waits; batches
    /// still form from whatever queued while the previous batch was scored).
    pub max_delay: Duration,
    /// Frames queued or being scored, at most.
    pub max_queue_frames: usize,
    /// Batches scored at once, each on its own blocking thread (one per core). Frames of
    /// one episode come from one caller in order, so concurrent batches never hold the
    /// same episode's frames.
    pub workers: usize,
}

impl Default for BatcherConfig {
    fn default() -> Self {
        Self {
            max_batch_frames: 1024,
            max_delay: Duration::ZERO,
            max_queue_frames: 65_536,
            workers: 1,
        }
    }
}

struct Job {
    req: ScoreJob,
    reply: oneshot::Sender<Result<proto::ScoreResponse, ServiceError>>,
    permit: OwnedSemaphorePermit,
}

#[derive(Clone)]
pub struct Batcher {
    scorer: Arc<Scorer>,
    tx: mpsc::UnboundedSender<Job>,
    permits: Arc<Semaphore>,
    cfg: BatcherConfig,
}

impl Batcher {
    /// Starts the batching task on the current runtime.
    pub fn spawn(scorer: Arc<Scorer>, cfg: BatcherConfig) -> Self {
        let (tx, rx) = mpsc::unbounded_channel();
        let permits = Arc::new(Semaphore::new(
            cfg.max_queue_frames.min(Semaphore::MAX_PERMITS),
        ));
        tokio::spawn(run(scorer.clone(), rx, permits.clone(), cfg.clone()));
        Self {
            scorer,
            tx,
            permits,
            cfg,
        }
    }

    pub fn scorer(&self) -> &Arc<Scorer> {
        &self.scorer
    }

    /// Queues a request and waits for its response.
    pub async fn submit(&self, req: ScoreJob) -> Result<proto::ScoreResponse, ServiceError> {
        self.scorer.check(&req)?;
        let n = req.len();
        let permit = self
            .permits
            .clone()
            .try_acquire_many_owned(n as u32)
            .map_err(|_| {
                self.scorer.metrics().overloaded.inc();
                let queued = self.cfg.max_queue_frames - self.permits.available_permits();
                ServiceError::Overloaded {
                    message: format!(
                        "overloaded: {queued} frames queued (at most {}); retry later",
                        self.cfg.max_queue_frames
                    ),
                    retry_after: Duration::from_millis(100),
                }
            })?;
        self.scorer
            .metrics()
            .queue_frames
            .set((self.cfg.max_queue_frames - self.permits.available_permits()) as i64);
        let (reply, rx) = oneshot::channel();
        self.tx
            .send(Job { req, reply, permit })
            .map_err(|_| ServiceError::Unavailable("the scoring queue is closed".into()))?;
        rx.await
            .map_err(|_| ServiceError::Internal("the batch was dropped".into()))?
    }
}

async fn run(
    scorer: Arc<Scorer>,
    mut rx: mpsc::UnboundedReceiver<Job>,
    permits: Arc<Semaphore>,
    cfg: BatcherConfig,
) {
    let mut carry: Option<Job> = None;
    let workers = Arc::new(Semaphore::new(cfg.workers.max(1)));
    loop {
        // A free worker first: while all are busy, requests keep queueing and the next
        // batch is larger.
        let Ok(worker) = workers.clone().acquire_owned().await else {
            return;
        };
        let first = match carry.take() {
            Some(j) => j,
            None => match rx.recv().await {
                Some(j) => j,
                None => return,
            },
        };
        let (jobs, frames) = gather(first, &mut rx, &mut carry, &cfg).await;
        let permits = permits.clone();
        tokio::spawn(score(
            scorer.clone(),
            jobs,
            frames,
            worker,
            permits,
            cfg.max_queue_frames,
        ));
    }
}

/// The batch that starts with `first`: the requests queued behind it (waiting at most
/// `max_delay` for more) up to `max_batch_frames` frames; the first that does not fit is
/// left in `carry`. Returns the jobs and their frames.
async fn gather(
    first: Job,
    rx: &mut mpsc::UnboundedReceiver<Job>,
    carry: &mut Option<Job>,
    cfg: &BatcherConfig,
) -> (Vec<Job>, usize) {
    let mut frames = first.req.len();
    let mut jobs = vec![first];
    let deadline = Instant::now() + cfg.max_delay;
    while frames < cfg.max_batch_frames {
        let next = match rx.try_recv() {
            Ok(j) => Some(j),
            Err(mpsc::error::TryRecvError::Disconnected) => None,
            Err(mpsc::error::TryRecvError::Empty) if cfg.max_delay.is_zero() => None,
            Err(mpsc::error::TryRecvError::Empty) => tokio::time::timeout_at(deadline, rx.recv())
                .await
                .ok()
                .flatten(),
        };
        let Some(j) = next else { break };
        if frames + j.req.len() > cfg.max_batch_frames {
            *carry = Some(j);
            break;
        }
        frames += j.req.len();
        jobs.push(j);
    }
    (jobs, frames)
}

/// Scores a batch on a blocking thread, then answers its callers and frees its queue
/// frames and its worker.
async fn score(
    scorer: Arc<Scorer>,
    jobs: Vec<Job>,
    frames: usize,
    worker: OwnedSemaphorePermit,
    permits: Arc<Semaphore>,
    max_queue: usize,
) {
    let s = scorer.clone();
    let scored = tokio::task::spawn_blocking(move || {
        let reqs: Vec<&ScoreJob> = jobs.iter().map(|j| &j.req).collect();
        let out = s.score_batch(&reqs);
        (jobs, out)
    })
    .await;
    drop(worker);
    let metrics = scorer.metrics();
    match scored {
        Ok((jobs, out)) => {
            metrics.batch_frames.observe(frames as f64);
            metrics.batch_requests.observe(jobs.len() as f64);
            for (job, res) in jobs.into_iter().zip(out) {
                drop(job.permit);
                // A caller that went away does not stop the others.
                let _ = job.reply.send(res);
            }
        }
        Err(e) => {
            // The jobs (and their reply senders) were lost with the panicking
            // task: their callers get INTERNAL; the batcher goes on.
            tracing::error!(error = %e, "scoring batch panicked");
        }
    }
    metrics
        .queue_frames
        .set((max_queue - permits.available_permits()) as i64);
}
