//! The host-thread runner: MuJoCo steps on its own thread so physics overlaps
//! the trainer's device work. The trainer sends one action per environment
//! ([`EnvRunner::send`]), does its training step, then collects the outcomes
//! ([`EnvRunner::receive`]). Episodes reset themselves; each outcome says
//! whether its episode ended, with the episode's true return and length.
//!
//! One runner holds one environment (DDPG, VDFP) or N stepped together (PPO,
//! A2C). Dropping the runner or calling [`EnvRunner::stop`] ends the thread;
//! an error or panic inside it reaches the trainer as an [`EnvError`] on the
//! next call, never as a hang.

use std::panic::AssertUnwindSafe;
use std::thread::JoinHandle;

use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvError, Sender, TryRecvError, bounded};

use super::{DelayedRewards, EnvError, RewardDelay, Task, TaskKind, TaskParams};

/// What one environment did in one step.
#[derive(Clone, Debug, PartialEq)]
pub struct Outcome {
    /// The observation after the step (the episode's last one if it ended).
    pub obs: Vec<f64>,
    /// The reward to learn from (after the reward delay).
    pub reward: f64,
    /// The task's own reward for this step.
    pub true_reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    /// Why MuJoCo gave up, if it did (the episode then counts as truncated).
    pub unstable: Option<String>,
    /// When the episode ended: its summary and the next episode's first observation.
    pub finished: Option<FinishedEpisode>,
}

/// A finished episode, as seen by the runner.
#[derive(Clone, Debug, PartialEq)]
pub struct FinishedEpisode {
    /// Sum of the task's true rewards.
    pub episodic_return: f64,
    pub length: u32,
    pub next_obs: Vec<f64>,
}

/// Which environments to run.
#[derive(Clone, Debug)]
pub struct EnvSpec {
    pub kind: TaskKind,
    pub params: TaskParams,
    pub delay: RewardDelay,
}

enum Command {
    Step(Vec<Vec<f64>>),
    #[doc(hidden)]
    Panic,
}

/// The trainer's handle on the environment thread.
pub struct EnvRunner {
    commands: Option<Sender<Command>>,
    results: Receiver<Result<Vec<Outcome>, EnvError>>,
    thread: Option<JoinHandle<()>>,
    initial: Vec<Vec<f64>>,
    action_dim: usize,
    obs_dim: usize,
    in_flight: bool,
}

struct Slot {
    task: Task,
    delay: DelayedRewards,
    episodic_return: f64,
    /// Per-episode reseeding (see [`EnvRunner::spawn_from`]): base seed and episode number.
    reseed: Option<(u64, u64)>,
}

impl Slot {
    fn reset(&mut self) -> Vec<f64> {
        if let Some((seed, episode)) = &mut self.reseed {
            self.task.seed(seed.wrapping_add(episode.wrapping_mul(0x9E37_79B9_7F4A_7C15)));
            *episode += 1;
        }
        self.task.reset()
    }
}

impl EnvRunner {
    /// Starts `count` environments on one thread; environment `i` is seeded
    /// with `seed + i`. Fails if a task cannot be built.
    pub fn spawn(spec: EnvSpec, count: usize, seed: u64) -> Result<Self, EnvError> {
        Self::start(spec, count, seed, None)
    }

    /// Like [`spawn`](Self::spawn), but every episode's reset noise is seeded
    /// from `(seed, environment, episode number)`, counting from
    /// `first_episode`: a run resumed at an episode boundary sees the same
    /// start states as one that never stopped.
    pub fn spawn_from(spec: EnvSpec, count: usize, seed: u64, first_episode: u64) -> Result<Self, EnvError> {
        Self::start(spec, count, seed, Some(first_episode))
    }

    fn start(spec: EnvSpec, count: usize, seed: u64, first_episode: Option<u64>) -> Result<Self, EnvError> {
        if count == 0 {
            return Err(EnvError::Runner("needs at least one environment".into()));
        }
        let (command_tx, command_rx) = bounded::<Command>(1);
        let (result_tx, result_rx) = bounded::<Result<Vec<Outcome>, EnvError>>(1);
        let (init_tx, init_rx) = bounded::<Result<(Vec<Vec<f64>>, usize, usize), EnvError>>(1);
        let thread = std::thread::Builder::new()
            .name("mujoco".into())
            .spawn(move || {
                let mut slots = Vec::with_capacity(count);
                for i in 0..count {
                    match Task::new(spec.kind, spec.params.clone(), seed.wrapping_add(i as u64)) {
                        Ok(task) => {
                            let env_seed = seed.wrapping_add((i as u64).wrapping_mul(0xD1B5_4A32_D192_ED03));
                            let reseed = first_episode.map(|e| (env_seed, e));
                            slots.push(Slot {
                                task,
                                delay: DelayedRewards::new(spec.delay),
                                episodic_return: 0.0,
                                reseed,
                            })
                        }
                        Err(e) => {
                            let _ = init_tx.send(Err(e));
                            return;
                        }
                    }
                }
                let first: Vec<Vec<f64>> = slots.iter_mut().map(|s| s.reset()).collect();
                let dims = (slots[0].task.action_dim(), slots[0].task.obs_dim());
                if init_tx.send(Ok((first, dims.0, dims.1))).is_err() {
                    return;
                }
                // Ends when the trainer drops its sender.
                while let Ok(command) = recv_soon(&command_rx, ENV_SPIN) {
                    let actions = match command {
                        Command::Step(actions) => actions,
                        Command::Panic => panic!("panic injected by a test"),
                    };
                    let result = step_all(&mut slots, &actions);
                    let failed = result.is_err();
                    if result_tx.send(result).is_err() || failed {
                        return;
                    }
                }
            })
            .map_err(|e| EnvError::Runner(format!("could not start the environment thread: {e}")))?;
        let mut runner = EnvRunner {
            commands: Some(command_tx),
            results: result_rx,
            thread: Some(thread),
            initial: Vec::new(),
            action_dim: 0,
            obs_dim: 0,
            in_flight: false,
        };
        match init_rx.recv() {
            Ok(Ok((first, action_dim, obs_dim))) => {
                runner.initial = first;
                runner.action_dim = action_dim;
                runner.obs_dim = obs_dim;
                Ok(runner)
            }
            Ok(Err(e)) => Err(e),
            Err(_) => Err(runner.thread_failure()),
        }
    }

    /// The first observation of each environment's first episode.
    pub fn initial_observations(&self) -> &[Vec<f64>] {
        &self.initial
    }

    pub fn num_envs(&self) -> usize {
        self.initial.len()
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Hands one action per environment to the thread and returns at once.
    pub fn send(&mut self, actions: Vec<Vec<f64>>) -> Result<(), EnvError> {
        if self.in_flight {
            return Err(EnvError::Runner("send called twice without receive".into()));
        }
        if actions.len() != self.num_envs() {
            return Err(EnvError::Runner(format!("{} actions for {} environments", actions.len(), self.num_envs())));
        }
        let sent = self.commands.as_ref().is_some_and(|c| c.send(Command::Step(actions)).is_ok());
        if !sent {
            return Err(self.thread_failure());
        }
        self.in_flight = true;
        Ok(())
    }

    /// Waits for the outcomes of the last [`send`](Self::send).
    pub fn receive(&mut self) -> Result<Vec<Outcome>, EnvError> {
        if !self.in_flight {
            return Err(EnvError::Runner("receive called without send".into()));
        }
        self.in_flight = false;
        match recv_soon(&self.results, TRAINER_SPIN) {
            Ok(result) => result,
            Err(_) => Err(self.thread_failure()),
        }
    }

    /// `send` then `receive`.
    pub fn step(&mut self, actions: Vec<Vec<f64>>) -> Result<Vec<Outcome>, EnvError> {
        self.send(actions)?;
        self.receive()
    }

    /// Stops the thread and waits for it.
    pub fn stop(mut self) -> Result<(), EnvError> {
        self.commands = None;
        match self.thread.take().map(|t| t.join()) {
            Some(Err(payload)) => {
                Err(EnvError::Runner(format!("the environment thread panicked: {}", panic_message(&payload))))
            }
            _ => Ok(()),
        }
    }

    #[doc(hidden)]
    /// Makes the thread panic (for tests of error propagation).
    pub fn inject_panic(&mut self) {
        if let Some(c) = &self.commands {
            let _ = c.send(Command::Panic);
        }
        self.in_flight = true;
    }

    /// The thread is gone: join it and say why.
    fn thread_failure(&mut self) -> EnvError {
        self.commands = None;
        match self.thread.take().map(|t| t.join()) {
            Some(Err(payload)) => {
                EnvError::Runner(format!("the environment thread panicked: {}", panic_message(&payload)))
            }
            _ => EnvError::Runner("the environment thread stopped".into()),
        }
    }
}

impl Drop for EnvRunner {
    fn drop(&mut self) {
        self.commands = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// How long each side spins before it sleeps on the channel. Waking a
/// sleeping thread costs ~10 us here, a quarter of a HalfCheetah step, so a
/// short spin keeps back-to-back steps cheap; the environment side spins
/// less because while it waits the trainer may want both cores.
const TRAINER_SPIN: Duration = Duration::from_micros(200);
const ENV_SPIN: Duration = Duration::from_micros(50);

/// `recv`, but spinning for up to `spin` before blocking.
fn recv_soon<T>(rx: &Receiver<T>, spin: Duration) -> Result<T, RecvError> {
    let start = Instant::now();
    loop {
        match rx.try_recv() {
            Ok(v) => return Ok(v),
            Err(TryRecvError::Disconnected) => return Err(RecvError),
            Err(TryRecvError::Empty) if start.elapsed() < spin => std::hint::spin_loop(),
            Err(TryRecvError::Empty) => return rx.recv(),
        }
    }
}

fn panic_message(payload: &Box<dyn std::any::Any + Send>) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

fn step_all(slots: &mut [Slot], actions: &[Vec<f64>]) -> Result<Vec<Outcome>, EnvError> {
    slots.iter_mut().zip(actions).map(|(slot, action)| step_one(slot, action)).collect()
}

fn step_one(slot: &mut Slot, action: &[f64]) -> Result<Outcome, EnvError> {
    // A panic inside MuJoCo's wrapper must not poison the other slots' state silently.
    let step = std::panic::catch_unwind(AssertUnwindSafe(|| slot.task.step(action))).map_err(|p| {
        EnvError::Runner(format!("stepping {} panicked: {}", slot.task.kind().name(), panic_message(&p)))
    })??;
    let done = step.done();
    let reward = slot.delay.deliver(step.reward, done);
    slot.episodic_return += step.reward;
    let finished = done.then(|| {
        let summary = FinishedEpisode {
            episodic_return: slot.episodic_return,
            length: slot.task.steps(),
            next_obs: slot.reset(),
        };
        slot.episodic_return = 0.0;
        summary
    });
    Ok(Outcome {
        obs: step.obs,
        reward,
        true_reward: step.reward,
        terminated: step.terminated,
        truncated: step.truncated,
        unstable: step.unstable,
        finished,
    })
}
