//! The same seed gives the same bits at every CPU level and thread count:
//! the quick config trained at each level this machine has (VDFP_CPU_LEVEL),
//! with 1 and 2 threads, must write identical metrics (the time columns
//! aside), evaluations and checkpoints.
//!
//! The x86-64 baseline runs its fused multiply-adds in software (about 50x
//! slower), so it trains a shorter prefix, through pre-training's VAE and
//! return-model updates, with 1 and 2 threads, and is compared with the same
//! rows of the others.
//! It also runs with glibc's FMA variants switched off (GLIBC_TUNABLES), as
//! on a CPU without FMA, so the physics' C library is covered too.

use std::path::{Path, PathBuf};
use std::process::Command;

use vdfp_gpu::kernels::simd::Level;

const STEPS: u64 = 2500;
const BASELINE_STEPS: u64 = 1300;

/// Trains the quick config at `level` with `threads`; returns the run folder.
fn train(name: &str, level: &str, threads: usize, steps: u64, envs: &[(&str, &str)]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vdfp-determinism-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_vdfp-gpu"));
    cmd.args([
        "train",
        "--device",
        "cpu",
        "--no-progress",
        "--config",
        concat!(env!("CARGO_MANIFEST_DIR"), "/configs/quick.toml"),
    ]);
    for set in [
        format!("total_steps={steps}"),
        "run.eval_every=500".into(),
        "run.log_every=100".into(),
        format!("run.dir=\"{}\"", dir.display()),
    ] {
        cmd.args(["--set", &set]);
    }
    cmd.env("VDFP_CPU_LEVEL", level).env("RAYON_NUM_THREADS", threads.to_string());
    for (k, v) in envs {
        cmd.env(k, v);
    }
    let out = cmd.output().expect("run vdfp-gpu");
    assert!(out.status.success(), "{name}: {}", String::from_utf8_lossy(&out.stderr));
    let run = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).find(|p| p.is_dir()).expect("a run folder");
    let record = std::fs::read_to_string(run.join("run.json")).unwrap();
    assert!(
        record.contains(&format!("\"cpu_level\": \"{level}\"")) && record.contains(&format!("\"threads\": {threads}")),
        "{name}: {record}"
    );
    run
}

/// metrics.csv without its time columns (`charts/SPS`, `wall_time`), row by row.
fn metrics(run: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let keep: Vec<usize> =
        (0..header.len()).filter(|&i| header[i] != "charts/SPS" && header[i] != "wall_time").collect();
    lines
        .map(|l| {
            l.split(',').enumerate().filter(|(i, _)| keep.contains(i)).map(|(_, c)| c).collect::<Vec<_>>().join(",")
        })
        .collect()
}

fn file(run: &Path, name: &str) -> Vec<u8> {
    std::fs::read(run.join(name)).unwrap()
}

#[test]
fn every_cpu_level_and_thread_count_gives_the_same_bits() {
    let wide: Vec<Level> = [Level::Avx512, Level::Avx2].into_iter().filter(|l| l.available()).collect();
    let mut runs = Vec::new();
    for level in &wide {
        for threads in [1, 2] {
            runs.push((
                format!("{}, {threads} threads", level.name()),
                train(&format!("{}-{threads}", level.name()), level.name(), threads, STEPS, &[]),
            ));
        }
    }
    let (reference_name, reference) = runs.first().cloned().unwrap_or_else(|| {
        // A CPU without AVX2 and FMA: the baseline is all there is.
        ("baseline, 2 threads".into(), train("baseline-full", "baseline", 2, STEPS, &[]))
    });
    let want = metrics(&reference);
    assert!(want.len() > 100, "the runs finish episodes: {} rows", want.len());
    for (name, run) in &runs[1..] {
        assert_eq!(metrics(run), want, "{name} differs from {reference_name} in metrics.csv");
        assert_eq!(file(run, "eval.csv"), file(&reference, "eval.csv"), "{name}: eval.csv");
        assert_eq!(
            file(run, "checkpoint/model.safetensors"),
            file(&reference, "checkpoint/model.safetensors"),
            "{name}: checkpoint"
        );
    }
    // The baseline, with glibc's FMA and AVX variants off as on an old CPU.
    let tunables = [("GLIBC_TUNABLES", "glibc.cpu.hwcaps=-AVX2,-FMA,-AVX512F,-AVX512VL,-AVX512BW,-AVX512DQ")];
    for threads in [1, 2] {
        let baseline = train(&format!("baseline-{threads}"), "baseline", threads, BASELINE_STEPS, &tunables);
        let got = metrics(&baseline);
        assert!(
            got.iter().any(|row| row.split(',').nth(5).is_some_and(|vae| !vae.is_empty())),
            "the baseline prefix trains the VAE: {got:?}"
        );
        assert_eq!(
            got[..],
            want[..got.len()],
            "the baseline with {threads} threads differs from {reference_name} in metrics.csv"
        );
        let evals = String::from_utf8(file(&reference, "eval.csv")).unwrap();
        let own = String::from_utf8(file(&baseline, "eval.csv")).unwrap();
        let prefix: String = evals.lines().take(own.lines().count()).map(|l| format!("{l}\n")).collect();
        assert_eq!(own, prefix, "the baseline's evaluations with {threads} threads");
    }
}
