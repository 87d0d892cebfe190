//! `vdfp-gpu env rollout`: a uniformly random policy run three ways on the
//! same seed, to show what our task wrapper and the host-thread runner cost
//! on top of MuJoCo itself:
//! 1. bare physics: `mj_step` x frame skip with the same controls (the floor);
//! 2. [`Task::step`]: observation, reward terms, health checks, resets;
//! 3. [`EnvRunner`]: the same through the environment thread and its channels.

use std::time::Instant;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::{EnvError, EnvRunner, EnvSpec, RewardDelay, Task, TaskKind};

/// What one rollout measured.
#[derive(Clone, Debug)]
pub struct RolloutReport {
    pub task: &'static str,
    pub steps: u64,
    pub physics_steps_per_s: f64,
    pub task_steps_per_s: f64,
    pub runner_steps_per_s: f64,
    pub episodes: u64,
    pub mean_return: f64,
}

impl RolloutReport {
    /// Human-readable lines for the terminal.
    pub fn summary(&self) -> String {
        let overhead = |rate: f64| 100.0 * (self.physics_steps_per_s / rate - 1.0);
        let mean =
            if self.episodes > 0 { format!("{:.2}", self.mean_return) } else { "n/a (no episode finished)".into() };
        format!(
            "{task}: {steps} steps of a uniform random policy\n  bare MuJoCo (mj_step x frame skip): {p:>10.0} steps/s\n  Task::step:                         {t:>10.0} steps/s  ({to:+.1}% time vs bare)\n  EnvRunner (host thread):            {r:>10.0} steps/s  ({ro:+.1}% time vs bare)\n  episodes finished: {e}, mean episode return: {mean}",
            task = self.task,
            steps = self.steps,
            p = self.physics_steps_per_s,
            t = self.task_steps_per_s,
            to = overhead(self.task_steps_per_s),
            r = self.runner_steps_per_s,
            ro = overhead(self.runner_steps_per_s),
            e = self.episodes,
        )
    }
}

fn random_action(rng: &mut StdRng, bounds: &[[f64; 2]]) -> Vec<f64> {
    bounds.iter().map(|[lo, hi]| rng.random_range(*lo..*hi)).collect()
}

/// Runs `steps` random steps three ways (see the module docs).
pub fn random_rollout(kind: TaskKind, seed: u64, steps: u64) -> Result<RolloutReport, EnvError> {
    let params = kind.defaults();

    // 2 first: the task wrapper, recording where episodes end so the bare
    // physics below can reset at the same steps and walk the same states.
    let mut task = Task::new(kind, params.clone(), seed)?;
    let bounds = task.action_bounds().to_vec();
    let mut rng = StdRng::seed_from_u64(seed ^ 0x5eed);
    task.reset();
    let (mut episodes, mut return_sum, mut current) = (0u64, 0.0, 0.0);
    let mut ends = Vec::new();
    let start = Instant::now();
    for i in 0..steps {
        let action = random_action(&mut rng, &bounds);
        let step = task.step(&action)?;
        current += step.reward;
        if step.done() {
            episodes += 1;
            return_sum += current;
            current = 0.0;
            ends.push(i);
            task.reset();
        }
    }
    let task_rate = steps as f64 / start.elapsed().as_secs_f64();

    // 1. Bare physics on the same actions and resets.
    let mut task = Task::new(kind, params.clone(), seed)?;
    let mut rng = StdRng::seed_from_u64(seed ^ 0x5eed);
    task.reset();
    let mut next_end = ends.iter().peekable();
    let start = Instant::now();
    for i in 0..steps {
        let action = random_action(&mut rng, &bounds);
        task.physics_only_step(&action);
        if next_end.next_if_eq(&&i).is_some() {
            task.reset();
        }
    }
    let physics = steps as f64 / start.elapsed().as_secs_f64();

    // 3. Through the runner thread.
    let mut runner = EnvRunner::spawn(EnvSpec { kind, params, delay: RewardDelay::None }, 1, seed)?;
    let mut rng = StdRng::seed_from_u64(seed ^ 0x5eed);
    let start = Instant::now();
    for _ in 0..steps {
        let action = random_action(&mut rng, &bounds);
        runner.step(vec![action])?;
    }
    let runner_rate = steps as f64 / start.elapsed().as_secs_f64();
    runner.stop()?;

    Ok(RolloutReport {
        task: kind.name(),
        steps,
        physics_steps_per_s: physics,
        task_steps_per_s: task_rate,
        runner_steps_per_s: runner_rate,
        episodes,
        mean_return: if episodes > 0 { return_sum / episodes as f64 } else { f64::NAN },
    })
}
