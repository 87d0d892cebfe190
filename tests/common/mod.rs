//! Helpers shared by the integration tests: one device per test binary, fresh
//! random inputs (the seed is printed, and `VDFP_TEST_SEED` replays it),
//! poisoned outputs and a tolerance check that reports the worst element.
#![allow(dead_code)]

pub mod gradients;

use std::sync::{Arc, OnceLock};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use vdfp_gpu::gpu::{DType, DeviceChoice, Gpu, GpuContext, GpuTensor};

/// The device the GPU tests run on: wgpu's CPU adapter (lavapipe), or the
/// device named by `VDFP_TEST_DEVICE` (`gpu` for a hardware adapter).
/// A missing adapter fails the test: CI installs lavapipe, nothing is skipped.
pub fn gpu() -> &'static Gpu {
    static GPU: OnceLock<Gpu> = OnceLock::new();
    GPU.get_or_init(|| {
        let choice = match std::env::var("VDFP_TEST_DEVICE").as_deref() {
            Ok("gpu") => DeviceChoice::Gpu,
            _ => DeviceChoice::CpuAdapter,
        };
        let ctx: Arc<GpuContext> = GpuContext::new(choice).unwrap_or_else(|e| panic!("GPU tests need an adapter: {e}"));
        eprintln!("GPU tests on {}", ctx.adapter.label());
        Gpu::new(ctx)
    })
}

/// A fresh RNG for one test, its seed printed so a failure can be replayed.
pub fn rng(test: &str) -> StdRng {
    let seed = std::env::var("VDFP_TEST_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| rand::rng().random::<u64>());
    eprintln!("{test}: VDFP_TEST_SEED={seed}");
    StdRng::seed_from_u64(seed)
}

pub fn random_vec(rng: &mut StdRng, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-scale..scale)).collect()
}

/// A device tensor holding `data`.
pub fn upload(data: &[f32]) -> GpuTensor {
    gpu().ctx.tensor_from("test input", data).expect("upload")
}

/// An output tensor filled with NaN, so any element a kernel fails to write
/// fails the comparison.
pub fn poisoned(len: usize) -> GpuTensor {
    upload(&vec![f32::NAN; len])
}

/// A u32 output filled with u32::MAX.
pub fn poisoned_u32(len: usize) -> GpuTensor {
    let t = gpu().ctx.tensor("test output", len, DType::U32).expect("alloc");
    gpu().ctx.write_u32(&t, &vec![u32::MAX; len]).expect("write");
    t
}

pub fn download(t: &GpuTensor) -> Vec<f32> {
    gpu().ctx.read(t).expect("read back")
}

/// Asserts |got - want| <= atol + rtol |want| everywhere (NaN fails).
#[track_caller]
pub fn assert_close(what: &str, got: &[f32], want: &[f32], atol: f32, rtol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: lengths differ");
    let mut worst = (0usize, 0.0f32);
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let err = (g - w).abs();
        let ok = err <= atol + rtol * w.abs();
        if !ok || err.is_nan() {
            panic!(
                "{what}: element {i} is {g}, expected {w} (|err| {err}, atol {atol}, rtol {rtol}, len {})",
                got.len()
            );
        }
        if err > worst.1 {
            worst = (i, err);
        }
    }
    eprintln!("{what}: max |err| {:.3e} at {}", worst.1, worst.0);
}

/// Finite-difference check of a scalar function's gradient at `x` along
/// `coords` (central differences, f64 accumulation by the caller's `f`).
/// `skip(i)` lets a caller leave out coordinates where the step crosses a kink.
#[track_caller]
pub fn check_gradient(
    what: &str,
    x: &[f32],
    analytic: &[f32],
    h: f32,
    tol: f64,
    f: impl Fn(&[f32]) -> f64,
    skip: impl Fn(usize, &[f32], &[f32]) -> bool,
) -> usize {
    let mut checked = 0;
    let mut xp = x.to_vec();
    for i in 0..x.len() {
        xp[i] = x[i] + h;
        let plus_x = xp.clone();
        let fp = f(&xp);
        xp[i] = x[i] - h;
        let fm = f(&xp);
        let minus_x = xp.clone();
        xp[i] = x[i];
        if skip(i, &plus_x, &minus_x) {
            continue;
        }
        let numeric = (fp - fm) / (2.0 * h as f64);
        let a = analytic[i] as f64;
        let err = (numeric - a).abs();
        assert!(
            err <= tol * (1.0 + a.abs().max(numeric.abs())),
            "{what}: d/dx[{i}] analytic {a}, finite difference {numeric} (|err| {err})"
        );
        checked += 1;
    }
    checked
}

/// sum_i out[i] * weights[i] in f64: the scalar whose gradient w.r.t. out is `weights`.
pub fn dot(out: &[f32], weights: &[f32]) -> f64 {
    out.iter().zip(weights).map(|(&o, &w)| o as f64 * w as f64).sum()
}

/// `configs/quick.toml` with `sets` (each `KEY=VALUE`) over it.
pub fn quick_config(sets: &[&str]) -> vdfp_gpu::config::RunConfig {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/quick.toml")).unwrap();
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    vdfp_gpu::config::RunConfig::load(Some(("quick.toml", &text)), &sets).unwrap()
}

/// VDFP with every layer a few units wide and a short window of `window`:
/// the whole model's programs in milliseconds, every ablation still buildable.
pub fn small_vdfp(window: usize) -> vdfp_gpu::algo::config::vdfp::VdfpConfig {
    vdfp_gpu::algo::config::vdfp::VdfpConfig {
        window,
        predictor_hidden: vec![9, 6],
        lstm_hidden: 6,
        batch_size: 5,
        code_size: 7,
        latent_size: 4,
        conv_heights: vec![1, 3, 64],
        conv_filters: vec![3, 2, 2],
        encoder_width: 9,
        encoder_hidden: 6,
        decoder_width: 8,
        decoder_hidden: 10,
        actor_hidden: vec![8, 6],
        ..Default::default()
    }
}

/// A run's CSV log (metrics or evaluations) without its time columns
/// (`charts/SPS`, `wall_time`), row by row: what two runs of the same
/// seed must agree on.
pub fn comparable(path: &std::path::Path) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let keep: Vec<usize> =
        header.iter().enumerate().filter(|(_, h)| !matches!(**h, "charts/SPS" | "wall_time")).map(|(i, _)| i).collect();
    lines
        .map(|l| {
            let cells: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&i| cells[i]).collect::<Vec<_>>().join(",")
        })
        .collect()
}
