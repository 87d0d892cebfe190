//! The binary's commands as a user runs them.

use std::process::Command;

fn vdfp(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu")).args(args).output().expect("run vdfp-gpu");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

#[test]
fn info_lists_adapters_and_the_auto_choice() {
    let (ok, out, err) = vdfp(&["info"]);
    assert!(ok, "{err}");
    assert!(out.contains("MuJoCo 3.17.0"), "{out}");
    assert!(out.contains("--device auto"), "{out}");
    // CI installs lavapipe: the CPU adapter must be listed and resolvable.
    assert!(out.contains("type Cpu"), "{out}");
    assert!(!out.contains("--device cpu-adapter -> unavailable"), "{out}");
}

#[test]
fn bench_kernels_prints_a_table_for_each_executor() {
    let (ok, out, err) = vdfp(&["bench", "kernels", "--quick", "--budget-ms", "1"]);
    assert!(ok, "{err}");
    for kernel in ["dense_forward", "conv_bank_forward", "conv_bank_backward_filter", "adam", "highway_forward"] {
        assert!(out.contains(&format!("| {kernel} |")), "{kernel} missing:\n{out}");
    }
    assert!(out.contains("native CPU twin") && out.contains("llvmpipe"), "{out}");
    assert!(out.contains("GFLOP/s"));
}

#[test]
fn bench_kernels_filter_keeps_matching_cases_and_rejects_none() {
    let (ok, out, err) =
        vdfp(&["bench", "kernels", "--quick", "--device", "cpu", "--budget-ms", "1", "--filter", "highway"]);
    assert!(ok, "{err}");
    assert!(out.contains("| highway_forward |") && !out.contains("| dense_forward |"), "{out}");
    let (ok, _, err) = vdfp(&["bench", "kernels", "--filter", "no_such_kernel"]);
    assert!(!ok && err.contains("--filter \"no_such_kernel\" matches no benchmark case"), "{err}");
}

#[test]
fn unknown_device_is_a_clear_error() {
    let (ok, _, err) = vdfp(&["bench", "kernels", "--device", "tpu"]);
    assert!(!ok);
    assert!(err.contains("unknown --device \"tpu\""), "{err}");
    let (ok, _, err) = vdfp(&["bench", "kernels", "--budget-ms", "0"]);
    assert!(!ok && err.contains("budget-ms"), "{err}");
}

#[test]
fn train_print_config_shows_the_papers_defaults() {
    let (ok, out, err) = vdfp(&["train", "--print-config"]);
    assert!(ok, "{err}");
    for line in [
        "task = \"HalfCheetah-v5\"",
        "kl_weight = 1000.0",
        "generative_noise_clip = 0.2",
        "batch_size = 64",
        "window = 64",
        "lr_actor = 0.00025",
        "conv_filters = [\n    20,",
    ] {
        assert!(out.contains(line), "{line} missing from:\n{out}");
    }
    let (ok, out, _) = vdfp(&[
        "train",
        "--config",
        concat!(env!("CARGO_MANIFEST_DIR"), "/configs/walker2d.toml"),
        "--set",
        "vdfp.lr_actor=1e-4",
        "--print-config",
    ]);
    assert!(ok);
    assert!(
        out.contains("task = \"Walker2d-v5\"") && out.contains("window = 256") && out.contains("lr_actor = 0.0001"),
        "{out}"
    );
}

#[test]
fn train_rejects_bad_configs_with_the_key_named() {
    let cases: [(&[&str], &str); 17] = [
        (&["--algo", "dqn"], "known algorithms: vdfp, ddpg, ddsr, ppo, a2c, td3, sac"),
        (&["--algo", "sac", "--set", "sac.log_std_min=3"], "must be below sac.log_std_max"),
        (&["--algo", "sac", "--set", "sac.lr_alpha=0"], "sac.lr_alpha must be a positive number"),
        (&["--algo", "a2c", "--set", "a2c.clip=0.2"], "A2C does not clip"),
        (&["--algo", "ppo", "--set", "ppo.min_steps_per_update=10"], "at least ppo.batch_size"),
        (&["--algo", "ddsr", "--set", "ddsr.representation_dim=0"], "ddsr.representation_dim"),
        (&["--algo", "ppo", "--set", "ppo.gae_lamda=0.9"], "did you mean ppo.gae_lambda"),
        (
            &["--set", "vdfp.conditioning=product"],
            "vdfp.conditioning: unknown variant `product`, expected `pairwise` or `concat`",
        ),
        (&["--set", "vdfp.window=\"x\""], "vdfp.window: invalid type"),
        (&["--set", "vdfp.conv_heights=[1, \"a\"]"], "vdfp.conv_heights[1]: invalid type"),
        (&["--set", "vdfp.lr_actr=1e-4"], "did you mean vdfp.lr_actor"),
        (&["--set", "vdfp.lr_actor=-1"], "vdfp.lr_actor must be a positive number"),
        (&["--set", "vdfp.window=100"], "multiple of 64"),
        (&["--set", "vdfp.batch_size=0"], "batch_size must be at least 1"),
        (&["--set", "env.task=Ant-v5"], "known tasks"),
        (&["--set", "env.delay=sum:x"], "sum:D"),
        (&["--set", "nonsense"], "expected KEY=VALUE"),
    ];
    for (args, needle) in cases {
        let mut all = vec!["train", "--print-config"];
        all.extend_from_slice(args);
        let (ok, _, err) = vdfp(&all);
        assert!(!ok, "{args:?} was accepted");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
    let (ok, _, err) = vdfp(&["train", "--config", "/nonexistent/x.toml"]);
    assert!(!ok && err.contains("/nonexistent/x.toml"), "{err}");
}

#[test]
fn env_replay_prints_one_json_line_per_step_and_stops_at_termination() {
    let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/env/Hopper-v5__random.json");
    let (ok, out, err) = vdfp(&["env", "replay", "--task", "Hopper-v5", "--input", fixture]);
    assert!(ok, "{err}");
    let lines: Vec<serde_json::Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let golden: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture).unwrap()).unwrap();
    assert_eq!(lines.len(), golden["steps"].as_array().unwrap().len());
    assert_eq!(lines.last().unwrap()["terminated"], true);
    assert_eq!(lines[0]["obs"], golden["steps"][0]["obs"]);
    assert!(lines[0]["info"]["reward_survive"].is_number());
}

#[test]
fn env_replay_bad_file_names_the_field_and_fails() {
    let dir = std::env::temp_dir().join(format!("vdfp-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad.json");
    std::fs::write(&path, r#"{"qpos": [0, 0], "qvel": [0, 0], "actions": [[0.1], ["x"]]}"#).unwrap();
    let (ok, _, err) = vdfp(&["env", "replay", "--task", "InvertedPendulum-v5", "--input", path.to_str().unwrap()]);
    assert!(!ok);
    assert!(err.contains("actions[1][0] is not a number"), "{err}");
    let (ok, _, err) = vdfp(&["env", "replay", "--task", "Ant-v5", "--input", path.to_str().unwrap()]);
    assert!(!ok && err.contains("known tasks"), "{err}");
    let (ok, _, err) =
        vdfp(&["env", "replay", "--task", "Hopper-v5", "--input", dir.join("missing.json").to_str().unwrap()]);
    assert!(!ok && err.contains("missing.json"), "{err}");
}

#[test]
fn env_rollout_reports_rates_and_returns() {
    let (ok, out, err) = vdfp(&["env", "rollout", "--task", "InvertedPendulum-v5", "--seed", "1", "--steps", "2000"]);
    assert!(ok, "{err}");
    assert!(out.contains("bare MuJoCo") && out.contains("EnvRunner") && out.contains("steps/s"), "{out}");
    assert!(out.contains("mean episode return:"), "{out}");
}

/// Gymnasium's half_cheetah.xml raises MuJoCo's `settotalmass` deprecation
/// on every load: it stays out of the output. Other warnings (an unstable
/// simulation here) are still shown.
#[test]
fn gymnasiums_own_xml_warning_is_quiet_and_other_mujoco_warnings_are_not() {
    let (ok, _, err) = vdfp(&["env", "rollout", "--task", "HalfCheetah-v5", "--steps", "20"]);
    assert!(ok && !err.contains("settotalmass"), "{err}");
    let dir = std::env::temp_dir().join(format!("vdfp-cli-warnings-{}", std::process::id()));
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/quick.toml");
    let run_dir = format!("run.dir=\"{}\"", dir.display());
    let args = [
        "train",
        "--device",
        "cpu",
        "--no-progress",
        "--config",
        config,
        "--algo",
        "ddpg",
        "--set",
        "env.params.reset_noise_scale=1e10",
        "--set",
        "total_steps=20",
        "--set",
        &run_dir,
    ];
    let (ok, _, err) = vdfp(&args);
    assert!(ok && err.contains("MuJoCo warning") && err.contains("unstable"), "{err}");
}

/// Without a terminal (as under nohup or sbatch) a run prints plain progress
/// lines, every `--progress-every` seconds and at every evaluation.
#[test]
fn a_redirected_run_logs_progress_lines() {
    let dir = std::env::temp_dir().join(format!("vdfp-cli-progress-{}", std::process::id()));
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/quick.toml");
    let run_dir = format!("run.dir=\"{}\"", dir.display());
    let args = [
        "train",
        "--device",
        "cpu",
        "--config",
        config,
        "--algo",
        "ddpg",
        "--set",
        "total_steps=3000",
        "--set",
        "run.eval_every=1000",
        "--set",
        "ddpg.random_steps=1000",
        "--set",
        &run_dir,
        "--progress-every",
        "0.05",
    ];
    let (ok, _, err) = vdfp(&args);
    assert!(ok, "{err}");
    assert!(err.contains("training InvertedPendulum-v5 with ddpg from step 0 to 3000"), "{err}");
    // The estimate measures the learning phase only: random collection runs many times faster.
    let estimated_at = |err: &str| -> u64 {
        let line = err.lines().find(|l| l.starts_with("estimated time to go at step ")).expect(err);
        line.trim_start_matches("estimated time to go at step ").split(':').next().unwrap().parse().unwrap()
    };
    assert!(estimated_at(&err) >= 1100 && err.contains("steps/s while training"), "{err}");
    assert_eq!(err.matches(": evaluation ").count(), 3, "a line per evaluation:\n{err}");
    assert!(
        err.lines().filter(|l| l.contains("steps/s") && l.contains("ETA")).count() >= 2,
        "timed progress lines:\n{err}"
    );
    // quick.toml stops at an evaluation of 950, so the estimates are bounds.
    assert!(err.contains("estimated time to go at step ") && err.contains(": at most "), "{err}");
    assert!(err.lines().filter(|l| l.contains("| ETA at most ")).count() >= 2, "timed progress lines:\n{err}");
    // Without a stop return (the embedded default) they are not.
    let unbounded: Vec<&str> = args
        .iter()
        .copied()
        .filter(|&a| a != "--config" && a != config)
        .chain(["--set", "env.task=\"InvertedPendulum-v5\""])
        .collect();
    let (ok, _, err) = vdfp(&unbounded);
    assert!(ok, "{err}");
    assert!(err.contains("estimated time to go at step ") && !err.contains("at most"), "{err}");
    // A resumed run measures its own steps, not those before its resume (which took no time in this process).
    let resumed = std::env::temp_dir().join(format!("vdfp-cli-progress-resume-{}", std::process::id()));
    let resumed_dir = format!("run.dir=\"{}\"", resumed.display());
    let first: Vec<&str> = unbounded.iter().map(|&a| if a == run_dir { resumed_dir.as_str() } else { a }).collect();
    let out =
        Command::new(env!("CARGO_BIN_EXE_vdfp-gpu")).args(&first).env("VDFP_STOP_AFTER_STEP", "2000").output().unwrap();
    assert!(out.status.success(), "{out:?}");
    let folder = std::fs::read_dir(&resumed).unwrap().map(|e| e.unwrap().path()).find(|p| p.is_dir()).unwrap();
    let (ok, _, err) =
        vdfp(&["train", "--resume", folder.to_str().unwrap(), "--device", "cpu", "--progress-every", "0.05"]);
    assert!(ok && err.contains("from step 200"), "{err}");
    assert!(estimated_at(&err) >= 2100, "{err}");
    let _ = std::fs::remove_dir_all(&resumed);
}

/// docs/configuration.md lists every key with its default and meaning, as `--print-config --explain` prints them.
#[test]
fn the_configuration_reference_is_current() {
    let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/configuration.md")).unwrap();
    let block = doc.split("```toml\n").nth(1).and_then(|rest| rest.split("```").next()).expect("a toml block");
    let (ok, out, err) = vdfp(&["train", "--print-config", "--explain"]);
    assert!(ok, "{err}");
    assert_eq!(block.trim(), out.trim(), "docs/configuration.md is stale: run `bash scripts/config_reference.sh`");
}
