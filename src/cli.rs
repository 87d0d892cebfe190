//! Command line: parsed and validated here (clap derive), then handed to the
//! library. Every command that computes takes `--device`.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use crate::bench;
use crate::env::{self, TaskKind};
use crate::gpu::{self, DeviceChoice, Gpu, GpuContext, Resolved};
use crate::kernels::conv::ConvForwardKernel;

#[derive(Debug, Parser)]
#[command(
    name = "vdfp-gpu",
    // The commit too: a binary copied elsewhere (a GPU pack, a sweep's copy) says what it was built from.
    version = concat!(env!("CARGO_PKG_VERSION"), " (commit ", env!("VDFP_GIT_COMMIT"), ")"),
    about = "VDFP and its baselines on hand-written WGSL kernels, MuJoCo on the host"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// List the adapters wgpu sees and say which one `--device auto` picks.
    Info,
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// MuJoCo tasks: replay a start state and actions, or time a random rollout.
    Env {
        #[command(subcommand)]
        what: EnvCommand,
    },
    /// Train an agent (VDFP on HalfCheetah-v5 with the paper's settings by default).
    Train {
        #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
        device: DeviceChoice,
        /// A TOML config merged over the embedded default (see configs/).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Override one key, e.g. `--set vdfp.lr_actor=1e-4` (repeatable; applied after --config).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Continue the run in this folder from its checkpoint (only `--set total_steps=N` may change).
        #[arg(long, conflicts_with = "config")]
        resume: Option<PathBuf>,
        /// The algorithm (same as `--set algo=NAME`): vdfp, ddpg, ddsr, ppo, a2c, td3 or sac.
        #[arg(long)]
        algo: Option<String>,
        /// Print the resolved config and exit.
        #[arg(long)]
        print_config: bool,
        /// With --print-config: each key's meaning, valid range and units above it, and the unset keys.
        #[arg(long, requires = "print_config")]
        explain: bool,
        /// No progress bar: plain progress lines instead (as whenever standard error is not a terminal).
        #[arg(long)]
        no_progress: bool,
        /// Seconds between plain progress lines (without a terminal or with --no-progress).
        #[arg(long, default_value_t = 30.0, value_parser = positive_seconds, allow_hyphen_values = true)]
        progress_every: f64,
        /// Train these seeds of the config at once in this process, e.g. `1,2,3` or `1-8`: a group
        /// folder holds one run folder per seed; `--resume` on it resumes them all.
        #[arg(long, conflicts_with = "resume")]
        seeds: Option<String>,
        /// Train these runs at once in this process, as `--seeds` does (repeatable): each a config
        /// file to start (its folder made in its `run.dir`) or a run folder to resume; they must
        /// differ only in seed. What `sweep` runs for a group of seeds.
        #[arg(long, value_name = "CONFIG|RUN", conflicts_with_all = ["resume", "seeds", "config"])]
        together: Vec<PathBuf>,
    },
    /// Run a suite of the paper's experiments (main, ablation, delay1, delay2, smoke) or a grid file of your own, here or on Slurm.
    Sweep {
        /// The suite, or a grid file (GRID.toml: `base`, `seeds`, `[set]`, `[grid]`; see docs/sweeps.md).
        #[arg(value_name = "SUITE|GRID.toml")]
        suite: String,
        /// One seed and short schedules: minutes on a laptop.
        #[arg(long)]
        quick: bool,
        /// The sweep folder (one folder per run inside; run the command again to resume).
        #[arg(long)]
        out: PathBuf,
        /// Runs at once on this machine.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=256))]
        jobs: u64,
        /// Each run's `--device`.
        #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
        device: DeviceChoice,
        /// Train runs that differ only in seed in one process (`train --together`), as on a GPU
        /// by default, where they share one set of dispatches; elsewhere only with this flag.
        #[arg(long, conflicts_with = "slurm")]
        group_seeds: bool,
        /// Submit the unfinished runs to Slurm as one job array instead.
        #[arg(long)]
        slurm: bool,
        #[arg(long, requires = "slurm")]
        partition: Option<String>,
        /// Slurm time limit per task, e.g. 12:00:00.
        #[arg(long, requires = "slurm")]
        time: Option<String>,
        #[arg(long, requires = "slurm")]
        gpus_per_task: Option<u32>,
        /// An extra `sbatch` option, passed through (repeatable), e.g. `--sbatch-arg=--qos=long`.
        #[arg(long = "sbatch-arg", requires = "slurm", allow_hyphen_values = true)]
        sbatch_args: Vec<String>,
        /// Wait until the job array has finished.
        #[arg(long, requires = "slurm")]
        wait: bool,
        /// Run only this run of the suite, in the foreground (what each Slurm array task does).
        #[arg(long, conflicts_with = "slurm")]
        index: Option<usize>,
        /// List the suite's runs and where each stands, then exit.
        #[arg(long)]
        list: bool,
    },
    /// Learning curves (PNG, SVG) and result tables with confidence intervals (Markdown, CSV) of runs.
    Report {
        /// A sweep folder (a suite's or a grid's), or any folder holding run folders.
        dir: PathBuf,
        /// Resolution of the PNGs (the SVGs are drawn at 100).
        #[arg(long, default_value_t = 150, value_parser = clap::value_parser!(u32).range(25..=1200))]
        dpi: u32,
        /// How runs outside a suite form series: by the config keys that differ, or by the folder they sit in.
        #[arg(long, value_enum, default_value_t = crate::report::GroupBy::Config)]
        group_by: crate::report::GroupBy,
        /// Put the authors' published numbers beside runs outside a sweep folder: each run is
        /// matched to the run of this suite with the same config, the seed aside.
        #[arg(long, value_name = "SUITE", value_parser = clap::builder::PossibleValuesParser::new(crate::report::PUBLISHED_SUITES))]
        published: Option<String>,
    },
    /// Evaluate a run's checkpoint with the deterministic policy (and record a video of it).
    Eval {
        /// The run folder.
        run: PathBuf,
        #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u32).range(1..))]
        episodes: u32,
        #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
        device: DeviceChoice,
        /// Render the episodes into this file: H.264 `.mp4`, or `.gif`.
        #[arg(long)]
        video: Option<PathBuf>,
        /// Video frame width in pixels.
        #[arg(long, default_value_t = 480, requires = "video")]
        width: u32,
        /// Video frame height in pixels.
        #[arg(long, default_value_t = 480, requires = "video")]
        height: u32,
        /// Frames per second (default: the task's control frequency, one frame per env step).
        #[arg(long, requires = "video")]
        fps: Option<f64>,
    },
    /// Export a run's deterministic actor: as an ONNX model (observation -> action in the control
    /// range), or as its policy file (the actor's parameters alone, which eval, act and export read
    /// from a run folder without a checkpoint).
    Export {
        /// The run folder.
        run: PathBuf,
        /// The ONNX file to write.
        #[arg(long, required_unless_present = "policy")]
        onnx: Option<PathBuf>,
        /// The policy file to write (`policy.safetensors` in a run folder is read in place of a checkpoint).
        #[arg(long)]
        policy: Option<PathBuf>,
    },
    /// Act with a run's deterministic policy: JSON-lines observations in, `{"action": [...]}` lines out.
    Act {
        /// The run folder.
        run: PathBuf,
        /// Observations, one JSON array per line (`-`: standard input).
        #[arg(long)]
        input: PathBuf,
        #[arg(long, value_enum, default_value_t = DeviceChoice::Cpu)]
        device: DeviceChoice,
    },
}

#[derive(Debug, Subcommand)]
pub enum EnvCommand {
    /// Replay `{"qpos", "qvel", "actions"}` from a JSON file; print one JSON line per step.
    Replay {
        /// Task name, e.g. HalfCheetah-v5.
        #[arg(long)]
        task: String,
        /// The JSON file (`-` reads standard input).
        #[arg(long)]
        input: PathBuf,
    },
    /// Run a uniformly random policy; print steps per second and the mean episode return.
    Rollout {
        #[arg(long)]
        task: String,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 10_000, value_parser = clap::value_parser!(u64).range(1..))]
        steps: u64,
    },
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Kernel microbenchmarks on a wgpu device and on the CPU twins, side by side.
    Kernels {
        /// Executors to time: `all` (every adapter found, plus the CPU twins) or one device.
        #[arg(long, default_value = "all")]
        device: String,
        /// Only the paper's shapes (skip the large ones).
        #[arg(long)]
        quick: bool,
        /// Time budget per case and executor, in milliseconds.
        #[arg(long, default_value_t = 400, value_parser = clap::value_parser!(u64).range(1..=60_000))]
        budget_ms: u64,
        /// Only the cases whose kernel name or shape contains this text (e.g. `dense_forward`, `1024`).
        #[arg(long)]
        filter: Option<String>,
    },
    /// Env steps per second of the training loop on each executor, with a per-component breakdown.
    Train {
        /// Executors to time: `all` or one device.
        #[arg(long, default_value = "all")]
        device: String,
        /// The algorithm (same as `--set algo=NAME`).
        #[arg(long)]
        algo: Option<String>,
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Seconds per component and executor (a positive number).
        #[arg(long, default_value_t = 2.0, value_parser = positive_seconds, allow_hyphen_values = true)]
        seconds: f64,
        /// Seconds of the real `train` loop per executor (a positive number).
        #[arg(long, default_value_t = 20.0, value_parser = positive_seconds, allow_hyphen_values = true)]
        loop_seconds: f64,
        /// Also time every op of the CPU twins and print where the time goes.
        #[arg(long)]
        profile: bool,
        /// Print only the real loop's figures, one JSON object per executor and line.
        #[arg(long)]
        json: bool,
        /// Seeds whose real loops run at once in this process, as `train --seeds` runs them
        /// (seeds 1 to K): the figures are their aggregate env steps/s and mean work per step.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
        seeds: u32,
        /// Whether wgpu executors fuse runs of ops into one dispatch: `on`, `off`, or
        /// each executor's default (`auto`: on for hardware GPUs, off for CPU adapters).
        #[arg(long, default_value = "auto", value_parser = ["auto", "on", "off"])]
        fusion: String,
        /// Whether wgpu executors record each program's next command buffer on a helper
        /// thread while the GPU runs: `on`, `off`, or each executor's default (`auto`).
        #[arg(long, default_value = "auto", value_parser = ["auto", "on", "off"])]
        record_ahead: String,
        /// Whether wgpu executors record each dependency level of a program as a command
        /// buffer of its own (a barrier only between levels), or the whole program as one:
        /// `on`, `off`, or each executor's default (`auto`: on for hardware GPUs, off for
        /// CPU adapters).
        #[arg(long, default_value = "auto", value_parser = ["auto", "on", "off"])]
        level_passes: String,
        /// The conv forward kernel of wgpu executors: `per-window` (few long invocations),
        /// `parallel` (a workgroup per window), or each adapter's default (`auto`:
        /// per-window on CPU adapters, parallel on hardware GPUs).
        #[arg(long, default_value = "auto", value_parser = ["auto", "per-window", "parallel"])]
        conv_forward: String,
    },
}

/// `on` and `off` as a choice, `auto` as none.
fn on_off(choice: &str) -> Option<bool> {
    match choice {
        "on" => Some(true),
        "off" => Some(false),
        _ => None,
    }
}

/// A duration in seconds: finite and above zero.
fn positive_seconds(text: &str) -> std::result::Result<f64, String> {
    let value: f64 = text.trim().parse().map_err(|_| format!("{text:?} is not a number of seconds"))?;
    if !(value.is_finite() && value > 0.0) {
        return Err(format!("{text} is not a positive, finite number of seconds"));
    }
    Ok(value)
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    // VDFP_CPU_LEVEL is checked before any command computes (a level this CPU lacks is an error).
    crate::kernels::simd::configure_from_env().map_err(anyhow::Error::msg)?;
    match cli.command {
        Command::Info => info(),
        Command::Bench { what: BenchCommand::Kernels { device, quick, budget_ms, filter } } => {
            bench_kernels(&device, quick, filter.as_deref(), Duration::from_millis(budget_ms))
        }
        Command::Bench {
            what:
                BenchCommand::Train {
                    device,
                    algo,
                    config,
                    mut sets,
                    seconds,
                    loop_seconds,
                    profile,
                    json,
                    seeds,
                    fusion,
                    record_ahead,
                    level_passes,
                    conv_forward,
                },
        } => {
            if let Some(algo) = algo {
                sets.insert(0, format!("algo=\"{algo}\""));
            }
            crate::bench::train::bench_train(&crate::bench::train::BenchTrainOptions {
                device: &device,
                config_file: config.as_deref(),
                sets: &sets,
                seconds,
                loop_seconds,
                profile,
                json,
                seeds,
                gpu: crate::bench::train::GpuOptions {
                    fusion: on_off(&fusion),
                    record_ahead: on_off(&record_ahead),
                    level_passes: on_off(&level_passes),
                    conv_forward: ConvForwardKernel::from_name(&conv_forward),
                },
            })
        }
        Command::Env { what: EnvCommand::Replay { task, input } } => env_replay(&task, &input),
        Command::Env { what: EnvCommand::Rollout { task, seed, steps } } => env_rollout(&task, seed, steps),
        Command::Train {
            device,
            config,
            mut sets,
            resume,
            algo,
            print_config,
            explain,
            no_progress,
            progress_every,
            seeds,
            together,
        } => {
            if let Some(algo) = algo {
                sets.insert(0, format!("algo=\"{algo}\""));
            }
            let seeds = seeds.as_deref().map(crate::run::seeds::parse_seeds).transpose().map_err(anyhow::Error::msg)?;
            crate::train_cmd::train(&crate::train_cmd::TrainOptions {
                device,
                config_file: config.as_deref(),
                sets: &sets,
                resume: resume.as_deref(),
                print_config,
                explain,
                progress: !no_progress,
                progress_every,
                seeds: seeds.as_deref(),
                together: &together,
            })
        }
        Command::Eval { run, episodes, device, video, width, height, fps } => {
            let options = crate::video::VideoOptions { width, height, fps };
            crate::train_cmd::eval(&run, episodes, device, video.as_deref().map(|v| (v, options)))
        }
        Command::Export { run, onnx, policy } => {
            if let Some(file) = policy {
                crate::export::export_policy(&run, &file)?;
            }
            match onnx {
                Some(file) => crate::export::export_onnx(&run, &file),
                None => Ok(()),
            }
        }
        Command::Act { run, input, device } => crate::train_cmd::act(&run, &input, device),
        Command::Sweep {
            suite,
            quick,
            out,
            jobs,
            device,
            slurm,
            partition,
            time,
            gpus_per_task,
            sbatch_args,
            wait,
            index,
            list,
            group_seeds,
        } => {
            let source = crate::sweep::SweepSource::parse(&suite, quick)?;
            if list && !out.join("sweep.json").exists() {
                // Nothing started there yet: list the runs without making the folder (a mistyped --out stays absent).
                for (i, run) in source.runs()?.0.iter().enumerate() {
                    crate::say!("{i:>4}  {:<48} NotStarted", run.name);
                }
                crate::note!("(no sweep in {} yet)", out.display());
                return Ok(());
            }
            let sweep = crate::sweep::Sweep::open_source(&out, source)?;
            let device_choice = device;
            let device = device.to_string();
            if list {
                for i in 0..sweep.runs.len() {
                    crate::say!("{i:>4}  {:<48} {:?}", sweep.runs[i].name, sweep.state(i)?);
                }
                return Ok(());
            }
            match (index, slurm) {
                (Some(i), _) => sweep.run_one(i, &device),
                (None, true) => {
                    let opts = crate::sweep::SlurmOptions { partition, time, gpus_per_task, sbatch_args, wait };
                    sweep.submit_slurm(&opts, &device).map(|_| ())
                }
                (None, false) => {
                    // On a hardware GPU the seeds of one configuration fill it together.
                    let on_gpu = matches!(
                        crate::gpu::resolve(device_choice, &crate::gpu::list_adapters()),
                        Ok(crate::gpu::Resolved::Adapter(_, a)) if a.device_type != wgpu::DeviceType::Cpu
                    );
                    sweep.run_local(jobs as usize, &device, group_seeds || on_gpu)
                }
            }
        }
        Command::Report { dir, dpi, group_by, published } => {
            let summary = crate::report::report(&dir, &crate::report::ReportOptions { dpi, group_by, published })?;
            for l in &summary.left_out {
                crate::note!("left out: {l}");
            }
            for n in &summary.notes {
                crate::note!("note: {n}");
            }
            crate::say!("report of {} runs ({} left out):", summary.runs_used, summary.left_out.len());
            for f in &summary.files {
                crate::say!("  {}", f.display());
            }
            Ok(())
        }
    }
}

fn info() -> Result<()> {
    let adapters = gpu::list_adapters();
    crate::say!(
        "vdfp-gpu {}  (commit {}, MuJoCo {})",
        env!("CARGO_PKG_VERSION"),
        crate::run::provenance::GIT_COMMIT,
        mujoco_version_string()
    );
    if adapters.is_empty() {
        crate::say!("wgpu sees no adapters (install a Vulkan driver: scripts/setup.sh installs Mesa's lavapipe).");
    }
    for (i, a) in adapters.iter().enumerate() {
        crate::say!("adapter {i}: {}", a.name);
        crate::say!("  backend {:?}, type {:?}, driver {} {}", a.backend, a.device_type, a.driver, a.driver_info);
        crate::say!(
            "  limits: max buffer {} MiB, max storage binding {} MiB, {} workgroups/dim, {} invocations/workgroup, {} B workgroup memory",
            a.max_buffer_size >> 20,
            a.max_storage_buffer_binding_size >> 20,
            a.max_compute_workgroups_per_dimension,
            a.max_compute_invocations_per_workgroup,
            a.max_compute_workgroup_storage_size
        );
    }
    for choice in [DeviceChoice::Auto, DeviceChoice::Gpu, DeviceChoice::CpuAdapter, DeviceChoice::Cpu] {
        let what = match gpu::resolve(choice, &adapters) {
            Ok(Resolved::Adapter(i, a)) => format!("adapter {i}: {}", a.label()),
            Ok(Resolved::NativeCpu) => format!("native CPU twins ({} threads)", rayon::current_num_threads()),
            Err(_) => "unavailable".into(),
        };
        crate::say!("--device {choice:<12} -> {what}");
    }
    Ok(())
}

fn mujoco_version_string() -> String {
    let v = crate::mujoco_version();
    format!("{}.{}.{}", v / 1_000_000, (v / 1000) % 1000, v % 1000)
}

fn bench_kernels(device: &str, quick: bool, filter: Option<&str>, budget: Duration) -> Result<()> {
    let cases: Vec<_> = bench::cases(quick)
        .into_iter()
        .filter(|c| filter.is_none_or(|f| c.kernel.contains(f) || c.shape.contains(f)))
        .collect();
    if cases.is_empty() {
        anyhow::bail!("--filter {:?} matches no benchmark case", filter.unwrap_or_default());
    }
    let adapters = gpu::list_adapters();
    let choices = bench::bench_devices(device)?;
    let mut gpus = Vec::new();
    let mut twins = false;
    for choice in choices {
        match gpu::resolve(choice, &adapters)? {
            Resolved::NativeCpu => twins = true,
            Resolved::Adapter(..) => {
                gpus.push(Gpu::new(GpuContext::new(choice).with_context(|| format!("opening --device {choice}"))?))
            }
        }
    }
    let mut rows = Vec::new();
    for case in &cases {
        for g in &gpus {
            let m = bench::measure_gpu(g, case, budget)
                .with_context(|| format!("benchmarking {} {}", case.kernel, case.shape))?;
            crate::note!("{:<36} {:<28} {:<40} {:>10.1} us", m.kernel, m.shape, m.executor, m.seconds * 1e6);
            rows.push(m);
        }
        if twins {
            let m = bench::measure_cpu(case, budget);
            crate::note!("{:<36} {:<28} {:<40} {:>10.1} us", m.kernel, m.shape, m.executor, m.seconds * 1e6);
            rows.push(m);
        }
    }
    crate::say!("{}", bench::markdown(&rows));
    Ok(())
}

fn env_replay(task: &str, input: &Path) -> Result<()> {
    let kind = TaskKind::from_name(task)?;
    let source = input.display().to_string();
    let text = if input == Path::new("-") {
        let mut text = String::new();
        std::io::stdin().read_to_string(&mut text).context("reading standard input")?;
        text
    } else {
        std::fs::read_to_string(input).with_context(|| format!("reading {source}"))?
    };
    let replay_input = env::replay::ReplayInput::parse(&text, &source)?;
    let mut task = env::Task::with_defaults(kind, 0)?;
    let steps = env::replay::replay(&mut task, &replay_input, &source)?;
    let mut out = std::io::BufWriter::new(std::io::stdout().lock());
    for step in &steps {
        writeln!(out, "{}", env::replay::step_json(step))?;
    }
    out.flush()?;
    Ok(())
}

fn env_rollout(task: &str, seed: u64, steps: u64) -> Result<()> {
    let kind = TaskKind::from_name(task)?;
    let report = env::rollout::random_rollout(kind, seed, steps)?;
    crate::say!("{}", report.summary());
    Ok(())
}
