//! Stochastic-policy kernels (SAC's squashed Gaussian and temperature, PPO's
//! and A2C's Gaussian log-density and clipped surrogate) and the two
//! elementwise helpers they need, on the GPU against their CPU twins; the
//! twins' backward passes against finite differences.
//!
//! Tolerances: these kernels use exp, log and tanh, whose last bits differ
//! between the GPU and libm, so 1e-5 relative (1e-4 on log-probs, sums of
//! up to six such terms). Batch reductions use the same order on both sides.

mod common;
use common::*;
use rand::Rng;
use vdfp_gpu::gpu::DispatchList;
use vdfp_gpu::kernels::elementwise;
use vdfp_gpu::kernels::loss::LogSigmaClip;
use vdfp_gpu::kernels::policy;
use vdfp_gpu::kernels::rng::RngKey;

/// (rows, cols): one row, rows not divisible by the workgroup, the SAC/PPO batch with HalfCheetah's 6 actions.
const SHAPES: &[(usize, usize)] = &[(1, 1), (1, 6), (255, 3), (257, 1), (256, 6)];
const SAC_CLIP: LogSigmaClip = LogSigmaClip { lo: -5.0, hi: 2.0 };

fn counters(values: &[u32]) -> vdfp_gpu::gpu::GpuTensor {
    gpu().ctx.tensor_from_u32("counters", values).unwrap()
}

/// A `[rows, 2 cols]` head: mu in +-1, log-std in [-6, 3] (past both clip bounds).
fn random_head(r: &mut rand::rngs::StdRng, rows: usize, cols: usize) -> Vec<f32> {
    let mut head = vec![0.0; rows * 2 * cols];
    for row in 0..rows {
        for j in 0..cols {
            head[row * 2 * cols + j] = r.random_range(-1.0..1.0);
            head[row * 2 * cols + cols + j] = r.random_range(-6.0..3.0);
        }
    }
    head
}

#[test]
fn squashed_gaussian_matches_twin() {
    let mut r = rng("squashed_gaussian");
    let g = gpu();
    let c = counters(&[0, 5]);
    let key = RngKey { seed: 77, stream: 3, counter_slot: 1 };
    for &(rows, cols) in SHAPES {
        for sample in [true, false] {
            let head = random_head(&mut r, rows, cols);
            let (da, dl) = (random_vec(&mut r, rows * cols, 1.0), random_vec(&mut r, rows, 1.0));
            let n = rows * cols;
            let (ta, te, tl, tdh) = (poisoned(n), poisoned(n), poisoned(rows), poisoned(2 * n));
            let (th, tda, tdl) = (upload(&head), upload(&da), upload(&dl));
            let mut p = DispatchList::new();
            p.push(policy::squashed_gaussian_forward(g, &c, &th, &ta, &te, &tl, rows, SAC_CLIP, sample, key).unwrap());
            p.push(policy::squashed_gaussian_backward(g, &th, &te, &ta, &tda, &tdl, &tdh, rows, SAC_CLIP).unwrap());
            g.run(&p).unwrap();
            let (mut a, mut e, mut l, mut dh) = (vec![0.0; n], vec![0.0; n], vec![0.0; rows], vec![0.0; 2 * n]);
            policy::cpu::squashed_gaussian_forward(&head, &mut a, &mut e, &mut l, rows, SAC_CLIP, sample, key, 5);
            policy::cpu::squashed_gaussian_backward(&head, &e, &a, &da, &dl, &mut dh, rows, SAC_CLIP);
            assert_close("eps", &download(&te), &e, 1e-5, 1e-5);
            assert_close("action", &download(&ta), &a, 1e-5, 1e-5);
            assert_close("logp", &download(&tl), &l, 1e-4, 1e-5);
            assert_close("dhead", &download(&tdh), &dh, 1e-5, 1e-5);
            if !sample {
                assert!(e.iter().all(|&x| x == 0.0), "the mean action draws no noise");
                for row in 0..rows {
                    for j in 0..cols {
                        assert_eq!(a[row * cols + j], libm::tanhf(head[row * 2 * cols + j]));
                    }
                }
            }
        }
    }
}

#[test]
fn squashed_gaussian_twin_matches_finite_differences() {
    let mut r = rng("squashed_fd");
    let (rows, cols) = (5, 3);
    let key = RngKey { seed: 1, stream: 2, counter_slot: 0 };
    // mu small and log-std mostly inside the clip: tanh unsaturated, so f32 differences are accurate.
    let mut head = vec![0.0; rows * 2 * cols];
    for row in 0..rows {
        for j in 0..cols {
            head[row * 2 * cols + j] = r.random_range(-0.5..0.5);
            head[row * 2 * cols + cols + j] =
                if j == 2 { r.random_range(-7.0..-6.0) } else { r.random_range(-1.0..0.3) };
        }
    }
    let (wa, wl) = (random_vec(&mut r, rows * cols, 1.0), random_vec(&mut r, rows, 1.0));
    let n = rows * cols;
    let forward = |h: &[f32]| {
        let (mut a, mut e, mut l) = (vec![0.0; n], vec![0.0; n], vec![0.0; rows]);
        policy::cpu::squashed_gaussian_forward(h, &mut a, &mut e, &mut l, rows, SAC_CLIP, true, key, 9);
        (a, e, l)
    };
    let (a, e, _) = forward(&head);
    let mut dh = vec![0.0; 2 * n];
    policy::cpu::squashed_gaussian_backward(&head, &e, &a, &wa, &wl, &mut dh, rows, SAC_CLIP);
    let checked = check_gradient(
        "squashed head",
        &head,
        &dh,
        2e-3,
        5e-3,
        |h| {
            let (a, _, l) = forward(h);
            dot(&a, &wa) + dot(&l, &wl)
        },
        |_, _, _| false,
    );
    assert_eq!(checked, 2 * n);
    // The clipped log-stds (j = 2, below lo) get no gradient.
    for row in 0..rows {
        assert_eq!(dh[row * 2 * cols + cols + 2], 0.0);
    }
}

#[test]
fn gaussian_log_prob_matches_twin_and_finite_differences() {
    let mut r = rng("gaussian_log_prob");
    let g = gpu();
    for &(rows, cols) in SHAPES {
        let n = rows * cols;
        let (mu, ls, act, dl) = (
            random_vec(&mut r, n, 1.0),
            random_vec(&mut r, cols, 1.0),
            random_vec(&mut r, n, 2.0),
            random_vec(&mut r, rows, 1.0),
        );
        let (tl, tdm, tds) = (poisoned(rows), poisoned(n), poisoned(n));
        let (tmu, tls, tact, tdl) = (upload(&mu), upload(&ls), upload(&act), upload(&dl));
        let mut p = DispatchList::new();
        p.push(policy::gaussian_log_prob(g, &tmu, &tls, &tact, &tl, rows).unwrap());
        p.push(policy::gaussian_log_prob_backward(g, &tmu, &tls, &tact, &tdl, &tdm, &tds, rows).unwrap());
        g.run(&p).unwrap();
        let (mut l, mut dm, mut ds) = (vec![0.0; rows], vec![0.0; n], vec![0.0; n]);
        policy::cpu::gaussian_log_prob(&mu, &ls, &act, &mut l, rows);
        policy::cpu::gaussian_log_prob_backward(&mu, &ls, &act, &dl, &mut dm, &mut ds, rows);
        assert_close("logp", &download(&tl), &l, 1e-4, 1e-5);
        assert_close("dmu", &download(&tdm), &dm, 1e-5, 1e-5);
        assert_close("dlog_std rows", &download(&tds), &ds, 1e-5, 1e-5);
    }
    // Finite differences on the twin; the log-std gradient is the per-row terms summed.
    let (rows, cols) = (7, 3);
    let n = rows * cols;
    let (mu, ls, act, wl) = (
        random_vec(&mut r, n, 1.0),
        random_vec(&mut r, cols, 0.5),
        random_vec(&mut r, n, 2.0),
        random_vec(&mut r, rows, 1.0),
    );
    let logp = |mu: &[f32], ls: &[f32]| {
        let mut l = vec![0.0; rows];
        policy::cpu::gaussian_log_prob(mu, ls, &act, &mut l, rows);
        dot(&l, &wl)
    };
    let (mut dm, mut ds) = (vec![0.0; n], vec![0.0; n]);
    policy::cpu::gaussian_log_prob_backward(&mu, &ls, &act, &wl, &mut dm, &mut ds, rows);
    let dls: Vec<f32> = (0..cols).map(|j| (0..rows).map(|row| ds[row * cols + j]).sum()).collect();
    check_gradient("gaussian dmu", &mu, &dm, 1e-2, 2e-3, |m| logp(m, &ls), |_, _, _| false);
    check_gradient("gaussian dlog_std", &ls, &dls, 1e-2, 2e-3, |s| logp(&mu, s), |_, _, _| false);
}

#[test]
fn clipped_surrogate_matches_twin_finite_differences_and_its_definition() {
    let mut r = rng("clipped_surrogate");
    let g = gpu();
    for &n in &[1usize, 255, 256, 257, 2048] {
        for clip in [0.2f32, f32::INFINITY] {
            let (lp, old, adv) = (random_vec(&mut r, n, 0.5), random_vec(&mut r, n, 0.5), random_vec(&mut r, n, 2.0));
            let (td, tl, tc) = (poisoned(n), poisoned(1), poisoned(1));
            let mut p = DispatchList::new();
            p.push(
                policy::clipped_surrogate(g, &upload(&lp), &upload(&old), &upload(&adv), &td, &tl, &tc, clip).unwrap(),
            );
            g.run(&p).unwrap();
            let mut d = vec![0.0; n];
            let (loss, clipped) = policy::cpu::clipped_surrogate(&lp, &old, &adv, &mut d, clip);
            assert_close("dlogp", &download(&td), &d, 1e-6, 1e-5);
            assert_close("loss", &download(&tl), &[loss], 1e-5, 1e-5);
            assert_close("clipped", &download(&tc), &[clipped], 0.0, 0.0);
            if clip.is_infinite() {
                assert_eq!(clipped, 0.0, "no clip never clips");
            }
        }
    }
    // Its definition at hand-picked points: ratio 1.5 with A > 0 is clipped at 1.2 (no gradient);
    // ratio 0.5 with A > 0 is not (gradient -r A / n); ratio 1 is A2C's -A / n.
    let lp = [1.5f32.ln(), 0.5f32.ln(), 0.0];
    let mut d = [0.0; 3];
    let (loss, clipped) = policy::cpu::clipped_surrogate(&lp, &[0.0; 3], &[2.0, 2.0, -1.0], &mut d, 0.2);
    assert!((loss - -(1.2 * 2.0 + 0.5 * 2.0 - 1.0) / 3.0).abs() < 1e-6, "{loss}");
    assert!((clipped - 1.0 / 3.0).abs() < 1e-7);
    assert_eq!(d[0], 0.0);
    assert!((d[1] - -(0.5 * 2.0) / 3.0).abs() < 1e-6 && (d[2] - 1.0 / 3.0).abs() < 1e-6, "{d:?}");
    // Finite differences away from the clip kinks.
    let n = 40;
    let (lp, old, adv) = (random_vec(&mut r, n, 0.4), random_vec(&mut r, n, 0.4), random_vec(&mut r, n, 2.0));
    let mut d = vec![0.0; n];
    policy::cpu::clipped_surrogate(&lp, &old, &adv, &mut d, 0.2);
    let f = |x: &[f32]| policy::cpu::clipped_surrogate(x, &old, &adv, &mut vec![0.0; n], 0.2).0 as f64;
    let side = |x: &[f32], i: usize| {
        let ratio = (x[i] - old[i]).exp();
        (ratio < 0.8, ratio > 1.2)
    };
    let checked = check_gradient("surrogate dlogp", &lp, &d, 1e-3, 2e-3, f, |i, p, m| side(p, i) != side(m, i));
    assert!(checked >= n / 2, "only {checked} coordinates away from the kinks");
}

#[test]
fn entropy_temperature_matches_twin_and_finite_differences() {
    let mut r = rng("entropy_temperature");
    let g = gpu();
    for &n in &[1usize, 255, 256, 1000] {
        let logp = random_vec(&mut r, n, 5.0);
        let log_alpha: f32 = r.random_range(-3.0..1.0);
        let (tg, tl) = (poisoned(1), poisoned(1));
        let mut p = DispatchList::new();
        p.push(policy::entropy_temperature(g, &upload(&[log_alpha]), &upload(&logp), &tg, &tl, -6.0).unwrap());
        g.run(&p).unwrap();
        let (loss, grad) = policy::cpu::entropy_temperature(log_alpha, &logp, -6.0);
        assert_close("loss", &download(&tl), &[loss], 1e-5, 1e-5);
        assert_close("grad", &download(&tg), &[grad], 1e-5, 1e-5);
        let h = 1e-2f32;
        let fd = (policy::cpu::entropy_temperature(log_alpha + h, &logp, -6.0).0
            - policy::cpu::entropy_temperature(log_alpha - h, &logp, -6.0).0)
            / (2.0 * h);
        assert!((fd - grad).abs() <= 1e-3 * (1.0 + grad.abs()), "{fd} vs {grad}");
    }
    // Entropy above target (logp below -target): alpha falls.
    assert!(policy::cpu::entropy_temperature(0.0, &[-10.0; 4], 6.0).1 > 0.0);
}

#[test]
fn minimum_backward_and_add_exp_scaled_match_twins() {
    let mut r = rng("minimum_backward");
    let g = gpu();
    for &n in &[1usize, 255, 257, 64 * 400] {
        let (a, mut b, dout) = (random_vec(&mut r, n, 1.0), random_vec(&mut r, n, 1.0), random_vec(&mut r, n, 1.0));
        b[0] = a[0]; // a tie
        let (tda, tdb, tout) = (poisoned(n), poisoned(n), poisoned(n));
        let (ta, tb, tdo) = (upload(&a), upload(&b), upload(&dout));
        let log_s: f32 = r.random_range(-3.0..1.0);
        let mut p = DispatchList::new();
        p.push(elementwise::minimum_backward(g, &ta, &tb, &tdo, &tda, &tdb).unwrap());
        p.push(elementwise::add_exp_scaled(g, &ta, &tb, &upload(&[log_s]), &tout, -0.5).unwrap());
        g.run(&p).unwrap();
        let (mut da, mut db, mut out) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        elementwise::cpu::minimum_backward(&a, &b, &dout, &mut da, &mut db);
        elementwise::cpu::add_exp_scaled(&a, &b, log_s, &mut out, -0.5);
        assert_close("min da", &download(&tda), &da, 0.0, 0.0);
        assert_close("min db", &download(&tdb), &db, 0.0, 0.0);
        assert_close("add_exp_scaled", &download(&tout), &out, 1e-6, 1e-5);
        assert_eq!((da[0], db[0]), (dout[0], 0.0), "ties go to a");
        // The gradient of sum dout * min(a, b) by finite differences (away from ties).
        if n <= 257 {
            let f = |x: &[f32], y: &[f32]| {
                let mut m = vec![0.0; n];
                elementwise::cpu::minimum(x, y, &mut m);
                dot(&m, &dout)
            };
            let near_tie = |i: usize, p: &[f32], m: &[f32]| (p[i] <= b[i]) != (m[i] <= b[i]);
            check_gradient("min da", &a, &da, 1e-3, 1e-3, |x| f(x, &b), near_tie);
        }
    }
}

#[test]
fn policy_kernels_reject_bad_shapes() {
    let g = gpu();
    let c = counters(&[0]);
    let key = RngKey { seed: 0, stream: 0, counter_slot: 0 };
    let t = |n: usize| poisoned(n);
    assert!(
        policy::squashed_gaussian_forward(g, &c, &t(5), &t(2), &t(2), &t(1), 1, SAC_CLIP, true, key).is_err(),
        "head must be 2 x action"
    );
    assert!(
        policy::squashed_gaussian_forward(
            g,
            &c,
            &t(4),
            &t(2),
            &t(2),
            &t(1),
            1,
            SAC_CLIP,
            true,
            RngKey { counter_slot: 3, ..key }
        )
        .is_err(),
        "counter slot"
    );
    assert!(policy::squashed_gaussian_backward(g, &t(4), &t(2), &t(2), &t(2), &t(1), &t(3), 1, SAC_CLIP).is_err());
    assert!(policy::gaussian_log_prob(g, &t(6), &t(4), &t(6), &t(2), 2).is_err(), "log_std must have a column count");
    assert!(policy::gaussian_log_prob_backward(g, &t(6), &t(3), &t(6), &t(2), &t(6), &t(5), 2).is_err());
    assert!(
        policy::clipped_surrogate(g, &t(3), &t(3), &t(3), &t(3), &t(1), &t(1), 0.0).is_err(),
        "clip must be positive"
    );
    assert!(policy::clipped_surrogate(g, &t(3), &t(2), &t(3), &t(3), &t(1), &t(1), 0.2).is_err());
    assert!(policy::entropy_temperature(g, &t(2), &t(3), &t(1), &t(1), 0.0).is_err());
    assert!(elementwise::add_exp_scaled(g, &t(3), &t(3), &t(2), &t(3), 1.0).is_err());
    assert!(elementwise::minimum_backward(g, &t(3), &t(3), &t(3), &t(2), &t(3)).is_err());
}
