//! Run configuration: one TOML document with documented defaults (the
//! paper's settings), so `vdfp-gpu train` needs no file. A file given with
//! `--config` and `--set key=value` overrides are merged over the defaults,
//! in that order; every key is checked against the known ones first, so a
//! misspelt key is an error that names the nearest valid key.

use serde::{Deserialize, Serialize};
use toml::Value;

use crate::algo::config::{DdpgConfig, DdsrConfig, PolicyGradientConfig, SacConfig, Td3Config, VdfpConfig};
use crate::env::{RewardDelay, TaskKind, TaskOverrides, TaskParams};

/// Algorithms `algo` may name.
pub const ALGORITHMS: [&str; 7] = ["vdfp", "ddpg", "ddsr", "ppo", "a2c", "td3", "sac"];

/// The embedded default: VDFP on HalfCheetah-v5 with the paper's settings.
pub const DEFAULT_CONFIG: &str = include_str!("../configs/default.toml");

/// Everything a run needs to know.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Algorithm: vdfp, ddpg, ddsr, td3, sac, ppo or a2c; its own section holds its settings.
    pub algo: String,
    /// `standard` (the paper's text and each algorithm's usual form) or
    /// `authors` (the settings in which the VDFP authors' code differs:
    /// [`authors_preset`]). A preset only changes defaults: any key a config
    /// file or `--set` gives explicitly wins over it.
    pub preset: Preset,
    /// The run's seed: network initialisation, exploration, batches and the task's start states all
    /// derive from it.
    pub seed: u64,
    /// Seeds to train at once in one process (`train --seeds`); empty: one
    /// run of `seed`. Left out of a run's own `config.toml`.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub seeds: Vec<u64>,
    /// Env steps in all, collection and pre-training included (at least 1).
    pub total_steps: u64,
    pub env: EnvConfig,
    pub vdfp: VdfpConfig,
    pub ddpg: DdpgConfig,
    pub ddsr: DdsrConfig,
    pub td3: Td3Config,
    pub sac: SacConfig,
    pub ppo: PolicyGradientConfig,
    pub a2c: PolicyGradientConfig,
    pub run: RunSettings,
}

/// Which defaults a run starts from (the `preset` key).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// The paper's text, and the baselines in their usual form.
    #[default]
    Standard,
    /// What the authors' public code (`bluecontra/AAAI2021-VDFP`) actually
    /// ran, where it differs from the paper's text: see [`authors_preset`].
    Authors,
}

impl Preset {
    const NAMES: [&'static str; 2] = ["standard", "authors"];

    fn from_name(name: &str) -> Option<Self> {
        match name {
            "standard" => Some(Preset::Standard),
            "authors" => Some(Preset::Authors),
            _ => None,
        }
    }

    /// The keys this preset sets, as a layer laid over the defaults and
    /// under the user's own keys.
    fn layer(self) -> Value {
        match self {
            Preset::Standard => Value::Table(toml::Table::new()),
            Preset::Authors => authors_preset(),
        }
    }
}

/// `preset = "authors"`: the settings in which the authors' code differs
/// from the paper's text (or from the standard algorithm), one section per
/// algorithm; only the run's own algorithm's section matters. Each is an
/// ordinary key, documented where it is declared.
///
/// VDFP: the actor draws its own batch (`train_actor` samples its own
/// indices, where Algorithm 1 uses one mini-batch per step), and no dropout
/// (`tf.layers.dropout` is called without `training=True`, so it never
/// fires, where the paper applies dropout 0.2).
///
/// DDPG: the target networks start from their own random weights (the code
/// never copies the online ones into them; tau = 1e-3 soft updates bring
/// them closer), and each update trains the actor before the critic.
///
/// PPO and A2C: the log-variance starts at -1 (log std -0.5, std 0.61) and
/// is the sum of 13 copies of one parameter (`logvar_speed = (10 * 64) //
/// 48`), so under Adam it moves 13 times as fast (`log_std_lr_scale =
/// 6.5`); the policy steps on the whole rollout's gradient (PPO 10 times per
/// update, A2C once: its epoch count is unused); the sampled action is
/// stored clipped to [-1, 1]; and the observation carries the time feature
/// t / 1000 (see [`RunConfig::task`]). PPO's value network fits Monte-Carlo
/// returns on the current and the previous rollout; A2C's fits the current
/// rollout, and the visible A2C code does not show its targets, so they stay
/// the standard GAE returns.
pub fn authors_preset() -> Value {
    let text = r#"
[vdfp]
actor_batch = "separate"
dropout = false
[ddpg]
target_init = "independent"
update_order = "actor_first"
[ppo]
initial_log_std = -0.5
log_std_lr_scale = 6.5
actor_update = "full_batch"
store_clipped_actions = true
value_target = "monte_carlo"
critic_previous_rollout = true
[a2c]
initial_log_std = -0.5
log_std_lr_scale = 6.5
actor_update = "full_batch"
actor_epochs = 1
store_clipped_actions = true
"#;
    Value::Table(text.parse::<toml::Table>().expect("the authors' preset is valid TOML"))
}

/// Which task, its settings and the reward delay.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    /// The Gymnasium v5 task: HalfCheetah-v5, Walker2d-v5, Hopper-v5, InvertedPendulum-v5 or
    /// InvertedDoublePendulum-v5.
    pub task: String,
    /// `none`, `sum:D` (setting 1) or `lag:D` (setting 2).
    pub delay: RewardDelay,
    /// Gymnasium's keyword arguments; `time_feature` defaults to on for VDFP.
    pub params: TaskOverrides,
}

/// Logging, evaluation and checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSettings {
    /// Parent folder of run folders (relative to the working directory); each run makes
    /// `DIR/<task>__<algo>__<seed>__<time>`.
    pub dir: String,
    /// Evaluate the deterministic policy every this many env steps (0: never).
    pub eval_every: u64,
    /// Deterministic episodes per evaluation, 1 to 1000 (run 64 at a time).
    pub eval_episodes: u32,
    /// Checkpoint at the first episode end after every this many env steps (0: only at the end).
    pub checkpoint_every: u64,
    /// Read losses back and log them every this many env steps.
    pub log_every: u64,
    /// End training at the first evaluation whose mean return reaches this
    /// (unset: train to `total_steps`), as a check that a task gets solved
    /// does. The run then counts as finished.
    pub stop_at_return: Option<f64>,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            algo: "vdfp".into(),
            preset: Preset::Standard,
            seed: 1,
            seeds: Vec::new(),
            total_steps: 1_000_000,
            env: EnvConfig::default(),
            vdfp: VdfpConfig::default(),
            ddpg: DdpgConfig::default(),
            ddsr: DdsrConfig::default(),
            td3: Td3Config::default(),
            sac: SacConfig::default(),
            ppo: PolicyGradientConfig::ppo(),
            a2c: PolicyGradientConfig::a2c(),
            run: RunSettings::default(),
        }
    }
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig { task: "HalfCheetah-v5".into(), delay: RewardDelay::None, params: TaskOverrides::default() }
    }
}

impl RunSettings {
    /// Whether an evaluation's mean return ends training (`stop_at_return`).
    pub fn stops_at(&self, mean_return: f64) -> bool {
        self.stop_at_return.is_some_and(|target| mean_return >= target)
    }
}

impl Default for RunSettings {
    fn default() -> Self {
        RunSettings {
            dir: "runs".into(),
            eval_every: 5_000,
            eval_episodes: 10,
            checkpoint_every: 50_000,
            log_every: 1_000,
            stop_at_return: None,
        }
    }
}

/// A config problem, with the key it is about.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{source_name}: not valid TOML: {message}")]
    Syntax { source_name: String, message: String },
    #[error("{source_name}: unknown key {key}{hint}")]
    UnknownKey { source_name: String, key: String, hint: String },
    #[error("--set {text}: expected KEY=VALUE, e.g. --set vdfp.lr_actor=1e-4")]
    BadSet { text: String },
    #[error("{source_name}: {message}")]
    Invalid { source_name: String, message: String },
}

impl RunConfig {
    /// Defaults, then `file` (name, text) if given, then each `--set`.
    pub fn load(file: Option<(&str, &str)>, sets: &[String]) -> Result<Self, ConfigError> {
        // Start from every default written out, so that a section given in
        // part keeps its own defaults (ppo and a2c share a type, not defaults).
        let mut merged = Value::try_from(RunConfig::default()).expect("configs serialise");
        merge(&mut merged, parse_toml("embedded default config", DEFAULT_CONFIG)?);
        let schema = schema();
        // The user's own keys (file, then each --set), kept apart so that a
        // preset can go under them.
        let mut user = Value::Table(toml::Table::new());
        if let Some((name, text)) = file {
            let layer = parse_toml(name, text)?;
            check_keys(&layer, &schema, "", name)?;
            merge(&mut user, layer);
        }
        for text in sets {
            let (key, value) = text.split_once('=').ok_or_else(|| ConfigError::BadSet { text: text.clone() })?;
            let key = key.trim();
            if key.is_empty() {
                return Err(ConfigError::BadSet { text: text.clone() });
            }
            // A value is TOML (numbers, booleans, arrays, quoted strings); anything else is a bare string.
            let value = toml::from_str::<toml::Table>(&format!("v = {}", value.trim()))
                .ok()
                .and_then(|mut t| t.remove("v"))
                .unwrap_or_else(|| Value::String(value.trim().to_string()));
            let mut layer = Value::Table(toml::Table::new());
            let mut slot = &mut layer;
            for part in key.split('.') {
                slot = slot
                    .as_table_mut()
                    .expect("built as tables")
                    .entry(part.to_string())
                    .or_insert(Value::Table(toml::Table::new()));
            }
            *slot = value;
            check_keys(&layer, &schema, "", &format!("--set {text}"))?;
            merge(&mut user, layer);
        }
        let preset = match user.get("preset").or_else(|| merged.get("preset")) {
            Some(Value::String(name)) => Preset::from_name(name).ok_or_else(|| ConfigError::Invalid {
                source_name: "config".into(),
                message: format!("unknown preset {name:?}; presets: {}", Preset::NAMES.join(", ")),
            })?,
            Some(other) => {
                return Err(ConfigError::Invalid {
                    source_name: "config".into(),
                    message: format!("preset must be a string ({}), got {other}", Preset::NAMES.join(" or ")),
                });
            }
            None => Preset::Standard,
        };
        merge(&mut merged, preset.layer());
        merge(&mut merged, user);
        // The path names the key a type error is in (serde alone says only what it expected).
        let config: RunConfig =
            serde_path_to_error::deserialize(merged).map_err(|e: serde_path_to_error::Error<toml::de::Error>| {
                ConfigError::Invalid {
                    source_name: "config".into(),
                    message: format!("{}: {}", e.path(), e.inner().message()),
                }
            })?;
        config.validate()?;
        Ok(config)
    }

    /// Defaults, then the config file at `file` if given, then each `--set`.
    pub fn from_file_and_sets(file: Option<&std::path::Path>, sets: &[String]) -> anyhow::Result<Self> {
        use anyhow::Context;
        let text = match file {
            Some(path) => Some((
                path.display().to_string(),
                std::fs::read_to_string(path)
                    .with_context(|| format!("reading config {}{}", path.display(), shipped_configs_hint(path)))?,
            )),
            None => None,
        };
        Ok(RunConfig::load(text.as_ref().map(|(n, t)| (n.as_str(), t.as_str())), sets)?)
    }

    /// Range checks that serde cannot express.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let invalid = |message: String| ConfigError::Invalid { source_name: "config".into(), message };
        if !ALGORITHMS.contains(&self.algo.as_str()) {
            return Err(invalid(format!("unknown algo {:?}; known algorithms: {}", self.algo, ALGORITHMS.join(", "))));
        }
        if self.total_steps == 0 {
            return Err(invalid("total_steps must be at least 1".into()));
        }
        self.task().map_err(|e| invalid(e.to_string()))?;
        match self.algo.as_str() {
            "vdfp" => self.vdfp.validate().map_err(invalid)?,
            "ddpg" => self.ddpg.validate().map_err(invalid)?,
            "ddsr" => self.ddsr.validate().map_err(invalid)?,
            "td3" => self.td3.validate().map_err(invalid)?,
            "sac" => self.sac.validate().map_err(invalid)?,
            "ppo" => self.ppo.validate("ppo").map_err(invalid)?,
            "a2c" => self.a2c.validate("a2c").map_err(invalid)?,
            _ => {}
        }
        if self.run.log_every == 0 {
            return Err(invalid("run.log_every must be at least 1".into()));
        }
        check_seed_list(&self.seeds).map_err(|e| invalid(format!("seeds: {e}")))?;
        if self.run.eval_episodes > MAX_EVAL_EPISODES {
            return Err(invalid(format!(
                "run.eval_episodes must be at most {}, got {}",
                MAX_EVAL_EPISODES, self.run.eval_episodes
            )));
        }
        if self.run.eval_every > 0 && self.run.eval_episodes == 0 {
            return Err(invalid("run.eval_episodes must be at least 1 when run.eval_every is set".into()));
        }
        if let Some(target) = self.run.stop_at_return {
            if !target.is_finite() {
                return Err(invalid(format!("run.stop_at_return must be a finite return, not {target}")));
            }
            if self.run.eval_every == 0 {
                return Err(invalid(
                    "run.stop_at_return needs evaluations to watch: set run.eval_every as well".into(),
                ));
            }
        }
        Ok(())
    }

    /// The task and its resolved settings (VDFP and DDPG turn the time
    /// feature on unless told otherwise, as the authors' scripts did, and so
    /// do PPO and A2C under `preset = "authors"`; the other baselines see the
    /// raw task).
    pub fn task(&self) -> Result<(TaskKind, TaskParams), crate::env::EnvError> {
        let kind = TaskKind::from_name(&self.env.task)?;
        let mut overrides = self.env.params.clone();
        let authors_pg = self.preset == Preset::Authors && matches!(self.algo.as_str(), "ppo" | "a2c");
        overrides.time_feature.get_or_insert(matches!(self.algo.as_str(), "vdfp" | "ddpg") || authors_pg);
        Ok((kind, overrides.apply(kind)?))
    }

    /// The config as TOML with its seed and its run folder's place set
    /// aside: two runs with the same one differ only in seed (and train
    /// together: `train --together`, `sweep --group-seeds`).
    pub fn without_seed(&self) -> String {
        let mut c = self.clone();
        c.seed = 0;
        c.run.dir = String::new();
        c.to_toml()
    }

    /// The settings that describe this run, as (dotted key, value): the
    /// top-level keys, `env`, `run` and the run's own algorithm's section
    /// (the other algorithms' sections do not apply), for TensorBoard's
    /// HParams table.
    pub fn hyperparameters(&self) -> Vec<(String, Value)> {
        fn flatten(prefix: &str, value: &Value, out: &mut Vec<(String, Value)>) {
            match value {
                Value::Table(t) => {
                    for (k, v) in t {
                        flatten(&if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") }, v, out);
                    }
                }
                other => out.push((prefix.to_string(), other.clone())),
            }
        }
        let Ok(Value::Table(root)) = toml::from_str::<Value>(&self.to_toml()) else { return Vec::new() };
        let mut out = Vec::new();
        for (key, value) in &root {
            let section = value.is_table();
            if !section || ["env", "run"].contains(&key.as_str()) || *key == self.algo {
                flatten(key, value, &mut out);
            }
        }
        out
    }

    /// What makes two runs the same experiment, the seed and run folder
    /// aside: their [`hyperparameters`](Self::hyperparameters) (the settings
    /// the run's algorithm reads). Unlike [`without_seed`](Self::without_seed)
    /// it ignores the other algorithms' sections, so a run whose config was
    /// written before another algorithm gained a key still matches its suite
    /// run.
    pub fn identity(&self) -> String {
        let mut c = self.clone();
        c.seed = 0;
        c.seeds.clear();
        c.run.dir = String::new();
        c.hyperparameters().iter().map(|(k, v)| format!("{k} = {v}\n")).collect()
    }

    /// The resolved config as TOML (written into every run folder).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("configs serialise")
    }

    /// [`to_toml`](Self::to_toml) with each key's meaning above it as `#`
    /// lines (its doc comment), and each section's keys that are unset
    /// (left out of `to_toml`) listed as comments at its end:
    /// `train --print-config --explain`, and docs/configuration.md.
    pub fn to_explained_toml(&self) -> String {
        let text = self.to_toml();
        let headers: Vec<&str> =
            text.lines().filter_map(|l| l.strip_prefix('[').and_then(|l| l.strip_suffix(']'))).collect();
        let is_section = |section: &str, field: &str| {
            let full = if section.is_empty() { field.to_string() } else { format!("{section}.{field}") };
            headers.contains(&full.as_str())
        };
        let mut out = String::new();
        let mut shown: Vec<(String, String)> = Vec::new();
        let unset = |section: &str, shown: &[(String, String)], out: &mut String| {
            let Some(name) = section_struct(section) else { return };
            for &(_, field, doc) in key_docs::CONFIG_DOCS.iter().filter(|(s, _, _)| *s == name) {
                if !is_section(section, field) && !shown.iter().any(|(s, k)| s == section && k == field) {
                    comment(out, &format!("{field}: unset by default. {doc}"));
                }
            }
        };
        let mut section = String::new();
        for line in text.lines() {
            if let Some(header) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
                unset(&section, &shown, &mut out);
                out.push('\n');
                section = header.to_string();
            } else if let Some((key, _)) = line.split_once(" = ")
                && !line.starts_with(' ')
            {
                if let Some(doc) = key_doc(&section, key) {
                    comment(&mut out, doc);
                }
                shown.push((section.clone(), key.to_string()));
            } else if line.is_empty() {
                continue;
            }
            out.push_str(line);
            out.push('\n');
        }
        unset(&section, &shown, &mut out);
        out
    }
}

/// The config structs' field doc comments, collected by build.rs.
mod key_docs {
    include!(concat!(env!("OUT_DIR"), "/config_docs.rs"));
}

/// The struct whose fields are a config section's keys (`""`: the top level).
fn section_struct(section: &str) -> Option<&'static str> {
    Some(match section {
        "" => "RunConfig",
        "env" => "EnvConfig",
        "env.params" => "TaskOverrides",
        "run" => "RunSettings",
        "vdfp" => "VdfpConfig",
        "ddpg" => "DdpgConfig",
        "ddsr" => "DdsrConfig",
        "td3" => "Td3Config",
        "sac" => "SacConfig",
        "ppo" | "a2c" => "PolicyGradientConfig",
        _ => return None,
    })
}

/// What `section.key` means (its doc comment; `""` is the top level), where it has one.
pub fn key_doc(section: &str, key: &str) -> Option<&'static str> {
    let name = section_struct(section)?;
    key_docs::CONFIG_DOCS.iter().find(|(s, f, d)| *s == name && *f == key && !d.is_empty()).map(|(_, _, d)| *d)
}

/// Appends `text` as `# ` lines of at most 80 characters.
fn comment(out: &mut String, text: &str) {
    let mut line = String::from("#");
    for word in text.split_whitespace() {
        if line.len() + 1 + word.len() > 80 && line.len() > 1 {
            out.push_str(&line);
            out.push('\n');
            line = String::from("#");
        }
        line.push(' ');
        line.push_str(word);
    }
    out.push_str(&line);
    out.push('\n');
}

/// The dotted keys whose values differ between the TOML texts `old` and
/// `new` (a key missing from one side counts, shown as "(not set)"), each as
/// `key: old value -> new value`, in key order.
pub fn toml_differences(old: &str, new: &str) -> Vec<String> {
    fn flatten(prefix: &str, value: &Value, out: &mut std::collections::BTreeMap<String, String>) {
        match value {
            Value::Table(t) => {
                for (k, v) in t {
                    flatten(&if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") }, v, out);
                }
            }
            other => {
                out.insert(prefix.to_string(), other.to_string());
            }
        }
    }
    let leaves = |text: &str| {
        let mut out = std::collections::BTreeMap::new();
        if let Ok(t) = text.parse::<toml::Table>() {
            flatten("", &Value::Table(t), &mut out);
        }
        out
    };
    let (a, b) = (leaves(old), leaves(new));
    let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    let show = |v: Option<&String>| v.cloned().unwrap_or_else(|| "(not set)".into());
    keys.into_iter()
        .filter(|k| a.get(*k) != b.get(*k))
        .map(|k| format!("{k}: {} -> {}", show(a.get(k)), show(b.get(k))))
        .collect()
}

/// For a config file that does not exist: the configs that come with
/// vdfp-gpu (the checkout's `configs/`, or `./configs`), by name.
fn shipped_configs_hint(path: &std::path::Path) -> String {
    if path.exists() {
        return String::new();
    }
    let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    for dir in [shipped.as_path(), std::path::Path::new("configs")] {
        let Ok(entries) = std::fs::read_dir(dir) else { continue };
        let mut names: Vec<String> = entries
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".toml"))
            .collect();
        if names.is_empty() {
            continue;
        }
        names.sort();
        return format!(" (it does not exist; the configs in {}: {})", dir.display(), names.join(", "));
    }
    " (it does not exist)".into()
}

/// The TOML text `config` with every key it lacks taken from `defaults`
/// (its own keys win), written out again; `config` itself where either
/// does not parse.
pub fn with_missing_keys_from(config: &str, defaults: &str) -> String {
    let (Ok(own), Ok(mut filled)) = (config.parse::<toml::Table>(), defaults.parse::<toml::Table>()) else {
        return config.to_string();
    };
    let mut filled_value = Value::Table(std::mem::take(&mut filled));
    merge(&mut filled_value, Value::Table(own));
    toml::to_string_pretty(&filled_value).unwrap_or_else(|_| config.to_string())
}

fn parse_toml(name: &str, text: &str) -> Result<Value, ConfigError> {
    text.parse::<toml::Table>()
        .map(Value::Table)
        .map_err(|e| ConfigError::Syntax { source_name: name.to_string(), message: shorten_lines(&e.to_string()) })
}

/// A message with each line cut to a readable length (a syntax error quotes
/// its source line, which in a generated file may be megabytes long).
fn shorten_lines(message: &str) -> String {
    const MAX: usize = 200;
    message
        .lines()
        .map(|line| match line.char_indices().nth(MAX) {
            Some((cut, _)) => format!("{} ...", &line[..cut]),
            None => line.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// The most episodes one evaluation runs: evaluation `n`'s episode `e` has
/// seed stream `n * 1000 + e`, so more would share the next one's seeds.
pub const MAX_EVAL_EPISODES: u32 = 1000;

/// The most seeds one process trains at once (each with its own loop,
/// replay and MuJoCo task; on a wgpu adapter, one set of dispatches).
pub const MAX_SEEDS: usize = 64;

/// A list of seeds to train at once: at most [`MAX_SEEDS`], none twice.
pub fn check_seed_list(seeds: &[u64]) -> Result<(), String> {
    if seeds.len() > MAX_SEEDS {
        return Err(format!("{} seeds; at most {MAX_SEEDS} train in one process", seeds.len()));
    }
    for (i, seed) in seeds.iter().enumerate() {
        if seeds[..i].contains(seed) {
            return Err(format!("seed {seed} is given twice"));
        }
    }
    Ok(())
}

/// Every key a config may hold, as a TOML tree of the defaults (with the
/// optional task settings filled in so that their names are known).
fn schema() -> Value {
    let mut full = RunConfig::default();
    full.env.params = TaskOverrides {
        frame_skip: Some(1),
        max_episode_steps: Some(1),
        reset_noise_scale: Some(0.0),
        forward_reward_weight: Some(0.0),
        ctrl_cost_weight: Some(0.0),
        healthy_reward: Some(0.0),
        terminate_when_unhealthy: Some(true),
        healthy_z_range: Some([0.0, 1.0]),
        healthy_angle_range: Some([0.0, 1.0]),
        healthy_state_range: Some([0.0, 1.0]),
        exclude_current_positions_from_observation: Some(true),
        time_feature: Some(true),
        xml_file: Some("model.xml".into()),
    };
    full.sac.target_entropy = Some(0.0);
    full.run.stop_at_return = Some(0.0);
    full.seeds = vec![1];
    Value::try_from(full).expect("configs serialise")
}

/// Rejects keys the schema does not have, suggesting the nearest one.
fn check_keys(value: &Value, schema: &Value, prefix: &str, source_name: &str) -> Result<(), ConfigError> {
    let (Value::Table(table), Value::Table(known)) = (value, schema) else { return Ok(()) };
    for (key, child) in table {
        let path = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
        match known.get(key) {
            Some(sub) => check_keys(child, sub, &path, source_name)?,
            None => {
                let nearest = known.keys().min_by_key(|k| strsim::levenshtein(k, key));
                let hint = match nearest {
                    Some(n) if strsim::levenshtein(n, key) <= 3.max(key.len() / 3) => {
                        format!(
                            "; did you mean {}?",
                            if prefix.is_empty() { n.clone() } else { format!("{prefix}.{n}") }
                        )
                    }
                    _ => format!("; valid keys here: {}", known.keys().cloned().collect::<Vec<_>>().join(", ")),
                };
                return Err(ConfigError::UnknownKey { source_name: source_name.to_string(), key: path, hint });
            }
        }
    }
    Ok(())
}

/// Overlays `top` on `base`, table by table.
fn merge(base: &mut Value, top: Value) {
    match (base, top) {
        (Value::Table(b), Value::Table(t)) => {
            for (k, v) in t {
                match b.get_mut(&k) {
                    Some(slot) if slot.is_table() && v.is_table() => merge(slot, v),
                    _ => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_key_of_every_section_is_explained() {
        let text = RunConfig::default().to_toml();
        let mut section = String::new();
        let mut keys = 0;
        for line in text.lines() {
            if let Some(header) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
                section = header.to_string();
            } else if let Some((key, _)) = line.split_once(" = ")
                && !line.starts_with(' ')
            {
                keys += 1;
                assert!(key_doc(&section, key).is_some(), "{section}.{key} has no doc comment to explain it");
            }
        }
        assert!(keys > 100, "{keys} keys");
        let explained = RunConfig::default().to_explained_toml();
        // Unset keys appear as comments, and the explained text parses to the same config.
        assert!(explained.contains("# stop_at_return: unset by default.") && explained.contains("# target_entropy:"));
        let reparsed: RunConfig = toml::from_str(&explained).unwrap();
        assert_eq!(reparsed, RunConfig::default());
    }
    use crate::algo::config::vdfp::ActorBatch;

    #[test]
    fn the_authors_preset_changes_defaults_and_explicit_keys_win() {
        let standard = RunConfig::load(None, &[]).unwrap();
        assert_eq!(standard.preset, Preset::Standard);
        assert_eq!(standard.vdfp.actor_batch, ActorBatch::Shared);
        assert!(standard.vdfp.dropout);

        let authors = RunConfig::load(None, &["preset=authors".into()]).unwrap();
        assert_eq!(authors.preset, Preset::Authors);
        assert_eq!(authors.vdfp.actor_batch, ActorBatch::Separate);
        assert!(!authors.vdfp.dropout);
        use crate::algo::config::ddpg::{TargetInit, UpdateOrder};
        assert_eq!(
            (standard.ddpg.target_init, standard.ddpg.update_order),
            (TargetInit::Copy, UpdateOrder::CriticFirst)
        );
        assert_eq!(
            (authors.ddpg.target_init, authors.ddpg.update_order),
            (TargetInit::Independent, UpdateOrder::ActorFirst)
        );

        // A key given explicitly wins over the preset, from a file or a --set, in either order.
        let file = "preset = \"authors\"\n[vdfp]\ndropout = true\n";
        let mixed = RunConfig::load(Some(("f.toml", file)), &[]).unwrap();
        assert!(mixed.vdfp.dropout);
        assert_eq!(mixed.vdfp.actor_batch, ActorBatch::Separate);
        let mixed = RunConfig::load(None, &["vdfp.actor_batch=shared".into(), "preset=authors".into()]).unwrap();
        assert_eq!(mixed.vdfp.actor_batch, ActorBatch::Shared);
        assert!(!mixed.vdfp.dropout);

        // A resolved config written out and read back is the same run (resume reads it so).
        let again = RunConfig::load(Some(("config.toml", &authors.to_toml())), &[]).unwrap();
        assert_eq!(again, authors);
    }

    #[test]
    fn zero_layer_widths_are_errors_naming_their_key() {
        for set in [
            "vdfp.encoder_width=0",
            "vdfp.encoder_hidden=0",
            "vdfp.decoder_width=0",
            "vdfp.decoder_hidden=0",
            "vdfp.lstm_hidden=0",
            "vdfp.actor_hidden=[0]",
            "vdfp.predictor_hidden=[0]",
        ] {
            let key = set.split('=').next().unwrap();
            let err = RunConfig::load(None, &[set.into()]).unwrap_err().to_string();
            assert!(err.contains(key), "{set}: {err}");
        }
    }

    #[test]
    fn an_unknown_preset_names_the_known_ones() {
        let err = RunConfig::load(None, &["preset=author".into()]).unwrap_err().to_string();
        assert!(err.contains("unknown preset \"author\"") && err.contains("standard, authors"), "{err}");
        let err = RunConfig::load(None, &["preset=1".into()]).unwrap_err().to_string();
        assert!(err.contains("preset must be a string"), "{err}");
    }
}
