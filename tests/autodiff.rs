//! Derived backward passes (`nn::autodiff::Tape`): the gradients a tape
//! derives against finite differences, on shapes that exercise each rule's
//! corner: a tensor feeding two layers (its gradients add), a concatenation
//! that covers only part of a source's columns, a stopped gradient, a second
//! parameter set outside `wrt`, and both loss kinds.

mod common;
use common::gradients;
use rand::{Rng, SeedableRng};
use vdfp_gpu::kernels::dense::Activation;
use vdfp_gpu::kernels::elementwise::CopyCols;
use vdfp_gpu::kernels::optim::AdamConfig;
use vdfp_gpu::nn::autodiff::Tape;
use vdfp_gpu::nn::cpu_executor::CpuExecutor;
use vdfp_gpu::nn::executor::Executor;
use vdfp_gpu::nn::graph::{Graph, Op};
use vdfp_gpu::nn::layers::ParamSetBuilder;

#[test]
fn derived_gradients_match_finite_differences() {
    let (rows, inputs) = (5, 4);
    for mse in [false, true] {
        let mut g = Graph::new();
        let mut bld = ParamSetBuilder::new("net");
        let (a, b, c, d) =
            (bld.dense("a", inputs, 6), bld.dense("b", 6, 3), bld.dense("c", 6, 2), bld.dense("d", 5, 1));
        let net = bld.allocate(&mut g, AdamConfig::with_lr(1e-3));
        let mut other = ParamSetBuilder::new("other");
        let e = other.dense("e", inputs, 2);
        let other = other.allocate(&mut g, AdamConfig::with_lr(1e-3));
        let (x, target, loss) = (g.tensor("x", rows * inputs), g.tensor("target", rows), g.tensor("loss", 1));
        let mut t = Tape::new(&mut g, "train");
        let h = t.dense("h", &net.dense(a), x, rows, Activation::Relu);
        // h feeds two layers: its gradient is the sum of both.
        let y1 = t.dense("y1", &net.dense(b), h, rows, Activation::Tanh);
        let y2 = t.dense("y2", &net.dense(c), h, rows, Activation::Relu);
        // A set outside wrt, and a stopped branch: neither gets (or passes) a gradient.
        let z = t.dense("z", &other.dense(e), x, rows, Activation::Identity);
        t.stop_gradient(z);
        let joined = t.new_tensor("joined", rows * 7);
        t.copy_cols(y1, joined, CopyCols::block(rows, 3, (3, 0), (7, 0)));
        // Only the first column of y2 goes on: the rest of its gradient is zero.
        t.copy_cols(y2, joined, CopyCols::block(rows, 1, (2, 0), (7, 3)));
        t.copy_cols(z, joined, CopyCols::block(rows, 2, (2, 0), (7, 4)));
        let trimmed = t.new_tensor("trimmed", rows * 5);
        t.copy_cols(joined, trimmed, CopyCols::block(rows, 5, (7, 0), (5, 0)));
        let q = t.dense("q", &net.dense(d), trimmed, rows, Activation::Identity);
        if mse {
            t.mse_loss(q, target, loss, 0.7);
        } else {
            t.sum_all(q, loss, -0.3);
        }
        t.backward(loss, &[&net]);
        let program = t.finish();
        assert!(
            !program.ops.iter().any(|op| matches!(op, Op::Matmul { c, .. } if *c == other.grads[0])),
            "no gradient for a set outside wrt"
        );
        let mut exec = CpuExecutor::new(&g);
        for set in [&net, &other] {
            for (tensor, v) in set.initial_values(3) {
                exec.set(tensor, &v.iter().map(|w| w * 2.0).collect::<Vec<_>>()).unwrap();
            }
        }
        let mut r = rand::rngs::StdRng::seed_from_u64(11);
        for tensor in [x, target] {
            let v: Vec<f32> = (0..tensor.len).map(|_| r.random_range(-1.0..1.0)).collect();
            exec.upload(tensor, &v).unwrap();
        }
        let (checked, bad) = gradients::check_set(&mut exec, &program, &[loss], &net, &mut r);
        assert!(checked >= 10 && bad == 0, "mse {mse}: {bad} of {checked} coordinates off");
    }
}
