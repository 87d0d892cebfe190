//! linear/matmul and linear/activation_backward on the GPU against their CPU
//! twins (which use the gemm crate), and the dense backward against finite
//! differences.
//!
//! Tolerance: both sides sum k products in f32 in different orders, so the
//! difference is bounded by about k * 2^-24 * sum|a_ik b_kj|; with inputs in
//! [-1, 1] we allow atol = 2e-6 * k (an order above the typical sqrt(k) error,
//! well below any indexing mistake, which is O(1)) plus rtol 1e-5 for the
//! tanh/sigmoid epilogues whose GPU and libm versions differ by a few ulp.

mod common;
use common::*;
use vdfp_gpu::kernels::dense::{self, Activation, DenseGrads, DenseShape, MatmulShape};

const SHAPES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (1, 7, 3),
    (5, 1, 9),
    (33, 65, 17),  // not divisible by the 32 x 32 workgroup tile
    (33, 12, 8),   // the vec4 kernel (k, n multiples of 4) with rows past a 4-row tile
    (64, 400, 18), // VAE condition (17 obs + 1 time) -> 400
    (64, 200, 400),
    (64, 100, 200),
    (64, 50, 200),   // mu / log-sigma heads
    (64, 1, 100),    // return model U
    (4096, 100, 75), // representation output layer over B*64 rows (aggregation view)
    (261, 268, 12),  // the 8 x 8 wide kernel: rows past an 8-row tile, a last half-empty 8-column tile
];

fn run_matmul(shape: MatmulShape, act: Activation, with_bias: bool, accumulate: bool, seed_name: &str) {
    let mut r = rng(seed_name);
    let a = random_vec(&mut r, shape.m * shape.k, 1.0);
    let b = random_vec(&mut r, shape.k * shape.n, 1.0);
    let bias = random_vec(&mut r, shape.n, 1.0);
    let c0 = random_vec(&mut r, shape.m * shape.n, 1.0);
    let g = gpu();
    let (ta, tb, tbias) = (upload(&a), upload(&b), upload(&bias));
    let tc = if accumulate { upload(&c0) } else { poisoned(shape.m * shape.n) };
    let d = dense::matmul(g, &ta, &tb, with_bias.then_some(&tbias), &tc, shape, act, accumulate).unwrap();
    g.run_one(d).unwrap();
    let mut want = if accumulate { c0 } else { vec![0.0; shape.m * shape.n] };
    dense::cpu::matmul(&a, &b, with_bias.then_some(&bias[..]), &mut want, shape, act, accumulate).unwrap();
    let got = download(&tc);
    assert_close(
        &format!("matmul {shape:?} {act:?} bias={with_bias} acc={accumulate}"),
        &got,
        &want,
        2e-6 * shape.k as f32 + 1e-6,
        1e-5,
    );
}

#[test]
fn matmul_matches_twin_on_odd_and_paper_shapes_every_transpose() {
    for &(m, n, k) in SHAPES {
        for (trans_a, trans_b) in [(false, false), (true, false), (false, true), (true, true)] {
            run_matmul(MatmulShape { m, n, k, trans_a, trans_b }, Activation::Identity, false, false, "matmul");
        }
    }
}

#[test]
fn matmul_fused_bias_and_every_activation() {
    for &(m, n, k) in SHAPES[..9].iter().chain(&[(261, 268, 12)]) {
        for act in Activation::ALL {
            run_matmul(MatmulShape::new(m, n, k), act, true, false, "matmul_act");
        }
    }
}

#[test]
fn matmul_accumulates_into_output() {
    for &(m, n, k) in &[(1, 1, 1), (33, 65, 17), (64, 24, 100), (33, 12, 8), (64, 200, 400), (261, 268, 12)] {
        for (trans_a, trans_b) in [(false, false), (true, false), (false, true)] {
            run_matmul(MatmulShape { m, n, k, trans_a, trans_b }, Activation::Identity, false, true, "matmul_acc");
        }
    }
}

#[test]
fn wide_kernel_serves_large_forward_products_only() {
    assert_eq!(dense::matmul_kernel_for(MatmulShape::new(261, 268, 12)), "linear/matmul_wide");
    assert_eq!(dense::matmul_kernel_for(MatmulShape::new(1024, 1024, 1024)), "linear/matmul_wide");
    assert_eq!(dense::matmul_kernel_for(MatmulShape::new(64, 200, 100)), "linear/matmul_vec4");
    assert_eq!(
        dense::matmul_kernel_for(MatmulShape { m: 512, n: 512, k: 64, trans_a: true, trans_b: false }),
        "linear/matmul_vec4"
    );
    assert_eq!(dense::matmul_kernel_for(MatmulShape::new(512, 510, 64)), "linear/matmul");
}

#[test]
fn matmul_large_shape() {
    run_matmul(MatmulShape::new(256, 384, 512), Activation::Relu, true, false, "matmul_large");
}

#[test]
fn activation_backward_matches_twin() {
    let mut r = rng("activation_backward");
    for len in [1, 255, 257, 64 * 400] {
        for act in Activation::ALL {
            let pre = random_vec(&mut r, len, 3.0);
            let y: Vec<f32> = pre.iter().map(|&p| act.apply(p)).collect();
            let dy = random_vec(&mut r, len, 1.0);
            let out = poisoned(len);
            gpu().run_one(dense::activation_backward(gpu(), &upload(&y), &upload(&dy), &out, act).unwrap()).unwrap();
            let mut want = vec![0.0; len];
            dense::cpu::activation_backward(&y, &dy, &mut want, act);
            assert_close(&format!("activation_backward {act:?} {len}"), &download(&out), &want, 0.0, 0.0);
        }
    }
}

#[test]
fn dense_backward_gpu_matches_twin() {
    let mut r = rng("dense_backward");
    for &(batch, inputs, outputs) in &[(1, 1, 1), (3, 5, 7), (64, 200, 100), (64, 24, 400)] {
        for act in Activation::ALL {
            let shape = DenseShape { batch, inputs, outputs };
            let x = random_vec(&mut r, batch * inputs, 1.0);
            let w = random_vec(&mut r, inputs * outputs, 0.5);
            let b = random_vec(&mut r, outputs, 0.5);
            let dy = random_vec(&mut r, batch * outputs, 1.0);
            let mut y = vec![0.0; batch * outputs];
            dense::cpu::dense_forward(&x, &w, &b, &mut y, shape, act).unwrap();
            let (mut dw, mut db, mut dx) = (vec![0.0; w.len()], vec![0.0; b.len()], vec![0.0; x.len()]);
            dense::cpu::dense_backward(&x, &w, &y, &dy, &mut dw, &mut db, Some((&mut dx, false)), shape, act).unwrap();

            let g = gpu();
            let (tx, tw, ty, tdy) = (upload(&x), upload(&w), upload(&y), upload(&dy));
            let (tdz, tdw, tdb, tdx) = (poisoned(dy.len()), poisoned(w.len()), poisoned(b.len()), poisoned(x.len()));
            let grads = DenseGrads { dz: &tdz, dw: &tdw, db: &tdb, dx: Some((&tdx, false)) };
            let mut p = vdfp_gpu::gpu::DispatchList::new();
            p.extend(dense::dense_backward(g, &tx, &tw, &ty, &tdy, grads, shape, act).unwrap());
            g.run(&p).unwrap();
            let tol = |k: usize| 2e-6 * k as f32 + 1e-6;
            assert_close(&format!("dW {shape:?} {act:?}"), &download(&tdw), &dw, tol(batch), 1e-5);
            assert_close(&format!("db {shape:?} {act:?}"), &download(&tdb), &db, tol(batch), 1e-5);
            assert_close(&format!("dX {shape:?} {act:?}"), &download(&tdx), &dx, tol(outputs), 1e-5);
        }
    }
}

#[test]
fn dense_backward_twin_matches_finite_differences() {
    let mut r = rng("dense_fd");
    let shape = DenseShape { batch: 3, inputs: 4, outputs: 5 };
    for act in Activation::ALL {
        let pre = |x: &[f32], w: &[f32], b: &[f32]| {
            let mut z = vec![0.0; 15];
            dense::cpu::dense_forward(x, w, b, &mut z, shape, Activation::Identity).unwrap();
            z
        };
        // Fresh inputs whose pre-activations all keep off zero by a margin
        // no step below moves them across: one that lies near a ReLU's
        // kink would skip every coordinate it depends on.
        let (x, w, b) = loop {
            let (x, w, b) = (random_vec(&mut r, 12, 1.0), random_vec(&mut r, 20, 1.0), random_vec(&mut r, 5, 1.0));
            if pre(&x, &w, &b).iter().all(|z| z.abs() > 0.05) {
                break (x, w, b);
            }
        };
        let dy = random_vec(&mut r, 15, 1.0);
        let forward = |x: &[f32], w: &[f32], b: &[f32]| {
            let mut y = vec![0.0; 15];
            dense::cpu::dense_forward(x, w, b, &mut y, shape, act).unwrap();
            dot(&y, &dy)
        };
        // A step that moves a ReLU pre-activation across zero is a kink, not a gradient.
        let z0 = pre(&x, &w, &b);
        let crosses = |z: Vec<f32>| act == Activation::Relu && z.iter().zip(&z0).any(|(a, b)| (a > &0.0) != (b > &0.0));
        let mut y = vec![0.0; 15];
        dense::cpu::dense_forward(&x, &w, &b, &mut y, shape, act).unwrap();
        let (mut dw, mut db, mut dx) = (vec![0.0; 20], vec![0.0; 5], vec![0.0; 12]);
        dense::cpu::dense_backward(&x, &w, &y, &dy, &mut dw, &mut db, Some((&mut dx, false)), shape, act).unwrap();
        // ReLU is piecewise linear: a small step is exact away from kinks and crosses few of them.
        let h = if act == Activation::Relu { 1e-3 } else { 1e-2 };
        let n = check_gradient(
            "dense dX",
            &x,
            &dx,
            h,
            2e-3,
            |xp| forward(xp, &w, &b),
            |_, p, m| crosses(pre(p, &w, &b)) || crosses(pre(m, &w, &b)),
        );
        let n2 = check_gradient(
            "dense dW",
            &w,
            &dw,
            h,
            2e-3,
            |wp| forward(&x, wp, &b),
            |_, p, m| crosses(pre(&x, p, &b)) || crosses(pre(&x, m, &b)),
        );
        let n3 = check_gradient(
            "dense db",
            &b,
            &db,
            h,
            2e-3,
            |bp| forward(&x, &w, bp),
            |_, p, m| crosses(pre(&x, &w, p)) || crosses(pre(&x, &w, m)),
        );
        assert!(n + n2 + n3 >= 30, "{act:?}: too few coordinates checked ({})", n + n2 + n3);
    }
}

#[test]
fn shape_errors_name_the_kernel_and_shapes() {
    let g = gpu();
    let a = upload(&[1.0; 6]);
    let b = upload(&[1.0; 6]);
    let c = poisoned(4);
    let err = dense::matmul(g, &a, &b, None, &c, MatmulShape::new(2, 2, 4), Activation::Identity, false)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("linear/matmul") && err.contains("m: 2"), "{err}");
    let err = dense::matmul(g, &a, &b, None, &c, MatmulShape::new(0, 2, 3), Activation::Identity, false)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("zero-sized"), "{err}");
    let mut out = vec![0.0; 4];
    assert!(
        dense::cpu::matmul(
            &[1.0; 6],
            &[1.0; 6],
            None,
            &mut out,
            MatmulShape::new(2, 2, 4),
            Activation::Identity,
            false
        )
        .is_err()
    );
    assert!(g.ctx.tensor("empty", 0, vdfp_gpu::gpu::DType::F32).is_err());
}

/// A dense layer's backward run (the ops the tape emits for it) recorded by
/// the GPU executor as one `linear/linear_backward` dispatch, against the CPU
/// twins running its ops one by one: every subset of the parts the fusion
/// takes, every activation, accumulation on and off, odd and paper shapes.
#[test]
fn the_fused_layer_backward_matches_its_ops_on_the_twins() {
    use vdfp_gpu::nn::cpu_executor::CpuExecutor;
    use vdfp_gpu::nn::executor::Executor;
    use vdfp_gpu::nn::gpu_executor::GpuExecutor;
    use vdfp_gpu::nn::graph::{Graph, Op, Program};

    let mut r = rng("linear_backward");
    // Widths that are both multiples of 4 take the vec4 kernel (with rows past a 4-row tile too).
    let shapes = [
        (1, 1, 1),
        (5, 3, 7),
        (33, 37, 65),
        (64, 200, 400),
        (64, 24, 200),
        (64, 100, 6),
        (7, 70, 1),
        (3, 8, 12),
        (33, 36, 68),
    ];
    // (activation op, weight grad, bias grad, input grad)
    let parts = [
        (true, true, true, true),
        (true, false, false, true),
        (true, true, true, false),
        (false, true, true, true),
        (false, true, true, false),
        (false, false, true, true),
        (true, true, false, true),
    ];
    let mut fused_runs = 0;
    for &(rows, inputs, outputs) in &shapes {
        for (case, &(with_act, with_dw, with_db, with_dx)) in parts.iter().enumerate() {
            let act = [Activation::Relu, Activation::Tanh, Activation::Sigmoid][case % 3];
            let (acc_dw, acc_db, acc_dx) = (case % 2 == 0, case % 3 == 1, case % 4 == 3);
            let mut g = Graph::new();
            let x = g.tensor("x", rows * inputs);
            let w = g.tensor("w", inputs * outputs);
            let y = g.tensor("y", rows * outputs);
            let dy = g.tensor("dy", rows * outputs);
            let dz = g.tensor("dz", rows * outputs);
            let dw = g.tensor("dw", inputs * outputs);
            let db = g.tensor("db", outputs);
            let dx = g.tensor("dx", rows * inputs);
            let grad = if with_act { dz } else { dy };
            let mut p = Program::new("layer backward");
            if with_act {
                p.push(Op::ActivationBackward { y, dy, dz, act });
            }
            if with_dw {
                let shape = MatmulShape { m: inputs, n: outputs, k: rows, trans_a: true, trans_b: false };
                p.push(Op::Matmul {
                    a: x,
                    b: grad,
                    bias: None,
                    c: dw,
                    shape,
                    act: Activation::Identity,
                    accumulate: acc_dw,
                });
            }
            if with_db {
                p.push(Op::SumRows { x: grad, out: db, rows, cols: outputs, scale: 0.5, accumulate: acc_db });
            }
            if with_dx {
                let shape = MatmulShape { m: rows, n: inputs, k: outputs, trans_a: false, trans_b: true };
                p.push(Op::Matmul {
                    a: grad,
                    b: w,
                    bias: None,
                    c: dx,
                    shape,
                    act: Activation::Identity,
                    accumulate: acc_dx,
                });
            }
            let mut cpu = CpuExecutor::new(&g);
            let mut gpu_exec = GpuExecutor::new(gpu().ctx.clone(), &g).unwrap();
            gpu_exec.set_fusion(true);
            for (name, t) in g.named() {
                let accumulated = matches!(
                    (name.as_str(), acc_dw, acc_db, acc_dx),
                    ("dw", true, ..) | ("db", _, true, _) | ("dx", .., true)
                );
                let values = if ["dz", "dw", "db", "dx"].contains(&name.as_str()) && !accumulated {
                    vec![f32::NAN; t.len]
                } else {
                    // A ReLU output is never negative; half its values are zero.
                    let v = random_vec(&mut r, t.len, 1.0);
                    if name == "y" && act == Activation::Relu { v.iter().map(|a| a.max(0.0)).collect() } else { v }
                };
                cpu.set(*t, &values).unwrap();
                gpu_exec.upload(*t, &values).unwrap();
            }
            cpu.run(&p).unwrap();
            gpu_exec.run(&p).unwrap();
            let what = format!("rows {rows} inputs {inputs} outputs {outputs} parts {:?} {act:?}", parts[case]);
            assert_eq!(gpu_exec.counts().dispatches, 1, "{what}: one dispatch for {} ops", p.ops.len());
            fused_runs += 1;
            let k = rows.max(outputs) as f32;
            for (name, t, on) in [("dz", dz, with_act), ("dw", dw, with_dw), ("db", db, with_db), ("dx", dx, with_dx)] {
                if on {
                    assert_close(
                        &format!("{what}: {name}"),
                        &gpu_exec.download(t).unwrap(),
                        cpu.get(t),
                        2e-6 * k + 1e-6,
                        1e-5,
                    );
                }
            }
        }
    }
    assert_eq!(fused_runs, shapes.len() * parts.len());
}

/// A chain of dense forward layers over a few rows (a policy's forward pass,
/// with the copy of its output that follows) recorded as one
/// `linear/mlp_forward` dispatch, against the twins running each op.
#[test]
fn the_fused_forward_chain_matches_its_ops_on_the_twins() {
    use vdfp_gpu::kernels::elementwise::CopyCols;
    use vdfp_gpu::nn::cpu_executor::CpuExecutor;
    use vdfp_gpu::nn::executor::Executor;
    use vdfp_gpu::nn::gpu_executor::GpuExecutor;
    use vdfp_gpu::nn::graph::{Graph, Op, Program};

    let mut r = rng("mlp_forward");
    // (rows, input width, layers as (n, B transposed, sibling of the one
    // before), a trailing copy). A sibling reads the layer before's input.
    type Case<'a> = (usize, usize, &'a [(usize, bool, bool)], bool);
    let cases: [Case; 11] = [
        (1, 18, &[(200, false, false), (100, false, false), (6, false, false)], true),
        (1, 1, &[(1, false, false)], true),
        (3, 5, &[(7, false, false), (3, false, false)], false),
        (16, 17, &[(400, false, false), (300, false, false), (1024, false, false), (2, false, false)], false),
        (2, 1024, &[(65, false, false), (9, false, false)], true),
        (1, 24, &[(3, false, false)], true),
        (5, 33, &[(64, false, false), (1, false, false)], true),
        // A batch, as VDFP's decoder and actor run.
        (64, 24, &[(400, false, false), (300, false, false), (6, false, false)], true),
        // An input-gradient chain (the first from a width-1 gradient), and
        // a transposed layer between plain ones.
        (64, 1, &[(100, true, false), (400, true, false)], false),
        (7, 9, &[(31, false, false), (13, true, false), (5, false, false)], true),
        // Sibling heads (a Gaussian's mean and log-sigma), one of them last.
        (64, 400, &[(200, false, false), (50, false, false), (50, false, true)], false),
    ];
    for (case, &(rows, input_width, layers, with_copy)) in cases.iter().enumerate() {
        let mut g = Graph::new();
        let x = g.tensor("x", rows * input_width);
        let mut p = Program::new("chain");
        // (input, its width) of the layer before, and the current output.
        let (mut prev_input, mut input, mut width) = ((x, input_width), x, input_width);
        let mut outputs = Vec::new();
        for (l, &(n, transposed, sibling)) in layers.iter().enumerate() {
            let (a, k) = if sibling { prev_input } else { (input, width) };
            let w = g.tensor(format!("w{l}"), k * n);
            let bias = ((case + l) % 3 != 0).then(|| g.tensor(format!("b{l}"), n));
            let c = g.tensor(format!("c{l}"), rows * n);
            let act = Activation::ALL[(case + l) % 4];
            let shape = MatmulShape { m: rows, n, k, trans_a: false, trans_b: transposed };
            p.push(Op::Matmul { a, b: w, bias, c, shape, act, accumulate: false });
            outputs.push(c);
            prev_input = (a, k);
            (input, width) = (c, n);
        }
        let last_n = width;
        let dst = g.tensor("dst", rows * (last_n + 3));
        if with_copy {
            let cols = last_n.div_ceil(2);
            let mut shape = CopyCols::block(rows, cols, (last_n, last_n - cols), (last_n + 3, 2));
            shape.accumulate = case % 2 == 1;
            p.push(Op::CopyCols { src: input, dst, shape });
        }
        let mut cpu = CpuExecutor::new(&g);
        let mut gpu_exec = GpuExecutor::new(gpu().ctx.clone(), &g).unwrap();
        gpu_exec.set_fusion(true);
        for (name, t) in g.named() {
            let values = if name.starts_with('c') { vec![f32::NAN; t.len] } else { random_vec(&mut r, t.len, 1.0) };
            cpu.set(*t, &values).unwrap();
            gpu_exec.upload(*t, &values).unwrap();
        }
        cpu.run(&p).unwrap();
        gpu_exec.run(&p).unwrap();
        let what = format!("rows {rows} input {input_width} layers {layers:?} copy {with_copy}");
        let fused = layers.len() <= 4 && p.ops.len() >= 2;
        assert_eq!(gpu_exec.counts().dispatches, if fused { 1 } else { p.ops.len() as u64 }, "{what}");
        let k = layers.iter().map(|l| l.0).chain([input_width]).max().unwrap() as f32;
        for (i, t) in outputs.iter().chain(with_copy.then_some(&dst)).enumerate() {
            assert_close(
                &format!("{what}: output {i}"),
                &gpu_exec.download(*t).unwrap(),
                cpu.get(*t),
                2e-6 * k + 1e-6,
                1e-5,
            );
        }
    }
}

/// Chains the fused forward kernel must leave to one dispatch per op: more
/// rows than it takes, a layer that reads neither the output nor the input
/// of the one before, and an accumulating matmul.
#[test]
fn forward_chains_the_fused_kernel_cannot_take_stay_separate() {
    use vdfp_gpu::nn::executor::Executor;
    use vdfp_gpu::nn::gpu_executor::GpuExecutor;
    use vdfp_gpu::nn::graph::{Graph, Op, Program};

    let (rows, k, n) = (vdfp_gpu::kernels::dense::MLP_FORWARD_MAX_ROWS + 1, 8, 8);
    for broken in ["rows", "input", "accumulate"] {
        let rows = if broken == "rows" { rows } else { 4 };
        let mut g = Graph::new();
        let x = g.tensor("x", rows * k);
        let other = g.tensor("other", rows * k);
        let (w0, w1) = (g.tensor("w0", k * n), g.tensor("w1", n * n));
        let (c0, c1) = (g.tensor("c0", rows * n), g.tensor("c1", rows * n));
        let shape = MatmulShape { m: rows, n, k, trans_a: false, trans_b: false };
        let mut p = Program::new("not a chain");
        p.push(Op::Matmul { a: x, b: w0, bias: None, c: c0, shape, act: Activation::Relu, accumulate: false });
        let a = if broken == "input" { other } else { c0 };
        let shape = MatmulShape { k: n, ..shape };
        let accumulate = broken == "accumulate";
        p.push(Op::Matmul { a, b: w1, bias: None, c: c1, shape, act: Activation::Identity, accumulate });
        let mut gpu_exec = GpuExecutor::new(gpu().ctx.clone(), &g).unwrap();
        gpu_exec.set_fusion(true);
        gpu_exec.run(&p).unwrap();
        assert_eq!(gpu_exec.counts().dispatches, 2, "{broken}");
    }
}

/// Two dense layers and their pairwise product (VDFP's conditioning)
/// recorded as one `linear/pairwise_layers` dispatch, against the twins
/// running the three ops; either layer may come first.
#[test]
fn the_fused_pairwise_layers_match_their_ops_on_the_twins() {
    use vdfp_gpu::nn::cpu_executor::CpuExecutor;
    use vdfp_gpu::nn::executor::Executor;
    use vdfp_gpu::nn::gpu_executor::GpuExecutor;
    use vdfp_gpu::nn::graph::{Graph, Op, Program};

    let mut r = rng("pairwise_layers");
    // (rows, n, k of the sigmoid layer, k of the ReLU layer)
    // All widths multiples of 4 take the vec4 kernel.
    let cases = [
        (1, 1, 1, 1),
        (5, 7, 3, 9),
        (64, 400, 24, 100),
        (33, 37, 65, 2),
        (64, 200, 50, 24),
        (33, 12, 8, 4),
        (2, 4, 4, 4),
    ];
    for (case, &(rows, n, ka, kb)) in cases.iter().enumerate() {
        let mut g = Graph::new();
        let (xa, wa, ca) = (g.tensor("xa", rows * ka), g.tensor("wa", ka * n), g.tensor("ca", rows * n));
        let (xb, wb, cb) = (g.tensor("xb", rows * kb), g.tensor("wb", kb * n), g.tensor("cb", rows * n));
        let bias_a = (case % 2 == 0).then(|| g.tensor("bias_a", n));
        let bias_b = (case % 3 != 1).then(|| g.tensor("bias_b", n));
        let out = g.tensor("out", rows * n);
        let layer = |x, w, bias, c, k| Op::Matmul {
            a: x,
            b: w,
            bias,
            c,
            shape: MatmulShape { m: rows, n, k, trans_a: false, trans_b: false },
            act: Activation::Identity,
            accumulate: false,
        };
        let mut p = Program::new("pairwise layers");
        let (first, second) = (layer(xa, wa, bias_a, ca, ka), layer(xb, wb, bias_b, cb, kb));
        if case % 2 == 0 {
            p.push(first);
            p.push(second);
        } else {
            p.push(second);
            p.push(first);
        }
        p.push(Op::PairwiseForward { a: ca, b: cb, out });
        let mut cpu = CpuExecutor::new(&g);
        let mut gpu_exec = GpuExecutor::new(gpu().ctx.clone(), &g).unwrap();
        gpu_exec.set_fusion(true);
        for (name, t) in g.named() {
            let values = if ["ca", "cb", "out"].contains(&name.as_str()) {
                vec![f32::NAN; t.len]
            } else {
                random_vec(&mut r, t.len, 1.0)
            };
            cpu.set(*t, &values).unwrap();
            gpu_exec.upload(*t, &values).unwrap();
        }
        cpu.run(&p).unwrap();
        gpu_exec.run(&p).unwrap();
        let what = format!("rows {rows} n {n} k {ka} and {kb}");
        assert_eq!(gpu_exec.counts().dispatches, 1, "{what}");
        let k = ka.max(kb) as f32;
        for (name, t) in [("ca", ca), ("cb", cb), ("out", out)] {
            assert_close(&format!("{what}: {name}"), &gpu_exec.download(t).unwrap(), cpu.get(t), 2e-6 * k + 1e-6, 1e-5);
        }
    }
}
