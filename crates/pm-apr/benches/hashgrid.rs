//! Criterion benchmarks of the multiresolution hash encoding: the fused Rust kernels
//! (`encode_fused`, `table_gradient_fused`) against the tch implementation of the same
//! encoding (`encode` and its autograd backward), measured in the same run, at the settings of
//! the accuracy section's hash field (16 levels, 2^17 entries per level, resolution 16..1024).
//! Points are samples along rays (ordered by ray, then depth) as the renderer packs them, and,
//! as a worst case, uniform random points. Throughput is reported in points per second.
//!
//!     make bench-apr      (or: cargo bench -p pm-apr through the Makefile's env)

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use pm_apr::hashgrid::{HashConfig, HashEncoding};
use std::time::Duration;
use tch::{nn, Device, Kind, Tensor};

const POINTS: i64 = 262_144;

fn encoding(vs: &nn::VarStore) -> HashEncoding {
    let cfg = HashConfig {
        log2_table_size: 17,
        max_resolution: 1024,
        ..HashConfig::default()
    };
    let enc = HashEncoding::new(&vs.root(), cfg).expect("encoding");
    tch::no_grad(|| {
        enc.table()
            .shallow_clone()
            .copy_(&(Tensor::randn(enc.table().size(), (Kind::Float, Device::Cpu)) * 1e-2))
    });
    enc
}

/// `POINTS` unit-cube points: 64 samples on each of `POINTS / 64` random rays through the
/// cube ("rays"), or uniform ("uniform").
fn points(layout: &str) -> Tensor {
    let o = (Kind::Float, Device::Cpu);
    tch::manual_seed(0);
    if layout == "uniform" {
        return Tensor::rand([POINTS, 3], o);
    }
    let rays = POINTS / 64;
    let start = Tensor::rand([rays, 1, 3], o);
    let end = Tensor::rand([rays, 1, 3], o);
    let t = Tensor::linspace(0.0, 1.0, 64, o).view([1, 64, 1]);
    (&start + (&end - &start) * t).reshape([POINTS, 3])
}

fn bench_encode(cr: &mut Criterion) {
    let vs = nn::VarStore::new(Device::Cpu);
    let enc = encoding(&vs);
    let mut g = cr.benchmark_group("hash_encode_forward");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3))
        .throughput(Throughput::Elements(POINTS as u64));
    for layout in ["rays", "uniform"] {
        let x = points(layout);
        g.bench_with_input(BenchmarkId::new("fused", layout), &x, |b, x| {
            b.iter(|| enc.encode_fused(x).expect("fused"))
        });
        g.bench_with_input(BenchmarkId::new("tch", layout), &x, |b, x| {
            b.iter(|| tch::no_grad(|| enc.encode(x).expect("tch")))
        });
    }
    g.finish();
}

fn bench_table_gradient(cr: &mut Criterion) {
    let vs = nn::VarStore::new(Device::Cpu);
    let enc = encoding(&vs);
    let mut g = cr.benchmark_group("hash_encode_table_gradient");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(3))
        .throughput(Throughput::Elements(POINTS as u64));
    let x = points("rays");
    let grad_out = Tensor::randn([POINTS, enc.dims()], (Kind::Float, Device::Cpu));
    g.bench_function("fused", |b| {
        b.iter(|| enc.table_gradient_fused(&x, &grad_out).expect("fused"))
    });
    g.bench_function("tch", |b| {
        b.iter(|| {
            let y = enc.encode(&x).expect("tch");
            Tensor::run_backward(
                &[(&y * &grad_out).sum(Kind::Float)],
                &[enc.table()],
                false,
                false,
            )
        })
    });
    g.finish();
}

criterion_group!(benches, bench_encode, bench_table_gradient);
criterion_main!(benches);
