//! Encoder properties and bundle I/O on random graphs (no training needed).

use gordon_core::activity::ActivityConfig;
use gordon_core::bundle::{goal_head, Bundle, BundleError, Manifest, StageWeights, FORMAT_VERSION};
use gordon_core::model::{GoalClassifierConfig, GraphEncoder, GraphEncoderConfig, GraphInput};
use gordon_core::reward::RewardParams;
use gordon_core::scene::{GraphBatch, SceneSpec};
use gordon_core::{device, ObjectBox};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random_frame(rng: &mut ChaCha8Rng, n: usize, robots: usize) -> Vec<ObjectBox> {
    let classes = ["block", "region", "gripper"];
    (0..n + robots)
        .map(|i| {
            let robot = i >= n;
            ObjectBox {
                id: format!("o{i}"),
                class: if robot {
                    "gripper".into()
                } else {
                    classes[i % 2].into()
                },
                robot,
                center: (0..3).map(|_| rng.random_range(-1.0..1.0)).collect(),
                half_extents: (0..3).map(|_| rng.random_range(0.02..0.3)).collect(),
                orientation: vec![],
            }
        })
        .collect()
}

fn spec_for(frames: &[Vec<ObjectBox>]) -> SceneSpec {
    let mut spec = SceneSpec::fit(3, frames.iter().map(|f| f.as_slice()));
    spec.max_objects = 10;
    spec
}

fn encoder(spec: &SceneSpec, seed: u64) -> (GraphEncoder, GraphEncoderConfig) {
    let dev = device::inference();
    dev.seed(seed);
    let cfg = GraphEncoderConfig::new(spec.classes.len(), spec.box_dim)
        .with_hidden(32)
        .with_layers(2)
        .with_heads(4)
        .with_embedding(8);
    (cfg.init(&dev), cfg)
}

fn embed(
    enc: &GraphEncoder,
    spec: &SceneSpec,
    frames: &[Vec<ObjectBox>],
    active: &[Vec<bool>],
) -> Vec<Vec<f32>> {
    let mut b = GraphBatch::new(spec);
    for (f, a) in frames.iter().zip(active) {
        b.push(spec, f, a, 2.0);
    }
    let z = enc
        .forward(GraphInput::from_batch(&b, &device::inference()))
        .embedding;
    let d = z.dims()[1];
    z.into_data()
        .try_to_vec::<f32>()
        .unwrap()
        .chunks(d)
        .map(|c| c.to_vec())
        .collect()
}

#[test]
fn robot_features_cannot_change_the_embedding() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let frame = random_frame(&mut rng, 4, 2);
    let spec = spec_for(std::slice::from_ref(&frame));
    let (enc, _) = encoder(&spec, 3);
    let active = vec![vec![true, false, true, false, false, false]];
    let base = embed(&enc, &spec, std::slice::from_ref(&frame), &active);
    for _ in 0..5 {
        let mut moved = frame.clone();
        for o in moved.iter_mut().filter(|o| o.robot) {
            o.center = (0..3).map(|_| rng.random_range(-5.0..5.0)).collect();
            o.half_extents = (0..3).map(|_| rng.random_range(0.0..2.0)).collect();
        }
        assert_eq!(
            embed(&enc, &spec, &[moved], &active),
            base,
            "robot boxes changed the embedding"
        );
    }
    // Removing the robots entirely gives the same embedding too.
    let without: Vec<ObjectBox> = frame.iter().filter(|o| !o.robot).cloned().collect();
    let got = embed(&enc, &spec, &[without], &[active[0][..4].to_vec()]);
    for (a, b) in got[0].iter().zip(&base[0]) {
        assert!((a - b).abs() < 1e-5, "{a} vs {b}");
    }
}

#[test]
fn encoder_is_permutation_invariant() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let frame = random_frame(&mut rng, 6, 1);
    let spec = spec_for(std::slice::from_ref(&frame));
    let (enc, _) = encoder(&spec, 4);
    let active: Vec<bool> = (0..frame.len()).map(|i| i % 3 == 0).collect();
    let base = embed(
        &enc,
        &spec,
        std::slice::from_ref(&frame),
        std::slice::from_ref(&active),
    );
    let mut order: Vec<usize> = (0..frame.len()).collect();
    for _ in 0..5 {
        // Fisher–Yates with the test RNG.
        for i in (1..order.len()).rev() {
            order.swap(i, rng.random_range(0..=i));
        }
        let f: Vec<ObjectBox> = order.iter().map(|&i| frame[i].clone()).collect();
        let a: Vec<bool> = order.iter().map(|&i| active[i]).collect();
        let got = embed(&enc, &spec, &[f], &[a]);
        for (x, y) in got[0].iter().zip(&base[0]) {
            assert!((x - y).abs() < 1e-5, "order {order:?}: {x} vs {y}");
        }
    }
    // And the embedding does depend on the non-robot geometry (the test is not vacuous).
    let mut moved = frame.clone();
    moved[0].center[0] += 0.5;
    let other = embed(&enc, &spec, &[moved], std::slice::from_ref(&active));
    assert!(other[0]
        .iter()
        .zip(&base[0])
        .any(|(x, y)| (x - y).abs() > 1e-4));
}

#[test]
fn a_frame_scores_the_same_alone_or_in_a_batch() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let frames: Vec<Vec<ObjectBox>> = (0..17)
        .map(|i| random_frame(&mut rng, 2 + i % 5, i % 2))
        .collect();
    let spec = spec_for(&frames);
    let (enc, _) = encoder(&spec, 6);
    let active: Vec<Vec<bool>> = frames.iter().map(|f| vec![false; f.len()]).collect();
    let batch = embed(&enc, &spec, &frames, &active);
    for (i, f) in frames.iter().enumerate() {
        let alone = embed(
            &enc,
            &spec,
            std::slice::from_ref(f),
            std::slice::from_ref(&active[i]),
        );
        assert_eq!(
            alone[0], batch[i],
            "frame {i} differs bit-wise between batch and alone"
        );
    }
}

fn manifest(spec: &SceneSpec, cfg: &GraphEncoderConfig) -> Manifest {
    Manifest {
        format_version: FORMAT_VERSION,
        task: "t".into(),
        version: String::new(),
        scene: spec.clone(),
        activity: ActivityConfig::default(),
        encoder: cfg.clone(),
        classifier: GoalClassifierConfig::new(cfg.embedding),
        reward: RewardParams {
            distance_scale: 1.5,
            beta: 5.0,
            goal_threshold: 0.7,
            threshold_rule: "test".into(),
            goal_fraction: 0.03,
            approach: None,
            rest: None,
            placement: None,
        },
        subtasks: vec![],
        discovery: None,
        progression: Default::default(),
        training: serde_json::json!({}),
        files: Default::default(),
    }
}

#[test]
fn bundle_round_trip_is_bit_exact_and_tampering_is_refused() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let frames: Vec<Vec<ObjectBox>> = (0..5).map(|_| random_frame(&mut rng, 4, 1)).collect();
    let spec = spec_for(&frames);
    let (enc, cfg) = encoder(&spec, 8);
    let dev = device::inference();
    let goal: Vec<f32> = (0..cfg.embedding).map(|i| i as f32 * 0.1).collect();
    let head = goal_head(
        GoalClassifierConfig::new(cfg.embedding).init(&dev),
        &goal,
        &dev,
    );
    let dir = tempdir();
    let written = Bundle::write(
        &dir,
        manifest(&spec, &cfg),
        StageWeights {
            encoder: &enc,
            head: &head,
        },
        &[],
    )
    .unwrap();
    assert_eq!(written, dir.join("1"));
    let again = Bundle::write(
        &dir,
        manifest(&spec, &cfg),
        StageWeights {
            encoder: &enc,
            head: &head,
        },
        &[],
    )
    .unwrap();
    assert_eq!(again, dir.join("2"), "versions increase");
    for f in ["encoder.safetensors", "goal.safetensors"] {
        assert_eq!(
            std::fs::read(written.join(f)).unwrap(),
            std::fs::read(again.join(f)).unwrap(),
            "{f} is not deterministic"
        );
    }

    let loaded = Bundle::load(&written, &dev).unwrap();
    assert_eq!(loaded.model.goal_embedding, goal);
    assert_eq!(loaded.manifest.reward.goal_threshold, 0.7);
    let refs: Vec<&[ObjectBox]> = frames.iter().map(|f| f.as_slice()).collect();
    let active: Vec<Vec<bool>> = gordon_core::EpisodeActivity::for_trajectory(
        ActivityConfig::default(),
        refs.iter().copied(),
    );
    let original = embed(&enc, &spec, &frames, &active);
    let reloaded = embed(
        loaded.model.encoder(),
        &loaded.model.scene,
        &frames,
        &active,
    );
    assert_eq!(
        original, reloaded,
        "round trip changed the encoder's output"
    );

    // One flipped byte in a weight file: refused by hash.
    let path = written.join("encoder.safetensors");
    let mut bytes = std::fs::read(&path).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x01;
    std::fs::write(&path, bytes).unwrap();
    match Bundle::load(&written, &dev) {
        Err(BundleError::Hash { .. }) => {}
        other => panic!("tampered bundle loaded: {other:?}"),
    }

    // A manifest whose shapes disagree with the weights: refused by shape check.
    let m2 = again.join("manifest.json");
    let text = std::fs::read_to_string(&m2)
        .unwrap()
        .replace("\"hidden\": 32", "\"hidden\": 48");
    std::fs::write(&m2, text).unwrap();
    match Bundle::load(&again, &dev) {
        Err(BundleError::Shape { .. }) => {}
        other => panic!("mis-shaped bundle loaded: {other:?}"),
    }
}

fn tempdir() -> std::path::PathBuf {
    static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    let p = std::env::temp_dir().join(format!("gordon-test-{}-{n}-{nanos}", std::process::id()));
    std::fs::create_dir_all(&p).unwrap();
    p
}
