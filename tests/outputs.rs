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
const TINY_CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny.toml");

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
    let mut names: Vec<String> = events.iter().map(|e| e.file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    assert!(
        names[0].starts_with("events.out.tfevents.0000.") && names[1].starts_with("events.out.tfevents.0001."),
        "{names:?}"
    );
    let said = python_check("tensorboard_matches_csv.py", &[run.to_str().unwrap()]);
    assert!(said.contains("match"), "{said}");
    // The config, as the HParams plugin's hyperparameters and as text.
    let said = python_check("tensorboard_hparams.py", &[run.to_str().unwrap()]);
    assert!(said.contains("hyperparameters match"), "{said}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_users_two_by_two_grid_with_two_seeds_runs_resumes_refuses_changes_and_reports() {
    let dir = scratch("grid");
    let grid = dir.join("grid.toml");
    let text = format!(
        "base = {:?}\nseeds = [1, 2]\n[set]\nalgo = \"ddpg\"\ntotal_steps = 400\nddpg.random_steps = 100\n[grid]\nddpg.lr_actor = [1e-4, 3e-4]\n\"ddpg.batch_size\" = [16, 32]\n",
        TINY_CONFIG
    );
    std::fs::write(&grid, &text).unwrap();
    let out = dir.join("sweep");
    let args = ["sweep", grid.to_str().unwrap(), "--out", out.to_str().unwrap(), "--device", "cpu", "--jobs", "2"];
    let (ok, said, err) = vdfp(&args);
    assert!(ok && said.contains("8 of 8 runs to do"), "{said}{err}");
    let (ok, said, err) = vdfp(&args);
    assert!(ok && said.contains("0 of 8 runs to do"), "finished runs are skipped: {said}{err}");

    let (ok, said, err) = vdfp(&["report", out.to_str().unwrap()]);
    assert!(ok && said.contains("report of 8 runs (0 left out)"), "{said}{err}");
    let md = std::fs::read_to_string(out.join("report/results.md")).unwrap();
    for series in [
        "DDPG ddpg.batch_size=16, ddpg.lr_actor=0.0001",
        "DDPG ddpg.batch_size=16, ddpg.lr_actor=0.0003",
        "DDPG ddpg.batch_size=32, ddpg.lr_actor=0.0001",
        "DDPG ddpg.batch_size=32, ddpg.lr_actor=0.0003",
    ] {
        assert!(md.contains(&format!("| InvertedPendulum-v5 | {series} | 2 |")), "{series}:\n{md}");
    }
    for f in ["training.png", "training.svg", "evaluation.png", "evaluation.svg", "results.csv"] {
        assert!(std::fs::metadata(out.join("report").join(f)).unwrap().len() > 100, "{f}");
    }

    // On Slurm: one array task per run, each running `sweep GRID --index i`.
    let bin = dir.join("fake-bin");
    std::fs::create_dir_all(&bin).unwrap();
    std::fs::write(bin.join("sbatch"), "#!/bin/sh\necho 4242\n").unwrap();
    assert!(Command::new("chmod").args(["+x", bin.join("sbatch").to_str().unwrap()]).status().unwrap().success());
    let on_slurm = dir.join("slurm");
    let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap());
    let out_slurm = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
        .args(["sweep", grid.to_str().unwrap(), "--out", on_slurm.to_str().unwrap(), "--device", "cpu", "--slurm"])
        .env("PATH", &path)
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out_slurm.stdout).contains("submitted job array 4242"), "{out_slurm:?}");
    let script = std::fs::read_to_string(on_slurm.join("slurm-array.sh")).unwrap();
    assert!(script.contains("#SBATCH --array=0,1,2,3,4,5,6,7") && script.contains("grid.toml"), "{script}");
    let task =
        Command::new("bash").arg(on_slurm.join("slurm-array.sh")).env("SLURM_ARRAY_TASK_ID", "5").output().unwrap();
    assert!(task.status.success(), "{task:?}");
    let (_, listed, _) = vdfp(&["sweep", grid.to_str().unwrap(), "--out", on_slurm.to_str().unwrap(), "--list"]);
    assert_eq!(listed.matches("Finished").count(), 1, "array task 5 ran its run:\n{listed}");

    // A comment and a third seed added to the grid of a started sweep: only the new seed's runs run.
    let grown = format!("# three seeds now\n{}", text.replace("seeds = [1, 2]", "seeds = [1, 2, 3]"));
    std::fs::write(&grid, &grown).unwrap();
    let (ok, said, err) = vdfp(&args);
    assert!(ok && said.contains("4 of 12 runs to do"), "{said}{err}");
    // A run's settings changed, or a run taken away, under a started sweep: refused, nothing run.
    std::fs::write(&grid, grown.replace("total_steps = 400", "total_steps = 500")).unwrap();
    let (ok, _, err) = vdfp(&args);
    assert!(!ok && err.contains("another version of the grid file") && err.contains("other settings"), "{err}");
    std::fs::write(&grid, grown.replace("[16, 32]", "[16, 64]")).unwrap();
    let (ok, _, err) = vdfp(&args);
    assert!(!ok && err.contains("another version of the grid file") && err.contains("does not"), "{err}");
    // A misspelt key names the nearest one before anything runs.
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, format!("base = {TINY_CONFIG:?}\n[grid]\nddpg.lr_actr = [1e-4, 3e-4]\n")).unwrap();
    let (ok, _, err) = vdfp(&["sweep", bad.to_str().unwrap(), "--out", dir.join("bad").to_str().unwrap()]);
    assert!(!ok && err.contains("did you mean ddpg.lr_actor"), "{err}");
    assert!(!dir.join("bad").exists(), "a refused grid creates no sweep folder");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_report_on_a_folder_of_plain_runs_groups_them_by_what_differs() {
    let dir = scratch("plain-report");
    let run_dir = format!("run.dir=\"{}\"", dir.join("runs").display());
    // A run on another task with a setting of its own: a panel of its own, its setting labels nothing.
    let other_task = ["env.task=\"InvertedDoublePendulum-v5\"", "ddpg.batch_size=32"];
    // Seed 1 of DDPG twice (as the quick start's single run and its `--seeds 1-3`): one seed.
    for (algo, extra) in [
        ("ddpg", &["seed=1"][..]),
        ("ddpg", &["seed=2"]),
        ("ddpg", &["seed=1"]),
        ("ppo", &["seed=1"]),
        ("ddpg", &other_task),
    ] {
        let mut args = train_args(TINY_CONFIG, algo, "total_steps=400", &run_dir);
        args.extend(["--set", "ddpg.random_steps=100", "--set", "ppo.min_steps_per_update=256"]);
        for set in extra {
            args.extend(["--set", set]);
        }
        let (ok, _, err) = vdfp(&args);
        assert!(ok, "{err}");
    }
    let (ok, said, err) = vdfp(&["report", dir.to_str().unwrap(), "--dpi", "80"]);
    assert!(
        ok && said.contains("report of 4 runs (0 left out)") && err.contains("same config and seed (1)"),
        "{said}{err}"
    );
    let md = std::fs::read_to_string(dir.join("report/results.md")).unwrap();
    assert!(
        md.contains("| InvertedPendulum-v5 | DDPG | 2 |") && md.contains("| InvertedPendulum-v5 | PPO | 1 |"),
        "{md}"
    );
    // Two seeds: an interval, marked as not meaningful; every column says what it is.
    assert!(md.contains("(n<5) |") && md.contains("max average return: IQM"), "{md}");
    assert!(md.contains("| InvertedDoublePendulum-v5 | DDPG | 1 |"), "{md}");
    assert!(md.contains("10000 resamples") && !md.contains("NaN"), "{md}");
    let png = std::fs::read(dir.join("report/training.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    // By folder instead: every run sits in runs/.
    let (ok, said, err) = vdfp(&["report", dir.to_str().unwrap(), "--group-by", "folder"]);
    assert!(ok, "{said}{err}");
    let md = std::fs::read_to_string(dir.join("report/results.md")).unwrap();
    assert!(md.contains("| InvertedPendulum-v5 | runs | 3 |"), "{md}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_report_uses_each_runs_own_last_tenth_and_leaves_out_an_unreadable_config() {
    let dir = scratch("report-early");
    let run_dir = format!("run.dir=\"{}\"", dir.join("runs").display());
    // Every evaluation reaches the stop return: the run ends at its first one, step 200 of 2000.
    let mut args = train_args(TINY_CONFIG, "ddpg", "total_steps=2000", &run_dir);
    args.extend(["--set", "ddpg.random_steps=100", "--set", "run.eval_every=200", "--set", "run.stop_at_return=-1e9"]);
    let (ok, _, err) = vdfp(&args);
    assert!(ok, "{err}");
    // A second run whose config.toml is damaged.
    let mut args = train_args(TINY_CONFIG, "ddpg", "total_steps=300", &run_dir);
    args.extend(["--set", "ddpg.random_steps=100", "--set", "seed=2"]);
    let (ok, _, err) = vdfp(&args);
    assert!(ok, "{err}");
    let damaged = std::fs::read_dir(dir.join("runs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.to_string_lossy().contains("__2__"))
        .unwrap();
    std::fs::write(damaged.join("config.toml"), "algo = [not toml").unwrap();
    let (ok, said, err) = vdfp(&["report", dir.to_str().unwrap(), "--dpi", "60"]);
    assert!(ok && said.contains("report of 1 runs (1 left out)") && err.contains("config.toml"), "{said}{err}");
    let md = std::fs::read_to_string(dir.join("report/results.md")).unwrap();
    let row = md.lines().find(|l| l.starts_with("| InvertedPendulum-v5 | DDPG")).unwrap();
    let cells: Vec<&str> = row.split('|').map(str::trim).collect();
    assert!(cells[6] != "no data" && cells[6].parse::<f64>().is_ok(), "the last 10% of the run's own 200 steps: {row}");
    // Ended by its stop return, it is a finished seed for the tests.
    let tests = md.split("## Tests").nth(1).expect("a Tests section");
    let row = tests.lines().find(|l| l.starts_with("| InvertedPendulum-v5 | DDPG")).unwrap();
    assert!(row.starts_with("| InvertedPendulum-v5 | DDPG | 1 |") && !row.contains("no data"), "{row}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A short run of `algo` on the tiny config (InvertedPendulum-v5, control range [-3, 3]).
fn tiny_run(dir: &Path, algo: &str) -> PathBuf {
    let parent = dir.join(algo);
    let run_dir = format!("run.dir=\"{}\"", parent.display());
    let mut args = train_args(TINY_CONFIG, algo, "total_steps=300", &run_dir);
    for set in ["ddpg.random_steps=100", "ddsr.random_steps=100", "td3.random_steps=100", "sac.random_steps=100"] {
        args.extend(["--set", set]);
    }
    args.extend(["--set", "ppo.min_steps_per_update=256", "--set", "a2c.min_steps_per_update=256"]);
    let (ok, _, err) = vdfp(&args);
    assert!(ok, "{algo}: {err}");
    run_folder(&parent)
}

#[test]
fn every_algorithms_onnx_actor_gives_acts_actions_in_onnx_runtime() {
    let dir = scratch("onnx");
    for algo in ["vdfp", "ddpg", "ddsr", "td3", "sac", "ppo", "a2c"] {
        let run = tiny_run(&dir, algo);
        let model = dir.join(format!("{algo}.onnx"));
        let (ok, said, err) = vdfp(&["export", run.to_str().unwrap(), "--onnx", model.to_str().unwrap()]);
        assert!(ok && said.contains("control range"), "{algo}: {said}{err}");
        let obs = dir.join(format!("{algo}.jsonl"));
        let onnx = python_check("onnx_actions.py", &[model.to_str().unwrap(), obs.to_str().unwrap(), "40"]);
        let (ok, acted, err) = vdfp(&["act", run.to_str().unwrap(), "--input", obs.to_str().unwrap()]);
        assert!(ok, "{algo}: {err}");
        let onnx: Vec<Vec<f64>> = onnx.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        let acted: Vec<Vec<f64>> = acted
            .lines()
            .map(|l| {
                serde_json::from_value(serde_json::from_str::<serde_json::Value>(l).unwrap()["action"].clone()).unwrap()
            })
            .collect();
        assert_eq!(onnx.len(), 40, "{algo}");
        assert_eq!(acted.len(), 40, "{algo}");
        let mut spread = 0.0f64;
        for (a, b) in onnx.iter().zip(&acted) {
            assert_eq!(a.len(), b.len(), "{algo}");
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() <= 1e-5, "{algo}: ONNX {x} vs act {y}");
                assert!((-3.0..=3.0).contains(y), "{algo}: {y} outside the control range");
                spread = spread.max((y - acted[0][0]).abs());
            }
        }
        assert!(spread > 1e-4, "{algo}: the actions do not depend on the observation");
    }
    // A wrong observation width is refused with the width the policy takes.
    let run = run_folder(&dir.join("ddpg"));
    let bad = dir.join("bad.jsonl");
    std::fs::write(&bad, "[0.1, 0.2]\n").unwrap();
    let (ok, _, err) = vdfp(&["act", run.to_str().unwrap(), "--input", bad.to_str().unwrap()]);
    assert!(!ok && err.contains("2 values, but this policy takes 5") && err.contains("time feature"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_evaluation_video_decodes_in_imageio_and_moves() {
    let dir = scratch("video");
    let run = tiny_run(&dir, "ddpg");
    for (name, w, h) in [("eval.mp4", "96", "64"), ("eval.gif", "64", "48")] {
        let file = dir.join(name);
        let (ok, said, err) = vdfp(&[
            "eval",
            run.to_str().unwrap(),
            "--device",
            "cpu",
            "--episodes",
            "2",
            "--video",
            file.to_str().unwrap(),
            "--width",
            w,
            "--height",
            h,
        ]);
        assert!(ok && err.contains("rendering 2 episodes to"), "a progress line before the frames: {err}");
        // One frame after each reset and each step.
        let frames: &str =
            said.split("wrote ").nth(1).and_then(|s| s.split(" (").nth(1)).unwrap().split(' ').next().unwrap();
        let checked = python_check("video_frames.py", &[file.to_str().unwrap(), frames, w, h]);
        assert!(checked.contains("frames"), "{checked}");
    }
    // Bad requests fail before any rendering, leaving no file.
    let odd = dir.join("odd.mp4");
    let (ok, _, err) = vdfp(&["eval", run.to_str().unwrap(), "--video", odd.to_str().unwrap(), "--width", "95"]);
    assert!(!ok && err.contains("even width"), "{err}");
    let (ok, _, err) = vdfp(&["eval", run.to_str().unwrap(), "--video", dir.join("x.avi").to_str().unwrap()]);
    assert!(!ok && err.contains(".mp4 (H.264) or .gif"), "{err}");
    assert!(!odd.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A run folder with its config and policy file alone (as the runs under
/// results/ are committed) evaluates, acts and exports as its full run does.
#[test]
fn a_policy_file_stands_in_for_the_checkpoint() {
    let dir = scratch("policy");
    for algo in ["vdfp", "ppo"] {
        let run = tiny_run(&dir, algo);
        let bare = dir.join(format!("{algo}-committed"));
        std::fs::create_dir_all(&bare).unwrap();
        std::fs::copy(run.join("config.toml"), bare.join("config.toml")).unwrap();
        let policy = bare.join("policy.safetensors");
        let (ok, said, err) = vdfp(&["export", run.to_str().unwrap(), "--policy", policy.to_str().unwrap()]);
        assert!(ok && said.contains("actor tensors"), "{algo}: {said}{err}");
        assert!(std::fs::metadata(&policy).unwrap().len() < 2 << 20, "{algo}: the policy file is small");
        let eval = |folder: &Path| {
            let (ok, said, err) = vdfp(&["eval", folder.to_str().unwrap(), "--episodes", "2", "--device", "cpu"]);
            assert!(ok, "{algo}: {err}");
            said.lines().last().unwrap().split(": ").skip(1).collect::<Vec<_>>().join(": ")
        };
        assert_eq!(eval(&run), eval(&bare), "{algo}: the same step and returns from either");
        let obs = dir.join("obs.jsonl");
        std::fs::write(&obs, "[0.1, -0.2, 0.05, 0.3]\n[0.0, 0.0, 0.0, 0.0]\n").unwrap();
        let act = |folder: &Path| vdfp(&["act", folder.to_str().unwrap(), "--input", obs.to_str().unwrap()]).1;
        assert_eq!(act(&run), act(&bare), "{algo}");
        let onnx = dir.join(format!("{algo}.onnx"));
        let (ok, _, err) = vdfp(&["export", bare.to_str().unwrap(), "--onnx", onnx.to_str().unwrap()]);
        assert!(ok && onnx.exists(), "{algo}: {err}");
    }
    // A policy file of another algorithm's model is refused by name.
    std::fs::copy(dir.join("ppo-committed/policy.safetensors"), dir.join("vdfp-committed/policy.safetensors")).unwrap();
    let (ok, _, err) = vdfp(&["eval", dir.join("vdfp-committed").to_str().unwrap(), "--device", "cpu"]);
    assert!(!ok && err.contains("policy"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
