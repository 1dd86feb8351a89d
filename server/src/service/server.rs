//! Server lifecycle: bind, report NOT_SERVING while the models load, serve RewardService
//! (+ health, reflection), AdminService on its own token-protected address and metrics on
//! a third; on SIGINT/SIGTERM report NOT_SERVING, stop accepting, let open streams run for
//! a grace period, then end them with UNAVAILABLE and exit.
use std::future::Future;
use std::io::Write;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio_stream::wrappers::TcpListenerStream;
use tonic::transport::Server;
use tonic_health::server::HealthReporter;
use tonic_health::ServingStatus;
use tower::Layer;

use super::admin::AdminApi;
use super::auth::BearerAuth;
use super::batcher::{Batcher, BatcherConfig};
use super::episodes::EpisodeLimits;
use super::grpc::RewardApi;
use super::metrics::{self, Metrics};
use super::registry::ModelRegistry;
use super::scoring::{Limits, Scorer};
use super::telemetry::TelemetryLayer;
use crate::proto::{
    self, admin_service_server::AdminServiceServer, reward_service_server::RewardServiceServer,
};

#[derive(Debug, Clone)]
pub struct ServeConfig {
    pub models_dir: PathBuf,
    pub listen: SocketAddr,
    pub max_message_bytes: usize,
    pub limits: Limits,
    pub batcher: BatcherConfig,
    pub episodes: EpisodeLimits,
    /// Admin service address; served only when a token is configured.
    pub admin_listen: SocketAddr,
    pub admin_token: Option<String>,
    pub metrics_listen: SocketAddr,
    pub keepalive_interval: Duration,
    pub keepalive_timeout: Duration,
    /// Connections are closed (GOAWAY) after this age so clients re-resolve and
    /// rebalance across replicas.
    pub max_connection_age: Duration,
    /// Streams still open on an aged connection are cut after this.
    pub max_connection_age_grace: Duration,
    /// NOT_SERVING is reported this long before the server stops accepting.
    pub drain_delay: Duration,
    /// Open streams may go on this long after the server stopped accepting.
    pub shutdown_grace: Duration,
}

const SERVICE_NAME: &str = "gordon.v1.RewardService";
/// RewardService's unary methods, recorded by the telemetry layer (`ScoreStream` records
/// each of its messages in its handler).
const UNARY_METHODS: &[&str] = &["Score", "DescribeTask", "EndEpisodes", "ResumeEpisodes"];

pub async fn run(cfg: ServeConfig) -> anyhow::Result<()> {
    let metrics = Arc::new(Metrics::default());
    let registry = Arc::new(ModelRegistry::new(&cfg.models_dir));
    let scorer = Arc::new(Scorer::new(
        registry.clone(),
        cfg.limits.clone(),
        cfg.episodes.clone(),
        metrics.clone(),
    ));
    let batcher = Batcher::spawn(scorer.clone(), cfg.batcher.clone());

    let (health, health_service) = tonic_health::server::health_reporter();
    set_status(&health, ServingStatus::NotServing).await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .build_v1()
        .context("reflection service")?;
    let (close_streams_tx, close_streams) = watch::channel(false);
    let api = RewardServiceServer::new(RewardApi::new(batcher, close_streams))
        .max_decoding_message_size(cfg.max_message_bytes)
        .max_encoding_message_size(cfg.max_message_bytes);
    let api = TelemetryLayer::new(metrics.clone(), UNARY_METHODS).layer(api);

    let Listeners {
        reward: listener,
        metrics: metrics_listener,
        admin: admin_listener,
    } = Listeners::bind(&cfg).await?;

    // stop: the servers stop accepting and drain.
    let (stop_tx, stop) = watch::channel(false);
    let stopped = |mut rx: watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|s| *s).await;
    };

    // Models load while health already answers (NOT_SERVING).
    spawn_loader(registry.clone(), health.clone(), scorer.clone());
    // Idle episodes are evicted by a sweeper, not on the scoring path.
    spawn_sweeper(scorer.clone(), cfg.episodes.idle_ttl);

    let builder = || {
        Server::builder()
            .http2_keepalive_interval(Some(cfg.keepalive_interval))
            .http2_keepalive_timeout(Some(cfg.keepalive_timeout))
            .max_connection_age(cfg.max_connection_age)
            .max_connection_age_grace(cfg.max_connection_age_grace)
    };
    let reward_server = builder()
        .layer(tower::util::MapResponseLayer::new(
            super::codec::size_limit_is_resource_exhausted,
        ))
        .add_service(health_service.clone())
        .add_service(reflection)
        .add_service(api)
        .serve_with_incoming_shutdown(incoming(listener), stopped(stop.clone()));
    let admin_server = admin_listener.map(|l| {
        let auth = BearerAuth::new(cfg.admin_token.as_deref().unwrap_or_default());
        // Health on the admin address stays open; only AdminService needs the token.
        let admin = auth.layer(AdminServiceServer::new(AdminApi::new(scorer.clone())));
        builder()
            .add_service(health_service)
            .add_service(admin)
            .serve_with_incoming_shutdown(incoming(l), stopped(stop.clone()))
    });
    let metrics_server = metrics::serve(metrics_listener, metrics.clone(), stopped(stop.clone()));

    let lifecycle = lifecycle(&cfg, &health, stop_tx, close_streams_tx);
    let servers = join(reward_server, admin_server, metrics_server);
    tokio::select! {
        res = servers => res?,
        _ = lifecycle => tracing::warn!("connections still open after the grace period; exiting"),
    }
    tracing::info!(live_episodes = scorer.live_episodes(), "stopped");
    Ok(())
}

/// Runs the servers to their end: the first error, or all stopped.
async fn join(
    reward: impl Future<Output = Result<(), tonic::transport::Error>>,
    admin: Option<impl Future<Output = Result<(), tonic::transport::Error>>>,
    metrics: impl Future<Output = anyhow::Result<()>>,
) -> anyhow::Result<()> {
    let admin = async {
        match admin {
            Some(s) => s.await.context("admin server"),
            None => Ok(()),
        }
    };
    let (r, a, m) = tokio::join!(reward, admin, metrics);
    r.context("gRPC server")?;
    a?;
    m
}

/// Both health names (the server's and RewardService's) report `status`.
async fn set_status(health: &HealthReporter, status: ServingStatus) {
    for name in ["", SERVICE_NAME] {
        health.set_service_status(name, status).await;
    }
}

/// The three listeners, bound before anything is served; prints the lines that scripts
/// and tests parse for the bound ports, `listening on` last.
struct Listeners {
    reward: TcpListener,
    metrics: TcpListener,
    /// Only with an admin token.
    admin: Option<TcpListener>,
}

impl Listeners {
    async fn bind(cfg: &ServeConfig) -> anyhow::Result<Self> {
        let listener = TcpListener::bind(cfg.listen)
            .await
            .with_context(|| format!("bind {}", cfg.listen))?;
        let addr = listener.local_addr()?;
        let metrics_listener = TcpListener::bind(cfg.metrics_listen)
            .await
            .with_context(|| format!("bind metrics {}", cfg.metrics_listen))?;
        let admin_listener = match &cfg.admin_token {
            Some(_) => Some(
                TcpListener::bind(cfg.admin_listen)
                    .await
                    .with_context(|| format!("bind admin {}", cfg.admin_listen))?,
            ),
            None => {
                tracing::info!("no admin token configured (--admin-token-file / GORDON_ADMIN_TOKEN): admin service disabled");
                None
            }
        };
        println!(
            "metrics listening on {}",
            metrics::local_addr(&metrics_listener)
        );
        if let Some(l) = &admin_listener {
            println!("admin listening on {}", l.local_addr()?);
        }
        println!("listening on {addr}");
        std::io::stdout().flush().ok();
        Ok(Self {
            reward: listener,
            metrics: metrics_listener,
            admin: admin_listener,
        })
    }
}

/// Loads the models off the reactor; health turns SERVING once a task is loaded.
fn spawn_loader(registry: Arc<ModelRegistry>, health: HealthReporter, scorer: Arc<Scorer>) {
    tokio::spawn(async move {
        let report = match tokio::task::spawn_blocking(move || registry.load_root()).await {
            Ok(r) => r,
            Err(e) => {
                tracing::error!(error = %e, "loading models panicked");
                return;
            }
        };
        let tasks = scorer.registry().tasks();
        if tasks.is_empty() {
            tracing::warn!(
                refused = report.refused.len(),
                "no model loaded: health stays NOT_SERVING"
            );
            return;
        }
        tracing::info!(
            ?tasks,
            loaded = report.loaded.len(),
            refused = report.refused.len(),
            "models loaded: SERVING"
        );
        set_status(&health, ServingStatus::Serving).await;
    });
}

/// Evicts idle episodes every quarter of the idle TTL (50 ms to 5 s).
fn spawn_sweeper(scorer: Arc<Scorer>, idle_ttl: Duration) {
    let every = (idle_ttl / 4).clamp(Duration::from_millis(50), Duration::from_secs(5));
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(every);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tick.tick().await;
            let s = scorer.clone();
            let _ = tokio::task::spawn_blocking(move || s.sweep()).await;
        }
    });
}

/// On SIGINT/SIGTERM: NOT_SERVING, stop accepting after the drain delay, end open streams
/// after the grace period; returns 5 s after that.
async fn lifecycle(
    cfg: &ServeConfig,
    health: &HealthReporter,
    stop_tx: watch::Sender<bool>,
    close_streams_tx: watch::Sender<bool>,
) {
    shutdown_signal().await;
    tracing::info!(
        drain_delay_ms = cfg.drain_delay.as_millis() as u64,
        "shutting down: NOT_SERVING"
    );
    set_status(health, ServingStatus::NotServing).await;
    tokio::time::sleep(cfg.drain_delay).await;
    tracing::info!(
        grace_ms = cfg.shutdown_grace.as_millis() as u64,
        "no longer accepting; draining open requests and streams"
    );
    let _ = stop_tx.send(true);
    tokio::time::sleep(cfg.shutdown_grace).await;
    tracing::info!("grace period over: ending open streams with UNAVAILABLE");
    let _ = close_streams_tx.send(true);
    // Whatever still holds a connection after this is cut.
    tokio::time::sleep(Duration::from_secs(5)).await;
}

/// Accepted connections with TCP_NODELAY: tonic sets it only on listeners it binds itself,
/// and Nagle + delayed ACKs add ~40 ms to small responses.
fn incoming(
    listener: TcpListener,
) -> impl tokio_stream::Stream<Item = std::io::Result<tokio::net::TcpStream>> {
    use tokio_stream::StreamExt;
    TcpListenerStream::new(listener).map(|s| {
        if let Ok(s) = &s {
            let _ = s.set_nodelay(true);
        }
        s
    })
}

async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("SIGTERM handler");
        tokio::select! {
            _ = ctrl_c => {},
            _ = term.recv() => {},
        }
    }
    #[cfg(not(unix))]
    ctrl_c.await.ok();
}
