//! Counter-based random numbers shared by the GPU and the CPU: a pure
//! function of `(seed, stream, counter, index)` (pcg4d hash), so every
//! executor draws the same numbers and no generator state needs saving beyond
//! the counters. Uniforms are bit-identical on both sides; normals go through
//! `log` and `cos`, which the twins compute with their own polynomials (the
//! same bits on every CPU, see [`math`](super::math)) and the GPU with WGSL's
//! built-ins (agreement within 1e-5 is tested).
//!
//! Kernel `random/rng_fill` fills a buffer; `elementwise/dropout` and
//! `loss/reparam_forward` draw inline from the same functions.

use crate::error::Result;
use crate::gpu::{Dispatch, Gpu, GpuTensor};

/// pcg4d: four rounds of multiply-add and xorshift over a u32 4-vector.
#[inline(always)]
pub fn pcg4d(key: [u32; 4]) -> [u32; 4] {
    let mut v = key.map(|x| x.wrapping_mul(1664525).wrapping_add(1013904223));
    let mix = |v: &mut [u32; 4]| {
        v[0] = v[0].wrapping_add(v[1].wrapping_mul(v[3]));
        v[1] = v[1].wrapping_add(v[2].wrapping_mul(v[0]));
        v[2] = v[2].wrapping_add(v[0].wrapping_mul(v[1]));
        v[3] = v[3].wrapping_add(v[1].wrapping_mul(v[2]));
    };
    mix(&mut v);
    v = v.map(|x| x ^ (x >> 16));
    mix(&mut v);
    v
}

/// Uniform in [0, 1) with 24 bits.
#[inline(always)]
pub fn uniform(seed: u32, stream: u32, counter: u32, index: u32) -> f32 {
    let h = pcg4d([seed, stream, counter, index]);
    (h[0] >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// Standard normal (Box-Muller).
#[inline(always)]
pub fn normal(seed: u32, stream: u32, counter: u32, index: u32) -> f32 {
    let h = pcg4d([seed, stream, counter, index]);
    let u1 = ((h[0] >> 8) + 1) as f32 * (1.0 / 16_777_216.0);
    let u2 = (h[1] >> 8) as f32 * (1.0 / 16_777_216.0);
    (-2.0 * super::math::ln(u1)).sqrt() * super::math::cos_turns(u2)
}

/// A standard normal drawn on the host from `rng` (exploration noise, reset
/// noise, initial weights): Box-Muller in f64 on two uniforms, through the
/// `libm` crate, so that the same generator gives the same bits on every CPU
/// (the C library's `log` and `cos` may pick FMA variants on some CPUs).
pub fn host_normal(rng: &mut impl rand::Rng) -> f64 {
    // u1 in (0, 1]: the log stays finite.
    let u1 = 1.0 - rng.random::<f64>();
    let u2 = rng.random::<f64>();
    libm::sqrt(-2.0 * libm::log(u1)) * libm::cos(std::f64::consts::TAU * u2)
}

/// What `rng_fill` draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Distribution {
    Uniform = 0,
    Normal = 1,
}

/// Where a kernel's random numbers come from: a fixed seed and stream, and the
/// slot of the GPU-resident counter that advances each step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RngKey {
    pub seed: u32,
    pub stream: u32,
    pub counter_slot: u32,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct FillParams {
    len: u32,
    kind: u32,
    seed: u32,
    stream: u32,
    counter_slot: u32,
    _pad: [u32; 3],
}

/// GPU fill of `out` with random numbers keyed on `key` and `counters[key.counter_slot]`.
pub fn rng_fill(gpu: &Gpu, counters: &GpuTensor, out: &GpuTensor, key: RngKey, dist: Distribution) -> Result<Dispatch> {
    crate::kernels::check_counter_slot("random/rng_fill", counters, key.counter_slot)?;
    let kernel = gpu.kernel("random/rng_fill", &[])?;
    let params = FillParams {
        len: out.len as u32,
        kind: dist as u32,
        seed: key.seed,
        stream: key.stream,
        counter_slot: key.counter_slot,
        _pad: [0; 3],
    };
    gpu.dispatch(&kernel, &params, &[counters, out], gpu.grid_1d(out.len, kernel.reflection.workgroup_size[0]))
}

/// CPU twins.
pub mod cpu {
    use super::*;

    pub fn rng_fill(out: &mut [f32], key: RngKey, counter: u32, dist: Distribution) {
        for (i, o) in out.iter_mut().enumerate() {
            *o = match dist {
                Distribution::Uniform => uniform(key.seed, key.stream, counter, i as u32),
                Distribution::Normal => normal(key.seed, key.stream, counter, i as u32),
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniform_moments_are_right() {
        let n = 200_000;
        let xs: Vec<f32> = (0..n).map(|i| uniform(7, 1, 3, i)).collect();
        let mean = xs.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
        let var = xs.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n as f64;
        assert!((mean - 0.5).abs() < 0.005, "mean {mean}");
        assert!((var - 1.0 / 12.0).abs() < 0.002, "var {var}");
        assert!(xs.iter().all(|&x| (0.0..1.0).contains(&x)));
    }

    #[test]
    fn normal_moments_are_right() {
        let n = 200_000;
        let xs: Vec<f64> = (0..n).map(|i| normal(11, 2, 5, i) as f64).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        let kurt = xs.iter().map(|x| (x - mean).powi(4)).sum::<f64>() / n as f64 / (var * var);
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.02, "var {var}");
        assert!((kurt - 3.0).abs() < 0.1, "kurtosis {kurt}");
        assert!(xs.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn host_normal_moments_are_right() {
        use rand::SeedableRng;
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let n = 200_000;
        let xs: Vec<f64> = (0..n).map(|_| host_normal(&mut rng)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        let kurt = xs.iter().map(|x| (x - mean).powi(4)).sum::<f64>() / n as f64 / (var * var);
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.02, "var {var}");
        assert!((kurt - 3.0).abs() < 0.1, "kurtosis {kurt}");
        assert!(xs.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn streams_and_counters_give_different_numbers() {
        let a: Vec<f32> = (0..64).map(|i| uniform(1, 0, 0, i)).collect();
        let b: Vec<f32> = (0..64).map(|i| uniform(1, 1, 0, i)).collect();
        let c: Vec<f32> = (0..64).map(|i| uniform(1, 0, 1, i)).collect();
        let d: Vec<f32> = (0..64).map(|i| uniform(2, 0, 0, i)).collect();
        assert_ne!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, d);
    }
}
