//! The whole per-frame scoring path of the service, without the network: protobuf decode
//! → per-episode activity → graph batch → encoder → reward → progression, on the bundled
//! stub-place1 model (default encoder), at batch 1, 32 and 256 frames per request.
use std::path::Path;
use std::sync::Arc;

use criterion::{criterion_group, criterion_main, BatchSize, BenchmarkId, Criterion, Throughput};
use gordon::proto;
use gordon::service::episodes::EpisodeLimits;
use gordon::service::metrics::Metrics;
use gordon::service::request::ScoreJob;
use gordon::service::scoring::Limits;
use gordon::service::{ModelRegistry, Scorer};
use prost::Message;

fn frame(episode: &str, step: u64) -> proto::Frame {
    let x = 0.2 + 0.001 * (step % 500) as f32;
    let obj = |id: &str, robot: bool, c: [f32; 2], h: f32| proto::Object {
        id: id.into(),
        class: id.into(),
        robot,
        center: c.to_vec(),
        half_extents: vec![h, h],
        orientation: vec![],
    };
    proto::Frame {
        episode_id: episode.into(),
        step,
        reset: step == 0,
        subtask: None,
        objects: vec![
            obj("gripper", true, [x, 0.4], 0.03),
            obj("red_block", false, [x, 0.3], 0.025),
            obj("blue_block", false, [0.6, 0.2], 0.025),
            obj("red_region", false, [0.8, 0.8], 0.1),
        ],
        end: false,
    }
}

fn scoring(c: &mut Criterion) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let registry = ModelRegistry::new(&root);
    registry.load_root();
    let scorer = Scorer::new(
        Arc::new(registry),
        Limits::default(),
        EpisodeLimits::default(),
        Arc::new(Metrics::default()),
    );
    let mut group = c.benchmark_group("score_request");
    for batch in [1usize, 32, 256] {
        group.throughput(Throughput::Elements(batch as u64));
        let mut step = 0u64;
        group.bench_with_input(BenchmarkId::from_parameter(batch), &batch, |b, &batch| {
            // The request is built outside the timing (that is the client's work).
            b.iter_batched(
                || {
                    let frames = (0..batch).map(|e| frame(&format!("e{e}"), step)).collect();
                    step += 1;
                    proto::ScoreRequest {
                        task: "stub-place1".into(),
                        sequence: step,
                        frames,
                    }
                    .encode_to_vec()
                },
                |bytes| {
                    let req = proto::ScoreRequest::decode(bytes.as_slice()).expect("decode");
                    let resp = scorer.score(&ScoreJob::from(req)).expect("scored");
                    assert!(
                        resp.results[0].error.is_none(),
                        "{:?}",
                        resp.results[0].error
                    );
                    resp
                },
                BatchSize::SmallInput,
            )
        });
    }
    group.finish();
}

criterion_group!(benches, scoring);
criterion_main!(benches);
