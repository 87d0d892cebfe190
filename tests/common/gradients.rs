//! Whole-program gradient checks: a training program's parameter gradients
//! against central differences of its own loss, on the CPU twins.

use rand::Rng;
use vdfp_gpu::nn::cpu_executor::CpuExecutor;
use vdfp_gpu::nn::graph::{Program, T};
use vdfp_gpu::nn::layers::ParamSet;

/// Runs `program` from the step counters `counters` (so its random numbers
/// repeat) and returns the sum of the `loss` tensors.
pub fn run_loss(exec: &mut CpuExecutor, program: &Program, loss: &[T], counters: &[u32]) -> f64 {
    exec.counters.copy_from_slice(counters);
    exec.run(program).unwrap();
    loss.iter().map(|&t| exec.get(t)[0] as f64).sum()
}

/// Checks a few coordinates of every parameter tensor of `set`; returns
/// (coordinates checked, coordinates off by more than 5%).
pub fn check_set(
    exec: &mut CpuExecutor,
    program: &Program,
    loss: &[T],
    set: &ParamSet,
    rng: &mut impl Rng,
) -> (usize, usize) {
    let counters = exec.counters.clone();
    let base = run_loss(exec, program, loss, &counters);
    let grads: Vec<Vec<f32>> = set.grads.iter().map(|&g| exec.get(g).to_vec()).collect();
    let (mut checked, mut bad) = (0, 0);
    for ((name, _, p), grad) in set.named_params().zip(&grads) {
        for _ in 0..4 {
            let i = rng.random_range(0..p.len);
            let original = exec.get(p)[i];
            // The aggregation layer feeds every position of the max-pool, so a
            // larger step often crosses an arg-max switch (a kink): step smaller there.
            let h = if name.contains("aggregation") { 3e-4f32 } else { 3e-3f32.max(original.abs() * 3e-3) };
            exec.get_mut(p)[i] = original + h;
            let up = run_loss(exec, program, loss, &counters);
            exec.get_mut(p)[i] = original - h;
            let down = run_loss(exec, program, loss, &counters);
            exec.get_mut(p)[i] = original;
            let numeric = (up - down) / (2.0 * h as f64);
            let analytic = grad[i] as f64;
            let scale = numeric.abs().max(analytic.abs());
            // The smallest slope f32 differences of this loss resolve: one
            // rounding step of the loss over the step width.
            let resolution = up.abs().max(down.abs()) * f32::EPSILON as f64 / (2.0 * h as f64);
            if scale < 1e-6 || scale < 4.0 * resolution {
                continue; // both essentially zero (e.g. a ReLU that is off), or below what f32 resolves
            }
            // A kink (a ReLU switching, an arg-max moving) inside [x - h, x + h]
            // shows as one-sided slopes that disagree: no derivative to compare there.
            let (right, left) = ((up - base) / h as f64, (base - down) / h as f64);
            if (right - left).abs() > 0.2 * scale + 4.0 * resolution {
                continue;
            }
            checked += 1;
            if (numeric - analytic).abs() > 0.05 * scale + 2.0 * resolution + 1e-6 {
                bad += 1;
                eprintln!("{}: {name}[{i}] analytic {analytic:e} numeric {numeric:e}", program.name);
            }
        }
    }
    run_loss(exec, program, loss, &counters);
    (checked, bad)
}
