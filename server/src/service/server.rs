//! Server lifecycle: load models, bind, serve RewardService + health + reflection, drain
//! on SIGINT/SIGTERM.
use std::io::Write;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use tokio::net::TcpListener;
use tokio_stream::wrappers::TcpListenerStream;
use tonic::transport::Server;
use tonic_health::ServingStatus;

use super::grpc::RewardApi;
use super::registry::ModelRegistry;
use super::scoring::{Limits, Scorer};
use crate::proto::{self, reward_service_server::RewardServiceServer};

#[derive(Debug, Clone)]
pub struct ServeConfig {
    pub models_dir: PathBuf,
    pub listen: SocketAddr,
    pub max_message_bytes: usize,
    pub max_frames_per_request: usize,
}

const SERVICE_NAME: &str = "gordon.v1.RewardService";

pub async fn run(cfg: ServeConfig) -> anyhow::Result<()> {
    let (registry, report) = ModelRegistry::load_dir(&cfg.models_dir);
    if registry.is_empty() {
        tracing::warn!(dir = %cfg.models_dir.display(), refused = report.refused.len(), "no model loaded: health stays NOT_SERVING");
    }
    let scorer = Arc::new(Scorer::new(Arc::new(registry), Limits { max_frames: cfg.max_frames_per_request }));

    let (health, health_service) = tonic_health::server::health_reporter();
    let status = if scorer.registry().is_empty() { ServingStatus::NotServing } else { ServingStatus::Serving };
    health.set_service_status("", status).await;
    health.set_service_status(SERVICE_NAME, status).await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
        .build_v1()
        .context("reflection service")?;
    let api = RewardServiceServer::new(RewardApi::new(scorer.clone()))
        .max_decoding_message_size(cfg.max_message_bytes)
        .max_encoding_message_size(cfg.max_message_bytes);

    let listener = TcpListener::bind(cfg.listen).await.with_context(|| format!("bind {}", cfg.listen))?;
    let addr = listener.local_addr()?;
    tracing::info!(%addr, tasks = ?scorer.registry().tasks(), "serving");
    // One line on stdout that scripts and tests parse for the bound port.
    println!("listening on {addr}");
    std::io::stdout().flush().ok();

    Server::builder()
        .add_service(health_service)
        .add_service(reflection)
        .add_service(api)
        .serve_with_incoming_shutdown(TcpListenerStream::new(listener), async move {
            shutdown_signal().await;
            tracing::info!("shutting down: NOT_SERVING, draining in-flight requests");
            health.set_service_status("", ServingStatus::NotServing).await;
            health.set_service_status(SERVICE_NAME, ServingStatus::NotServing).await;
        })
        .await
        .context("gRPC server")?;
    tracing::info!(live_episodes = scorer.live_episodes(), "stopped");
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).expect("SIGTERM handler");
        tokio::select! {
            _ = ctrl_c => {},
            _ = term.recv() => {},
        }
    }
    #[cfg(not(unix))]
    ctrl_c.await.ok();
}
