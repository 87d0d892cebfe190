//! Evaluation's episodes step in lockstep, one batched policy forward for
//! all of them per step (`Trainer::evaluate`): the same episodes and returns
//! as running them one after another, in far fewer round trips.

mod common;
use common::quick_config;

use vdfp_gpu::agents::agent;
use vdfp_gpu::algo::trainer::Trainer;
use vdfp_gpu::gpu::DeviceChoice;

#[test]
fn lockstep_evaluation_returns_what_episodes_one_after_another_return() {
    let episodes = 4;
    for device in [DeviceChoice::Cpu, DeviceChoice::CpuAdapter] {
        for algo in ["vdfp", "ddpg", "td3", "sac", "ddsr", "ppo", "a2c"] {
            let config = quick_config(&[&format!("algo=\"{algo}\""), &format!("run.eval_episodes={episodes}")]);
            let trainer = || Trainer::new(&config, agent(&config, device).unwrap()).unwrap();
            let (mut lockstep, mut one_by_one) = (trainer(), trainer());
            let before = lockstep.agent.executor().counts();
            let together = lockstep.evaluate(episodes).unwrap();
            let lockstep_counts = lockstep.agent.executor().counts().since(&before);
            let before = one_by_one.agent.executor().counts();
            let apart = one_by_one.evaluate_watched(episodes, &mut |_| Ok(())).unwrap();
            let apart_counts = one_by_one.agent.executor().counts().since(&before);
            let what = format!("{algo} on {device:?}");
            assert_eq!(together, apart, "{what}: (mean, std) of the returns");
            // One program and readback per lockstep step (as many as the
            // longest episode), against one per step of every episode.
            assert!(
                lockstep_counts.submits < apart_counts.submits && lockstep_counts.readbacks < apart_counts.readbacks,
                "{what}: {lockstep_counts:?} against {apart_counts:?}"
            );
            assert_eq!(
                lockstep_counts.readback_bytes,
                lockstep_counts.readbacks * (episodes as u64) * apart_counts.readback_bytes / apart_counts.readbacks,
                "{what}: each lockstep readback holds every episode's action"
            );
            // A second evaluation draws new episodes, in lockstep as apart.
            assert_eq!(
                lockstep.evaluate(episodes).unwrap(),
                one_by_one.evaluate_watched(episodes, &mut |_| Ok(())).unwrap()
            );
        }
    }
}
