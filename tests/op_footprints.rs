//! Every op touches only what it declares. The CPU scheduler runs ops at
//! once when their declared footprints do not conflict, and the GPU executor
//! binds exactly those ranges, so an op that wrote or read anything else
//! would race or read garbage. For every op of every training program of
//! every algorithm (and VDFP's ablations), run on the CPU twins from real
//! state:
//! - nothing outside the op's declared writes changes (f32, u32 and counters);
//! - its declared writes come out the same bits when everything outside its
//!   footprint (reads and writes) is poisoned first, so it reads nothing else.

mod common;
use common::small_vdfp;
use rand::{Rng, SeedableRng};
use vdfp_gpu::algo::config;
use vdfp_gpu::algo::config::vdfp::{Conditioning, Predictor, RepresentationKind, VdfpConfig};
use vdfp_gpu::algo::vdfp_model::{BatchSource, StepPlan, VdfpDims, VdfpModel};
use vdfp_gpu::nn::cpu_executor::CpuExecutor;
use vdfp_gpu::nn::executor::Executor;
use vdfp_gpu::nn::graph::{Graph, Program, T, U};
use vdfp_gpu::nn::layers::ParamSet;

fn inside(t: &[T], i: usize) -> bool {
    t.iter().any(|t| t.offset <= i && i < t.offset + t.len)
}

fn inside_u(t: &[U], i: usize) -> bool {
    t.iter().any(|t| t.offset <= i && i < t.offset + t.len)
}

/// Runs `programs` op by op on `exec`, checking each op's footprint; returns the ops checked.
fn check_programs(exec: &mut CpuExecutor, programs: &[&Program]) -> usize {
    let mut checked = 0;
    for program in programs {
        for (n, op) in program.ops.iter().enumerate() {
            let what = format!("{} op {n} ({})", program.name, op.name());
            let fp = op.footprint();
            let before = exec.clone();
            // The same state, poisoned everywhere the op must not look.
            let mut poisoned = exec.clone();
            let touched: Vec<T> = fp.reads.iter().chain(&fp.writes).copied().collect();
            for (i, x) in poisoned.data.iter_mut().enumerate() {
                if !inside(&touched, i) {
                    *x = -*x - 1.5;
                }
            }
            let touched_u: Vec<U> = fp.u32_reads.iter().chain(&fp.u32_writes).copied().collect();
            for (i, x) in poisoned.indices.iter_mut().enumerate() {
                if !inside_u(&touched_u, i) {
                    *x ^= 0x5a5a;
                }
            }
            for (i, c) in poisoned.counters.iter_mut().enumerate() {
                if !fp.counter_reads.contains(&(i as u32)) && !fp.counter_writes.contains(&(i as u32)) {
                    *c = c.wrapping_add(7);
                }
            }
            exec.run_op(op).unwrap_or_else(|e| panic!("{what}: {e}"));
            poisoned.run_op(op).unwrap_or_else(|e| panic!("{what} on the poisoned arena: {e}"));
            for (i, (new, old)) in exec.data.iter().zip(&before.data).enumerate() {
                if new.to_bits() != old.to_bits() {
                    assert!(inside(&fp.writes, i), "{what} changed f32 value {i}, outside its declared writes");
                }
                if inside(&fp.writes, i) {
                    assert_eq!(
                        new.to_bits(),
                        poisoned.data[i].to_bits(),
                        "{what}: value {i} it writes depends on memory it does not declare reading"
                    );
                }
            }
            for (i, (new, old)) in exec.indices.iter().zip(&before.indices).enumerate() {
                if new != old {
                    assert!(inside_u(&fp.u32_writes, i), "{what} changed u32 value {i}, outside its declared writes");
                }
                if inside_u(&fp.u32_writes, i) {
                    assert_eq!(*new, poisoned.indices[i], "{what}: u32 value {i} depends on undeclared memory");
                }
            }
            for (i, (new, old)) in exec.counters.iter().zip(&before.counters).enumerate() {
                if new != old {
                    assert!(fp.counter_writes.contains(&(i as u32)), "{what} changed counter {i} without declaring it");
                }
            }
            checked += 1;
        }
    }
    checked
}

/// An executor for `graph` with every value random and the parameters at their initial values.
fn executor(graph: &Graph, sets: &[&ParamSet], seed: u64) -> CpuExecutor {
    let mut exec = CpuExecutor::new(graph);
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    for x in exec.data.iter_mut() {
        *x = rng.random_range(-1.0..1.0);
    }
    for (i, set) in sets.iter().enumerate() {
        for (t, v) in set.initial_values(seed + i as u64) {
            exec.set(t, &v).unwrap();
        }
    }
    exec
}

#[test]
fn every_vdfp_op_touches_only_its_footprint() {
    use RepresentationKind::{Cnn, Lstm};
    let mut total = 0;
    for (window, conditioning, return_hidden, predictor, representation) in [
        (64, Conditioning::Pairwise, 0, Predictor::Cvae, Cnn),
        (128, Conditioning::Pairwise, 0, Predictor::Cvae, Cnn),
        (64, Conditioning::Concat, 6, Predictor::Cvae, Cnn),
        (64, Conditioning::Pairwise, 0, Predictor::Mlp, Cnn),
        (64, Conditioning::Pairwise, 0, Predictor::Cvae, Lstm),
    ] {
        let cfg = VdfpConfig { conditioning, return_hidden, predictor, representation, ..small_vdfp(window) };
        let dims = VdfpDims { obs: 5, act: 2, window, batch: cfg.batch_size, replay_ring: 300, eval_rows: 3 };
        let model = VdfpModel::build(dims, &cfg, 3).unwrap();
        let mut exec = executor(&model.graph, &model.param_sets(), 9);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let io = model.io;
        for (starts, lengths) in [
            (io.window_starts, io.window_lengths),
            (io.next_window_starts, io.next_window_lengths),
            (io.actor_starts, io.actor_lengths),
        ] {
            let s: Vec<u32> = (0..starts.len).map(|_| rng.random_range(0..dims.replay_ring as u32)).collect();
            let l: Vec<u32> = (0..lengths.len).map(|_| rng.random_range(1..=window as u32)).collect();
            exec.upload_u32(starts, &s).unwrap();
            exec.upload_u32(lengths, &l).unwrap();
        }
        total += check_programs(
            &mut exec,
            &[
                &model.act,
                &model.eval_act.as_ref().unwrap().program,
                &model.gather,
                &model.train_return,
                model.step(StepPlan { batch: BatchSource::Prefetched, overlap: false }),
                model.step(StepPlan { batch: BatchSource::Cold, overlap: true }),
            ],
        );
    }
    assert!(total > 300, "{total} ops checked");
}

#[test]
fn every_baseline_op_touches_only_its_footprint() {
    use vdfp_gpu::algo::{ddpg, ddsr, ppo, sac, td3};
    let (obs, act) = (6, 3);
    let small = |h: usize| vec![h, h - 2];
    let mut total = 0;

    let cfg = config::DdpgConfig {
        actor_hidden: small(9),
        critic_state_hidden: 7,
        critic_hidden: 5,
        batch_size: 4,
        ..Default::default()
    };
    let m = ddpg::DdpgModel::build(obs, act, &cfg, 3).unwrap();
    let mut exec = executor(&m.graph, &[&m.actor, &m.critic, &m.actor_target, &m.critic_target], 2);
    let eval = &m.eval_act.as_ref().unwrap().program;
    total += check_programs(&mut exec, &[&m.act, eval, &m.train_critic, &m.train_actor, &m.update_targets]);

    let cfg =
        config::Td3Config { actor_hidden: small(9), critic_hidden: small(8), batch_size: 4, ..Default::default() };
    let m = td3::Td3Model::build(obs, act, &cfg, 5, 3).unwrap();
    let mut exec = executor(&m.graph, &[&m.actor, &m.critic1, &m.critic2], 3);
    let eval = &m.eval_act.as_ref().unwrap().program;
    total += check_programs(&mut exec, &[&m.act, eval, &m.train_critics, &m.train_actor]);

    let cfg =
        config::SacConfig { actor_hidden: small(9), critic_hidden: small(8), batch_size: 4, ..Default::default() };
    let m = sac::SacModel::build(obs, act, &cfg, 5, 3).unwrap();
    let mut exec = executor(&m.graph, &[&m.actor], 4);
    let eval = &m.eval_act.as_ref().unwrap().program;
    total += check_programs(&mut exec, &[&m.act, eval, &m.sample, &m.train_critics, &m.train_actor]);

    let cfg = config::DdsrConfig { batch_size: 4, ..Default::default() };
    let m = ddsr::DdsrModel::build(obs, act, &cfg, 3).unwrap();
    let mut exec = executor(&m.graph, &[&m.actor, &m.actor_target], 5);
    let eval = &m.eval_act.as_ref().unwrap().program;
    total += check_programs(&mut exec, &[&m.act, eval, &m.train_features, &m.train_sr, &m.train_actor]);

    for refresh in [false, true] {
        let cfg = config::PolicyGradientConfig {
            batch_size: 4,
            actor_hidden: small(9),
            critic_hidden: small(8),
            ..Default::default()
        };
        let m = ppo::PgModel::build(obs, act, &cfg, refresh, 6, 3).unwrap();
        let mut exec = executor(&m.graph, &[&m.actor], 6);
        let eval = &m.eval_act.as_ref().unwrap().program;
        total += check_programs(&mut exec, &[&m.act, eval, &m.sample, &m.evaluate, &m.train_actor, &m.train_critic]);
    }
    assert!(total > 150, "{total} ops checked");
}
