//! `gordon`: train reward models, serve them over gRPC, inspect reward profiles.
use std::net::SocketAddr;
use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};

mod commands;

#[derive(Parser, Debug)]
#[command(
    name = "gordon",
    version,
    about = "GORDON: object-centric learned rewards for robot RL"
)]
struct Cli {
    /// Log format.
    #[arg(long, global = true, env = "GORDON_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train a task's reward model from demonstrations and write a versioned bundle.
    Train(commands::train::TrainArgs),
    /// Serve every bundle under the models directory over gRPC.
    Serve(ServeArgs),
    /// Score trajectories offline with a bundle: per-episode reward profile, ρ, goal frames.
    Profile(commands::profile::ProfileArgs),
    /// Discover subtasks from a full-task model's reward profiles over demos.
    Discover(commands::discover::DiscoverArgs),
    /// Reward-quality report: ρ on validation successes vs failures, clean and under detection
    /// noise, for ours, the robot-included ablation and a GraphIRL-style baseline.
    Eval(commands::eval::EvalArgs),
    /// Load generator: N concurrent streams × batch B against a server; JSON summary last.
    BenchLoad(commands::bench_load::BenchLoadArgs),
}

#[derive(clap::Args, Debug)]
struct ServeArgs {
    /// Models root: bundles as `<task>/<version>/manifest.json`; admin loads only from here.
    #[arg(long, env = "GORDON_MODELS_DIR", default_value = "models")]
    models_dir: PathBuf,
    /// Address of RewardService (+ health, reflection); port 0 picks a free port (printed as `listening on HOST:PORT`).
    #[arg(long, env = "GORDON_LISTEN", default_value = "127.0.0.1:50051")]
    listen: SocketAddr,
    /// Address of AdminService (printed as `admin listening on HOST:PORT`); served only with a token.
    #[arg(long, env = "GORDON_ADMIN_LISTEN", default_value = "127.0.0.1:50052")]
    admin_listen: SocketAddr,
    /// File holding the admin bearer token. Without it (or GORDON_ADMIN_TOKEN) the admin service is off.
    #[arg(long, env = "GORDON_ADMIN_TOKEN_FILE")]
    admin_token_file: Option<PathBuf>,
    /// Prometheus `/metrics` address (printed as `metrics listening on HOST:PORT`).
    #[arg(long, env = "GORDON_METRICS_LISTEN", default_value = "127.0.0.1:9095")]
    metrics_listen: SocketAddr,
    /// Largest gRPC message accepted or sent.
    #[arg(long, env = "GORDON_MAX_MESSAGE_BYTES", default_value_t = 16 * 1024 * 1024)]
    max_message_bytes: usize,
    /// Most frames in one request.
    #[arg(long, env = "GORDON_MAX_FRAMES_PER_REQUEST", default_value_t = 4096)]
    max_frames_per_request: usize,
    /// Most frames scored in one forward batch (requests from many streams are merged).
    #[arg(long, env = "GORDON_MAX_BATCH_FRAMES", default_value_t = 1024)]
    max_batch_frames: usize,
    /// How long a batch waits for more requests, in microseconds (0: it never waits; under
    /// load batches still form from what queued meanwhile).
    #[arg(long, env = "GORDON_MAX_BATCH_DELAY_US", default_value_t = 0)]
    max_batch_delay_us: u64,
    /// Frames queued or being scored, at most; beyond it requests get RESOURCE_EXHAUSTED.
    #[arg(long, env = "GORDON_MAX_QUEUE_FRAMES", default_value_t = 65_536)]
    max_queue_frames: usize,
    /// Batches scored in parallel (one blocking thread each); 0 = one per CPU core.
    #[arg(long, env = "GORDON_SCORING_WORKERS", default_value_t = 0)]
    scoring_workers: usize,
    /// Live episodes, at most (the least recently used is evicted beyond it).
    #[arg(long, env = "GORDON_MAX_EPISODES", default_value_t = 100_000)]
    max_episodes: usize,
    /// Memory for episode state, in MiB (each episode is charged a fixed size).
    #[arg(long, env = "GORDON_MAX_EPISODE_MEMORY_MB", default_value_t = 1024)]
    max_episode_memory_mb: usize,
    /// Episodes idle this long (seconds) are evicted.
    #[arg(long, env = "GORDON_EPISODE_TTL_S", default_value_t = 600.0)]
    episode_ttl_s: f64,
    /// HTTP/2 keepalive ping interval, seconds.
    #[arg(long, env = "GORDON_KEEPALIVE_S", default_value_t = 30.0)]
    keepalive_s: f64,
    /// HTTP/2 keepalive ack timeout, seconds.
    #[arg(long, env = "GORDON_KEEPALIVE_TIMEOUT_S", default_value_t = 10.0)]
    keepalive_timeout_s: f64,
    /// Connections get GOAWAY after this age (seconds), so clients rebalance across replicas.
    #[arg(long, env = "GORDON_MAX_CONNECTION_AGE_S", default_value_t = 1800.0)]
    max_connection_age_s: f64,
    /// Streams still open on an aged connection are cut after this (seconds).
    #[arg(
        long,
        env = "GORDON_MAX_CONNECTION_AGE_GRACE_S",
        default_value_t = 30.0
    )]
    max_connection_age_grace_s: f64,
    /// On SIGTERM, report NOT_SERVING this long (seconds) before refusing new connections.
    #[arg(long, env = "GORDON_DRAIN_DELAY_S", default_value_t = 0.0)]
    drain_delay_s: f64,
    /// Then let open streams run this long (seconds) before ending them with UNAVAILABLE.
    #[arg(long, env = "GORDON_SHUTDOWN_GRACE_S", default_value_t = 10.0)]
    shutdown_grace_s: f64,
}

fn seconds(name: &str, v: f64) -> anyhow::Result<std::time::Duration> {
    std::time::Duration::try_from_secs_f64(v).map_err(|e| anyhow::anyhow!("--{name}: {v}: {e}"))
}

fn admin_token(file: Option<&std::path::Path>) -> anyhow::Result<Option<String>> {
    let token = match file {
        Some(f) => Some(
            std::fs::read_to_string(f)
                .map_err(|e| anyhow::anyhow!("--admin-token-file {}: {e}", f.display()))?,
        ),
        None => std::env::var("GORDON_ADMIN_TOKEN").ok(),
    };
    match token.map(|t| t.trim().to_string()) {
        Some(t) if t.is_empty() => anyhow::bail!("the admin token is empty"),
        t => Ok(t),
    }
}

impl ServeArgs {
    fn config(self) -> anyhow::Result<gordon::service::ServeConfig> {
        use gordon::service::{batcher::BatcherConfig, episodes::EpisodeLimits, scoring::Limits};
        Ok(gordon::service::ServeConfig {
            admin_token: admin_token(self.admin_token_file.as_deref())?,
            models_dir: self.models_dir,
            listen: self.listen,
            admin_listen: self.admin_listen,
            metrics_listen: self.metrics_listen,
            max_message_bytes: self.max_message_bytes,
            limits: Limits {
                max_frames: self.max_frames_per_request,
                ..Limits::default()
            },
            batcher: BatcherConfig {
                max_batch_frames: self.max_batch_frames.max(1),
                max_delay: std::time::Duration::from_micros(self.max_batch_delay_us),
                max_queue_frames: self.max_queue_frames.max(self.max_frames_per_request),
                workers: match self.scoring_workers {
                    0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
                    n => n,
                },
            },
            episodes: EpisodeLimits {
                max_episodes: self.max_episodes.max(1),
                max_bytes: self.max_episode_memory_mb << 20,
                idle_ttl: seconds("episode-ttl-s", self.episode_ttl_s)?,
            },
            keepalive_interval: seconds("keepalive-s", self.keepalive_s)?,
            keepalive_timeout: seconds("keepalive-timeout-s", self.keepalive_timeout_s)?,
            max_connection_age: seconds("max-connection-age-s", self.max_connection_age_s)?,
            max_connection_age_grace: seconds(
                "max-connection-age-grace-s",
                self.max_connection_age_grace_s,
            )?,
            drain_delay: seconds("drain-delay-s", self.drain_delay_s)?,
            shutdown_grace: seconds("shutdown-grace-s", self.shutdown_grace_s)?,
        })
    }
}

fn init_tracing(format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_env("GORDON_LOG").unwrap_or_else(|_| EnvFilter::new("info"));
    // Logs go to stderr: stdout carries the `listening on` line and command output.
    use std::io::IsTerminal;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal());
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    init_tracing(cli.log_format);
    match cli.command {
        Command::Train(args) => commands::train::run(args),
        Command::Profile(args) => commands::profile::run(args),
        Command::Discover(args) => commands::discover::run(args),
        Command::Eval(args) => commands::eval::run(args),
        Command::BenchLoad(args) => commands::bench_load::run(args),
        Command::Serve(args) => {
            let rt = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()?;
            let cfg = args.config()?;
            rt.block_on(gordon::service::run(cfg))
        }
    }
}
