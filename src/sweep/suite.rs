//! The paper's experiments as named suites: each is a list of runs (a base
//! config from `configs/`, `--set` overrides, a seed), labelled by the panel
//! it is plotted in (task, and delay) and its series (algorithm or variant).
//! `--quick` keeps one seed and shrinks every schedule so a suite finishes in
//! minutes on a laptop.

use crate::config::RunConfig;

/// Suite names, for `vdfp-gpu sweep SUITE`.
pub const SUITES: [&str; 5] = ["main", "ablation", "delay1", "delay2", "smoke"];

/// One run of a suite.
#[derive(Clone, Debug, PartialEq)]
pub struct RunSpec {
    /// Unique inside the suite; also the run's folder name.
    pub name: String,
    /// The plot panel and table block (task, and the delay where there is one).
    pub panel: String,
    /// The series inside the panel (algorithm or ablation variant).
    pub series: String,
    pub seed: u64,
    /// The base config's name (a file under configs/, or a grid's base path) and text.
    pub base: (String, String),
    pub sets: Vec<String>,
}

impl RunSpec {
    /// The run's full config, as `vdfp-gpu train` would resolve it.
    pub fn config(&self) -> Result<RunConfig, crate::config::ConfigError> {
        RunConfig::load(Some((&self.base.0, &self.base.1)), &self.sets)
    }
}

macro_rules! configs {
    ($($name:literal),* $(,)?) => {
        /// The configs suites build on, embedded.
        const CONFIGS: &[(&str, &str)] = &[$(($name, include_str!(concat!("../../configs/", $name)))),*];
    };
}

configs!(
    "halfcheetah.toml",
    "walker2d.toml",
    "tiny.toml",
    "halfcheetah_delay1_d16.toml",
    "halfcheetah_delay1_d32.toml",
    "halfcheetah_delay1_d64.toml",
    "halfcheetah_delay1_d128.toml",
    "walker2d_delay1_d16.toml",
    "walker2d_delay1_d32.toml",
    "walker2d_delay1_d64.toml",
    "walker2d_delay1_d128.toml",
    "halfcheetah_delay2_d16.toml",
    "halfcheetah_delay2_d32.toml",
    "halfcheetah_delay2_d64.toml",
    "halfcheetah_delay2_d128.toml",
    "walker2d_delay2_d16.toml",
    "walker2d_delay2_d32.toml",
    "walker2d_delay2_d64.toml",
    "walker2d_delay2_d128.toml",
);

fn base(name: &str) -> (String, String) {
    let (name, text) = CONFIGS.iter().find(|(n, _)| *n == name).unwrap_or_else(|| panic!("{name} is embedded"));
    (name.to_string(), text.to_string())
}

/// Settings that shrink a run to a quick look: few steps, short random and
/// collection phases, frequent evaluation and checkpoints.
fn quick_sets(steps: u64) -> Vec<String> {
    [
        format!("total_steps={steps}"),
        "vdfp.collect_steps=500".into(),
        "vdfp.pretrain_until=1000".into(),
        "vdfp.replay_windows=20000".into(),
        "ddpg.random_steps=500".into(),
        "ddsr.random_steps=500".into(),
        "td3.random_steps=500".into(),
        "sac.random_steps=500".into(),
        format!("run.eval_every={}", steps / 3),
        "run.eval_episodes=2".into(),
        format!("run.checkpoint_every={}", steps / 3),
        "run.log_every=250".into(),
    ]
    .into()
}

/// A suite series: its label and its overrides.
type Series = (&'static str, &'static [&'static str]);

/// The main figure's series, in groups in the order they joined the suite:
/// each group's runs (both tasks, every seed) come after the earlier
/// groups', so a run's `--index` never changes when a series is added.
/// `_authors` series run an algorithm as the VDFP authors' code ran it
/// (`preset = "authors"`).
pub const MAIN_SERIES: [&[Series]; 3] = [
    &[
        ("vdfp", &["algo=\"vdfp\""]),
        ("ddpg", &["algo=\"ddpg\""]),
        ("ddsr", &["algo=\"ddsr\""]),
        ("ppo", &["algo=\"ppo\""]),
        ("a2c", &["algo=\"a2c\""]),
        ("td3", &["algo=\"td3\""]),
        ("sac", &["algo=\"sac\""]),
    ],
    &[("vdfp_authors", &["algo=\"vdfp\"", "preset=\"authors\""])],
    &[
        ("ddpg_authors", &["algo=\"ddpg\"", "preset=\"authors\""]),
        ("ppo_authors", &["algo=\"ppo\"", "preset=\"authors\""]),
        ("a2c_authors", &["algo=\"a2c\"", "preset=\"authors\""]),
    ],
];

const DELAY_ALGOS: [&str; 4] = ["vdfp", "ddpg", "ppo", "ddsr"];

/// The ablation table's rows: (label, overrides).
pub const ABLATIONS: [(&str, &[&str]); 9] = [
    ("VDFP", &[]),
    // As the authors' LSTM variant: no dropout (and the LSTM stops at each window's true length).
    ("VDFP_LSTM", &["vdfp.representation=\"lstm\"", "vdfp.dropout=false"]),
    ("VDFP_MLP", &["vdfp.predictor=\"mlp\""]),
    ("VDFP_Concat", &["vdfp.conditioning=\"concat\""]),
    ("VDFP_ReLU", &["vdfp.return_hidden=50"]),
    ("beta=100", &["vdfp.kl_weight=100"]),
    ("beta=10", &["vdfp.kl_weight=10"]),
    ("c=inf", &["vdfp.generative_noise_clip=inf"]),
    ("c=0", &["vdfp.generative_noise_clip=0"]),
];

/// The runs of `suite` (full or quick).
pub fn suite(name: &str, quick: bool) -> Result<Vec<RunSpec>, String> {
    let seeds: Vec<u64> = if quick { vec![1] } else { (1..=5).collect() };
    let full = |steps: u64| vec![format!("total_steps={steps}")];
    let schedule = |steps: u64| if quick { quick_sets(steps) } else { full(steps) };
    let mut runs = Vec::new();
    let mut add = |panel: String, series: &str, config: &str, extra: &[String], seed: u64, schedule: &[String]| {
        let mut sets = schedule.to_vec();
        sets.extend_from_slice(extra);
        sets.push(format!("seed={seed}"));
        let name = format!("{}__{}__seed{seed}", panel.replace(' ', "_"), series.replace(['=', '.'], "_"));
        runs.push(RunSpec { name, panel, series: series.to_string(), seed, base: base(config), sets });
    };
    match name {
        "main" => {
            for group in MAIN_SERIES {
                for (task, config) in [("HalfCheetah-v5", "halfcheetah.toml"), ("Walker2d-v5", "walker2d.toml")] {
                    for (series, sets) in group {
                        let extra: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
                        for &seed in &seeds {
                            add(
                                task.into(),
                                series,
                                config,
                                &extra,
                                seed,
                                &schedule(if quick { 3_000 } else { 1_000_000 }),
                            );
                        }
                    }
                }
            }
        }
        "ablation" => {
            for (label, sets) in ABLATIONS {
                let extra: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
                for &seed in &seeds {
                    add(
                        "HalfCheetah-v5".into(),
                        label,
                        "halfcheetah.toml",
                        &extra,
                        seed,
                        &schedule(if quick { 3_000 } else { 1_000_000 }),
                    );
                }
            }
        }
        "delay1" | "delay2" => {
            for (task, file) in [("HalfCheetah-v5", "halfcheetah"), ("Walker2d-v5", "walker2d")] {
                for d in [16, 32, 64, 128] {
                    let config = format!("{file}_{name}_d{d}.toml");
                    for algo in DELAY_ALGOS {
                        for &seed in &seeds {
                            add(
                                format!("{task} d={d}"),
                                algo,
                                &config,
                                &[format!("algo=\"{algo}\"")],
                                seed,
                                &schedule(if quick { 3_000 } else { 1_000_000 }),
                            );
                        }
                    }
                }
            }
        }
        "smoke" => {
            // The smallest sweep (tests and the Slurm check in CI): two algorithms, two seeds, 400 steps.
            for algo in ["ddpg", "ppo"] {
                for seed in [1, 2] {
                    let extra = vec![
                        format!("algo=\"{algo}\""),
                        "ddpg.random_steps=100".into(),
                        "ppo.min_steps_per_update=256".into(),
                    ];
                    add(
                        "InvertedPendulum-v5".into(),
                        algo,
                        "tiny.toml",
                        &extra,
                        seed,
                        &[if quick { "total_steps=300".into() } else { "total_steps=400".into() }],
                    );
                }
            }
        }
        other => return Err(format!("unknown suite {other:?}; suites: {}", SUITES.join(", "))),
    }
    Ok(runs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_run_of_every_suite_resolves_to_a_valid_config() {
        for name in SUITES {
            for quick in [false, true] {
                let runs = suite(name, quick).unwrap();
                assert!(!runs.is_empty());
                let mut names: Vec<&str> = runs.iter().map(|r| r.name.as_str()).collect();
                names.sort();
                names.dedup();
                assert_eq!(names.len(), runs.len(), "{name}: run names are unique");
                for r in &runs {
                    let c = r.config().unwrap_or_else(|e| panic!("{name} {}: {e}", r.name));
                    assert_eq!(c.seed, r.seed);
                }
            }
        }
    }

    #[test]
    fn suites_mirror_the_paper() {
        let main = suite("main", false).unwrap();
        assert_eq!(main.len(), 2 * 11 * 5);
        // The indices RESULTS.md's commands name stay put as series are added.
        for (index, name) in [
            (0, "HalfCheetah-v5__vdfp__seed1"),
            (5, "HalfCheetah-v5__ddpg__seed1"),
            (35, "Walker2d-v5__vdfp__seed1"),
            (65, "Walker2d-v5__sac__seed1"),
            (70, "HalfCheetah-v5__vdfp_authors__seed1"),
            (75, "Walker2d-v5__vdfp_authors__seed1"),
            (80, "HalfCheetah-v5__ddpg_authors__seed1"),
            (85, "HalfCheetah-v5__ppo_authors__seed1"),
            (90, "HalfCheetah-v5__a2c_authors__seed1"),
            (95, "Walker2d-v5__ddpg_authors__seed1"),
            (109, "Walker2d-v5__a2c_authors__seed5"),
        ] {
            assert_eq!(main[index].name, name);
        }
        // The authors' arm differs from the standard VDFP only in the preset's keys.
        let of = |series: &str| main.iter().find(|r| r.series == series && r.seed == 1).unwrap().config().unwrap();
        let (standard, authors) = (of("vdfp"), of("vdfp_authors"));
        assert_eq!(standard.vdfp.actor_batch, crate::algo::config::vdfp::ActorBatch::Shared);
        assert_eq!(authors.vdfp.actor_batch, crate::algo::config::vdfp::ActorBatch::Separate);
        assert!(standard.vdfp.dropout && !authors.vdfp.dropout);
        assert_eq!(authors.algo, "vdfp");
        let d1 = suite("delay1", false).unwrap();
        assert_eq!(d1.len(), 2 * 4 * 4 * 5);
        // Window 256 except HalfCheetah with d <= 32, as the paper ran it.
        for r in d1.iter().filter(|r| r.series == "vdfp") {
            let c = r.config().unwrap();
            let want = if r.panel.starts_with("HalfCheetah") && (r.panel.ends_with("=16") || r.panel.ends_with("=32")) {
                64
            } else {
                256
            };
            assert_eq!(c.vdfp.window, want, "{}", r.name);
            assert!(c.env.delay.to_string().starts_with("sum:"), "{}", r.name);
        }
        assert!(
            suite("delay2", true).unwrap().iter().all(|r| r
                .config()
                .unwrap()
                .env
                .delay
                .to_string()
                .starts_with("lag:"))
        );
        assert!(suite("nope", false).unwrap_err().contains("main, ablation"));
        let lstm = suite("ablation", false).unwrap().into_iter().find(|r| r.series == "VDFP_LSTM").unwrap();
        let c = lstm.config().unwrap();
        assert!(!c.vdfp.dropout, "the authors' LSTM variant has no dropout");
    }
}
