//! The LSTM kernels (VDFP's LSTM-representation ablation): each cell kernel
//! on the GPU against its CPU twin, a whole layer's forward and backward
//! through time on the fallback adapter against the CPU twins, and the
//! layer's gradients against finite differences.
//!
//! Tolerances: sigmoid and tanh differ in the last bits between the GPU and
//! libm (1e-5 relative per kernel); through 12 steps of recurrence and the
//! matmuls' different summation order, 1e-4.

mod common;
use common::*;
use rand::{Rng, SeedableRng};
use vdfp_gpu::gpu::{DeviceChoice, DispatchList as GpuProgram, GpuContext};
use vdfp_gpu::kernels::lstm::{self, LstmLengths, LstmStep};
use vdfp_gpu::kernels::optim::AdamConfig;
use vdfp_gpu::nn::cpu_executor::CpuExecutor;
use vdfp_gpu::nn::executor::Executor;
use vdfp_gpu::nn::gpu_executor::GpuExecutor;
use vdfp_gpu::nn::graph::{Graph, Op, Program, T, U};
use vdfp_gpu::nn::layers::{ParamSet, ParamSetBuilder};
use vdfp_gpu::nn::lstm::{Lstm, LstmActs, lstm_params};

#[test]
fn cell_kernels_match_twins() {
    let mut r = rng("lstm_cells");
    let g = gpu();
    for &(batch, hidden, steps) in &[(1, 1, 1), (3, 5, 4), (64, 100, 64), (7, 33, 9)] {
        for t in [0, steps - 1] {
            let step = LstmStep { batch, hidden, steps, t };
            let (all, gate, state) = (batch * steps * 4 * hidden, batch * 4 * hidden, batch * hidden);
            let (pre_x, hw, c_prev) =
                (random_vec(&mut r, all, 2.0), random_vec(&mut r, gate, 2.0), random_vec(&mut r, state, 1.0));
            let (dh, dc_next) = (random_vec(&mut r, state, 1.0), random_vec(&mut r, state, 1.0));
            let (tg, tc, th) = (poisoned(gate), poisoned(state), poisoned(state));
            let (tdg, tdc) = (poisoned(gate), poisoned(state));
            let tall = upload(&vec![7.0; all]); // rows of other steps must stay as they were
            let (tpre, thw, tcp, tdh, tdcn) =
                (upload(&pre_x), upload(&hw), upload(&c_prev), upload(&dh), upload(&dc_next));
            let mut p = GpuProgram::new();
            p.push(lstm::cell_forward(g, &tpre, &thw, &tcp, &tg, &tc, &th, step, 1.0).unwrap());
            p.push(lstm::cell_backward(g, &tg, &tcp, &tc, &tdh, &tdcn, &tdg, &tall, &tdc, step).unwrap());
            g.run(&p).unwrap();
            let (mut gates, mut c, mut h) = (vec![0.0; gate], vec![0.0; state], vec![0.0; state]);
            lstm::cpu::cell_forward(&pre_x, &hw, &c_prev, &mut gates, &mut c, &mut h, step, 1.0);
            let (mut dg, mut dall, mut dc) = (vec![0.0; gate], vec![7.0; all], vec![0.0; state]);
            lstm::cpu::cell_backward(&gates, &c_prev, &c, &dh, &dc_next, &mut dg, &mut dall, &mut dc, step);
            assert_close("gates", &download(&tg), &gates, 1e-6, 1e-5);
            assert_close("c", &download(&tc), &c, 1e-6, 1e-5);
            assert_close("h", &download(&th), &h, 1e-6, 1e-5);
            assert_close("dgates", &download(&tdg), &dg, 1e-6, 1e-5);
            assert_close("dgates_all", &download(&tall), &dall, 1e-6, 1e-5);
            assert_close("dc_prev", &download(&tdc), &dc, 1e-6, 1e-5);
        }
    }
    let bad = LstmStep { batch: 2, hidden: 3, steps: 4, t: 4 };
    assert!(
        lstm::cell_forward(
            g,
            &poisoned(96),
            &poisoned(24),
            &poisoned(6),
            &poisoned(24),
            &poisoned(6),
            &poisoned(6),
            bad,
            1.0
        )
        .is_err(),
        "t past the last step"
    );
}

#[test]
fn true_length_kernels_match_twins() {
    let mut r = rng("lstm_lengths");
    let g = gpu();
    for &(batch, hidden, steps, window, pad) in
        &[(1, 1, 1, 1, 0), (5, 3, 4, 4, 1), (9, 7, 16, 64, 0), (64, 100, 64, 64, 64)]
    {
        let stride = batch * hidden + pad;
        let shape = LstmLengths { batch, hidden, steps, window, stride };
        let lengths: Vec<u32> = (0..batch).map(|_| r.random_range(0..=window as u32)).collect();
        let h_all = random_vec(&mut r, (steps - 1) * stride + batch * hidden, 1.0);
        let d_out = random_vec(&mut r, batch * hidden, 1.0);
        let dh0 = random_vec(&mut r, batch * hidden, 1.0);
        let tl = g.ctx.tensor_from_u32("lengths", &lengths).unwrap();
        let (th, tdo) = (upload(&h_all), upload(&d_out));
        let tout = poisoned(batch * hidden);
        let mut want = vec![0.0; batch * hidden];
        lstm::cpu::select_last(&h_all, &lengths, &mut want, shape);
        let mut p = GpuProgram::new();
        p.push(lstm::select_last(g, &th, &tl, &tout, shape).unwrap());
        g.run(&p).unwrap();
        assert_eq!(download(&tout), want, "select_last {shape:?}");
        for &len in &lengths {
            let t = shape.last_step(len);
            assert!(t < steps && (len as usize * steps).div_ceil(window).max(1) == t + 1);
        }
        for t in [0, steps - 1] {
            for accumulate in [false, true] {
                let tdh = upload(&dh0);
                let mut p = GpuProgram::new();
                p.push(lstm::inject_grad(g, &tdo, &tl, &tdh, shape, t, accumulate).unwrap());
                g.run(&p).unwrap();
                let mut want = dh0.clone();
                lstm::cpu::inject_grad(&d_out, &lengths, &mut want, shape, t, accumulate);
                assert_eq!(download(&tdh), want, "inject_grad {shape:?} t {t} accumulate {accumulate}");
            }
        }
    }
}

/// One LSTM layer over `[batch, steps, inputs]`, a loss `sum(h_T * weights)` (as MSE against a target) and the backward pass.
struct LayerProgram {
    graph: Graph,
    set: ParamSet,
    x: T,
    dx: T,
    target: T,
    loss: T,
    out: T,
    lengths: Option<U>,
    steps: usize,
    program: Program,
}

/// With `true_lengths`, the layer stops at each row's length (uploaded by `fill`).
fn layer_with(batch: usize, steps: usize, inputs: usize, hidden: usize, true_lengths: bool) -> LayerProgram {
    let mut g = Graph::new();
    let mut bld = ParamSetBuilder::new("lstm_test");
    let idx = lstm_params(&mut bld, "lstm", inputs, hidden);
    let set = bld.allocate(&mut g, AdamConfig::with_lr(1e-3));
    let l = Lstm::from_set(&set, idx);
    let (x, dx) = (g.tensor("x", batch * steps * inputs), g.tensor("dx", batch * steps * inputs));
    let (out, dout, target, loss) = (
        g.tensor("out", batch * hidden),
        g.tensor("dout", batch * hidden),
        g.tensor("target", batch * hidden),
        g.tensor("loss", 1),
    );
    let lengths = true_lengths.then(|| g.u32_tensor(batch));
    let acts = match lengths {
        Some(u) => LstmActs::with_lengths(&mut g, "lstm", &l, batch, steps, steps, u, out),
        None => LstmActs::new(&mut g, "lstm", &l, batch, steps, out),
    };
    let mut program = Program::new("lstm_layer");
    acts.forward(&mut program, &l, x);
    program.push(Op::MseLoss { pred: out, target, grad: dout, loss, weight: 1.0 });
    acts.backward(&mut program, &l, x, dout, Some(dx));
    LayerProgram { graph: g, set, x, dx, target, loss, out, lengths, steps, program }
}

/// Row b's length in [`layer_with`]'s layers: every length from 1 to `steps` appears.
fn row_length(b: usize, steps: usize) -> usize {
    1 + (b * 5) % steps
}

fn fill(exec: &mut dyn Executor, lp: &LayerProgram, seed: u64) {
    let mut r = rand::rngs::StdRng::seed_from_u64(seed);
    for (t, v) in lp.set.initial_values(seed) {
        let v: Vec<f32> = v.iter().map(|x| x * 3.0).collect(); // larger weights: gates away from 1/2
        exec.upload(t, &v).unwrap();
    }
    for t in [lp.x, lp.target] {
        let v: Vec<f32> = (0..t.len).map(|_| r.random_range(-1.0..1.0)).collect();
        exec.upload(t, &v).unwrap();
    }
    if let Some(u) = lp.lengths {
        let lengths: Vec<u32> = (0..u.len).map(|b| row_length(b, lp.steps) as u32).collect();
        exec.upload_u32(u, &lengths).unwrap();
    }
}

#[test]
fn a_layer_through_time_on_the_fallback_adapter_matches_the_cpu_twins() {
    for &(batch, steps, inputs, hidden, lengths) in &[
        (1, 1, 3, 2, false),
        (5, 12, 7, 9, false),
        (64, 64, 24, 100, false),
        (5, 12, 7, 9, true),
        (64, 64, 24, 100, true),
    ] {
        let lp = layer_with(batch, steps, inputs, hidden, lengths);
        let mut cpu = CpuExecutor::new(&lp.graph);
        let ctx =
            GpuContext::new(DeviceChoice::CpuAdapter).expect("the fallback adapter (lavapipe) is needed for this test");
        let mut gpu_exec = GpuExecutor::new(ctx, &lp.graph).unwrap();
        fill(&mut cpu, &lp, 4);
        fill(&mut gpu_exec, &lp, 4);
        cpu.run(&lp.program).unwrap();
        gpu_exec.run(&lp.program).unwrap();
        let what = format!("batch {batch} steps {steps} true lengths {lengths}");
        assert_close(&format!("{what} loss"), &gpu_exec.download(lp.loss).unwrap(), cpu.get(lp.loss), 1e-6, 1e-4);
        assert_close(&format!("{what} dx"), &gpu_exec.download(lp.dx).unwrap(), cpu.get(lp.dx), 1e-6, 1e-3);
        for (name, &g) in ["dW_x", "dW_h", "dbias"].iter().zip(&lp.set.grads) {
            assert_close(&format!("{what} {name}"), &gpu_exec.download(g).unwrap(), cpu.get(g), 1e-5, 1e-3);
        }
    }
}

#[test]
fn a_layers_gradients_match_finite_differences() {
    for &(batch, steps, lengths) in &[(3, 1, false), (3, 6, false), (4, 6, true)] {
        let lp = layer_with(batch, steps, 4, 5, lengths);
        let mut exec = CpuExecutor::new(&lp.graph);
        fill(&mut exec, &lp, 9);
        let mut r = rand::rngs::StdRng::seed_from_u64(steps as u64);
        let (checked, bad) = gradients::check_set(&mut exec, &lp.program, &[lp.loss], &lp.set, &mut r);
        assert!(checked >= 6 && bad * 10 <= checked, "steps {steps}: {bad} of {checked} parameter coordinates off");
        // The input gradient.
        exec.run(&lp.program).unwrap();
        let (x, dx) = (exec.get(lp.x).to_vec(), exec.get(lp.dx).to_vec());
        let f = |xp: &[f32]| {
            let mut e = exec.clone();
            e.set(lp.x, xp).unwrap();
            e.run(&lp.program).unwrap();
            e.get(lp.loss)[0] as f64
        };
        let n = check_gradient("lstm dx", &x, &dx, 1e-2, 2e-3, f, |_, _, _| false);
        assert_eq!(n, x.len());
    }
}

#[test]
fn with_true_lengths_the_padding_after_a_rows_end_changes_nothing() {
    // Zero padding past an episode's end is what the authors' LSTM never sees:
    // overwrite it with noise, and a row's output and every gradient stay the
    // same bits. Run through the padding (the old behaviour), they do not.
    let (batch, steps, inputs, hidden) = (6, 9, 4, 5);
    let run = |lp: &LayerProgram, noise: bool| -> (Vec<f32>, Vec<Vec<f32>>) {
        let mut exec = CpuExecutor::new(&lp.graph);
        fill(&mut exec, lp, 21);
        if noise {
            let mut x = exec.get(lp.x).to_vec();
            let mut r = rand::rngs::StdRng::seed_from_u64(5);
            for b in 0..batch {
                for t in row_length(b, steps)..steps {
                    for v in &mut x[(b * steps + t) * inputs..(b * steps + t + 1) * inputs] {
                        *v = r.random_range(-3.0..3.0);
                    }
                }
            }
            exec.set(lp.x, &x).unwrap();
        }
        exec.run(&lp.program).unwrap();
        (exec.get(lp.out).to_vec(), lp.set.grads.iter().map(|&g| exec.get(g).to_vec()).collect())
    };
    let lp = layer_with(batch, steps, inputs, hidden, true);
    assert!((0..batch).any(|b| row_length(b, steps) < steps), "some rows end early");
    assert_eq!(run(&lp, false), run(&lp, true), "true lengths: the padding is never read");
    // A row that ends at step k gives the full-sequence layer's output on its first k steps.
    let short = layer_with(batch, steps, inputs, hidden, false);
    assert_ne!(run(&short, false).0, run(&short, true).0, "through the padding, the output depends on it");
}
