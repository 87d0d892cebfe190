//! The baselines' training programs against finite differences, on the CPU
//! twins: each program runs with its optimiser and target updates left out,
//! and the gradients it leaves are compared with central differences of its
//! own loss. The kernels are checked one by one elsewhere; this checks the
//! wiring (SAC's gradient through the minimum of two critics and the
//! squashed sample, DDSR's reward vector and SR chain, PPO's log-std).

use rand::{Rng, SeedableRng};
use vdfp_gpu::algo::config::{DdsrConfig, PolicyGradientConfig, SacConfig};
use vdfp_gpu::algo::ddsr::DdsrModel;
use vdfp_gpu::algo::ppo::PgModel;
use vdfp_gpu::algo::sac::SacModel;
use vdfp_gpu::nn::cpu_executor::CpuExecutor;
use vdfp_gpu::nn::graph::{Graph, Op, Program, T};
use vdfp_gpu::nn::layers::ParamSet;

mod common;
use common::gradients::check_set;

const OBS: usize = 5;
const ACT: usize = 2;
const BATCH: usize = 6;

/// `program` without its Adam steps and soft target updates.
fn gradients_only(program: &Program) -> Program {
    let mut out = Program::new(program.name);
    for op in program.ops.iter().filter(|op| !matches!(op, Op::Adam { .. } | Op::Polyak { .. })) {
        out.push(op.clone());
    }
    out
}

/// An executor with every set initialised (plus noise of 0.3, so no layer sits at a kink) and `inputs` random.
fn executor(graph: &Graph, sets: &[&ParamSet], inputs: &[T], seed: u64) -> CpuExecutor {
    let mut exec = CpuExecutor::new(graph);
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    for (i, set) in sets.iter().enumerate() {
        for (t, v) in set.initial_values(seed + i as u64) {
            exec.set(t, &v).unwrap();
        }
        for &p in &set.params {
            for x in exec.get_mut(p) {
                *x += rng.random_range(-0.3..0.3);
            }
        }
    }
    for &t in inputs {
        let v: Vec<f32> = (0..t.len).map(|_| rng.random_range(-1.0..1.0)).collect();
        exec.set(t, &v).unwrap();
    }
    exec
}

fn dones(exec: &mut CpuExecutor, t: T) {
    let v: Vec<f32> = (0..t.len).map(|i| (i % 3 == 2) as u32 as f32).collect();
    exec.set(t, &v).unwrap();
}

#[track_caller]
fn check(exec: &mut CpuExecutor, program: &Program, loss: &[T], set: &ParamSet, seed: u64) {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let (checked, bad) = check_set(exec, &gradients_only(program), loss, set, &mut rng);
    eprintln!("{} / {}: {bad} of {checked} coordinates off", program.name, set.name);
    assert!(
        checked >= 2 * set.params.len(),
        "{} / {}: too few coordinates had a gradient ({checked})",
        program.name,
        set.name
    );
    assert!(bad * 10 <= checked, "{} / {}: {bad} of {checked} coordinates off", program.name, set.name);
}

fn sac_config() -> SacConfig {
    SacConfig { actor_hidden: vec![7, 6], critic_hidden: vec![8, 5], batch_size: BATCH, ..SacConfig::default() }
}

#[test]
fn sac_programs_match_finite_differences() {
    let cfg = sac_config();
    let m = SacModel::build(OBS, ACT, &cfg, 5, 1).unwrap();
    let io = m.io;
    let sets = [&m.actor, &m.critic1, &m.critic2, &m.critic1_target, &m.critic2_target];
    let mut exec =
        executor(&m.graph, &sets, &[io.batch.states, io.batch.actions, io.batch.rewards, io.batch.next_states], 21);
    dones(&mut exec, io.batch.dones);
    exec.set(io.ones, &[1.0; BATCH]).unwrap();
    exec.set(m.log_alpha, &[(0.3f32).ln()]).unwrap();
    check(&mut exec, &m.train_critics, &[io.loss_critic1, io.loss_critic2], &m.critic1, 1);
    check(&mut exec, &m.train_critics, &[io.loss_critic1, io.loss_critic2], &m.critic2, 2);
    check(&mut exec, &m.train_actor, &[io.loss_actor], &m.actor, 3);
    check(&mut exec, &m.train_actor, &[io.loss_alpha], &m.temperature, 4);
}

#[test]
fn ddsr_programs_match_finite_differences() {
    let cfg = DdsrConfig {
        actor_hidden: vec![7, 6],
        representation_hidden: vec![8],
        representation_dim: 4,
        reconstruction_hidden: vec![6],
        sr_hidden: vec![9, 5],
        batch_size: BATCH,
        ..DdsrConfig::default()
    };
    let m = DdsrModel::build(OBS, ACT, &cfg, 1).unwrap();
    let io = m.io;
    let sets = [&m.actor, &m.actor_target, &m.features, &m.reward, &m.sr, &m.sr_target];
    let mut exec =
        executor(&m.graph, &sets, &[io.batch.states, io.batch.actions, io.batch.rewards, io.batch.next_states], 22);
    dones(&mut exec, io.batch.dones);
    exec.set(io.ones_row, &[1.0; 4]).unwrap();
    let features = [io.loss_reward, io.loss_reconstruction];
    check(&mut exec, &m.train_features, &features, &m.features, 1);
    check(&mut exec, &m.train_features, &features, &m.reward, 2);
    check(&mut exec, &m.train_sr, &[io.loss_sr], &m.sr, 3);
    check(&mut exec, &m.train_actor, &[io.loss_actor], &m.actor, 4);
}

#[test]
fn ppo_programs_match_finite_differences() {
    for clip in [0.2, f64::INFINITY] {
        let cfg = PolicyGradientConfig {
            actor_hidden: vec![7, 6],
            critic_hidden: vec![8],
            batch_size: BATCH,
            clip,
            ..PolicyGradientConfig::ppo()
        };
        let m = PgModel::build(OBS, ACT, &cfg, false, 9, 1).unwrap();
        let io = m.io;
        let mut exec = executor(&m.graph, &[&m.actor, &m.critic], &[io.states, io.advantages, io.returns], 23);
        let actions: Vec<f32> = (0..BATCH * ACT).map(|i| ((i as f32) * 0.7).sin() * 1.2).collect();
        exec.set(io.actions, &actions).unwrap();
        exec.set(io.log_std, &[-0.3, 0.2]).unwrap();
        // Old log-probs near the current ones: some ratios inside the clip, some outside.
        exec.run(&m.evaluate).unwrap();
        let old: Vec<f32> = exec
            .get(io.logp)
            .iter()
            .enumerate()
            .map(|(i, &l)| l + [0.05, -0.4, 0.1, 0.35, -0.02, 0.0][i % 6])
            .collect();
        exec.set(io.logp_old, &old).unwrap();
        check(&mut exec, &m.train_actor, &[io.loss_actor], &m.actor, 1);
        check(&mut exec, &m.train_critic, &[io.loss_critic], &m.critic, 2);
        let grad_log_std = exec.get(m.actor.grads[m.actor.grads.len() - 1]).to_vec();
        assert!(grad_log_std.iter().all(|g| g.abs() > 0.0), "the log-std gets a gradient: {grad_log_std:?}");
    }
}

/// DDSR as DSR and the VDFP authors have it: the SR's TD target and the
/// reward model use phi(s), not phi(s'), and the action joins the SR network
/// at its second layer. With every transition terminal, the SR target is
/// phi(s) itself; the reward prediction is phi(s) . w.
#[test]
fn ddsr_targets_use_phi_of_s_and_the_action_joins_at_the_second_layer() {
    let cfg = DdsrConfig {
        actor_hidden: vec![7, 6],
        representation_hidden: vec![8],
        representation_dim: 4,
        reconstruction_hidden: vec![6],
        sr_hidden: vec![9, 5],
        batch_size: BATCH,
        ..DdsrConfig::default()
    };
    let m = DdsrModel::build(OBS, ACT, &cfg, 1).unwrap();
    let shapes: Vec<(String, Vec<usize>)> =
        m.sr.named_params().map(|(name, shape, _)| (name.to_string(), shape.to_vec())).collect();
    let shape =
        |name: &str| shapes.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("{name} in {shapes:?}")).1.clone();
    assert_eq!(shape("sr.hidden0.weight"), [4, 9], "phi alone enters the first layer");
    assert_eq!(shape("sr.hidden1.weight"), [9 + ACT, 5], "the action joins at the second");
    let io = m.io;
    let sets = [&m.actor, &m.actor_target, &m.features, &m.reward, &m.sr, &m.sr_target];
    let mut exec =
        executor(&m.graph, &sets, &[io.batch.states, io.batch.actions, io.batch.rewards, io.batch.next_states], 31);
    exec.set(io.batch.dones, &[1.0; BATCH]).unwrap();
    exec.set(io.ones_row, &[1.0; 4]).unwrap();
    let named =
        |name: &str| m.graph.named().iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("tensor {name}")).1;
    exec.run(&gradients_only(&m.train_sr)).unwrap();
    let phi_s = exec.get(named("train_sr.phi.h1")).to_vec();
    let phi_next = exec.get(named("train_sr.phi_next.h1")).to_vec();
    assert_ne!(phi_s, phi_next, "s and s' differ");
    assert_eq!(exec.get(named("train_sr.y")), &phi_s[..], "the SR target of a terminal transition is phi(s)");
    exec.run(&gradients_only(&m.train_features)).unwrap();
    let w = exec.get(m.reward.params[0]).to_vec();
    let predicted: Vec<f32> = phi_s.chunks_exact(4).map(|row| row.iter().zip(&w).map(|(p, q)| p * q).sum()).collect();
    for (got, want) in exec.get(named("train_features.r_pred")).iter().zip(&predicted) {
        assert!((got - want).abs() < 1e-5, "the reward prediction is phi(s) . w: {got} against {want}");
    }
}
