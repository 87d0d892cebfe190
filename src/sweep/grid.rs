//! Sweep grids of a user's own: a TOML file naming a base config, fixed
//! keys, keys with lists of values (every combination is run) and seeds.
//!
//! ```toml
//! base = "configs/halfcheetah.toml"   # relative to this file
//! seeds = [1, 2, 3]
//! [set]                               # the same keys as a config or --set
//! total_steps = 200_000
//! [grid]
//! "vdfp.kl_weight" = [10, 100]
//! vdfp.lr_actor = [1e-4, 3e-4]        # dotted keys or tables alike
//! ```
//!
//! Each run's config is the base, then `[set]`, then its grid values and
//! seed, checked as `--set` is (a misspelt key names the nearest one).

use std::path::Path;

use toml::Value;

use super::RunSpec;

/// A grid file's runs, in order: grid keys in alphabetical order (the first
/// varies slowest), then the seeds.
pub fn grid(path: &Path) -> Result<Vec<RunSpec>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    grid_from_text(path, &text)
}

/// The runs of grid file `path` had it held `text` (its base read relative to `path`).
pub fn grid_from_text(path: &Path, text: &str) -> Result<Vec<RunSpec>, String> {
    let shown = path.display();
    let table: toml::Table =
        text.parse().map_err(|e: toml::de::Error| format!("{shown}: not valid TOML: {}", e.message()))?;
    const KEYS: [&str; 4] = ["base", "seeds", "set", "grid"];
    for key in table.keys() {
        if !KEYS.contains(&key.as_str()) {
            let nearest = KEYS.iter().min_by_key(|k| strsim::levenshtein(k, key)).expect("non-empty");
            return Err(format!(
                "{shown}: unknown key {key}; did you mean {nearest}? (a grid file holds {})",
                KEYS.join(", ")
            ));
        }
    }
    let base_rel = table.get("base").and_then(Value::as_str).ok_or_else(|| {
        format!("{shown}: `base` must name the config the runs start from, e.g. base = \"configs/halfcheetah.toml\"")
    })?;
    let base_path = path.parent().unwrap_or(Path::new(".")).join(base_rel);
    let base_text = std::fs::read_to_string(&base_path)
        .map_err(|e| format!("{shown}: base {}: {e} (base is relative to the grid file)", base_path.display()))?;
    let seeds: Vec<u64> = match table.get("seeds") {
        None => vec![1],
        Some(Value::Array(values)) if !values.is_empty() => values
            .iter()
            .map(|v| v.as_integer().filter(|&s| s >= 0).map(|s| s as u64))
            .collect::<Option<Vec<u64>>>()
            .ok_or_else(|| format!("{shown}: seeds must be a list of non-negative integers"))?,
        Some(_) => return Err(format!("{shown}: seeds must be a non-empty list of integers, e.g. seeds = [1, 2, 3]")),
    };
    if let Some(seed) = seeds.iter().enumerate().find_map(|(i, s)| seeds[..i].contains(s).then_some(s)) {
        return Err(format!("{shown}: seed {seed} is listed twice in seeds (it would run twice as if two seeds)"));
    }
    let fixed = flat_keys(table.get("set"), "set", &shown.to_string())?;
    let mut axes: Vec<(String, Vec<Value>)> = Vec::new();
    for (key, value) in flat_keys(table.get("grid"), "grid", &shown.to_string())? {
        match value {
            Value::Array(values) if !values.is_empty() => {
                if let Some(v) = values.iter().enumerate().find_map(|(i, v)| values[..i].contains(v).then_some(v)) {
                    return Err(format!("{shown}: grid.{key} lists {v} twice (its runs would be duplicates)"));
                }
                axes.push((key, values))
            }
            _ => return Err(format!("{shown}: grid.{key} must be a non-empty list of values")),
        }
    }
    axes.sort_by(|a, b| a.0.cmp(&b.0));
    if fixed.iter().map(|(k, _)| k).chain(axes.iter().map(|(k, _)| k)).any(|k| k == "seed") {
        return Err(format!("{shown}: give seeds with `seeds = [...]`, not as a key"));
    }
    let sets_of =
        |pairs: &[(String, Value)]| -> Vec<String> { pairs.iter().map(|(k, v)| format!("{k}={v}")).collect() };
    let mut combinations: Vec<Vec<(String, Value)>> = vec![Vec::new()];
    for (key, values) in &axes {
        combinations = combinations
            .into_iter()
            .flat_map(|done| {
                values.iter().map(move |v| {
                    let mut next = done.clone();
                    next.push((key.clone(), v.clone()));
                    next
                })
            })
            .collect();
    }
    let mut runs = Vec::new();
    for combination in &combinations {
        let series = if combination.is_empty() {
            "base".to_string()
        } else {
            combination.iter().map(|(k, v)| format!("{k}={}", label(v))).collect::<Vec<_>>().join(", ")
        };
        for &seed in &seeds {
            let mut sets = sets_of(&fixed);
            sets.extend(sets_of(combination));
            sets.push(format!("seed={seed}"));
            let spec = RunSpec {
                name: format!("{}__seed{seed}", file_safe(&series)),
                panel: String::new(),
                series: series.clone(),
                seed,
                base: (base_path.display().to_string(), base_text.clone()),
                sets,
            };
            let config = spec.config().map_err(|e| format!("{shown}: run {}: {e}", spec.name))?;
            runs.push(RunSpec { panel: config.env.task.clone(), ..spec });
        }
    }
    Ok(runs)
}

/// A section's keys as dotted paths (tables nested or keys dotted alike).
fn flat_keys(section: Option<&Value>, name: &str, shown: &str) -> Result<Vec<(String, Value)>, String> {
    let Some(section) = section else { return Ok(Vec::new()) };
    let Value::Table(table) = section else { return Err(format!("{shown}: [{name}] must be a table")) };
    let mut out = Vec::new();
    fn walk(prefix: &str, table: &toml::Table, out: &mut Vec<(String, Value)>) {
        for (key, value) in table {
            let path = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
            match value {
                Value::Table(inner) => walk(&path, inner, out),
                other => out.push((path, other.clone())),
            }
        }
    }
    walk("", table, &mut out);
    Ok(out)
}

/// A value as a label: strings without their quotes.
fn label(value: &Value) -> String {
    match value {
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// A label as a folder name: letters, digits and `._=-+` kept, anything else `_`.
fn file_safe(text: &str) -> String {
    text.replace(", ", "__")
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || "._=-+".contains(c) { c } else { '_' })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
        std::fs::create_dir_all(dir).unwrap();
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        path
    }

    #[test]
    fn a_grid_runs_every_combination_of_every_seed() {
        let dir = std::env::temp_dir().join(format!("vdfp-grid-{}", std::process::id()));
        write(&dir, "base.toml", "algo = \"ddpg\"\n[env]\ntask = \"InvertedPendulum-v5\"\n");
        let path = write(
            &dir,
            "grid.toml",
            "base = \"base.toml\"\nseeds = [1, 2]\n[set]\ntotal_steps = 500\n[grid]\nddpg.lr_actor = [1e-4, 3e-4]\n\"ddpg.batch_size\" = [32, 64, 128]\n",
        );
        let runs = grid(&path).unwrap();
        assert_eq!(runs.len(), 2 * 3 * 2);
        let mut names: Vec<&str> = runs.iter().map(|r| r.name.as_str()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), 12, "unique names");
        let last = runs.last().unwrap().config().unwrap();
        assert_eq!((last.seed, last.total_steps, last.ddpg.batch_size), (2, 500, 128));
        assert_eq!(last.ddpg.lr_actor, 3e-4);
        assert_eq!(runs[0].series, "ddpg.batch_size=32, ddpg.lr_actor=0.0001");
        assert_eq!(runs[0].panel, "InvertedPendulum-v5");

        write(&dir, "bad.toml", "base = \"base.toml\"\n[grid]\nddpg.lr_actr = [1e-4]\n");
        let err = grid(&dir.join("bad.toml")).unwrap_err();
        assert!(err.contains("did you mean ddpg.lr_actor"), "{err}");
        write(&dir, "bad2.toml", "base = \"base.toml\"\ngrids = {}\n");
        assert!(grid(&dir.join("bad2.toml")).unwrap_err().contains("did you mean grid"));
        write(&dir, "twice.toml", "base = \"base.toml\"\nseeds = [1, 1]\n");
        assert!(grid(&dir.join("twice.toml")).unwrap_err().contains("seed 1 is listed twice"));
        write(&dir, "twice2.toml", "base = \"base.toml\"\n[grid]\nddpg.lr_actor = [1e-4, 0.0001]\n");
        assert!(grid(&dir.join("twice2.toml")).unwrap_err().contains("grid.ddpg.lr_actor lists 0.0001 twice"));
        write(&dir, "bad3.toml", "base = \"missing.toml\"\n");
        assert!(grid(&dir.join("bad3.toml")).unwrap_err().contains("relative to the grid file"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
