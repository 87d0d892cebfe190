//! The whole VDFP model's backward passes against finite differences: each
//! training program (return model, VAE, actor) is run without its optimiser
//! step, its gradients read, and compared with central differences of the
//! program's own loss, on the CPU twins. The kernels are checked one by one
//! elsewhere; this checks the wiring between them (which tensor feeds which,
//! accumulation, the gradient paths through U and the decoder).

use rand::{Rng, SeedableRng};
use vdfp_gpu::algo::config::vdfp::{Conditioning, Predictor, RepresentationKind, VdfpConfig};
use vdfp_gpu::algo::vdfp_model::{VdfpDims, VdfpModel};
use vdfp_gpu::nn::cpu_executor::CpuExecutor;

mod common;
use common::gradients::check_set;

fn small_config(
    window: usize,
    conditioning: Conditioning,
    return_hidden: usize,
    predictor: Predictor,
    representation: RepresentationKind,
) -> VdfpConfig {
    VdfpConfig {
        conditioning,
        return_hidden,
        predictor,
        representation,
        // A KL weight of 1000 would make the loss large enough that f32 finite
        // differences lose the reconstruction term; the wiring is the same.
        kl_weight: 1.0,
        // Dropout and noise are reproduced exactly by resetting the counters before each run.
        ..common::small_vdfp(window)
    }
}

fn model_and_inputs(
    window: usize,
    conditioning: Conditioning,
    return_hidden: usize,
    predictor: Predictor,
    representation: RepresentationKind,
    seed: u64,
) -> (VdfpModel, CpuExecutor) {
    let cfg = small_config(window, conditioning, return_hidden, predictor, representation);
    let dims = VdfpDims { obs: 5, act: 2, window, batch: cfg.batch_size, replay_ring: 1, eval_rows: 1 };
    let model = VdfpModel::build_with(dims, &cfg, 3, false).unwrap();
    let mut exec = CpuExecutor::new(&model.graph);
    for (i, set) in model.param_sets().into_iter().enumerate() {
        for (t, v) in set.initial_values(seed + i as u64) {
            exec.set(t, &v).unwrap();
        }
        // Parameters of order 0.1 (the initialiser gives ~1/fan_in): gradients
        // large enough for f32 differences, and no layer sits exactly at a kink.
        for &p in &set.params {
            let mut rng = rand::rngs::StdRng::seed_from_u64(seed ^ p.offset as u64);
            for x in exec.get_mut(p) {
                *x += rng.random_range(-0.3..0.3);
            }
        }
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let io = model.io;
    for t in [io.windows, io.conditions, io.states] {
        let v: Vec<f32> = (0..t.len).map(|_| rng.random_range(-1.0..1.0)).collect();
        exec.set(t, &v).unwrap();
    }
    let r: Vec<f32> = (0..io.returns.len).map(|_| rng.random_range(-2.0..2.0)).collect();
    exec.set(io.returns, &r).unwrap();
    // Windows of every length, as at episode ends (the LSTM stops at each).
    let lengths: Vec<u32> = (0..io.window_lengths.len).map(|_| rng.random_range(1..=window as u32)).collect();
    vdfp_gpu::nn::executor::Executor::upload_u32(&mut exec, io.window_lengths, &lengths).unwrap();
    (model, exec)
}

#[test]
fn every_training_program_matches_finite_differences() {
    // The paper's model, with aggregation (L = 128), and the ablations of its model.
    use RepresentationKind::{Cnn, Lstm};
    let cases = [
        (64, Conditioning::Pairwise, 0, Predictor::Cvae, Cnn),
        (128, Conditioning::Pairwise, 0, Predictor::Cvae, Cnn),
        (64, Conditioning::Concat, 0, Predictor::Cvae, Cnn),
        (64, Conditioning::Pairwise, 6, Predictor::Cvae, Cnn),
        (64, Conditioning::Pairwise, 0, Predictor::Mlp, Cnn),
        (64, Conditioning::Pairwise, 0, Predictor::Cvae, Lstm),
        (128, Conditioning::Pairwise, 0, Predictor::Cvae, Lstm),
    ];
    for (window, conditioning, return_hidden, predictor, representation) in cases {
        let (model, mut exec) = model_and_inputs(window, conditioning, return_hidden, predictor, representation, 13);
        let mut rng = rand::rngs::StdRng::seed_from_u64(window as u64);
        let io = model.io;
        let mut report = Vec::new();
        for (program, loss, set) in [
            (&model.train_return, vec![io.loss_return], &model.return_model),
            (&model.train_vae, vec![io.loss_reconstruction, io.loss_kl], &model.vae),
            (&model.train_actor, vec![io.loss_actor], &model.actor),
        ] {
            // The representation is not on the actor's path (actor -> decoder -> U), so the
            // LSTM cases check the two programs it is in; the actor's wiring is checked above.
            if representation == Lstm && program.name == "train_actor" {
                continue;
            }
            let (checked, bad) = check_set(&mut exec, program, &loss, set, &mut rng);
            report.push(format!("{} L={window} {conditioning:?} return_hidden={return_hidden} {predictor:?} {representation:?}: {bad} of {checked} coordinates off", program.name));
            assert!(
                checked >= 2 * set.params.len(),
                "{}: too few coordinates had a gradient ({checked})",
                program.name
            );
            // f32 differences across kinks (ReLU, max-pool) can miss now and then; the wiring is wrong if many do.
            assert!(bad * 10 <= checked, "{}", report.last().unwrap());
        }
        eprintln!("{}", report.join("\n"));
    }
}
