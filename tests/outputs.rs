//! What a researcher takes out of a run, checked with the tools they would
//! read it with: TensorBoard's own reader for the event files, imageio for
//! the videos, ONNX Runtime for the exported actors (Python in the test
//! environment `scripts/setup.sh --tests` makes), and the reports and grids
//! through the command line.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const QUICK: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/quick.toml");

fn vdfp(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu")).args(args).output().expect("run vdfp-gpu");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vdfp-outputs-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The test environment's Python (tensorboard, onnxruntime, imageio).
fn python() -> PathBuf {
    let py = Path::new(env!("CARGO_MANIFEST_DIR")).join(".deps/testenv/bin/python");
    assert!(py.exists(), "{} is missing: run `bash scripts/setup.sh --tests` (scripts/test.sh does)", py.display());
    py
}

/// Runs a script of tests/python/ and returns its standard output.
fn python_check(script: &str, args: &[&str]) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python").join(script);
    let out = Command::new(python()).arg(path).args(args).output().expect("run python");
    assert!(
        out.status.success(),
        "{script} {args:?} failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into()
}

fn run_folder(dir: &Path) -> PathBuf {
    std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).find(|p| p.is_dir()).expect("a run folder")
}

fn train_args<'a>(config: &'a str, algo: &'a str, steps: &'a str, dir: &'a str) -> Vec<&'a str> {
    vec!["train", "--device", "cpu", "--no-progress", "--config", config, "--algo", algo, "--set", steps, "--set", dir]
}

/// Starts `vdfp-gpu args` paused at `step` and waits until it says so.
#[allow(clippy::zombie_processes)] // the caller kills and waits for it
fn start_paused(args: &[&str], step: u64) -> Child {
    let mut child = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
        .args(args)
        .env("VDFP_PAUSE_AT_STEP", step.to_string())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = BufReader::new(child.stderr.take().unwrap());
    let start = Instant::now();
    for line in stderr.lines().map_while(Result::ok) {
        if line.contains("paused at step") {
            return child;
        }
        assert!(start.elapsed() < Duration::from_secs(120), "never paused");
    }
    panic!("exited before pausing at step {step}");
}

#[test]
fn event_files_equal_the_csvs_in_tensorboards_reader_across_a_crash_and_resume() {
    let dir = scratch("tensorboard");
    let run_dir = format!("run.dir=\"{}\"", dir.display());
    // DDPG on the quick config: checkpoints every 100 steps at episode ends;
    // killed at step 2300, it leaves rows and events past its last checkpoint.
    let mut args = train_args(QUICK, "ddpg", "total_steps=3000", &run_dir);
    args.extend(["--set", "run.checkpoint_every=1000", "--set", "run.eval_every=500"]);
    let mut child = start_paused(&args, 2300);
    child.kill().unwrap();
    child.wait().unwrap();
    let run = run_folder(&dir);
    let (ok, _, err) = vdfp(&["train", "--device", "cpu", "--no-progress", "--resume", run.to_str().unwrap()]);
    assert!(ok, "{err}");
    let events: Vec<_> = std::fs::read_dir(&run)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("events.out.tfevents."))
        .collect();
    assert_eq!(events.len(), 2, "one event file per start");
    let said = python_check("tensorboard_matches_csv.py", &[run.to_str().unwrap()]);
    assert!(said.contains("match"), "{said}");
    let _ = std::fs::remove_dir_all(&dir);
}
