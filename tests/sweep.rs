//! `vdfp-gpu sweep` and `vdfp-gpu report` end to end on the smoke suite:
//! runs as separate processes, finished runs skipped, interrupted ones
//! resumed, and the bad inputs (unknown suite, a folder of another suite or
//! version, corrupt metrics, sbatch missing or refusing) as clear errors.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

fn vdfp(args: &[&str], envs: &[(&str, &str)]) -> (bool, String, String) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"));
    cmd.args(args);
    for (k, v) in envs {
        cmd.env(k, v);
    }
    let out = cmd.output().expect("run vdfp-gpu");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vdfp-sweep-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn run_folders(sweep: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for parent in std::fs::read_dir(sweep.join("runs")).unwrap().map(|e| e.unwrap().path()).filter(|p| p.is_dir()) {
        out.extend(std::fs::read_dir(parent).unwrap().map(|e| e.unwrap().path()).filter(|p| p.is_dir()));
    }
    out.sort();
    out
}

fn smoke(dir: &Path, extra: &[&str], envs: &[(&str, &str)]) -> (bool, String, String) {
    let mut args = vec!["sweep", "smoke", "--out", dir.to_str().unwrap(), "--device", "cpu", "--jobs", "2"];
    args.extend_from_slice(extra);
    vdfp(&args, envs)
}

#[test]
fn a_sweep_runs_skips_finished_runs_resumes_interrupted_ones_and_reports() {
    let dir = scratch("resume");
    // Every run stops early (as if interrupted) and leaves a checkpoint.
    let (ok, out, err) = smoke(&dir, &[], &[("VDFP_STOP_AFTER_STEP", "150")]);
    assert!(ok, "{out}{err}");
    let (_, listing, _) = vdfp(&["sweep", "smoke", "--out", dir.to_str().unwrap(), "--list"], &[]);
    assert_eq!(listing.matches("Interrupted").count(), 4, "{listing}");
    // The same command again resumes all four from their checkpoints.
    let (ok, out, err) = smoke(&dir, &[], &[]);
    assert!(ok && out.contains("4 of 4 runs to do"), "{out}{err}");
    let runs = run_folders(&dir);
    assert_eq!(runs.len(), 4, "one run folder per run: {runs:?}");
    for name in ["InvertedPendulum-v5__ddpg__seed1", "InvertedPendulum-v5__ppo__seed2"] {
        let log = std::fs::read_to_string(dir.join("logs").join(format!("{name}.log"))).unwrap();
        assert!(log.contains("resumed at step") && log.contains("finished at step 400"), "{log}");
    }
    // Finished runs are skipped.
    let (ok, out, _) = smoke(&dir, &[], &[]);
    assert!(ok && out.contains("0 of 4 runs to do"), "{out}");
    // A run that died before its first checkpoint is started over, the partial folder kept aside.
    let parent = dir.join("runs/InvertedPendulum-v5__ppo__seed1");
    std::fs::remove_dir_all(&parent).unwrap();
    std::fs::create_dir_all(parent.join("InvertedPendulum-v5__ppo__1__0")).unwrap();
    std::fs::write(parent.join("InvertedPendulum-v5__ppo__1__0/metrics.csv"), "step\n").unwrap();
    let (ok, out, err) = smoke(&dir, &[], &[]);
    assert!(ok && out.contains("1 of 4 runs to do"), "{out}{err}");
    let aside: Vec<PathBuf> = std::fs::read_dir(dir.join("abandoned")).unwrap().map(|e| e.unwrap().path()).collect();
    assert!(aside.len() == 1 && aside[0].join("run/metrics.csv").exists(), "{aside:?}");

    // A corrupt metrics file is reported and left out of the report, not silently.
    let metrics = runs[0].join("metrics.csv");
    std::fs::write(&metrics, "step,episode,charts/episodic_return\n12,1,not-a-number\n").unwrap();
    let (ok, out, err) = vdfp(&["report", dir.to_str().unwrap()], &[]);
    assert!(ok, "{err}");
    assert!(
        out.contains("report of 3 runs (1 left out)")
            && err.contains("left out:")
            && err.contains("not a step and a finite return"),
        "{out}{err}"
    );
    let md = std::fs::read_to_string(dir.join("report/results.md")).unwrap();
    assert!(md.contains("Left out (1)") && md.contains("| InvertedPendulum-v5 | DDPG | 1 |"), "{md}");
    for f in ["training.png", "training.svg", "evaluation.png", "evaluation.svg", "results.csv"] {
        assert!(std::fs::metadata(dir.join("report").join(f)).unwrap().len() > 100, "{f}");
    }
    let png = std::fs::read(dir.join("report/training.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    // Missing metrics likewise.
    std::fs::remove_file(&metrics).unwrap();
    let (ok, _, err) = vdfp(&["report", dir.to_str().unwrap()], &[]);
    assert!(ok && err.contains("metrics.csv"), "{err}");
    // A sweep folder compares with its own suite's numbers, not another's.
    let (ok, _, err) = vdfp(&["report", dir.to_str().unwrap(), "--published", "main"], &[]);
    assert!(!ok && err.contains("is a sweep of suite smoke"), "{err}");
}

#[test]
fn sweep_refuses_unknown_suites_and_folders_of_another_suite_or_version() {
    let (ok, _, err) = vdfp(&["sweep", "mian", "--out", "/tmp/never-created"], &[]);
    assert!(
        !ok && err.contains("unknown suite \"mian\"") && err.contains("main, ablation, delay1, delay2, smoke"),
        "{err}"
    );
    assert!(!Path::new("/tmp/never-created").exists());
    let dir = scratch("refuse");
    // A list alone makes nothing; an index run makes the sweep folder.
    let (ok, _, err) = vdfp(&["sweep", "smoke", "--out", dir.to_str().unwrap(), "--list"], &[]);
    assert!(ok && !dir.join("sweep.json").exists(), "{err}");
    let (ok, _, err) =
        vdfp(&["sweep", "smoke", "--out", dir.to_str().unwrap(), "--device", "cpu", "--index", "0"], &[]);
    assert!(ok, "{err}");
    let (ok, _, err) = vdfp(&["sweep", "main", "--quick", "--out", dir.to_str().unwrap(), "--list"], &[]);
    assert!(!ok && err.contains("holds the full form of suite \"smoke\""), "{err}");
    let info = dir.join("sweep.json");
    let text = std::fs::read_to_string(&info).unwrap().replace(env!("CARGO_PKG_VERSION"), "0.0.0-old");
    std::fs::write(&info, text).unwrap();
    let (ok, _, err) = vdfp(&["sweep", "smoke", "--out", dir.to_str().unwrap()], &[]);
    assert!(!ok && err.contains("written by vdfp-gpu 0.0.0-old"), "{err}");
    let empty = scratch("no-runs");
    let (ok, _, err) = vdfp(&["report", empty.to_str().unwrap()], &[]);
    assert!(!ok && err.contains("holds no run folders"), "{err}");
}

#[test]
fn slurm_submission_shows_a_missing_or_refusing_sbatch() {
    let dir = scratch("slurm");
    let bin = scratch("fake-bin");
    std::fs::create_dir_all(&bin).unwrap();
    // No sbatch on PATH at all.
    let path = format!("{}", bin.display());
    let (ok, _, err) = smoke(&dir, &["--slurm"], &[("PATH", &path)]);
    assert!(!ok && err.contains("sbatch not found"), "{err}");
    // An sbatch that refuses the job: its message reaches the user.
    let fake = bin.join("sbatch");
    std::fs::write(&fake, "#!/bin/sh\necho 'sbatch: error: invalid partition specified: gpu' >&2\nexit 1\n").unwrap();
    assert!(Command::new("chmod").args(["+x", fake.to_str().unwrap()]).status().unwrap().success());
    let (ok, _, err) = smoke(&dir, &["--slurm", "--partition", "gpu", "--sbatch-arg=--qos=long"], &[("PATH", &path)]);
    assert!(!ok && err.contains("invalid partition specified: gpu"), "{err}");
    let script = std::fs::read_to_string(dir.join("slurm-array.sh")).unwrap();
    assert!(
        script.contains("#SBATCH --array=0,1,2,3")
            && script.contains("#SBATCH --partition=gpu")
            && script.contains("--index \"$SLURM_ARRAY_TASK_ID\""),
        "{script}"
    );
    // An sbatch that accepts it: the job id is reported.
    std::fs::write(&fake, "#!/bin/sh\necho 4242\n").unwrap();
    let (ok, out, err) = smoke(&dir, &["--slurm"], &[("PATH", &path)]);
    assert!(ok && out.contains("submitted job array 4242"), "{out}{err}");
}

/// `sweep --group-seeds` trains the runs that differ only in seed in one
/// process each (`train --together`), interrupted and resumed as a group,
/// and every run ends with the bits it has in a sweep of one process per run.
#[test]
fn a_sweep_groups_runs_that_differ_only_in_seed_into_one_process() {
    let (grouped, apart) = (scratch("grouped"), scratch("apart"));
    let (ok, out, err) = smoke(&grouped, &["--group-seeds"], &[("VDFP_STOP_AFTER_STEP", "150")]);
    assert!(ok, "{out}{err}");
    assert!(out.contains("4 of 4 runs to do in 2 processes"), "{out}");
    assert!(out.contains("started InvertedPendulum-v5__ddpg__seed1 + InvertedPendulum-v5__ddpg__seed2"), "{out}");
    assert!(out.contains("stopped InvertedPendulum-v5__ppo__seed2 at step"), "a stopped run is not finished: {out}");
    assert!(out.contains("4 of 4 runs stopped before their end"), "{out}");
    let log = std::fs::read_to_string(grouped.join("logs/InvertedPendulum-v5__ddpg__seed1.log")).unwrap();
    assert!(log.contains("resume with:") && log.contains("train --together "), "the group's own resume line: {log}");
    let (_, listing, _) = vdfp(&["sweep", "smoke", "--out", grouped.to_str().unwrap(), "--list"], &[]);
    assert_eq!(listing.matches("Interrupted").count(), 4, "{listing}");
    let (ok, out, err) = smoke(&grouped, &["--group-seeds"], &[]);
    assert!(ok && out.contains("4 of 4 runs to do in 2 processes"), "{out}{err}");
    assert!(out.contains("finished InvertedPendulum-v5__ppo__seed2") && out.contains("all 4 runs"), "{out}");
    let log = std::fs::read_to_string(grouped.join("logs/InvertedPendulum-v5__ppo__seed1.log")).unwrap();
    assert!(log.contains("[seed 2] resumed at step") && log.matches("finished at step 400").count() == 2, "{log}");
    let (ok, out, err) = smoke(&apart, &[], &[]);
    assert!(ok && out.contains("4 of 4 runs to do,"), "{out}{err}");
    let (grouped_runs, apart_runs) = (run_folders(&grouped), run_folders(&apart));
    assert_eq!(grouped_runs.len(), 4);
    for (g, a) in grouped_runs.iter().zip(&apart_runs) {
        let what = g.parent().unwrap().file_name().unwrap().to_string_lossy();
        assert_eq!(
            common::comparable(&g.join("metrics.csv")),
            common::comparable(&a.join("metrics.csv")),
            "{what}: metrics"
        );
        assert_eq!(
            std::fs::read(g.join("eval.csv")).unwrap(),
            std::fs::read(a.join("eval.csv")).unwrap(),
            "{what}: evaluations"
        );
        let model = |r: &Path| std::fs::read(r.join("checkpoint/model.safetensors")).unwrap();
        assert!(model(g) == model(a), "{what}: checkpoints");
    }
    // Runs that differ in more than their seed are refused together.
    let (ok, _, err) = vdfp(
        &[
            "train",
            "--device",
            "cpu",
            "--together",
            grouped.join("runs/InvertedPendulum-v5__ddpg__seed1.toml").to_str().unwrap(),
            "--together",
            grouped.join("runs/InvertedPendulum-v5__ppo__seed1.toml").to_str().unwrap(),
        ],
        &[],
    );
    assert!(!ok && err.contains("differ only in seed"), "{err}");
}

#[test]
fn a_run_that_reached_its_stop_return_counts_as_finished_in_a_sweep() {
    let dir = scratch("stop-at-return");
    let tiny = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny.toml");
    let grid = dir.with_extension("toml");
    // Every evaluation of InvertedPendulum reaches a return of 1.
    let text = format!("base = {tiny:?}\nseeds = [1]\n[set]\n\"run.eval_every\" = 100\n\"run.stop_at_return\" = 1.0\n");
    std::fs::write(&grid, text).unwrap();
    let sweep = |extra: &[&str]| {
        let mut args = vec!["sweep", grid.to_str().unwrap(), "--out", dir.to_str().unwrap(), "--device", "cpu"];
        args.extend_from_slice(extra);
        vdfp(&args, &[])
    };
    let (ok, out, err) = sweep(&[]);
    assert!(ok && out.contains("1 of 1 runs to do"), "{out}{err}");
    let log = std::fs::read_to_string(dir.join("logs/base__seed1.log")).unwrap();
    assert!(log.contains("finished (an evaluation reached run.stop_at_return) at step 100"), "{log}");
    let (_, listing, _) = sweep(&["--list"]);
    assert!(listing.contains("Finished") && !listing.contains("Interrupted"), "{listing}");
    let (ok, out, err) = sweep(&[]);
    assert!(ok && out.contains("0 of 1 runs to do"), "{out}{err}");
}
