//! `vdfp-gpu bench train`: env steps per second of the `train` loop itself
//! on each executor (wall clock, past pre-training, with the config's
//! evaluation, logs and checkpoints) and what each env step dispatches,
//! submits, uploads and reads back; then the components the loop is made
//! of, the logs' cost and (with `--profile`) where the CPU twins' time goes,
//! op by op. `--json` prints the loop's figures as one JSON object per
//! executor and nothing else.

use std::path::Path;

use anyhow::Result;

use serde::Serialize;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use crate::agents::{agent, executor};
use crate::algo::trainer::Trainer;
use crate::gpu::DeviceChoice;
use crate::nn::counts::ExecutorCounts;
use crate::run::RunDir;

use crate::algo::config::vdfp::ReturnSchedule;
use crate::algo::trainer::PURPOSE_BATCH;
use crate::algo::trainer::{Agent, TrainError};
use crate::algo::vdfp::VdfpAgent;
use crate::config::RunConfig;
use crate::env::Task;
use crate::nn::graph::Graph;

/// What `bench train` measures and prints.
pub struct BenchTrainOptions<'a> {
    pub device: &'a str,
    pub config_file: Option<&'a Path>,
    pub sets: &'a [String],
    /// Seconds per component and executor.
    pub seconds: f64,
    /// Seconds of the real loop per executor.
    pub loop_seconds: f64,
    pub profile: bool,
    /// Only the real loop's figures, as JSON lines.
    pub json: bool,
    /// Seeds whose loops run at once (`train --seeds`).
    pub seeds: u32,
    /// How wgpu executors record programs; `None`s: each executor's default.
    pub gpu: GpuOptions,
}

/// How a wgpu executor records programs, where a benchmark overrides its
/// defaults (`None`: the executor's own).
#[derive(Clone, Copy, Debug, Default)]
pub struct GpuOptions {
    /// Runs of ops as one dispatch (`nn::fusion`).
    pub fusion: Option<bool>,
    /// Each program's next command buffer recorded on a helper thread (`gpu::recorder`).
    pub record_ahead: Option<bool>,
    /// A command buffer per dependency level (`gpu::program`).
    pub level_passes: Option<bool>,
    /// The conv forward kernel (`kernels::conv::ConvForwardKernel`).
    pub conv_forward: Option<crate::kernels::conv::ConvForwardKernel>,
}

impl GpuOptions {
    pub fn apply(&self, exec: &mut dyn crate::nn::executor::Executor) {
        if let Some(on) = self.fusion {
            exec.set_fusion(on);
        }
        if let Some(on) = self.record_ahead {
            exec.set_record_ahead(on);
        }
        if let Some(on) = self.level_passes {
            exec.set_level_passes(on);
        }
        if self.conv_forward.is_some() {
            exec.set_conv_forward(self.conv_forward);
        }
    }
}

pub fn bench_train(options: &BenchTrainOptions) -> Result<()> {
    let BenchTrainOptions { device, config_file, sets, seconds, loop_seconds, profile, json, seeds, gpu } = *options;
    let config = RunConfig::from_file_and_sets(config_file, sets)?;
    let mut timings = Vec::new();
    for d in super::bench_devices(device)? {
        let timing = time_seed_loops(&config, d, loop_seconds, gpu, seeds)?;
        if json {
            // Each executor's line as soon as it is measured: a caller's time limit keeps the earlier ones.
            crate::say!("{}", serde_json::to_string(&timing)?);
        }
        timings.push(timing);
    }
    if json {
        return Ok(());
    }
    print_loop_table(&config, loop_seconds, &timings);
    if config.algo != "vdfp" {
        return bench_agent(device, &config, seconds, profile, gpu);
    }
    let mut profiles = Vec::new();
    crate::say!(
        "VDFP post-pre-train loop, {} (L = {}, batch {}), {seconds} s per component\n",
        config.env.task,
        config.vdfp.window,
        config.vdfp.batch_size
    );
    crate::say!(
        "| executor | act | batch gather+upload | VAE update | actor update | return update | one step as trained (batch, VAE + actor, return update every {}) | env step | loop steps/s |",
        config.vdfp.return_every
    );
    crate::say!("|---|---|---|---|---|---|---|---|---|");
    let mut loop_per_episode = None;
    for choice in super::bench_devices(device)? {
        let mut vdfp = VdfpAgent::new(&config, &move |g: &Graph| executor(choice, g))?;
        gpu.apply(vdfp.executor());
        let name = vdfp.executor().describe();
        let profiling = profile && vdfp.executor().start_profile();
        let t = vdfp_components(&mut vdfp, seconds)?;
        if profiling {
            profiles.extend(vdfp.executor().profile().map(|p| (name.clone(), p.clone())));
        }
        let ms = |s: f64| format!("{:.3} ms", s * 1e3);
        crate::say!(
            "| {name} | {} | {} | {} | {} | {} | {} | {} | {:.0} |",
            ms(t.act),
            ms(t.batch),
            ms(t.vae),
            ms(t.actor),
            ms(t.return_model),
            ms(t.step_as_trained),
            ms(t.env_step),
            t.loop_steps_per_second()
        );
        loop_per_episode = Some(1000.0 / t.loop_steps_per_second());
    }
    print_logging_cost(crate::algo::vdfp::METRICS.len(), seconds, loop_per_episode)?;
    print_profiles(&profiles);
    Ok(())
}

/// The `train` loop on one executor: env steps per second by wall clock
/// and the executor's work per env step, over the same steps.
#[derive(Clone, Debug, Serialize)]
pub struct LoopTiming {
    pub executor: String,
    pub adapter: Option<String>,
    pub algo: String,
    pub task: String,
    /// Seeds whose loops ran at once in the process (`train --seeds`);
    /// with more than one, `steps_per_s` is their sum and the work per
    /// step their mean.
    pub seeds: u32,
    /// Whether a wgpu executor fused runs of ops (`nn::fusion`).
    pub fusion: bool,
    /// Whether a wgpu executor recorded programs ahead (`gpu::recorder`).
    pub record_ahead: bool,
    /// Whether a wgpu executor recorded a command buffer per dependency level (`gpu::program`).
    pub level_passes: bool,
    /// The conv forward kernel chosen (`per-window`, `parallel`); none for the adapter's default.
    pub conv_forward: Option<&'static str>,
    pub steps: u64,
    /// Seconds measured: the loop's, past its warm-up tenth.
    pub seconds: f64,
    /// Seconds before the loop: building the agent and its programs, and
    /// pre-filling the replay.
    pub setup_seconds: f64,
    /// Seconds from the loop's start to its end at the deadline (warm-up,
    /// measured window and stopping).
    pub loop_wall_seconds: f64,
    pub steps_per_s: f64,
    pub dispatches_per_step: f64,
    /// Barrier points as a wgpu executor records the step, by wgpu's rules
    /// from each dispatch's bindings (`DispatchList::barrier_points`); none
    /// on the CPU twins.
    pub barriers_per_step: f64,
    /// Barriers the step's dependencies need: one before every level of a
    /// program's dependency graph but the first (`OpGraph::depth`).
    pub exact_barriers_per_step: f64,
    pub compute_passes_per_step: f64,
    pub submits_per_step: f64,
    pub uploads_per_step: f64,
    pub upload_bytes_per_step: f64,
    pub readbacks_per_step: f64,
    pub readback_bytes_per_step: f64,
    /// Microseconds per env step the host spent recording GPU work
    /// (`GpuContext::recording`: uploads, programs not recorded ahead,
    /// readback copies; not the submits or waits). None on the CPU twins.
    /// With several seeds sharing an adapter, all seeds' time per env step
    /// of one seed.
    pub host_recording_us_per_step: Option<f64>,
    /// Seeds in one set of dispatches (`nn::seed_batch`, on wgpu): the
    /// batch's dispatches per env step (all seeds together), and the share
    /// of the seeds' time spent waiting in rounds for other seeds' host
    /// work, over the whole loop. None for a single seed or the CPU twins.
    pub batch_dispatches_per_step: Option<f64>,
    pub seed_wait_share: Option<f64>,
}

/// [`time_train_loop`] for seeds 1 to `seeds` at once, each on a thread of
/// its own as `train --seeds` runs them: their env steps/s summed, their
/// work per step averaged.
pub fn time_seed_loops(
    config: &RunConfig,
    device: DeviceChoice,
    seconds: f64,
    gpu: GpuOptions,
    seeds: u32,
) -> Result<LoopTiming> {
    if seeds <= 1 {
        return time_train_loop(config, device, seconds, gpu);
    }
    // On a wgpu adapter the seeds share one set of dispatches, as `train --seeds` runs them.
    let agents = crate::agents::SeedAgents::new(device, seeds as usize)?;
    let began = std::time::Instant::now();
    let timings: Vec<LoopTiming> = std::thread::scope(|scope| {
        let handles: Vec<_> = (1..=seeds as u64)
            .map(|seed| {
                let mut seed_config = config.clone();
                seed_config.seed = seed;
                let k = seeds as usize;
                let agents = &agents;
                scope.spawn(move || {
                    let index = seed as usize - 1;
                    let make = |c: &RunConfig| agents.agent(c, index);
                    let timing = crate::agents::in_seed_pool(k, || time_loop(&seed_config, seconds, gpu, &make));
                    agents.done(index);
                    timing?
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(anyhow::anyhow!("a seed's loop panicked"))))
            .collect::<Result<Vec<_>>>()
    })?;
    let k = timings.len() as f64;
    let mean = |f: fn(&LoopTiming) -> f64| timings.iter().map(f).sum::<f64>() / k;
    let first = timings[0].clone();
    let batch = agents.batch().map(|b| b.counts());
    Ok(LoopTiming {
        seeds,
        steps: timings.iter().map(|t| t.steps).sum(),
        seconds: mean(|t| t.seconds),
        setup_seconds: mean(|t| t.setup_seconds),
        loop_wall_seconds: mean(|t| t.loop_wall_seconds),
        steps_per_s: timings.iter().map(|t| t.steps_per_s).sum(),
        dispatches_per_step: mean(|t| t.dispatches_per_step),
        barriers_per_step: mean(|t| t.barriers_per_step),
        exact_barriers_per_step: mean(|t| t.exact_barriers_per_step),
        compute_passes_per_step: mean(|t| t.compute_passes_per_step),
        submits_per_step: mean(|t| t.submits_per_step),
        uploads_per_step: mean(|t| t.uploads_per_step),
        upload_bytes_per_step: mean(|t| t.upload_bytes_per_step),
        readbacks_per_step: mean(|t| t.readbacks_per_step),
        readback_bytes_per_step: mean(|t| t.readback_bytes_per_step),
        host_recording_us_per_step: timings[0].host_recording_us_per_step,
        batch_dispatches_per_step: batch
            .map(|c| mean(|t| t.dispatches_per_step) * k * c.dispatches as f64 / c.seed_dispatches.max(1) as f64),
        seed_wait_share: batch.map(|c| c.seed_wait_seconds / (k * began.elapsed().as_secs_f64())),
        ..first
    })
}

/// Times the `train` loop for `seconds` on `device`: the agent's replay
/// pre-filled with synthetic data, the loop started at its steady phase
/// (past random collection and pre-training), in a scratch run folder, with
/// the config's evaluation, logging and checkpoints. The first tenth of the
/// time (GPU program compiles) is not counted.
pub fn time_train_loop(config: &RunConfig, device: DeviceChoice, seconds: f64, gpu: GpuOptions) -> Result<LoopTiming> {
    time_loop(config, seconds, gpu, &|c| agent(c, device))
}

/// [`time_train_loop`] of the agent `make` makes.
fn time_loop(
    config: &RunConfig,
    seconds: f64,
    gpu: GpuOptions,
    make: &dyn Fn(&RunConfig) -> Result<Box<dyn crate::algo::trainer::Agent>>,
) -> Result<LoopTiming> {
    let setup_began = Instant::now();
    let mut agent = make(config)?;
    gpu.apply(agent.executor());
    let (fusion, record_ahead, level_passes) =
        (agent.executor().fusion(), agent.executor().record_ahead(), agent.executor().level_passes());
    let conv_forward = agent.executor().conv_forward().map(|k| k.label());
    let (executor, adapter) = (agent.executor().describe(), agent.executor().adapter());
    let start_step = agent.prefill_for_benchmark()?;
    let mut config = config.clone();
    config.total_steps = start_step + 1_000_000_000;
    // One scratch folder per seed: loops of several seeds run at once.
    let scratch = std::env::temp_dir().join(format!("vdfp-gpu-bench-loop-{}-seed{}", std::process::id(), config.seed));
    config.run.dir = scratch.display().to_string();
    let run = RunDir::create(&config)?;
    let mut trainer = Trainer::new(&config, agent)?;
    trainer.start_at(start_step);
    // The first tenth is warm-up; the loop ends at the deadline wherever it
    // is (mid-episode or mid-evaluation), without a checkpoint.
    let began = Instant::now();
    let warm_up = std::time::Duration::from_secs_f64(seconds / 10.0);
    trainer.quit_at(began + warm_up + std::time::Duration::from_secs_f64(seconds));
    trainer.report_progress_every(1);
    let never = AtomicBool::new(false);
    let mut first: Option<(Instant, u64, ExecutorCounts, Option<u64>)> = None;
    let mut last: Option<(Instant, u64, ExecutorCounts, Option<u64>)> = None;
    let result = trainer.train(&run, &never, |p| {
        let now = Instant::now();
        match first {
            None if now - began >= warm_up => first = Some((now, p.step, p.counts, p.host_recording_ns)),
            None => {}
            Some(_) => last = Some((now, p.step, p.counts, p.host_recording_ns)),
        }
    });
    let loop_wall_seconds = began.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&scratch);
    result?;
    let ((t0, s0, c0, h0), (t1, s1, c1, h1)) = first.zip(last).ok_or_else(|| {
        anyhow::anyhow!(
            "the loop ran fewer than 2 env steps after its warm-up in {:.1} s: too few to measure (give a longer --loop-seconds)",
            seconds * 1.1
        )
    })?;
    let steps = s1 - s0;
    let counts = c1.since(&c0);
    let per_step = |x: u64| x as f64 / steps as f64;
    let elapsed = (t1 - t0).as_secs_f64();
    Ok(LoopTiming {
        executor,
        adapter,
        algo: config.algo.clone(),
        task: config.env.task.clone(),
        seeds: 1,
        fusion,
        record_ahead,
        level_passes,
        conv_forward,
        steps,
        seconds: elapsed,
        setup_seconds: (began - setup_began).as_secs_f64(),
        loop_wall_seconds,
        steps_per_s: steps as f64 / elapsed,
        dispatches_per_step: per_step(counts.dispatches),
        barriers_per_step: per_step(counts.barriers),
        exact_barriers_per_step: per_step(counts.dependency_levels - counts.programs),
        compute_passes_per_step: per_step(counts.compute_passes),
        submits_per_step: per_step(counts.submits),
        uploads_per_step: per_step(counts.uploads),
        upload_bytes_per_step: per_step(counts.upload_bytes),
        readbacks_per_step: per_step(counts.readbacks),
        readback_bytes_per_step: per_step(counts.readback_bytes),
        host_recording_us_per_step: h0.zip(h1).map(|(a, b)| (b - a) as f64 / 1e3 / steps as f64),
        batch_dispatches_per_step: None,
        seed_wait_share: None,
    })
}

fn print_loop_table(config: &RunConfig, seconds: f64, timings: &[LoopTiming]) {
    crate::say!(
        "{} `train` loop, {}, {seconds} s per executor after pre-training (evaluation every {} steps)\n",
        config.algo,
        config.env.task,
        config.run.eval_every
    );
    crate::say!(
        "| executor | GPU fusion, recording ahead | steps/s | dispatches/step | barriers/step (exact) | submits/step | uploads/step (bytes) | readbacks/step (bytes) |"
    );
    crate::say!("|---|---|---|---|---|---|---|---|");
    for t in timings {
        crate::say!(
            "| {} | {} | {:.0} | {:.1} | {:.1} ({:.1}) | {:.2} | {:.2} ({:.0}) | {:.2} ({:.0}) |",
            t.executor,
            match (&t.adapter, t.fusion, t.record_ahead) {
                (None, ..) => "-",
                (Some(_), true, true) => "on, on",
                (Some(_), true, false) => "on, off",
                (Some(_), false, true) => "off, on",
                (Some(_), false, false) => "off, off",
            },
            t.steps_per_s,
            t.dispatches_per_step,
            t.barriers_per_step,
            t.exact_barriers_per_step,
            t.submits_per_step,
            t.uploads_per_step,
            t.upload_bytes_per_step,
            t.readbacks_per_step,
            t.readback_bytes_per_step
        );
    }
    crate::say!();
}

/// What a run's logs cost: one episode's row of `metrics.csv` (written and
/// handed to the OS) and its TensorBoard event, each beside the loop's time
/// per 1000-step episode (the last executor timed).
fn print_logging_cost(metrics: usize, seconds: f64, loop_per_episode: Option<f64>) -> Result<()> {
    let dir = std::env::temp_dir().join(format!("vdfp-bench-logs-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let names: Vec<String> = (0..metrics + 4).map(|i| format!("losses/metric_{i}")).collect();
    let columns: Vec<&str> = names.iter().map(String::as_str).collect();
    let mut csv = crate::run::CsvLog::open(&dir.join("metrics.csv"), &columns, None)?;
    let mut events = crate::run::tensorboard::EventWriter::create(&dir, None)?;
    let values: Vec<Option<f64>> = (0..columns.len()).map(|i| Some(1234.5678 + i as f64)).collect();
    let timed = |f: &mut dyn FnMut(u64) -> Result<()>| -> Result<f64> {
        let start = std::time::Instant::now();
        let mut n = 0u64;
        while start.elapsed().as_secs_f64() < seconds.min(1.0) || n < 3 {
            f(n)?;
            n += 1;
        }
        Ok(start.elapsed().as_secs_f64() / n as f64)
    };
    let t_csv = timed(&mut |_| Ok(csv.row(&values.iter().map(|&v| crate::run::cell(v)).collect::<Vec<_>>())?))?;
    let t_events = timed(&mut |step| {
        events.scalars(step, columns.iter().copied().zip(values.iter().copied()))?;
        Ok(events.flush()?)
    })?;
    let _ = std::fs::remove_dir_all(&dir);
    let share = |t: f64| {
        loop_per_episode.map_or(String::new(), |l| format!(" ({:.4}% of a 1000-step episode's loop)", 100.0 * t / l))
    };
    crate::say!(
        "\nLogs per episode ({} scalars): metrics.csv row {:.1} us{}, TensorBoard event {:.1} us{}",
        columns.len(),
        t_csv * 1e6,
        share(t_csv),
        t_events * 1e6,
        share(t_events)
    );
    Ok(())
}

/// The op profiles of `bench train --profile`: each program's ops by total
/// time, with the time per call (one call of a program's op per program run).
fn print_profiles(profiles: &[(String, crate::nn::cpu_executor::OpProfile)]) {
    for (name, profile) in profiles {
        crate::say!("\nOp profile, {name} (all components of the run above):\n");
        crate::say!("| program | op | calls | ms per call | share of the program |");
        crate::say!("|---|---|---:|---:|---:|");
        let rows = profile.rows();
        let mut program_totals = std::collections::HashMap::new();
        for (program, _, seconds, _) in &rows {
            *program_totals.entry(*program).or_insert(0.0) += seconds;
        }
        for (program, op, seconds, calls) in rows.iter().filter(|r| r.2 / program_totals[r.0] >= 0.01) {
            crate::say!(
                "| {program} | {op} | {calls} | {:.4} | {:.1}% |",
                seconds / *calls as f64 * 1e3,
                100.0 * seconds / program_totals[program]
            );
        }
    }
}

/// `bench train` for the baselines: the action (drawn, as in training), the
/// learning work per env step (for the off-policy agents one step's updates,
/// batch gather and upload included, which overlap the env step; for PPO and
/// A2C the rollout updates spread over the steps they follow, which do not
/// overlap it) and the env step.
fn bench_agent(device: &str, config: &RunConfig, seconds: f64, profile: bool, gpu: GpuOptions) -> Result<()> {
    let mut profiles = Vec::new();
    use rand::{Rng, SeedableRng};
    let (kind, params) = config.task()?;
    let mut task = crate::env::Task::new(kind, params, 0)?;
    let (obs, act) = (task.obs_dim(), task.action_dim());
    let on_policy = matches!(config.algo.as_str(), "ppo" | "a2c");
    crate::say!(
        "{} training loop after its random phase, {}, {seconds} s per component\n",
        config.algo,
        config.env.task
    );
    crate::say!(
        "| executor | act | learning per env step ({}) | env step | loop steps/s |",
        if on_policy { "rollout updates, after the step" } else { "updates, overlapping the step" }
    );
    crate::say!("|---|---|---|---|---|");
    let timed = |f: &mut dyn FnMut(u64) -> Result<()>| -> Result<f64> {
        f(0)?;
        let start = std::time::Instant::now();
        let mut n = 0u64;
        while start.elapsed().as_secs_f64() < seconds || n < 3 {
            f(n)?;
            n += 1;
        }
        Ok(start.elapsed().as_secs_f64() / n as f64)
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let mut transition = move || -> (Vec<f32>, Vec<f32>, f64) {
        (
            (0..obs).map(|_| rng.random_range(-1.0..1.0)).collect(),
            (0..act).map(|_| rng.random_range(-1.0..1.0)).collect(),
            rng.random_range(-1.0..1.0),
        )
    };
    for choice in super::bench_devices(device)? {
        let mut agent = agent(config, choice)?;
        gpu.apply(agent.executor());
        let name = agent.executor().describe();
        let profiling = profile && agent.executor().start_profile();
        if !on_policy {
            for i in 0..5000 {
                let (s, a, r) = transition();
                agent.observe(&s, &a, r, &s, i % 1000 == 999)?;
            }
        }
        let state = vec![0.1f32; obs];
        let t_act = timed(&mut |i| {
            agent.sample_action(&state, i)?;
            Ok(())
        })?;
        let base = 1u64 << 40; // far past any random phase
        let episode = crate::algo::trainer::EpisodeData { states: &[], actions: &[], rewards: &[] };
        let t_learn = timed(&mut |i| {
            agent.updates(base + i)?;
            let (s, a, r) = transition();
            agent.observe(&s, &a, r, &s, false)?;
            if i % 1000 == 999 {
                agent.episode_end(base + i, crate::algo::trainer::EpisodeData { ..episode })?;
            }
            if i % 10 == 9 {
                agent.read_metrics(base + i)?; // waits for queued GPU work
            }
            Ok(())
        })?;
        task.reset();
        let zero = vec![0.0; act];
        let t_env = timed(&mut |_| {
            if task.step(&zero)?.done() {
                task.reset();
            }
            Ok(())
        })?;
        let ms = |s: f64| format!("{:.3} ms", s * 1e3);
        let step = if on_policy { t_act + t_learn + t_env } else { t_act + t_learn.max(t_env) };
        crate::say!("| {name} | {} | {} | {} | {:.0} |", ms(t_act), ms(t_learn), ms(t_env), 1.0 / step);
        if profiling {
            profiles.extend(agent.executor().profile().map(|p| (name.clone(), p.clone())));
        }
    }
    print_profiles(&profiles);
    Ok(())
}

/// Seconds per call of each part of the post-pre-train loop, measured by
/// [`vdfp_components`].
#[derive(Clone, Debug)]
pub struct ComponentTimes {
    pub act: f64,
    pub batch: f64,
    /// Each alone (the VAE with its Adam step).
    pub vae: f64,
    pub actor: f64,
    pub return_model: f64,
    /// One post-pre-training step's device work as training runs it: the
    /// batch, the VAE and actor updates (at once where the executor can, and
    /// through the prefetch when it is on) and its share of the return-model
    /// updates (`return_schedule`).
    pub step_as_trained: f64,
    pub env_step: f64,
}

impl ComponentTimes {
    /// Env steps per second of the whole loop: device work per step plus
    /// the part of the env step it does not hide (physics overlaps the updates).
    pub fn loop_steps_per_second(&self) -> f64 {
        1.0 / (self.act + self.step_as_trained.max(self.env_step))
    }
}

/// Times each program of a VDFP agent over `seconds` each, with the replay
/// store filled with synthetic episodes (values do not change the cost).
pub fn vdfp_components(agent: &mut VdfpAgent, seconds: f64) -> Result<ComponentTimes, TrainError> {
    let this = agent;
    let (s, a) = (this.model.dims.obs, this.model.dims.act);
    this.fill_replay_synthetic(9);
    let sync = |t: &mut VdfpAgent| -> Result<(), TrainError> {
        t.exec.download(t.model.io.loss_actor)?;
        Ok(())
    };
    let time = |t: &mut VdfpAgent,
                f: &mut dyn FnMut(&mut VdfpAgent, u64) -> Result<(), TrainError>|
     -> Result<f64, TrainError> {
        f(t, 0)?; // warm-up (compiles GPU programs)
        sync(t)?;
        let start = Instant::now();
        let mut n = 0u64;
        while start.elapsed().as_secs_f64() < seconds || n < 3 {
            f(t, n)?;
            n += 1;
            if n.is_multiple_of(10) {
                sync(t)?;
            }
        }
        sync(t)?;
        Ok(start.elapsed().as_secs_f64() / n as f64)
    };
    let obs = vec![0.1f32; s];
    let act = time(this, &mut |t, _| t.policy(&obs).map(|_| ()))?;
    let batch = time(this, &mut |t, i| t.upload_batch(PURPOSE_BATCH, i))?;
    let vae = time(this, &mut |t, _| Ok(t.exec.run(&t.model.vae_step)?))?;
    let actor = time(this, &mut |t, i| {
        t.upload_actor_batch(i)?;
        Ok(t.exec.run(&t.model.train_actor)?)
    })?;
    let return_model = time(this, &mut |t, _| Ok(t.exec.run(&t.model.train_return)?))?;
    let every = this.config.vdfp.return_every;
    let step_as_trained = match this.config.vdfp.return_schedule {
        ReturnSchedule::Interleaved => time(this, &mut |t, i| {
            t.train_step(i)?;
            if (i + 1).is_multiple_of(every) {
                t.train_return_model(i)?;
            }
            Ok(())
        })?,
        ReturnSchedule::EpisodeEnd => {
            // A step between episode ends, plus one episode end's share:
            // its return updates and the refill of the step after them
            // (timed as bursts, since a benchmark may not run an episode).
            let episode = this.params.max_episode_steps as u64;
            let per_episode = episode / every;
            let between = time(this, &mut |t, i| t.train_step(i))?;
            let burst = time(this, &mut |t, i| {
                for k in 0..per_episode {
                    t.train_return_model(i * per_episode + k)?;
                }
                t.train_step(i)
            })?;
            between + (burst - between).max(0.0) / episode as f64
        }
    };
    let mut task = Task::new(this.kind, this.params.clone(), 0)?;
    task.reset();
    let zero = vec![0.0; a];
    let start = Instant::now();
    let mut n = 0u64;
    while start.elapsed().as_secs_f64() < seconds {
        if task.step(&zero)?.done() {
            task.reset();
        }
        n += 1;
    }
    let env_step = start.elapsed().as_secs_f64() / n as f64;
    Ok(ComponentTimes { act, batch, vae, actor, return_model, step_as_trained, env_step })
}
