//! `vdfp-gpu sweep`: a suite's runs, or a grid file's (see [`grid`]), as
//! separate `vdfp-gpu train` processes, on this machine (`--jobs` at once) or
//! as one Slurm job array.
//!
//! A sweep folder holds `sweep.json` (suite or grid file, quick or full, the
//! version that wrote it and the run names), `runs/<run name>/` (each run's parent
//! folder: the run folder `train` creates lies inside it), `logs/`, and
//! `abandoned/` (runs that stopped before their first checkpoint, kept when
//! they are started over).
//! Running a sweep again skips finished runs and resumes interrupted ones
//! from their checkpoints, so an interrupted sweep, a failed run or a failed
//! array task is redone by running the same command again.

pub mod grid;
pub mod suite;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

pub use suite::{RunSpec, SUITES, suite};

/// What `sweep.json` records.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SweepInfo {
    /// The suite's name, or the grid file's absolute path.
    pub suite: String,
    pub quick: bool,
    pub version: String,
    pub runs: Vec<String>,
    /// A grid sweep's grid file, as it was when the sweep started.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grid_text: Option<String>,
}

/// What a sweep runs: a named suite (full or quick) or a grid file.
#[derive(Clone, Debug, PartialEq)]
pub enum SweepSource {
    Suite { name: String, quick: bool },
    Grid(PathBuf),
}

impl SweepSource {
    /// `sweep`'s argument: a grid file where it names a `.toml` file or an existing file, else a suite.
    pub fn parse(arg: &str, quick: bool) -> Result<Self> {
        let path = Path::new(arg);
        if arg.ends_with(".toml") || path.is_file() {
            if quick {
                bail!(
                    "--quick shortens the paper's suites; a grid sets its own schedule (e.g. [set] total_steps = ...)"
                );
            }
            let abs = std::fs::canonicalize(path).with_context(|| format!("grid file {arg}"))?;
            return Ok(SweepSource::Grid(abs));
        }
        Ok(SweepSource::Suite { name: arg.to_string(), quick })
    }

    /// The word `sweep` takes for it again (in Slurm scripts).
    pub fn argument(&self) -> String {
        match self {
            SweepSource::Suite { name, .. } => name.clone(),
            SweepSource::Grid(path) => path.display().to_string(),
        }
    }

    /// A name for job names: the suite's, or the grid file's stem.
    pub fn short_name(&self) -> String {
        match self {
            SweepSource::Suite { name, .. } => name.clone(),
            SweepSource::Grid(path) => path
                .file_stem()
                .map(|s| {
                    s.to_string_lossy().chars().filter(|c| c.is_ascii_alphanumeric() || "-_.".contains(*c)).collect()
                })
                .unwrap_or_else(|| "grid".into()),
        }
    }

    /// The runs, and a grid's file text (what a sweep folder records of it).
    pub fn runs(&self) -> Result<(Vec<RunSpec>, Option<String>)> {
        Ok(match self {
            SweepSource::Suite { name, quick } => (suite(name, *quick).map_err(anyhow::Error::msg)?, None),
            SweepSource::Grid(path) => {
                let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
                (grid::grid(path).map_err(anyhow::Error::msg)?, Some(text))
            }
        })
    }

    fn quick(&self) -> bool {
        matches!(self, SweepSource::Suite { quick: true, .. })
    }
}

/// How a suite's run stands in its sweep folder.
#[derive(Clone, Debug, PartialEq)]
pub enum RunState {
    NotStarted,
    /// A checkpoint at this step.
    Interrupted(PathBuf, u64),
    /// Started, but no checkpoint was written.
    NoCheckpoint(PathBuf),
    Finished(PathBuf),
    /// Its checkpoint is damaged (the reason): left out until someone looks at it.
    Corrupt(PathBuf, String),
}

/// What `train` starts a run from.
enum Start {
    /// Its run folder, to resume from its checkpoint.
    Resume(PathBuf),
    /// Its config file, to start.
    Config(PathBuf),
}

/// `vdfp-gpu train --no-progress --device DEVICE`, this executable.
fn train_exe(device: &str) -> Result<Command> {
    let exe = std::env::current_exe().context("locating the vdfp-gpu executable")?;
    let mut cmd = Command::new(exe);
    cmd.args(["train", "--no-progress", "--device", device]);
    Ok(cmd)
}

/// Slurm submission settings.
#[derive(Clone, Debug, Default)]
pub struct SlurmOptions {
    pub partition: Option<String>,
    pub time: Option<String>,
    pub gpus_per_task: Option<u32>,
    /// Passed to `sbatch` as they are.
    pub sbatch_args: Vec<String>,
    /// Wait for the array to finish (`sbatch --wait`).
    pub wait: bool,
}

/// A sweep folder of one suite.
pub struct Sweep {
    pub dir: PathBuf,
    pub source: SweepSource,
    pub info: SweepInfo,
    pub runs: Vec<RunSpec>,
}

impl Sweep {
    /// Opens `dir` for a suite (creating it), refusing a folder written for another suite, form or version.
    pub fn open(dir: &Path, suite_name: &str, quick: bool) -> Result<Self> {
        Self::open_source(dir, SweepSource::Suite { name: suite_name.into(), quick })
    }

    /// Opens `dir` for a suite or a grid (creating it), refusing a folder
    /// written for another suite, form, grid or version.
    pub fn open_source(dir: &Path, source: SweepSource) -> Result<Self> {
        let (runs, grid_text) = source.runs()?;
        let (suite_name, quick) = (source.argument(), source.quick());
        let suite_name = suite_name.as_str();
        let info = SweepInfo {
            suite: suite_name.into(),
            quick,
            version: env!("CARGO_PKG_VERSION").into(),
            runs: runs.iter().map(|r| r.name.clone()).collect(),
            grid_text,
        };
        let path = dir.join("sweep.json");
        if path.exists() {
            let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
            let found: SweepInfo =
                serde_json::from_str(&text).with_context(|| format!("{} is not a sweep record", path.display()))?;
            let form = |q: bool| if q { "--quick" } else { "full" };
            if found.suite != info.suite || found.quick != info.quick {
                bail!(
                    "{} holds the {} form of suite {:?}, not the {} form of {:?}: use another --out folder",
                    dir.display(),
                    form(found.quick),
                    found.suite,
                    form(quick),
                    suite_name
                );
            }
            if found.version != info.version {
                bail!(
                    "{} was written by vdfp-gpu {}; this is {}: use another --out folder",
                    dir.display(),
                    found.version,
                    info.version
                );
            }
            if found.grid_text != info.grid_text || found.runs != info.runs {
                // The suite or grid grew (a new series, more seeds or values): fine as long as
                // every run already in the folder is still there with the settings it started with.
                let earlier = match (&source, &found.grid_text) {
                    (SweepSource::Grid(grid_path), Some(text)) => Some(
                        grid::grid_from_text(grid_path, text)
                            .map_err(|e| anyhow::anyhow!("the grid this sweep started from: {e}"))?,
                    ),
                    _ => None,
                };
                let what = match &source {
                    SweepSource::Grid(_) => format!("the grid file {suite_name}"),
                    SweepSource::Suite { .. } => format!("suite {suite_name}"),
                };
                only_runs_added(dir, &what, &found.runs, earlier.as_deref(), &runs)?;
                crate::run::atomic_write(&path, serde_json::to_string_pretty(&info)?.as_bytes())?;
            }
        } else {
            std::fs::create_dir_all(dir).with_context(|| format!("creating the sweep folder {}", dir.display()))?;
            crate::run::atomic_write(&path, serde_json::to_string_pretty(&info)?.as_bytes())?;
        }
        for sub in ["runs", "logs"] {
            std::fs::create_dir_all(dir.join(sub)).with_context(|| format!("creating {}", dir.join(sub).display()))?;
        }
        Ok(Sweep { dir: dir.to_path_buf(), source, info, runs })
    }

    /// The folder `train` puts run `i`'s run folder in.
    pub fn parent(&self, i: usize) -> PathBuf {
        self.dir.join("runs").join(&self.runs[i].name)
    }

    pub fn log(&self, i: usize) -> PathBuf {
        self.dir.join("logs").join(format!("{}.log", self.runs[i].name))
    }

    /// Where run `i` stands.
    pub fn state(&self, i: usize) -> Result<RunState> {
        let parent = self.parent(i);
        let Ok(entries) = std::fs::read_dir(&parent) else { return Ok(RunState::NotStarted) };
        let mut folders: Vec<PathBuf> =
            entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
        folders.sort();
        let Some(run) = folders.pop() else { return Ok(RunState::NotStarted) };
        // The same lookup as `train --resume` and `eval` (checkpoint/, or checkpoint.old/ after a crash).
        if let Some(why) = crate::run::checkpoint::incomplete(&run) {
            return Ok(RunState::Corrupt(run, why));
        }
        if crate::run::checkpoint::find(&run).is_none() {
            return Ok(RunState::NoCheckpoint(run));
        }
        let state = match crate::run::checkpoint::load_state(&run) {
            Ok(state) => state,
            Err(e) => return Ok(RunState::Corrupt(run, e.to_string())),
        };
        let total = self.runs[i].config()?.total_steps;
        let finished = state.step >= total || state.reached_stop_return;
        Ok(if finished { RunState::Finished(run) } else { RunState::Interrupted(run, state.step) })
    }

    /// Claims run `i` for this process while it trains: a second worker on
    /// the same run (two `--index` tasks, or one beside `sweep` itself) is
    /// refused instead of starting a duplicate run folder beside it.
    fn claim(&self, i: usize) -> Result<crate::run::lock::FolderLock> {
        let parent = self.parent(i);
        std::fs::create_dir_all(&parent).with_context(|| format!("creating {}", parent.display()))?;
        crate::run::lock::FolderLock::acquire(&parent, crate::run::lock::CLAIM_LOCK, "sweep")
            .with_context(|| format!("run {} is being trained by another sweep worker", self.runs[i].name))
    }

    /// Takes the sweep folder's lock: one `sweep` at a time drives it.
    pub fn lock(&self) -> Result<crate::run::lock::FolderLock> {
        Ok(crate::run::lock::FolderLock::acquire(&self.dir, crate::run::lock::SWEEP_LOCK, "sweep")?)
    }

    /// The `vdfp-gpu train` command line for run `i` (a resume where a checkpoint exists).
    fn train_command(&self, i: usize, device: &str) -> Result<Command> {
        let mut cmd = train_exe(device)?;
        match self.prepare(i)? {
            Start::Resume(run) => cmd.arg("--resume").arg(run),
            Start::Config(config) => cmd.arg("--config").arg(config),
        };
        Ok(cmd)
    }

    /// The `vdfp-gpu train --together` command line for runs `group`, which differ only in seed.
    fn together_command(&self, group: &[usize], device: &str) -> Result<Command> {
        let mut cmd = train_exe(device)?;
        for &i in group {
            match self.prepare(i)? {
                Start::Resume(path) | Start::Config(path) => cmd.arg("--together").arg(path),
            };
        }
        Ok(cmd)
    }

    /// The unfinished runs `todo` as the groups each process trains: runs
    /// that differ only in seed together (at most [`MAX_SEEDS`](crate::config::MAX_SEEDS))
    /// where `group_seeds`, else one run each; in the order of each group's first run.
    pub fn groups(&self, todo: &[usize], group_seeds: bool) -> Result<Vec<Vec<usize>>> {
        let mut groups: Vec<(String, Vec<usize>)> = Vec::new();
        for &i in todo {
            let key = self.runs[i].config()?.without_seed();
            let fits = |g: &Vec<usize>| g.len() < crate::config::MAX_SEEDS;
            match groups.iter_mut().find(|(k, g)| group_seeds && *k == key && fits(g)) {
                Some((_, g)) => g.push(i),
                None => groups.push((key, vec![i])),
            }
        }
        Ok(groups.into_iter().map(|(_, g)| g).collect())
    }

    /// What `train` starts run `i` from: its checkpoint, or its config
    /// (written for it, with a start that left no checkpoint moved aside).
    fn prepare(&self, i: usize) -> Result<Start> {
        match self.state(i)? {
            RunState::Interrupted(run, _) => Ok(Start::Resume(run)),
            state => {
                if let RunState::NoCheckpoint(run) = state {
                    // A run still training (from another sweep process or array task) is not touched.
                    drop(crate::run::lock::FolderLock::acquire(&run, crate::run::lock::RUN_LOCK, "sweep")?);
                    // Nothing to resume from: start over, keeping the partial folder (and its log) under abandoned/.
                    let stamp = std::time::SystemTime::now()
                        .duration_since(std::time::UNIX_EPOCH)
                        .map(|d| d.as_secs())
                        .unwrap_or(0);
                    let aside = self.dir.join("abandoned").join(format!("{}__{stamp}", self.runs[i].name));
                    std::fs::create_dir_all(&aside).with_context(|| format!("creating {}", aside.display()))?;
                    std::fs::rename(&run, aside.join("run"))
                        .with_context(|| format!("moving {} (a start with no checkpoint) aside", run.display()))?;
                    let log = self.log(i);
                    if log.exists() {
                        std::fs::rename(&log, aside.join("train.log"))
                            .with_context(|| format!("moving {} aside", log.display()))?;
                    }
                }
                let spec = &self.runs[i];
                let config = self.dir.join("runs").join(format!("{}.toml", spec.name));
                let mut resolved = spec.config()?;
                resolved.run.dir = self.parent(i).display().to_string();
                crate::run::atomic_write(&config, resolved.to_toml().as_bytes())?;
                Ok(Start::Config(config))
            }
        }
    }

    /// Runs run `i` in this process's foreground (what a Slurm array task does).
    pub fn run_one(&self, i: usize, device: &str) -> Result<()> {
        if i >= self.runs.len() {
            bail!("run index {i} is out of range: suite {:?} has {} runs", self.info.suite, self.runs.len());
        }
        let _claim = self.claim(i)?;
        match self.state(i)? {
            RunState::Finished(_) => {
                crate::say!("{}: already finished", self.runs[i].name);
                return Ok(());
            }
            RunState::Corrupt(_, why) => bail!("{}: {why}", self.runs[i].name),
            _ => {}
        }
        // Slurm's warning signal (`--signal=B:TERM@120`) reaches this process, the
        // batch script's own: it is passed on to the run, which checkpoints and stops.
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = stop.clone();
        let _ = ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::SeqCst));
        let mut child = self.train_command(i, device)?.spawn().context("starting vdfp-gpu train")?;
        let mut forwarded = false;
        let status = loop {
            if let Some(status) = child.try_wait()? {
                break status;
            }
            if !forwarded && stop.load(std::sync::atomic::Ordering::SeqCst) {
                forwarded = true;
                signal_stop(&child);
            }
            std::thread::sleep(Duration::from_millis(100));
        };
        if !status.success() {
            bail!("{} failed ({status})", self.runs[i].name);
        }
        Ok(())
    }

    /// The runs' names, joined.
    fn names(&self, group: &[usize]) -> String {
        group.iter().map(|&i| self.runs[i].name.as_str()).collect::<Vec<_>>().join(" + ")
    }

    /// Indices of the runs not finished yet. Runs with a corrupt checkpoint
    /// are left out, each named on standard error.
    pub fn unfinished(&self) -> Result<Vec<usize>> {
        let mut out = Vec::new();
        for i in 0..self.runs.len() {
            match self.state(i)? {
                RunState::Finished(_) => {}
                RunState::Corrupt(_, why) => crate::note!("left out {}: {why}", self.runs[i].name),
                _ => out.push(i),
            }
        }
        Ok(out)
    }

    /// An error naming every run left out for a damaged checkpoint, if any:
    /// a sweep with such runs is not done, whatever else finished.
    fn refuse_damaged(&self) -> Result<()> {
        let mut damaged = Vec::new();
        for i in 0..self.runs.len() {
            if let RunState::Corrupt(run, why) = self.state(i)? {
                damaged.push(format!("{}: {why}", run.display()));
            }
        }
        if !damaged.is_empty() {
            bail!(
                "{} of {} runs are left undone because their checkpoints are damaged:\n  {}\nrestore each checkpoint (or move its run folder aside to start it over) and run the same command again",
                damaged.len(),
                self.runs.len(),
                damaged.join("\n  ")
            );
        }
        Ok(())
    }

    /// Runs every unfinished run here, `jobs` at a time; each one's output
    /// goes to its log. The runs stop with this process: each child is asked
    /// to stop (SIGTERM, which checkpoints) when the sweep is stopped by a
    /// signal, and the OS sends it SIGTERM if the sweep dies outright.
    pub fn run_local(&self, jobs: usize, device: &str, group_seeds: bool) -> Result<()> {
        let _lock = self.lock()?;
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = stop.clone();
        let _ = ctrlc::set_handler(move || {
            if !flag.swap(true, std::sync::atomic::Ordering::SeqCst) {
                crate::note!("\nstop signal: asking every run to checkpoint and stop");
            }
        });
        let todo = self.unfinished()?;
        let total = self.runs.len();
        let groups = self.groups(&todo, group_seeds)?;
        let together = match groups.len() < todo.len() {
            true => format!(" in {} processes (runs that differ only in seed together)", groups.len()),
            false => String::new(),
        };
        crate::say!(
            "suite {} ({}): {} of {total} runs to do{together}, {jobs} at a time; logs in {}",
            self.info.suite,
            if self.info.quick { "quick" } else { "full" },
            todo.len(),
            self.dir.join("logs").display()
        );
        let mut queue = groups.into_iter();
        // Each process with its runs and their claims (held until it exits).
        let mut running: Vec<(Vec<usize>, Child, Vec<crate::run::lock::FolderLock>)> = Vec::new();
        let mut failed = Vec::new();
        let mut stopping = false;
        loop {
            if !stopping && stop.load(std::sync::atomic::Ordering::SeqCst) {
                stopping = true;
                for (_, child, _) in &running {
                    signal_stop(child);
                }
            }
            while !stopping && running.len() < jobs.max(1) {
                let Some(group) = queue.next() else { break };
                let i = group[0];
                let claims = group.iter().map(|&j| self.claim(j)).collect::<Result<Vec<_>>>()?;
                let mut cmd = match group.len() {
                    1 => self.train_command(i, device)?,
                    _ => self.together_command(&group, device)?,
                };
                let log = std::fs::File::create(self.log(i))
                    .with_context(|| format!("creating {}", self.log(i).display()))?;
                for &other in &group[1..] {
                    let pointer =
                        format!("trained in one process with {}: see {}\n", self.runs[i].name, self.log(i).display());
                    std::fs::write(self.log(other), pointer)
                        .with_context(|| format!("creating {}", self.log(other).display()))?;
                }
                stop_with_parent(&mut cmd);
                let child = cmd
                    .stdout(log.try_clone()?)
                    .stderr(log)
                    .stdin(Stdio::null())
                    .spawn()
                    .context("starting vdfp-gpu train")?;
                crate::say!("started {}", self.names(&group));
                running.push((group, child, claims));
            }
            if running.is_empty() {
                break;
            }
            std::thread::sleep(Duration::from_millis(200));
            let mut still = Vec::new();
            for (group, mut child, claims) in running {
                match child.try_wait()? {
                    None => still.push((group, child, claims)),
                    Some(status) if status.success() => {
                        for &i in &group {
                            // A run stopped by a signal exits cleanly too, at its checkpoint.
                            match self.state(i)? {
                                RunState::Finished(_) => crate::say!("finished {}", self.runs[i].name),
                                RunState::Interrupted(_, step) => {
                                    crate::say!("stopped {} at step {step}", self.runs[i].name)
                                }
                                state => crate::say!("{}: {state:?}", self.runs[i].name),
                            }
                        }
                    }
                    Some(status) => {
                        crate::say!("FAILED {} ({status}); see {}", self.names(&group), self.log(group[0]).display());
                        failed.extend(group);
                    }
                }
            }
            running = still;
        }
        if stopping {
            bail!("stopped: the runs that had started checkpointed; run the same command again to resume them");
        }
        if !failed.is_empty() {
            bail!(
                "{} of {total} runs failed (their logs are in {}); run the same command again to retry them",
                failed.len(),
                self.dir.join("logs").display()
            );
        }
        self.refuse_damaged()?;
        let left = self.unfinished()?.len();
        if left > 0 {
            crate::say!("{left} of {total} runs stopped before their end; run the same command again to resume them");
            return Ok(());
        }
        crate::say!(
            "all {total} runs of suite {} are finished; `vdfp-gpu report {}` makes the plots and tables",
            self.info.suite,
            self.dir.display()
        );
        Ok(())
    }

    /// Writes the job-array script for the unfinished runs and submits it with
    /// `sbatch`; returns the job id (None when nothing is left to do).
    pub fn submit_slurm(&self, opts: &SlurmOptions, device: &str) -> Result<Option<String>> {
        let _lock = self.lock()?;
        let todo = self.unfinished()?;
        // Values that go into #SBATCH lines or sbatch's patterns are checked before anything is written.
        if let Some(p) = &opts.partition {
            slurm_value("--partition", p, |c| c.is_ascii_alphanumeric() || "_.,-".contains(c))?;
        }
        if let Some(t) = &opts.time {
            slurm_value("--time", t, |c| c.is_ascii_digit() || ":-".contains(c))
                .or_else(|e| if ["UNLIMITED", "INFINITE"].contains(&t.as_str()) { Ok(()) } else { Err(e) })?;
        }
        let dir_text = std::fs::canonicalize(&self.dir)?.display().to_string();
        if dir_text.contains('\\') {
            bail!(
                "--out {dir_text}: sbatch reads a backslash in its --output path as an escape; use a folder without one"
            );
        }
        if todo.is_empty() {
            self.refuse_damaged()?;
            crate::say!("all {} runs of suite {} are finished", self.runs.len(), self.info.suite);
            return Ok(None);
        }
        let exe = std::env::current_exe().context("locating the vdfp-gpu executable")?;
        let dir = std::fs::canonicalize(&self.dir)?;
        let indices = todo.iter().map(|i| i.to_string()).collect::<Vec<_>>().join(",");
        // Paths go on sbatch's command line (no parsing) and, quoted, into
        // the script, so spaces and any other characters in them are safe.
        let mut script = String::from("#!/bin/bash\n");
        script.push_str(&format!("#SBATCH --job-name=vdfp-{}\n#SBATCH --array={indices}\n", self.source.short_name()));
        // SIGTERM two minutes before the time limit, to the batch script itself (`B:`; the
        // script execs the sweep, which passes it on to its run): the run checkpoints and
        // stops, and the next submission resumes it.
        script.push_str("#SBATCH --signal=B:TERM@120\n");
        if let Some(p) = &opts.partition {
            script.push_str(&format!("#SBATCH --partition={p}\n"));
        }
        if let Some(t) = &opts.time {
            script.push_str(&format!("#SBATCH --time={t}\n"));
        }
        if let Some(g) = opts.gpus_per_task {
            script.push_str(&format!("#SBATCH --gpus-per-task={g}\n"));
        }
        script.push_str(
            "# One array task is one run; a failed task is resubmitted alone by submitting the sweep again.\n",
        );
        let quick = if self.info.quick { " --quick" } else { "" };
        script.push_str(&format!(
            "exec {} sweep {}{quick} --out {} --device {device} --index \"$SLURM_ARRAY_TASK_ID\"\n",
            shell_quote(&exe.display().to_string()),
            shell_quote(&self.source.argument()),
            shell_quote(&dir.display().to_string())
        ));
        let path = dir.join("slurm-array.sh");
        crate::run::atomic_write(&path, script.as_bytes())?;
        let mut cmd = Command::new("sbatch");
        // sbatch expands `%` patterns in --output: a `%` of the folder's own is written `%%`.
        let logs = dir.join("logs").display().to_string().replace('%', "%%");
        cmd.arg("--parsable").arg(format!("--output={logs}/slurm-%A_%a.log"));
        if opts.wait {
            cmd.arg("--wait");
        }
        cmd.args(&opts.sbatch_args).arg(&path);
        let out = match cmd.output() {
            Ok(out) => out,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                bail!("sbatch not found on PATH: is Slurm installed here? (run without --slurm to use this machine)")
            }
            Err(e) => return Err(e).context("starting sbatch"),
        };
        let stdout = String::from_utf8_lossy(&out.stdout).trim().to_string();
        if !out.status.success() {
            let stderr = String::from_utf8_lossy(&out.stderr);
            let job = if stdout.is_empty() { String::new() } else { format!(" (job {stdout})") };
            bail!("sbatch {} failed{job}: {}", path.display(), stderr.trim());
        }
        let job = stdout.split(';').next().unwrap_or_default().to_string();
        crate::say!("submitted job array {job} ({} tasks: {indices}); script {}", todo.len(), path.display());
        Ok(Some(job))
    }
}

/// Set in the environment of each run a sweep starts (see `stop_with_parent`).
pub const STOP_ONCE_VAR: &str = "VDFP_STOP_ONCE";

/// Checks a value bound for an `#SBATCH` line: not empty, and every
/// character one `allowed` accepts (a newline would start a shell line).
fn slurm_value(flag: &str, value: &str, allowed: impl Fn(char) -> bool) -> Result<()> {
    if value.is_empty() || !value.chars().all(allowed) {
        bail!("{flag} {value:?} is not a valid Slurm value (e.g. --partition gpu, --time 1-12:00:00)");
    }
    Ok(())
}

/// `text` quoted for a POSIX shell (single quotes; a quote inside becomes `'\''`).
pub fn shell_quote(text: &str) -> String {
    if !text.is_empty() && text.chars().all(|c| c.is_ascii_alphanumeric() || "/._-+:=@%,".contains(c)) {
        return text.to_string();
    }
    format!("'{}'", text.replace('\'', r"'\''"))
}

/// Makes a child `train` stop when this process dies: Linux sends it SIGTERM
/// (which checkpoints) when its parent exits. It runs in its own process
/// group, so a terminal's Ctrl-C reaches only the sweep, which forwards one
/// stop to each run.
fn stop_with_parent(cmd: &mut Command) {
    // The parent-death signal comes once per exiting thread of the parent
    // (the child is handed from thread to thread): the run must not take the
    // second one for a user's "quit now".
    cmd.env(STOP_ONCE_VAR, "1");
    #[cfg(unix)]
    {
        use std::os::unix::process::CommandExt;
        cmd.process_group(0);
        #[cfg(target_os = "linux")]
        {
            // SAFETY: getpid is async-signal-safe and called before the fork.
            let parent = unsafe { libc::getpid() };
            // SAFETY: prctl, getppid and kill are async-signal-safe, as pre_exec requires.
            unsafe {
                cmd.pre_exec(move || {
                    libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                    // The parent may have died before prctl took effect.
                    if libc::getppid() != parent {
                        libc::kill(libc::getpid(), libc::SIGTERM);
                    }
                    Ok(())
                });
            }
        }
    }
    #[cfg(not(unix))]
    let _ = cmd;
}

/// Asks a running child to checkpoint and stop, as Slurm or a Ctrl-C would.
fn signal_stop(child: &Child) {
    #[cfg(unix)]
    // SAFETY: kill sends a signal; the pid is our own child's, not yet reaped.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
    #[cfg(not(unix))]
    let _ = child;
}

/// Refuses a suite or grid that changed under a started sweep other than by
/// adding runs: each run the folder was made with (`before`, with its specs
/// where the grid's old text gives them) must still be in `now`, unchanged.
fn only_runs_added(
    dir: &Path,
    source: &str,
    before: &[String],
    before_specs: Option<&[RunSpec]>,
    now: &[RunSpec],
) -> Result<()> {
    let restore = "use another --out folder, or restore the file (adding seeds, values or series is fine)";
    for name in before {
        let Some(spec) = now.iter().find(|r| &r.name == name) else {
            bail!(
                "{} was started from another version of {source}, which had run {name}; this one does not: {restore}",
                dir.display()
            );
        };
        let earlier = before_specs.and_then(|specs| specs.iter().find(|r| &r.name == name));
        if let Some(earlier) = earlier
            && (earlier.sets != spec.sets || earlier.base != spec.base || earlier.seed != spec.seed)
        {
            bail!(
                "{} was started from another version of {source}: its run {name} would now have other settings; {restore}",
                dir.display()
            );
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::shell_quote;

    #[test]
    fn shell_quoting_survives_spaces_quotes_and_non_ascii() {
        for text in ["plain/path", "with space", "it's", "ünïcödé dir", "$HOME `x`", ""] {
            let out = std::process::Command::new("sh")
                .arg("-c")
                .arg(format!("printf %s {}", shell_quote(text)))
                .output()
                .unwrap();
            assert_eq!(String::from_utf8(out.stdout).unwrap(), text);
        }
    }
}
