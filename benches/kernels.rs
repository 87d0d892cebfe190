//! Criterion benchmarks of the kernel library at the paper's shapes: each
//! kernel on the first wgpu adapter found (a hardware GPU if there is one,
//! else the CPU adapter) and as its CPU twin, in one run. The clock stops
//! only after the device has finished (`Gpu::run` submits and waits).
//! `cargo bench --bench kernels`; `VDFP_BENCH_LARGE=1` adds the large shapes.

use criterion::{Criterion, criterion_group, criterion_main};
use vdfp_gpu::bench;
use vdfp_gpu::gpu::{DeviceChoice, Gpu, GpuContext};

fn kernels(c: &mut Criterion) {
    let quick = std::env::var("VDFP_BENCH_LARGE").is_err();
    let gpu =
        GpuContext::new(DeviceChoice::Gpu).or_else(|_| GpuContext::new(DeviceChoice::CpuAdapter)).ok().map(Gpu::new);
    if gpu.is_none() {
        eprintln!("no wgpu adapter: benchmarking the CPU twins only");
    }
    for case in bench::cases(quick) {
        let mut group = c.benchmark_group(format!("{} {}", case.kernel, case.shape));
        group.sample_size(10);
        if let Some(g) = &gpu {
            let program = (case.gpu)(g).expect("build GPU case");
            group.bench_function(g.ctx.adapter.name.clone(), |b| b.iter(|| g.run(&program).expect("run")));
        }
        let mut twin = (case.cpu)();
        group.bench_function("cpu twin", |b| b.iter(&mut twin));
        group.finish();
    }
}

criterion_group!(benches, kernels);
criterion_main!(benches);
