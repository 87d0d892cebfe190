//! A group of runs of one config with different seeds, trained in one
//! process (`vdfp-gpu train --seeds 1-3`): the folder
//! `runs/<task>__<algo>__seeds<first>-<last>__<unix time>/` holds
//! `seeds.json` (the seeds and their run folders' names) and one ordinary
//! run folder per seed, each with its own `config.toml` (carrying its seed),
//! logs and checkpoint. `--resume` on the group folder resumes every seed.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{RunDir, RunError, io_error, unused_path};
use crate::config::RunConfig;

/// The file that makes a folder a seed group.
pub const SEEDS_FILE: &str = "seeds.json";

/// What `seeds.json` holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SeedGroup {
    /// The seeds, in the order given.
    pub seeds: Vec<u64>,
    /// Each seed's run folder, by name inside the group folder.
    pub runs: Vec<String>,
}

/// Seeds as `1,2,3`, `1-8` or both (`1-3,7`): whole numbers, none twice.
pub fn parse_seeds(text: &str) -> Result<Vec<u64>, String> {
    let bad = |part: &str| format!("--seeds {text}: {part:?} is not a seed or a range of seeds like 1-8");
    let mut seeds = Vec::new();
    for part in text.split(',').map(str::trim) {
        let (lo, hi) = match part.split_once('-') {
            Some((lo, hi)) => (lo.trim().parse::<u64>(), hi.trim().parse::<u64>()),
            None => (part.parse::<u64>(), part.parse::<u64>()),
        };
        let (Ok(lo), Ok(hi)) = (lo, hi) else { return Err(bad(part)) };
        if lo > hi {
            return Err(bad(part));
        }
        // A range far past the limit is refused before it is spelled out.
        if hi - lo >= crate::config::MAX_SEEDS as u64 {
            return Err(format!("--seeds {text}: at most {} seeds train in one process", crate::config::MAX_SEEDS));
        }
        seeds.extend(lo..=hi);
    }
    crate::config::check_seed_list(&seeds).map_err(|e| format!("--seeds {text}: {e}"))?;
    Ok(seeds)
}

impl SeedGroup {
    /// Whether `path` is a seed group's folder.
    pub fn is_group(path: &Path) -> bool {
        path.join(SEEDS_FILE).is_file()
    }

    /// A new group folder for `config` with `seeds`, and a run folder in it
    /// for each seed (its config's seed set, its runs folder the group's).
    pub fn create(config: &RunConfig, seeds: &[u64]) -> Result<(PathBuf, Vec<(RunConfig, RunDir)>), RunError> {
        let stamp =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        let parent = PathBuf::from(&config.run.dir);
        std::fs::create_dir_all(&parent)
            .map_err(|e| io_error(&parent, format!("cannot create the runs folder: {e}")))?;
        let (first, last) = (seeds.first().copied().unwrap_or(0), seeds.last().copied().unwrap_or(0));
        let path = unused_path(&parent, &format!("{}__{}__seeds{first}-{last}__{stamp}", config.env.task, config.algo));
        std::fs::create_dir(&path).map_err(|e| io_error(&path, format!("cannot create the group folder: {e}")))?;
        let mut runs = Vec::new();
        for &seed in seeds {
            let mut seed_config = config.clone();
            seed_config.seed = seed;
            seed_config.seeds.clear();
            seed_config.run.dir = path.display().to_string();
            let run = RunDir::create(&seed_config)?;
            runs.push((seed_config, run));
        }
        let names = runs
            .iter()
            .map(|(_, run)| run.path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default())
            .collect();
        SeedGroup { seeds: seeds.to_vec(), runs: names }.write(&path)?;
        Ok((path, runs))
    }

    /// Reads a group folder's `seeds.json`.
    pub fn open(path: &Path) -> Result<Self, RunError> {
        let file = path.join(SEEDS_FILE);
        let text = std::fs::read_to_string(&file).map_err(|e| io_error(&file, e))?;
        let group: SeedGroup = serde_json::from_str(&text)
            .map_err(|e| RunError::Corrupt { path: file.clone(), message: e.to_string() })?;
        if group.seeds.len() != group.runs.len() || group.runs.iter().any(|r| r.contains('/') || r.is_empty()) {
            return Err(RunError::Corrupt { path: file, message: "one run folder name per seed expected".into() });
        }
        Ok(group)
    }

    /// Each seed with its run folder's path.
    pub fn members(&self, path: &Path) -> Vec<(u64, PathBuf)> {
        self.seeds.iter().copied().zip(self.runs.iter().map(|r| path.join(r))).collect()
    }

    fn write(&self, path: &Path) -> Result<(), RunError> {
        let file = path.join(SEEDS_FILE);
        let text = serde_json::to_string_pretty(self).expect("a seed group serialises");
        std::fs::write(&file, text + "\n").map_err(|e| io_error(&file, e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_parse_as_lists_and_ranges_and_bad_ones_are_named() {
        assert_eq!(parse_seeds("1,2,3").unwrap(), vec![1, 2, 3]);
        assert_eq!(parse_seeds("1-4").unwrap(), vec![1, 2, 3, 4]);
        assert_eq!(parse_seeds("5, 1-2").unwrap(), vec![5, 1, 2]);
        assert!(parse_seeds("3-1").unwrap_err().contains("\"3-1\""));
        assert!(parse_seeds("1,x").unwrap_err().contains("\"x\""));
        assert!(parse_seeds("").is_err());
        assert!(parse_seeds("1-3,2").unwrap_err().contains("seed 2 is given twice"));
        assert!(parse_seeds("1-100").unwrap_err().contains("at most 64"));
    }
}
