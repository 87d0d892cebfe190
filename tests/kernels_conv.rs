//! The convolution bank on the GPU against its twin, and the twin's backward
//! passes against finite differences.
//!
//! Tolerance of the forward: sums of h*F products in different orders (up to
//! 64 * 24 = 1536 terms of size ~0.5): atol 1e-4. Where two time positions
//! are within that of each other the arg-max may legitimately differ; the
//! test then checks that the GPU's choice attains the maximum.

mod common;
use common::*;
use vdfp_gpu::kernels::conv::{self, ConvBank, ConvBankGpu, ConvForwardKernel};

fn banks() -> Vec<(ConvBank, usize)> {
    vec![
        (ConvBank { heights: vec![1], counts: vec![1], time: 1, features: 1 }, 1),
        (ConvBank { heights: vec![1, 3, 5], counts: vec![2, 3, 1], time: 7, features: 5 }, 3),
        (ConvBank { heights: vec![2, 7], counts: vec![3, 2], time: 7, features: 3 }, 65),
        (ConvBank::paper(24), 1),
        (ConvBank::paper(24), 64), // the paper's window: 64 steps of 17 obs + 1 time + 6 actions
    ]
}

/// Pre-activation of filter f at time t for window b (f64, for tie checks).
fn preact(bank: &ConvBank, x: &[f32], w: &[f32], b: usize, f: usize, t: usize) -> f64 {
    let (h, off) = bank.table()[f];
    let start = (b * bank.time + t) * bank.features;
    (0..h * bank.features).map(|j| w[off + j] as f64 * x[start + j] as f64).sum()
}

/// Banks that walk the CPU twin's paths: filter counts that leave partial
/// register tiles (not multiples of 5), windows that are not multiples of
/// the 16-position blocks, 1 to 4 blocks per tile, and filters tall enough
/// to take the dot-product path (fewer than 4 positions).
fn awkward_banks() -> Vec<(ConvBank, usize)> {
    vec![
        (ConvBank { heights: vec![1, 2, 3, 17, 35, 37], counts: vec![7, 3, 11, 6, 2, 1], time: 37, features: 5 }, 9),
        (ConvBank { heights: vec![1, 16, 33, 49, 64], counts: vec![4, 9, 5, 5, 13], time: 64, features: 24 }, 5),
        (ConvBank { heights: vec![4, 70], counts: vec![16, 2], time: 70, features: 3 }, 2),
        (ConvBank { heights: vec![1], counts: vec![1], time: 1, features: 1 }, 3),
    ]
}

/// The twin against the definition (f64 sums): each output is the ReLU of
/// the best position's pre-activation plus bias, and the kept arg-max
/// attains that best position.
#[test]
#[allow(clippy::needless_range_loop)] // f indexes the filter table, the bias and the outputs alike
fn conv_bank_forward_twin_matches_the_definition() {
    let mut r = rng("conv_forward_definition");
    for (bank, batch) in awkward_banks().into_iter().chain(banks()) {
        let nf = bank.filters();
        let x = random_vec(&mut r, batch * bank.time * bank.features, 1.0);
        let w = random_vec(&mut r, bank.weights(), 0.5);
        let bias = random_vec(&mut r, nf, 0.5);
        let (mut y, mut am) = (vec![f32::NAN; batch * nf], vec![u32::MAX; batch * nf]);
        conv::cpu::conv_bank_forward(&bank, &x, &w, &bias, &mut y, &mut am, batch).unwrap();
        for b in 0..batch {
            for f in 0..nf {
                let positions = bank.time - bank.table()[f].0 + 1;
                let best = (0..positions).map(|t| preact(&bank, &x, &w, b, f, t)).fold(f64::NEG_INFINITY, f64::max);
                let i = b * nf + f;
                let expected = (best + bias[f] as f64).max(0.0);
                assert!(
                    (y[i] as f64 - expected).abs() < 1e-4,
                    "{bank:?} window {b} filter {f}: {} against {expected}",
                    y[i]
                );
                assert!(
                    (am[i] as usize) < positions,
                    "{bank:?} window {b} filter {f}: arg-max {} of {positions} positions",
                    am[i]
                );
                let at = preact(&bank, &x, &w, b, f, am[i] as usize);
                assert!(
                    best - at < 1e-4,
                    "{bank:?} window {b} filter {f}: arg-max {} reaches {at}, best {best}",
                    am[i]
                );
            }
        }
    }
}

/// Both forward kernels against the twin, on the paper's bank and awkward
/// ones: more positions than a workgroup has invocations, a window too
/// large to stage in workgroup memory, group counts that are not multiples of 5.
#[test]
fn conv_bank_forward_matches_twin() {
    let mut r = rng("conv_forward");
    let g = gpu();
    let unstaged = (ConvBank { heights: vec![1, 9], counts: vec![3, 6], time: 60, features: 40 }, 3);
    let cases: Vec<_> = banks().into_iter().chain(awkward_banks()).chain([unstaged]).collect();
    for kernel in [ConvForwardKernel::PerWindow, ConvForwardKernel::Parallel] {
        for (bank, batch) in &cases {
            let (bank, batch) = (bank.clone(), *batch);
            let x = random_vec(&mut r, batch * bank.time * bank.features, 1.0);
            let w = random_vec(&mut r, bank.weights(), 0.5);
            let bias = random_vec(&mut r, bank.filters(), 0.5);
            let nf = bank.filters();
            let (mut y, mut am) = (vec![0.0; batch * nf], vec![0u32; batch * nf]);
            conv::cpu::conv_bank_forward(&bank, &x, &w, &bias, &mut y, &mut am, batch).unwrap();
            let gbank = ConvBankGpu::new(g, bank.clone()).unwrap().with_forward_kernel(kernel);
            let (ty, tam) = (poisoned(batch * nf), poisoned_u32(batch * nf));
            g.run_one(gbank.forward(g, &upload(&x), &upload(&w), &upload(&bias), &ty, &tam, batch).unwrap()).unwrap();
            assert_close(&format!("conv forward {kernel:?} {bank:?}"), &download(&ty), &y, 1e-4, 1e-5);
            let gam = g.ctx.read_u32(&tam).unwrap();
            for i in 0..batch * nf {
                if gam[i] != am[i] {
                    let (b, f) = (i / nf, i % nf);
                    assert!(
                        gam[i] as usize <= bank.time - bank.table()[f].0,
                        "{kernel:?}: argmax {} out of range",
                        gam[i]
                    );
                    let gap = (preact(&bank, &x, &w, b, f, gam[i] as usize)
                        - preact(&bank, &x, &w, b, f, am[i] as usize))
                    .abs();
                    assert!(
                        gap < 1e-4,
                        "{kernel:?}: argmax differs at {i}: gpu {} cpu {} with a gap of {gap}",
                        gam[i],
                        am[i]
                    );
                }
            }
        }
    }
}

/// A window whose time steps are all alike gives every position the same
/// pre-activation, bit for bit, in both GPU kernels (each position sums its
/// products in the same order): both keep the first. (The twin's SIMD
/// blocks and its tail sum in different orders, so its ties are not exact.)
#[test]
fn conv_bank_forward_keeps_the_first_of_tied_maxima() {
    let mut r = rng("conv_forward_ties");
    let g = gpu();
    let bank = ConvBank::paper(24);
    let batch = 3;
    let row: Vec<f32> = random_vec(&mut r, bank.features, 1.0);
    let x: Vec<f32> = (0..batch * bank.time).flat_map(|_| row.iter().copied()).collect();
    let w = random_vec(&mut r, bank.weights(), 0.5);
    // A large bias, so no output is clipped to zero by the ReLU.
    let bias = vec![100.0; bank.filters()];
    let nf = bank.filters();
    for kernel in [ConvForwardKernel::PerWindow, ConvForwardKernel::Parallel] {
        let gbank = ConvBankGpu::new(g, bank.clone()).unwrap().with_forward_kernel(kernel);
        let (ty, tam) = (poisoned(batch * nf), poisoned_u32(batch * nf));
        g.run_one(gbank.forward(g, &upload(&x), &upload(&w), &upload(&bias), &ty, &tam, batch).unwrap()).unwrap();
        assert_eq!(g.ctx.read_u32(&tam).unwrap(), vec![0; batch * nf], "{kernel:?}");
    }
}

/// The parallel kernel's longest invocation does a small part of the
/// per-window kernel's on the paper's bank, at most about a thousand
/// multiply-adds: a GPU's level waits for its slowest invocation.
#[test]
fn the_parallel_forward_spreads_the_work_over_time_steps() {
    let bank = ConvBank::paper(24);
    let per_window = ConvForwardKernel::PerWindow.max_invocation_fmas(&bank);
    let parallel = ConvForwardKernel::Parallel.max_invocation_fmas(&bank);
    // PerWindow: filters of height 32, 33 positions rounded to 36, 5 at once: 5 * 36 * 32 * 24.
    assert_eq!(per_window, 5 * 36 * 32 * 24);
    // Parallel: a part of 192 weights of one position, for 5 filters (every height in one round).
    assert_eq!(parallel, 5 * 192);
    for features in [17, 24, 40] {
        let bank = ConvBank::paper(features);
        let most = ConvForwardKernel::Parallel.max_invocation_fmas(&bank);
        assert!(most <= 1000, "{features} features: {most} multiply-adds in one invocation");
    }
}

#[test]
fn conv_bank_backward_matches_twin() {
    let mut r = rng("conv_backward");
    let g = gpu();
    for (bank, batch) in banks() {
        let nf = bank.filters();
        let x = random_vec(&mut r, batch * bank.time * bank.features, 1.0);
        let w = random_vec(&mut r, bank.weights(), 0.5);
        let bias = random_vec(&mut r, nf, 0.5);
        let dy = random_vec(&mut r, batch * nf, 1.0);
        let (mut y, mut am) = (vec![0.0; batch * nf], vec![0u32; batch * nf]);
        conv::cpu::conv_bank_forward(&bank, &x, &w, &bias, &mut y, &mut am, batch).unwrap();
        let (mut dw, mut db, mut dx) = (vec![0.0; w.len()], vec![0.0; nf], vec![0.0; x.len()]);
        conv::cpu::conv_bank_backward_filter(&bank, &x, &y, &dy, &am, &mut dw, &mut db, batch).unwrap();
        conv::cpu::conv_bank_backward_input(&bank, &w, &y, &dy, &am, &mut dx, batch).unwrap();

        // Same y and argmax on both sides: the backward kernels are compared alone.
        let gbank = ConvBankGpu::new(g, bank.clone()).unwrap();
        let tam = g.ctx.tensor_from_u32("argmax", &am).unwrap();
        let (tx, tw, ty, tdy) = (upload(&x), upload(&w), upload(&y), upload(&dy));
        let (tdw, tdb, tdx) = (poisoned(w.len()), poisoned(nf), poisoned(x.len()));
        let mut p = vdfp_gpu::gpu::DispatchList::new();
        p.push(gbank.backward_filter(g, &tx, &ty, &tdy, &tam, &tdw, &tdb, batch).unwrap());
        p.push(gbank.backward_input(g, &tw, &ty, &tdy, &tam, &tdx, batch).unwrap());
        g.run(&p).unwrap();
        // Both sum over the batch / filters in the same order: near-exact.
        assert_close(&format!("conv dW {bank:?}"), &download(&tdw), &dw, 1e-5, 1e-5);
        assert_close(&format!("conv dbias {bank:?}"), &download(&tdb), &db, 1e-5, 1e-5);
        assert_close(&format!("conv dX {bank:?}"), &download(&tdx), &dx, 1e-5, 1e-5);
    }
}

#[test]
fn conv_bank_twin_backward_matches_finite_differences() {
    let mut r = rng("conv_fd");
    let bank = ConvBank { heights: vec![1, 2, 4], counts: vec![2, 2, 1], time: 6, features: 3 };
    let batch = 2;
    let nf = bank.filters();
    let x = random_vec(&mut r, batch * 18, 1.0);
    let w = random_vec(&mut r, bank.weights(), 1.0);
    let bias = random_vec(&mut r, nf, 0.3);
    let dy = random_vec(&mut r, batch * nf, 1.0);
    let fwd = |x: &[f32], w: &[f32], b: &[f32]| {
        let (mut y, mut am) = (vec![0.0; batch * nf], vec![0u32; batch * nf]);
        conv::cpu::conv_bank_forward(&bank, x, w, b, &mut y, &mut am, batch).unwrap();
        (y, am)
    };
    let (y, am) = fwd(&x, &w, &bias);
    let (mut dw, mut db, mut dx) = (vec![0.0; w.len()], vec![0.0; nf], vec![0.0; x.len()]);
    conv::cpu::conv_bank_backward_filter(&bank, &x, &y, &dy, &am, &mut dw, &mut db, batch).unwrap();
    conv::cpu::conv_bank_backward_input(&bank, &w, &y, &dy, &am, &mut dx, batch).unwrap();
    // A step that changes an arg-max or a ReLU's side is a kink: leave it out.
    let kink = |(y2, am2): (Vec<f32>, Vec<u32>)| am2 != am || y2.iter().zip(&y).any(|(a, b)| (*a > 0.0) != (*b > 0.0));
    let h = 1e-3;
    let n1 = check_gradient(
        "conv dX",
        &x,
        &dx,
        h,
        5e-3,
        |xp| dot(&fwd(xp, &w, &bias).0, &dy),
        |_, p, m| kink(fwd(p, &w, &bias)) || kink(fwd(m, &w, &bias)),
    );
    let n2 = check_gradient(
        "conv dW",
        &w,
        &dw,
        h,
        5e-3,
        |wp| dot(&fwd(&x, wp, &bias).0, &dy),
        |_, p, m| kink(fwd(&x, p, &bias)) || kink(fwd(&x, m, &bias)),
    );
    let n3 = check_gradient(
        "conv dbias",
        &bias,
        &db,
        h,
        5e-3,
        |bp| dot(&fwd(&x, &w, bp).0, &dy),
        |_, p, m| kink(fwd(&x, &w, p)) || kink(fwd(&x, &w, m)),
    );
    assert!(
        n1 > x.len() * 8 / 10 && n2 > w.len() * 8 / 10 && n3 >= nf / 2,
        "too many kinks: {n1}/{} {n2}/{} {n3}/{nf}",
        x.len(),
        w.len()
    );
}

#[test]
fn aggregation_view_is_the_row_major_reshape() {
    // [B, 256, 24] seen as [B*64, 4*24]: row b*64 + r holds steps 4r..4r+4 of window b.
    let (rows, width) = conv::aggregation_view(2, 256, 24).unwrap();
    assert_eq!((rows, width), (128, 96));
    let x: Vec<f32> = (0..2 * 256 * 24).map(|i| i as f32).collect();
    let (b, r, j, c) = (1, 10, 3, 5);
    let step = r * 4 + j;
    assert_eq!(x[(b * 64 + r) * width + j * 24 + c], x[(b * 256 + step) * 24 + c]);
    assert!(conv::aggregation_view(2, 64, 24).is_err());
    assert!(conv::aggregation_view(2, 100, 24).is_err());
}

#[test]
fn paper_bank_has_the_papers_shape() {
    let bank = ConvBank::paper(24);
    assert_eq!(bank.filters(), 75);
    // The CNN forward over a batch of 64 windows is about 62 MFLOP.
    let mflop = bank.flops(64) / 1e6;
    assert!((60.0..64.0).contains(&mflop), "{mflop}");
}

#[test]
fn bad_banks_are_errors() {
    let g = gpu();
    let too_tall = ConvBank { heights: vec![8], counts: vec![1], time: 4, features: 2 };
    let err = ConvBankGpu::new(g, too_tall).err().unwrap().to_string();
    assert!(err.contains("conv/conv_bank") && err.contains("longer than the window"), "{err}");
    let empty = ConvBank { heights: vec![1], counts: vec![0], time: 4, features: 2 };
    assert!(empty.validate().is_err());
    let bank = ConvBankGpu::new(g, ConvBank { heights: vec![1], counts: vec![2], time: 4, features: 2 }).unwrap();
    let err = bank
        .forward(g, &upload(&[0.0; 7]), &upload(&[0.0; 4]), &upload(&[0.0; 2]), &poisoned(2), &poisoned_u32(2), 1)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("x 7"), "{err}");
}
