//! Criterion bench: one `predict` of the tiny model on the CPU backend (preprocessing of a 640×480
//! frame, both towers, projector, prefill and 6 decode steps).

use criterion::{criterion_group, criterion_main, Criterion};
use vla_runtime::{Device, Policy};
use vla_tools::{sample, tiny};

fn bench_predict(c: &mut Criterion) {
    let tmp = tempfile::tempdir().expect("temp dir");
    let dir = tmp.path().join("tiny");
    tiny::write_tiny(&dir, 0, tiny::Variant::Dense).expect("tiny model");
    let mut policy = Policy::load(&dir, Device::Cpu).expect("load");
    let frame = sample::example_frame(640, 480, 0);
    let frame224 = sample::example_frame(224, 224, 0);
    let instruction = "pick up the black bowl and place it on the plate";
    c.bench_function("tiny_predict_cpu_640x480", |b| b.iter(|| policy.predict(&frame, instruction).expect("predict")));
    c.bench_function("tiny_predict_cpu_224x224", |b| {
        b.iter(|| policy.predict(&frame224, instruction).expect("predict"))
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = bench_predict
}
criterion_main!(benches);
