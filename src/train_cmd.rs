//! `vdfp-gpu train` and `vdfp-gpu eval`: config in, executor chosen, run
//! folder made (or reopened), the trainer driven with a progress bar and
//! Ctrl-C handling.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result, bail};

use crate::agents::agent;
use crate::algo::trainer::{Progress, TrainError, TrainSummary, Trainer, model_config};
use crate::config::RunConfig;
use crate::gpu::DeviceChoice;
use crate::run::lock::{FolderLock, RUN_LOCK};
use crate::run::provenance::{self, RunEntry};
use crate::run::seeds::SeedGroup;
use crate::run::{RunDir, checkpoint};

/// What `vdfp-gpu train` was asked for.
#[derive(Clone, Copy)]
pub struct TrainOptions<'a> {
    pub device: DeviceChoice,
    pub config_file: Option<&'a Path>,
    pub sets: &'a [String],
    /// A run folder, or a seed group's, to continue.
    pub resume: Option<&'a Path>,
    pub print_config: bool,
    /// With `print_config`: each key's meaning above it.
    pub explain: bool,
    /// A progress bar where standard error is a terminal.
    pub progress: bool,
    pub progress_every: f64,
    /// Seeds to train at once in this process (`--seeds`).
    pub seeds: Option<&'a [u64]>,
    /// Runs that differ only in seed to train at once in this process
    /// (`--together`): each a config file to start or a run folder to resume.
    pub together: &'a [PathBuf],
}

pub fn train(options: &TrainOptions) -> Result<()> {
    let TrainOptions {
        device,
        config_file,
        sets,
        resume,
        print_config,
        explain,
        progress,
        progress_every,
        seeds,
        together,
    } = *options;
    if !together.is_empty() {
        return train_together(device, together, progress_every);
    }
    if let Some(path) = resume
        && SeedGroup::is_group(path)
    {
        return resume_group(device, path, sets, progress_every);
    }
    if resume.is_none() {
        let config = RunConfig::from_file_and_sets(config_file, sets)?;
        // `--seeds`, or `seeds = [...]` in the config: a group of runs.
        let group_seeds = seeds.map(<[u64]>::to_vec).unwrap_or_else(|| config.seeds.clone());
        if !group_seeds.is_empty() && !print_config {
            return train_group(device, &config, &group_seeds, progress_every);
        }
    }
    let mut lock = None;
    let (run, config, ckpt) = match resume {
        Some(path) => {
            let (run, config, ckpt, folder_lock) = open_for_resume(path, sets)?;
            lock = Some(folder_lock);
            (Some(run), config, Some(ckpt))
        }
        None => (None, RunConfig::from_file_and_sets(config_file, sets)?, None),
    };
    if print_config {
        crate::console::out(&if explain { config.to_explained_toml() } else { config.to_toml() });
        return Ok(());
    }
    let agent = agent(&config, device)?;
    let run = match run {
        Some(r) => r,
        None => {
            let run = RunDir::create(&config)?;
            lock = Some(FolderLock::acquire(&run.path, RUN_LOCK, "train")?);
            run
        }
    };
    let _lock = lock;
    crate::note!("run folder: {}", run.path.display());
    let mut trainer = start_trainer(&config, agent, &run, ckpt, "")?;
    let resume_hint = resume_command(&run.path, device);
    let stop = Arc::new(AtomicBool::new(false));
    install_stop_handler(&stop, resume_hint.clone(), vec![run.path.clone()]);
    if let Ok(text) = std::env::var("VDFP_PAUSE_AT_STEP") {
        // For tests of signals and locks: hold still at a given step (after
        // printing "paused") until a stop signal arrives; with
        // VDFP_PAUSE_HOLD set, for good (until a second signal ends it).
        let at: u64 = text.parse().context("VDFP_PAUSE_AT_STEP must be a step number")?;
        let hold = std::env::var_os("VDFP_PAUSE_HOLD").is_some();
        let flag = stop.clone();
        let mut paused = false;
        let pause = move |p: &Progress| {
            if p.step >= at && !paused {
                paused = true;
                crate::note!("paused at step {}", p.step);
                while hold || !flag.load(Ordering::SeqCst) {
                    std::thread::sleep(std::time::Duration::from_millis(10));
                }
            }
        };
        return finish(trainer.train(&run, &stop, pause), &run, &resume_hint);
    }
    if let Some(at) = stop_after_step()? {
        let flag = stop.clone();
        let bar_stop = move |p: &Progress| {
            if p.step >= at {
                flag.store(true, Ordering::SeqCst);
            }
        };
        return finish(trainer.train(&run, &stop, bar_stop), &run, &resume_hint);
    }
    // A bar where standard error is a terminal; plain lines (every
    // `progress_every` seconds and at every evaluation) where it is not
    // (nohup, sbatch) or with --no-progress.
    use std::io::IsTerminal;
    let draw_bar = progress && std::io::stderr().is_terminal();
    let bar = if draw_bar { indicatif::ProgressBar::new(config.total_steps) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        // The ETA is ours (in the message): indicatif's would count a resumed run's earlier steps as this run's.
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps  {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_position(trainer.step());
    if draw_bar {
        crate::console::draw_beside(Some(bar.clone()));
    }
    crate::note!(
        "training {} with {} from step {} to {} ({} steps to go)",
        config.env.task,
        config.algo,
        trainer.step(),
        config.total_steps,
        config.total_steps.saturating_sub(trainer.step())
    );
    let to_go = config.total_steps.saturating_sub(trainer.step());
    // Estimates run to total_steps; with a stop return training may end sooner.
    let bound = if config.run.stop_at_return.is_some() { "at most " } else { "" };
    if to_go > 0 {
        crate::note!("estimated time: printed once training has run 1% of the steps to go, past any random phase");
    }
    let mut eta = Eta::new((to_go / 100).max(100));
    let mut estimated = false;
    let mut last_line = std::time::Instant::now();
    let mut last_eval_shown = None;
    let result = trainer.train(&run, &stop, |p| {
        let left = eta.observe(p);
        if let Some(left) = left
            && !estimated
            && p.step < p.total
        {
            estimated = true;
            crate::note!(
                "estimated time to go at step {}: {bound}{} (at {:.0} steps/s while training)",
                p.step,
                duration_text(left),
                eta.rate().unwrap_or(0.0)
            );
        }
        let left = left.map_or_else(|| "-".to_string(), |l| format!("{bound}{}", duration_text(l)));
        let fmt = |v: Option<f64>| v.map(|x| format!("{x:.1}")).unwrap_or_else(|| "-".into());
        let msg = format!(
            "{} | {:.0} steps/s | return latest {} mean(100) {} | ETA {left}",
            p.phase,
            p.steps_per_second,
            fmt(p.latest_return),
            fmt(p.mean_return)
        );
        bar.set_position(p.step);
        bar.set_message(msg.clone());
        if draw_bar {
            return;
        }
        if let Some((at, mean, std)) = p.last_eval
            && last_eval_shown != Some(at)
        {
            last_eval_shown = Some(at);
            crate::note!("step {at}/{}: evaluation {mean:.1} +- {std:.1}", p.total);
        }
        if last_line.elapsed().as_secs_f64() >= progress_every {
            last_line = std::time::Instant::now();
            crate::note!("step {}/{}: {msg}", p.step, p.total);
        }
    });
    crate::console::draw_beside(None);
    bar.finish_and_clear();
    finish(result, &run, &resume_hint)
}

/// `train --seeds`: a group folder with a run folder per seed
/// (`run::seeds`), the seeds trained at once on threads of this process.
fn train_group(device: DeviceChoice, config: &RunConfig, seeds: &[u64], progress_every: f64) -> Result<()> {
    if seeds.is_empty() {
        bail!("--seeds needs at least one seed");
    }
    // The device, the model and the seeds' memory are checked before any folder is made.
    let (probe, per_seed) = crate::agents::agent_of_group(config, device, seeds.len())?;
    drop(probe);
    crate::note!(
        "memory: {} per seed (parameters, optimiser state, activations and replay), {} for {} seeds",
        crate::agents::bytes_text(per_seed),
        crate::agents::bytes_text(per_seed * seeds.len() as u64),
        seeds.len()
    );
    let (path, runs) = SeedGroup::create(config, seeds)?;
    crate::note!("group folder: {} (seeds {seeds:?})", path.display());
    let mut members = Vec::new();
    for (seed_config, run) in runs {
        let lock = FolderLock::acquire(&run.path, RUN_LOCK, "train --seeds")?;
        members.push(Ok(GroupMember { config: seed_config, run, ckpt: None, lock }));
    }
    run_group(device, resume_command(&path, device), seeds, members, progress_every)
}

/// `train --together A B ...`: runs that differ only in seed (each a config
/// file to start, its folder made under its `run.dir`, or a run folder to
/// resume) trained at once as a seed group's are, each in its own folder
/// (what `sweep` runs for a group of seeds).
fn train_together(device: DeviceChoice, paths: &[PathBuf], progress_every: f64) -> Result<()> {
    let mut opened = Vec::new();
    for path in paths {
        opened.push(if path.is_dir() {
            let (run, config, ckpt, lock) = open_for_resume(path, &[])?;
            (config, Some(run), Some(ckpt), Some(lock))
        } else {
            (RunConfig::from_file_and_sets(Some(path), &[])?, None, None, None)
        });
    }
    // The seeds must be all that differs (the run folders' places aside).
    let first = opened[0].0.without_seed();
    if let Some(i) = opened.iter().position(|(c, ..)| c.without_seed() != first) {
        bail!(
            "--together trains runs that differ only in seed, but {} differs from {} in more",
            paths[i].display(),
            paths[0].display()
        );
    }
    let seeds: Vec<u64> = opened.iter().map(|(c, ..)| c.seed).collect();
    // The same run given twice (or two runs of one seed) would train one seed twice.
    crate::config::check_seed_list(&seeds).map_err(|e| anyhow::anyhow!("--together: {e} (each run once)"))?;
    let (probe, _) = crate::agents::agent_of_group(&opened[0].0, device, seeds.len())?;
    drop(probe);
    let mut members: Vec<Result<GroupMember>> = Vec::new();
    for (config, run, ckpt, lock) in opened {
        let (run, lock) = match (run, lock) {
            (Some(run), Some(lock)) => (run, lock),
            _ => {
                let run = RunDir::create(&config)?;
                let lock = FolderLock::acquire(&run.path, RUN_LOCK, "train --together")?;
                (run, lock)
            }
        };
        crate::note!("[seed {}] run folder: {}", config.seed, run.path.display());
        members.push(Ok(GroupMember { config, run, ckpt, lock }));
    }
    // Resuming: the same runs, each now from its folder.
    let folders: Vec<String> = members
        .iter()
        .flatten()
        .map(|m| format!("--together {}", crate::sweep::shell_quote(&m.run.path.display().to_string())))
        .collect();
    let hint = train_command_line(&folders.join(" "), device);
    run_group(device, hint, &seeds, members, progress_every)
}

/// `train --resume GROUP`: every seed of a group from its checkpoint (only
/// `--set total_steps=N` may change). A seed whose folder cannot be resumed
/// is reported and the others go on.
fn resume_group(device: DeviceChoice, path: &Path, sets: &[String], progress_every: f64) -> Result<()> {
    let group = SeedGroup::open(path)?;
    crate::note!("group folder: {} (seeds {:?})", path.display(), group.seeds);
    let members = group
        .members(path)
        .into_iter()
        .map(|(_, run_path)| {
            open_for_resume(&run_path, sets).map(|(run, config, ckpt, lock)| GroupMember {
                config,
                run,
                ckpt: Some(ckpt),
                lock,
            })
        })
        .collect();
    run_group(device, resume_command(path, device), &group.seeds, members, progress_every)
}

/// One seed of a group, ready to train.
struct GroupMember {
    config: RunConfig,
    run: RunDir,
    ckpt: Option<checkpoint::Checkpoint>,
    lock: FolderLock,
}

/// Trains the group's seeds, one thread each, until each finishes, fails or
/// stops (a stop signal stops them all, each at its episode's end). A seed
/// that fails (a diverged loss, a bad checkpoint) stops alone, with its
/// message; the command fails once every seed is done if any did.
fn run_group(
    device: DeviceChoice,
    hint: String,
    seeds: &[u64],
    members: Vec<Result<GroupMember>>,
    progress_every: f64,
) -> Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    let folders = members.iter().flatten().map(|m| m.run.path.clone()).collect();
    install_stop_handler(&stop, hint.clone(), folders);
    let stop_after = stop_after_step()?;
    let k = seeds.len();
    // On a wgpu adapter the seeds share one set of dispatches; the CPU twins run each seed on its own cores.
    let agents = crate::agents::SeedAgents::new(device, k)?;
    let outcomes: Vec<(u64, Result<()>)> = std::thread::scope(|scope| {
        let handles: Vec<_> = seeds
            .iter()
            .zip(members)
            .enumerate()
            .map(|(index, (&seed, member))| {
                let stop = &stop;
                let hint = &hint;
                let agents = &agents;
                scope.spawn(move || {
                    let result = crate::agents::in_seed_pool(k, || {
                        let agent = |config: &RunConfig| agents.agent(config, index);
                        train_member(member?, seed, &agent, stop, stop_after, progress_every, hint)
                    });
                    agents.done(index);
                    result?
                })
            })
            .collect();
        seeds
            .iter()
            .copied()
            .zip(handles.into_iter().map(|h| h.join().unwrap_or_else(|_| Err(anyhow::anyhow!("its thread panicked")))))
            .collect()
    });
    let failed: Vec<String> =
        outcomes.iter().filter_map(|(seed, r)| r.as_ref().err().map(|e| format!("seed {seed}: {e:#}"))).collect();
    if failed.is_empty() {
        return Ok(());
    }
    bail!("{} of {} seeds failed (the others ran to their end):\n  {}", failed.len(), seeds.len(), failed.join("\n  "))
}

/// One seed of a group, trained until it finishes, fails or stops.
fn train_member(
    member: GroupMember,
    seed: u64,
    agent: &dyn Fn(&RunConfig) -> Result<Box<dyn crate::algo::trainer::Agent>>,
    stop: &AtomicBool,
    stop_after: Option<u64>,
    progress_every: f64,
    hint: &str,
) -> Result<()> {
    let _lock = member.lock;
    let label = format!("[seed {seed}] ");
    let agent = agent(&member.config)?;
    let mut trainer = start_trainer(&member.config, agent, &member.run, member.ckpt, &label)?;
    let mut last_line = std::time::Instant::now();
    let result = trainer.train(&member.run, stop, |p| {
        if stop_after.is_some_and(|at| p.step >= at) {
            stop.store(true, Ordering::SeqCst);
        }
        if last_line.elapsed().as_secs_f64() >= progress_every {
            last_line = std::time::Instant::now();
            let eval = p.last_eval.map(|(_, m, _)| format!(" | evaluation {m:.1}")).unwrap_or_default();
            crate::note!("{label}step {}/{}: {} | {:.0} steps/s{eval}", p.step, p.total, p.phase, p.steps_per_second);
        }
    });
    finish(result, &member.run, hint).map_err(|e| e.context(format!("seed {seed}")))
}

/// `VDFP_STOP_AFTER_STEP` (tests): the step at which a stop is raised, as Ctrl-C would.
fn stop_after_step() -> Result<Option<u64>> {
    std::env::var("VDFP_STOP_AFTER_STEP")
        .ok()
        .map(|text| text.parse().context("VDFP_STOP_AFTER_STEP must be a step number"))
        .transpose()
}

/// The trainer of `agent` in `run`, restored from `ckpt` if there is one,
/// with the start (or resume) recorded in the run's provenance; `label`
/// prefixes what it prints (a seed's, in a group of seeds).
fn start_trainer(
    config: &RunConfig,
    agent: Box<dyn crate::algo::trainer::Agent>,
    run: &RunDir,
    ckpt: Option<checkpoint::Checkpoint>,
    label: &str,
) -> Result<Trainer<'static>> {
    let mut trainer = Trainer::new(config, agent)?;
    let executor = trainer.agent.executor().describe();
    crate::note!("{label}executor: {executor}");
    let resumed = ckpt.is_some();
    if let Some(ckpt) = ckpt {
        let at = ckpt.state.step;
        trainer.restore(ckpt, &run.path.display().to_string())?;
        crate::note!("{label}resumed at step {at}");
    }
    let adapter = trainer.agent.executor().adapter();
    provenance::append(
        &run.path,
        RunEntry::now(if resumed { "resume" } else { "start" }, trainer.step(), executor, adapter),
    )?;
    Ok(trainer)
}

/// Signals this close after the first are the same request: GNU `timeout`
/// and other supervisors signal the process and then its group, so one
/// request arrives twice at once.
const REPEAT_WINDOW: std::time::Duration = std::time::Duration::from_secs(2);

/// First Ctrl-C, SIGTERM (Slurm's time limit) or SIGHUP: raise `stop`, so
/// that each run finishes its episode, checkpoints, flushes and exits. One
/// more within [`REPEAT_WINDOW`] is the same request. One after that: exit
/// now, naming the step each of `runs` resumes from (its last checkpoint
/// stays as it was) and how to resume (`hint`).
fn install_stop_handler(stop: &Arc<AtomicBool>, hint: String, runs: Vec<PathBuf>) {
    let flag = stop.clone();
    // A run that a sweep started is stopped by the sweep or by the OS when the
    // sweep dies, and the latter can deliver its signal more than once: there,
    // every signal after the first is ignored (the run is already stopping).
    let stop_once = std::env::var_os(crate::sweep::STOP_ONCE_VAR).is_some();
    let first = std::sync::Mutex::new(None::<std::time::Instant>);
    let _ = ctrlc::set_handler(move || {
        let mut first = first.lock().unwrap_or_else(|e| e.into_inner());
        let Some(at) = *first else {
            *first = Some(std::time::Instant::now());
            flag.store(true, Ordering::SeqCst);
            crate::note!("\nstop signal: finishing this episode, then checkpointing (send it again to quit now)");
            return;
        };
        if stop_once || at.elapsed() < REPEAT_WINDOW {
            return;
        }
        crate::note!("\nsecond stop signal: exiting now, without a new checkpoint");
        let mut resumable = false;
        for run in &runs {
            match checkpoint::resume_step(run) {
                Some(step) => {
                    resumable = true;
                    crate::note!("{}: its last checkpoint resumes from step {step}", run.display())
                }
                None => crate::note!(
                    "{}: no checkpoint written yet; it starts over (train --config {})",
                    run.display(),
                    crate::sweep::shell_quote(&run.join("config.toml").display().to_string())
                ),
            }
        }
        if resumable {
            crate::note!("resume with\n  {hint}");
        }
        std::process::exit(130);
    });
}

/// Opens a run folder to continue it: its config (only `total_steps` may
/// change through `sets`), its checkpoint, and the folder's lock.
pub(crate) fn open_for_resume(
    path: &Path,
    sets: &[String],
) -> Result<(RunDir, RunConfig, checkpoint::Checkpoint, FolderLock)> {
    let (run, mut config) = RunDir::open(path)?;
    // Before anything is read: a second process on the folder is refused here.
    let lock = FolderLock::acquire(&run.path, RUN_LOCK, "train --resume")?;
    for s in sets {
        let (key, value) = s.split_once('=').unwrap_or((s, ""));
        if key.trim() != "total_steps" {
            bail!("--resume continues a run as it was configured; only --set total_steps=N may change, not {key:?}");
        }
        config.total_steps = value
            .trim()
            .replace('_', "")
            .parse()
            .with_context(|| format!("--set {s}: total_steps must be a whole number"))?;
    }
    let ckpt = checkpoint::load(&run.path)?;
    if ckpt.state.algo != config.algo {
        bail!(
            "cannot resume {}: its checkpoint was written by algorithm {:?}, but its config.toml says {:?}",
            run.path.display(),
            ckpt.state.algo,
            config.algo
        );
    }
    check_same_model_config(&run, &config, &ckpt, "resume")?;
    Ok((run, config, ckpt, lock))
}

/// The time to go, from the rate of the agent's learning phase (`"train"`)
/// as this process runs it: random collection and pre-training run at other
/// speeds (collection many times faster), and a resumed run's steps before
/// its resume are not this process's.
struct Eta {
    /// (step, time) of the first learning step this process saw.
    start: Option<(u64, std::time::Instant)>,
    /// Learning steps to measure before estimating.
    min_steps: u64,
    rate: Option<f64>,
}

impl Eta {
    fn new(min_steps: u64) -> Self {
        Eta { start: None, min_steps, rate: None }
    }

    /// Seconds to go after this report; None until `min_steps` learning steps have run.
    fn observe(&mut self, p: &Progress) -> Option<f64> {
        if p.phase != "train" {
            return None;
        }
        let (first, since) = *self.start.get_or_insert((p.step, std::time::Instant::now()));
        let done = p.step.saturating_sub(first);
        if done < self.min_steps {
            return None;
        }
        let rate = done as f64 / since.elapsed().as_secs_f64().max(1e-9);
        self.rate = Some(rate);
        Some(p.total.saturating_sub(p.step) as f64 / rate)
    }

    /// Learning steps per second so far.
    fn rate(&self) -> Option<f64> {
        self.rate
    }
}

/// Seconds as `1h02m`, `3m05s` or `12s`.
fn duration_text(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    match s {
        0..60 => format!("{s}s"),
        60..3600 => format!("{}m{:02}s", s / 60, s % 60),
        _ => format!("{}h{:02}m", s / 3600, s / 60 % 60),
    }
}

/// Refuses a run whose config.toml no longer matches its checkpoint's, listing each changed key.
fn check_same_model_config(run: &RunDir, config: &RunConfig, ckpt: &checkpoint::Checkpoint, what: &str) -> Result<()> {
    // A key the checkpoint's binary did not have yet is taken at its default (what it trained with).
    if !crate::algo::trainer::config_matches_checkpoint(&ckpt.state.model_config, config) {
        let trained_with = crate::algo::trainer::checkpoint_model_config(&ckpt.state.model_config);
        let changed = crate::config::toml_differences(&trained_with, &model_config(config));
        bail!(
            "cannot {what} {}: its config.toml differs from the config its checkpoint was trained with (checkpoint -> config.toml):\n  {}\n(\"(not set)\": that side leaves the setting unset)",
            run.path.display(),
            changed.join("\n  ")
        );
    }
    Ok(())
}

/// The command line that continues `run`, quoted for a POSIX shell.
fn resume_command(path: &Path, device: DeviceChoice) -> String {
    train_command_line(&format!("--resume {}", crate::sweep::shell_quote(&path.display().to_string())), device)
}

/// `vdfp-gpu train ARGS` on `device`, as a shell line (this executable's name, the device unless auto).
fn train_command_line(args: &str, device: DeviceChoice) -> String {
    let exe = std::env::args_os().next().map(|a| a.to_string_lossy().into_owned()).unwrap_or_else(|| "vdfp-gpu".into());
    let device = if device == DeviceChoice::Auto { String::new() } else { format!(" --device {device}") };
    format!("{} train {args}{device}", crate::sweep::shell_quote(&exe))
}

fn finish(result: Result<TrainSummary, TrainError>, run: &RunDir, resume_hint: &str) -> Result<()> {
    let summary = match result {
        Ok(summary) => summary,
        Err(e) => {
            if checkpoint::find(&run.path).is_some() {
                crate::note!("the last checkpoint is kept; after fixing the cause, resume it with\n  {resume_hint}");
            }
            return Err(e.into());
        }
    };
    let eval = summary.last_eval.map(|(m, s)| format!(", last evaluation {m:.1} +- {s:.1}")).unwrap_or_default();
    let how = match (summary.interrupted, summary.reached_stop_return) {
        (true, _) => "stopped (checkpoint written)",
        (false, true) => "finished (an evaluation reached run.stop_at_return)",
        (false, false) => "finished",
    };
    crate::say!(
        "{how} at step {} after {} episodes, {:.0} steps/s{eval}; run folder {}",
        summary.steps,
        summary.episodes,
        summary.steps_per_second,
        run.path.display()
    );
    if summary.interrupted {
        crate::say!("resume with:\n  {resume_hint}");
    }
    Ok(())
}

/// A run's checkpoint loaded into a trainer, with its config and step.
fn load_run(path: &Path, device: DeviceChoice, what: &str) -> Result<(Trainer<'static>, RunConfig, u64)> {
    let (run, config) = RunDir::open(path)?;
    // A committed run keeps only its policy: enough to evaluate, act and export.
    if checkpoint::has_only_policy(&run.path) {
        let policy = checkpoint::load_policy(&run.path)?;
        let mut trainer = Trainer::new(&config, agent(&config, device)?)?;
        trainer.load_policy(&policy, &run.path.display().to_string())?;
        return Ok((trainer, config, policy.step));
    }
    let ckpt = checkpoint::load(&run.path)?;
    check_same_model_config(&run, &config, &ckpt, what)?;
    let step = ckpt.state.step;
    let mut trainer = Trainer::new(&config, agent(&config, device)?)?;
    trainer.restore(ckpt, &run.path.display().to_string())?;
    Ok((trainer, config, step))
}

/// `vdfp-gpu eval`: the deterministic policy's mean return, and a video of it when asked.
pub fn eval(
    path: &Path,
    episodes: u32,
    device: DeviceChoice,
    video: Option<(&Path, crate::video::VideoOptions)>,
) -> Result<()> {
    let (mut trainer, config, step) = load_run(path, device, "evaluate")?;
    let (mean, std) = match video {
        None => trainer.evaluate(episodes)?,
        Some((file, options)) => {
            let (kind, params) = config.task()?;
            let most = episodes as u64 * params.max_episode_steps as u64;
            let mut recorder = crate::video::Recorder::new(kind, params, file, options)?;
            crate::note!("rendering {episodes} episodes to {} (at most {most} frames)", file.display());
            // Rendering takes a while (tens of seconds for 1000 frames): a line every few seconds says how far it is.
            let (mut frames, mut last_line) = (0u64, std::time::Instant::now());
            let result = trainer.evaluate_watched(episodes, &mut |task| {
                frames += 1;
                if last_line.elapsed().as_secs_f64() >= 5.0 {
                    last_line = std::time::Instant::now();
                    crate::note!("rendering: {frames} of at most {most} frames");
                }
                recorder.frame(task).map_err(|e| crate::algo::trainer::TrainError::Watch(format!("{e:#}")))
            })?;
            let frames = recorder.finish()?;
            crate::say!("wrote {} ({frames} frames, {episodes} episodes)", file.display());
            result
        }
    };
    crate::say!(
        "{}: checkpoint at step {step}, {episodes} episodes: mean return {mean:.2}, std {std:.2}",
        config.env.task
    );
    Ok(())
}

/// The longest observation line `act` reads (a few hundred numbers take a few KiB).
const MAX_ACT_LINE: u64 = 1 << 20;

/// `vdfp-gpu act`: one action per observation line (a JSON array), as `{"action": [...]}` lines.
pub fn act(path: &Path, input: &Path, device: DeviceChoice) -> Result<()> {
    use std::io::{BufRead, Write};
    let (mut trainer, config, _) = load_run(path, device, "act with")?;
    let (kind, params) = config.task()?;
    let width = crate::env::Task::new(kind, params.clone(), 0)?.obs_dim();
    let time = if params.time_feature { " (the observation, then the time feature t/1000)" } else { "" };
    let reader: Box<dyn std::io::BufRead> = if input == Path::new("-") {
        Box::new(std::io::BufReader::new(std::io::stdin()))
    } else {
        let file = std::fs::File::open(input).with_context(|| format!("opening {}", input.display()))?;
        Box::new(std::io::BufReader::new(file))
    };
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    let mut reader = reader;
    let mut line = String::new();
    for n in 0.. {
        line.clear();
        // One line at most MAX_ACT_LINE bytes: a stream with no newline (/dev/zero) is refused, not buffered.
        let read = std::io::Read::take(&mut reader, MAX_ACT_LINE + 1)
            .read_line(&mut line)
            .with_context(|| format!("reading {}", input.display()))?;
        if read == 0 {
            break;
        }
        if read as u64 > MAX_ACT_LINE {
            bail!("{} line {}: longer than {MAX_ACT_LINE} bytes; one observation per line", input.display(), n + 1);
        }
        if line.trim().is_empty() {
            continue;
        }
        let obs: Vec<f64> = serde_json::from_str(&line)
            .with_context(|| format!("{} line {}: expected a JSON array of numbers", input.display(), n + 1))?;
        if obs.len() != width {
            bail!("{} line {}: {} values, but this policy takes {width}{time}", input.display(), n + 1, obs.len());
        }
        if let Some(v) = obs.iter().find(|v| !v.is_finite()) {
            bail!("{} line {}: {v} is not a finite number", input.display(), n + 1);
        }
        if let Some(v) = obs.iter().find(|v| v.abs() > f32::MAX as f64) {
            bail!("{} line {}: {v} is beyond the range of f32, which the policy computes in", input.display(), n + 1);
        }
        let obs32: Vec<f32> = obs.iter().map(|&v| v as f32).collect();
        let action = trainer.deterministic_action(&obs32)?;
        writeln!(out, "{}", serde_json::json!({ "action": action }))?;
    }
    out.flush()?;
    Ok(())
}
