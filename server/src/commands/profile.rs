//! `gordon profile`: a bundle's reward along each trajectory of a dataset.
use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use gordon_core::metrics::{discrimination, spearman_with_time};
use gordon_core::{Bundle, Dataset};

#[derive(clap::Args, Debug)]
pub struct ProfileArgs {
    /// Bundle version directory (holding manifest.json).
    #[arg(long, env = "GORDON_MODEL")]
    model: PathBuf,
    /// Dataset directory or file.
    #[arg(long, env = "GORDON_DEMOS")]
    demos: PathBuf,
    /// Per-frame CSV: episode, step, t, reward, distance, goal_prob, goal.
    #[arg(long)]
    csv: Option<PathBuf>,
}

pub fn run(args: ProfileArgs) -> anyhow::Result<()> {
    let bundle = Bundle::load(&args.model, &gordon_core::device::inference())?;
    let data = Dataset::read(&args.demos)?;
    let mut csv = match &args.csv {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("create {}", p.display()))?,
        )),
        None => None,
    };
    if let Some(w) = csv.as_mut() {
        writeln!(w, "episode,success,step,t,reward,distance,goal_prob,goal")?;
    }
    let s = bundle.model.params.distance_scale;
    let (mut pos, mut neg) = (vec![], vec![]);
    println!(
        "{:<24} {:>7} {:>6} {:>9} {:>9} {:>9} {:>6}",
        "episode", "success", "frames", "first", "last", "spearman", "goal"
    );
    for ep in &data.episodes {
        let frames: Vec<&[_]> = ep.frames.iter().map(|f| f.objects.as_slice()).collect();
        for (i, o) in frames.iter().enumerate() {
            bundle
                .model
                .scene
                .check(o)
                .with_context(|| format!("{} step {}", ep.id, ep.frames[i].step))?;
        }
        let scores = bundle.model.score_trajectory(&frames);
        let dense: Vec<f64> = scores.iter().map(|x| x.dense(s) as f64).collect();
        let goals = scores.iter().filter(|x| x.goal).count();
        println!(
            "{:<24} {:>7} {:>6} {:>9.3} {:>9.3} {:>9.3} {:>6}",
            ep.id,
            ep.success,
            ep.len(),
            dense[0],
            dense[dense.len() - 1],
            spearman_with_time(&dense),
            goals
        );
        if let Some(w) = csv.as_mut() {
            for (i, (f, x)) in ep.frames.iter().zip(&scores).enumerate() {
                let t = i as f64 / (ep.len().max(2) - 1) as f64;
                writeln!(
                    w,
                    "{},{},{},{t:.5},{},{},{},{}",
                    ep.id, ep.success, f.step, x.reward, x.distance, x.goal_prob, x.goal
                )?;
            }
        }
        if ep.success {
            pos.push(dense)
        } else {
            neg.push(dense)
        }
    }
    println!(
        "rho (dense reward, successes / failures): {:?}",
        discrimination(&pos, &neg)
    );
    Ok(())
}
