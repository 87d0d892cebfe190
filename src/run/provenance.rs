//! `run.json`: where and how a run was trained. One entry is appended each
//! time `train` starts or resumes the run, so a result can be traced to the
//! exact binary (version and git commit), command line, executor and CPU
//! level that made each part of it.
//!
//! The CPU twins give the same bits on every CPU level and thread count, so
//! rerunning the recorded command from a build of the recorded commit
//! reproduces the run's `metrics.csv` and `eval.csv` exactly (the time
//! columns aside).

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{RunError, atomic_write, io_error};

/// The git commit this binary was built from (`-dirty` when tracked files
/// differed from it, `unknown` outside a git checkout).
pub const GIT_COMMIT: &str = env!("VDFP_GIT_COMMIT");

/// One start or resume of a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunEntry {
    /// `start` or `resume`.
    pub kind: String,
    /// The env step training started from (0 for a start).
    pub from_step: u64,
    pub version: String,
    pub commit: String,
    /// The full command line, program first.
    pub command: Vec<String>,
    /// The executor as it describes itself (for the CPU twins: threads and level).
    pub executor: String,
    /// The wgpu adapter, where the executor runs on one.
    pub adapter: Option<String>,
    pub cpu_model: String,
    /// The CPU level the twins ran at (`baseline`, `avx2`, `avx512`; see `VDFP_CPU_LEVEL`).
    pub cpu_level: String,
    /// Threads of the CPU twins' pool (`RAYON_NUM_THREADS`).
    pub threads: usize,
    pub host: String,
    /// UTC, RFC 3339.
    pub started: String,
    pub unix_time: u64,
}

/// The whole `run.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    pub entries: Vec<RunEntry>,
}

impl RunEntry {
    /// An entry for this process, now.
    pub fn now(kind: &str, from_step: u64, executor: String, adapter: Option<String>) -> Self {
        let unix_time =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        RunEntry {
            kind: kind.into(),
            from_step,
            version: env!("CARGO_PKG_VERSION").into(),
            commit: GIT_COMMIT.into(),
            // Lossily: a path argument need not be UTF-8.
            command: std::env::args_os().map(|a| a.to_string_lossy().into_owned()).collect(),
            executor,
            adapter,
            cpu_model: cpu_model(),
            cpu_level: crate::kernels::simd::level().name().into(),
            threads: rayon::current_num_threads(),
            host: host_name(),
            started: rfc3339_utc(unix_time),
            unix_time,
        }
    }
}

/// Appends `entry` to `<run>/run.json` (creating it).
pub fn append(run: &Path, entry: RunEntry) -> Result<(), RunError> {
    let path = run.join("run.json");
    let mut record = match std::fs::read_to_string(&path) {
        Ok(text) => {
            serde_json::from_str::<RunRecord>(&text).map_err(|e| io_error(&path, format!("not a run record: {e}")))?
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => RunRecord::default(),
        Err(e) => return Err(io_error(&path, e)),
    };
    record.entries.push(entry);
    atomic_write(&path, serde_json::to_string_pretty(&record).expect("a run record serialises").as_bytes())
}

/// Reads `<run>/run.json`.
pub fn read(run: &Path) -> Result<RunRecord, RunError> {
    let path = run.join("run.json");
    let text = std::fs::read_to_string(&path).map_err(|e| io_error(&path, e))?;
    serde_json::from_str(&text).map_err(|e| io_error(&path, format!("not a run record: {e}")))
}

/// The CPU's model name, as the OS reports it.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|text| {
            text.lines()
                .find(|l| l.starts_with("model name") || l.starts_with("Model"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| format!("unknown {} CPU", std::env::consts::ARCH))
}

/// `unix` seconds as `YYYY-MM-DDTHH:MM:SSZ`.
pub fn rfc3339_utc(unix: u64) -> String {
    let (days, secs) = (unix / 86_400, unix % 86_400);
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z", secs / 3600, secs / 60 % 60, secs % 60)
}

/// This machine's name (empty where it cannot be read).
pub fn host_name() -> String {
    let name = std::fs::read_to_string("/etc/hostname").map(|s| s.trim().to_string()).unwrap_or_default();
    // It goes into file names too (TensorBoard's event files).
    name.chars().filter(|c| c.is_ascii_alphanumeric() || "-_.".contains(*c)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_dates_are_civil_dates() {
        assert_eq!(rfc3339_utc(0), "1970-01-01T00:00:00Z");
        assert_eq!(rfc3339_utc(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(rfc3339_utc(1_798_761_599), "2026-12-31T23:59:59Z");
    }

    #[test]
    fn entries_append() {
        let dir = std::env::temp_dir().join(format!("vdfp-provenance-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let _ = std::fs::remove_file(dir.join("run.json"));
        append(&dir, RunEntry::now("start", 0, "twins".into(), None)).unwrap();
        append(&dir, RunEntry::now("resume", 500, "twins".into(), None)).unwrap();
        let record = read(&dir).unwrap();
        assert_eq!(
            record.entries.iter().map(|e| (e.kind.as_str(), e.from_step)).collect::<Vec<_>>(),
            [("start", 0), ("resume", 500)]
        );
        assert_eq!(record.entries[0].commit, GIT_COMMIT);
        assert!(!record.entries[0].cpu_level.is_empty() && record.entries[0].threads >= 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
