//! `gordon discover`: subtask discovery on a full-task model's reward profiles.
use std::path::PathBuf;

use anyhow::Context;
use clap::ValueEnum;
use gordon_core::discovery::{self, Method, UvdConfig};
use gordon_core::{Bundle, Dataset};

use super::plot;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum MethodArg {
    /// Peaks of the learned reward's gradient (ours).
    Gordon,
    /// Distance-to-final-frame maxima in embedding space (UVD-style baseline).
    Uvd,
}

#[derive(clap::Args, Debug)]
pub struct DiscoverArgs {
    /// Full-task bundle version directory.
    #[arg(long, env = "GORDON_MODEL")]
    model: PathBuf,
    /// Demonstrations (successful episodes are segmented).
    #[arg(long, env = "GORDON_DEMOS")]
    demos: PathBuf,
    #[arg(long, value_enum, default_value_t = MethodArg::Gordon)]
    method: MethodArg,
    /// Draw each demo's profile with detected boundaries (dashed) and stage endings (stars).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Discovery parameters (JSON); defaults: the bundle's own, else DESIGN defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Write the full result (per-demo boundaries, quality) as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

pub fn run(args: DiscoverArgs) -> anyhow::Result<()> {
    let bundle = Bundle::load(&args.model, &gordon_core::device::inference())?;
    let data = Dataset::read(&args.demos)?;
    let demos: Vec<_> = data.successes().collect();
    anyhow::ensure!(
        !demos.is_empty(),
        "{}: no successful demos",
        args.demos.display()
    );
    let text = args
        .config
        .as_ref()
        .map(|p| std::fs::read_to_string(p).with_context(|| format!("read {}", p.display())))
        .transpose()?;
    let method = match args.method {
        MethodArg::Gordon => Method::Gordon(match &text {
            Some(t) => serde_json::from_str(t).context("discovery config")?,
            None => bundle
                .manifest
                .discovery
                .as_ref()
                .map(|d| d.config.clone())
                .unwrap_or_default(),
        }),
        MethodArg::Uvd => Method::Uvd(match &text {
            Some(t) => serde_json::from_str::<UvdConfig>(t).context("uvd config")?,
            None => UvdConfig::default(),
        }),
    };
    let result = discovery::run(&bundle.model, &demos, &method);
    println!(
        "method {}: M = {} over {} demos",
        result.method,
        result.subtasks,
        result.demos.len()
    );
    for d in &result.demos {
        println!(
            "  {:<20} frames {:>4}  boundaries {:?}  annotated {:?}",
            d.episode,
            d.frames,
            round(&d.boundaries),
            d.annotated.as_deref().map(round)
        );
    }
    if let Some(q) = &result.quality {
        println!(
            "quality: count accuracy {:.3}, mean |boundary error| {} (normalised time, {} annotated demos)",
            q.count_accuracy,
            q.mean_abs_boundary_error.map_or("n/a".into(), |e| format!("{e:.4}")),
            q.annotated_demos
        );
    }
    if let Some(p) = &args.plot {
        let profiles: Vec<Vec<f64>> = discovery::profiles(&bundle.model, &demos)
            .into_iter()
            .map(|(_, p)| p)
            .collect();
        plot::profiles(
            p,
            &format!(
                "{} — {} (M = {})",
                bundle.manifest.task, result.method, result.subtasks
            ),
            &profiles,
            &result,
        )?;
        println!("plot: {}", p.display());
    }
    if let Some(p) = &args.json {
        std::fs::write(p, serde_json::to_string_pretty(&result)?)
            .with_context(|| format!("write {}", p.display()))?;
    }
    Ok(())
}

fn round(v: &[f32]) -> Vec<f32> {
    v.iter().map(|x| (x * 1000.0).round() / 1000.0).collect()
}
