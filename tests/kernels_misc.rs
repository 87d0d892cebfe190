//! Elementwise, loss, RNG, optimiser and reduction kernels on the GPU against
//! their CPU twins; backward passes of the twins against finite differences;
//! Adam against hand-computed values.
//!
//! Tolerances: elementwise kernels with only + - * / agree to 1e-6; those
//! with exp/log/cos (sigmoid, KL, Box-Muller) differ by the GPU's and libm's
//! last bits, so 1e-5 relative. Reductions use the same order on both sides.

mod common;
use common::*;
use vdfp_gpu::gpu::{DType, DispatchList};
use vdfp_gpu::kernels::elementwise::{self, Cols, CopyCols};
use vdfp_gpu::kernels::loss::{self, LogSigmaClip};
use vdfp_gpu::kernels::optim::{self, AdamConfig};
use vdfp_gpu::kernels::reduce;
use vdfp_gpu::kernels::rng::{self, Distribution, RngKey};

const LENS: &[usize] = &[1, 255, 257, 64 * 75, 64 * 400];

fn counters(values: &[u32]) -> vdfp_gpu::gpu::GpuTensor {
    gpu().ctx.tensor_from_u32("counters", values).unwrap()
}

#[test]
fn highway_and_pairwise_match_twins() {
    let mut r = rng("highway_pairwise");
    let g = gpu();
    for &n in LENS {
        let (h, x, dy) = (random_vec(&mut r, n, 3.0), random_vec(&mut r, n, 1.0), random_vec(&mut r, n, 1.0));
        let (ty, tdh, tdx) = (poisoned(n), poisoned(n), poisoned(n));
        let (th, tx, tdy) = (upload(&h), upload(&x), upload(&dy));
        let mut p = DispatchList::new();
        p.push(elementwise::highway_forward(g, &th, &tx, &ty).unwrap());
        p.push(elementwise::highway_backward(g, &th, &tx, &tdy, &tdh, &tdx).unwrap());
        let (tout, tda, tdb) = (poisoned(n), poisoned(n), poisoned(n));
        p.push(elementwise::pairwise_forward(g, &th, &tx, &tout).unwrap());
        p.push(elementwise::pairwise_backward(g, &th, &tx, &tdy, &tda, &tdb).unwrap());
        g.run(&p).unwrap();
        let (mut y, mut dh, mut dx) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        elementwise::cpu::highway_forward(&h, &x, &mut y);
        elementwise::cpu::highway_backward(&h, &x, &dy, &mut dh, &mut dx);
        assert_close("highway y", &download(&ty), &y, 1e-6, 1e-5);
        assert_close("highway dh", &download(&tdh), &dh, 1e-6, 1e-5);
        assert_close("highway dx", &download(&tdx), &dx, 1e-6, 1e-5);
        let (mut out, mut da, mut db) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        elementwise::cpu::pairwise_forward(&h, &x, &mut out);
        elementwise::cpu::pairwise_backward(&h, &x, &dy, &mut da, &mut db);
        assert_close("pairwise out", &download(&tout), &out, 1e-6, 1e-5);
        assert_close("pairwise da", &download(&tda), &da, 1e-6, 1e-5);
        assert_close("pairwise db", &download(&tdb), &db, 1e-6, 1e-5);
    }
}

#[test]
fn highway_and_pairwise_twins_match_finite_differences() {
    let mut r = rng("highway_fd");
    let n = 40;
    let (h, x, dy) = (random_vec(&mut r, n, 2.0), random_vec(&mut r, n, 1.0), random_vec(&mut r, n, 1.0));
    let (mut dh, mut dx) = (vec![0.0; n], vec![0.0; n]);
    elementwise::cpu::highway_backward(&h, &x, &dy, &mut dh, &mut dx);
    let hw = |h: &[f32], x: &[f32]| {
        let mut y = vec![0.0; n];
        elementwise::cpu::highway_forward(h, x, &mut y);
        dot(&y, &dy)
    };
    let kink = |i: usize, p: &[f32], m: &[f32]| (p[i] > 0.0) != (m[i] > 0.0);
    check_gradient("highway dh", &h, &dh, 1e-2, 2e-3, |hp| hw(hp, &x), kink);
    check_gradient("highway dx", &x, &dx, 1e-2, 2e-3, |xp| hw(&h, xp), |_, _, _| false);
    let (mut da, mut db) = (vec![0.0; n], vec![0.0; n]);
    elementwise::cpu::pairwise_backward(&h, &x, &dy, &mut da, &mut db);
    let pw = |a: &[f32], b: &[f32]| {
        let mut y = vec![0.0; n];
        elementwise::cpu::pairwise_forward(a, b, &mut y);
        dot(&y, &dy)
    };
    check_gradient("pairwise da", &h, &da, 1e-2, 2e-3, |ap| pw(ap, &x), |_, _, _| false);
    check_gradient("pairwise db", &x, &db, 1e-2, 2e-3, |bp| pw(&h, bp), kink);
}

#[test]
fn concat_and_split_round_trip_and_match_twin() {
    let mut r = rng("concat");
    let g = gpu();
    for rows in [1, 3, 64] {
        let (a, b) = (random_vec(&mut r, rows * 5, 1.0), random_vec(&mut r, rows * 3, 1.0));
        let (ta, tb, tcat) = (upload(&a), upload(&b), poisoned(rows * 8));
        let mut p = DispatchList::new();
        p.extend(elementwise::concat(g, &[&ta, &tb], &tcat, rows).unwrap());
        // Split back, the second part accumulating onto a copy of b (as a gradient would).
        let (ta2, tb2) = (poisoned(rows * 5), upload(&b));
        p.push(
            elementwise::copy_cols(
                g,
                &tcat,
                &ta2,
                CopyCols {
                    rows,
                    cols: 5,
                    src: Cols { stride: 8, offset: 0 },
                    dst: Cols { stride: 5, offset: 0 },
                    accumulate: false,
                },
            )
            .unwrap(),
        );
        p.push(
            elementwise::copy_cols(
                g,
                &tcat,
                &tb2,
                CopyCols {
                    rows,
                    cols: 3,
                    src: Cols { stride: 8, offset: 5 },
                    dst: Cols { stride: 3, offset: 0 },
                    accumulate: true,
                },
            )
            .unwrap(),
        );
        g.run(&p).unwrap();
        let mut cat = vec![0.0; rows * 8];
        elementwise::cpu::copy_cols(
            &a,
            &mut cat,
            CopyCols {
                rows,
                cols: 5,
                src: Cols { stride: 5, offset: 0 },
                dst: Cols { stride: 8, offset: 0 },
                accumulate: false,
            },
        )
        .unwrap();
        elementwise::cpu::copy_cols(
            &b,
            &mut cat,
            CopyCols {
                rows,
                cols: 3,
                src: Cols { stride: 3, offset: 0 },
                dst: Cols { stride: 8, offset: 5 },
                accumulate: false,
            },
        )
        .unwrap();
        assert_close("concat", &download(&tcat), &cat, 0.0, 0.0);
        assert_close("split a", &download(&ta2), &a, 0.0, 0.0);
        let doubled: Vec<f32> = b.iter().map(|v| 2.0 * v).collect();
        assert_close("split b accumulated", &download(&tb2), &doubled, 0.0, 0.0);
    }
    let bad = CopyCols {
        rows: 2,
        cols: 4,
        src: Cols { stride: 3, offset: 0 },
        dst: Cols { stride: 4, offset: 0 },
        accumulate: false,
    };
    assert!(
        elementwise::copy_cols(g, &upload(&[0.0; 6]), &poisoned(8), bad)
            .err()
            .unwrap()
            .to_string()
            .contains("copy_cols")
    );
}

#[test]
fn copy_u32_matches_twin_and_rejects_mismatched_lengths() {
    use rand::Rng;
    let mut r = rng("copy_u32");
    let g = gpu();
    for &n in LENS {
        let src: Vec<u32> = (0..n).map(|_| r.random::<u32>()).collect();
        let (ts, td) =
            (g.ctx.tensor_from_u32("src", &src).unwrap(), g.ctx.tensor_from_u32("dst", &vec![7; n]).unwrap());
        g.run_one(elementwise::copy_u32(g, &ts, &td).unwrap()).unwrap();
        let mut want = vec![7; n];
        elementwise::cpu::copy_u32(&src, &mut want).unwrap();
        assert_eq!(g.ctx.read_u32(&td).unwrap(), want, "n={n}");
        assert_eq!(want, src);
    }
    let (a, b) = (g.ctx.tensor_from_u32("a", &[1, 2, 3]).unwrap(), g.ctx.tensor_from_u32("b", &[0; 4]).unwrap());
    let err = elementwise::copy_u32(g, &a, &b).err().expect("lengths differ").to_string();
    assert!(err.contains("elementwise/copy_u32"), "{err}");
    assert!(elementwise::cpu::copy_u32(&[1, 2, 3], &mut [0; 4]).is_err());
}

#[test]
fn rng_kernel_draws_the_twins_numbers() {
    let g = gpu();
    let key = RngKey { seed: 1234, stream: 7, counter_slot: 1 };
    let c = counters(&[5, 42]);
    for &n in LENS {
        for dist in [Distribution::Uniform, Distribution::Normal] {
            let out = poisoned(n);
            g.run_one(rng::rng_fill(g, &c, &out, key, dist).unwrap()).unwrap();
            let mut want = vec![0.0; n];
            rng::cpu::rng_fill(&mut want, key, 42, dist);
            // Uniforms are bit-identical; normals differ only in log/cos's last bits.
            let (atol, rtol) = if dist == Distribution::Uniform { (0.0, 0.0) } else { (1e-5, 1e-5) };
            assert_close(&format!("rng {dist:?} {n}"), &download(&out), &want, atol, rtol);
        }
    }
}

#[test]
fn dropout_matches_twin_and_replays_with_fresh_masks() {
    let mut r = rng("dropout");
    let g = gpu();
    let n = 64 * 75;
    let x = random_vec(&mut r, n, 1.0);
    let key = RngKey { seed: 9, stream: 3, counter_slot: 0 };
    let c = counters(&[0]);
    let (tx, ty) = (upload(&x), poisoned(n));
    // One recorded step: bump the counter, then apply dropout. Replayed twice.
    let mut p = DispatchList::new();
    p.push(optim::counter_increment(g, &c, 0).unwrap());
    p.push(elementwise::dropout(g, &c, &tx, &ty, 0.2, key).unwrap());
    let mut previous = Vec::new();
    for step in 1..=2u32 {
        g.run(&p).unwrap();
        let got = download(&ty);
        let mut want = vec![0.0; n];
        elementwise::cpu::dropout(&x, &mut want, 0.2, key, step);
        assert_close(&format!("dropout step {step}"), &got, &want, 1e-7, 1e-6);
        let dropped = got.iter().filter(|&&v| v == 0.0).count() as f64 / n as f64;
        assert!((dropped - 0.2).abs() < 0.03, "dropped fraction {dropped}");
        assert_ne!(got, previous, "the mask must change between steps");
        previous = got;
    }
    assert_eq!(g.ctx.read_u32(&c).unwrap(), vec![2]);
    assert!(elementwise::dropout(g, &c, &tx, &ty, 1.0, key).is_err());
    assert!(elementwise::dropout(g, &c, &tx, &ty, 0.2, RngKey { counter_slot: 3, ..key }).is_err());
}

#[test]
fn mse_and_kl_match_twins() {
    let mut r = rng("losses");
    let g = gpu();
    for (rows, cols) in [(1, 1), (3, 7), (64, 1), (64, 100), (64, 50), (129, 33)] {
        let n = rows * cols;
        let (p, t) = (random_vec(&mut r, n, 2.0), random_vec(&mut r, n, 2.0));
        let (tg, tl) = (poisoned(n), poisoned(1));
        g.run_one(loss::mse_loss(g, &upload(&p), &upload(&t), &tg, &tl, 0.5).unwrap()).unwrap();
        let mut grad = vec![0.0; n];
        let l = loss::cpu::mse_loss(&p, &t, &mut grad, 0.5);
        assert_close("mse grad", &download(&tg), &grad, 0.0, 1e-6);
        assert_close("mse loss", &download(&tl), &[l], 0.0, 1e-6);

        // log-sigma over [-6, 17] so both clip bounds are exercised.
        let mu = random_vec(&mut r, n, 2.0);
        let ls: Vec<f32> = random_vec(&mut r, n, 1.0).iter().map(|u| 5.5 + 11.5 * u).collect();
        let ls: Vec<f32> = ls.iter().map(|&v| if v > 6.0 && v < 14.0 { v - 8.0 } else { v }).collect();
        let (tdmu, tdls, tkl) = (poisoned(n), poisoned(n), poisoned(1));
        g.run_one(
            loss::kl_normal(g, &upload(&mu), &upload(&ls), &tdmu, &tdls, &tkl, rows, LogSigmaClip::PAPER, 1000.0)
                .unwrap(),
        )
        .unwrap();
        let (mut dmu, mut dls) = (vec![0.0; n], vec![0.0; n]);
        let kl = loss::cpu::kl_normal(&mu, &ls, &mut dmu, &mut dls, rows, LogSigmaClip::PAPER, 1000.0);
        assert_close("kl dmu", &download(&tdmu), &dmu, 0.0, 1e-6);
        assert_close("kl dlog_sigma", &download(&tdls), &dls, 1e-3, 2e-5);
        assert_close("kl loss", &download(&tkl), &[kl], 0.0, 2e-5);
    }
}

#[test]
fn loss_twins_match_finite_differences() {
    let mut r = rng("loss_fd");
    let (rows, cols) = (3, 4);
    let n = rows * cols;
    let (p, t) = (random_vec(&mut r, n, 1.0), random_vec(&mut r, n, 1.0));
    let mut grad = vec![0.0; n];
    loss::cpu::mse_loss(&p, &t, &mut grad, 2.0);
    check_gradient(
        "mse",
        &p,
        &grad,
        1e-2,
        1e-3,
        |pp| loss::cpu::mse_loss(pp, &t, &mut vec![0.0; n], 2.0) as f64,
        |_, _, _| false,
    );

    let mu = random_vec(&mut r, n, 1.0);
    // Some log-sigmas outside the clip range: their gradient must be zero, as
    // must the finite difference. (A narrow range keeps exp(2 l) small enough
    // for f32 differences; the paper's [-4, 15] is used on the GPU tests.)
    let mut ls = random_vec(&mut r, n, 1.0);
    ls[0] = -1.5;
    ls[1] = 1.5;
    let (mut dmu, mut dls) = (vec![0.0; n], vec![0.0; n]);
    let clip = LogSigmaClip { lo: -1.0, hi: 1.0 };
    loss::cpu::kl_normal(&mu, &ls, &mut dmu, &mut dls, rows, clip, 3.0);
    assert_eq!((dls[0], dls[1]), (0.0, 0.0));
    let kl = |mu: &[f32], ls: &[f32]| {
        loss::cpu::kl_normal(mu, ls, &mut vec![0.0; n], &mut vec![0.0; n], rows, clip, 3.0) as f64
    };
    check_gradient("kl mu", &mu, &dmu, 1e-2, 1e-3, |m| kl(m, &ls), |_, _, _| false);
    // A log-sigma within h of a clip bound puts the clip's kink between the two
    // differences, which then mix the slope with zero: such points are skipped.
    let straddles_clip = |i: usize, plus: &[f32], minus: &[f32]| {
        [clip.lo, clip.hi].iter().any(|&bound| (plus[i] > bound) != (minus[i] > bound))
    };
    check_gradient("kl log_sigma", &ls, &dls, 1e-3, 2e-3, |l| kl(&mu, l), straddles_clip);

    // Reparameterised sample: the noise is fixed by the key, so z is a smooth function of mu, log-sigma.
    let key = RngKey { seed: 5, stream: 1, counter_slot: 0 };
    let dz = random_vec(&mut r, n, 1.0);
    let sample = |mu: &[f32], ls: &[f32]| {
        let (mut z, mut eps) = (vec![0.0; n], vec![0.0; n]);
        loss::cpu::reparam_forward(mu, ls, &mut z, &mut eps, 0.2, clip, key, 3);
        (z, eps)
    };
    let (_, eps) = sample(&mu, &ls);
    assert!(
        eps.iter().all(|e| e.abs() <= 0.2) && eps.iter().any(|e| e.abs() == 0.2),
        "noise must be clipped to +-0.2: {eps:?}"
    );
    let (mut gmu, mut gls) = (vec![0.0; n], vec![0.0; n]);
    loss::cpu::reparam_backward(&ls, &eps, &dz, &mut gmu, &mut gls, clip, false);
    check_gradient("reparam mu", &mu, &gmu, 1e-2, 1e-3, |m| dot(&sample(m, &ls).0, &dz), |_, _, _| false);
    check_gradient("reparam log_sigma", &ls, &gls, 1e-3, 2e-3, |l| dot(&sample(&mu, l).0, &dz), straddles_clip);
}

#[test]
fn reparam_matches_twin_with_every_clip() {
    let mut r = rng("reparam");
    let g = gpu();
    let clip = LogSigmaClip::PAPER;
    for &n in &[1usize, 257, 64 * 50] {
        for noise_clip in [0.0, 0.2, 2.0, f32::INFINITY] {
            let (mu, ls, dz) = (random_vec(&mut r, n, 1.0), random_vec(&mut r, n, 5.0), random_vec(&mut r, n, 1.0));
            let key = RngKey { seed: 77, stream: 2, counter_slot: 0 };
            let c = counters(&[11]);
            let (tz, teps, tdmu, tdls) = (poisoned(n), poisoned(n), upload(&vec![0.5; n]), upload(&vec![0.25; n]));
            let (tmu, tls) = (upload(&mu), upload(&ls));
            let mut p = DispatchList::new();
            p.push(loss::reparam_forward(g, &c, &tmu, &tls, &tz, &teps, noise_clip, clip, key).unwrap());
            p.push(loss::reparam_backward(g, &tls, &teps, &upload(&dz), &tdmu, &tdls, clip, true).unwrap());
            g.run(&p).unwrap();
            let (mut z, mut eps) = (vec![0.0; n], vec![0.0; n]);
            loss::cpu::reparam_forward(&mu, &ls, &mut z, &mut eps, noise_clip, clip, key, 11);
            let (mut dmu, mut dls) = (vec![0.5; n], vec![0.25; n]);
            loss::cpu::reparam_backward(&ls, &eps, &dz, &mut dmu, &mut dls, clip, true);
            assert_close(&format!("reparam eps c={noise_clip}"), &download(&teps), &eps, 1e-5, 1e-5);
            assert_close(&format!("reparam z c={noise_clip}"), &download(&tz), &z, 1e-4, 1e-5);
            assert_close("reparam dmu", &download(&tdmu), &dmu, 1e-6, 1e-6);
            assert_close("reparam dlog_sigma", &download(&tdls), &dls, 1e-4, 1e-5);
            if noise_clip == 0.0 {
                assert_close("c = 0 gives the mean", &download(&tz), &mu, 0.0, 0.0);
            }
        }
    }
    let c = counters(&[0]);
    let t = upload(&[0.0; 4]);
    assert!(
        loss::reparam_forward(
            g,
            &c,
            &t,
            &t,
            &poisoned(4),
            &poisoned(4),
            -1.0,
            clip,
            RngKey { seed: 0, stream: 0, counter_slot: 0 }
        )
        .is_err()
    );
}

#[test]
fn adam_matches_hand_computed_values() {
    // One parameter, gradients 0.5, -1.0, 2.0; lr 0.1, betas (0.9, 0.999), eps 1e-8.
    // t=1: m = 0.05, v = 0.00025, m_hat = 0.5, v_hat = 0.25  -> p = 1 - 0.1 * 0.5/0.5 = 0.9
    // t=2: m = 0.045 - 0.1 = -0.055, v = 0.00024975 + 0.001 = 0.00124975,
    //      m_hat = -0.055/0.19 = -0.289474, v_hat = 0.00124975/0.001999 = 0.625188,
    //      p = 0.9 + 0.1 * 0.289474/0.790688 = 0.936610
    // t=3: m = -0.0495 + 0.2 = 0.1505, v = 0.001248500 + 0.004 = 0.005248500,
    //      m_hat = 0.1505/0.271 = 0.555351, v_hat = 0.0052485/0.002997001 = 1.751251,
    //      p = 0.936610 - 0.1 * 0.555351/1.323349 = 0.894644
    let expected = [0.9f32, 0.936610, 0.894644];
    let cfg = AdamConfig { lr: 0.1, beta1: 0.9, beta2: 0.999, eps: 1e-8 };
    let g = gpu();
    let c = counters(&[0]);
    let (tp, tm, tv, tg) = (upload(&[1.0]), upload(&[0.0]), upload(&[0.0]), upload(&[0.0]));
    let mut step = DispatchList::new();
    step.push(optim::counter_increment(g, &c, 0).unwrap());
    step.push(optim::adam(g, &c, 0, &tg, &tp, &tm, &tv, cfg).unwrap());
    let (mut p, mut m, mut v) = ([1.0f32], [0.0f32], [0.0f32]);
    for (t, (&grad, &want)) in [0.5f32, -1.0, 2.0].iter().zip(&expected).enumerate() {
        g.ctx.write(&tg, &[grad]).unwrap();
        g.run(&step).unwrap();
        optim::cpu::adam(t as u32 + 1, &[grad], &mut p, &mut m, &mut v, cfg);
        assert!((p[0] - want).abs() < 2e-6, "twin step {}: {} vs {want}", t + 1, p[0]);
        let got = download(&tp)[0];
        assert!((got - want).abs() < 2e-6, "gpu step {}: {got} vs {want}", t + 1);
    }
}

#[test]
fn adam_matches_twin_on_a_parameter_set() {
    let mut r = rng("adam");
    let g = gpu();
    let cfg = AdamConfig::with_lr(1e-3);
    // One buffer of several views, as a model's parameter set is laid out.
    let lens = [24 * 400, 400, 401, 1];
    let views = g.ctx.tensors("params", &lens, DType::F32).unwrap();
    let n: usize = lens.iter().sum();
    let params = random_vec(&mut r, n, 1.0);
    let mut off = 0;
    let mut view_params = Vec::new();
    for (v, &l) in views.iter().zip(&lens) {
        g.ctx.write(v, &params[off..off + l]).unwrap();
        view_params.push(params[off..off + l].to_vec());
        off += l;
    }
    let c = counters(&[0]);
    let mut p = DispatchList::new();
    p.push(optim::counter_increment(g, &c, 0).unwrap());
    let mut state = Vec::new();
    for (v, &l) in views.iter().zip(&lens) {
        let (tg, tm, tv) = (poisoned(l), upload(&vec![0.0; l]), upload(&vec![0.0; l]));
        p.push(optim::adam(g, &c, 0, &tg, v, &tm, &tv, cfg).unwrap());
        state.push((tg, tm, tv));
    }
    let mut cpu_state: Vec<(Vec<f32>, Vec<f32>)> = lens.iter().map(|&l| (vec![0.0; l], vec![0.0; l])).collect();
    for t in 1..=5 {
        for (i, (tg, _, _)) in state.iter().enumerate() {
            let grad = random_vec(&mut r, lens[i], 1.0);
            g.ctx.write(tg, &grad).unwrap();
            let (m, v) = &mut cpu_state[i];
            optim::cpu::adam(t, &grad, &mut view_params[i], m, v, cfg);
        }
        g.run(&p).unwrap();
    }
    for (i, v) in views.iter().enumerate() {
        assert_close(&format!("adam view {i}"), &download(v), &view_params[i], 1e-6, 1e-5);
    }
    assert!(
        optim::adam(g, &c, 0, &state[1].0, &views[1], &state[1].1, &state[1].2, AdamConfig::with_lr(-1.0)).is_err()
    );
}

#[test]
fn reductions_and_fill_match_twins() {
    let mut r = rng("reduce");
    let g = gpu();
    for (rows, cols) in [(1, 1), (64, 1), (1, 300), (64, 400), (1000, 7)] {
        let x = random_vec(&mut r, rows * cols, 1.0);
        let init = random_vec(&mut r, cols, 1.0);
        let (tcol, tacc, tall) = (poisoned(cols), upload(&init), poisoned(1));
        let tx = upload(&x);
        let mut p = DispatchList::new();
        p.push(reduce::sum_rows(g, &tx, &tcol, rows, cols, 0.5, false).unwrap());
        p.push(reduce::sum_rows(g, &tx, &tacc, rows, cols, 1.0, true).unwrap());
        p.push(reduce::sum_all(g, &tx, &tall, 2.0, false).unwrap());
        g.run(&p).unwrap();
        let mut col = vec![0.0; cols];
        reduce::cpu::sum_rows(&x, &mut col, rows, cols, 0.5, false);
        let mut acc = init.clone();
        reduce::cpu::sum_rows(&x, &mut acc, rows, cols, 1.0, true);
        assert_close("sum_rows", &download(&tcol), &col, 0.0, 0.0);
        assert_close("sum_rows accumulate", &download(&tacc), &acc, 0.0, 0.0);
        assert_close("sum_all", &download(&tall), &[reduce::cpu::sum_all(&x, 2.0)], 0.0, 0.0);
        let exact: f64 = x.iter().map(|&v| v as f64).sum::<f64>() * 2.0;
        assert!((download(&tall)[0] as f64 - exact).abs() < 1e-4 * (rows * cols) as f64);
    }
    for n in [1usize, 256, 70_000] {
        let t = poisoned(n);
        g.run_one(reduce::fill(g, &t, 0.0).unwrap()).unwrap();
        assert!(download(&t).iter().all(|&v| v == 0.0));
    }
    assert!(reduce::sum_rows(g, &upload(&[0.0; 6]), &poisoned(4), 2, 3, 1.0, false).is_err());
}

#[test]
fn large_one_dimensional_problems_use_a_two_dimensional_grid() {
    let g = gpu();
    // More than 65535 workgroups of 256: the grid spills into y.
    let n = 65_536 * 256 + 1000;
    let grid = g.grid_1d(n, 256);
    assert!(grid[1] > 1, "{grid:?}");
    let t = poisoned(n);
    g.run_one(reduce::fill(g, &t, 3.0).unwrap()).unwrap();
    let back = download(&t);
    assert!(back.iter().all(|&v| v == 3.0), "every element written");
}

#[test]
fn buffers_over_the_adapters_limits_are_errors_not_panics() {
    let g = gpu();
    let limit = g.ctx.limits.max_storage_buffer_binding_size as usize;
    let err = g.ctx.tensor("replay", limit / 4 + 1, DType::F32).expect_err("over the binding limit").to_string();
    assert!(err.contains("tensor") && err.contains("storage binding") && err.contains(&limit.to_string()), "{err}");
    // A dispatch needing more workgroups than a dimension allows is refused with the kernel's name.
    let kernel = g.kernel("reduce/fill", &[]).unwrap();
    let t = poisoned(4);
    #[repr(C)]
    #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
    struct P([u32; 4]);
    let err =
        g.dispatch(&kernel, &P([4, 0, 0, 0]), &[&t], [u32::MAX, 1, 1]).err().expect("too many workgroups").to_string();
    assert!(err.contains("reduce/fill") && err.contains("workgroups"), "{err}");
    // Params of the wrong size for the shader's uniform are caught before binding.
    #[repr(C)]
    #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
    struct Wrong([u32; 2]);
    let err = g.dispatch(&kernel, &Wrong([4, 0]), &[&t], [1, 1, 1]).err().expect("wrong params size").to_string();
    assert!(err.contains("8 bytes"), "{err}");
    let err = g.dispatch(&kernel, &P([4, 0, 0, 0]), &[&t, &t], [1, 1, 1]).err().expect("extra buffer").to_string();
    assert!(err.contains("1 buffer bindings, host passes 2"), "{err}");
}

#[test]
fn polyak_and_td_target_match_twins() {
    let mut r = rng("polyak_td");
    let g = gpu();
    for &n in LENS {
        let (src, tgt, rew, q) = (
            random_vec(&mut r, n, 1.0),
            random_vec(&mut r, n, 1.0),
            random_vec(&mut r, n, 2.0),
            random_vec(&mut r, n, 5.0),
        );
        let done: Vec<f32> = (0..n).map(|i| (i % 3 == 0) as u32 as f32).collect();
        let (ts, tt) = (upload(&src), upload(&tgt));
        let (tr, td, tq, ty) = (upload(&rew), upload(&done), upload(&q), poisoned(n));
        let mut p = DispatchList::new();
        p.push(vdfp_gpu::kernels::optim::polyak(g, &ts, &tt, 0.05).unwrap());
        p.push(vdfp_gpu::kernels::loss::td_target(g, &tr, &td, &tq, &ty, 0.99).unwrap());
        g.run(&p).unwrap();
        let mut want_t = tgt.clone();
        vdfp_gpu::kernels::optim::cpu::polyak(&src, &mut want_t, 0.05);
        let mut want_y = vec![0.0; n];
        vdfp_gpu::kernels::loss::cpu::td_target(&rew, &done, &q, &mut want_y, 0.99);
        assert_close("polyak", &download(&tt), &want_t, 1e-6, 1e-6);
        assert_close("td_target", &download(&ty), &want_y, 1e-5, 1e-6);
        // Hand-checked values: tau blends, done rows drop the bootstrap.
        assert!((want_t[0] - (0.95 * tgt[0] + 0.05 * src[0])).abs() < 1e-6);
        assert_eq!(want_y[0], rew[0]);
    }
    assert!(vdfp_gpu::kernels::optim::polyak(g, &upload(&[1.0]), &upload(&[1.0, 2.0]), 0.1).is_err());
    assert!(vdfp_gpu::kernels::optim::polyak(g, &upload(&[1.0]), &upload(&[1.0]), 1.5).is_err());
}

#[test]
fn minimum_and_add_clamp_match_twins() {
    let mut r = rng("min_add_clamp");
    let g = gpu();
    for &n in LENS {
        let (a, b) = (random_vec(&mut r, n, 2.0), random_vec(&mut r, n, 2.0));
        let (ta, tb, tmin, tsum) = (upload(&a), upload(&b), poisoned(n), poisoned(n));
        let mut p = DispatchList::new();
        p.push(elementwise::minimum(g, &ta, &tb, &tmin).unwrap());
        p.push(elementwise::add_clamp(g, &ta, &tb, &tsum, -1.0, 1.0).unwrap());
        g.run(&p).unwrap();
        let (mut want_min, mut want_sum) = (vec![0.0; n], vec![0.0; n]);
        elementwise::cpu::minimum(&a, &b, &mut want_min);
        elementwise::cpu::add_clamp(&a, &b, &mut want_sum, -1.0, 1.0);
        assert_eq!(download(&tmin), want_min, "minimum is exact");
        assert_close("add_clamp", &download(&tsum), &want_sum, 0.0, 0.0);
        assert!(want_sum.iter().all(|v| (-1.0..=1.0).contains(v)));
        assert_eq!(want_min[0], a[0].min(b[0]));
    }
    assert!(elementwise::add_clamp(g, &upload(&[1.0]), &upload(&[1.0]), &poisoned(1), 1.0, -1.0).is_err());
    assert!(elementwise::minimum(g, &upload(&[1.0]), &upload(&[1.0, 2.0]), &poisoned(1)).is_err());
}

#[test]
fn gather_windows_matches_twin() {
    use rand::Rng;
    use vdfp_gpu::kernels::replay::{self, GatherShape};
    let mut r = rng("gather_windows");
    let g = gpu();
    // One window, a window past the workgroup, and the paper's batch of 64 windows of 64 x 24.
    for &(batch, window, features, obs, ring) in
        &[(1usize, 1usize, 1usize, 1usize, 1usize), (3, 7, 5, 3, 40), (64, 64, 24, 18, 5000)]
    {
        let shape = GatherShape { batch, window, features, obs, ring };
        let steps = random_vec(&mut r, ring * features, 1.0);
        let starts: Vec<u32> = (0..batch).map(|_| r.random_range(0..ring as u32)).collect();
        // Some windows cut short by their episode's end (zero padding), some across the ring's end.
        let lengths: Vec<u32> =
            (0..batch).map(|b| if b % 3 == 0 { r.random_range(1..=window as u32) } else { window as u32 }).collect();
        let (tw, tc, ts) = (poisoned(batch * window * features), poisoned(batch * features), poisoned(batch * obs));
        let (tst, tl) = (counters(&starts), counters(&lengths));
        let mut p = DispatchList::new();
        p.push(replay::gather_windows(g, &upload(&steps), &tst, &tl, &tw, &tc, &ts, shape).unwrap());
        g.run(&p).unwrap();
        let (mut w, mut c, mut s) =
            (vec![0.0; batch * window * features], vec![0.0; batch * features], vec![0.0; batch * obs]);
        replay::cpu::gather_windows(&steps, &starts, &lengths, &mut w, &mut c, &mut s, shape);
        assert_close("windows", &download(&tw), &w, 0.0, 0.0);
        assert_close("conditions", &download(&tc), &c, 0.0, 0.0);
        assert_close("states", &download(&ts), &s, 0.0, 0.0);
        // The twin against its definition for the first window.
        let (s0, l0) = (starts[0] as usize, lengths[0] as usize);
        for j in 0..window {
            for f in 0..features {
                let want = if j < l0 { steps[((s0 + j) % ring) * features + f] } else { 0.0 };
                assert_eq!(w[j * features + f], want);
            }
        }
    }
    let shape = GatherShape { batch: 2, window: 3, features: 4, obs: 5, ring: 10 };
    assert!(
        replay::gather_windows(
            g,
            &upload(&[0.0; 40]),
            &counters(&[0, 0]),
            &counters(&[1, 1]),
            &poisoned(24),
            &poisoned(8),
            &poisoned(10),
            shape
        )
        .is_err(),
        "obs > features"
    );
}

/// The counter increments a wgpu executor hoists to a program's start (one
/// `optim/counter_increment_many`) leave every op reading the counter it
/// would have read: random draws and the counters themselves match the twins.
#[test]
fn hoisted_counter_increments_keep_every_read_in_order() {
    use vdfp_gpu::nn::cpu_executor::CpuExecutor;
    use vdfp_gpu::nn::executor::Executor;
    use vdfp_gpu::nn::fusion::hoistable_increments;
    use vdfp_gpu::nn::gpu_executor::GpuExecutor;
    use vdfp_gpu::nn::graph::{Graph, Op, Program};

    let mut g = Graph::new();
    let (a, b, c, d) = (g.tensor("a", 70), g.tensor("b", 70), g.tensor("c", 70), g.tensor("d", 70));
    let slots: Vec<u32> = (0..3).map(|_| g.counter()).collect();
    let key = |slot: u32| RngKey { seed: 7, stream: slot + 1, counter_slot: slots[slot as usize] };
    let mut p = Program::new("increments");
    p.push(Op::Fill { out: a, value: 2.0 });
    p.push(Op::CounterIncrement { slot: slots[0] }); // hoisted
    p.push(Op::RngFill { out: b, key: key(0), dist: Distribution::Uniform });
    p.push(Op::CounterIncrement { slot: slots[1] }); // hoisted
    p.push(Op::CounterIncrement { slot: slots[0] }); // stays: b's draw read the counter before it
    p.push(Op::RngFill { out: c, key: key(0), dist: Distribution::Normal });
    p.push(Op::RngFill { out: d, key: key(2), dist: Distribution::Normal });
    p.push(Op::CounterIncrement { slot: slots[2] }); // stays: d's draw reads it first
    p.push(Op::RngFill { out: a, key: key(1), dist: Distribution::Uniform });
    assert_eq!(hoistable_increments(&p.ops), vec![1, 3]);

    let mut cpu = CpuExecutor::new(&g);
    let mut gpu_exec = GpuExecutor::new(gpu().ctx.clone(), &g).unwrap();
    gpu_exec.set_fusion(true);
    gpu_exec.set_counters(&[5, 0, 9]).unwrap();
    cpu.set_counters(&[5, 0, 9]).unwrap();
    for _ in 0..2 {
        cpu.run(&p).unwrap();
        gpu_exec.run(&p).unwrap();
    }
    assert_eq!(gpu_exec.counts().dispatches, 2 * (p.ops.len() as u64 - 1), "two increments in one dispatch");
    assert_eq!(gpu_exec.counters().unwrap(), cpu.counters().unwrap());
    for (name, t) in [("a", a), ("b", b), ("c", c), ("d", d)] {
        assert_close(&format!("{name} after two runs"), &gpu_exec.download(t).unwrap(), cpu.get(t), 1e-6, 1e-5);
    }
}

/// Independent column copies in a row are one `elementwise/copy_cols_many`
/// dispatch on wgpu, and match the twins; a copy that reads what an earlier
/// one wrote starts a new dispatch.
#[test]
fn fused_column_copies_match_the_twins() {
    use vdfp_gpu::nn::cpu_executor::CpuExecutor;
    use vdfp_gpu::nn::executor::Executor;
    use vdfp_gpu::nn::gpu_executor::GpuExecutor;
    use vdfp_gpu::nn::graph::{Graph, Op, Program};

    let mut r = rng("copy_cols_many");
    let mut g = Graph::new();
    let (a, b, c) = (g.tensor("a", 64 * 24), g.tensor("b", 64 * 6), g.tensor("c", 7));
    let (x, y, z) = (g.tensor("x", 64 * 30), g.tensor("y", 64 * 6), g.tensor("z", 9));
    let mut p = Program::new("copies");
    p.push(Op::CopyCols { src: a, dst: x, shape: CopyCols::block(64, 18, (24, 6), (30, 0)) });
    let mut acc = CopyCols::block(64, 6, (6, 0), (6, 0));
    acc.accumulate = true;
    p.push(Op::CopyCols { src: b, dst: y, shape: acc });
    p.push(Op::CopyCols { src: c, dst: z, shape: CopyCols::block(1, 7, (7, 0), (9, 2)) });
    // Reads x, which the first copy wrote: a dispatch of its own.
    p.push(Op::CopyCols { src: x, dst: a, shape: CopyCols::block(64, 5, (30, 1), (24, 19)) });
    let mut cpu = CpuExecutor::new(&g);
    let mut gpu_exec = GpuExecutor::new(gpu().ctx.clone(), &g).unwrap();
    gpu_exec.set_fusion(true);
    for (_, t) in g.named() {
        let values = random_vec(&mut r, t.len, 1.0);
        cpu.set(*t, &values).unwrap();
        gpu_exec.upload(*t, &values).unwrap();
    }
    cpu.run(&p).unwrap();
    gpu_exec.run(&p).unwrap();
    assert_eq!(gpu_exec.counts().dispatches, 2, "three copies at once, then the dependent one");
    for (name, t) in [("a", a), ("x", x), ("y", y), ("z", z)] {
        assert_eq!(gpu_exec.download(t).unwrap(), cpu.get(t), "{name}");
    }
}

/// Adam steps in a row on disjoint parameter sets, each with its own
/// settings and step counter, are one `optim/adam_many` dispatch on wgpu and
/// match the twins over several steps.
#[test]
fn fused_adam_steps_match_the_twins() {
    use vdfp_gpu::nn::cpu_executor::CpuExecutor;
    use vdfp_gpu::nn::executor::Executor;
    use vdfp_gpu::nn::gpu_executor::GpuExecutor;
    use vdfp_gpu::nn::graph::{Graph, Op, Program};

    let mut r = rng("adam_many");
    let mut g = Graph::new();
    let mut p = Program::new("adam steps");
    let lens = [1usize, 300, 4097];
    let slots: Vec<u32> = lens.iter().map(|_| g.counter()).collect();
    let mut sets = Vec::new();
    for (i, &len) in lens.iter().enumerate() {
        let t = |g: &mut Graph, what: &str| g.tensor(format!("{what}{i}"), len);
        let (grad, param, m, v) = (t(&mut g, "grad"), t(&mut g, "param"), t(&mut g, "m"), t(&mut g, "v"));
        sets.push((grad, param, m, v));
    }
    for &slot in &slots {
        p.push(Op::CounterIncrement { slot });
    }
    for (i, &(grad, param, m, v)) in sets.iter().enumerate() {
        let cfg = AdamConfig { lr: [1e-3, 3e-4, 1e-2][i], beta1: 0.9, beta2: [0.999, 0.99, 0.9][i], eps: 1e-8 };
        p.push(Op::Adam { counter_slot: slots[i], grad, param, m, v, cfg });
    }
    let mut cpu = CpuExecutor::new(&g);
    let mut gpu_exec = GpuExecutor::new(gpu().ctx.clone(), &g).unwrap();
    gpu_exec.set_fusion(true);
    // Different step counts per set, so each reads its own counter.
    cpu.set_counters(&[0, 4, 9]).unwrap();
    gpu_exec.set_counters(&[0, 4, 9]).unwrap();
    for (name, t) in g.named() {
        let values = random_vec(&mut r, t.len, 1.0);
        let values = if name.starts_with('v') { values.iter().map(|x| x * x).collect() } else { values };
        cpu.set(*t, &values).unwrap();
        gpu_exec.upload(*t, &values).unwrap();
    }
    for _ in 0..3 {
        cpu.run(&p).unwrap();
        gpu_exec.run(&p).unwrap();
    }
    assert_eq!(gpu_exec.counts().dispatches, 3 * 2, "the increments in one dispatch, the Adam steps in another");
    for (i, &(_, param, m, v)) in sets.iter().enumerate() {
        for (name, t) in [("param", param), ("m", m), ("v", v)] {
            assert_close(&format!("set {i} {name}"), &gpu_exec.download(t).unwrap(), cpu.get(t), 1e-6, 1e-5);
        }
    }
}

/// On an adapter that allows fewer storage buffers per stage than a fused
/// kernel binds (WebGPU's minimum is 8; `optim/adam_many` binds 17), the
/// ops it would fuse run one by one, with the twins' results.
#[test]
fn fused_kernels_over_the_adapters_binding_limit_fall_back_to_their_ops() {
    use vdfp_gpu::gpu::{DeviceChoice, GpuContext};
    use vdfp_gpu::nn::cpu_executor::CpuExecutor;
    use vdfp_gpu::nn::executor::Executor;
    use vdfp_gpu::nn::gpu_executor::GpuExecutor;
    use vdfp_gpu::nn::graph::{Graph, Op, Program};

    let mut g = Graph::new();
    let slot = g.counter();
    let mut p = Program::new("adam steps");
    p.push(Op::CounterIncrement { slot });
    let cfg = AdamConfig::with_lr(1e-3);
    for i in 0..2 {
        let t = |g: &mut Graph, what: &str| g.tensor(format!("{what}{i}"), 33);
        let (grad, param, m, v) = (t(&mut g, "grad"), t(&mut g, "param"), t(&mut g, "m"), t(&mut g, "v"));
        p.push(Op::Adam { counter_slot: slot, grad, param, m, v, cfg });
    }
    let small =
        GpuContext::with_limits(DeviceChoice::CpuAdapter, |l| l.max_storage_buffers_per_shader_stage = 8).unwrap();
    let err = vdfp_gpu::gpu::Gpu::new(small.clone()).kernel("optim/adam_many", &[]).err().expect("17 > 8").to_string();
    assert!(err.contains("optim/adam_many") && err.contains("storage buffers"), "{err}");
    let mut r = rng("binding limit");
    let mut cpu = CpuExecutor::new(&g);
    let mut gpu_exec = GpuExecutor::new(small, &g).unwrap();
    gpu_exec.set_fusion(true);
    for (name, t) in g.named() {
        let values = random_vec(&mut r, t.len, 1.0);
        let values = if name.starts_with('v') { values.iter().map(|x| x * x).collect() } else { values };
        cpu.set(*t, &values).unwrap();
        gpu_exec.upload(*t, &values).unwrap();
    }
    cpu.run(&p).unwrap();
    gpu_exec.run(&p).unwrap();
    assert_eq!(gpu_exec.counts().dispatches, 3, "the increment and each Adam step on its own");
    for (name, t) in g.named() {
        assert_close(name, &gpu_exec.download(*t).unwrap(), cpu.get(*t), 1e-6, 1e-5);
    }
}

/// A KL and a reparameterised sample of the same mu and log-sigma (a CVAE's
/// encoder output), in either order, are one `loss/kl_reparam` dispatch on
/// wgpu and match the twins, noise included; a sample of other inputs
/// stays a dispatch of its own.
#[test]
fn fused_kl_and_sample_match_the_twins() {
    use vdfp_gpu::nn::cpu_executor::CpuExecutor;
    use vdfp_gpu::nn::executor::Executor;
    use vdfp_gpu::nn::gpu_executor::GpuExecutor;
    use vdfp_gpu::nn::graph::{Graph, Op, Program};

    let mut r = rng("kl_reparam");
    // (rows, cols, noise clip, sample first, sample of other inputs)
    let cases = [
        (64, 50, 2.0, false, false),
        (3, 7, f32::INFINITY, true, false),
        (1, 1, 0.0, false, false),
        (64, 50, 2.0, false, true),
    ];
    for (rows, cols, noise_clip, sample_first, other_inputs) in cases {
        let n = rows * cols;
        let mut g = Graph::new();
        let t = |g: &mut Graph, name: &str| g.tensor(name, n);
        let (mu, log_sigma, other) = (t(&mut g, "mu"), t(&mut g, "log_sigma"), t(&mut g, "other"));
        let (dmu, dlog_sigma, z, eps) = (t(&mut g, "dmu"), t(&mut g, "dlog_sigma"), t(&mut g, "z"), t(&mut g, "eps"));
        let loss = g.tensor("loss", 1);
        let slot = g.counter();
        let clip = LogSigmaClip::PAPER;
        let kl = Op::KlNormal { mu, log_sigma, dmu, dlog_sigma, loss, rows, clip, weight: 1000.0 };
        let sample_mu = if other_inputs { other } else { mu };
        let key = RngKey { seed: 31, stream: 2, counter_slot: slot };
        let sample = Op::ReparamForward { mu: sample_mu, log_sigma, z, eps, noise_clip, clip, key };
        let mut p = Program::new("kl and sample");
        p.push(Op::CounterIncrement { slot });
        if sample_first {
            p.push(sample);
            p.push(kl);
        } else {
            p.push(kl);
            p.push(sample);
        }
        let mut cpu = CpuExecutor::new(&g);
        let mut gpu_exec = GpuExecutor::new(gpu().ctx.clone(), &g).unwrap();
        gpu_exec.set_fusion(true);
        cpu.set_counters(&[11]).unwrap();
        gpu_exec.set_counters(&[11]).unwrap();
        for (name, t) in g.named() {
            // log-sigma past both ends of the clip, so the gradient's mask is tested.
            let scale = if name == "log_sigma" { 6.0 } else { 1.0 };
            let values = random_vec(&mut r, t.len, scale);
            cpu.set(*t, &values).unwrap();
            gpu_exec.upload(*t, &values).unwrap();
        }
        for _ in 0..2 {
            cpu.run(&p).unwrap();
            gpu_exec.run(&p).unwrap();
        }
        let what =
            format!("rows {rows} cols {cols} clip {noise_clip} sample first {sample_first} other {other_inputs}");
        let per_run = if other_inputs { 3 } else { 2 };
        assert_eq!(gpu_exec.counts().dispatches, 2 * per_run, "{what}");
        // exp and Box-Muller's log and cos differ in the last bits between
        // the GPU and libm: 1e-4 relative where exp(2 log-sigma) is large.
        assert_close(&format!("{what}: dmu"), &gpu_exec.download(dmu).unwrap(), cpu.get(dmu), 1e-5, 1e-5);
        assert_close(&format!("{what}: eps"), &gpu_exec.download(eps).unwrap(), cpu.get(eps), 1e-5, 1e-5);
        for (name, t) in [("dlog_sigma", dlog_sigma), ("loss", loss)] {
            assert_close(&format!("{what}: {name}"), &gpu_exec.download(t).unwrap(), cpu.get(t), 1e-5, 1e-4);
        }
        // z = mu + sigma eps: sigma (up to e^6) scales eps's error, and
        // cancels against mu, so z's error is relative to the terms.
        let (gz, cz, e) = (gpu_exec.download(z).unwrap(), cpu.get(z).to_vec(), cpu.get(eps).to_vec());
        for (i, (&g, &c)) in gz.iter().zip(&cz).enumerate() {
            let sigma = cpu.get(log_sigma)[i].clamp(clip.lo, clip.hi).exp();
            let bound = 1e-4 * (1.0 + cpu.get(sample_mu)[i].abs() + sigma * e[i].abs()) + 1e-5 * sigma;
            assert!((g - c).abs() <= bound, "{what}: z[{i}] {g} against {c}");
        }
    }
}
