//! The fast CPU path (`gordon_core::fast`) against burn's modules on random graphs:
//! embeddings, goal probabilities and frame scores within 1e-5, for every instruction set
//! this CPU runs, and no heap allocation in a warm `score_fast`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use burn::store::ModuleSnapshot;
use burn::tensor::activation::sigmoid;
use burn::tensor::TensorData;
use gordon_core::activity::ActivityConfig;
use gordon_core::approach::{Approach, Grip};
use gordon_core::fast::{FastClassifier, FastEncoder, Isa, Scratch};
use gordon_core::model::{
    GoalClassifier, GoalClassifierConfig, GraphEncoder, GraphEncoderConfig, GraphInput,
};
use gordon_core::rest::RestGate;
use gordon_core::reward::{FrameScore, RewardModel, RewardParams};
use gordon_core::scene::{EdgeSet, GraphBatch, GraphFeatures, NodePosition, SceneSpec};
use gordon_core::{device, ObjectBox};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

// ----- allocation counter (this thread's allocations only: tests run in parallel) -----

struct Counting;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: the caller upholds `GlobalAlloc`'s contract, which `System` shares.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: the caller upholds `GlobalAlloc`'s contract, which `System` shares.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: the caller upholds `GlobalAlloc`'s contract, which `System` shares.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: the caller upholds `GlobalAlloc`'s contract, which `System` shares.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> u64 {
    ALLOCS.with(|c| c.get())
}

// ----- random models and graphs -----

const TOL: f32 = 1e-5;
const CLASSES: [&str; 4] = ["block", "gripper", "region", "tool"];

fn spec(box_dim: usize, max_objects: usize) -> SceneSpec {
    let slots = (0..max_objects).map(|i| format!("o{i}")).collect();
    let origin = (0..box_dim).map(|d| 0.1 * d as f32).collect();
    SceneSpec::new(
        box_dim,
        CLASSES.iter().map(|c| c.to_string()).collect(),
        slots,
        max_objects,
        origin,
        0.8,
    )
}

/// `real` objects and `robots` robot objects (in shuffled positions).
fn frame(
    rng: &mut ChaCha8Rng,
    spec: &SceneSpec,
    real: usize,
    robots: usize,
) -> (Vec<ObjectBox>, Vec<bool>) {
    let mut robot: Vec<bool> = (0..real + robots).map(|i| i >= real).collect();
    for i in (1..robot.len()).rev() {
        robot.swap(i, rng.random_range(0..=i));
    }
    let objects = robot
        .iter()
        .enumerate()
        .map(|(i, &r)| ObjectBox {
            id: format!("o{i}"),
            class: if r {
                "gripper".into()
            } else {
                CLASSES[[0, 2, 3][rng.random_range(0..3)]].into()
            },
            robot: r,
            center: (0..spec.box_dim)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect(),
            half_extents: (0..spec.box_dim)
                .map(|_| rng.random_range(0.02..0.3))
                .collect(),
            // Oriented edge sets: random unit quaternions on 3D boxes, some left axis-aligned
            // (drawn last, so the other sets keep their random stream).
            orientation: if spec.graph.edges == EdgeSet::Oriented
                && spec.box_dim == 3
                && rng.random_bool(0.8)
            {
                random_quaternion(rng)
            } else {
                vec![]
            },
        })
        .collect();
    let active = (0..real + robots).map(|_| rng.random_bool(0.4)).collect();
    (objects, active)
}

fn random_quaternion(rng: &mut ChaCha8Rng) -> Vec<f32> {
    loop {
        let q: Vec<f32> = (0..4).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let n = q.iter().map(|v| v * v).sum::<f32>().sqrt();
        if n > 0.1 {
            return q.iter().map(|v| v / n).collect();
        }
    }
}

/// Graphs of every size `0..=max_objects` (with and without robots), then random ones.
fn batch(rng: &mut ChaCha8Rng, spec: &SceneSpec, extra: usize) -> GraphBatch {
    batch_into(rng, spec, extra, GraphBatch::new(spec))
}

fn batch_into(
    rng: &mut ChaCha8Rng,
    spec: &SceneSpec,
    extra: usize,
    mut b: GraphBatch,
) -> GraphBatch {
    let m = spec.max_objects;
    let mut sizes: Vec<(usize, usize)> = (0..=m).map(|n| (n, 0)).collect();
    sizes.extend((0..m).map(|n| (n, 1)));
    sizes.extend([(1, 0), (1, 1), (0, 2.min(m)), (m - 1.min(m), 1.min(m))]);
    for _ in 0..extra {
        let robots = rng.random_range(0..=2.min(m));
        sizes.push((rng.random_range(0..=m - robots), robots));
    }
    for (real, robots) in sizes.into_iter().filter(|(r, k)| r + k <= m) {
        let (objects, active) = frame(rng, spec, real, robots);
        b.push(spec, &objects, &active, 2.0);
    }
    b
}

/// Burn's random init, with LayerNorm scales and shifts randomised too (they start at 1, 0).
fn randomise_norms<M: ModuleSnapshot>(mut module: M, rng: &mut ChaCha8Rng) -> M {
    let tensors: Vec<_> = module
        .collect(None, None, false)
        .into_iter()
        .filter(|t| t.name.ends_with(".gamma") || t.name.ends_with(".beta"))
        .map(|t| {
            let n = t.shape.iter().product::<usize>();
            let base = if t.name.ends_with(".gamma") { 1.0 } else { 0.0 };
            let v: Vec<f32> = (0..n).map(|_| base + rng.random_range(-0.5..0.5)).collect();
            burn::store::bridge::from_data(
                TensorData::new(v, t.shape.clone()),
                t.name.clone(),
                None,
            )
        })
        .collect();
    let res = module.apply(tensors, None, None, false);
    assert!(res.errors.is_empty() && res.unused.is_empty(), "{res:?}");
    module
}

struct Model {
    spec: SceneSpec,
    encoder: GraphEncoder,
    classifier: GoalClassifier,
}

fn model(
    box_dim: usize,
    max_objects: usize,
    hidden: usize,
    layers: usize,
    heads: usize,
    embedding: usize,
    seed: u64,
) -> Model {
    model_with(
        spec(box_dim, max_objects),
        hidden,
        layers,
        heads,
        embedding,
        seed,
    )
}

fn model_with(
    spec: SceneSpec,
    hidden: usize,
    layers: usize,
    heads: usize,
    embedding: usize,
    seed: u64,
) -> Model {
    let box_dim = spec.box_dim;
    let dev = device::inference();
    dev.seed(seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cfg = GraphEncoderConfig::new(spec.classes.len(), box_dim)
        .with_hidden(hidden)
        .with_layers(layers)
        .with_heads(heads)
        .with_embedding(embedding)
        .with_edge_features(spec.edge_width());
    let encoder = randomise_norms(cfg.init(&dev), &mut rng);
    let classifier = GoalClassifierConfig::new(embedding).init(&dev);
    Model {
        spec,
        encoder,
        classifier,
    }
}

fn isas() -> Vec<Isa> {
    [Isa::Avx512, Isa::Avx2, Isa::Generic]
        .into_iter()
        .filter(|i| i.supported())
        .collect()
}

fn max_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Checks embeddings and probabilities of `m` on batches from `seed`; returns the worst errors.
fn check(m: &Model, seed: u64, extra: usize) -> (f32, f32) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let b = batch(&mut rng, &m.spec, extra);
    let dev = device::inference();
    let z = m
        .encoder
        .forward(GraphInput::from_batch(&b, &dev))
        .embedding;
    let want_p = sigmoid(m.classifier.forward(z.clone()))
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    let want_z = z.into_data().try_to_vec::<f32>().unwrap();
    assert!(want_z.iter().all(|v| v.is_finite()));
    let (mut ez, mut ep) = (0.0f32, 0.0f32);
    for isa in isas() {
        let enc = FastEncoder::new(&m.encoder, m.encoder.heads()).with_isa(isa);
        let cls = FastClassifier::new(&m.classifier).with_isa(isa);
        let d = enc.embedding_dim();
        let mut scratch = Scratch::new();
        // Twice through one scratch: results must not depend on what it held.
        for round in 0..2 {
            let mut got_z = vec![f32::NAN; b.len * d];
            enc.embed(&b, &mut scratch, &mut got_z);
            let e = max_err(&got_z, &want_z);
            assert!(e <= TOL, "{isa:?} round {round}: embedding error {e}");
            let mut got_p = vec![f32::NAN; b.len];
            cls.probs(&got_z, b.len, &mut scratch, &mut got_p);
            let p = max_err(&got_p, &want_p);
            assert!(p <= TOL, "{isa:?} round {round}: probability error {p}");
            ez = ez.max(e);
            ep = ep.max(p);
        }
        // Graph by graph (batch of one) gives the same rows.
        let mut one = GraphBatch::new(&m.spec);
        for row in [0, b.len / 2, b.len - 1] {
            one.clear();
            one.extend_from(&b, row);
            let mut got = vec![0.0; d];
            enc.embed(&one, &mut scratch, &mut got);
            let e = max_err(&got, &want_z[row * d..(row + 1) * d]);
            assert!(e <= TOL, "{isa:?} single graph {row}: error {e}");
        }
    }
    eprintln!(
        "max |Δz| {ez:.2e}, max |Δp| {ep:.2e} over {} graphs, ISAs {:?}",
        b.len,
        isas()
    );
    (ez, ep)
}

#[test]
fn default_model_matches_burn_3d() {
    // hidden 128, 3 layers, 4 heads, D 32; 12 nodes.
    let m = model(3, 12, 128, 3, 4, 32, 11);
    check(&m, 1, 60);
}

#[test]
fn default_model_matches_burn_2d() {
    let m = model(2, 12, 128, 3, 4, 32, 12);
    check(&m, 2, 40);
}

#[test]
fn small_model_matches_burn() {
    // 2 layers × 64, 4 heads (dh 16).
    let m = model(3, 8, 64, 2, 4, 16, 13);
    check(&m, 3, 40);
    let m = model(2, 5, 64, 2, 4, 16, 14);
    check(&m, 4, 20);
}

#[test]
fn odd_shapes_match_burn() {
    // Partial weight panels (48, 8 wide), 3 heads of 16, and more than 16 nodes (two query
    // blocks per graph).
    let m = model(3, 20, 48, 2, 3, 8, 15);
    check(&m, 5, 10);
    // Head size 12 and hidden 24: no full 16-lane feature chunk, ragged rows everywhere.
    let m = model(3, 6, 24, 2, 2, 4, 17);
    check(&m, 7, 10);
    // One node per graph at most.
    let m = model(2, 1, 32, 1, 2, 8, 16);
    check(&m, 6, 5);
}

#[test]
fn relational_edges_match_burn() {
    // 8 edge features (3D: distance, gap, offset ×3, signed gap ×3) and 6 (2D).
    for (dim, nodes, seed) in [(3, 12, 21), (2, 7, 22)] {
        let graph = GraphFeatures {
            edges: EdgeSet::Relational,
            position: NodePosition::Absolute,
            scale: None,
        };
        let m = model_with(spec(dim, nodes).with_graph(graph), 64, 2, 4, 16, seed);
        assert_eq!(m.spec.edge_width(), 2 + 2 * dim);
        check(&m, seed + 100, 30);
    }
}

#[test]
fn oriented_edges_match_burn() {
    // 11 edge features (3D: relational and the offset in the first box's frame ×3; boxes
    // with random orientations) and 8 (2D, axis-aligned).
    for (dim, nodes, seed) in [(3, 12, 31), (2, 7, 32)] {
        let graph = GraphFeatures {
            edges: EdgeSet::Oriented,
            position: NodePosition::Absolute,
            scale: None,
        };
        let m = model_with(spec(dim, nodes).with_graph(graph), 64, 2, 4, 16, seed);
        assert_eq!(m.spec.edge_width(), 2 + 3 * dim);
        let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
        let (objects, _) = frame(&mut rng, &m.spec, 4, 0);
        assert_eq!(objects.iter().any(|o| !o.orientation.is_empty()), dim == 3);
        check(&m, seed + 100, 30);
    }
}

#[test]
fn compact_batches_embed_as_full_ones() {
    // Training batches leave robot nodes out; the embedding must not change.
    let graph = GraphFeatures {
        edges: EdgeSet::Relational,
        position: NodePosition::Height,
        scale: None,
    };
    let m = model_with(spec(3, 12).with_graph(graph), 64, 2, 4, 16, 23);
    let mut rng = ChaCha8Rng::seed_from_u64(24);
    let full = batch(&mut rng, &m.spec, 20);
    let mut rng = ChaCha8Rng::seed_from_u64(24);
    let compact = batch_into(
        &mut rng,
        &m.spec,
        20,
        GraphBatch::compact(&m.spec, m.spec.slots.len()),
    );
    // Robots sit at shuffled positions in the full batch and are packed out of the compact one.
    assert!(
        full.node_mask.iter().sum::<f32>() == compact.node_mask.iter().sum::<f32>()
            && full.len == compact.len
    );
    let dev = device::inference();
    let embed = |b: &GraphBatch| {
        m.encoder
            .forward(GraphInput::from_batch(b, &dev))
            .embedding
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
    };
    let e = max_err(&embed(&full), &embed(&compact));
    assert!(e <= 1e-5, "compact vs full: {e}");
}

fn reward_model(m: Model) -> RewardModel {
    reward_model_with(m, None)
}

fn reward_model_with(m: Model, approach: Option<Approach>) -> RewardModel {
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let d = FastEncoder::new(&m.encoder, m.encoder.heads()).embedding_dim();
    let goal: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
    let params = RewardParams {
        distance_scale: 0.7,
        beta: 1.5,
        goal_threshold: 0.5,
        threshold_rule: "test".into(),
        goal_fraction: 0.1,
        approach,
        rest: None,
        placement: None,
    };
    RewardModel::new(
        m.spec,
        ActivityConfig::default(),
        params,
        goal,
        m.encoder,
        m.classifier,
        device::inference(),
    )
}

fn assert_scores_close(got: &[FrameScore], want: &[FrameScore]) {
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g.reward - w.reward).abs() <= TOL,
            "frame {i}: reward {} vs {}",
            g.reward,
            w.reward
        );
        assert!(
            (g.distance - w.distance).abs() <= TOL,
            "frame {i}: distance {} vs {}",
            g.distance,
            w.distance
        );
        assert!(
            (g.goal_prob - w.goal_prob).abs() <= TOL,
            "frame {i}: goal_prob {} vs {}",
            g.goal_prob,
            w.goal_prob
        );
        // The goal bit may only differ when the probability sits on the threshold.
        if g.goal != w.goal {
            assert!(
                (w.goal_prob - 0.5).abs() <= TOL,
                "frame {i}: goal bit differs at p = {}",
                w.goal_prob
            );
        }
    }
}

/// A trajectory's scores on burn's path, checked against the fast path's on its batch
/// (returned too: the caller may read its rows).
fn score_trajectory_on_both_paths(
    rm: &RewardModel,
    frames: &[&[ObjectBox]],
) -> (Vec<FrameScore>, GraphBatch) {
    let want = rm.score_trajectory(frames);
    let mut b = GraphBatch::new(&rm.scene);
    b.push_trajectory(&rm.scene, rm.activity, frames);
    let mut fast = Vec::new();
    rm.score_fast(&b, &mut Scratch::new(), &mut fast);
    assert_scores_close(&fast, &want);
    (want, b)
}

#[test]
fn score_fast_matches_score() {
    let rm = reward_model(model(3, 12, 128, 3, 4, 32, 21));
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let b = batch(&mut rng, &rm.scene, 50);
    let want = rm.score(&b);
    let mut scratch = Scratch::new();
    let mut got = Vec::new();
    rm.score_fast(&b, &mut scratch, &mut got);
    assert_scores_close(&got, &want);
    // Empty batch: empty output.
    rm.score_fast(&GraphBatch::new(&rm.scene), &mut scratch, &mut got);
    assert!(got.is_empty());
}

#[test]
fn score_fast_matches_score_with_the_approach_term() {
    let mut m = model(3, 12, 128, 3, 4, 32, 21);
    // o0 is a robot object in some frames (the effector), o1 an object in others.
    m.spec.effector = Some("o0".into());
    let approach = Approach {
        object: "o1".into(),
        contact: 0.2,
        start: 1.5,
        weight: 0.5,
        grip: None,
        clearance: None,
        then: vec![],
    };
    let mut rm = reward_model_with(m, Some(approach.clone()));
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let b = batch(&mut rng, &rm.scene, 200);
    // A scale that puts about half the frames within one unit of the goal, where the
    // term fades.
    let mut d: Vec<f32> = rm.score(&b).iter().map(|x| x.distance).collect();
    d.sort_by(f32::total_cmp);
    rm.params.distance_scale = 1.0 / d[d.len() / 2];
    assert_eq!(b.reach_width, rm.scene.slots.len());
    let want = rm.score(&b);
    let mut got = Vec::new();
    rm.score_fast(&b, &mut Scratch::new(), &mut got);
    assert_scores_close(&got, &want);
    let slot = rm.scene.slot("o1").unwrap();
    let (mut partial, mut absent, mut faded) = (0, 0, 0);
    for (row, (g, w)) in got.iter().zip(&want).enumerate() {
        let d = b.reach[row * b.reach_width + slot];
        let fade = (rm.params.distance_scale * w.distance).clamp(0.0, 1.0);
        assert!(
            (w.approach - approach.term(d, f32::NAN) * fade).abs() <= TOL,
            "row {row}"
        );
        assert!((g.approach - w.approach).abs() <= TOL, "row {row}");
        partial +=
            usize::from(approach.term(d, f32::NAN) > -0.5 && approach.term(d, f32::NAN) < 0.0);
        absent += usize::from(d.is_nan());
        faded += usize::from(fade < 1.0);
    }
    assert!(
        partial > 0 && absent > 0 && faded > 0,
        "{partial} partial, {absent} absent, {faded} faded"
    );
}

#[test]
fn the_rest_gate_scales_the_bonus_by_the_episode_motion_on_both_paths() {
    let mut rm = reward_model(model(3, 12, 128, 3, 4, 32, 23));
    // Every frame's classifier fires, so the bonus is the gate's share of β.
    rm.params.goal_threshold = 0.0;
    let tau = 0.004;
    rm.params.rest = Some(RestGate {
        threshold: tau,
        floor: 0.0,
    });
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let (start, _) = frame(&mut rng, &rm.scene, 3, 2);
    // A robot node moves 0, 1, 3, 6 mm, then the scene holds still.
    let steps = [0.0, 0.001, 0.003, 0.006, 0.0, 0.0, 0.0, 0.0];
    let robot = start.iter().position(|o| o.robot).unwrap();
    let mut frames = vec![];
    let mut cur = start;
    for dx in steps {
        cur[robot].center[0] += dx;
        frames.push(cur.clone());
    }
    let refs: Vec<&[ObjectBox]> = frames.iter().map(|f| f.as_slice()).collect();
    let (gated, b) = score_trajectory_on_both_paths(&rm, &refs);
    // The fastest move over the last three frames, as `gordon_core::rest` defines it.
    let motion = |t: usize| {
        steps[t.saturating_sub(2)..=t]
            .iter()
            .fold(0f32, |a, &m| a.max(m))
    };
    for (t, s) in gated.iter().enumerate() {
        let share = (1.0 - motion(t) / tau).clamp(0.0, 1.0);
        let bonus = s.reward - s.dense(rm.params.distance_scale);
        assert!(
            (bonus - rm.params.beta * share).abs() < 1e-4,
            "frame {t}: {bonus} vs {share}"
        );
        assert_eq!(s.goal, share > 0.0, "frame {t}");
        assert!((b.motion[t] - motion(t)).abs() < 1e-6, "frame {t}");
    }
    // Frames 3..=5 see the 6 mm move: no bonus, no goal; the still frames after it, all of it.
    assert!(!gated[4].goal && gated[7].goal);
    // Without the gate the same frames all earn β.
    rm.params.rest = None;
    for (s, g) in rm.score_trajectory(&refs).iter().zip(&gated) {
        assert!(
            s.goal && (s.reward - g.dense(rm.params.distance_scale) - rm.params.beta).abs() < 1e-4
        );
    }
}

#[test]
fn a_graded_release_scales_the_bonus_by_the_opening_on_both_paths() {
    let mut m = model(3, 12, 128, 3, 4, 32, 25);
    // o1 and o2 are a gripper's fingers, o0 the object they hold.
    m.spec.grip = Some(["o1".into(), "o2".into()]);
    let grip = Grip {
        open: 0.106,
        closed: 0.064,
        release: Some(0.08),
        graded: true,
    };
    let approach = Approach {
        object: "o0".into(),
        contact: 0.02,
        start: 0.22,
        weight: 0.5,
        grip: Some(grip),
        clearance: None,
        then: vec![],
    };
    let mut rm = reward_model_with(m, Some(approach));
    // Every frame's classifier fires, so the bonus is the fingers' share of β.
    rm.params.goal_threshold = 0.0;
    let node = |id: &str, robot: bool, y: f32| ObjectBox {
        id: id.into(),
        class: if robot { "gripper" } else { "block" }.into(),
        robot,
        center: vec![0.0, y, 0.1],
        half_extents: vec![0.02, 0.02, 0.02],
        orientation: vec![],
    };
    let gaps = [0.064, 0.068, 0.072, 0.076, 0.084, 0.1];
    let frames: Vec<Vec<ObjectBox>> = gaps
        .iter()
        .map(|g| {
            vec![
                node("o0", false, 0.0),
                node("o1", true, g / 2.0),
                node("o2", true, -g / 2.0),
            ]
        })
        .collect();
    let refs: Vec<&[ObjectBox]> = frames.iter().map(|f| f.as_slice()).collect();
    let (graded, _) = score_trajectory_on_both_paths(&rm, &refs);
    for (t, (s, g)) in graded.iter().zip(gaps).enumerate() {
        let share = ((g - 0.064) / 0.016f32).min(1.0);
        let bonus = s.reward - s.dense(rm.params.distance_scale);
        assert!(
            (bonus - rm.params.beta * share).abs() < 1e-4,
            "frame {t}: {bonus} vs {share}"
        );
        // The goal still needs the release gap reached.
        assert_eq!(s.goal, g >= 0.08, "frame {t}");
    }
    // Ungraded, the same frames earn nothing short of the gap and all of β past it, and
    // their goals are the same.
    let a = rm.params.approach.as_mut().unwrap();
    a.grip = Some(Grip {
        graded: false,
        ..grip
    });
    for (t, (s, g)) in rm.score_trajectory(&refs).iter().zip(&graded).enumerate() {
        let bonus = s.reward - s.dense(rm.params.distance_scale);
        let want = if gaps[t] >= 0.08 { rm.params.beta } else { 0.0 };
        assert!(
            (bonus - want).abs() < 1e-4 && s.goal == g.goal,
            "frame {t}: {bonus}"
        );
    }
}

#[test]
fn warm_score_fast_does_not_allocate() {
    let rm = reward_model(model(3, 12, 128, 3, 4, 32, 22));
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let big = batch(&mut rng, &rm.scene, 300);
    let mut small = GraphBatch::new(&rm.scene);
    for row in 0..7 {
        small.extend_from(&big, row * 3);
    }
    let mut scratch = Scratch::new();
    let mut out = Vec::new();
    rm.score_fast(&big, &mut scratch, &mut out); // warm-up
    let first = out.clone();
    for (b, name) in [
        (&big, "same batch"),
        (&small, "smaller batch"),
        (&big, "same batch again"),
    ] {
        let before = allocations();
        rm.score_fast(b, &mut scratch, &mut out);
        let n = allocations() - before;
        assert_eq!(n, 0, "{name}: {n} heap allocations in a warm score_fast");
        assert_eq!(out.len(), b.len);
    }
    assert_eq!(out, first, "same batch, same scores");
}

#[test]
fn gelu_and_exp_match_burn() {
    use burn::tensor::activation::gelu;
    use burn::tensor::Tensor;
    let dev = device::inference();
    let xs: Vec<f32> = (-12000..=12000).map(|i| i as f32 * 1e-3).collect();
    let t = Tensor::<1>::from_data(TensorData::new(xs.clone(), [xs.len()]), &dev);
    let want_gelu = gelu(t).into_data().try_to_vec::<f32>().unwrap();
    // Softmax arguments are ≤ 0 (shifted by the row maximum).
    let neg: Vec<f32> = xs.iter().map(|x| -7.0 * x.abs()).collect();
    let want_exp = Tensor::<1>::from_data(TensorData::new(neg.clone(), [neg.len()]), &dev)
        .exp()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    for isa in isas() {
        let mut got = vec![0.0; xs.len()];
        gordon_core::fast::testing::gelu(isa, &xs, &mut got);
        for ((&x, &g), &w) in xs.iter().zip(&got).zip(&want_gelu) {
            assert!(
                (g - w).abs() <= 1e-6 * w.abs().max(1.0),
                "{isa:?}: gelu({x}) = {g}, want {w}"
            );
        }
        gordon_core::fast::testing::exp(isa, &neg, &mut got);
        for ((&x, &g), &w) in neg.iter().zip(&got).zip(&want_exp) {
            assert!(
                (g - w).abs() <= 4e-7 * w + 1e-37,
                "{isa:?}: exp({x}) = {g}, want {w}"
            );
        }
    }
}
