//! The training levers on a synthetic region task shaped like PushCube (the displaced-goal
//! encoder term `augment.encoder_displaced`, the progress ordering, the raised-goal term, the approach term, the placement gate): a cube pushed into a 10 cm disc stops 9 cm from its centre; a
//! "misplaced" push stops 14 cm short. TCC alone sees *that* the cube moved; the term has
//! to make the embedding say *where* it ended relative to the disc.

mod common;

use common::{dataset, episode_lines, mean_spearman, object, one_at_a_time, small_config};
use gordon_core::dataset::Dataset;
use gordon_core::eval::negatives::MaskedBound;
use gordon_core::eval::{evaluate, EvalInput, Variant};
use gordon_core::metrics::spearman_with_time;
use gordon_core::noise::DetectionNoise;
use gordon_core::reward::RewardModel;
use gordon_core::train::{self, train_model};
use gordon_core::{device, Bundle, TrainConfig};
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
    let frames = (0..FRAMES)
        .map(|t| {
            let s = ((t as f32 - 12.0) / 11.0).clamp(0.0, 1.0);
            let x = from + s * (to - from);
            let finger = if t < 12 {
                -0.5 + (t as f32 / 12.0) * (from - 0.04 + 0.5)
            } else {
                x - 0.04
            };
            vec![
                object("table", [0.0, 0.0, -0.4], [0.6, 1.2, 0.4]),
                object("cube", [x, y, 0.02], [0.02; 3]),
                object("disc", [disc[0], disc[1], 0.001], [0.1, 0.1, 1e-4]),
                object("finger", [finger, y, 0.02], [0.01, 0.02, 0.02]),
            ]
        })
        .collect();
    episode_lines(name, frames, success)
}

fn config(encoder_displaced: usize) -> TrainConfig {
    config_with(json!({"displaced_copies": 2, "displace_away": true,
                       "encoder_displaced": encoder_displaced, "encoder_margin": 1.0}))
}

fn config_with(augment: serde_json::Value) -> TrainConfig {
    small_config(300, json!({"augment": augment}))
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
    let _one = one_at_a_time();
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
    let _one = one_at_a_time();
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

#[test]
fn the_approach_term_rises_while_the_finger_reaches_and_every_frame_must_carry_the_finger() {
    let _one = one_at_a_time();
    let (train, successes, _) = region_data();
    let mut cfg = config_with(json!({}));
    let (masked, _) = train_model(&train, &cfg, "t", false).unwrap();
    cfg.approach.weight = 0.5;
    let (model, _) = train_model(&train, &cfg, "t", false).unwrap();
    assert_eq!(model.scene.effector.as_deref(), Some("finger"));
    let a = model.params.approach.clone().expect("fitted");
    assert_eq!(a.object, "cube");
    // The finger touches the cube's back face (4 cm between centres) when it moves.
    assert!((a.contact - 0.04).abs() < 1e-3, "{a:?}");
    assert!(a.start > 0.25, "{a:?}");
    for ep in &successes.episodes {
        let (with, without) = (model.score_episode(ep), masked.score_episode(ep));
        // Robot masked: nothing in the graph changes while the finger reaches (frames 0–12).
        assert!(without[..13]
            .iter()
            .all(|x| x.distance == without[0].distance));
        // The term rises over the reach and is 0 from contact on.
        let term: Vec<f32> = with.iter().map(|x| x.approach).collect();
        assert!(term[..12].windows(2).all(|w| w[1] > w[0]), "{term:?}");
        assert!(
            term[0] < -0.3 && term[13..].iter().all(|&t| t.abs() < 1e-3),
            "{term:?}"
        );
        for x in &with {
            let s = model.params.distance_scale;
            assert_eq!(x.dense(s), -s * x.distance + x.approach);
        }
    }
    // The bundle keeps the effector and the term: the loaded model scores the same.
    let dir = std::env::temp_dir().join(format!("gordon-approach-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = train::train(&train, "approach", &dir, &cfg, false).unwrap();
    let loaded = Bundle::load(&out.bundle_dir, &device::inference()).unwrap();
    assert_eq!(loaded.model.scene.effector, model.scene.effector);
    assert_eq!(loaded.model.params.approach, model.params.approach);
    let ep = &successes.episodes[0];
    assert_eq!(loaded.model.score_episode(ep), model.score_episode(ep));
    std::fs::remove_dir_all(&dir).unwrap();
    // `gordon eval`'s robot-included ablation and GraphIRL-style baseline clear the robot
    // flags, so they train without the term (they have no effector to find) instead of
    // failing.
    let report = evaluate(EvalInput {
        train: &train,
        val: &train,
        model: Some((&model, json!({}))),
        cfg: &cfg,
        noise: DetectionNoise::default(),
        variants: &[Variant::Ours, Variant::Robot, Variant::Graphirl],
        negatives: None,
        progress: false,
    })
    .expect("both variants")
    .report;
    assert!(report.variants.contains_key("robot") && report.variants.contains_key("graphirl"));
    // Without the term the reward is tied over the reach, so its Spearman is at most the
    // masked bound; the term is what lets it past.
    let bound = MaskedBound::of(&successes).spearman_mean;
    let (on, off) = (
        mean_spearman(&model, &successes),
        mean_spearman(&masked, &successes),
    );
    assert!(
        off <= bound + 1e-9 && on > bound && on > 0.95,
        "Spearman with the term {on}, without {off}, masked bound {bound}"
    );
    // A frame without the effector is refused, naming the field and the id.
    let frame = &successes.episodes[0].frames[0].objects;
    let without_finger: Vec<_> = frame.iter().filter(|o| !o.robot).cloned().collect();
    assert!(masked.scene.check(&without_finger).is_ok());
    let err = model.scene.check(&without_finger).unwrap_err();
    assert_eq!(err.field, "objects");
    assert!(err.reason.contains("'finger'"), "{err}");
}

#[test]
fn the_placement_gate_fires_only_with_the_cube_where_the_demos_leave_it_against_the_disc() {
    let _one = one_at_a_time();
    let (train, successes, misplaced) = region_data();
    let mut cfg = config_with(json!({}));
    cfg.placement.enabled = true;
    let (model, _) = train_model(&train, &cfg, "t", false).unwrap();
    assert!(model.scene.slot_centres);
    let g = model.params.placement.clone().expect("fitted");
    // The disc, not the table: the cube ends 9 cm short of the disc's centre in x wherever
    // the disc is, while the table stays put under discs drawn 10 cm apart.
    assert_eq!(
        (g.object.as_str(), g.target.as_str()),
        ("cube", "disc"),
        "{g:?}"
    );
    assert!(
        (g.offset[0] + 0.09).abs() < 0.005 && g.offset[1].abs() < 1e-6,
        "{g:?}"
    );
    // The demos stop within ±5 mm: x's tolerance is 1.5 times their largest deviation from
    // the median (under 1 cm) plus 3 mm, y's and z's the 3 mm alone.
    assert!(g.tolerance[0] > 0.003 && g.tolerance[0] <= 0.018, "{g:?}");
    assert!((g.tolerance[1] - 0.003).abs() < 1e-6, "{g:?}");
    for ep in &successes.episodes {
        let scores = model.score_episode(ep);
        // At rest on its place from frame 23; 3 cm short of it at frame 20.
        assert!(scores[23..].iter().all(|s| s.placed), "{}", ep.id);
        assert!(scores[..21].iter().all(|s| !s.placed), "{}", ep.id);
        assert!(scores.iter().all(|s| s.placed || !s.goal));
    }
    // Stopped 5 cm short: never placed, so the goal never fires whatever the classifier says.
    for ep in &misplaced.episodes {
        let scores = model.score_episode(ep);
        assert!(scores.iter().all(|s| !s.placed && !s.goal), "{}", ep.id);
        let s = model.params.distance_scale;
        assert!(scores.iter().all(|x| x.reward == x.dense(s)), "{}", ep.id);
    }
    // The bundle keeps the gate and the scene's slot centres: the loaded model scores the same.
    let dir = std::env::temp_dir().join(format!("gordon-placement-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = train::train(&train, "placement", &dir, &cfg, false).unwrap();
    let loaded = Bundle::load(&out.bundle_dir, &device::inference()).unwrap();
    assert!(loaded.model.scene.slot_centres);
    assert_eq!(loaded.model.params.placement, model.params.placement);
    let ep = &successes.episodes[0];
    assert_eq!(loaded.model.score_episode(ep), model.score_episode(ep));
    // A gate naming an object the scene has no slot for is refused at load, naming it.
    let manifest = out.bundle_dir.join("manifest.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    std::fs::write(
        &manifest,
        text.replace("\"target\": \"disc\"", "\"target\": \"lid\""),
    )
    .unwrap();
    let err = Bundle::load(&out.bundle_dir, &device::inference()).unwrap_err();
    assert!(
        err.to_string().contains("reward.placement: \"lid\""),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A success whose cube is then lifted `lift` in place over its last frames (from 26 on),
/// as a policy holding it above the disc would leave it.
fn push_then_lift(name: &str, lift: f32, rng: &mut ChaCha8Rng) -> String {
    push(name, 0.09, false, rng)
        .lines()
        .map(|line| {
            let mut frame: serde_json::Value = serde_json::from_str(line).unwrap();
            if frame["step"].as_u64().unwrap() >= 26 {
                let z = &mut frame["objects"][1]["center"][2];
                *z = json!(z.as_f64().unwrap() + f64::from(lift));
            }
            frame.to_string()
        })
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn the_raised_goal_term_makes_the_embedding_see_a_cube_held_above_its_place() {
    let _one = one_at_a_time();
    let (train, successes, _) = region_data();
    let mut fresh = ChaCha8Rng::seed_from_u64(600_000);
    let held = dataset(
        &(0..6)
            .map(|i| push_then_lift(&format!("held-{i}"), 0.02, &mut fresh))
            .collect::<Vec<_>>(),
    );
    // Fraction of (success, held) pairs whose success ends nearer the goal embedding, and
    // the mean end-distance gap.
    let separation = |augment: serde_json::Value| {
        let (model, report) = train_model(&train, &config_with(augment), "t", false).unwrap();
        let term: Vec<Option<f32>> = report.losses.iter().map(|l| l.raised).collect();
        let (ok, up) = (
            end_distances(&model, &successes),
            end_distances(&model, &held),
        );
        let pairs = ok.iter().flat_map(|a| up.iter().map(move |b| (a, b)));
        let n = (ok.len() * up.len()) as f32;
        let wins = pairs.clone().filter(|(a, b)| a < b).count() as f32 / n;
        let gap = pairs.map(|(a, b)| b - a).sum::<f32>() / n;
        (wins, gap, term)
    };
    let off = separation(json!({"raised_copies": 2}));
    let on = separation(json!({"raised_copies": 2, "encoder_raised": 8}));
    assert!(
        off.2.iter().all(Option::is_none),
        "off, yet logged: {:?}",
        off.2
    );
    let term: Vec<f32> =
        on.2.iter()
            .map(|d| d.expect("on: logged every time"))
            .collect();
    assert!(
        term.last() <= term.first(),
        "the hinge is not being minimised: {term:?}"
    );
    assert!(
        on.0 >= 0.95,
        "with the term, the held cube still wins: {:?} (off {:?})",
        on.0,
        off.0
    );
    assert!(
        on.1 > off.1,
        "the term did not widen the gap: on {}, off {}",
        on.1,
        off.1
    );
}
