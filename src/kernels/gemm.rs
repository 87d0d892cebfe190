//! A fixed-order single-precision GEMM for the CPU twins.
//!
//! Every output is one running sum over `k` in order, `acc = fma(a, b, acc)`
//! from `acc = 0`, each step a fused multiply-add rounded once (the CPU's
//! FMA instruction on AVX2, AVX-512 and aarch64; an exact software fma,
//! [`fma_exact`](super::math::fma_exact), on CPUs without one), and the sum
//! is only then added to `C` when accumulating. Nothing else about the computation changes the bits: the
//! register tile, the vector width ([`simd::level`](super::simd::level)),
//! the packing, the CPU's cache sizes and how rows are split across threads
//! only decide which outputs are computed together. So the same inputs give
//! the same bits on any x86-64 level, on aarch64, and with any thread count.
//! It is also the order the GPU's `linear/matmul` kernels use.
//!
//! The kernel runs an `MR x NR` register tile over panels of `NR` columns
//! of op(B) (read in place where B is row-major, else packed) and `MR` rows
//! of op(A), on `std::arch` vectors. The tile is compiled once
//! per vector extension (see [`gemm`]), sized to fill that extension's
//! registers.

use super::simd::Level;

/// A read-only strided matrix: element (row, col) is at `row * rs + col * cs`.
#[derive(Clone, Copy)]
pub struct Strided<'a> {
    pub data: &'a [f32],
    pub rs: usize,
    pub cs: usize,
}

impl Strided<'_> {
    #[inline(always)]
    fn at(&self, row: usize, col: usize) -> f32 {
        self.data[row * self.rs + col * self.cs]
    }
}

/// `c[m x n]` (row-major, contiguous) `= a[m x k] * b[k x n]`, or `+=` it
/// when `accumulate`. Runs at the twins' [`level`](super::simd::level).
pub fn gemm(m: usize, n: usize, k: usize, a: Strided<'_>, b: Strided<'_>, c: &mut [f32], accumulate: bool) {
    assert_eq!(c.len(), m * n, "gemm: c must hold m * n values");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        // Empty sums: zeros, added as any other sum would be.
        c.iter_mut().for_each(|o| *o = if accumulate { *o + 0.0 } else { 0.0 });
        return;
    }
    if k == 1 {
        outer_product(m, n, a, b, c, accumulate);
        return;
    }
    // A transposed op(B) is packed before use; where op(A) is the smaller
    // operand, compute C^T = op(B)^T op(A)^T instead, which packs op(A).
    // Every output is the same sum in the same order either way.
    // Likewise a narrow output (a critic head, an action layer) over a
    // transposed op(A): C^T's rows are op(A)'s contiguous columns, so the
    // wide dimension fills the vectors and nothing is packed.
    let swap = (b.rs == 1 && b.cs != 1 && m < n) || (n < 16 && n < m && a.rs == 1 && a.cs != 1);
    let (m, n, a, b) = if swap {
        (n, m, Strided { data: b.data, rs: b.cs, cs: b.rs }, Strided { data: a.data, rs: a.cs, cs: a.rs })
    } else {
        (m, n, a, b)
    };
    match super::simd::level() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `level` reports only extensions the CPU has.
        Level::Avx512 => unsafe { gemm_avx512(m, n, k, a, b, c, accumulate, swap) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Level::Avx2 => unsafe { gemm_avx2(m, n, k, a, b, c, accumulate, swap) },
        // aarch64's baseline has a fused multiply-add (NEON).
        #[cfg(target_arch = "aarch64")]
        _ => gemm_tiled::<vector::F32x4, 8, 2>(m, n, k, a, b, c, accumulate, swap),
        // No FMA instruction: the same bits through a software fma.
        #[cfg(not(target_arch = "aarch64"))]
        _ => gemm_tiled::<vector::Emulated4, 4, 2>(m, n, k, a, b, c, accumulate, swap),
    }
}

/// `k = 1`: every output is one fused multiply-add from zero, which is the
/// product rounded once, plus zero (`+ 0.0` turns a -0 product into +0 as
/// `fma(a, b, +0)` does). Plain arithmetic, the same at every level.
fn outer_product(m: usize, n: usize, a: Strided<'_>, b: Strided<'_>, c: &mut [f32], accumulate: bool) {
    let b_row: Vec<f32> = (0..n).map(|j| b.at(0, j)).collect();
    for (i, out) in c.chunks_exact_mut(n).enumerate().take(m) {
        let ai = a.at(i, 0);
        if accumulate {
            out.iter_mut().zip(&b_row).for_each(|(o, &bj)| *o += ai * bj + 0.0);
        } else {
            out.iter_mut().zip(&b_row).for_each(|(o, &bj)| *o = ai * bj + 0.0);
        }
    }
}

// Two zmm registers of columns and 8 rows: 16 accumulators of AVX-512's 32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_avx512(
    m: usize,
    n: usize,
    k: usize,
    a: Strided<'_>,
    b: Strided<'_>,
    c: &mut [f32],
    accumulate: bool,
    c_transposed: bool,
) {
    // One row (the policy's forward for one state): a one-row tile, so that the
    // packed last panel stays short.
    if m == 1 {
        return gemm_tiled::<vector::F32x16, 1, 1>(m, n, k, a, b, c, accumulate, c_transposed);
    }
    // Narrow outputs (critic heads, action layers): one vector of columns.
    if n <= 16 {
        return gemm_tiled::<vector::F32x16, 8, 1>(m, n, k, a, b, c, accumulate, c_transposed);
    }
    gemm_tiled::<vector::F32x16, 8, 2>(m, n, k, a, b, c, accumulate, c_transposed)
}

// Two ymm registers of columns and 6 rows: 12 accumulators of AVX2's 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_avx2(
    m: usize,
    n: usize,
    k: usize,
    a: Strided<'_>,
    b: Strided<'_>,
    c: &mut [f32],
    accumulate: bool,
    c_transposed: bool,
) {
    if m == 1 {
        return gemm_tiled::<vector::F32x8, 1, 2>(m, n, k, a, b, c, accumulate, c_transposed);
    }
    gemm_tiled::<vector::F32x8, 6, 2>(m, n, k, a, b, c, accumulate, c_transposed)
}

/// The tiled product with a register tile of `MR` rows by `NB` vectors of
/// columns. Row-major B is read in place; a transposed B, and the last
/// partial panel of columns, are packed into `k x NR` panels (zero-padded:
/// the padded lanes compute sums nobody stores). A is read in place through
/// its strides; rows past the last are clamped to it and not stored.
/// With `c_transposed`, output (i, j) goes to `c[j * m + i]`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn gemm_tiled<V: vector::Vector, const MR: usize, const NB: usize>(
    m: usize,
    n: usize,
    k: usize,
    a: Strided<'_>,
    b: Strided<'_>,
    c: &mut [f32],
    accumulate: bool,
    c_transposed: bool,
) {
    let nr = NB * V::LANES;
    let col_panels = n.div_ceil(nr);
    let in_place = b.cs == 1;
    // The panels that must be packed: all of them for a transposed B, else only a partial last one.
    let packed_from = if in_place { n / nr } else { 0 };
    // Packed panels live in a per-thread buffer that is reused: a fresh
    // allocation of a large B would be fresh pages (page faults) every call.
    // (Taken out and put back rather than borrowed in a closure: the closure
    // would be compiled without this function's target features.)
    let mut packed_b = PACKED_B.take();
    {
        packed_b.clear();
        packed_b.resize((col_panels - packed_from) * k * nr, 0.0);
        for (p, panel) in (packed_from..col_panels).zip(packed_b.chunks_exact_mut(k * nr)) {
            let j0 = p * nr;
            let cols = nr.min(n - j0);
            if b.rs == 1 {
                // Transposed B: column j of op(B) is a contiguous run of k.
                // Copy blocks of 8 columns by 8 rows, so that reads and writes
                // both stay within a few cache lines.
                const BLOCK: usize = 8;
                for l0 in (0..cols).step_by(BLOCK) {
                    let lc = BLOCK.min(cols - l0);
                    for k0 in (0..k).step_by(BLOCK) {
                        let kc = BLOCK.min(k - k0);
                        for l in l0..l0 + lc {
                            let column = &b.data[(j0 + l) * b.cs + k0..(j0 + l) * b.cs + k0 + kc];
                            for (dk, &v) in column.iter().enumerate() {
                                panel[(k0 + dk) * nr + l] = v;
                            }
                        }
                    }
                }
            } else {
                for (kk, row) in panel.chunks_exact_mut(nr).enumerate() {
                    for (l, v) in row[..cols].iter_mut().enumerate() {
                        *v = b.at(kk, j0 + l);
                    }
                }
            }
        }
        tiles::<V, MR, NB>(m, n, k, a, b, &packed_b, packed_from, c, accumulate, c_transposed);
    }
    PACKED_B.set(packed_b);
}

/// The most floats one register tile holds (8 rows x 32 columns).
const TILE_MAX: usize = 256;

thread_local! {
    static PACKED_B: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
}

/// The register tiles over every row panel and column panel (see [`gemm_tiled`]).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn tiles<V: vector::Vector, const MR: usize, const NB: usize>(
    m: usize,
    n: usize,
    k: usize,
    a: Strided<'_>,
    b: Strided<'_>,
    packed_b: &[f32],
    packed_from: usize,
    c: &mut [f32],
    accumulate: bool,
    c_transposed: bool,
) {
    let nr = NB * V::LANES;
    let col_panels = n.div_ceil(nr);
    // The last element each operand's reads reach, checked once here.
    assert!(a.data.len() > (m - 1) * a.rs + (k - 1) * a.cs, "gemm: a is too short for its shape");
    assert!(b.data.len() > (k - 1) * b.rs + (n - 1) * b.cs, "gemm: b is too short for its shape");
    let mut tile_out = [0.0f32; TILE_MAX];
    assert!(MR * nr <= TILE_MAX);
    for i0 in (0..m).step_by(MR) {
        let rows = MR.min(m - i0);
        let row_ptrs: [*const f32; MR] = std::array::from_fn(|r| a.data[(i0 + r.min(rows - 1)) * a.rs..].as_ptr());
        for p in 0..col_panels {
            let j0 = p * nr;
            let cols = nr.min(n - j0);
            let (panel, panel_rs) = if p >= packed_from {
                (packed_b[(p - packed_from) * k * nr..].as_ptr(), nr)
            } else {
                (b.data[j0..].as_ptr(), b.rs)
            };
            // SAFETY: the asserts above bound every A read (row < m, kk < k);
            // an in-place B panel reads columns j0..j0 + nr <= n of rows kk < k,
            // a packed one its k * nr values; tile_out holds MR * nr.
            unsafe { tile::<V, MR, NB>(k, &row_ptrs, a.cs, panel, panel_rs, tile_out.as_mut_ptr()) };
            if c_transposed {
                for l in 0..cols {
                    let out = &mut c[(j0 + l) * m + i0..(j0 + l) * m + i0 + rows];
                    for (r, o) in out.iter_mut().enumerate() {
                        let s = tile_out[r * nr + l];
                        *o = if accumulate { *o + s } else { s };
                    }
                }
                continue;
            }
            for (r, sums) in tile_out.chunks_exact(nr).enumerate().take(rows) {
                let out = &mut c[(i0 + r) * n + j0..(i0 + r) * n + j0 + cols];
                if accumulate {
                    out.iter_mut().zip(sums).for_each(|(o, &s)| *o += s);
                } else {
                    out.copy_from_slice(&sums[..cols]);
                }
            }
        }
    }
}

/// One register tile: `out[r][l] = sum over kk in order of a_r[kk * a_cs] * b[kk * b_rs + l]`
/// for `r < MR`, `l < NB * LANES`, each step one fused multiply-add.
///
/// # Safety
/// Each `a[r]` must be readable at `kk * a_cs` for `kk < k`, `b` at
/// `kk * b_rs + l`, and `out` must hold `MR * NB * LANES` floats.
#[inline(always)]
unsafe fn tile<V: vector::Vector, const MR: usize, const NB: usize>(
    k: usize,
    a: &[*const f32; MR],
    a_cs: usize,
    b: *const f32,
    b_rs: usize,
    out: *mut f32,
) {
    let nr = NB * V::LANES;
    let mut acc = [[V::zero(); NB]; MR];
    for kk in 0..k {
        // SAFETY: kk < k (the caller's contract).
        unsafe {
            let bv: [V; NB] = std::array::from_fn(|j| V::load(b.add(kk * b_rs + j * V::LANES)));
            for (acc_r, &a_r) in acc.iter_mut().zip(a) {
                let av = V::splat(*a_r.add(kk * a_cs));
                for (acc_rj, &bj) in acc_r.iter_mut().zip(&bv) {
                    *acc_rj = V::mul_add(av, bj, *acc_rj);
                }
            }
        }
    }
    for (r, acc_r) in acc.iter().enumerate() {
        for (j, v) in acc_r.iter().enumerate() {
            // SAFETY: r * nr + j * LANES + LANES <= MR * nr.
            unsafe { v.store(out.add(r * nr + j * V::LANES)) };
        }
    }
}

/// The vector types the tile runs on. Their one arithmetic operation is a
/// fused multiply-add, rounded once: the CPU's instruction, or
/// [`fma_exact`](crate::kernels::math::fma_exact) lane by lane where the CPU has none.
mod vector {
    pub trait Vector: Copy {
        const LANES: usize;
        fn zero() -> Self;
        fn splat(x: f32) -> Self;
        /// # Safety
        /// `p` must point to `LANES` readable floats.
        unsafe fn load(p: *const f32) -> Self;
        /// # Safety
        /// `p` must point to `LANES` writable floats.
        unsafe fn store(self, p: *mut f32);
        /// `a * b + c`, rounded once.
        fn mul_add(a: Self, b: Self, c: Self) -> Self;
    }

    /// Declares a vector type over `std::arch` intrinsics. Each method is
    /// `#[inline(always)]`, so it is compiled inside the caller, whose
    /// `#[target_feature]` enables the intrinsics.
    #[allow(unused_macros)]
    macro_rules! arch_vector {
        ($name:ident, $ty:ty, $lanes:expr, $zero:expr, $splat:path, $load:path, $store:path, |$a:ident, $b:ident, $c:ident| $fma:expr) => {
            #[derive(Clone, Copy)]
            pub struct $name($ty);
            impl Vector for $name {
                const LANES: usize = $lanes;
                #[inline(always)]
                fn zero() -> Self {
                    // SAFETY: the caller runs at a level with this extension.
                    $name(unsafe { $zero })
                }
                #[inline(always)]
                fn splat(x: f32) -> Self {
                    // SAFETY: as above.
                    $name(unsafe { $splat(x) })
                }
                #[inline(always)]
                unsafe fn load(p: *const f32) -> Self {
                    // SAFETY: the caller's contract.
                    $name(unsafe { $load(p) })
                }
                #[inline(always)]
                unsafe fn store(self, p: *mut f32) {
                    // SAFETY: the caller's contract.
                    unsafe { $store(p, self.0) }
                }
                #[inline(always)]
                fn mul_add(a: Self, b: Self, c: Self) -> Self {
                    let ($a, $b, $c) = (a.0, b.0, c.0);
                    // SAFETY: as for zero.
                    $name(unsafe { $fma })
                }
            }
        };
    }

    #[cfg(target_arch = "x86_64")]
    mod x86 {
        use super::Vector;
        use std::arch::x86_64::*;
        arch_vector!(
            F32x16,
            __m512,
            16,
            _mm512_setzero_ps(),
            _mm512_set1_ps,
            _mm512_loadu_ps,
            _mm512_storeu_ps,
            |a, b, c| _mm512_fmadd_ps(a, b, c)
        );
        arch_vector!(
            F32x8,
            __m256,
            8,
            _mm256_setzero_ps(),
            _mm256_set1_ps,
            _mm256_loadu_ps,
            _mm256_storeu_ps,
            |a, b, c| _mm256_fmadd_ps(a, b, c)
        );
    }
    #[cfg(target_arch = "x86_64")]
    pub use x86::{F32x8, F32x16};

    #[cfg(target_arch = "aarch64")]
    mod neon {
        use super::Vector;
        use std::arch::aarch64::*;
        arch_vector!(F32x4, float32x4_t, 4, vdupq_n_f32(0.0), vdupq_n_f32, vld1q_f32, vst1q_f32, |a, b, c| vfmaq_f32(
            c, a, b
        ));
    }
    #[cfg(target_arch = "aarch64")]
    pub use neon::F32x4;

    /// Four lanes of the software fma, for CPUs without an FMA instruction
    /// (x86-64's baseline): slow, and the same bits.
    #[allow(dead_code)]
    #[derive(Clone, Copy)]
    pub struct Emulated4([f32; 4]);
    impl Vector for Emulated4 {
        const LANES: usize = 4;
        #[inline(always)]
        fn zero() -> Self {
            Emulated4([0.0; 4])
        }
        #[inline(always)]
        fn splat(x: f32) -> Self {
            Emulated4([x; 4])
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            // SAFETY: the caller's contract.
            Emulated4(unsafe { std::ptr::read_unaligned(p as *const [f32; 4]) })
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            // SAFETY: the caller's contract.
            unsafe { std::ptr::write_unaligned(p as *mut [f32; 4], self.0) }
        }
        #[inline(always)]
        fn mul_add(a: Self, b: Self, c: Self) -> Self {
            Emulated4(std::array::from_fn(|l| crate::kernels::math::fma_exact(a.0[l], b.0[l], c.0[l])))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::simd::with_level;

    /// The definition: one running fused sum per output, in order.
    fn reference(m: usize, n: usize, k: usize, a: &[f32], b: &[f32], c: &mut [f32], accumulate: bool) {
        for i in 0..m {
            for j in 0..n {
                let mut s = 0.0f32;
                for kk in 0..k {
                    s = crate::kernels::math::fma_exact(a[i * k + kk], b[kk * n + j], s);
                }
                c[i * n + j] = if accumulate { c[i * n + j] + s } else { s };
            }
        }
    }

    fn values(len: usize, seed: u32) -> Vec<f32> {
        (0..len as u32)
            .map(|i| (((i.wrapping_mul(2_654_435_761) ^ seed) >> 8) as f32 / 16_777_216.0 - 0.5) * 3.0)
            .collect()
    }

    #[test]
    fn every_level_and_shape_gives_the_reference_bits() {
        let shapes = [
            (1, 1, 1),
            (1, 1, 0),
            (1, 100, 200),
            (1, 6, 100),
            (256, 1, 37),
            (19, 3, 11),
            (40, 12, 9),
            (33, 40, 1),
            (7, 33, 5),
            (9, 17, 64),
            (64, 200, 24),
            (13, 65, 129),
            (65, 1, 3),
            (3, 97, 400),
        ];
        for &(m, n, k) in &shapes {
            let (a, b, c0) = (values(m * k, 1), values(k * n, 2), values(m * n, 3));
            for accumulate in [false, true] {
                let mut want = c0.clone();
                reference(m, n, k, &a, &b, &mut want, accumulate);
                for level in [Level::Baseline, Level::Avx2, Level::Avx512] {
                    let mut got = c0.clone();
                    with_level(level, || {
                        gemm(
                            m,
                            n,
                            k,
                            Strided { data: &a, rs: k, cs: 1 },
                            Strided { data: &b, rs: n, cs: 1 },
                            &mut got,
                            accumulate,
                        )
                    });
                    let same = want.iter().zip(&got).all(|(x, y)| x.to_bits() == y.to_bits());
                    assert!(same, "{m}x{n}x{k} accumulate={accumulate} at {level:?}");
                }
            }
        }
    }

    #[test]
    fn transposed_operands_read_through_their_strides() {
        for (m, n, k) in [
            (5, 11, 7),
            (11, 5, 7),
            (3, 70, 9),
            (64, 200, 33),
            (30, 20, 1),
            (20, 2, 6),
            (256, 1, 40),
            (70, 12, 33),
            (40, 15, 9),
        ] {
            transposed_case(m, n, k);
        }
    }

    fn transposed_case(m: usize, n: usize, k: usize) {
        let (a, b) = (values(m * k, 4), values(k * n, 5));
        let at: Vec<f32> = (0..k * m).map(|idx| a[(idx % m) * k + idx / m]).collect();
        let bt: Vec<f32> = (0..n * k).map(|idx| b[(idx % k) * n + idx / k]).collect();
        let c0 = values(m * n, 6);
        for accumulate in [false, true] {
            let mut want = c0.clone();
            reference(m, n, k, &a, &b, &mut want, accumulate);
            for level in [Level::Baseline, Level::Avx2, Level::Avx512] {
                let views = [
                    (Strided { data: &at, rs: 1, cs: m }, Strided { data: &bt, rs: 1, cs: k }),
                    (Strided { data: &a, rs: k, cs: 1 }, Strided { data: &bt, rs: 1, cs: k }),
                    (Strided { data: &at, rs: 1, cs: m }, Strided { data: &b, rs: n, cs: 1 }),
                ];
                for (va, vb) in views {
                    let mut got = c0.clone();
                    with_level(level, || gemm(m, n, k, va, vb, &mut got, accumulate));
                    assert!(
                        want.iter().zip(&got).all(|(x, y)| x.to_bits() == y.to_bits()),
                        "{m}x{n}x{k} accumulate={accumulate} {level:?}"
                    );
                }
            }
        }
    }
}
