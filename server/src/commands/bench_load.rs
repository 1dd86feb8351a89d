//! `gordon bench-load`: a load generator. N concurrent ScoreStreams over loopback, each
//! sending batches of B frames (one per episode it drives, objects random-walking from
//! seeded starts), for S seconds; prints a one-line JSON summary last.
use std::time::{Duration, Instant};

use anyhow::Context;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;

use gordon::proto::{self, reward_service_client::RewardServiceClient};

#[derive(clap::Args, Debug)]
pub struct BenchLoadArgs {
    /// Server address, HOST:PORT.
    #[arg(long, env = "GORDON_TARGET", default_value = "127.0.0.1:50051")]
    target: String,
    /// Task to score.
    #[arg(long, env = "GORDON_TASK", default_value = "stub-place1")]
    task: String,
    /// Concurrent streams (each its own connection).
    #[arg(long, default_value_t = 8)]
    streams: usize,
    /// Frames per request (episodes per stream).
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Measured seconds (after a 1 s warm-up).
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Frames per episode before it resets.
    #[arg(long, default_value_t = 200)]
    episode_len: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// Objects of one episode: one per class (robot flag for gripper/robot/link classes).
struct Walker {
    id: String,
    step: u64,
    objects: Vec<proto::Object>,
}

impl Walker {
    fn new(id: String, task: &proto::DescribeTaskResponse, rng: &mut ChaCha8Rng) -> Self {
        let d = task.box_dim as usize;
        let n = (task.max_objects as usize).min(task.classes.len()).max(1);
        let objects = task.classes[..n]
            .iter()
            .enumerate()
            .map(|(i, c)| proto::Object {
                id: format!("{c}-{i}"),
                class: c.clone(),
                robot: ["gripper", "robot", "panda"].iter().any(|r| c.contains(r)),
                center: (0..d).map(|_| rng.random_range(0.1..0.9)).collect(),
                half_extents: vec![0.03; d],
                orientation: vec![],
            })
            .collect();
        Self {
            id,
            step: 0,
            objects,
        }
    }

    fn frame(&mut self, rng: &mut ChaCha8Rng, len: u64) -> proto::Frame {
        let reset = self.step.is_multiple_of(len);
        for o in &mut self.objects {
            for c in &mut o.center {
                *c = (*c + rng.random_range(-0.01..0.01)).clamp(0.0, 1.0);
            }
        }
        let f = proto::Frame {
            episode_id: self.id.clone(),
            step: self.step,
            reset,
            subtask: None,
            objects: self.objects.clone(),
            end: false,
        };
        self.step += 1;
        f
    }
}

struct StreamStats {
    latencies_us: Vec<u32>,
    frames: u64,
    errors: u64,
}

pub fn run(args: BenchLoadArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(run_async(args))
}

async fn run_async(args: BenchLoadArgs) -> anyhow::Result<()> {
    let url = if args.target.contains("://") {
        args.target.clone()
    } else {
        format!("http://{}", args.target)
    };
    let mut probe = RewardServiceClient::connect(url.clone())
        .await
        .with_context(|| format!("connect {url}"))?;
    let task = probe
        .describe_task(proto::DescribeTaskRequest {
            task: args.task.clone(),
        })
        .await
        .context("DescribeTask")?
        .into_inner();
    let warmup = Duration::from_secs(1);
    let measured = Duration::from_secs_f64(args.seconds);
    let start = Instant::now() + Duration::from_millis(200);
    let mut handles = Vec::new();
    for s in 0..args.streams {
        let (url, args_task, batch, len, seed) = (
            url.clone(),
            args.task.clone(),
            args.batch,
            args.episode_len,
            args.seed,
        );
        let task = task.clone();
        handles.push(tokio::spawn(async move {
            let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(1000).wrapping_add(s as u64));
            let mut walkers: Vec<Walker> = (0..batch)
                .map(|b| Walker::new(format!("bench-{s}-{b}"), &task, &mut rng))
                .collect();
            let mut client = RewardServiceClient::connect(url)
                .await?
                .max_decoding_message_size(64 << 20);
            let (tx, rx) = mpsc::channel(1);
            let mut responses = client
                .score_stream(ReceiverStream::new(rx))
                .await?
                .into_inner();
            tokio::time::sleep_until(start.into()).await;
            let (measure_from, until) = (start + warmup, start + warmup + measured);
            let mut stats = StreamStats {
                latencies_us: Vec::new(),
                frames: 0,
                errors: 0,
            };
            let mut seq = 0u64;
            loop {
                let now = Instant::now();
                if now >= until {
                    break;
                }
                let frames = walkers.iter_mut().map(|w| w.frame(&mut rng, len)).collect();
                let sent = Instant::now();
                tx.send(proto::ScoreRequest {
                    task: args_task.clone(),
                    sequence: seq,
                    frames,
                })
                .await?;
                let resp = responses.message().await?.context("stream ended")?;
                let took = sent.elapsed();
                anyhow::ensure!(
                    resp.sequence == seq,
                    "out of order: sent {seq}, got {}",
                    resp.sequence
                );
                seq += 1;
                if sent >= measure_from {
                    stats
                        .latencies_us
                        .push(took.as_micros().min(u32::MAX as u128) as u32);
                    stats.frames += resp.results.len() as u64;
                    stats.errors +=
                        resp.results.iter().filter(|r| r.error.is_some()).count() as u64;
                }
            }
            drop(tx);
            anyhow::Ok(stats)
        }));
    }
    let mut all = StreamStats {
        latencies_us: Vec::new(),
        frames: 0,
        errors: 0,
    };
    for h in handles {
        let s = h.await??;
        all.latencies_us.extend(s.latencies_us);
        all.frames += s.frames;
        all.errors += s.errors;
    }
    all.latencies_us.sort_unstable();
    let q = |p: f64| -> u32 {
        if all.latencies_us.is_empty() {
            return 0;
        }
        let i = ((all.latencies_us.len() as f64 - 1.0) * p).round() as usize;
        all.latencies_us[i]
    };
    let summary = serde_json::json!({
        "tool": "gordon bench-load",
        "task": args.task,
        "streams": args.streams,
        "batch": args.batch,
        "seconds": args.seconds,
        "requests": all.latencies_us.len(),
        "frames": all.frames,
        "frames_per_s": all.frames as f64 / args.seconds,
        "p50_us": q(0.5),
        "p99_us": q(0.99),
        "p999_us": q(0.999),
        "errors": all.errors,
    });
    println!("{summary}");
    Ok(())
}
