//! Encoder + goal classifier forward: burn's ndarray backend against the fast CPU path
//! (`gordon_core::fast`), default model (hidden 128, 3 layers, 4 heads, D 32), 12 objects
//! of which one is a robot, 3D boxes, random weights from a fixed seed. Single-threaded.
//!
//! `cargo bench -p gordon-core --bench encoder -- --warm-up-time 1 --measurement-time 3`

use std::hint::black_box;

use burn::tensor::activation::sigmoid;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use gordon_core::fast::{FastClassifier, FastEncoder, Scratch};
use gordon_core::model::{GoalClassifierConfig, GraphEncoderConfig, GraphInput};
use gordon_core::scene::{GraphBatch, SceneSpec};
use gordon_core::{device, ObjectBox};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const OBJECTS: usize = 12;

fn batch(spec: &SceneSpec, len: usize, rng: &mut ChaCha8Rng) -> GraphBatch {
    let mut b = GraphBatch::new(spec);
    for _ in 0..len {
        let objects: Vec<ObjectBox> = (0..OBJECTS)
            .map(|i| ObjectBox {
                id: format!("o{i}"),
                class: if i == OBJECTS - 1 {
                    "gripper".into()
                } else {
                    ["block", "region"][i % 2].into()
                },
                robot: i == OBJECTS - 1,
                center: (0..3).map(|_| rng.random_range(-1.0..1.0)).collect(),
                half_extents: (0..3).map(|_| rng.random_range(0.02..0.3)).collect(),
                orientation: vec![],
            })
            .collect();
        let active: Vec<bool> = (0..OBJECTS).map(|_| rng.random_bool(0.3)).collect();
        b.push(spec, &objects, &active, 2.0);
    }
    b
}

fn bench(c: &mut Criterion) {
    let classes = vec![
        "block".to_string(),
        "gripper".to_string(),
        "region".to_string(),
    ];
    let slots = (0..OBJECTS - 1).map(|i| format!("o{i}")).collect();
    let spec = SceneSpec::new(3, classes, slots, OBJECTS, vec![0.0; 3], 1.0);
    let dev = device::inference();
    dev.seed(42);
    let encoder = GraphEncoderConfig::new(spec.classes.len(), 3).init(&dev);
    let classifier = GoalClassifierConfig::new(32).init(&dev);
    let fast_enc = FastEncoder::new(&encoder, encoder.heads());
    let fast_cls = FastClassifier::new(&classifier);
    let d = fast_enc.embedding_dim();
    let mut rng = ChaCha8Rng::seed_from_u64(7);

    let mut group = c.benchmark_group("encoder+classifier");
    group.sample_size(10);
    for len in [1usize, 32, 256, 1024] {
        let b = batch(&spec, len, &mut rng);
        group.throughput(Throughput::Elements(len as u64));
        group.bench_with_input(BenchmarkId::new("burn-ndarray", len), &b, |bench, b| {
            bench.iter(|| {
                let z = encoder.forward(GraphInput::from_batch(b, &dev)).embedding;
                let p = sigmoid(classifier.forward(z.clone())).into_data();
                black_box((z.into_data(), p))
            })
        });
        let mut scratch = Scratch::new();
        let (mut z, mut p) = (vec![0.0f32; len * d], vec![0.0f32; len]);
        group.bench_with_input(
            BenchmarkId::new(format!("fast-{:?}", fast_enc.isa()), len),
            &b,
            |bench, b| {
                bench.iter(|| {
                    fast_enc.embed(b, &mut scratch, &mut z);
                    fast_cls.probs(&z, len, &mut scratch, &mut p);
                    black_box(p[len - 1])
                })
            },
        );
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
