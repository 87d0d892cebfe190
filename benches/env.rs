//! Criterion: one HalfCheetah-v5 / Walker2d-v5 step as bare MuJoCo
//! (`mj_step` x frame skip), through `Task::step`, and through the
//! host-thread `EnvRunner`, side by side. `vdfp-gpu env rollout` prints the
//! same comparison without criterion.

use criterion::{Criterion, criterion_group, criterion_main};
use vdfp_gpu::env::{EnvRunner, EnvSpec, RewardDelay, Task, TaskKind};

fn steps(c: &mut Criterion) {
    for kind in [TaskKind::HalfCheetah, TaskKind::Walker2d] {
        let mut group = c.benchmark_group(kind.name());
        let action: Vec<f64> = (0..6).map(|i| 0.2 * i as f64 - 0.5).collect();
        let mut task = Task::with_defaults(kind, 0).unwrap();
        task.reset();
        let mut n = 0u32;
        group.bench_function("bare mj_step x frame_skip", |b| {
            b.iter(|| {
                task.physics_only_step(&action);
                n += 1;
                if n.is_multiple_of(1000) {
                    task.reset();
                }
            })
        });
        let mut task = Task::with_defaults(kind, 0).unwrap();
        task.reset();
        group.bench_function("Task::step", |b| {
            b.iter(|| {
                if task.step(&action).unwrap().done() {
                    task.reset();
                }
            })
        });
        let mut runner =
            EnvRunner::spawn(EnvSpec { kind, params: kind.defaults(), delay: RewardDelay::None }, 1, 0).unwrap();
        group.bench_function("EnvRunner::step", |b| b.iter(|| runner.step(vec![action.clone()]).unwrap()));
        group.finish();
    }
}

criterion_group!(benches, steps);
criterion_main!(benches);
