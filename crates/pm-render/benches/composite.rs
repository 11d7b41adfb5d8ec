//! Criterion benchmarks of compositing: the fused Rust kernel, the tch backend and the plain
//! PyTorch reductions (naive broadcast-multiply-sum and einsum, weights given), forward and
//! forward+backward, for the (rays, samples, channels) of the issue; plus ray generation.
//! Throughput is reported in samples (rays x samples) per second.
//!
//!     make bench-render      (or: cargo bench -p pm-render through the Makefile's env)

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use pm_render::camera::{image_rays, Intrinsics};
use pm_render::fused::{self, OutputGrads};
use pm_render::{composite_with, Backend, CompositeOptions};
use std::time::Duration;
use tch::{Device, Kind, Tensor};

const CASES: [(i64, i64, i64); 4] = [
    (390, 128, 256),
    (1590, 128, 256),
    (4096, 64, 3),
    (65536, 64, 3),
];

fn inputs(r: i64, n: i64, c: i64) -> (Tensor, Tensor, Tensor) {
    let o = (Kind::Float, Device::Cpu);
    (
        Tensor::rand([r, n], o) * 2.0,
        Tensor::full([r, n], 0.05, o),
        Tensor::randn([r, n, c], o),
    )
}

fn bench_forward(cr: &mut Criterion) {
    let mut g = cr.benchmark_group("composite_forward");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));
    for (r, n, c) in CASES {
        let (sigma, deltas, values) = inputs(r, n, c);
        let opts = CompositeOptions::default();
        let w = composite_with(&sigma, &deltas, &values, &opts, Backend::Torch)
            .expect("w")
            .weights;
        let id = format!("{r}x{n}x{c}");
        g.throughput(Throughput::Elements((r * n) as u64));
        g.bench_with_input(BenchmarkId::new("fused", &id), &(), |b, _| {
            b.iter(|| {
                composite_with(&sigma, &deltas, &values, &opts, Backend::Fused).expect("fused")
            })
        });
        g.bench_with_input(BenchmarkId::new("tch", &id), &(), |b, _| {
            b.iter(|| composite_with(&sigma, &deltas, &values, &opts, Backend::Torch).expect("tch"))
        });
        g.bench_with_input(BenchmarkId::new("naive_reduce", &id), &(), |b, _| {
            b.iter(|| (w.unsqueeze(-1) * &values).sum_dim_intlist(1, false, None::<Kind>))
        });
        g.bench_with_input(BenchmarkId::new("einsum_reduce", &id), &(), |b, _| {
            b.iter(|| Tensor::einsum("rn,rnc->rc", &[&w, &values], None::<i64>))
        });
    }
    g.finish();
}

fn bench_backward(cr: &mut Criterion) {
    let mut g = cr.benchmark_group("composite_forward_backward");
    g.sample_size(10)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));
    for (r, n, c) in CASES {
        let (sigma, deltas, values) = inputs(r, n, c);
        let opts = CompositeOptions::default();
        let gout = Tensor::randn([r, c], (Kind::Float, Device::Cpu));
        let id = format!("{r}x{n}x{c}");
        g.throughput(Throughput::Elements((r * n) as u64));
        g.bench_with_input(BenchmarkId::new("fused", &id), &(), |b, _| {
            b.iter(|| {
                let out = fused::composite(&sigma, &deltas, &values, &opts).expect("fwd");
                let grads = OutputGrads {
                    values: Some(&gout),
                    ..Default::default()
                };
                fused::composite_backward(
                    &sigma,
                    &deltas,
                    &values,
                    &opts,
                    &out.weights,
                    &out.transmittance,
                    &grads,
                    true,
                )
                .expect("bwd")
            })
        });
        g.bench_with_input(BenchmarkId::new("tch_autograd", &id), &(), |b, _| {
            b.iter(|| {
                let s = sigma.detach().set_requires_grad(true);
                let v = values.detach().set_requires_grad(true);
                let out = composite_with(&s, &deltas, &v, &opts, Backend::Torch).expect("tch");
                Tensor::run_backward(
                    &[(&out.values * &gout).sum(Kind::Float)],
                    &[&s, &v],
                    false,
                    false,
                )
            })
        });
    }
    g.finish();
}

fn bench_rays(cr: &mut Criterion) {
    let mut g = cr.benchmark_group("rays");
    g.sample_size(10).measurement_time(Duration::from_secs(2));
    let intr = Intrinsics::from_fov_x(854, 480, 1.0).expect("intr");
    let c2w = Tensor::eye(4, (Kind::Float, Device::Cpu))
        .narrow(0, 0, 3)
        .unsqueeze(0)
        .repeat([8, 1, 1]);
    g.throughput(Throughput::Elements(8 * 480 * 854));
    g.bench_function("image_rays_8x480x854", |b| {
        b.iter(|| image_rays(&c2w, &intr).expect("rays"))
    });
    g.finish();
}

criterion_group!(benches, bench_forward, bench_backward, bench_rays);
criterion_main!(benches);
