//! Run folders: `runs/<task>__<algo>__<seed>__<unix time>/` holding the
//! resolved `config.toml`, `metrics.csv` (one row per training episode:
//! step, episode, `charts/episodic_return`, `charts/episodic_length`, the
//! algorithm's losses and diagnostics, `charts/SPS`, `wall_time`),
//! `eval.csv` (one row per evaluation), TensorBoard's event files with the
//! same scalars (see [`tensorboard`]) and `checkpoint/` (see [`checkpoint`]).

pub mod checkpoint;
pub mod lock;
pub mod provenance;
pub mod seeds;
pub mod tensorboard;

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::config::RunConfig;

/// Columns of `eval.csv`.
pub const EVAL_COLUMNS: [&str; 4] = ["step", "eval/mean_return", "eval/std_return", "eval/episodes"];

/// Errors about run folders and their files.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{path} is not a run folder: {message}")]
    NotARun { path: PathBuf, message: String },
    #[error("{path} is corrupt: {message}")]
    Corrupt { path: PathBuf, message: String },
    #[error("{path} is in use: {message}")]
    Locked { path: PathBuf, message: String },
}

/// `parent/base`, or `parent/base-1`, `-2`, ... where that exists already.
pub(crate) fn unused_path(parent: &Path, base: &str) -> PathBuf {
    let mut path = parent.join(base);
    let mut n = 1;
    while path.exists() {
        path = parent.join(format!("{base}-{n}"));
        n += 1;
    }
    path
}

pub(crate) fn io_error(path: &Path, e: impl std::fmt::Display) -> RunError {
    RunError::Io { path: path.to_path_buf(), message: e.to_string() }
}

/// One run's folder.
#[derive(Clone, Debug)]
pub struct RunDir {
    pub path: PathBuf,
}

impl RunDir {
    /// Creates a fresh folder for `config` under `config.run.dir` and writes the resolved config.
    pub fn create(config: &RunConfig) -> Result<Self, RunError> {
        let stamp =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        let parent = PathBuf::from(&config.run.dir);
        if parent.join("config.toml").is_file() {
            return Err(io_error(
                &parent,
                "run.dir is itself a run folder; a new run goes beside it (set run.dir to its parent), and `train --resume` continues this one",
            ));
        }
        std::fs::create_dir_all(&parent)
            .map_err(|e| io_error(&parent, format!("cannot create the runs folder: {e}")))?;
        let path = unused_path(&parent, &format!("{}__{}__{}__{}", config.env.task, config.algo, config.seed, stamp));
        std::fs::create_dir(&path).map_err(|e| io_error(&path, format!("cannot create the run folder: {e}")))?;
        let dir = RunDir { path };
        dir.write_config(config)?;
        Ok(dir)
    }

    /// Opens an existing run folder and reads its config.
    pub fn open(path: &Path) -> Result<(Self, RunConfig), RunError> {
        let config_path = path.join("config.toml");
        // Only a missing file means "not a run": any other failure (permission denied, a
        // file where a folder should be) is named with its cause.
        let not_a_run = |message: String| RunError::NotARun { path: path.to_path_buf(), message };
        match std::fs::metadata(path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(not_a_run("it does not exist".into())),
            Err(e) => return Err(io_error(path, format!("cannot read it: {e}"))),
            Ok(m) if !m.is_dir() => return Err(not_a_run("it is a file, not a run folder".into())),
            Ok(_) => {}
        }
        match std::fs::metadata(&config_path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(not_a_run("no config.toml in it".into()));
            }
            Err(e) => return Err(io_error(&config_path, format!("cannot read it: {e}"))),
            Ok(m) if !m.is_file() => return Err(not_a_run("its config.toml is not a file".into())),
            Ok(_) => {}
        }
        let text = std::fs::read_to_string(&config_path).map_err(|e| io_error(&config_path, e))?;
        let config = RunConfig::load(Some((&config_path.display().to_string(), &text)), &[]).map_err(|e| {
            RunError::NotARun { path: path.to_path_buf(), message: format!("its config.toml does not load: {e}") }
        })?;
        Ok((RunDir { path: path.to_path_buf() }, config))
    }

    fn write_config(&self, config: &RunConfig) -> Result<(), RunError> {
        let path = self.path.join("config.toml");
        atomic_write(&path, config.to_toml().as_bytes())
    }

    pub fn metrics_path(&self) -> PathBuf {
        self.path.join("metrics.csv")
    }

    pub fn eval_path(&self) -> PathBuf {
        self.path.join("eval.csv")
    }

    pub fn checkpoint_path(&self) -> PathBuf {
        self.path.join("checkpoint")
    }
}

/// A log's text: the file at `path`, or where only `path.gz` exists (runs
/// committed under `results/` keep their logs gzip-compressed), that file
/// decompressed.
pub fn read_log(path: &Path) -> std::io::Result<String> {
    match std::fs::read_to_string(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let mut gz = path.as_os_str().to_owned();
            gz.push(".gz");
            let file = std::fs::File::open(PathBuf::from(gz)).map_err(|_| e)?;
            let mut text = String::new();
            std::io::Read::read_to_string(&mut flate2::read::GzDecoder::new(file), &mut text)?;
            Ok(text)
        }
        other => other,
    }
}
/// Writes `bytes` to `path` through a temporary file and a rename, so a
/// crash or a power loss leaves either the old file or the new one: the
/// file is synced before the rename and its folder after it.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), RunError> {
    // A temporary name of this process and call: two processes writing the
    // same file at once (Slurm array tasks opening one sweep) never share one.
    static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.{}.{call}.tmp", std::process::id()));
    let written = File::create(&tmp)
        .and_then(|mut f| f.write_all(bytes).and_then(|_| f.sync_all()))
        .map_err(|e| io_error(&tmp, e))
        .and_then(|()| std::fs::rename(&tmp, path).map_err(|e| io_error(path, e)));
    if written.is_err() {
        // A failed write (a full disk) leaves no temporary file behind.
        let _ = std::fs::remove_file(&tmp);
    }
    written?;
    sync_parent(path)
}

/// Syncs the folder holding `path`, so that a rename or a new entry in it
/// survives a power loss (a no-op where folders cannot be opened, as on Windows).
pub fn sync_parent(path: &Path) -> Result<(), RunError> {
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    sync_dir(parent)
}

/// Syncs a folder's entries to disk.
pub fn sync_dir(dir: &Path) -> Result<(), RunError> {
    #[cfg(unix)]
    File::open(dir).and_then(|d| d.sync_all()).map_err(|e| io_error(dir, format!("cannot sync the folder: {e}")))?;
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

/// An append-only CSV file with a fixed header.
pub struct CsvLog {
    path: PathBuf,
    out: BufWriter<File>,
}

impl CsvLog {
    /// Opens `path` for appending, writing the header if the file is new.
    /// With `keep_through_step`, rows whose first column (the step) is beyond
    /// it are dropped first: rows written after the checkpoint a run resumes
    /// from (rows at the checkpoint's step were written before it).
    pub fn open(path: &Path, columns: &[&str], keep_through_step: Option<u64>) -> Result<Self, RunError> {
        if let Some(limit) = keep_through_step
            && path.exists()
        {
            let text = std::fs::read_to_string(path).map_err(|e| io_error(path, e))?;
            let mut lines = text.split_inclusive('\n');
            let mut kept = lines.next().unwrap_or_default().to_string();
            let width = kept.trim_end().split(',').count();
            for line in lines {
                // A row torn by a crash (no newline yet, or cut short) is dropped with those after the checkpoint.
                let complete = line.ends_with('\n') && line.trim_end().split(',').count() == width;
                let step = line.split(',').next().and_then(|s| s.parse::<u64>().ok());
                if complete && step.is_some_and(|s| s <= limit) {
                    kept.push_str(line);
                }
            }
            atomic_write(path, kept.as_bytes())?;
        }
        let new = !path.exists();
        let file = OpenOptions::new().create(true).append(true).open(path).map_err(|e| io_error(path, e))?;
        let mut log = CsvLog { path: path.to_path_buf(), out: BufWriter::new(file) };
        if new {
            log.write_line(&columns.join(","))?;
        }
        Ok(log)
    }

    fn write_line(&mut self, line: &str) -> Result<(), RunError> {
        writeln!(self.out, "{line}").map_err(|e| io_error(&self.path, e))
    }

    /// Appends a row and hands it to the OS (a killed process loses no finished row).
    pub fn row(&mut self, values: &[String]) -> Result<(), RunError> {
        self.write_line(&values.join(","))?;
        self.out.flush().map_err(|e| io_error(&self.path, e))
    }

    /// Flushes and waits for the disk (before a checkpoint, at the end).
    pub fn flush(&mut self) -> Result<(), RunError> {
        self.out.flush().and_then(|_| self.out.get_ref().sync_data()).map_err(|e| io_error(&self.path, e))
    }
}

/// A float as a CSV cell (empty when not yet known).
pub fn cell(v: Option<f64>) -> String {
    v.map(|x| format!("{x}")).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_log_reads_as_it_is_or_from_its_gzip_copy() {
        let dir = std::env::temp_dir().join(format!("vdfp-read-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (plain, packed) = (dir.join("metrics.csv"), dir.join("eval.csv"));
        std::fs::write(&plain, "step,x\n1,2\n").unwrap();
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
        std::io::Write::write_all(&mut gz, b"step,y\n3,4\n").unwrap();
        std::fs::write(dir.join("eval.csv.gz"), gz.finish().unwrap()).unwrap();
        assert_eq!(read_log(&plain).unwrap(), "step,x\n1,2\n");
        assert_eq!(read_log(&packed).unwrap(), "step,y\n3,4\n");
        let missing = read_log(&dir.join("none.csv")).unwrap_err();
        assert_eq!(missing.kind(), std::io::ErrorKind::NotFound);
        // A damaged copy is an error, not an empty log.
        std::fs::write(dir.join("bad.csv.gz"), b"not gzip").unwrap();
        assert!(read_log(&dir.join("bad.csv")).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_failed_atomic_write_leaves_no_temporary_file() {
        let dir = std::env::temp_dir().join(format!("vdfp-atomic-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        // The target is a folder that is not empty: the rename into place fails.
        std::fs::create_dir_all(dir.join("target/inside")).unwrap();
        assert!(atomic_write(&dir.join("target"), b"data").is_err());
        let left: Vec<String> =
            std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        assert_eq!(left, ["target"], "only the target is left");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
