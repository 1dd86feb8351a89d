//! What the synthetic-task integration tests share: boxes in the dataset format, datasets from
//! JSON lines, one training at a time, and the dense reward's mean Spearman with time.

use std::path::Path;
use std::sync::{Mutex, MutexGuard};

use gordon_core::dataset::{Dataset, Reader};
use gordon_core::metrics::spearman_with_time;
use gordon_core::reward::RewardModel;
use gordon_core::TrainConfig;
use serde_json::json;

/// A box whose class is its id; `finger` is the robot.
pub fn object(id: &str, center: [f32; 3], half_extents: [f32; 3]) -> serde_json::Value {
    let robot = id == "finger";
    json!({"id": id, "class": id, "robot": robot, "center": center, "half_extents": half_extents})
}

/// One episode as dataset JSON lines: frame `t` holds `frames[t]`'s boxes, the last one
/// `success`.
pub fn episode_lines(name: &str, frames: Vec<Vec<serde_json::Value>>, success: bool) -> String {
    let last = frames.len().saturating_sub(1);
    frames
        .into_iter()
        .enumerate()
        .map(|(t, objects)| {
            let mut frame = json!({"episode": name, "step": t, "objects": objects});
            if t == last {
                frame["success"] = json!(success);
            }
            frame.to_string()
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// The small training config these tests share (a 1-layer, 32-wide encoder, `steps`
/// encoder steps, 50 classifier steps), with `extra`'s top-level keys added or replaced.
pub fn small_config(steps: usize, extra: serde_json::Value) -> TrainConfig {
    let mut cfg = json!({
        "seed": 0,
        "steps": steps,
        "log_every": 50,
        "temperature": 0.1,
        "batch_demos": 4,
        "frames_per_demo": 8,
        "encoder": {"layers": 1, "hidden": 32, "heads": 2, "class_embedding": 8, "embedding": 16},
        "classifier": {"steps": 50},
        "lambda_rec": 0.05,
        "graph": {"edges": "relational", "position": "height", "scale": 0.1}
    });
    for (k, v) in extra.as_object().expect("an object of settings") {
        cfg[k] = v.clone();
    }
    serde_json::from_value(cfg).unwrap()
}

/// A dataset from episodes of JSON lines.
pub fn dataset(episodes: &[String]) -> Dataset {
    let mut reader = Reader::default();
    reader
        .read_str(Path::new("synthetic.jsonl"), &episodes.join("\n"))
        .unwrap();
    reader.finish(Path::new("synthetic.jsonl")).unwrap()
}

/// burn's random generator is global to the process: trainings in parallel test threads
/// would draw from it in turn and differ from run to run, so these tests train one at a time.
pub fn one_at_a_time() -> MutexGuard<'static, ()> {
    static TRAINING: Mutex<()> = Mutex::new(());
    TRAINING.lock().unwrap_or_else(|e| e.into_inner())
}

/// The mean over `data`'s episodes of the dense reward's Spearman with time.
pub fn mean_spearman(model: &RewardModel, data: &Dataset) -> f64 {
    let s = model.params.distance_scale;
    data.episodes
        .iter()
        .map(|ep| {
            let dense: Vec<f64> = model
                .score_episode(ep)
                .iter()
                .map(|x| f64::from(x.dense(s)))
                .collect();
            spearman_with_time(&dense)
        })
        .sum::<f64>()
        / data.episodes.len() as f64
}
