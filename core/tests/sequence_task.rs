//! The approach term's sequence (`approach.sequence`) and the planar placement gate on a
//! synthetic task shaped like StackPyramid: the finger carries cube `a` beside cube `b` (5 cm
//! away, in a direction drawn per episode), nudging `b` as it sets `a` down, then fetches
//! cube `c` from across the table and sets it on top of the pair. With `a`'s term alone the
//! walk to `c` is charged as walking away from `a`; the sequence's second leg pays for it.

mod common;

use common::{dataset, episode_lines, mean_spearman, object, one_at_a_time, small_config};
use gordon_core::dataset::Dataset;
use gordon_core::reward::RewardModel;
use gordon_core::train::{self, train_model};
use gordon_core::{device, Bundle, TrainConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

const FRAMES: usize = 48;

fn lerp(a: [f32; 3], b: [f32; 3], s: f32) -> [f32; 3] {
    let s = s.clamp(0.0, 1.0);
    std::array::from_fn(|k| a[k] + s * (b[k] - a[k]))
}

/// One episode: reach `a` (frames 0–9), carry it beside `b` (10–19; `b` is pushed 1.5 cm
/// away over 17–19), walk to `c` (20–29), carry `c` over the pair's middle and set it on
/// top (30–39), rest.
fn pyramid(name: &str, rng: &mut ChaCha8Rng) -> String {
    let b0 = [
        rng.random_range(-0.05..0.05),
        rng.random_range(-0.05..0.05),
        0.02,
    ];
    let angle: f32 = rng.random_range(0.0..std::f32::consts::TAU);
    let (dx, dy) = (angle.cos(), angle.sin());
    let a0 = [b0[0] - 0.15, b0[1] + rng.random_range(-0.05..0.05), 0.02];
    let c0 = [b0[0] + 0.05, b0[1] - 0.2, 0.02];
    let nudge = [b0[0] - 0.015 * dx, b0[1] - 0.015 * dy, 0.02];
    let a1 = [nudge[0] + 0.05 * dx, nudge[1] + 0.05 * dy, 0.02];
    let top = [(a1[0] + nudge[0]) / 2.0, (a1[1] + nudge[1]) / 2.0, 0.06];
    let hand0 = [a0[0] - 0.3, a0[1], 0.3];
    let frames = (0..FRAMES)
        .map(|t| {
            let tf = t as f32;
            let a = lerp(a0, a1, (tf - 10.0) / 9.0);
            let b = lerp(b0, nudge, (tf - 17.0) / 2.0);
            let c = lerp(c0, top, (tf - 30.0) / 9.0);
            let above = |o: [f32; 3]| [o[0], o[1], o[2] + 0.03];
            let finger = match t {
                0..=9 => lerp(hand0, above(a0), tf / 9.0),
                10..=19 => above(a),
                20..=29 => lerp(above(a1), above(c0), (tf - 19.0) / 10.0),
                _ => above(c),
            };
            vec![
                object("table", [0.0, 0.0, -0.4], [0.6, 1.2, 0.4]),
                object("a", a, [0.02; 3]),
                object("b", b, [0.02; 3]),
                object("c", c, [0.02; 3]),
                object("finger", finger, [0.01, 0.02, 0.02]),
            ]
        })
        .collect();
    episode_lines(name, frames, true)
}

fn config(sequence: bool) -> TrainConfig {
    small_config(
        200,
        json!({"approach": {"weight": 0.5, "sequence": sequence}, "placement": {"planar": true}}),
    )
}

fn data(seed: u64, n: usize) -> Dataset {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    dataset(
        &(0..n)
            .map(|i| pyramid(&format!("demo-{seed}-{i}"), &mut rng))
            .collect::<Vec<_>>(),
    )
}

/// Each frame's approach term before its fading factor `min(s·d, 1)`, which moves with the
/// embedding (the activity weights shift as `a` comes to rest, whatever the term does).
fn approach_terms(model: &RewardModel, data: &Dataset) -> Vec<Vec<f32>> {
    let s = model.params.distance_scale;
    data.episodes
        .iter()
        .map(|ep| {
            model
                .score_episode(ep)
                .iter()
                .map(|x| x.approach / (s * x.distance).min(1.0))
                .collect()
        })
        .collect()
}

#[test]
fn the_sequence_pays_for_the_walk_to_the_next_cube_where_the_first_cubes_term_charged_it() {
    let _one = one_at_a_time();
    let (train, fresh) = (data(1, 10), data(500_000, 6));
    let (single, _) = train_model(&train, &config(false), "t", false).unwrap();
    let (model, _) = train_model(&train, &config(true), "t", false).unwrap();
    assert!(single.params.approach.as_ref().unwrap().then.is_empty());
    assert!(model.scene.slot_centres && !single.scene.slot_centres);
    let a = model.params.approach.clone().expect("fitted");
    assert_eq!(a.object, "a");
    // One later leg, `c`: `b` moves too (nudged by `a`), but `a` is nearer the finger then.
    assert_eq!(a.then.len(), 1, "{a:?}");
    let leg = &a.then[0];
    assert_eq!(leg.object, "c");
    // The gate opening it: `a` 5 cm beside `b` in whatever direction, at its height.
    let g = &leg.after;
    assert_eq!(
        (g.object.as_str(), g.target.as_str(), g.planar),
        ("a", "b", true)
    );
    assert!(
        (g.offset[0] - 0.05).abs() < 2e-3 && g.offset[1].abs() < 1e-6,
        "{g:?}"
    );
    // From where the gate first holds (the finger over `a`, 20+ cm from `c`) to contact.
    assert!(leg.start > 0.15 && leg.contact < 0.05, "{leg:?}");

    for (with, without) in approach_terms(&model, &fresh)
        .iter()
        .zip(approach_terms(&single, &fresh))
    {
        // The walk to `c` (frames 20–29): the sequence's term rises, `a`'s alone falls.
        assert!(with[20..=29].windows(2).all(|w| w[1] >= w[0]), "{with:?}");
        assert!(with[29] > with[20] + 0.15, "{with:?}");
        assert!(without[29] < without[20] - 0.15, "{without:?}");
        // Placing `a` takes no step of a leg (w/2 = 0.25): the second leg starts near where
        // the first ends, half of w; how near depends on how far this episode's `c` is from
        // where `a` went, against the demos' median (the leg's start).
        assert!(
            with[12..=18].iter().all(|t| (t + 0.25).abs() < 0.03),
            "{with:?}"
        );
        assert!(
            with[12..=20].windows(2).all(|w| (w[1] - w[0]).abs() < 0.1),
            "{with:?}"
        );
    }
    let (on, off) = (
        mean_spearman(&model, &fresh),
        mean_spearman(&single, &fresh),
    );
    assert!(on > off, "Spearman with the sequence {on}, without {off}");

    // The bundle keeps the legs: the loaded model scores the same.
    let dir = std::env::temp_dir().join(format!("gordon-sequence-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = train::train(&train, "sequence", &dir, &config(true), false).unwrap();
    let loaded = Bundle::load(&out.bundle_dir, &device::inference()).unwrap();
    assert_eq!(loaded.model.params.approach, model.params.approach);
    let ep = &fresh.episodes[0];
    assert_eq!(loaded.model.score_episode(ep), model.score_episode(ep));
    // A leg naming an object the scene has no slot for is refused at load, naming the field.
    let manifest = out.bundle_dir.join("manifest.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    std::fs::write(
        &manifest,
        text.replacen("\"object\": \"c\"", "\"object\": \"lid\"", 1),
    )
    .unwrap();
    let err = Bundle::load(&out.bundle_dir, &device::inference()).unwrap_err();
    assert!(
        err.to_string().contains("reward.approach.then[0].object"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
