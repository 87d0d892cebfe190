//! Flush-to-zero for the CPU twins while they run a program.
//!
//! Subnormal floats (magnitudes below 1.2e-38) cost on the order of a
//! hundred cycles per operation on x86. Adam's second moments of parameters
//! whose gradients stay at zero (dead ReLU units) decay into that range, and
//! made the VAE's optimiser step 4x slower and the actor's 40x. GPUs flush
//! f32 subnormals too (WGSL allows it), so flushing brings the twins closer
//! to the device kernels, not further: the values flushed are far below any
//! tolerance the tests state.

use std::sync::Once;

/// MXCSR's flush-to-zero (bit 15) and denormals-are-zero (bit 6) bits.
#[cfg(target_arch = "x86_64")]
const FTZ_DAZ: u32 = 0x8040;

/// FPCR's flush-to-zero bit (24), which on aarch64 flushes subnormal inputs
/// and results alike, as FTZ and DAZ together do on x86-64.
#[cfg(target_arch = "aarch64")]
const FPCR_FZ: u64 = 1 << 24;

/// Sets flush-to-zero on this thread for as long as the guard lives, then
/// restores the thread's previous floating-point mode (MuJoCo, which runs on
/// the caller's thread, keeps IEEE subnormals).
pub struct FlushDenormals {
    #[cfg(target_arch = "x86_64")]
    saved: u32,
    #[cfg(target_arch = "aarch64")]
    saved: u64,
}

impl FlushDenormals {
    #[allow(deprecated)] // _mm_getcsr/_mm_setcsr: the only stable way to set MXCSR
    pub fn on_this_thread() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
            // SAFETY: reading and writing MXCSR only changes this thread's
            // floating-point mode (rounding is left as it is).
            let saved = unsafe { _mm_getcsr() };
            unsafe { _mm_setcsr(saved | FTZ_DAZ) };
            FlushDenormals { saved }
        }
        #[cfg(target_arch = "aarch64")]
        {
            let saved: u64;
            // SAFETY: reading and writing FPCR only changes this thread's
            // floating-point mode (rounding is left as it is).
            unsafe {
                std::arch::asm!("mrs {}, fpcr", out(reg) saved);
                std::arch::asm!("msr fpcr, {}", in(reg) saved | FPCR_FZ);
            }
            FlushDenormals { saved }
        }
        #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
        FlushDenormals {}
    }
}

impl Drop for FlushDenormals {
    #[allow(deprecated)]
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: restores the mode saved in `on_this_thread`.
        unsafe {
            std::arch::x86_64::_mm_setcsr(self.saved)
        };
        #[cfg(target_arch = "aarch64")]
        // SAFETY: as above.
        unsafe {
            std::arch::asm!("msr fpcr, {}", in(reg) self.saved)
        };
    }
}

/// Sets flush-to-zero, for good, on every thread of rayon's global pool
/// (which only the twins use), once per process.
pub fn on_rayon_pool() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        rayon::broadcast(|_| std::mem::forget(FlushDenormals::on_this_thread()));
    });
}

/// Whether this thread flushes subnormal results to zero. Not inlined: the
/// compiler assumes the default floating-point mode and could otherwise move
/// the test multiply across a mode change.
#[inline(never)]
pub fn flushing() -> bool {
    let tiny = std::hint::black_box(f32::MIN_POSITIVE);
    std::hint::black_box(tiny * 0.5) == 0.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_guard_flushes_and_restores() {
        let before = flushing();
        {
            let _guard = FlushDenormals::on_this_thread();
            assert!(flushing() || !cfg!(any(target_arch = "x86_64", target_arch = "aarch64")));
        }
        assert_eq!(flushing(), before);
    }

    #[test]
    fn the_pool_flushes() {
        on_rayon_pool();
        let all = rayon::broadcast(|_| flushing());
        assert!(all.iter().all(|&f| f) || !cfg!(any(target_arch = "x86_64", target_arch = "aarch64")));
    }
}
