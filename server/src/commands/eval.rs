//! `gordon eval`: the reward-quality report (DESIGN 2.8): ρ on validation successes vs
//! failures, clean and under detection noise, for ours, the robot-included ablation and
//! the GraphIRL-style baseline; with `--negatives DIR`, hard negatives by kind against
//! fresh successes (end_win, ρ, goal_fp; goal recall and Spearman on the successes).
use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::ValueEnum;
use gordon_core::eval::negatives::{CleanNoisy, NegativeSet, NegativesReport};
use gordon_core::eval::{evaluate, EvalError, EvalInput, Variant};
use gordon_core::noise::DetectionNoise;
use gordon_core::{Bundle, Dataset, TrainConfig};
use serde_json::json;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum VariantArg {
    /// Ours: `--model`, or trained on the training demos with the config.
    Ours,
    /// Ours trained and scored with robot flags cleared (robot nodes unmasked).
    Robot,
    /// GraphIRL-style encoder (box features + centre distances, MLPs, mean pooling), TCC-trained.
    Graphirl,
}

impl From<VariantArg> for Variant {
    fn from(v: VariantArg) -> Self {
        match v {
            VariantArg::Ours => Variant::Ours,
            VariantArg::Robot => Variant::Robot,
            VariantArg::Graphirl => Variant::Graphirl,
        }
    }
}

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Training demos (directory or .jsonl, the trainer's format).
    #[arg(long, env = "GORDON_DEMOS")]
    demos: PathBuf,
    /// Validation episodes: successes and failures (`success: false`, or files named `*fail*`).
    #[arg(long, env = "GORDON_VAL")]
    val: PathBuf,
    /// Our bundle version directory; without it `ours` is trained on --demos.
    #[arg(long, env = "GORDON_MODEL")]
    model: Option<PathBuf>,
    /// JSON training config for the trained variants (default: the bundle's own training
    /// config with --model, else the DESIGN defaults).
    #[arg(long, env = "GORDON_TRAIN_CONFIG")]
    config: Option<PathBuf>,
    /// Overrides the config's encoder training steps.
    #[arg(long, env = "GORDON_STEPS")]
    steps: Option<usize>,
    /// Overrides the config's seed.
    #[arg(long, env = "GORDON_SEED")]
    seed: Option<u64>,
    /// Variants to evaluate.
    #[arg(
        long,
        env = "GORDON_EVAL_VARIANTS",
        value_enum,
        value_delimiter = ',',
        default_value = "ours,robot,graphirl"
    )]
    variants: Vec<VariantArg>,
    /// Seed of the detection noise.
    #[arg(long, env = "GORDON_NOISE_SEED", default_value_t = 0)]
    noise_seed: u64,
    /// Centre noise σ per axis (dataset units; 0.01 = 1 cm).
    #[arg(long, env = "GORDON_CENTER_SIGMA", default_value_t = 0.01)]
    center_sigma: f32,
    /// Half-extent relative scale noise σ per axis.
    #[arg(long, env = "GORDON_SCALE_SIGMA", default_value_t = 0.05)]
    scale_sigma: f32,
    /// Perturb the robot's boxes too (true: every box, DESIGN 2.8); false: the robot's
    /// boxes stay as recorded, as from its own kinematics (a rest-gated bonus needs them).
    #[arg(long, env = "GORDON_NOISE_ROBOTS", default_value_t = true, action = clap::ArgAction::Set)]
    noise_robots: bool,
    /// Hard negatives: a directory of `<kind>.jsonl` files (unsuccessful episodes, one kind
    /// of negative per file), scored against the fresh successes per variant and kind.
    #[arg(long, env = "GORDON_EVAL_NEGATIVES")]
    negatives: Option<PathBuf>,
    /// Fresh successes for --negatives (directory or .jsonl; its successes are used).
    /// Default: the successes in --val.
    #[arg(long, env = "GORDON_EVAL_FRESH", requires = "negatives")]
    fresh: Option<PathBuf>,
    /// Write the report (every number; timings under `timings`) as JSON.
    #[arg(long, env = "GORDON_EVAL_OUT")]
    out: Option<PathBuf>,
    /// Progress bars even when stderr is not a terminal.
    #[arg(long, env = "GORDON_PROGRESS")]
    progress: bool,
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    for (name, v) in [
        ("center-sigma", args.center_sigma),
        ("scale-sigma", args.scale_sigma),
    ] {
        anyhow::ensure!(
            v.is_finite() && v >= 0.0,
            "--{name} must be finite and >= 0 (got {v})"
        );
    }
    anyhow::ensure!(
        !args.variants.is_empty(),
        "--variants: name at least one of ours, robot, graphirl"
    );
    let bundle = match &args.model {
        Some(dir) => Some(
            Bundle::load(dir, &gordon_core::device::inference())
                .with_context(|| format!("--model {}", dir.display()))?,
        ),
        None => None,
    };
    let mut cfg = match (&args.config, &bundle) {
        (Some(p), _) => TrainConfig::from_json(
            &std::fs::read_to_string(p).with_context(|| format!("read {}", p.display()))?,
        )
        .with_context(|| format!("{}: invalid training config", p.display()))?,
        (None, Some(b)) => match b.manifest.training.get("config") {
            Some(c) => serde_json::from_value(c.clone())
                .with_context(|| format!("{}: the manifest's training config", b.dir.display()))?,
            None => TrainConfig::default(),
        },
        (None, None) => TrainConfig::default(),
    };
    if let Some(s) = args.steps {
        cfg.steps = s;
    }
    if let Some(s) = args.seed {
        cfg.seed = s;
    }
    cfg.validate()
        .map_err(|e| anyhow::anyhow!("invalid training config: {e}"))?;
    let train =
        Dataset::read(&args.demos).with_context(|| format!("--demos {}", args.demos.display()))?;
    let val = Dataset::read(&args.val).with_context(|| format!("--val {}", args.val.display()))?;
    tracing::info!("training set {}: {train}", args.demos.display());
    tracing::info!("validation set {}: {val}", args.val.display());
    let negatives = load_negatives(
        args.negatives.as_deref(),
        args.fresh.as_deref(),
        &val,
        &args.val,
    )?;
    let noise = DetectionNoise {
        center_sigma: args.center_sigma,
        scale_sigma: args.scale_sigma,
        seed: args.noise_seed,
        robots: args.noise_robots,
    };
    let variants: Vec<Variant> = args.variants.iter().map(|v| (*v).into()).collect();
    let progress = args.progress || std::io::stderr().is_terminal();
    let model = bundle.as_ref().map(|b| {
        (&b.model, json!({"source": "bundle", "dir": b.dir, "task": b.manifest.task, "version": b.manifest.version, "hash": b.hash}))
    });
    let started = std::time::Instant::now();
    let input = EvalInput {
        train: &train,
        val: &val,
        model,
        cfg: &cfg,
        noise,
        variants: &variants,
        negatives: negatives.as_ref(),
        progress,
    };
    let outcome = evaluate(input).map_err(|e| match &e {
        EvalError::Validation(_) => anyhow::anyhow!("--val {}: {e}", args.val.display()),
        EvalError::Negatives(_) => anyhow::anyhow!("--negatives: {e}"),
        EvalError::Train(_) | EvalError::Variant { .. } => {
            anyhow::anyhow!("--demos {}: {e}", args.demos.display())
        }
    })?;
    let total_seconds = started.elapsed().as_secs_f64();
    let r = &outcome.report;

    println!(
        "validation: {} successes, {} failures; noise: centre σ {}, scale σ {}, seed {}{}",
        r.val_successes,
        r.val_failures,
        noise.center_sigma,
        noise.scale_sigma,
        noise.seed,
        if noise.robots {
            ""
        } else {
            ", robot boxes exact"
        }
    );
    println!(
        "{:<10} {:>10} {:>10} {:>12}",
        "variant", "rho", "rho_noise", "train_s"
    );
    let fmt = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.4}"));
    for v in &variants {
        let name = v.name();
        if let (Some(x), Some(t)) = (r.variants.get(name), outcome.timings.get(name)) {
            println!(
                "{:<10} {:>10} {:>10} {:>12.1}",
                name,
                fmt(x.rho),
                fmt(x.rho_noise),
                t.train_seconds
            );
        }
    }
    if let Some(n) = &r.negatives {
        print_negatives(n, &variants);
    }
    if let Some(out) = &args.out {
        let mut doc = serde_json::to_value(r).expect("report serialises");
        doc["inputs"] = json!({"demos": args.demos, "val": args.val, "model": args.model, "config": args.config});
        if args.negatives.is_some() {
            doc["inputs"]["negatives"] = json!(args.negatives);
            doc["inputs"]["fresh"] = json!(args.fresh);
        }
        doc["timings"] = json!({"variants": outcome.timings, "total_seconds": total_seconds});
        let text = serde_json::to_string_pretty(&doc).expect("report serialises");
        std::fs::write(out, text + "\n").with_context(|| format!("write {}", out.display()))?;
        println!("report written to {}", out.display());
    }
    Ok(())
}

/// `--negatives DIR` with the fresh successes: `--fresh`'s successes, else --val's.
fn load_negatives(
    dir: Option<&Path>,
    fresh: Option<&Path>,
    val: &Dataset,
    val_path: &Path,
) -> anyhow::Result<Option<NegativeSet>> {
    let Some(dir) = dir else { return Ok(None) };
    let set = match fresh {
        Some(p) => {
            let data = Dataset::read(p).with_context(|| format!("--fresh {}", p.display()))?;
            NegativeSet::read(dir, &data, p)
        }
        None => NegativeSet::read(dir, val, val_path),
    };
    let set = set.context(if fresh.is_some() {
        "--negatives / --fresh"
    } else {
        "--negatives (fresh successes: those in --val)"
    })?;
    tracing::info!(
        "fresh successes {}: {}",
        set.fresh_source.display(),
        set.fresh
    );
    for k in &set.kinds {
        tracing::info!("negatives {} ({}): {}", k.name, k.file.display(), k.data);
    }
    Ok(Some(set))
}

/// One row per variant × kind (end_win, ρ, goal_fp; clean / noisy), then the fresh
/// successes' goal recall and Spearman per variant.
fn print_negatives(n: &NegativesReport, variants: &[Variant]) {
    let f = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.3}"));
    let pair = |c: Option<f64>, n: Option<f64>| format!("{}/{}", f(c), f(n));
    println!(
        "negatives {}: {} kinds; fresh successes: {} from {} (each cell clean/noisy)",
        n.dir.display(),
        n.kinds.len(),
        n.fresh.episodes,
        n.fresh.source.display()
    );
    println!(
        "{:<10} {:<16} {:>5} {:>13} {:>13} {:>13}",
        "variant", "kind", "eps", "end_win", "rho", "goal_fp"
    );
    for v in variants {
        for (kind, CleanNoisy { clean: c, noisy: z }) in
            n.variants.get(v.name()).into_iter().flat_map(|x| &x.kinds)
        {
            println!(
                "{:<10} {:<16} {:>5} {:>13} {:>13} {:>13}",
                v.name(),
                kind,
                c.episodes,
                pair(c.end_win, z.end_win),
                pair(c.rho, z.rho),
                pair(c.goal_fp, z.goal_fp)
            );
        }
    }
    let b = &n.masked_bound;
    println!(
        "fresh successes: objects still for {:.0} % of the frames; a robot-masked reward's Spearman is at most {:.3} (mean; least {:.3})",
        100.0 * b.still_fraction,
        b.spearman_mean,
        b.spearman_min
    );
    println!(
        "{:<10} {:<16} {:>5} {:>13} {:>13} {:>13} {:>13}",
        "variant", "fresh", "eps", "goal_recall", "goal_fires", "spearman", "spearman_min"
    );
    for v in variants {
        if let Some(x) = n.variants.get(v.name()) {
            let CleanNoisy { clean: c, noisy: z } = &x.fresh;
            let (rc, fc) = (
                pair(c.goal_recall, z.goal_recall),
                pair(c.goal_fires_episodes, z.goal_fires_episodes),
            );
            let (sm, smin) = (
                pair(Some(c.spearman_mean), Some(z.spearman_mean)),
                pair(Some(c.spearman_min), Some(z.spearman_min)),
            );
            println!(
                "{:<10} {:<16} {:>5} {:>13} {:>13} {:>13} {:>13}",
                v.name(),
                "successes",
                c.episodes,
                rc,
                fc,
                sm,
                smin
            );
        }
    }
}
