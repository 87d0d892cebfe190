//! `vdfp-gpu report DIR`: learning curves and tables of a finished or
//! partial sweep, like the paper's figures and tables.
//!
//! Curves: per run, the training episodes' returns smoothed over the last 100
//! episodes, sampled on a common step grid; per series, the mean over seeds
//! with a band of half a standard deviation. One panel per task (and delay),
//! one colour per series. Tables: max average return (the best 100-episode
//! average) and the mean return over the last 10% of steps, each mean +- half
//! std over seeds, with the authors' published numbers
//! (`shared/notes/reference.md`) beside ours where the rows match. Runs
//! whose metrics are missing or unreadable are listed and left out.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::sweep::{RunState, Sweep, SweepInfo};

/// The authors' published figures (their 5-seed means on the -v1 tasks):
/// (suite, panel, series, value, what it is).
const PUBLISHED: &[(&str, &str, &str, f64, &str)] = &[
    ("main", "HalfCheetah-v5", "vdfp", 5805.0, "mean training return over 900k-1M"),
    ("main", "HalfCheetah-v5", "ddpg", 4595.0, "mean training return over 900k-1M"),
    ("main", "HalfCheetah-v5", "ddsr", 4228.0, "mean training return over 900k-1M"),
    ("main", "HalfCheetah-v5", "ppo", 2377.0, "mean training return over 900k-1M"),
    ("main", "HalfCheetah-v5", "a2c", 196.0, "mean training return over 900k-1M"),
    ("main", "Walker2d-v5", "vdfp", 2382.0, "mean training return over 900k-1M"),
    ("main", "Walker2d-v5", "ddpg", 1163.0, "mean training return over 900k-1M"),
    ("main", "Walker2d-v5", "ddsr", 1245.0, "mean training return over 900k-1M"),
    ("main", "Walker2d-v5", "ppo", 1334.0, "mean training return over 900k-1M"),
    ("main", "Walker2d-v5", "a2c", 298.0, "mean training return over 900k-1M"),
    ("ablation", "HalfCheetah-v5", "VDFP", 5818.6, "max average return"),
    ("ablation", "HalfCheetah-v5", "VDFP_LSTM", 5197.0, "max average return"),
    ("ablation", "HalfCheetah-v5", "VDFP_MLP", 2029.0, "max average return"),
    ("ablation", "HalfCheetah-v5", "VDFP_Concat", 4541.7, "max average return"),
    ("ablation", "HalfCheetah-v5", "VDFP_ReLU", 5119.0, "max average return"),
    ("ablation", "HalfCheetah-v5", "beta=100", 4795.0, "max average return"),
    ("ablation", "HalfCheetah-v5", "beta=10", 3933.3, "max average return"),
    ("ablation", "HalfCheetah-v5", "c=inf", 4752.8, "max average return"),
    ("ablation", "HalfCheetah-v5", "c=0", 5712.6, "max average return"),
    ("delay1", "HalfCheetah-v5 d=16", "vdfp", 4793.0, "return at 1M"),
    ("delay1", "HalfCheetah-v5 d=32", "vdfp", 4567.0, "return at 1M"),
    ("delay1", "HalfCheetah-v5 d=64", "vdfp", 3604.0, "return at 1M"),
    ("delay1", "HalfCheetah-v5 d=128", "vdfp", 2409.0, "return at 1M"),
    ("delay1", "HalfCheetah-v5 d=16", "ddpg", 2556.0, "return at 1M"),
    ("delay1", "HalfCheetah-v5 d=32", "ddpg", 1533.0, "return at 1M"),
    ("delay1", "HalfCheetah-v5 d=64", "ddpg", 1160.0, "return at 1M"),
    ("delay1", "HalfCheetah-v5 d=128", "ddpg", 863.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=16", "vdfp", 1922.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=32", "vdfp", 1628.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=64", "vdfp", 1593.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=128", "vdfp", 541.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=16", "ddpg", 757.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=32", "ddpg", 585.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=64", "ddpg", 392.0, "return at 1M"),
    ("delay1", "Walker2d-v5 d=128", "ddpg", 309.0, "return at 1M"),
];

/// Episodes averaged by the smoothed curves (as the paper's plots).
const SMOOTHING: usize = 100;
/// Points of the common step grid.
const GRID: usize = 100;

/// One run's training episodes: (env step at its end, return).
pub fn read_episodes(path: &Path) -> std::result::Result<Vec<(u64, f64)>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().ok_or_else(|| format!("{}: empty", path.display()))?.split(',').collect();
    let col = |name: &str| {
        header.iter().position(|h| *h == name).ok_or_else(|| format!("{}: no {name} column", path.display()))
    };
    let (step_col, ret_col) = (col("step")?, col("charts/episodic_return")?);
    let mut out = Vec::new();
    for (n, line) in lines.enumerate() {
        let cells: Vec<&str> = line.split(',').collect();
        let parse = |c: usize| -> Option<f64> { cells.get(c)?.parse::<f64>().ok().filter(|v| v.is_finite()) };
        match (parse(step_col), parse(ret_col)) {
            (Some(s), Some(r)) => out.push((s as u64, r)),
            _ => return Err(format!("{}: line {} is not a step and a finite return: {line:?}", path.display(), n + 2)),
        }
    }
    if out.is_empty() {
        return Err(format!("{}: no episodes logged yet", path.display()));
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
fn on_grid(curve: &[(u64, f64)], grid: &[u64]) -> Vec<Option<f64>> {
    grid.iter().map(|&x| curve.iter().take_while(|(s, _)| *s <= x).last().map(|&(_, v)| v)).collect()
}

fn mean_half_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    (mean, 0.5 * std)
}

/// One seed's summary figures.
struct SeedResult {
    grid_values: Vec<Option<f64>>,
    max_average: f64,
    last_tenth: f64,
}

/// A series of a panel: its seeds.
#[derive(Default)]
struct Series {
    seeds: Vec<SeedResult>,
}

/// What `report` wrote and what it left out.
pub struct ReportSummary {
    pub files: Vec<PathBuf>,
    pub left_out: Vec<String>,
    pub runs_used: usize,
}

/// Writes `DIR/report/`: `curves.png`, `curves.svg`, `results.md`, `results.csv`.
pub fn report(dir: &Path) -> Result<ReportSummary> {
    let info_path = dir.join("sweep.json");
    let text = std::fs::read_to_string(&info_path)
        .with_context(|| format!("{} is not a sweep folder (no readable sweep.json)", dir.display()))?;
    let info: SweepInfo = serde_json::from_str(&text).with_context(|| format!("{} is corrupt", info_path.display()))?;
    let sweep = Sweep::open(dir, &info.suite, info.quick)?;
    let mut panels: BTreeMap<String, BTreeMap<String, Series>> = BTreeMap::new();
    let mut order: Vec<(String, String)> = Vec::new();
    let mut left_out = Vec::new();
    let mut total_steps = 0u64;
    for (i, spec) in sweep.runs.iter().enumerate() {
        let total = spec.config()?.total_steps;
        total_steps = total_steps.max(total);
        if !order.iter().any(|(p, s)| *p == spec.panel && *s == spec.series) {
            order.push((spec.panel.clone(), spec.series.clone()));
        }
        let run = match sweep.state(i)? {
            RunState::NotStarted => {
                left_out.push(format!("{}: not started", spec.name));
                continue;
            }
            // A corrupt checkpoint still leaves the metrics readable; say so.
            RunState::Corrupt(r, why) => {
                eprintln!("note: {}: {why}", spec.name);
                r
            }
            RunState::Finished(r) | RunState::Interrupted(r, _) | RunState::NoCheckpoint(r) => r,
        };
        let episodes = match read_episodes(&run.join("metrics.csv")) {
            Ok(e) => e,
            Err(e) => {
                left_out.push(format!("{}: {e}", spec.name));
                continue;
            }
        };
        let curve = smoothed(&episodes);
        let grid: Vec<u64> = (1..=GRID).map(|k| total * k as u64 / GRID as u64).collect();
        let late: Vec<f64> = episodes.iter().filter(|(s, _)| *s as f64 > 0.9 * total as f64).map(|&(_, r)| r).collect();
        let last_tenth = if late.is_empty() { f64::NAN } else { late.iter().sum::<f64>() / late.len() as f64 };
        let max_average = max_full_window_average(&curve);
        panels.entry(spec.panel.clone()).or_default().entry(spec.series.clone()).or_default().seeds.push(SeedResult {
            grid_values: on_grid(&curve, &grid),
            max_average,
            last_tenth,
        });
    }
    let runs_used: usize = panels.values().flat_map(|p| p.values()).map(|s| s.seeds.len()).sum();
    if runs_used == 0 {
        bail!("no run of {} has readable metrics yet:\n  {}", dir.display(), left_out.join("\n  "));
    }
    let out = dir.join("report");
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut files = Vec::new();

    // Tables.
    let mut md = format!(
        "# Suite `{}`{}\n\nMean +- half a standard deviation over seeds. Max average return: the best mean of 100 consecutive training episodes (full windows only). Last 10%: the mean training return over the last 10% of steps. \"no data\": no seed has the statistic yet.\n\n",
        info.suite,
        if info.quick { " (quick form: short runs, one seed; not comparable with the published numbers)" } else { "" }
    );
    md.push_str("| panel | series | seeds | max average return | last 10% | published | published figure |\n|---|---|---:|---:|---:|---:|---|\n");
    let mut csv = String::from(
        "panel,series,seeds,max_average_return,max_average_return_half_std,last_tenth_return,last_tenth_return_half_std,published,published_metric\n",
    );
    for (panel, series) in &order {
        let Some(s) = panels.get(panel).and_then(|p| p.get(series)) else { continue };
        let finite = |v: Vec<f64>| -> Vec<f64> { v.into_iter().filter(|x| x.is_finite()).collect() };
        let maxes = finite(s.seeds.iter().map(|r| r.max_average).collect());
        let (mx, mx_h) = if maxes.is_empty() { (f64::NAN, f64::NAN) } else { mean_half_std(&maxes) };
        let lasts = finite(s.seeds.iter().map(|r| r.last_tenth).collect());
        let (lt, lt_h) = if lasts.is_empty() { (f64::NAN, f64::NAN) } else { mean_half_std(&lasts) };
        // "no data" rather than NaN where no seed has the statistic yet.
        let cell = |m: f64, h: f64| if m.is_finite() { format!("{m:.0} +- {h:.0}") } else { "no data".to_string() };
        let published = PUBLISHED.iter().find(|(su, p, se, _, _)| *su == info.suite && p == panel && se == series);
        let (pv, pm) = published.map_or((String::from("-"), ""), |&(_, _, _, v, m)| (format!("{v:.0}"), m));
        md.push_str(&format!(
            "| {panel} | {series} | {} | {} | {} | {pv} | {pm} |\n",
            s.seeds.len(),
            cell(mx, mx_h),
            cell(lt, lt_h)
        ));
        // Empty CSV cells where there is no data.
        let num = |v: f64| if v.is_finite() { format!("{v:.1}") } else { String::new() };
        csv.push_str(&format!(
            "{panel},{series},{},{},{},{},{},{},{pm}\n",
            s.seeds.len(),
            num(mx),
            num(mx_h),
            num(lt),
            num(lt_h),
            published.map_or(String::new(), |p| p.3.to_string())
        ));
    }
    if !left_out.is_empty() {
        md.push_str(&format!("\nLeft out ({}):\n\n", left_out.len()));
        for l in &left_out {
            md.push_str(&format!("- {l}\n"));
        }
    }
    for (name, text) in [("results.md", &md), ("results.csv", &csv)] {
        let path = out.join(name);
        crate::run::atomic_write(&path, text.as_bytes())?;
        files.push(path);
    }

    // Curves.
    let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular());
    let series_names = first_appearances(order.iter().map(|(_, s)| s));
    let panel_names = first_appearances(order.iter().map(|(p, _)| p));
    let cols = panel_names.len().min(if panel_names.len() > 4 { 4 } else { 2 });
    let rows = panel_names.len().div_ceil(cols);
    let size = (560 * cols as u32, 420 * rows as u32 + 40);
    let grid: Vec<u64> = (1..=GRID).map(|k| total_steps * k as u64 / GRID as u64).collect();
    let plot = Plot {
        title: format!("suite {}{}", info.suite, if info.quick { " (quick)" } else { "" }),
        panels: &panels,
        panel_names: &panel_names,
        series_names: &series_names,
        grid: &grid,
        cols,
    };
    let png = out.join("curves.png");
    plot.draw(BitMapBackend::new(&png, size).into_drawing_area())
        .with_context(|| format!("drawing {}", png.display()))?;
    let svg = out.join("curves.svg");
    plot.draw(SVGBackend::new(&svg, size).into_drawing_area()).with_context(|| format!("drawing {}", svg.display()))?;
    files.push(png);
    files.push(svg);
    Ok(ReportSummary { files, left_out, runs_used })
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

struct Plot<'a> {
    title: String,
    panels: &'a BTreeMap<String, BTreeMap<String, Series>>,
    panel_names: &'a [String],
    series_names: &'a [String],
    grid: &'a [u64],
    cols: usize,
}

impl Plot<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()>
    where
        DB::ErrorType: 'static,
    {
        let err = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("{e:?}");
        root.fill(&WHITE).map_err(err)?;
        let root = root.titled(&self.title, ("sans-serif", 24)).map_err(err)?;
        let rows = self.panel_names.len().div_ceil(self.cols);
        let areas = root.split_evenly((rows, self.cols));
        for (panel, area) in self.panel_names.iter().zip(areas) {
            let Some(series) = self.panels.get(panel) else {
                area.draw(&Text::new(format!("{panel}: no readable runs"), (20, 40), ("sans-serif", 16)))
                    .map_err(err)?;
                continue;
            };
            // Mean and half-std band per grid point, over the seeds that have a value there.
            let mut lines = Vec::new();
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            // In the suite's order (the legend's order too).
            for (name, s) in self.series_names.iter().filter_map(|n| series.get_key_value(n)) {
                let mut pts = Vec::new();
                for (k, &x) in self.grid.iter().enumerate() {
                    let vals: Vec<f64> = s.seeds.iter().filter_map(|r| r.grid_values[k]).collect();
                    if vals.is_empty() {
                        continue;
                    }
                    let (m, h) = mean_half_std(&vals);
                    lo = lo.min(m - h);
                    hi = hi.max(m + h);
                    pts.push((x as f64, m, h));
                }
                lines.push((name, pts));
            }
            if !lo.is_finite() {
                lo = 0.0;
                hi = 1.0;
            }
            let pad = ((hi - lo) * 0.05).max(1.0);
            let x_max = *self.grid.last().unwrap_or(&1) as f64;
            let mut chart = ChartBuilder::on(&area)
                .caption(panel, ("sans-serif", 20))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(64)
                .build_cartesian_2d(0.0..x_max, (lo - pad)..(hi + pad))
                .map_err(err)?;
            chart
                .configure_mesh()
                .x_desc("environment steps")
                .y_desc("average return (last 100 episodes)")
                .x_label_formatter(&|x| if x_max >= 1e5 { format!("{:.0}k", x / 1000.0) } else { format!("{x:.0}") })
                .label_style(("sans-serif", 13))
                .axis_desc_style(("sans-serif", 14))
                .light_line_style(WHITE.mix(0.0))
                .draw()
                .map_err(err)?;
            for (name, pts) in &lines {
                let i = self.series_names.iter().position(|n| n == *name).unwrap_or(0);
                let colour = COLOURS[i % COLOURS.len()];
                if pts.len() > 1 {
                    let mut band: Vec<(f64, f64)> = pts.iter().map(|&(x, m, h)| (x, m + h)).collect();
                    band.extend(pts.iter().rev().map(|&(x, m, h)| (x, m - h)));
                    chart.draw_series(std::iter::once(Polygon::new(band, colour.mix(0.18).filled()))).map_err(err)?;
                }
                chart
                    .draw_series(LineSeries::new(pts.iter().map(|&(x, m, _)| (x, m)), colour.stroke_width(2)))
                    .map_err(err)?
                    .label(name.as_str())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(3)));
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperLeft)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK.mix(0.3))
                .label_font(("sans-serif", 13))
                .draw()
                .map_err(err)?;
        }
        root.present().map_err(err)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let g = on_grid(&s, &[5, 10, 15, 2500]);
        assert_eq!(g, vec![None, Some(1.0), Some(1.0), Some(s[249].1)]);
        assert_eq!(mean_half_std(&[1.0, 3.0]), (2.0, 0.5));
    }
}
