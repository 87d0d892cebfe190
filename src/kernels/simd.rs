//! Wider vectors for the elementwise CPU twins, and the CPU level every
//! twin runs at. The crate is built for baseline x86-64, so a plain loop
//! vectorises 4 floats wide (SSE2); [`simd_twin!`] compiles a twin's body
//! again for AVX2 and for AVX-512 and picks the one [`level`] names, at run
//! time. Every variant gives the same bits: Rust never contracts `a * b + c`
//! into an FMA, and an elementwise loop does the same operations per element
//! at any width. The GEMM and the conv bank keep one summation order at every
//! width and use fused multiply-adds throughout: the CPU's FMA at `avx2`
//! (AVX2 with FMA), `avx512` and on aarch64, and an exact software fma at
//! x86-64's `baseline`, which is slow but gives the same bits.
//!
//! The level is the CPU's widest unless `VDFP_CPU_LEVEL` forces one
//! (`baseline`, `avx2`, `avx512` or `native`), which [`configure_from_env`]
//! reads once at start-up; tests pin one with [`with_level`].

use std::cell::Cell;
use std::sync::OnceLock;

/// The vector extension a [`simd_twin!`] function runs with, narrowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    Baseline,
    Avx2,
    Avx512,
}

impl Level {
    pub const ALL: [Level; 3] = [Level::Baseline, Level::Avx2, Level::Avx512];

    /// The name `VDFP_CPU_LEVEL` and `run.json` use.
    pub fn name(self) -> &'static str {
        match self {
            Level::Baseline => "baseline",
            Level::Avx2 => "avx2",
            Level::Avx512 => "avx512",
        }
    }

    /// Whether this CPU can run the level.
    pub fn available(self) -> bool {
        self <= native()
    }
}

/// The environment variable that forces a level.
pub const LEVEL_VAR: &str = "VDFP_CPU_LEVEL";

thread_local! {
    static FORCED: Cell<Option<Level>> = const { Cell::new(None) };
}

static CONFIGURED: OnceLock<Level> = OnceLock::new();

/// The widest extension this CPU has. Both wide levels need FMA (every
/// AVX-512 CPU has it; AVX2 without FMA counts as baseline).
pub fn native() -> Level {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("fma") {
            return Level::Avx512;
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return Level::Avx2;
        }
    }
    Level::Baseline
}

/// The level a `VDFP_CPU_LEVEL` value names on this CPU (`None`: unset).
pub fn parse_level(value: Option<&str>) -> Result<Level, String> {
    let Some(value) = value else { return Ok(native()) };
    let level = match value.trim().to_ascii_lowercase().as_str() {
        "" | "native" => return Ok(native()),
        "baseline" => Level::Baseline,
        "avx2" => Level::Avx2,
        "avx512" => Level::Avx512,
        other => return Err(format!("{LEVEL_VAR}={other:?} is not a CPU level; use baseline, avx2, avx512 or native")),
    };
    if !level.available() {
        return Err(format!(
            "{LEVEL_VAR}={}: this CPU lacks {}; the widest it has is {}",
            level.name(),
            level.name(),
            native().name()
        ));
    }
    Ok(level)
}

/// The level `VDFP_CPU_LEVEL` names on this CPU (the widest when unset).
fn env_level() -> Result<Level, String> {
    parse_level(std::env::var(LEVEL_VAR).ok().as_deref())
}

/// Reads `VDFP_CPU_LEVEL` once for the whole process (every thread of it);
/// an unknown level, or one this CPU lacks, is an error. Later calls return
/// the level the first one set.
pub fn configure_from_env() -> Result<Level, String> {
    if let Some(&level) = CONFIGURED.get() {
        return Ok(level);
    }
    let level = env_level()?;
    Ok(*CONFIGURED.get_or_init(|| level))
}

/// The extension the twins run with on this thread: the configured level,
/// or the one [`with_level`] forces where the CPU has it (never a wider one).
pub fn level() -> Level {
    let configured = *CONFIGURED.get_or_init(|| env_level().unwrap_or_else(|e| panic!("{e}")));
    FORCED.with(Cell::get).map_or(configured, |forced| forced.min(native()))
}

/// Runs `f` with the twins on this thread using `level`, or the CPU's widest
/// where that is narrower (tests compare the variants).
pub fn with_level<R>(level: Level, f: impl FnOnce() -> R) -> R {
    let previous = FORCED.with(|c| c.replace(Some(level)));
    let out = f();
    FORCED.with(|c| c.set(previous));
    out
}

/// Defines `fn $name(args)` (no return value) whose body runs compiled for AVX-512, AVX2
/// or baseline x86-64, as [`level`] says. The body is an `#[inline(always)]`
/// function inlined into each `#[target_feature]` wrapper, so its loops are
/// vectorised for that extension.
macro_rules! simd_twin {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512($($arg: $ty),*) { body($($arg),*) }
                #[target_feature(enable = "avx2")]
                unsafe fn avx2($($arg: $ty),*) { body($($arg),*) }
                match $crate::kernels::simd::level() {
                    // SAFETY: `level` reports only extensions the CPU has.
                    $crate::kernels::simd::Level::Avx512 => return unsafe { avx512($($arg),*) },
                    // SAFETY: as above.
                    $crate::kernels::simd::Level::Avx2 => return unsafe { avx2($($arg),*) },
                    $crate::kernels::simd::Level::Baseline => {}
                }
            }
            body($($arg),*)
        }
    };
}
pub(crate) use simd_twin;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::dense::{self, Activation, MatmulShape};
    use crate::kernels::elementwise::cpu as ew;
    use crate::kernels::lstm::{LstmStep, cpu as lstm};

    /// Awkward values: both zeros, tiny and huge magnitudes, a length that
    /// leaves a remainder at every vector width.
    fn inputs(seed: u32) -> Vec<f32> {
        (0..1037u32)
            .map(|i| match i % 11 {
                0 => -0.0,
                1 => 0.0,
                2 => 1e-30,
                3 => -95.0,
                4 => 80.0,
                _ => ((i * 7 + seed) as f32 * 0.731).sin() * 6.0,
            })
            .collect()
    }

    /// What every twin built with `simd_twin!` writes, at `level`.
    fn outputs(level: Level) -> Vec<Vec<f32>> {
        with_level(level, || {
            let (a, b, g) = (inputs(1), inputs(2), inputs(3));
            let n = a.len();
            let mut out = Vec::new();
            let mut run = |f: &mut dyn FnMut(&mut [f32], &mut [f32])| {
                let (mut x, mut y) = (vec![f32::NAN; n], vec![f32::NAN; n]);
                f(&mut x, &mut y);
                out.push(x);
                out.push(y);
            };
            run(&mut |x, _| ew::minimum(&a, &b, x));
            run(&mut |x, y| ew::minimum_backward(&a, &b, &g, x, y));
            run(&mut |x, _| ew::add_exp_scaled(&a, &b, 0.3, x, -0.5));
            run(&mut |x, _| ew::add_clamp(&a, &b, x, -1.0, 2.0));
            run(&mut |x, _| ew::highway_forward(&a, &b, x));
            run(&mut |x, y| ew::highway_backward(&a, &b, &g, x, y));
            run(&mut |x, _| ew::pairwise_forward(&a, &b, x));
            run(&mut |x, y| ew::pairwise_backward(&a, &b, &g, x, y));
            for act in Activation::ALL {
                run(&mut |x, _| dense::cpu::activation_backward(&a, &g, x, act));
                // The matmul epilogue (bias and activation in place), with and without a bias.
                let shape = MatmulShape::new(17, 61, 1);
                run(&mut |x, y| {
                    dense::cpu::matmul(&a[..17], &b[..61], Some(&g[..61]), &mut x[..17 * 61], shape, act, false)
                        .unwrap();
                    dense::cpu::matmul(&a[..17], &b[..61], None, &mut y[..17 * 61], shape, act, false).unwrap();
                });
            }
            // An LSTM step (batch 3, 21 units, step 2 of 4).
            let step = LstmStep { batch: 3, hidden: 21, steps: 4, t: 2 };
            run(&mut |x, y| {
                let (c, h) = y.split_at_mut(63);
                lstm::cell_forward(
                    &a[..1008],
                    &b[..252],
                    &g[..63],
                    &mut x[..252],
                    &mut c[..63],
                    &mut h[..63],
                    step,
                    1.0,
                )
            });
            run(&mut |x, y| {
                let (dgates, dc_prev) = x.split_at_mut(300);
                lstm::cell_backward(
                    &a[..252],
                    &b[..63],
                    &g[..63],
                    &a[300..363],
                    &b[300..363],
                    &mut dgates[..252],
                    &mut y[..1008],
                    &mut dc_prev[..63],
                    step,
                )
            });
            out
        })
    }

    #[test]
    fn every_vector_width_gives_the_same_bits() {
        let baseline = outputs(Level::Baseline);
        for level in [Level::Avx2, Level::Avx512] {
            for (i, (x, y)) in baseline.iter().zip(&outputs(level)).enumerate() {
                assert!(x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()), "output {i} differs at {level:?}");
            }
        }
    }

    #[test]
    fn forcing_a_level_is_scoped_to_the_call() {
        let configured = level();
        with_level(Level::Baseline, || assert_eq!(level(), Level::Baseline));
        assert_eq!(level(), configured);
    }

    #[test]
    fn level_names_parse_and_a_missing_extension_is_refused() {
        assert_eq!(parse_level(None), Ok(native()));
        assert_eq!(parse_level(Some("native")), Ok(native()));
        assert_eq!(parse_level(Some("baseline")), Ok(Level::Baseline));
        for level in Level::ALL {
            let parsed = parse_level(Some(level.name()));
            if level.available() {
                assert_eq!(parsed, Ok(level));
            } else {
                assert!(parsed.unwrap_err().contains("this CPU lacks"), "{level:?}");
            }
        }
        assert!(parse_level(Some("sse9")).unwrap_err().contains("not a CPU level"));
    }
}
