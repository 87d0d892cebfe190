//! `vdfp-gpu report DIR`: learning curves and result tables of runs, like
//! the paper's figures and tables, for a suite's sweep folder, a grid's, or
//! any folder of run folders.
//!
//! Grouping: a suite's runs are grouped by its panels (task, and delay) and
//! series (algorithm or ablation variant). Other runs are grouped by the
//! config keys that differ between them, seeds aside: `env.*` keys make the
//! panels, the others the series, each labelled by its keys' values.
//!
//! Curves: per run, the training episodes' returns smoothed over the last 100
//! episodes on a common step grid, and the evaluations' mean returns; per
//! series, the mean over seeds with a band of half a standard deviation (the
//! paper's band). Tables: per series, the max average return (the best
//! 100-episode average, full windows only), the mean training return over
//! the last 10% of steps, and the last evaluation, each as a mean and an
//! interquartile mean over seeds with percentile-bootstrap 95% confidence
//! intervals (as rliable recommends), and the authors' published numbers
//! beside ours where a suite's rows match: a suite's sweep folder names its
//! suite; other runs are compared with `--published SUITE`, which finds each
//! run's counterpart in SUITE by its config (the seed aside). Runs whose
//! metrics are missing or unreadable are listed and left out.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;

pub use crate::stats::{Estimate, RESAMPLES, bootstrap, interquartile_mean};
use crate::stats::{Paired, Summary, Welch, mean, mean_half_std, paired_permutation, welch};
use crate::sweep::{RunState, Sweep, SweepInfo, SweepSource};

/// One published figure: (suite, panel, series, value, what it is).
type Published = (&'static str, &'static str, &'static str, f64, &'static str);

/// A row of the tables, and a suite's run's place: (panel, series).
type Row = (String, String);

/// Below this many seeds a bootstrap interval over seeds is not meaningful
/// (rliable's warning), and the tables mark it so.
const MEANINGFUL_SEEDS: usize = 5;
const FEW_SEEDS_MARK: &str = "(n<5)";

/// The suites the authors published numbers for (`report --published`).
pub const PUBLISHED_SUITES: [&str; 4] = ["main", "ablation", "delay1", "delay2"];

/// The authors' published figures (their 5-seed means on the -v1 tasks).
const PUBLISHED: &[Published] = &[
    ("main", "HalfCheetah-v5", "VDFP", 5805.0, "mean training return over 900k-1M"),
    ("main", "HalfCheetah-v5", "DDPG", 4595.0, "mean training return over 900k-1M"),
    ("main", "HalfCheetah-v5", "DDSR", 4228.0, "mean training return over 900k-1M"),
    ("main", "HalfCheetah-v5", "PPO", 2377.0, "mean training return over 900k-1M"),
    ("main", "HalfCheetah-v5", "A2C", 196.0, "mean training return over 900k-1M"),
    ("main", "Walker2d-v5", "VDFP", 2382.0, "mean training return over 900k-1M"),
    ("main", "Walker2d-v5", "DDPG", 1163.0, "mean training return over 900k-1M"),
    ("main", "Walker2d-v5", "DDSR", 1245.0, "mean training return over 900k-1M"),
    ("main", "Walker2d-v5", "PPO", 1334.0, "mean training return over 900k-1M"),
    ("main", "Walker2d-v5", "A2C", 298.0, "mean training return over 900k-1M"),
    ("ablation", "HalfCheetah-v5", "VDFP", 5818.6, "max average return"),
    ("ablation", "HalfCheetah-v5", "VDFP_LSTM", 5197.0, "max average return"),
    ("ablation", "HalfCheetah-v5", "VDFP_MLP", 2029.0, "max average return"),
    ("ablation", "HalfCheetah-v5", "VDFP_Concat", 4541.7, "max average return"),
    ("ablation", "HalfCheetah-v5", "VDFP_ReLU", 5119.0, "max average return"),
    ("ablation", "HalfCheetah-v5", "beta=100", 4795.0, "max average return"),
    ("ablation", "HalfCheetah-v5", "beta=10", 3933.3, "max average return"),
    ("ablation", "HalfCheetah-v5", "c=inf", 4752.8, "max average return"),
    ("ablation", "HalfCheetah-v5", "c=0", 5712.6, "max average return"),
    ("delay1", "HalfCheetah-v5 d=16", "VDFP", 4793.0, "return at 1M"),
    ("delay1", "HalfCheetah-v5 d=32", "VDFP", 4567.0, "return at 1M"),
    ("delay1", "HalfCheetah-v5 d=64", "VDFP", 3604.0, "return at 1M"),
    ("delay1", "HalfCheetah-v5 d=128", "VDFP", 2409.0, "return at 1M"),
    ("delay1", "HalfCheetah-v5 d=16", "DDPG", 2556.0, "return at 1M"),
    ("delay1", "HalfCheetah-v5 d=32", "DDPG", 1533.0, "return at 1M"),
    ("delay1", "HalfCheetah-v5 d=64", "DDPG", 1160.0, "return at 1M"),
    ("delay1", "HalfCheetah-v5 d=128", "DDPG", 863.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=16", "VDFP", 1922.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=32", "VDFP", 1628.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=64", "VDFP", 1593.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=128", "VDFP", 541.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=16", "DDPG", 757.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=32", "DDPG", 585.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=64", "DDPG", 392.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=128", "DDPG", 309.0, "return at 1M"),
];

/// The authors' per-seed figures behind the main suite's numbers: mean
/// training return over (900k, 1M] of each of their five seeds, read off their
/// own curve files (the -v1 tasks).
const PUBLISHED_SEEDS: &[(&str, &str, [f64; 5])] = &[
    ("HalfCheetah-v5", "VDFP", [6648.0, 5634.0, 4972.0, 6632.0, 5141.0]),
    ("HalfCheetah-v5", "DDPG", [5056.0, 4106.0, 4197.0, 4467.0, 5146.0]),
    ("HalfCheetah-v5", "DDSR", [4625.0, 4545.0, 4521.0, 4107.0, 3342.0]),
    ("HalfCheetah-v5", "PPO", [2592.0, 2147.0, 2919.0, 2208.0, 2017.0]),
    ("HalfCheetah-v5", "A2C", [-118.0, 201.0, 460.0, -15.0, 453.0]),
    ("Walker2d-v5", "VDFP", [2129.0, 2771.0, 2811.0, 2286.0, 1913.0]),
    ("Walker2d-v5", "DDPG", [1365.0, 969.0, 981.0, 1344.0, 1154.0]),
    ("Walker2d-v5", "DDSR", [1209.0, 805.0, 880.0, 2427.0, 907.0]),
    ("Walker2d-v5", "PPO", [1573.0, 1334.0, 1700.0, 1123.0, 939.0]),
    ("Walker2d-v5", "A2C", [311.0, 275.0, 285.0, 304.0, 314.0]),
];

/// A series' name with the "(authors' code)" mark dropped: the paper's
/// algorithm it stands for (both presets compare with the same published run).
fn paper_series(series: &str) -> &str {
    series.strip_suffix(AUTHORS_MARK).unwrap_or(series)
}

const AUTHORS_MARK: &str = " (authors' code)";

/// The authors' figure for a suite's (panel, series), where they published one.
fn published(suite: &str, panel: &str, series: &str) -> Option<&'static Published> {
    let series = paper_series(series);
    PUBLISHED.iter().find(|(s, p, se, _, _)| *s == suite && *p == panel && *se == series)
}

/// The authors' five per-seed figures for a main-suite (panel, series).
fn published_seeds(suite: &str, panel: &str, series: &str) -> Option<&'static [f64; 5]> {
    let series = paper_series(series);
    (suite == "main").then_some(())?;
    PUBLISHED_SEEDS.iter().find(|(p, s, _)| *p == panel && *s == series).map(|(_, _, seeds)| seeds)
}

/// Each run of `suite` (full form) by its config with the seed set aside
/// ([`RunConfig::identity`]): its (panel, series).
fn suite_series_by_config(suite: &str) -> Result<BTreeMap<String, Row>> {
    let specs = crate::sweep::suite::suite(suite, false).map_err(anyhow::Error::msg)?;
    let mut by_config = BTreeMap::new();
    for spec in specs {
        let config = spec.config().with_context(|| format!("suite {suite}, run {}", spec.name))?;
        by_config.insert(config.identity(), (spec.panel, paper_name(&spec.series)));
    }
    Ok(by_config)
}

/// A run that reached this share of its steps counts as finished in the
/// tests against the authors and between series (990k of 1M).
const FINISHED_SHARE: f64 = 0.99;

/// Episodes averaged by the smoothed curves (as the paper's plots).
const SMOOTHING: usize = 100;
/// Points of the common step grid.
const GRID: usize = 100;

/// An algorithm's name as the paper writes it.
pub fn paper_name(algo: &str) -> String {
    match algo {
        "vdfp" | "ddpg" | "ddsr" | "ppo" | "a2c" | "td3" | "sac" => algo.to_uppercase(),
        other => match other.strip_suffix("_authors") {
            // The main suite's series run as the authors' code ran them (`preset = "authors"`).
            Some(base) => format!("{}{AUTHORS_MARK}", paper_name(base)),
            None => other.to_string(),
        },
    }
}

/// One run's training episodes: (env step at its end, return).
pub fn read_episodes(path: &Path) -> std::result::Result<Vec<(u64, f64)>, String> {
    let rows = read_columns(path, "charts/episodic_return")?;
    if rows.is_empty() {
        return Err(format!("{}: no episodes logged yet", path.display()));
    }
    Ok(rows)
}

/// One run's evaluations: (step, mean return); empty when it has none.
pub fn read_evaluations(path: &Path) -> std::result::Result<Vec<(u64, f64)>, String> {
    if !path.exists() && !path.with_extension("csv.gz").exists() {
        return Ok(Vec::new());
    }
    read_columns(path, "eval/mean_return")
}

/// The step and one column of a CSV log, every row finite.
fn read_columns(path: &Path, column: &str) -> std::result::Result<Vec<(u64, f64)>, String> {
    let text = crate::run::read_log(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().ok_or_else(|| format!("{}: empty", path.display()))?.split(',').collect();
    let col = |name: &str| {
        header.iter().position(|h| *h == name).ok_or_else(|| format!("{}: no {name} column", path.display()))
    };
    let (step_col, value_col) = (col("step")?, col(column)?);
    let mut out = Vec::new();
    for (n, line) in lines.enumerate() {
        let cells: Vec<&str> = line.split(',').collect();
        let parse = |c: usize| -> Option<f64> { cells.get(c)?.parse::<f64>().ok().filter(|v| v.is_finite()) };
        match (parse(step_col), parse(value_col)) {
            (Some(s), Some(r)) => out.push((s as u64, r)),
            _ => return Err(format!("{}: line {} is not a step and a finite return: {line:?}", path.display(), n + 2)),
        }
    }
    Ok(out)
}

/// The mean of the last `SMOOTHING` returns after each episode.
fn smoothed(episodes: &[(u64, f64)]) -> Vec<(u64, f64)> {
    let mut out = Vec::with_capacity(episodes.len());
    let mut sum = 0.0;
    for (i, &(step, r)) in episodes.iter().enumerate() {
        sum += r;
        if i >= SMOOTHING {
            sum -= episodes[i - SMOOTHING].1;
        }
        out.push((step, sum / (i + 1).min(SMOOTHING) as f64));
    }
    out
}

/// The best value of a [`smoothed`] curve over full windows of `SMOOTHING`
/// episodes only (an early window of a few lucky episodes is not a
/// 100-episode average); NaN when the run has fewer episodes.
fn max_full_window_average(curve: &[(u64, f64)]) -> f64 {
    curve.iter().skip(SMOOTHING - 1).map(|&(_, v)| v).fold(f64::NAN, f64::max)
}

/// The smoothed value at each grid step (that of the last episode ended by then).
fn on_grid(curve: &[(u64, f64)], grid: &[u64], trained: u64) -> Vec<Option<f64>> {
    // Past the step the run trained to, it has no value (it is not drawn on as if flat).
    let step = grid.first().map_or(1, |&g| g.max(1));
    grid.iter()
        .map(|&x| {
            let reached = x <= trained.div_ceil(step) * step;
            curve.iter().take_while(|(s, _)| *s <= x).last().map(|&(_, v)| v).filter(|_| reached)
        })
        .collect()
}

/// A run that ended at its `run.stop_at_return` (its last evaluation
/// reached it) keeps that policy: its last evaluation stands for every later
/// evaluation step up to `total_steps`, so that the mean over seeds at a late
/// step is not the mean of the unsolved seeds alone.
fn carry_solved_policy_forward(evaluations: &mut Vec<(u64, f64)>, run: &crate::config::RunSettings, total: u64) {
    let Some(&(last_step, last)) = evaluations.last() else { return };
    if !run.stops_at(last) || run.eval_every == 0 {
        return;
    }
    let later = (last_step / run.eval_every + 1..=total / run.eval_every).map(|k| (k * run.eval_every, last));
    evaluations.extend(later);
}

/// One seed's results.
struct SeedResult {
    seed: u64,
    /// Trained to at least [`FINISHED_SHARE`] of its steps, or ended by its
    /// stop return: its last 10% compares with a finished run's.
    finished: bool,
    curve: Vec<Option<f64>>,
    evaluations: Vec<(u64, f64)>,
    max_average: f64,
    last_tenth: f64,
    final_evaluation: f64,
}

/// A run to report on: where it is and how it is grouped.
struct RunEntry {
    name: String,
    panel: String,
    series: String,
    /// None: not started.
    folder: Option<PathBuf>,
}

/// What `report` wrote and what it left out.
pub struct ReportSummary {
    pub files: Vec<PathBuf>,
    pub left_out: Vec<String>,
    /// Runs in the report that `--published` found no counterpart for.
    pub notes: Vec<String>,
    pub runs_used: usize,
}

/// How runs that are not a suite's are grouped into series.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum GroupBy {
    /// By the config keys that differ between runs.
    Config,
    /// By the folder each run folder sits in (`vdfp/default/seed1` is in series `vdfp/default`).
    Folder,
}

/// Report settings.
#[derive(Clone, Debug)]
pub struct ReportOptions {
    /// The PNGs' resolution (100: the SVGs' size in pixels).
    pub dpi: u32,
    pub group_by: GroupBy,
    /// Compare runs outside a sweep folder with this suite's published
    /// numbers (one of [`PUBLISHED_SUITES`]).
    pub published: Option<String>,
}

impl Default for ReportOptions {
    fn default() -> Self {
        ReportOptions { dpi: 150, group_by: GroupBy::Config, published: None }
    }
}

/// One run as read: where it is drawn, how far it trained, what it logged.
struct RunCurves {
    panel: String,
    series: String,
    seed: u64,
    /// The step it trained to, and whether that finished it (see [`SeedResult::finished`]).
    trained: u64,
    finished: bool,
    episodes: Vec<(u64, f64)>,
    evaluations: Vec<(u64, f64)>,
}

/// Writes `DIR/report/`: `training.{png,svg}`, `evaluation.{png,svg}`, `results.md`, `results.csv`.
pub fn report(dir: &Path, options: &ReportOptions) -> Result<ReportSummary> {
    if !(25..=1200).contains(&options.dpi) {
        bail!("--dpi {} is out of range: give 25 to 1200", options.dpi);
    }
    let (title, suite_name, entries) = collect(dir, options.group_by)?;
    // Which suite's published numbers apply, and (outside a sweep folder) how runs find theirs.
    let (published_suite, counterparts) = match (&suite_name, &options.published) {
        (Some(own), Some(asked)) if own != asked => {
            bail!("{} is a sweep of suite {own}; --published {asked} names another suite", dir.display())
        }
        (Some(own), _) => (Some(own.clone()), None),
        (None, Some(asked)) => {
            if !PUBLISHED_SUITES.contains(&asked.as_str()) {
                bail!("--published {asked}: the authors published numbers for {}", PUBLISHED_SUITES.join(", "));
            }
            (Some(asked.clone()), Some(suite_series_by_config(asked)?))
        }
        (None, None) => (None, None),
    };
    // Per row (panel, series): its runs' counterparts in that suite (None: no counterpart).
    let mut row_counterparts: BTreeMap<Row, Vec<Option<Row>>> = BTreeMap::new();
    let mut notes = Vec::new();
    let mut panels: BTreeMap<String, BTreeMap<String, Vec<SeedResult>>> = BTreeMap::new();
    let mut order: Vec<Row> = Vec::new();
    let mut left_out = Vec::new();
    let mut runs: Vec<RunCurves> = Vec::new();
    // (panel, series, config without its seed, seed) -> (index in runs, run name).
    let mut seen: BTreeMap<(String, String, String, u64), (usize, String)> = BTreeMap::new();
    let mut total_steps = 0u64;
    for entry in entries {
        let Some(folder) = entry.folder else {
            left_out.push(format!("{}: not started", entry.name));
            continue;
        };
        let config = match crate::run::RunDir::open(&folder) {
            Ok((_, config)) => config,
            Err(e) => {
                left_out.push(format!("{}: {e}", entry.name));
                continue;
            }
        };
        let (total, settings) = (config.total_steps, &config.run);
        let read = read_episodes(&folder.join("metrics.csv"))
            .and_then(|episodes| Ok((episodes, read_evaluations(&folder.join("eval.csv"))?)));
        match read {
            Ok((episodes, mut evaluations)) => {
                // The step it trained to: its last episode, evaluation or checkpoint (a run that
                // stopped early, at its stop return or interrupted, ends before `total_steps`).
                let last = |e: &[(u64, f64)]| e.last().map_or(0, |&(step, _)| step);
                let checkpointed = crate::run::checkpoint::resume_step(&folder).unwrap_or(0);
                let trained = last(&episodes).max(last(&evaluations)).max(checkpointed).min(total);
                // Finished: trained (nearly) to its last step, or ended by reaching its stop return.
                let solved = evaluations.last().is_some_and(|&(_, v)| settings.stops_at(v));
                let finished = solved || trained as f64 >= FINISHED_SHARE * total as f64;
                carry_solved_policy_forward(&mut evaluations, settings, total);
                let counterpart = match &counterparts {
                    None => Some((entry.panel.clone(), entry.series.clone())),
                    Some(by_config) => {
                        let found = by_config.get(&config.identity()).cloned();
                        if found.is_none() {
                            notes.push(format!(
                                "{}: no run of suite {} has its config (the seed aside); no published number",
                                entry.name,
                                published_suite.as_deref().unwrap_or_default()
                            ));
                        }
                        found
                    }
                };
                row_counterparts.entry((entry.panel.clone(), entry.series.clone())).or_default().push(counterpart);
                if !order.iter().any(|(p, s)| *p == entry.panel && *s == entry.series) {
                    order.push((entry.panel.clone(), entry.series.clone()));
                }
                total_steps = total_steps.max(trained);
                // Two runs of one config and seed are one seed (the quick start's
                // single run and its `--seeds 1-3` both have seed 1): count the one that ran further.
                let key = (entry.panel.clone(), entry.series.clone(), config.identity(), config.seed);
                let reached = |e: &[(u64, f64)]| e.last().map_or(0, |&(step, _)| step);
                let name = entry.name;
                let run = RunCurves {
                    panel: entry.panel,
                    series: entry.series,
                    seed: config.seed,
                    trained,
                    finished,
                    episodes,
                    evaluations,
                };
                if let Some(&(earlier, ref earlier_name)) = seen.get(&key) {
                    let runs_earlier: &mut RunCurves = &mut runs[earlier];
                    let keep_new = reached(&run.episodes) > reached(&runs_earlier.episodes);
                    let (kept, dropped) = if keep_new { (&name, earlier_name) } else { (earlier_name, &name) };
                    notes.push(format!(
                        "{dropped} has the same config and seed ({}) as {kept}: one seed, counted once ({kept}, which ran further or came first)",
                        config.seed
                    ));
                    if keep_new {
                        *runs_earlier = run;
                        seen.insert(key, (earlier, name));
                    }
                    continue;
                }
                seen.insert(key, (runs.len(), name));
                runs.push(run);
            }
            Err(e) => left_out.push(format!("{}: {e}", entry.name)),
        }
    }
    if runs.is_empty() {
        bail!("no run of {} has readable metrics yet:\n  {}", dir.display(), left_out.join("\n  "));
    }
    let grid: Vec<u64> = (1..=GRID).map(|k| total_steps * k as u64 / GRID as u64).collect();
    let runs_used = runs.len();
    for RunCurves { panel, series, seed, trained, finished, episodes, evaluations } in runs {
        let curve = smoothed(&episodes);
        // The last tenth of the run's own steps: (900k, 1M] for a run of 1M.
        let late: Vec<f64> =
            episodes.iter().filter(|(s, _)| *s as f64 > 0.9 * trained as f64).map(|&(_, r)| r).collect();
        panels.entry(panel).or_default().entry(series).or_default().push(SeedResult {
            seed,
            finished,
            curve: on_grid(&curve, &grid, trained),
            max_average: max_full_window_average(&curve),
            last_tenth: if late.is_empty() { f64::NAN } else { mean(&late) },
            final_evaluation: evaluations.last().map_or(f64::NAN, |&(_, v)| v),
            evaluations,
        });
    }
    let out = dir.join("report");
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut files = Vec::new();
    // A row compares with a published number where all its runs have the same counterpart.
    let published_rows: BTreeMap<Row, &'static Published> = row_counterparts
        .into_iter()
        .filter_map(|(row, found)| {
            let suite = published_suite.as_deref()?;
            let first = found.first()?.as_ref()?;
            if found.iter().any(|f| f.as_ref() != Some(first)) {
                return None;
            }
            published(suite, &first.0, &first.1).map(|p| (row, p))
        })
        .collect();
    let (mut md, csv) = tables(&title, &order, &panels, &published_rows);
    let (tests_md, tests_csv) = comparisons(&order, &panels, &published_rows);
    md.push_str(&tests_md);
    md.push_str(&left_out_list(&left_out));
    for (name, text) in [("results.md", &md), ("results.csv", &csv), ("comparisons.csv", &tests_csv)] {
        let path = out.join(name);
        crate::run::atomic_write(&path, text.as_bytes())?;
        files.push(path);
    }

    let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
    let series_names = first_appearances(order.iter().map(|(_, s)| s));
    let panel_names = first_appearances(order.iter().map(|(p, _)| p));
    for kind in [CurveKind::Training, CurveKind::Evaluation] {
        let plot = Plot {
            title: &title,
            kind,
            panels: &panels,
            panel_names: &panel_names,
            series_names: &series_names,
            grid: &grid,
        };
        for (ext, scale) in [("png", options.dpi as f64 / 100.0), ("svg", 1.0)] {
            let path = out.join(format!("{}.{ext}", kind.file_stem()));
            let size = plot.size(scale);
            let drawn = if ext == "png" {
                plot.draw(BitMapBackend::new(&path, size).into_drawing_area(), scale)
            } else {
                plot.draw(SVGBackend::new(&path, size).into_drawing_area(), scale)
            };
            drawn.with_context(|| format!("drawing {}", path.display()))?;
            files.push(path);
        }
    }
    Ok(ReportSummary { files, left_out, notes, runs_used })
}

/// The runs under `dir`, grouped: (title, suite name for published rows, runs).
fn collect(dir: &Path, group_by: GroupBy) -> Result<(String, Option<String>, Vec<RunEntry>)> {
    let info_path = dir.join("sweep.json");
    if info_path.exists() {
        let text = std::fs::read_to_string(&info_path).with_context(|| format!("reading {}", info_path.display()))?;
        let info: SweepInfo =
            serde_json::from_str(&text).with_context(|| format!("{} is corrupt", info_path.display()))?;
        if info.grid_text.is_none() {
            let sweep = Sweep::open_source(dir, SweepSource::Suite { name: info.suite.clone(), quick: info.quick })?;
            let mut entries = Vec::new();
            for (i, spec) in sweep.runs.iter().enumerate() {
                let folder = match sweep.state(i)? {
                    RunState::NotStarted => None,
                    // A corrupt checkpoint still leaves the metrics readable; say so.
                    RunState::Corrupt(r, why) => {
                        crate::note!("note: {}: {why}", spec.name);
                        Some(r)
                    }
                    RunState::Finished(r) | RunState::Interrupted(r, _) | RunState::NoCheckpoint(r) => Some(r),
                };
                entries.push(RunEntry {
                    name: spec.name.clone(),
                    panel: spec.panel.clone(),
                    series: paper_name(&spec.series),
                    folder,
                });
            }
            let quick = if info.quick { " (quick form: short runs, one seed)" } else { "" };
            return Ok((
                format!("suite {}{quick}", info.suite),
                Some(info.suite.clone()).filter(|_| !info.quick),
                entries,
            ));
        }
        // A grid's runs are grouped by what differs, as any folder of runs.
        let name = Path::new(&info.suite).file_name().map_or(info.suite.clone(), |n| n.to_string_lossy().into());
        // In the grid's own order (its value lists as written), not the folders' names sorted as text.
        let folders: Vec<PathBuf> = info.runs.iter().flat_map(|run| run_folders(&dir.join("runs").join(run))).collect();
        let mut entries = grouped(&dir.join("runs"), &folders, group_by)?;
        for run in &info.runs {
            if run_folders(&dir.join("runs").join(run)).is_empty() {
                entries.push(RunEntry { name: run.clone(), panel: String::new(), series: String::new(), folder: None });
            }
        }
        return Ok((format!("grid {name}"), None, entries));
    }
    let folders = run_folders(dir);
    if folders.is_empty() {
        bail!("{} holds no run folders (folders with a config.toml) and is not a sweep folder", dir.display());
    }
    Ok((format!("runs in {}", dir.display()), None, grouped(dir, &folders, group_by)?))
}

/// Run folders (a config.toml in them) under `dir`, four levels deep at most, sorted.
fn run_folders(dir: &Path) -> Vec<PathBuf> {
    fn walk(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) {
        if dir.join("config.toml").is_file() {
            out.push(dir.to_path_buf());
            return;
        }
        if depth == 0 {
            return;
        }
        let Ok(entries) = std::fs::read_dir(dir) else { return };
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if entry.path().is_dir() && !name.starts_with('.') && name != "report" && name != "abandoned" {
                walk(&entry.path(), depth - 1, out);
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, 4, &mut out);
    out.sort();
    out
}

/// Runs grouped into panels by task and into series by the config keys that
/// differ between them (seed and run folder aside), or by the folder they sit in under `root`.
/// A run whose config.toml cannot be read or parsed joins no group: it comes
/// last, and the report leaves it out with the reason (reading it again).
fn grouped(root: &Path, all_folders: &[PathBuf], group_by: GroupBy) -> Result<Vec<RunEntry>> {
    let mut flat: Vec<BTreeMap<String, String>> = Vec::new();
    let mut folders = Vec::new();
    let mut unreadable = Vec::new();
    for folder in all_folders {
        // The resolved config: a key an older version did not write counts at its default.
        let parsed =
            crate::run::RunDir::open(folder).ok().and_then(|(_, config)| config.to_toml().parse::<toml::Value>().ok());
        let Some(value) = parsed else {
            unreadable.push(RunEntry {
                name: folder.display().to_string(),
                panel: String::new(),
                series: String::new(),
                folder: Some(folder.clone()),
            });
            continue;
        };
        let mut keys = BTreeMap::new();
        flatten("", &value, &mut keys);
        flat.push(keys);
        folders.push(folder.clone());
    }
    // A key counts for a run if it is a top-level one, the task's, or its own algorithm's section's
    // (a DDPG run's `vdfp.*` keys do not describe it); `run.*` is logging and places.
    let algo_of = |keys: &BTreeMap<String, String>| keys.get("algo").cloned().unwrap_or_else(|| "vdfp".into());
    let relevant = |key: &str, algo: &str| {
        key != "seed" && (!key.contains('.') || key.starts_with("env.") || key.starts_with(&format!("{algo}.")))
    };
    let all: std::collections::BTreeSet<&String> = flat.iter().flat_map(|k| k.keys()).collect();
    // Whether `key` takes more than one value among the runs `members` it counts for.
    let differs_among = |key: &String, members: &[usize]| {
        let mut values = members.iter().map(|&i| &flat[i]).filter(|f| relevant(key, &algo_of(f))).map(|f| f.get(key));
        let first = values.next();
        values.any(|v| Some(v) != first)
    };
    // A preset names its series ("VDFP (authors' code)"); the keys it sets are left out of the
    // label where a run has the value its own preset gives them.
    let preset_keys: Vec<String> = {
        let mut keys = BTreeMap::new();
        flatten("", &crate::config::authors_preset(), &mut keys);
        keys.into_keys().collect()
    };
    // Each (algorithm, preset) pair's defaults, resolved once.
    let mut preset_defaults: BTreeMap<(String, String), BTreeMap<String, String>> = BTreeMap::new();
    for keys in &flat {
        let Some(preset) = keys.get("preset") else { continue };
        preset_defaults.entry((algo_of(keys), preset.clone())).or_insert_with_key(|(algo, preset)| {
            let sets = [format!("algo=\"{algo}\""), format!("preset=\"{preset}\"")];
            let mut defaults = BTreeMap::new();
            if let Some(value) = crate::config::RunConfig::load(None, &sets)
                .ok()
                .and_then(|config| config.to_toml().parse::<toml::Value>().ok())
            {
                flatten("", &value, &mut defaults);
            }
            defaults
        });
    }
    let preset_default = |keys: &BTreeMap<String, String>, key: &str| -> Option<&String> {
        preset_defaults.get(&(algo_of(keys), keys.get("preset")?.clone()))?.get(key)
    };
    let label = |keys: &BTreeMap<String, String>, differing: &[&String]| -> Vec<String> {
        let algo = algo_of(keys);
        differing
            .iter()
            .filter(|k| relevant(k, &algo) && k.as_str() != "preset")
            .filter(|k| !preset_keys.contains(*k) || keys.get(k.as_str()) != preset_default(keys, k))
            .map(|k| format!("{k}={}", keys.get(*k).map_or("(unset)", String::as_str)))
            .collect()
    };
    // Panels: the task and the `env.*` keys that differ between any runs.
    let everyone: Vec<usize> = (0..flat.len()).collect();
    let env_keys: Vec<&String> = all
        .iter()
        .copied()
        .filter(|k| k.starts_with("env.") && *k != "env.task" && differs_among(k, &everyone))
        .collect();
    let panels: Vec<String> = flat
        .iter()
        .map(|keys| {
            let task = keys.get("env.task").cloned().unwrap_or_else(|| "task?".into());
            std::iter::once(task).chain(label(keys, &env_keys)).collect::<Vec<_>>().join(" ")
        })
        .collect();
    // Series: the other keys that differ within a panel (a task's own settings, such as
    // its window, differ between panels and label none).
    Ok(folders
        .iter()
        .zip(&flat)
        .enumerate()
        .map(|(i, (folder, keys))| {
            let members: Vec<usize> = (0..flat.len()).filter(|&j| panels[j] == panels[i]).collect();
            let series_keys: Vec<&String> = all
                .iter()
                .copied()
                .filter(|k| !k.starts_with("env.") && *k != "algo" && differs_among(k, &members))
                .collect();
            let mut algo = paper_name(keys.get("algo").map_or("vdfp", String::as_str));
            if keys.get("preset").is_some_and(|p| p == "authors") {
                algo.push_str(AUTHORS_MARK);
            }
            let others = label(keys, &series_keys);
            let parent = folder.parent().and_then(|p| p.strip_prefix(root).ok()).map(|p| p.display().to_string());
            let series = match (group_by, parent) {
                (GroupBy::Folder, Some(parent)) if !parent.is_empty() => parent,
                _ if others.is_empty() => algo,
                _ => format!("{algo} {}", others.join(", ")),
            };
            RunEntry {
                name: folder.display().to_string(),
                panel: panels[i].clone(),
                series,
                folder: Some(folder.clone()),
            }
        })
        .chain(unreadable)
        .collect())
}

fn flatten(prefix: &str, value: &toml::Value, out: &mut BTreeMap<String, String>) {
    match value {
        toml::Value::Table(table) => {
            for (k, v) in table {
                flatten(&if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") }, v, out);
            }
        }
        toml::Value::String(s) => {
            out.insert(prefix.to_string(), s.clone());
        }
        other => {
            out.insert(prefix.to_string(), other.to_string());
        }
    }
}

/// `results.md` and `results.csv`.
fn tables(
    title: &str,
    order: &[Row],
    panels: &BTreeMap<String, BTreeMap<String, Vec<SeedResult>>>,
    published: &BTreeMap<Row, &'static Published>,
) -> (String, String) {
    let mut md = format!(
        "# Results: {title}\n\n\
         Per series, over its seeds: the mean and the interquartile mean (IQM: the mean of the middle 50%), \
         each with a 95% confidence interval in brackets (percentile bootstrap, {RESAMPLES} resamples of the seeds; \
         none with one seed). Max average return: the best mean of 100 consecutive training episodes (full windows only). \
         Last 10%: the mean training return over the last 10% of steps. Last evaluation: the deterministic policy's \
         mean return at the last evaluation. \"no data\": no seed has the statistic yet. \
         {FEW_SEEDS_MARK} marks an interval over fewer than {MEANINGFUL_SEEDS} seeds, which is not meaningful (with 2 seeds it is just \
         [min, max]), as rliable warns.\n\n"
    );
    md.push_str("| panel | series | seeds | max average return: mean | max average return: IQM | last 10%: mean | last evaluation: mean | published | published figure |\n|---|---|---:|---:|---:|---:|---:|---:|---|\n");
    let mut csv = String::from(
        "panel,series,seeds,statistic,mean,mean_ci_low,mean_ci_high,iqm,iqm_ci_low,iqm_ci_high,published,published_metric\n",
    );
    let cell = |e: Option<Estimate>, seeds: usize| match e {
        None => "no data".to_string(),
        Some(Estimate { value, ci: None }) => format!("{value:.0}"),
        Some(Estimate { value, ci: Some((lo, hi)) }) => {
            let mark = if seeds < MEANINGFUL_SEEDS { FEW_SEEDS_MARK } else { "" };
            format!("{value:.0} [{lo:.0}, {hi:.0}]{mark}")
        }
    };
    for (panel, series) in order {
        let Some(seeds) = panels.get(panel).and_then(|p| p.get(series)) else { continue };
        let finite =
            |f: fn(&SeedResult) -> f64| -> Vec<f64> { seeds.iter().map(f).filter(|x| x.is_finite()).collect() };
        let stats = [
            ("max_average_return", finite(|r| r.max_average)),
            ("last_tenth_return", finite(|r| r.last_tenth)),
            ("last_evaluation", finite(|r| r.final_evaluation)),
        ];
        let published = published.get(&(panel.clone(), series.clone())).copied();
        let (pv, pm) = published.map_or((String::from("-"), ""), |&(_, _, _, v, m)| (format!("{v:.0}"), m));
        md.push_str(&format!(
            "| {panel} | {series} | {} | {} | {} | {} | {} | {pv} | {pm} |\n",
            seeds.len(),
            cell(bootstrap(&stats[0].1, mean), stats[0].1.len()),
            cell(bootstrap(&stats[0].1, interquartile_mean), stats[0].1.len()),
            cell(bootstrap(&stats[1].1, mean), stats[1].1.len()),
            cell(bootstrap(&stats[2].1, mean), stats[2].1.len()),
        ));
        let num = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.1}"));
        for (name, values) in &stats {
            let (m, iqm) = (bootstrap(values, mean), bootstrap(values, interquartile_mean));
            let parts = |e: Option<Estimate>| {
                [
                    num(e.map(|e| e.value)),
                    num(e.and_then(|e| e.ci).map(|c| c.0)),
                    num(e.and_then(|e| e.ci).map(|c| c.1)),
                ]
                .join(",")
            };
            csv.push_str(&format!(
                "{},{},{},{name},{},{},{},{pm}\n",
                csv_field(panel),
                csv_field(series),
                seeds.len(),
                parts(m),
                parts(iqm),
                published.map_or(String::new(), |p| p.3.to_string())
            ));
        }
    }
    (md, csv)
}

/// The list of runs left out, for the end of results.md.
fn left_out_list(left_out: &[String]) -> String {
    if left_out.is_empty() {
        return String::new();
    }
    let mut md = format!("\nLeft out ({}):\n\n", left_out.len());
    for l in left_out {
        md.push_str(&format!("- {l}\n"));
    }
    md
}

/// The tests a reader of the paper asks for, on each row's finished seeds'
/// last-10% returns (the paper's 1M figure): mean ± sd and its bootstrap
/// interval, Welch's t-test against the authors' five seeds where they
/// published them, and within each panel the paired permutation test that a
/// VDFP row is higher than each other row on the seeds both have.
/// Markdown for results.md, and `comparisons.csv`.
fn comparisons(
    order: &[Row],
    panels: &BTreeMap<String, BTreeMap<String, Vec<SeedResult>>>,
    published: &BTreeMap<Row, &'static Published>,
) -> (String, String) {
    let finished = |row: &Row| -> Vec<&SeedResult> {
        panels
            .get(&row.0)
            .and_then(|p| p.get(&row.1))
            .map_or(Vec::new(), |seeds| seeds.iter().filter(|r| r.finished && r.last_tenth.is_finite()).collect())
    };
    let mut md = format!(
        "\n## Tests\n\nOn each series' finished seeds (trained to at least {:.0}% of their steps, or ended by their stop return), \
         their mean training return over the last 10% of steps, the paper's figure at 1M. \
         Mean ± sd: over seeds (sd with n - 1). 95% CI: percentile bootstrap of the mean, {RESAMPLES} resamples. \
         Welch: Welch's two-sided t-test of our mean against the authors' five seeds' mean and sd, \
         where they published them (their -v1 runs; p < 0.05: the means differ).\n\n\
         | panel | series | finished seeds | mean ± sd | 95% CI | authors: mean ± sd (5 seeds) | Welch t | df | p |\n\
         |---|---|---:|---:|---:|---:|---:|---:|---:|\n",
        FINISHED_SHARE * 100.0
    );
    let mut csv = String::from("panel,series,test,against,seeds,value,sd,ci_low,ci_high,t,df,p,higher_in\n");
    for row in order {
        let values: Vec<f64> = finished(row).iter().map(|r| r.last_tenth).collect();
        let ours = Summary::of(&values);
        let estimate = crate::stats::bootstrap(&values, mean);
        let authors =
            published.get(row).and_then(|p| published_seeds(p.0, p.1, p.2)).map(|seeds| Summary::of(seeds.as_slice()));
        let test: Option<Welch> = authors.and_then(|a| welch(ours, a));
        let num = |v: f64, digits: usize| if v.is_finite() { format!("{v:.digits$}") } else { String::new() };
        let dash = |text: String| if text.is_empty() { "-".to_string() } else { text };
        let mark = if values.len() < MEANINGFUL_SEEDS && values.len() > 1 { FEW_SEEDS_MARK } else { "" };
        let ci = estimate.and_then(|e| e.ci);
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            row.0,
            row.1,
            values.len(),
            if values.is_empty() { "no data".into() } else { format!("{:.0} ± {}", ours.mean, dash(num(ours.sd, 0))) },
            ci.map_or("-".into(), |(lo, hi)| format!("[{lo:.0}, {hi:.0}]{mark}")),
            authors.map_or("-".into(), |a| format!("{:.0} ± {:.0}", a.mean, a.sd)),
            test.map_or("-".into(), |w| format!("{:.2}", w.t)),
            test.map_or("-".into(), |w| format!("{:.1}", w.df)),
            test.map_or("-".into(), |w| format!("{:.3}", w.p)),
        ));
        csv.push_str(&format!(
            "{},{},welch,authors,{},{},{},{},{},{},{},{},\n",
            csv_field(&row.0),
            csv_field(&row.1),
            values.len(),
            num(ours.mean, 1),
            num(ours.sd, 1),
            ci.map_or(String::new(), |c| num(c.0, 1)),
            ci.map_or(String::new(), |c| num(c.1, 1)),
            test.map_or(String::new(), |w| num(w.t, 4)),
            test.map_or(String::new(), |w| num(w.df, 2)),
            test.map_or(String::new(), |w| num(w.p, 4)),
        ));
    }
    // VDFP rows against every other row of their panel, seed by seed.
    let is_vdfp = |series: &str| paper_series(series) == "VDFP";
    let mut ordering = String::new();
    for a in order.iter().filter(|(_, s)| is_vdfp(s)) {
        for b in order.iter().filter(|(p, s)| *p == a.0 && !s.starts_with("VDFP")) {
            let theirs: BTreeMap<u64, f64> = finished(b).iter().map(|r| (r.seed, r.last_tenth)).collect();
            let pairs: Vec<(f64, f64)> =
                finished(a).iter().filter_map(|r| Some((r.last_tenth, *theirs.get(&r.seed)?))).collect();
            let Some(Paired { pairs: n, a_higher, mean_difference, p }) = paired_permutation(&pairs) else { continue };
            ordering.push_str(&format!(
                "| {} | {} | {} | {n} | {a_higher} of {n} | {mean_difference:.0} | {p:.3} |\n",
                a.0, a.1, b.1
            ));
            csv.push_str(&format!(
                "{},{},paired_permutation,{},{n},{mean_difference:.1},,,,,,{p:.4},{a_higher}\n",
                csv_field(&a.0),
                csv_field(&a.1),
                csv_field(&b.1)
            ));
        }
    }
    if !ordering.is_empty() {
        md.push_str(
            "\nOrdering: is VDFP higher than each baseline? The seeds both series finished are paired by seed, \
             and the one-sided p is the exact permutation test's (the share of the 2^n swaps within pairs whose \
             mean difference is at least the observed one; with 5 pairs the smallest possible p is 1/32 = 0.031).\n\n\
             | panel | VDFP series | baseline | pairs | VDFP higher | mean difference | p (VDFP higher) |\n\
             |---|---|---|---:|---:|---:|---:|\n",
        );
        md.push_str(&ordering);
    }
    (md, csv)
}

/// A CSV field, quoted where it holds a comma or a quote.
fn csv_field(text: &str) -> String {
    if text.contains([',', '"']) { format!("\"{}\"", text.replace('"', "\"\"")) } else { text.to_string() }
}

/// The distinct values, in the order they first appear.
fn first_appearances<'a>(values: impl Iterator<Item = &'a String>) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for v in values {
        if !out.contains(v) {
            out.push(v.clone());
        }
    }
    out
}

/// Colours a reader can tell apart, neighbours in a suite's order most of all
/// (Okabe-Ito's, reordered, with a purple and a grey).
const COLOURS: [RGBColor; 9] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(0, 0, 0),
    RGBColor(117, 112, 179),
    RGBColor(86, 180, 233),
    RGBColor(128, 128, 128),
];

#[derive(Clone, Copy, PartialEq)]
enum CurveKind {
    Training,
    Evaluation,
}

impl CurveKind {
    fn file_stem(self) -> &'static str {
        match self {
            CurveKind::Training => "training",
            CurveKind::Evaluation => "evaluation",
        }
    }

    fn y_label(self) -> &'static str {
        match self {
            CurveKind::Training => "average return (last 100 episodes)",
            CurveKind::Evaluation => "evaluation return",
        }
    }

    fn caption(self) -> [&'static str; 2] {
        let band = "Line: the mean over seeds (those still running, where some ended sooner); band: \u{b1} half a standard deviation over them.";
        match self {
            CurveKind::Training => ["Training episodes' returns, each averaged over the last 100 episodes.", band],
            CurveKind::Evaluation => ["The deterministic policy's mean return at each evaluation.", band],
        }
    }
}

/// Panel width and height, and the legend column's width, in pixels at scale 1.
const PANEL: (f64, f64) = (520.0, 390.0);
const LEGEND: f64 = 230.0;
const HEADER: f64 = 84.0;

/// A curve's point: (step, mean over seeds, half a standard deviation).
type BandPoint = (f64, f64, f64);

struct Plot<'a> {
    title: &'a str,
    kind: CurveKind,
    panels: &'a BTreeMap<String, BTreeMap<String, Vec<SeedResult>>>,
    panel_names: &'a [String],
    series_names: &'a [String],
    grid: &'a [u64],
}

impl Plot<'_> {
    fn cols(&self) -> usize {
        self.panel_names.len().clamp(1, if self.panel_names.len() > 4 { 4 } else { 2 })
    }

    /// The legend column's width at scale 1: room for the longest series name.
    fn legend_width(&self) -> f64 {
        let longest = self.series_names.iter().map(|s| s.chars().count()).max().unwrap_or(0);
        LEGEND.max(60.0 + 7.5 * longest as f64)
    }

    fn size(&self, scale: f64) -> (u32, u32) {
        let (cols, rows) = (self.cols(), self.panel_names.len().div_ceil(self.cols()));
        let w = PANEL.0 * cols as f64 + self.legend_width();
        let h = PANEL.1 * rows as f64 + HEADER;
        ((w * scale).round() as u32, (h * scale).round() as u32)
    }

    /// Each series' (index, points) in a panel.
    fn lines(&self, series: &BTreeMap<String, Vec<SeedResult>>) -> Vec<(usize, Vec<BandPoint>)> {
        let mut out = Vec::new();
        for (i, name) in self.series_names.iter().enumerate() {
            let Some(seeds) = series.get(name) else { continue };
            let mut by_step: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
            match self.kind {
                CurveKind::Training => {
                    for (k, &x) in self.grid.iter().enumerate() {
                        by_step.entry(x).or_default().extend(seeds.iter().filter_map(|r| r.curve[k]));
                    }
                }
                CurveKind::Evaluation => {
                    for r in seeds {
                        for &(step, v) in &r.evaluations {
                            by_step.entry(step).or_default().push(v);
                        }
                    }
                }
            }
            let pts: Vec<BandPoint> = by_step
                .into_iter()
                .filter(|(_, v)| !v.is_empty())
                .map(|(x, v)| {
                    let (m, h) = mean_half_std(&v);
                    (x as f64, m, h)
                })
                .collect();
            out.push((i, pts));
        }
        out
    }

    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>, scale: f64) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("{e:?}");
        let px = |v: f64| (v * scale).round() as i32;
        let font = |size: f64| ("sans-serif", size * scale);
        root.fill(&WHITE).map_err(err)?;
        let (header, body) = root.split_vertically(px(HEADER));
        let title = format!("{}: {}", self.title, self.kind.file_stem());
        header.draw(&Text::new(title, (px(16.0), px(10.0)), font(22.0))).map_err(err)?;
        for (i, line) in self.kind.caption().iter().enumerate() {
            header.draw(&Text::new(*line, (px(16.0), px(40.0 + 18.0 * i as f64)), font(13.0))).map_err(err)?;
        }
        let (plots, legend) = body.split_horizontally(body.dim_in_pixel().0 as i32 - px(self.legend_width()));
        // The legend, outside the panels: one entry per series, colour and dash as drawn.
        legend.draw(&Text::new("series", (px(10.0), px(14.0)), font(14.0))).map_err(err)?;
        for (i, name) in self.series_names.iter().enumerate() {
            let y = px(44.0 + 22.0 * i as f64);
            let style = COLOURS[i % COLOURS.len()].stroke_width(px(3.0).max(1) as u32);
            let segment = vec![(px(10.0), y), (px(40.0), y)];
            if i % 2 == 1 {
                legend.draw(&DashedPathElement::new(segment, px(6.0), px(4.0), style)).map_err(err)?;
            } else {
                legend.draw(&PathElement::new(segment, style)).map_err(err)?;
            }
            legend.draw(&Text::new(name.as_str(), (px(48.0), y - px(8.0)), font(13.0))).map_err(err)?;
        }
        let cols = self.cols();
        let rows = self.panel_names.len().div_ceil(cols);
        let areas = plots.split_evenly((rows, cols));
        for (panel, area) in self.panel_names.iter().zip(areas) {
            let lines = self.panels.get(panel).map(|s| self.lines(s)).unwrap_or_default();
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            for (_, pts) in &lines {
                for &(_, m, h) in pts {
                    lo = lo.min(m - h);
                    hi = hi.max(m + h);
                }
            }
            if !lo.is_finite() {
                let what = if self.kind == CurveKind::Evaluation { "no evaluations" } else { "no readable runs" };
                area.draw(&Text::new(format!("{panel}: {what}"), (px(20.0), px(40.0)), font(16.0))).map_err(err)?;
                continue;
            }
            let pad = ((hi - lo) * 0.05).max(1.0);
            let x_max = *self.grid.last().unwrap_or(&1) as f64;
            let mut chart = ChartBuilder::on(&area)
                .caption(panel, font(18.0))
                .margin(px(12.0))
                .x_label_area_size(px(40.0))
                .y_label_area_size(px(64.0))
                .build_cartesian_2d(0.0..x_max, (lo - pad)..(hi + pad))
                .map_err(err)?;
            chart
                .configure_mesh()
                .x_desc("environment steps")
                .y_desc(self.kind.y_label())
                .x_label_formatter(&|x| if x_max >= 1e5 { format!("{:.0}k", x / 1000.0) } else { format!("{x:.0}") })
                .y_label_formatter(&|y| format!("{y:.0}"))
                .label_style(font(12.0))
                .axis_desc_style(font(13.0))
                .light_line_style(WHITE.mix(0.0))
                .draw()
                .map_err(err)?;
            for (i, pts) in &lines {
                let colour = COLOURS[i % COLOURS.len()];
                if pts.len() > 1 {
                    let mut band: Vec<(f64, f64)> = pts.iter().map(|&(x, m, h)| (x, m + h)).collect();
                    band.extend(pts.iter().rev().map(|&(x, m, h)| (x, m - h)));
                    chart.draw_series(std::iter::once(Polygon::new(band, colour.mix(0.15).filled()))).map_err(err)?;
                }
                let style = colour.stroke_width(px(2.0).max(1) as u32);
                let points = pts.iter().map(|&(x, m, _)| (x, m));
                // Every other series dashed: lines that run together (PPO and A2C) stay apart.
                if i % 2 == 1 {
                    chart.draw_series(DashedLineSeries::new(points, px(6.0), px(4.0), style)).map_err(err)?;
                } else {
                    chart.draw_series(LineSeries::new(points, style)).map_err(err)?;
                }
                if pts.len() == 1 {
                    chart
                        .draw_series(pts.iter().map(|&(x, m, _)| Circle::new((x, m), px(3.0), style.filled())))
                        .map_err(err)?;
                }
            }
        }
        root.present().map_err(err)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_run_that_reached_its_stop_return_keeps_its_last_evaluation_to_the_end() {
        let settings =
            |stop_at_return| crate::config::RunSettings { stop_at_return, eval_every: 2000, ..Default::default() };
        let evals = vec![(2000, 40.0), (4000, 960.0)];
        let mut solved = evals.clone();
        carry_solved_policy_forward(&mut solved, &settings(Some(950.0)), 10_000);
        assert_eq!(solved, [(2000, 40.0), (4000, 960.0), (6000, 960.0), (8000, 960.0), (10_000, 960.0)]);
        // Below its stop return (ended at total_steps, or interrupted), or with none: as recorded.
        for stop in [Some(970.0), None] {
            let mut kept = evals.clone();
            carry_solved_policy_forward(&mut kept, &settings(stop), 10_000);
            assert_eq!(kept, evals);
        }
    }

    /// A run folder holding `config` and 120 one-step episodes of `level`.
    fn fake_run(folder: &Path, config: &crate::config::RunConfig, level: f64) {
        std::fs::create_dir_all(folder).unwrap();
        std::fs::write(folder.join("config.toml"), config.to_toml()).unwrap();
        let mut metrics = String::from("step,charts/episodic_return\n");
        for i in 1..=120u64 {
            metrics.push_str(&format!("{},{}\n", i * 1000, level + i as f64));
        }
        std::fs::write(folder.join("metrics.csv"), metrics).unwrap();
    }

    #[test]
    fn published_numbers_reach_runs_outside_a_sweep_by_their_config() {
        let dir = std::env::temp_dir().join(format!("vdfp-report-published-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let specs = crate::sweep::suite::suite("main", false).unwrap();
        let spec = |name: &str| specs.iter().find(|s| s.name == name).unwrap().config().unwrap();
        // Two seeds of the main figure's HalfCheetah VDFP, one of its DDPG, and a DDPG
        // with a setting the suite does not have (no counterpart).
        fake_run(&dir.join("vdfp/seed1"), &spec("HalfCheetah-v5__vdfp__seed1"), 4000.0);
        fake_run(&dir.join("vdfp/seed2"), &spec("HalfCheetah-v5__vdfp__seed2"), 5000.0);
        fake_run(&dir.join("ddpg/seed1"), &spec("HalfCheetah-v5__ddpg__seed1"), 6000.0);
        let mut tuned = spec("HalfCheetah-v5__ddpg__seed1");
        tuned.ddpg.lr_actor *= 3.0;
        fake_run(&dir.join("ddpg_tuned/seed1"), &tuned, 7000.0);
        let options = |published: Option<&str>| ReportOptions {
            dpi: 25,
            group_by: GroupBy::Folder,
            published: published.map(String::from),
        };
        let row = |md: &str, series: &str| {
            md.lines().find(|l| l.starts_with(&format!("| HalfCheetah-v5 | {series} |"))).unwrap().to_string()
        };
        // Without --published, a plain folder has no suite to compare with.
        report(&dir, &options(None)).unwrap();
        let md = std::fs::read_to_string(dir.join("report/results.md")).unwrap();
        assert!(row(&md, "vdfp").ends_with("| - |  |"), "{md}");
        let summary = report(&dir, &options(Some("main"))).unwrap();
        let md = std::fs::read_to_string(dir.join("report/results.md")).unwrap();
        assert!(row(&md, "vdfp").contains("| 5805 | mean training return over 900k-1M |"), "{md}");
        assert!(row(&md, "ddpg").contains("| 4595 |"), "{md}");
        assert!(row(&md, "ddpg_tuned").ends_with("| - |  |"), "{md}");
        assert_eq!(summary.notes.len(), 1, "{:?}", summary.notes);
        assert!(summary.notes[0].contains("ddpg_tuned"), "{:?}", summary.notes);
        let csv = std::fs::read_to_string(dir.join("report/results.csv")).unwrap();
        assert!(
            csv.lines().any(|l| l.starts_with("HalfCheetah-v5,vdfp,2,max_average_return,") && l.contains(",5805,"))
        );
        // The ablation suite's default is the same config: its own number, for its own statistic.
        report(&dir, &options(Some("ablation"))).unwrap();
        let md = std::fs::read_to_string(dir.join("report/results.md")).unwrap();
        assert!(row(&md, "vdfp").contains("| 5819 | max average return |"), "{md}");
        assert!(row(&md, "ddpg").ends_with("| - |  |"), "{md}");
        // A series whose runs have different counterparts compares with none.
        let mixed = dir.join("ddpg/seed9");
        fake_run(&mixed, &spec("HalfCheetah-v5__vdfp__seed3"), 4500.0);
        report(&dir, &options(Some("main"))).unwrap();
        let md = std::fs::read_to_string(dir.join("report/results.md")).unwrap();
        assert!(row(&md, "ddpg").ends_with("| - |  |"), "{md}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn max_average_counts_only_full_windows() {
        // A lucky first episode would win a running mean of one; it does not count.
        let mut eps: Vec<(u64, f64)> = vec![(10, 1000.0)];
        eps.extend((2..=150).map(|i| (i * 10, 1.0)));
        let best = max_full_window_average(&smoothed(&eps));
        assert!((best - (1000.0 + 99.0) / 100.0).abs() < 1e-9, "{best}");
        assert!(max_full_window_average(&smoothed(&eps[..99])).is_nan(), "99 episodes hold no full window");
    }

    #[test]
    fn smoothing_and_grid_sampling() {
        let eps: Vec<(u64, f64)> = (1..=250).map(|i| (i * 10, i as f64)).collect();
        let s = smoothed(&eps);
        assert_eq!(s[0], (10, 1.0));
        assert_eq!(s[99].1, 50.5);
        assert_eq!(s[249].1, (151..=250).sum::<u64>() as f64 / 100.0);
        let g = on_grid(&s, &[5, 10, 15, 2500], 2500);
        assert_eq!(g, vec![None, Some(1.0), Some(1.0), Some(s[249].1)]);
        // A run that trained to step 12 ends at the first grid step past it, not flat to the last.
        let g = on_grid(&s, &[5, 10, 15, 20], 12);
        assert_eq!(g, vec![None, Some(1.0), Some(1.0), None]);
        assert_eq!(mean_half_std(&[1.0, 3.0]), (2.0, 0.5));
    }

    fn seed(seed: u64, last_tenth: f64, finished: bool) -> SeedResult {
        SeedResult {
            seed,
            finished,
            curve: Vec::new(),
            evaluations: Vec::new(),
            max_average: f64::NAN,
            last_tenth,
            final_evaluation: f64::NAN,
        }
    }

    #[test]
    fn tests_use_finished_seeds_against_the_authors_and_pair_seeds_between_rows() {
        let panel = "HalfCheetah-v5".to_string();
        let (vdfp, ddpg) = ("VDFP (authors' code)".to_string(), "DDPG".to_string());
        let mut rows = BTreeMap::new();
        // Four finished seeds and one at 400k, which no test may use.
        rows.insert(
            vdfp.clone(),
            vec![
                seed(1, 4996.0, true),
                seed(2, 4500.0, true),
                seed(3, 4800.0, true),
                seed(4, 4732.0, true),
                seed(5, 9999.0, false),
            ],
        );
        // DDPG lacks seed 4: three pairs, and VDFP is higher on two.
        rows.insert(ddpg.clone(), vec![seed(1, 4000.0, true), seed(2, 4600.0, true), seed(3, 4700.0, true)]);
        let panels = BTreeMap::from([(panel.clone(), rows)]);
        let order = vec![(panel.clone(), vdfp.clone()), (panel.clone(), ddpg.clone())];
        let published_rows: BTreeMap<Row, &'static Published> =
            order.iter().map(|(p, s)| ((p.clone(), s.clone()), published("main", p, s).expect("published"))).collect();
        let (md, csv) = comparisons(&order, &panels, &published_rows);
        // scipy.stats.ttest_ind_from_stats against the authors' 6648, 5634, 4972, 6632, 5141: t = -2.818, p = 0.0405.
        let row = md.lines().find(|l| l.starts_with("| HalfCheetah-v5 | VDFP (authors' code) | 4 |")).expect(&md);
        assert!(row.contains("4757 ± 205") && row.contains("5805 ± 800") && row.contains("| -2.82 |"), "{row}");
        assert!(row.contains("| 0.040 |") && row.contains("(n<5)"), "{row}");
        // Differences +996, -100, +100 of 8 sign patterns: sums >= 996 are 1196, 996, 996 -> 3/8.
        let ordering = md.lines().find(|l| l.contains("| DDPG | 3 | 2 of 3 |")).expect(&md);
        assert!(ordering.contains("| 332 | 0.375 |"), "{ordering}");
        assert!(csv.contains("paired_permutation,DDPG,3,332.0,,,,,,0.3750,2"), "{csv}");
        assert!(!md.contains("9999") && !md.contains("NaN"), "{md}");
    }
}
