//! `gordon train`
use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Context;
use gordon_core::config::SubtaskMode;
use gordon_core::{Dataset, TrainConfig};

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// Dataset directory (`*.jsonl`; failures in files named `*fail*` or with `success: false`).
    #[arg(long, env = "GORDON_DEMOS")]
    demos: PathBuf,
    /// Task name clients put in requests.
    #[arg(long, env = "GORDON_TASK")]
    task: String,
    /// Bundle root for the task; the model goes to `OUT/<version>/`.
    #[arg(long, env = "GORDON_OUT")]
    out: PathBuf,
    /// Overrides the config's seed.
    #[arg(long, env = "GORDON_SEED")]
    seed: Option<u64>,
    /// Overrides the config's encoder training steps.
    #[arg(long, env = "GORDON_STEPS")]
    steps: Option<usize>,
    /// JSON training config; missing fields take the DESIGN defaults.
    #[arg(long, env = "GORDON_TRAIN_CONFIG")]
    config: Option<PathBuf>,
    /// `auto`: discover subtasks on the full-task model and train one model per subtask.
    #[arg(long, env = "GORDON_SUBTASKS", value_enum)]
    subtasks: Option<SubtasksArg>,
    /// Progress bar even when stderr is not a terminal.
    #[arg(long, env = "GORDON_PROGRESS")]
    progress: bool,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum SubtasksArg {
    Off,
    Auto,
}

pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    let mut cfg = match &args.config {
        Some(p) => TrainConfig::from_json(
            &std::fs::read_to_string(p).with_context(|| format!("read {}", p.display()))?,
        )
        .with_context(|| format!("{}: invalid training config", p.display()))?,
        None => TrainConfig::default(),
    };
    if let Some(s) = args.seed {
        cfg.seed = s;
    }
    if let Some(s) = args.steps {
        cfg.steps = s;
    }
    match args.subtasks {
        Some(SubtasksArg::Auto) => cfg.subtasks = SubtaskMode::Auto,
        Some(SubtasksArg::Off) => cfg.subtasks = SubtaskMode::Off,
        None => {}
    }
    let dataset = Dataset::read(&args.demos)?;
    tracing::info!("dataset {}: {dataset}", args.demos.display());
    let progress = args.progress || std::io::stderr().is_terminal();
    let outcome = gordon_core::train::train(&dataset, &args.task, &args.out, &cfg, progress)?;
    let r = &outcome.report;
    // Machine-readable summary on stdout.
    println!(
        "{}",
        serde_json::json!({
            "bundle": outcome.bundle_dir,
            "task": args.task,
            "seconds": r.total_seconds,
            "seconds_per_step": r.seconds_per_step,
            "rho": r.rho,
            "validation_spearman_mean": r.validation_spearman_mean,
            "goal_validation": r.goal_validation,
            "goal_threshold": r.goal_threshold,
            "subtasks": outcome.discovery.as_ref().map(|d| d.result.subtasks),
            "discovery_quality": outcome.discovery.as_ref().and_then(|d| d.result.quality.clone()),
            "uvd_subtasks": outcome.discovery.as_ref().and_then(|d| d.uvd.as_ref().map(|u| u.subtasks)),
            "uvd_quality": outcome.discovery.as_ref().and_then(|d| d.uvd.as_ref().and_then(|u| u.quality.clone())),
            "subtask_validation": outcome.subtask_reports.iter().map(|r| serde_json::json!({
                "spearman_mean": r.validation_spearman_mean, "spearman_min": r.validation_spearman_min,
                "goal_threshold": r.goal_threshold, "goal_validation": r.goal_validation})).collect::<Vec<_>>(),
        })
    );
    Ok(())
}
