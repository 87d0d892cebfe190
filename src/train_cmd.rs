//! `vdfp-gpu train` and `vdfp-gpu eval`: config in, executor chosen, run
//! folder made (or reopened), the trainer driven with a progress bar and
//! Ctrl-C handling.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result, bail};

use crate::algo::trainer::{Agent, Progress, TrainError, TrainSummary, Trainer, model_config};
use crate::algo::vdfp::VdfpAgent;
use crate::config::RunConfig;
use crate::gpu::{self, DeviceChoice, GpuContext, Resolved};
use crate::nn::cpu_executor::CpuExecutor;
use crate::nn::executor::Executor;
use crate::nn::gpu_executor::GpuExecutor;
use crate::nn::graph::Graph;
use crate::run::lock::{FolderLock, RUN_LOCK};
use crate::run::provenance::{self, RunEntry};
use crate::run::{RunDir, checkpoint};

/// The executor `device` resolves to, laid out for `graph`.
pub fn executor(device: DeviceChoice, graph: &Graph) -> crate::Result<Box<dyn Executor>> {
    executor_on(device, &gpu::resolve(device, &gpu::list_adapters())?, graph)
}

/// The executor for `device`, already resolved to `resolved`.
fn executor_on(device: DeviceChoice, resolved: &Resolved, graph: &Graph) -> crate::Result<Box<dyn Executor>> {
    Ok(match resolved {
        Resolved::NativeCpu => Box::new(CpuExecutor::new(graph)),
        Resolved::Adapter(..) => Box::new(GpuExecutor::new(GpuContext::new(device)?, graph)?),
    })
}

/// The agent the config names, on `device`.
pub fn agent(config: &RunConfig, device: DeviceChoice) -> Result<Box<dyn Agent>> {
    let make = move |g: &Graph| {
        // One adapter enumeration serves the memory check and the executor.
        let resolved = gpu::resolve(device, &gpu::list_adapters())?;
        check_fits_memory(config, g, &resolved)?;
        executor_on(device, &resolved, g)
    };
    Ok(match config.algo.as_str() {
        "vdfp" => Box::new(VdfpAgent::new(config, &make)?),
        "ddpg" => Box::new(crate::algo::ddpg::DdpgAgent::new(config, &make)?),
        "ddsr" => Box::new(crate::algo::ddsr::DdsrAgent::new(config, &make)?),
        "td3" => Box::new(crate::algo::td3::Td3Agent::new(config, &make)?),
        "sac" => Box::new(crate::algo::sac::SacAgent::new(config, &make)?),
        "ppo" | "a2c" => Box::new(crate::algo::ppo::PolicyGradientAgent::new(config, &make)?),
        other => bail!("unknown algo {other:?}; known algorithms: {}", crate::config::ALGORITHMS.join(", ")),
    })
}

/// Refuses a model whose tensors need more than the memory they would live
/// in (the host's available memory for the CPU twins, the adapter's largest
/// buffer for wgpu), before anything is allocated, naming the bytes, the
/// largest tensors and the config's size keys.
fn check_fits_memory(config: &RunConfig, graph: &Graph, resolved: &Resolved) -> crate::Result<()> {
    let needed = (graph.f32_len() as u64 + graph.u32_len() as u64) * 4;
    let (limit, what) = match resolved {
        Resolved::NativeCpu => match available_memory() {
            Some(bytes) => (bytes, "the memory available on this machine"),
            None => return Ok(()),
        },
        Resolved::Adapter(_, a) => (a.max_buffer_size, "the adapter's largest buffer"),
    };
    if needed <= limit {
        return Ok(());
    }
    let mut largest: Vec<&(String, crate::nn::graph::T)> = graph.named().iter().collect();
    largest.sort_by_key(|(_, t)| std::cmp::Reverse(t.len));
    let largest: Vec<String> =
        largest.iter().take(3).map(|(name, t)| format!("{name} {}", bytes_text(t.len as u64 * 4))).collect();
    Err(crate::Error::TooLarge(format!(
        "the {} model's tensors need {}, more than {what} ({}); the largest are {}. Its sizes come from {}",
        config.algo,
        bytes_text(needed),
        bytes_text(limit),
        largest.join(", "),
        size_keys(config).join(", ")
    )))
}

/// The config's keys (with their values) that set tensor sizes: the
/// algorithm's whole-number settings (batch, replay, window and layer sizes).
fn size_keys(config: &RunConfig) -> Vec<String> {
    let Ok(toml::Value::Table(root)) = toml::from_str::<toml::Value>(&config.to_toml()) else { return Vec::new() };
    let Some(toml::Value::Table(section)) = root.get(&config.algo) else { return Vec::new() };
    let is_size = |v: &toml::Value| match v {
        toml::Value::Integer(n) => *n > 1,
        toml::Value::Array(items) => !items.is_empty() && items.iter().all(|i| i.is_integer()),
        _ => false,
    };
    let mut keys: Vec<(i64, String)> = section
        .iter()
        .filter(|(key, v)| {
            is_size(v)
                && !key.starts_with("min_")
                && !key.ends_with("_steps")
                && !key.ends_with("_every")
                && !key.ends_with("_until")
        })
        .map(|(key, v)| {
            let weight = match v {
                toml::Value::Integer(n) => *n,
                toml::Value::Array(items) => items.iter().filter_map(toml::Value::as_integer).sum(),
                _ => 0,
            };
            (weight, format!("{}.{key} = {v}", config.algo))
        })
        .collect();
    keys.sort_by_key(|(w, _)| std::cmp::Reverse(*w));
    keys.into_iter().map(|(_, k)| k).collect()
}

/// `MemAvailable` from `/proc/meminfo`, in bytes (None where there is no such file).
fn available_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

fn bytes_text(bytes: u64) -> String {
    let gib = bytes as f64 / (1u64 << 30) as f64;
    if gib >= 1.0 { format!("{gib:.1} GiB") } else { format!("{:.1} MiB", bytes as f64 / (1u64 << 20) as f64) }
}

fn load_config(file: Option<&Path>, sets: &[String]) -> Result<RunConfig> {
    let text = match file {
        Some(path) => Some((
            path.display().to_string(),
            std::fs::read_to_string(path).with_context(|| format!("reading config {}", path.display()))?,
        )),
        None => None,
    };
    Ok(RunConfig::load(text.as_ref().map(|(n, t)| (n.as_str(), t.as_str())), sets)?)
}

pub fn train(
    device: DeviceChoice,
    config_file: Option<&Path>,
    sets: &[String],
    resume: Option<&Path>,
    print_config: bool,
    progress: bool,
    progress_every: f64,
) -> Result<()> {
    let mut lock = None;
    let (run, config, ckpt) = match resume {
        Some(path) => {
            let (run, mut config) = RunDir::open(path)?;
            // Before anything is read: a second process on the folder is refused here.
            lock = Some(FolderLock::acquire(&run.path, RUN_LOCK, "train --resume")?);
            for s in sets {
                let (key, value) = s.split_once('=').unwrap_or((s, ""));
                if key.trim() != "total_steps" {
                    bail!(
                        "--resume continues a run as it was configured; only --set total_steps=N may change, not {key:?}"
                    );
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
            (Some(run), config, Some(ckpt))
        }
        None => (None, load_config(config_file, sets)?, None),
    };
    if print_config {
        print!("{}", config.to_toml());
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
    eprintln!("run folder: {}", run.path.display());
    let mut trainer = Trainer::new(&config, agent)?;
    let executor = trainer.agent.executor().describe();
    eprintln!("executor: {executor}");
    let resumed = ckpt.is_some();
    if let Some(ckpt) = ckpt {
        let at = ckpt.state.step;
        trainer.restore(ckpt, &run.path.display().to_string())?;
        eprintln!("resumed at step {at}");
    }
    let adapter = trainer.agent.executor().adapter();
    provenance::append(
        &run.path,
        RunEntry::now(if resumed { "resume" } else { "start" }, trainer.step(), executor, adapter),
    )?;
    let resume_hint = resume_command(&run, device);
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    // First Ctrl-C, SIGTERM (Slurm's time limit) or SIGHUP: finish the
    // episode, checkpoint, flush, exit. A second one: exit now (the last checkpoint stays).
    let hint = resume_hint.clone();
    // A run that a sweep started is stopped by the sweep or by the OS when the
    // sweep dies, and the latter can deliver its signal more than once: there,
    // every signal after the first is ignored (the run is already stopping).
    let stop_once = std::env::var_os(crate::sweep::STOP_ONCE_VAR).is_some();
    let _ = ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::SeqCst) {
            if stop_once {
                return;
            }
            eprintln!(
                "\nsecond stop signal: exiting without a new checkpoint; resume from the last one with\n  {hint}"
            );
            std::process::exit(130);
        }
        eprintln!("\nstop signal: finishing this episode, then checkpointing (send it again to quit now)");
    });
    if let Ok(text) = std::env::var("VDFP_PAUSE_AT_STEP") {
        // For tests of signals and locks: hold still at a given step (after
        // printing "paused") until a stop signal arrives.
        let at: u64 = text.parse().context("VDFP_PAUSE_AT_STEP must be a step number")?;
        let flag = stop.clone();
        let mut paused = false;
        let pause = move |p: &Progress| {
            if p.step >= at && !paused {
                paused = true;
                eprintln!("paused at step {}", p.step);
                while !flag.load(Ordering::SeqCst) {
                    std::thread::sleep(std::time::Duration::from_millis(10));
                }
            }
        };
        return finish(trainer.train(&run, &stop, pause), &run, &resume_hint);
    }
    if let Ok(path) = std::env::var("VDFP_STOP_AFTER_STEP") {
        // For tests: raise the stop flag at a given step, as Ctrl-C would.
        let at: u64 = path.parse().context("VDFP_STOP_AFTER_STEP must be a step number")?;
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
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} steps  {msg}  ETA {eta}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_position(trainer.step());
    eprintln!(
        "training {} with {} from step {} to {} ({} steps to go)",
        config.env.task,
        config.algo,
        trainer.step(),
        config.total_steps,
        config.total_steps.saturating_sub(trainer.step())
    );
    let to_go = config.total_steps.saturating_sub(trainer.step());
    // A resumed run estimates from its own last logged rate; a new one once it has run a little.
    let past_rate = last_logged_rate(&run.metrics_path());
    match past_rate {
        Some(rate) if to_go > 0 => {
            eprintln!(
                "estimated time: {} (at the {rate:.0} steps/s this run last logged)",
                duration_text(to_go as f64 / rate)
            )
        }
        _ if to_go > 0 => eprintln!("estimated time: printed after the first 1% of the steps"),
        _ => {}
    }
    let (first_step, estimate_after) = (trainer.step(), (to_go / 100).max(100));
    let mut estimated = past_rate.is_some();
    let mut last_line = std::time::Instant::now();
    let mut last_eval_shown = None;
    let result = trainer.train(&run, &stop, |p| {
        if !estimated && p.step - first_step >= estimate_after && p.step < p.total {
            estimated = true;
            let left = (p.total - p.step) as f64 / p.steps_per_second.max(1e-9);
            eprintln!("estimated time to go: {} (at {:.0} steps/s so far)", duration_text(left), p.steps_per_second);
        }
        let fmt = |v: Option<f64>| v.map(|x| format!("{x:.1}")).unwrap_or_else(|| "-".into());
        let msg = format!(
            "{} | {:.0} steps/s | return latest {} mean(100) {}",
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
            eprintln!("step {at}/{}: evaluation {mean:.1} +- {std:.1}", p.total);
        }
        if last_line.elapsed().as_secs_f64() >= progress_every {
            last_line = std::time::Instant::now();
            let left = p.total.saturating_sub(p.step) as f64 / p.steps_per_second.max(1e-9);
            eprintln!("step {}/{}: {msg} | ETA {}", p.step, p.total, duration_text(left));
        }
    });
    bar.finish_and_clear();
    finish(result, &run, &resume_hint)
}

/// The `charts/SPS` of a run's last `metrics.csv` row, if there is one.
fn last_logged_rate(metrics: &Path) -> Option<f64> {
    let text = std::fs::read_to_string(metrics).ok()?;
    let mut lines = text.lines();
    let col = lines.next()?.split(',').position(|h| h == "charts/SPS")?;
    let rate: f64 = lines.last()?.split(',').nth(col)?.parse().ok()?;
    (rate.is_finite() && rate > 0.0).then_some(rate)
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
    let current = model_config(config);
    if ckpt.state.model_config != current {
        let changed = crate::config::toml_differences(&ckpt.state.model_config, &current);
        bail!(
            "cannot {what} {}: its config.toml differs from the config its checkpoint was trained with (checkpoint -> config.toml):\n  {}\n(a setting \"(not set)\" in the checkpoint did not exist in the vdfp-gpu that wrote it)",
            run.path.display(),
            changed.join("\n  ")
        );
    }
    Ok(())
}

/// The command line that continues `run`, quoted for a POSIX shell.
fn resume_command(run: &RunDir, device: DeviceChoice) -> String {
    let exe = std::env::args().next().unwrap_or_else(|| "vdfp-gpu".into());
    let device = if device == DeviceChoice::Auto { String::new() } else { format!(" --device {device}") };
    format!(
        "{} train --resume {}{device}",
        crate::sweep::shell_quote(&exe),
        crate::sweep::shell_quote(&run.path.display().to_string())
    )
}

fn finish(result: Result<TrainSummary, TrainError>, run: &RunDir, resume_hint: &str) -> Result<()> {
    let summary = match result {
        Ok(summary) => summary,
        Err(e) => {
            if checkpoint::find(&run.path).is_some() {
                eprintln!("the last checkpoint is kept; after fixing the cause, resume it with\n  {resume_hint}");
            }
            return Err(e.into());
        }
    };
    let eval = summary.last_eval.map(|(m, s)| format!(", last evaluation {m:.1} +- {s:.1}")).unwrap_or_default();
    let how = if summary.interrupted { "stopped (checkpoint written)" } else { "finished" };
    println!(
        "{how} at step {} after {} episodes, {:.0} steps/s{eval}; run folder {}",
        summary.steps,
        summary.episodes,
        summary.steps_per_second,
        run.path.display()
    );
    if summary.interrupted {
        println!("resume with:\n  {resume_hint}");
    }
    Ok(())
}

/// A run's checkpoint loaded into a trainer, with its config and step.
fn load_run(path: &Path, device: DeviceChoice, what: &str) -> Result<(Trainer<'static>, RunConfig, u64)> {
    let (run, config) = RunDir::open(path)?;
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
            let mut recorder = crate::video::Recorder::new(kind, params, file, options)?;
            let result = trainer.evaluate_watched(episodes, &mut |task| {
                recorder.frame(task).map_err(|e| crate::algo::trainer::TrainError::Watch(format!("{e:#}")))
            })?;
            let frames = recorder.finish()?;
            println!("wrote {} ({frames} frames, {episodes} episodes)", file.display());
            result
        }
    };
    println!(
        "{}: checkpoint at step {step}, {episodes} episodes: mean return {mean:.2}, std {std:.2}",
        config.env.task
    );
    Ok(())
}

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
    for (n, line) in reader.lines().enumerate() {
        let line = line.with_context(|| format!("reading {}", input.display()))?;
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
        let obs32: Vec<f32> = obs.iter().map(|&v| v as f32).collect();
        let action = trainer.deterministic_action(&obs32)?;
        writeln!(out, "{}", serde_json::json!({ "action": action }))?;
    }
    out.flush()?;
    Ok(())
}

pub fn bench_train(
    device: &str,
    config_file: Option<&Path>,
    sets: &[String],
    seconds: f64,
    profile: bool,
) -> Result<()> {
    let config = load_config(config_file, sets)?;
    if config.algo != "vdfp" {
        return bench_agent(device, &config, seconds, profile);
    }
    let mut profiles = Vec::new();
    println!(
        "VDFP post-pre-train loop, {} (L = {}, batch {}), {seconds} s per component\n",
        config.env.task, config.vdfp.window, config.vdfp.batch_size
    );
    println!(
        "| executor | act | batch gather+upload | VAE update | actor update | return update | one step as trained (batch, VAE + actor, return update every {}) | env step | loop steps/s |",
        config.vdfp.return_every
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let mut loop_per_episode = None;
    for choice in crate::cli::bench_devices(device)? {
        let mut vdfp = VdfpAgent::new(&config, &move |g: &Graph| executor(choice, g))?;
        let name = vdfp.executor().describe();
        let profiling = profile && vdfp.executor().start_profile();
        let t = vdfp.bench_components(seconds)?;
        if profiling {
            profiles.extend(vdfp.executor().profile().map(|p| (name.clone(), p.clone())));
        }
        let ms = |s: f64| format!("{:.3} ms", s * 1e3);
        println!(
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
    println!(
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
        println!("\nOp profile, {name} (all components of the run above):\n");
        println!("| program | op | calls | ms per call | share of the program |");
        println!("|---|---|---:|---:|---:|");
        let rows = profile.rows();
        let mut program_totals = std::collections::HashMap::new();
        for (program, _, seconds, _) in &rows {
            *program_totals.entry(*program).or_insert(0.0) += seconds;
        }
        for (program, op, seconds, calls) in rows.iter().filter(|r| r.2 / program_totals[r.0] >= 0.01) {
            println!(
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
fn bench_agent(device: &str, config: &RunConfig, seconds: f64, profile: bool) -> Result<()> {
    let mut profiles = Vec::new();
    use rand::{Rng, SeedableRng};
    let (kind, params) = config.task()?;
    let mut task = crate::env::Task::new(kind, params, 0)?;
    let (obs, act) = (task.obs_dim(), task.action_dim());
    let on_policy = matches!(config.algo.as_str(), "ppo" | "a2c");
    println!("{} training loop after its random phase, {}, {seconds} s per component\n", config.algo, config.env.task);
    println!(
        "| executor | act | learning per env step ({}) | env step | loop steps/s |",
        if on_policy { "rollout updates, after the step" } else { "updates, overlapping the step" }
    );
    println!("|---|---|---|---|---|");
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
    for choice in crate::cli::bench_devices(device)? {
        let mut agent = agent(config, choice)?;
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
        println!("| {name} | {} | {} | {} | {:.0} |", ms(t_act), ms(t_learn), ms(t_env), 1.0 / step);
        if profiling {
            profiles.extend(agent.executor().profile().map(|p| (name.clone(), p.clone())));
        }
    }
    print_profiles(&profiles);
    Ok(())
}
