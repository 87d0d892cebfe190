//! What long runs on shared machines and clusters meet: two processes on
//! one folder, signals, a dead sweep parent, damaged or edited checkpoint
//! state, configs that cannot fit, and paths Slurm has to carry. Each case is
//! the command a user runs, and the outcome it must have.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const QUICK: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/quick.toml");

fn vdfp(args: &[&str], envs: &[(&str, &str)]) -> (bool, String, String) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"));
    cmd.args(args).envs(envs.iter().copied());
    let out = cmd.output().expect("run vdfp-gpu");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vdfp-faults-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A short quick-config run (DDPG: cheap steps) into `dir`; returns its run folder.
fn short_run(dir: &Path, steps: u64) -> PathBuf {
    let (ok, _, err) = vdfp(
        &[
            "train",
            "--device",
            "cpu",
            "--no-progress",
            "--config",
            QUICK,
            "--algo",
            "ddpg",
            "--set",
            &format!("total_steps={steps}"),
            "--set",
            "run.checkpoint_every=100",
            "--set",
            &format!("run.dir=\"{}\"", dir.display()),
        ],
        &[],
    );
    assert!(ok, "{err}");
    run_folder(dir)
}

fn run_folder(dir: &Path) -> PathBuf {
    std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).find(|p| p.is_dir()).expect("a run folder")
}

/// Starts `vdfp-gpu args` paused at `step` (VDFP_PAUSE_AT_STEP) and waits until it says so.
#[allow(clippy::zombie_processes)] // the caller waits for the child (`finish`)
fn start_paused(args: &[&str], step: u64) -> (Child, std::sync::mpsc::Receiver<String>) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
        .args(args)
        .env("VDFP_PAUSE_AT_STEP", step.to_string())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    for stream in [
        Box::new(child.stderr.take().unwrap()) as Box<dyn std::io::Read + Send>,
        Box::new(child.stdout.take().unwrap()),
    ] {
        let tx = tx.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stream).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
    }
    let start = Instant::now();
    let mut seen = String::new();
    while start.elapsed() < Duration::from_secs(60) {
        if let Ok(line) = rx.recv_timeout(Duration::from_millis(100)) {
            seen.push_str(&line);
            seen.push('\n');
            if line.starts_with("paused at step") {
                return (child, rx);
            }
        }
    }
    panic!("never paused:\n{seen}");
}

fn signal(child: &Child, sig: &str) {
    assert!(Command::new("kill").args([&format!("-{sig}"), &child.id().to_string()]).status().unwrap().success());
}

/// Waits for the child and collects the rest of its output.
fn finish(mut child: Child, rx: std::sync::mpsc::Receiver<String>) -> (bool, String) {
    let status = child.wait().unwrap();
    std::thread::sleep(Duration::from_millis(100));
    (status.success(), rx.try_iter().collect::<Vec<_>>().join("\n"))
}

fn state_json(run: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(run.join("checkpoint/state.json")).unwrap()).unwrap()
}

fn write_state(run: &Path, state: &serde_json::Value) {
    let text = serde_json::to_string_pretty(state).unwrap();
    std::fs::write(run.join("checkpoint/state.json"), &text).unwrap();
    // An edited state would fail its checksum first: record the new one, so the checks behind it are reached.
    use sha2::Digest;
    let digest: String = sha2::Sha256::digest(text.as_bytes()).iter().map(|b| format!("{b:02x}")).collect();
    let manifest_path = run.join("checkpoint/manifest.json");
    let mut manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&manifest_path).unwrap()).unwrap();
    manifest["sha256"]["state.json"] = serde_json::Value::String(digest);
    std::fs::write(&manifest_path, serde_json::to_string_pretty(&manifest).unwrap()).unwrap();
}

#[test]
fn sigterm_and_sighup_checkpoint_and_print_the_resume_command() {
    for sig in ["TERM", "HUP"] {
        let dir = scratch(&format!("signal-{sig}"));
        let args = [
            "train",
            "--device",
            "cpu",
            "--no-progress",
            "--config",
            QUICK,
            "--algo",
            "ddpg",
            "--set",
            "total_steps=5000",
            "--set",
            "run.checkpoint_every=0",
            "--set",
            &format!("run.dir=\"{}\"", dir.display()),
        ];
        let (child, rx) = start_paused(&args, 300);
        signal(&child, sig);
        let (ok, out) = finish(child, rx);
        assert!(
            ok && out.contains("stopped (checkpoint written)") && out.contains("train --resume"),
            "SIG{sig}:\n{out}"
        );
        let run = run_folder(&dir);
        let step = state_json(&run)["step"].as_u64().unwrap();
        assert!((300..5000).contains(&step), "SIG{sig}: checkpoint at {step}");
    }
}

#[test]
fn a_second_process_on_a_run_folder_is_refused_naming_the_first() {
    let dir = scratch("lock");
    let run = short_run(&dir, 200);
    let run_arg = run.to_str().unwrap();
    let (child, rx) = start_paused(
        &["train", "--resume", run_arg, "--set", "total_steps=3000", "--no-progress", "--device", "cpu"],
        300,
    );
    let (ok, _, err) =
        vdfp(&["train", "--resume", run_arg, "--set", "total_steps=3000", "--no-progress", "--device", "cpu"], &[]);
    assert!(!ok && err.contains("is in use") && err.contains(&format!("process {}", child.id())), "{err}");
    // eval reads the checkpoint without the lock.
    let (ok, out, err) = vdfp(&["eval", run_arg, "--episodes", "1", "--device", "cpu"], &[]);
    assert!(ok && out.contains("mean return"), "{out}{err}");
    signal(&child, "TERM");
    let (ok, out) = finish(child, rx);
    assert!(ok, "{out}");
    // The lock went with the process: the folder can be resumed again.
    let (ok, _, err) =
        vdfp(&["train", "--resume", run_arg, "--no-progress", "--device", "cpu", "--set", "total_steps=400"], &[]);
    assert!(ok, "{err}");
    // Its metrics reach the checkpoint's step: nothing was lost to a second writer.
    let state = state_json(&run);
    let metrics = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let last_episode: u64 = metrics.lines().last().unwrap().split(',').nth(1).unwrap().parse().unwrap();
    assert_eq!(last_episode, state["episode"].as_u64().unwrap(), "{metrics}");
}

#[test]
fn a_second_sweep_on_one_folder_is_refused_and_a_killed_sweep_stops_its_runs() {
    let dir = scratch("sweep-lock");
    let out = dir.join("sweep");
    let args = ["sweep", "smoke", "--out", out.to_str().unwrap(), "--device", "cpu", "--jobs", "2"];
    let mut parent = start_paused_sweep(&args);
    let (ok, _, err) = vdfp(&args, &[]);
    assert!(!ok && err.contains("is in use") && err.contains(&format!("process {}", parent.id())), "{err}");
    // SIGKILL: the sweep cannot forward anything; the OS stops its children.
    parent.kill().unwrap();
    parent.wait().unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    let logs = || -> Vec<String> {
        std::fs::read_dir(out.join("logs"))
            .unwrap()
            .map(|e| std::fs::read_to_string(e.unwrap().path()).unwrap())
            .collect()
    };
    while Instant::now() < deadline
        && !logs().iter().filter(|l| l.contains("paused")).all(|l| l.contains("stopped (checkpoint written)"))
    {
        std::thread::sleep(Duration::from_millis(200));
    }
    let logs = logs();
    assert!(logs.iter().filter(|l| l.contains("paused")).count() == 2, "{logs:?}");
    for log in logs.iter().filter(|l| l.contains("paused")) {
        assert!(
            log.contains("stop signal") && log.contains("stopped (checkpoint written)"),
            "a child kept running or died without a checkpoint:\n{log}"
        );
    }
}

/// A sweep whose runs pause at step 100; returns once both children have paused.
#[allow(clippy::zombie_processes)] // the caller kills and waits for it
fn start_paused_sweep(args: &[&str]) -> Child {
    let child = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
        .args(args)
        .env("VDFP_PAUSE_AT_STEP", "100")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let out = PathBuf::from(args[3]);
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let paused = std::fs::read_dir(out.join("logs"))
            .map(|d| {
                d.filter(|e| {
                    std::fs::read_to_string(e.as_ref().unwrap().path()).unwrap_or_default().contains("paused at step")
                })
                .count()
            })
            .unwrap_or(0);
        if paused == 2 {
            return child;
        }
        assert!(Instant::now() < deadline, "the sweep's runs never paused");
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn sweep_finds_a_checkpoint_old_and_leaves_out_a_corrupt_run_naming_it() {
    let dir = scratch("sweep-old");
    let out = dir.join("sweep");
    let out_arg = out.to_str().unwrap();
    let (ok, o, err) = vdfp(&["sweep", "smoke", "--out", out_arg, "--device", "cpu", "--jobs", "2"], &[]);
    assert!(ok, "{o}{err}");
    let runs: Vec<PathBuf> = std::fs::read_dir(out.join("runs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .map(|p| run_folder(&p))
        .collect();
    // A crash between the checkpoint writer's two renames leaves only checkpoint.old/.
    std::fs::rename(runs[0].join("checkpoint"), runs[0].join("checkpoint.old")).unwrap();
    // Another run's state.json is damaged.
    std::fs::write(runs[1].join("checkpoint/state.json"), "{ not json").unwrap();
    let (ok, listing, err) = vdfp(&["sweep", "smoke", "--out", out_arg, "--list"], &[]);
    assert!(ok && listing.matches("Finished").count() == 3 && listing.contains("Corrupt"), "{listing}{err}");
    let (ok, o, err) = vdfp(&["sweep", "smoke", "--out", out_arg, "--device", "cpu"], &[]);
    let corrupt_name = runs[1].parent().unwrap().file_name().unwrap().to_str().unwrap();
    // Left out, and so not done: the sweep fails naming it, and never says all runs are finished.
    assert!(
        !ok && o.contains("0 of 4 runs to do")
            && err.contains(&format!("left out {corrupt_name}"))
            && err.contains("1 of 4 runs are left undone")
            && err.contains("state.json")
            && !o.contains("are finished"),
        "{o}{err}"
    );
    assert!(!out.join("abandoned").exists(), "a finished run was started over");
    // A checkpoint missing one of its files is damaged too, not a run to start over.
    std::fs::remove_file(runs[2].join("checkpoint/state.json")).unwrap();
    let (ok, listing, _) = vdfp(&["sweep", "smoke", "--out", out_arg, "--list"], &[]);
    assert!(ok && listing.matches("Corrupt").count() == 2 && listing.contains("lacks state.json"), "{listing}");
    let (ok, o, err) = vdfp(&["sweep", "smoke", "--out", out_arg, "--device", "cpu"], &[]);
    assert!(!ok && err.contains("2 of 4 runs are left undone") && !out.join("abandoned").exists(), "{o}{err}");
    let (ok, o, err) = vdfp(&["report", out_arg], &[]);
    assert!(ok && o.contains("report of 4 runs"), "{o}{err}");
}

#[test]
fn slurm_scripts_quote_paths_with_spaces_and_non_ascii() {
    let dir = scratch("slurm quoting");
    let out = dir.join("sweep dir ünï 'q'");
    let bin = dir.join("fake bin");
    std::fs::create_dir_all(&bin).unwrap();
    // An sbatch that runs array task 0 of the script it is given, as Slurm would.
    let fake = bin.join("sbatch");
    std::fs::write(
        &fake,
        "#!/bin/bash\nfor a; do last=$a; done\nSLURM_ARRAY_TASK_ID=0 bash \"$last\" >&2 || exit 1\necho 77\n",
    )
    .unwrap();
    assert!(Command::new("chmod").args(["+x", fake.to_str().unwrap()]).status().unwrap().success());
    let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap());
    let (ok, o, err) =
        vdfp(&["sweep", "smoke", "--out", out.to_str().unwrap(), "--device", "cpu", "--slurm"], &[("PATH", &path)]);
    assert!(ok && o.contains("submitted job array 77"), "{o}{err}");
    let script = std::fs::read_to_string(out.join("slurm-array.sh")).unwrap();
    assert!(script.contains("#SBATCH --signal=B:TERM@120"), "{script}");
    let (_, listing, _) = vdfp(&["sweep", "smoke", "--out", out.to_str().unwrap(), "--list"], &[]);
    assert!(
        listing.lines().next().unwrap().contains("Finished"),
        "array task 0 ran in the quoted folder:\n{listing}\n{err}"
    );
}

#[test]
fn configs_that_would_crash_are_clear_errors_or_waits() {
    let dir = scratch("configs");
    let run_dir = format!("run.dir=\"{}\"", dir.display());
    // Episodes shorter than min_window store no window: the return model waits for data.
    let (ok, _, err) = vdfp(
        &[
            "train",
            "--device",
            "cpu",
            "--no-progress",
            "--config",
            QUICK,
            "--set",
            "vdfp.min_window=16",
            "--set",
            "vdfp.collect_steps=20",
            "--set",
            "total_steps=600",
            "--set",
            &run_dir,
        ],
        &[],
    );
    assert!(ok, "{err}");
    let (ok, _, err) = vdfp(
        &[
            "train",
            "--device",
            "cpu",
            "--config",
            QUICK,
            "--set",
            "env.params.reset_noise_scale=1e308",
            "--set",
            &run_dir,
        ],
        &[],
    );
    assert!(!ok && err.contains("reset_noise_scale") && !err.contains("panicked"), "{err}");
    let (ok, _, err) =
        vdfp(&["train", "--device", "cpu", "--set", "vdfp.replay_windows=1000000000", "--set", &run_dir], &[]);
    assert!(
        !ok && err.contains("vdfp.replay_windows = 1000000000")
            && err.contains("GiB")
            && err.contains("memory available"),
        "{err}"
    );
    let (ok, _, err) = vdfp(&["bench", "train", "--seconds", "-1"], &[]);
    assert!(!ok && err.contains("positive"), "{err}");
    let (ok, _, err) = vdfp(&["bench", "train", "--seconds", "nan"], &[]);
    assert!(!ok && err.contains("positive"), "{err}");
    let (ok, _, err) = vdfp(&["train", "--print-config"], &[("VDFP_CPU_LEVEL", "sse9")]);
    assert!(!ok && err.contains("VDFP_CPU_LEVEL") && err.contains("not a CPU level"), "{err}");
}

#[test]
fn edited_or_damaged_state_is_refused_and_metrics_are_kept() {
    let dir = scratch("state");
    let run = short_run(&dir, 300);
    let run_arg = run.to_str().unwrap();
    let good = state_json(&run);
    let metrics_before = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let resume =
        || vdfp(&["train", "--resume", run_arg, "--set", "total_steps=600", "--no-progress", "--device", "cpu"], &[]);
    type Edit = Box<dyn Fn(&mut serde_json::Value)>;
    let cases: [(&str, Edit, &str); 3] = [
        ("counters", Box::new(|s| s["counters"] = serde_json::json!([1, 2, 3])), "counters"),
        (
            "smaller step",
            Box::new(|s| s["step"] = serde_json::json!(s["step"].as_u64().unwrap() / 2)),
            "metrics.csv has episode",
        ),
        ("episode u64::MAX", Box::new(|s| s["episode"] = serde_json::json!(u64::MAX)), "episodes in"),
    ];
    for (name, edit, message) in &cases {
        let mut state = good.clone();
        edit(&mut state);
        write_state(&run, &state);
        let (ok, _, err) = resume();
        assert!(!ok && err.contains(message) && !err.contains("panicked"), "{name}: {err}");
        // eval needs only the counters and the model to be consistent; it never panics.
        let (ok, _, err) = vdfp(&["eval", run_arg, "--episodes", "1", "--device", "cpu"], &[]);
        assert!(!err.contains("panicked") && (ok || *name != "smaller step"), "{name}: eval {err}");
        assert!(!ok || *name == "smaller step", "{name}: eval accepted the state");
        assert_eq!(
            std::fs::read_to_string(run.join("metrics.csv")).unwrap(),
            metrics_before,
            "{name}: metrics.csv changed"
        );
    }
    write_state(&run, &good);
    let (ok, _, err) = resume();
    assert!(ok, "{err}");
    // wall_time continues after a resume.
    let metrics = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let walls: Vec<f64> = metrics.lines().skip(1).map(|l| l.rsplit(',').next().unwrap().parse().unwrap()).collect();
    assert!(walls.windows(2).all(|w| w[1] >= w[0]), "wall_time went back: {walls:?}");
    // run.json has the start and the resume.
    let record = std::fs::read_to_string(run.join("run.json")).unwrap();
    assert!(
        record.contains("\"kind\": \"start\"")
            && record.contains("\"kind\": \"resume\"")
            && record.contains("\"commit\""),
        "{record}"
    );
}

#[test]
fn a_corrupt_checkpoint_file_is_named_and_an_edited_config_lists_its_changes() {
    let dir = scratch("corrupt");
    let run = short_run(&dir, 300);
    let run_arg = run.to_str().unwrap();
    let model = run.join("checkpoint/model.safetensors");
    let mut bytes = std::fs::read(&model).unwrap();
    let n = bytes.len();
    for i in 0..200 {
        bytes[n - 1 - i * 7] ^= 0x5a;
    }
    std::fs::write(&model, &bytes).unwrap();
    let (ok, _, err) = vdfp(&["eval", run_arg, "--episodes", "1", "--device", "cpu"], &[]);
    assert!(!ok && err.contains("model.safetensors") && err.contains("corrupt"), "{err}");
    let (ok, _, err) = vdfp(&["train", "--resume", run_arg, "--no-progress", "--device", "cpu"], &[]);
    assert!(!ok && err.contains("model.safetensors") && err.contains("corrupt"), "{err}");

    let run = short_run(&scratch("edited"), 300);
    let config = run.join("config.toml");
    let text = std::fs::read_to_string(&config).unwrap().replace("seed = 1", "seed = 7");
    std::fs::write(&config, text).unwrap();
    let (ok, _, err) = vdfp(&["eval", run.to_str().unwrap(), "--episodes", "1", "--device", "cpu"], &[]);
    assert!(!ok && err.contains("seed: 1 -> 7"), "{err}");
}

/// Slurm starts a sweep's array tasks at once, each opening the sweep folder
/// (and writing sweep.json when it is new): none may trip over another's
/// temporary file.
#[test]
fn array_tasks_started_at_once_share_a_new_sweep_folder() {
    let dir = scratch("array-at-once");
    let out = dir.join("sweep");
    let children: Vec<Child> = (0..4)
        .map(|i| {
            Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
                .args(["sweep", "smoke", "--out", out.to_str().unwrap(), "--device", "cpu", "--index", &i.to_string()])
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for child in children {
        let out = child.wait_with_output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let (_, listing, _) = vdfp(&["sweep", "smoke", "--out", out.to_str().unwrap(), "--list"], &[]);
    assert_eq!(listing.matches("Finished").count(), 4, "{listing}");
}

/// A power loss must leave the old or the new file, never neither: every
/// rename that puts a checkpoint or a run file in place is followed by a
/// sync of the folder it is in (traced with strace, which the set-up installs).
#[test]
fn renames_into_place_are_followed_by_a_sync_of_their_folder() {
    let dir = scratch("fsync");
    let log = dir.join("strace.log");
    let status = Command::new("strace")
        .args(["-f", "-y", "-qq", "-e", "trace=fsync,fdatasync,rename,renameat,renameat2", "-o", log.to_str().unwrap()])
        .arg(env!("CARGO_BIN_EXE_vdfp-gpu"))
        .args([
            "train",
            "--device",
            "cpu",
            "--no-progress",
            "--config",
            QUICK,
            "--algo",
            "ddpg",
            "--set",
            "total_steps=300",
            "--set",
            "run.checkpoint_every=100",
        ])
        .args(["--set", &format!("run.dir=\"{}\"", dir.join("runs").display())])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .expect("strace is installed (scripts/setup.sh installs it)");
    assert!(status.success());
    let run = run_folder(&dir.join("runs"));
    let run_path = run.display().to_string();
    let trace = std::fs::read_to_string(&log).unwrap();
    let lines: Vec<&str> = trace.lines().collect();
    let mut checked = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        let is_rename = line.contains("rename") && line.ends_with("= 0");
        let target = ["/checkpoint\"", "/config.toml\"", "/run.json\"", "/metrics.csv\""]
            .iter()
            .find(|t| line.contains(&format!("{run_path}{}", t)));
        if let (true, Some(target)) = (is_rename, target) {
            let synced = lines[i + 1..].iter().any(|l| l.contains("fsync(") && l.contains(&format!("<{run_path}>")));
            assert!(synced, "no sync of {run_path} after the rename to {target}:\n{line}");
            checked.push(*target);
        }
    }
    for target in ["/checkpoint\"", "/config.toml\"", "/run.json\""] {
        assert!(checked.contains(&target), "no rename to {target} traced: {checked:?}\n{trace}");
    }
}

/// A corrupt checkpoint next to an intact `checkpoint.old/` says so, with its step.
#[test]
fn a_corrupt_checkpoint_names_an_intact_checkpoint_old() {
    let dir = scratch("corrupt-old");
    let run = short_run(&dir, 300);
    let copy = |from: &Path, to: &Path| {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    };
    copy(&run.join("checkpoint"), &run.join("checkpoint.old"));
    let model = run.join("checkpoint/model.safetensors");
    let mut bytes = std::fs::read(&model).unwrap();
    let n = bytes.len();
    bytes[n - 10] ^= 0xff;
    std::fs::write(&model, &bytes).unwrap();
    let (ok, _, err) = vdfp(&["eval", run.to_str().unwrap(), "--episodes", "1", "--device", "cpu"], &[]);
    assert!(
        !ok && err.contains("model.safetensors is corrupt") && err.contains("checkpoint.old is intact (step 300)"),
        "{err}"
    );
}

/// The arguments of a short DDPG quick-config run into `dir`.
fn quick_ddpg(dir: &Path, steps: u64, checkpoint_every: u64) -> Vec<String> {
    [
        "train",
        "--device",
        "cpu",
        "--no-progress",
        "--config",
        QUICK,
        "--algo",
        "ddpg",
        "--set",
        &format!("total_steps={steps}"),
        "--set",
        &format!("run.checkpoint_every={checkpoint_every}"),
        "--set",
        &format!("run.dir=\"{}\"", dir.display()),
    ]
    .map(String::from)
    .into()
}

#[test]
fn a_failed_write_to_stdout_or_stderr_never_costs_training() {
    // A log on a full disk (/dev/full), then a closed pipe (`... | head`), on both streams.
    for case in ["full", "closed"] {
        let dir = scratch(&format!("log-{case}"));
        let (out, err) = match case {
            "full" => (
                Stdio::from(std::fs::File::create("/dev/full").unwrap()),
                Stdio::from(std::fs::File::create("/dev/full").unwrap()),
            ),
            _ => (Stdio::piped(), Stdio::piped()),
        };
        let mut child = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
            .args(quick_ddpg(&dir, 600, 0))
            .stdout(out)
            .stderr(err)
            .spawn()
            .unwrap();
        // Closing the read ends before the run prints anything.
        drop(child.stdout.take());
        drop(child.stderr.take());
        let status = child.wait().unwrap();
        assert!(status.success(), "{case}: {status}");
        let run = run_folder(&dir);
        assert_eq!(state_json(&run)["step"].as_u64(), Some(600), "{case}: the final checkpoint is written");
    }
}

#[test]
fn a_repeated_stop_signal_is_one_request_and_quitting_now_names_the_resume_step() {
    // GNU timeout signals the process, then its group: two SIGTERMs at once are one request.
    let dir = scratch("signal-twice");
    let args = quick_ddpg(&dir, 5000, 0);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let (child, rx) = start_paused(&args, 300);
    signal(&child, "TERM");
    signal(&child, "TERM");
    let (ok, out) = finish(child, rx);
    assert!(ok && out.contains("stopped (checkpoint written)"), "{out}");
    let run = run_folder(&dir);
    let step = state_json(&run)["step"].as_u64().unwrap();
    let (ok, _, err) = vdfp(&["train", "--device", "cpu", "--no-progress", "--resume", run.to_str().unwrap()], &[]);
    assert!(ok, "the checkpoint of step {step} resumes: {err}");

    // A second signal later means quit now: the last checkpoint stays, and the message names its step.
    for checkpoint_every in [100, 0] {
        let dir = scratch(&format!("signal-quit-{checkpoint_every}"));
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"));
        cmd.args(quick_ddpg(&dir, 5000, checkpoint_every)).env("VDFP_PAUSE_AT_STEP", "500").env("VDFP_PAUSE_HOLD", "1");
        let mut child = cmd.stderr(Stdio::piped()).stdout(Stdio::null()).spawn().unwrap();
        let mut stderr = BufReader::new(child.stderr.take().unwrap());
        let mut line = String::new();
        while !line.starts_with("paused at step") {
            line.clear();
            assert!(stderr.read_line(&mut line).unwrap() > 0, "never paused");
        }
        signal(&child, "TERM");
        std::thread::sleep(Duration::from_millis(2500));
        signal(&child, "TERM");
        let mut rest = String::new();
        std::io::Read::read_to_string(&mut stderr, &mut rest).unwrap();
        let status = child.wait().unwrap();
        assert_eq!(status.code(), Some(130), "{rest}");
        let run = run_folder(&dir);
        if checkpoint_every > 0 {
            let step = state_json(&run)["step"].as_u64().unwrap();
            assert!(rest.contains(&format!("resumes from step {step}")) && rest.contains("train --resume"), "{rest}");
            let (ok, _, err) =
                vdfp(&["train", "--device", "cpu", "--no-progress", "--resume", run.to_str().unwrap()], &[]);
            assert!(ok, "{err}");
        } else {
            assert!(rest.contains("no checkpoint written yet") && !rest.contains("train --resume"), "{rest}");
        }
    }
}

#[test]
fn path_arguments_that_are_not_utf8_train_and_resume() {
    use std::os::unix::ffi::OsStrExt;
    let dir = scratch("non-utf8");
    let config = dir.join(std::ffi::OsStr::from_bytes(b"quick-\xff.toml"));
    std::fs::copy(QUICK, &config).unwrap();
    let runs = dir.join("runs");
    let status = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
        .args(["train", "--device", "cpu", "--no-progress", "--algo", "ddpg", "--set", "total_steps=300"])
        .arg("--set")
        .arg(format!("run.dir=\"{}\"", runs.display()))
        .arg("--config")
        .arg(&config)
        .output()
        .unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let run = run_folder(&runs);
    let moved = runs.join(std::ffi::OsStr::from_bytes(b"run-\xfe"));
    std::fs::rename(&run, &moved).unwrap();
    let status = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
        .args(["train", "--device", "cpu", "--no-progress", "--set", "total_steps=600", "--resume"])
        .arg(&moved)
        .output()
        .unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    assert_eq!(state_json(&moved)["step"].as_u64(), Some(600));
    let provenance = std::fs::read_to_string(moved.join("run.json")).unwrap();
    assert!(provenance.contains("quick-\u{fffd}.toml") && provenance.contains("run-\u{fffd}"), "{provenance}");
}

#[test]
fn a_missing_or_unreadable_manifest_is_damage_and_never_skips_the_checks() {
    let dir = scratch("manifest");
    let run = short_run(&dir, 300);
    let run_arg = run.to_str().unwrap();
    let manifest = run.join("checkpoint/manifest.json");
    let saved = std::fs::read(&manifest).unwrap();
    let eval = || vdfp(&["eval", run_arg, "--episodes", "1", "--device", "cpu"], &[]);
    std::fs::remove_file(&manifest).unwrap();
    let (ok, _, err) = eval();
    assert!(!ok && err.contains("manifest.json") && err.contains("missing"), "{err}");
    // Something that is not a readable file at its place (here a folder) is an error too.
    std::fs::create_dir(&manifest).unwrap();
    let (ok, _, err) = eval();
    assert!(!ok && err.contains("manifest.json"), "{err}");
    std::fs::remove_dir(&manifest).unwrap();
    std::fs::write(&manifest, saved).unwrap();
    let (ok, _, err) = eval();
    assert!(ok, "{err}");
}

#[test]
fn logs_that_contradict_the_checkpoint_are_refused_and_a_torn_row_is_dropped() {
    let dir = scratch("logs");
    let mut args = quick_ddpg(&dir, 300, 100);
    args.extend(["--set".into(), "run.eval_every=100".into()]);
    let (ok, _, err) = vdfp(&args.iter().map(String::as_str).collect::<Vec<_>>(), &[]);
    assert!(ok, "{err}");
    let run = run_folder(&dir);
    let run_arg = run.to_str().unwrap();
    let resume =
        || vdfp(&["train", "--resume", run_arg, "--set", "total_steps=600", "--no-progress", "--device", "cpu"], &[]);
    let (metrics, evals) = (run.join("metrics.csv"), run.join("eval.csv"));
    let (metrics_good, evals_good) =
        (std::fs::read_to_string(&metrics).unwrap(), std::fs::read_to_string(&evals).unwrap());

    // A contradiction after the checkpoint's own episode row: episode 2 again, at the end.
    let second_row = metrics_good.lines().nth(2).unwrap();
    std::fs::write(&metrics, format!("{metrics_good}{second_row}\n")).unwrap();
    let (ok, _, err) = resume();
    assert!(!ok && err.contains("has episode 2 at step"), "{err}");
    std::fs::write(&metrics, &metrics_good).unwrap();

    // eval.csv emptied to its header, or a symbolic link: refused, naming it.
    std::fs::write(&evals, format!("{}\n", evals_good.lines().next().unwrap())).unwrap();
    let (ok, _, err) = resume();
    assert!(!ok && err.contains("eval.csv holds 0"), "{err}");
    let copy = dir.join("eval-copy.csv");
    std::fs::write(&copy, &evals_good).unwrap();
    std::fs::remove_file(&evals).unwrap();
    std::os::unix::fs::symlink(&copy, &evals).unwrap();
    let (ok, _, err) = resume();
    assert!(!ok && err.contains("symbolic link"), "{err}");
    std::fs::remove_file(&evals).unwrap();
    std::fs::write(&evals, &evals_good).unwrap();

    // A row torn by a crash after the checkpoint (no newline, cut short) is dropped at resume.
    std::fs::write(&metrics, format!("{metrics_good}3")).unwrap();
    let (ok, _, err) = resume();
    assert!(ok, "{err}");
    let text = std::fs::read_to_string(&metrics).unwrap();
    let width = text.lines().next().unwrap().split(',').count();
    assert!(text.lines().all(|l| l.split(',').count() == width), "a torn row survived:\n{text}");
    assert!(text.starts_with(&metrics_good), "rows before the checkpoint were kept as they were");
    let (ok, out, err) = vdfp(&["report", dir.to_str().unwrap()], &[]);
    assert!(ok && out.contains("report of 1 runs"), "{out}{err}");
}

#[test]
fn two_workers_on_one_run_never_both_train_it() {
    let dir = scratch("two-workers");
    let out = dir.join("sweep");
    let out_arg = out.to_str().unwrap();
    let index = ["sweep", "smoke", "--out", out_arg, "--device", "cpu", "--index", "0"];
    // The first worker's run holds still at step 100 until it is stopped.
    let mut first = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
        .args(index)
        .env("VDFP_PAUSE_AT_STEP", "100")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = BufReader::new(first.stderr.take().unwrap());
    let mut line = String::new();
    while !line.starts_with("paused at step") {
        line.clear();
        assert!(stderr.read_line(&mut line).unwrap() > 0, "the first worker never paused");
    }
    let (ok, _, err) = vdfp(&index, &[]);
    assert!(!ok && err.contains("being trained by another sweep worker"), "{err}");
    // So does a whole sweep beside it: the claimed run is refused, not doubled.
    let (ok, _, err) = vdfp(&["sweep", "smoke", "--out", out_arg, "--device", "cpu"], &[]);
    assert!(!ok && err.contains("being trained by another sweep worker"), "{err}");
    // Stopping the first worker's run (its train child, which has the pause; its pid is in the run's lock) lets it checkpoint.
    let parent = out.join("runs/InvertedPendulum-v5__ddpg__seed1");
    let lock = std::fs::read_to_string(run_folder(&parent).join(".lock")).unwrap();
    let pid = lock.split_whitespace().next().unwrap();
    assert!(Command::new("kill").args(["-TERM", pid]).status().unwrap().success());
    first.wait().unwrap();
    let folders = std::fs::read_dir(out.join("runs/InvertedPendulum-v5__ddpg__seed1"))
        .unwrap()
        .filter(|e| e.as_ref().unwrap().path().is_dir())
        .count();
    assert_eq!(folders, 1, "one run folder for the run");
}

#[test]
fn the_same_run_given_twice_to_together_is_refused() {
    let dir = scratch("together-twice");
    let config = dir.join("a.toml");
    std::fs::write(
        &config,
        format!(
            "algo = \"ddpg\"\n[env]\ntask = \"InvertedPendulum-v5\"\n[run]\ndir = \"{}\"\n",
            dir.join("runs").display()
        ),
    )
    .unwrap();
    let path = config.to_str().unwrap();
    let (ok, _, err) = vdfp(&["train", "--device", "cpu", "--together", path, "--together", path], &[]);
    assert!(!ok && err.contains("seed 1 is given twice"), "{err}");
    assert!(!dir.join("runs").exists(), "no run folder is made");
}

#[test]
fn slurm_values_cannot_inject_lines_and_percent_signs_in_out_stay_literal() {
    let dir = scratch("slurm-values");
    let bin = dir.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    // An sbatch that records its arguments, one a line.
    let fake = bin.join("sbatch");
    let args_file = dir.join("sbatch-args");
    std::fs::write(&fake, format!("#!/bin/bash\nprintf '%s\\n' \"$@\" > {:?}\necho 5\n", args_file)).unwrap();
    assert!(Command::new("chmod").args(["+x", fake.to_str().unwrap()]).status().unwrap().success());
    let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap());
    let sweep = |out: &Path, extra: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
            .args(["sweep", "smoke", "--out", out.to_str().unwrap(), "--slurm"])
            .args(extra)
            .env("PATH", &path)
            .output()
            .unwrap();
        (out.status.success(), String::from_utf8_lossy(&out.stderr).to_string())
    };
    let out = dir.join("sweep");
    for (flag, bad) in [("--partition", "gpu\ntouch /tmp/owned"), ("--time", "1:00:00\necho hi"), ("--time", "")] {
        let (ok, err) = sweep(&out, &[flag, bad]);
        assert!(!ok && err.contains("is not a valid Slurm value"), "{flag} {bad:?}: {err}");
        assert!(!out.join("slurm-array.sh").exists(), "{flag}: no script is written");
    }
    let (ok, err) = sweep(&out, &["--partition", "gpu,debug", "--time", "1-12:00:00"]);
    assert!(ok, "{err}");
    // A `%` of the folder's own reaches sbatch's --output doubled (literal); a backslash is refused.
    let percent = dir.join("sweep%j");
    let (ok, err) = sweep(&percent, &[]);
    assert!(ok, "{err}");
    let args = std::fs::read_to_string(&args_file).unwrap();
    assert!(args.contains("sweep%%j/logs/slurm-%A_%a.log"), "{args}");
    let (ok, err) = sweep(&dir.join("back\\slash"), &[]);
    assert!(!ok && err.contains("backslash"), "{err}");
}

#[test]
fn unbounded_inputs_are_refused_before_they_allocate() {
    let dir = scratch("unbounded");
    let run = short_run(&dir, 300);
    let run_arg = run.to_str().unwrap();
    // act: a stream with no newline, and a value beyond f32 (it would act as if it were 0 or inf).
    let (ok, _, err) = vdfp(&["act", run_arg, "--input", "/dev/zero"], &[]);
    assert!(!ok && err.contains("longer than"), "{err}");
    let big = dir.join("big.jsonl");
    std::fs::write(&big, "[1e39, 0, 0, 0, 0]\n").unwrap();
    let (ok, _, err) = vdfp(&["act", run_arg, "--input", big.to_str().unwrap()], &[]);
    assert!(!ok && err.contains("beyond the range of f32"), "{err}");
    // Evaluations: a bound on episodes (each evaluation has 1000 episode seeds), from the CLI and the config.
    let (ok, _, err) = vdfp(&["eval", run_arg, "--episodes", "100000", "--device", "cpu"], &[]);
    assert!(!ok && err.contains("at most 1000"), "{err}");
    let (ok, _, err) = vdfp(&["train", "--print-config", "--set", "run.eval_episodes=100000"], &[]);
    assert!(!ok && err.contains("run.eval_episodes must be at most 1000"), "{err}");
    // A syntax error in a 10 MB config says where, briefly.
    let huge = dir.join("huge.toml");
    std::fs::write(&huge, format!("algo = \"{}", "x".repeat(10_000_000))).unwrap();
    let (ok, _, err) = vdfp(&["train", "--print-config", "--config", huge.to_str().unwrap()], &[]);
    assert!(!ok && err.contains("not valid TOML") && err.len() < 10_000, "{} bytes of stderr", err.len());
}

#[test]
fn errors_name_their_cause() {
    let dir = scratch("causes");
    // A missing config file: the configs that exist, by name.
    let (ok, _, err) = vdfp(&["train", "--print-config", "--config", "halfcheeta.toml"], &[]);
    assert!(!ok && err.contains("does not exist") && err.contains("halfcheetah.toml"), "{err}");
    // A start state the simulation cannot hold is the task's settings, not diverged training.
    let run_dir = format!("run.dir=\"{}\"", dir.display());
    let args = ["train", "--device", "cpu", "--no-progress", "--config", QUICK, "--set", &run_dir];
    let (ok, _, err) = vdfp(&[&args[..], &["--set", "env.params.reset_noise_scale=1e300"]].concat(), &[]);
    assert!(!ok && err.contains("simulation is unstable") && err.contains("reset_noise_scale = 1e300"), "{err}");
    assert!(!err.contains("training diverged"), "{err}");
    // A memory refusal caused by the episode length names that key too.
    let (ok, _, err) = vdfp(
        &[&args[..], &["--set", "env.params.max_episode_steps=2000000000", "--set", "total_steps=10"]].concat(),
        &[],
    );
    assert!(!ok && err.contains("env.params.max_episode_steps = 2000000000"), "{err}");
    // Sizes no machine holds are refused by name, never as a wrapped size or a panic.
    for set in [
        "vdfp.batch_size=1000000000000000000",
        "vdfp.batch_size=10000000000000000",
        "vdfp.actor_hidden=[1000000000000000000]",
    ] {
        let (ok, _, err) = vdfp(&[&args[..], &["--set", set]].concat(), &[]);
        let key = set.split('=').next().unwrap();
        assert!(!ok && err.contains(key) && err.contains("262144") && !err.contains("panicked"), "{set}: {err}");
    }
    // The largest sizes allowed give a memory refusal whose total is at least its largest tensor.
    let huge = ["--set", "vdfp.batch_size=262144", "--set", "vdfp.window=262144", "--set", "vdfp.lstm_hidden=262144"];
    let (ok, _, err) = vdfp(&[&args[..], &huge[..]].concat(), &[]);
    assert!(!ok && !err.contains("panicked"), "{err}");
    let gib = |text: &str| -> f64 { text.trim().trim_end_matches(" GiB").trim_end_matches(',').parse().unwrap() };
    let total = gib(err.split("tensors need ").nth(1).unwrap().split(", more than").next().unwrap());
    let largest = err.split("the largest are ").nth(1).unwrap().split(", ").next().unwrap();
    let largest = gib(largest.split_once(' ').unwrap().1);
    assert!(total >= largest, "total {total} GiB below the largest tensor's {largest} GiB: {err}");
}

#[test]
fn a_stop_signal_to_a_sweep_worker_reaches_its_run() {
    // What Slurm's `--signal=B:TERM@120` does: SIGTERM to the batch script, which is `sweep --index`.
    let dir = scratch("worker-signal");
    let out = dir.join("sweep");
    let mut worker = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"))
        .args(["sweep", "smoke", "--out", out.to_str().unwrap(), "--device", "cpu", "--index", "1"])
        .env("VDFP_PAUSE_AT_STEP", "100")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = BufReader::new(worker.stderr.take().unwrap());
    let mut line = String::new();
    while !line.starts_with("paused at step") {
        line.clear();
        assert!(stderr.read_line(&mut line).unwrap() > 0, "the worker's run never paused");
    }
    signal(&worker, "TERM");
    let status = worker.wait().unwrap();
    assert!(status.success(), "{status}");
    let (_, listing, _) = vdfp(&["sweep", "smoke", "--out", out.to_str().unwrap(), "--list"], &[]);
    assert!(listing.lines().nth(1).unwrap().contains("Interrupted"), "the run checkpointed and stopped:\n{listing}");
}

#[test]
fn small_frictions_a_list_that_makes_nothing_and_a_run_dir_inside_a_run() {
    let dir = scratch("frictions");
    let typo = dir.join("sweeps/mian");
    let (ok, listing, _) = vdfp(&["sweep", "smoke", "--out", typo.to_str().unwrap(), "--list"], &[]);
    assert!(ok && listing.contains("NotStarted") && !typo.exists(), "--list made {}", typo.display());
    let run = short_run(&dir, 300);
    let args = quick_ddpg(&run, 300, 0);
    let (ok, _, err) = vdfp(&args.iter().map(String::as_str).collect::<Vec<_>>(), &[]);
    assert!(!ok && err.contains("run.dir is itself a run folder"), "{err}");
}

/// `vdfp-gpu args` run as the unprivileged user `nobody` (through setpriv),
/// for folders only root may read; None where this process is not root.
fn vdfp_as_nobody(args: &[&str]) -> Option<(bool, String)> {
    let root = Command::new("id").arg("-u").output().ok().is_some_and(|o| o.stdout.starts_with(b"0\n"));
    if !root || !Path::new("/usr/bin/setpriv").exists() {
        return None;
    }
    let out = Command::new("/usr/bin/setpriv")
        .args(["--reuid=65534", "--regid=65534", "--clear-groups", env!("CARGO_BIN_EXE_vdfp-gpu")])
        .args(args)
        .env("HOME", "/tmp")
        .output()
        .expect("run vdfp-gpu as nobody");
    Some((out.status.success(), String::from_utf8_lossy(&out.stderr).into()))
}

#[test]
fn an_unreadable_run_folder_or_checkpoint_is_named_with_its_cause() {
    let dir = scratch("unreadable");
    let run = short_run(&dir, 300);
    let chmod =
        |path: &Path, mode: &str| assert!(Command::new("chmod").arg(mode).arg(path).status().unwrap().success());
    let eval = ["eval", run.to_str().unwrap(), "--episodes", "1", "--device", "cpu"];
    // A checkpoint folder nobody may read is not "no checkpoint".
    chmod(&run.join("checkpoint"), "700");
    if run.join("checkpoint.old").exists() {
        chmod(&run.join("checkpoint.old"), "700");
    }
    let Some((ok, err)) = vdfp_as_nobody(&eval) else {
        eprintln!("skipped: needs root (to run vdfp-gpu as another user) and setpriv");
        return;
    };
    assert!(!ok && err.contains("Permission denied") && !err.contains("no complete checkpoint"), "{err}");
    // Nor is a run folder nobody may read "no config.toml".
    chmod(&run, "700");
    let (ok, err) = vdfp_as_nobody(&eval).unwrap();
    assert!(!ok && err.contains("Permission denied") && !err.contains("no config.toml"), "{err}");
    // A file where the checkpoint folder should be is named too.
    chmod(&run, "755");
    let _ = std::fs::remove_dir_all(run.join("checkpoint.old"));
    let _ = Command::new("chmod").args(["-R", "755"]).arg(run.join("checkpoint")).status();
    std::fs::remove_dir_all(run.join("checkpoint")).unwrap();
    std::fs::write(run.join("checkpoint"), "not a folder").unwrap();
    let (ok, _, err) = vdfp(&eval, &[]);
    assert!(!ok && !err.contains("no complete checkpoint"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
