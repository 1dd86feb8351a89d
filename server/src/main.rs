//! `gordon`: train reward models, serve them over gRPC, inspect reward profiles.
use std::net::SocketAddr;
use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};

mod commands;

#[derive(Parser, Debug)]
#[command(name = "gordon", version, about = "GORDON: object-centric learned rewards for robot RL")]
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
}

#[derive(clap::Args, Debug)]
struct ServeArgs {
    /// Directory of bundles: `<task>/<version>/manifest.json`.
    #[arg(long, env = "GORDON_MODELS_DIR", default_value = "models")]
    models_dir: PathBuf,
    /// Address to listen on; port 0 picks a free port (printed as `listening on HOST:PORT`).
    #[arg(long, env = "GORDON_LISTEN", default_value = "127.0.0.1:50051")]
    listen: SocketAddr,
    /// Largest gRPC message accepted or sent.
    #[arg(long, env = "GORDON_MAX_MESSAGE_BYTES", default_value_t = 16 * 1024 * 1024)]
    max_message_bytes: usize,
    /// Most frames in one request.
    #[arg(long, env = "GORDON_MAX_FRAMES_PER_REQUEST", default_value_t = 4096)]
    max_frames_per_request: usize,
}

fn init_tracing(format: LogFormat) {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_env("GORDON_LOG").unwrap_or_else(|_| EnvFilter::new("info"));
    // Logs go to stderr: stdout carries the `listening on` line and command output.
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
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
        Command::Serve(args) => {
            let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
            rt.block_on(gordon::service::run(gordon::service::ServeConfig {
                models_dir: args.models_dir,
                listen: args.listen,
                max_message_bytes: args.max_message_bytes,
                max_frames_per_request: args.max_frames_per_request,
            }))
        }
    }
}
