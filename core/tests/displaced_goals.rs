//! The displaced-goal encoder term (`augment.encoder_displaced`) on a synthetic region task
//! shaped like PushCube: a cube pushed into a 10 cm disc stops 9 cm from its centre; a
//! "misplaced" push stops 14 cm short. TCC alone sees *that* the cube moved; the term has
//! to make the embedding say *where* it ended relative to the disc.

use std::path::Path;

use gordon_core::dataset::{Dataset, Reader};
use gordon_core::metrics::spearman_with_time;
use gordon_core::reward::RewardModel;
use gordon_core::train::train_model;
use gordon_core::TrainConfig;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

const FRAMES: usize = 30;

/// One push: the finger reaches the cube (frames 0–11), pushes it along +x until it is
/// `stop` from the disc's centre (12–23), then rests.
fn push(name: &str, stop: f32, success: bool, rng: &mut ChaCha8Rng) -> String {
    let y: f32 = rng.random_range(-0.1..0.1);
    let disc = [rng.random_range(0.0..0.1), y];
    let (from, to) = (
        disc[0] - 0.2,
        disc[0] - stop + rng.random_range(-0.005..0.005),
    );
    let mut lines = Vec::new();
    for t in 0..FRAMES {
        let s = ((t as f32 - 12.0) / 11.0).clamp(0.0, 1.0);
        let x = from + s * (to - from);
        let finger = if t < 12 {
            -0.5 + (t as f32 / 12.0) * (from - 0.04 + 0.5)
        } else {
            x - 0.04
        };
        let objects = vec![
            object("table", [0.0, 0.0, -0.4], [0.6, 1.2, 0.4]),
            object("cube", [x, y, 0.02], [0.02; 3]),
            object("disc", [disc[0], disc[1], 0.001], [0.1, 0.1, 1e-4]),
            object("finger", [finger, y, 0.02], [0.01, 0.02, 0.02]),
        ];
        let mut frame = json!({"episode": name, "step": t, "objects": objects});
        if t == FRAMES - 1 {
            frame["success"] = json!(success);
        }
        lines.push(frame.to_string());
    }
    lines.join("\n")
}

/// A box whose class is its id; the finger is the robot.
fn object(id: &str, center: [f32; 3], half_extents: [f32; 3]) -> serde_json::Value {
    let robot = id == "finger";
    json!({"id": id, "class": id, "robot": robot, "center": center, "half_extents": half_extents})
}

fn dataset(episodes: &[String]) -> Dataset {
    let mut reader = Reader::default();
    reader
        .read_str(Path::new("synthetic.jsonl"), &episodes.join("\n"))
        .unwrap();
    reader.finish(Path::new("synthetic.jsonl")).unwrap()
}

fn config(encoder_displaced: usize) -> TrainConfig {
    config_with(json!({"displaced_copies": 2, "displace_away": true,
                       "encoder_displaced": encoder_displaced, "encoder_margin": 1.0}))
}

fn config_with(augment: serde_json::Value) -> TrainConfig {
    serde_json::from_value(json!({
        "seed": 0,
        "steps": 300,
        "log_every": 50,
        "temperature": 0.1,
        "batch_demos": 4,
        "frames_per_demo": 8,
        "encoder": {"layers": 1, "hidden": 32, "heads": 2, "class_embedding": 8, "embedding": 16},
        "classifier": {"steps": 50},
        "lambda_rec": 0.05,
        "graph": {"edges": "relational", "position": "height", "scale": 0.1},
        "augment": augment
    }))
    .unwrap()
}

/// Final-frame distance to the goal embedding of each episode in `data`.
fn end_distances(model: &RewardModel, data: &Dataset) -> Vec<f32> {
    data.episodes
        .iter()
        .map(|ep| model.score_episode(ep).last().unwrap().distance)
        .collect()
}

/// Training pushes (10 into the disc, 3 stopped far short) and, from another stream,
/// fresh successes and misplaced pushes (stopped 14 cm from the disc's centre).
fn region_data() -> (Dataset, Dataset, Dataset) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut train: Vec<String> = (0..10)
        .map(|i| push(&format!("demo-{i}"), 0.09, true, &mut rng))
        .collect();
    train.extend((0..3).map(|i| push(&format!("fail-{i}"), 0.19, false, &mut rng)));
    let train = dataset(&train);
    // Fresh episodes from another stream: successes and misplaced pushes.
    let mut fresh = ChaCha8Rng::seed_from_u64(500_000);
    let successes = dataset(
        &(0..6)
            .map(|i| push(&format!("ok-{i}"), 0.09, true, &mut fresh))
            .collect::<Vec<_>>(),
    );
    let misplaced = dataset(
        &(0..6)
            .map(|i| push(&format!("short-{i}"), 0.14, false, &mut fresh))
            .collect::<Vec<_>>(),
    );
    (train, successes, misplaced)
}

#[test]
fn the_displaced_goal_term_makes_the_embedding_say_where_the_object_ended() {
    let (train, successes, misplaced) = region_data();

    // (fraction of pairs the success wins, mean of misplaced − success end distance in
    // units of the mean success start distance)
    let separation = |encoder_displaced: usize| {
        let (model, report) = train_model(&train, &config(encoder_displaced), "t", false).unwrap();
        let term: Vec<Option<f32>> = report.losses.iter().map(|l| l.displaced).collect();
        if encoder_displaced == 0 {
            assert!(
                term.iter().all(Option::is_none),
                "off, yet logged: {term:?}"
            );
        } else {
            let term: Vec<f32> = term
                .iter()
                .map(|d| d.expect("on: logged every time"))
                .collect();
            assert!(
                term.last() < term.first(),
                "the hinge is not being minimised: {term:?}"
            );
        }
        let (ok, short) = (
            end_distances(&model, &successes),
            end_distances(&model, &misplaced),
        );
        let start: f32 = successes
            .episodes
            .iter()
            .map(|ep| model.score_episode(ep)[0].distance)
            .sum::<f32>()
            / successes.episodes.len() as f32;
        let pairs = ok.iter().flat_map(|a| short.iter().map(move |b| (a, b)));
        let n = (ok.len() * short.len()) as f32;
        let wins = pairs.clone().filter(|(a, b)| a < b).count() as f32 / n;
        let gap = pairs.map(|(a, b)| b - a).sum::<f32>() / n / start;
        (wins, gap)
    };
    let (off, on) = (separation(0), separation(8));
    assert!(
        on.0 >= 0.95,
        "with the term, misplaced still wins: {on:?} (off {off:?})"
    );
    assert!(
        on.1 > off.1,
        "the term did not widen the gap: on {on:?}, off {off:?}"
    );
}

#[test]
fn progress_ordering_with_displaced_goals_ranks_the_end_and_keeps_the_rise() {
    let (train, successes, misplaced) = region_data();
    let cfg = config_with(json!({"displaced_copies": 2, "displace_away": true,
                                 "encoder_progress": 16, "progress_displaced": 3}));
    let (model, report) = train_model(&train, &cfg, "t", false).unwrap();
    let term: Vec<f32> = report
        .losses
        .iter()
        .map(|l| l.progress.expect("on: logged every time"))
        .collect();
    assert!(report.losses.iter().all(|l| l.displaced.is_none()));
    assert!(term.last() < term.first(), "not minimised: {term:?}");
    let (ok, short) = (
        end_distances(&model, &successes),
        end_distances(&model, &misplaced),
    );
    let wins = ok
        .iter()
        .flat_map(|a| short.iter().map(move |b| a < b))
        .filter(|w| *w)
        .count() as f32
        / (ok.len() * short.len()) as f32;
    assert!(wins >= 0.95, "misplaced still wins: {wins}");
    // The push phase (frames 12–23) rises: the reward's profile over it follows time.
    let rise: f32 = successes
        .episodes
        .iter()
        .map(|ep| {
            // Rewards within 1e-4 of each other are ties (float rounding, not order).
            let r: Vec<f64> = model.score_episode(ep)[12..24]
                .iter()
                .map(|s| (f64::from(s.reward) * 1e4).round() / 1e4)
                .collect();
            spearman_with_time(&r) as f32
        })
        .sum::<f32>()
        / successes.episodes.len() as f32;
    assert!(
        rise >= 0.9,
        "the reward does not rise along the push: {rise}"
    );
}
