//! Derived backward passes: a [`Tape`] records a program's forward ops as a
//! model states them, and [`Tape::backward`] appends their gradients, one
//! rule per op, written as ops:
//!
//! ```text
//! let mut t = Tape::new(&mut graph, "train_critic");
//! let h = t.dense("h1", &layer1, states, batch, Activation::Relu);
//! let x = t.concat("x2", &[(h, w1), (actions, act)], batch);
//! let q = t.dense("q", &out, x, batch, Activation::Identity);
//! t.mse_loss(q, target, io.loss, 1.0);
//! t.backward(io.loss, &[&critic]);     // gradients of `critic`'s parameters
//! ```
//!
//! Gradients flow only where they are needed: into the parameters of the
//! sets named in `wrt`, and through the tensors between them and the loss.
//! Ops pushed with [`Tape::constant`] (targets, copies out to the host) stop
//! the gradient, as do tensors marked with [`Tape::stop_gradient`]. A
//! tensor that feeds several ops sums its gradients (the first writes, the
//! rest accumulate). The rules emit the ops a hand-written backward pass
//! would, in the same order: for a dense layer the activation's backward,
//! then `dW`, `db` and `dx`.

use std::collections::HashMap;

use super::graph::{Graph, Op, Program, T};
use super::layers::{Dense, ParamSet};
use crate::kernels::dense::{Activation, MatmulShape};
use crate::kernels::elementwise::CopyCols;

/// A recorded forward op with a gradient rule.
#[derive(Clone, Debug)]
enum Record {
    /// `y = act(x W + b)`.
    Dense { layer: Dense, x: T, y: T, rows: usize, act: Activation },
    /// Columns of `src` copied into columns of `dst`.
    CopyCols { src: T, dst: T, shape: CopyCols },
    /// `loss = weight * mean((pred - target)^2)`; the op itself writes `grad` = d loss / d pred.
    MseLoss { pred: T, grad: T, loss: T },
    /// `out = scale * sum(x)`.
    SumAll { x: T, out: T, scale: f32 },
}

impl Record {
    fn output(&self) -> T {
        match *self {
            Record::Dense { y, .. } => y,
            Record::CopyCols { dst, .. } => dst,
            Record::MseLoss { loss, .. } => loss,
            Record::SumAll { out, .. } => out,
        }
    }
}

/// A program under construction whose forward ops are recorded for [`Tape::backward`].
pub struct Tape<'g> {
    graph: &'g mut Graph,
    program: Program,
    records: Vec<Record>,
    stopped: Vec<T>,
}

impl<'g> Tape<'g> {
    pub fn new(graph: &'g mut Graph, name: &'static str) -> Self {
        Tape { graph, program: Program::new(name), records: Vec::new(), stopped: Vec::new() }
    }

    fn tensor(&mut self, name: &str, len: usize) -> T {
        let full = format!("{}.{name}", self.program.name);
        self.graph.tensor(full, len)
    }

    /// A new tensor of the program (for a constant op's output).
    pub fn new_tensor(&mut self, name: &str, len: usize) -> T {
        self.tensor(name, len)
    }

    /// `act(x W + b)` of a `[rows, inputs]` input, into a new tensor.
    pub fn dense(&mut self, name: &str, layer: &Dense, x: T, rows: usize, act: Activation) -> T {
        let y = self.tensor(name, rows * layer.outputs);
        self.dense_into(layer, x, y, rows, act);
        y
    }

    /// [`dense`](Self::dense) into a given tensor.
    pub fn dense_into(&mut self, layer: &Dense, x: T, y: T, rows: usize, act: Activation) {
        layer.forward(&mut self.program, x, y, rows, act);
        self.records.push(Record::Dense { layer: *layer, x, y, rows, act });
    }

    /// A multilayer perceptron: ReLU hidden layers, `out` on the last one. Returns its output.
    pub fn mlp(&mut self, name: &str, layers: &[Dense], x: T, rows: usize, out: Activation) -> T {
        let mut h = x;
        for (i, layer) in layers.iter().enumerate() {
            let act = if i + 1 == layers.len() { out } else { Activation::Relu };
            h = self.dense(&format!("{name}.h{i}"), layer, h, rows, act);
        }
        h
    }

    /// The columns of `[rows, width]` parts side by side, into a new `[rows, sum of widths]` tensor.
    pub fn concat(&mut self, name: &str, parts: &[(T, usize)], rows: usize) -> T {
        let width: usize = parts.iter().map(|p| p.1).sum();
        let out = self.tensor(name, rows * width);
        let mut at = 0;
        for &(src, cols) in parts {
            self.copy_cols(src, out, CopyCols::block(rows, cols, (cols, 0), (width, at)));
            at += cols;
        }
        out
    }

    /// Copies columns (differentiable).
    pub fn copy_cols(&mut self, src: T, dst: T, shape: CopyCols) {
        self.program.push(Op::CopyCols { src, dst, shape });
        self.records.push(Record::CopyCols { src, dst, shape });
    }

    /// Pushes an op the gradient does not flow through (a target, a copy out for the host).
    pub fn constant(&mut self, op: Op) {
        self.program.push(op);
    }

    /// No gradient flows into `t` or through it.
    pub fn stop_gradient(&mut self, t: T) {
        self.stopped.push(t);
    }

    /// `loss = weight * mean((pred - target)^2)`; `target` is a constant.
    pub fn mse_loss(&mut self, pred: T, target: T, loss: T, weight: f32) {
        let grad = self.tensor("d_pred", pred.len);
        self.program.push(Op::MseLoss { pred, target, grad, loss, weight });
        self.records.push(Record::MseLoss { pred, grad, loss });
    }

    /// `out = scale * sum(x)`.
    pub fn sum_all(&mut self, x: T, out: T, scale: f32) {
        self.program.push(Op::SumAll { x, out, scale });
        self.records.push(Record::SumAll { x, out, scale });
    }

    /// The program so far, for ops outside the tape's view (Adam, target updates).
    pub fn program(&mut self) -> &mut Program {
        &mut self.program
    }

    /// The finished program.
    pub fn finish(self) -> Program {
        self.program
    }

    /// Appends the gradient of `loss` (the output of [`mse_loss`](Self::mse_loss)
    /// or [`sum_all`](Self::sum_all)) with respect to every parameter of `wrt`,
    /// into the sets' gradient tensors (written, not accumulated).
    pub fn backward(&mut self, loss: T, wrt: &[&ParamSet]) {
        let in_wrt = |t: T| wrt.iter().any(|set| set.span_param.offset <= t.offset && t.end() <= set.span_param.end());
        let stop_list = self.stopped.clone();
        let stopped = |t: T| stop_list.iter().any(|s| s.offset == t.offset && s.len == t.len);
        // Which tensors depend on the parameters, in recording order.
        let mut depends: Vec<T> = Vec::new();
        let on_path = |depends: &Vec<T>, t: T| depends.iter().any(|d| d.offset == t.offset && d.len == t.len);
        for r in &self.records {
            let hit = match *r {
                Record::Dense { layer, x, .. } => in_wrt(layer.w) || on_path(&depends, x),
                Record::CopyCols { src, .. } => on_path(&depends, src),
                Record::MseLoss { pred, .. } => on_path(&depends, pred),
                Record::SumAll { x, .. } => on_path(&depends, x),
            };
            if hit && !stopped(r.output()) {
                depends.push(r.output());
            }
        }
        let seed = self.records.iter().rposition(|r| r.output() == loss).expect("the loss is a recorded op's output");
        // Gradient tensors, keyed by (offset, len): (the gradient, whether some op wrote it yet).
        let mut grads: HashMap<(usize, usize), (T, bool)> = HashMap::new();
        let key = |t: T| (t.offset, t.len);
        match self.records[seed] {
            Record::MseLoss { pred, grad, .. } => {
                grads.insert(key(pred), (grad, true));
            }
            Record::SumAll { x, scale, .. } => {
                let dx = self.tensor("d_sum", x.len);
                self.program.push(Op::Fill { out: dx, value: scale });
                grads.insert(key(x), (dx, true));
            }
            _ => panic!("backward starts at an mse_loss or a sum_all"),
        }
        let records: Vec<Record> = self.records[..seed].to_vec();
        for (n, r) in records.iter().enumerate().rev() {
            let Some(&(dy, true)) = grads.get(&key(r.output())) else { continue };
            match *r {
                Record::Dense { layer, x, y, rows, act } => {
                    let dz = if act == Activation::Identity {
                        dy
                    } else {
                        let dz = self.tensor(&format!("dz{n}"), y.len);
                        self.program.push(Op::ActivationBackward { y, dy, dz, act });
                        dz
                    };
                    if in_wrt(layer.w) {
                        // A layer used twice adds its second gradient to the first.
                        let accumulate = grads.get(&key(layer.dw)).is_some_and(|g| g.1);
                        self.program.push(Op::Matmul {
                            a: x,
                            b: dz,
                            bias: None,
                            c: layer.dw,
                            shape: MatmulShape {
                                m: layer.inputs,
                                n: layer.outputs,
                                k: rows,
                                trans_a: true,
                                trans_b: false,
                            },
                            act: Activation::Identity,
                            accumulate,
                        });
                        self.program.push(Op::SumRows {
                            x: dz,
                            out: layer.db,
                            rows,
                            cols: layer.outputs,
                            scale: 1.0,
                            accumulate,
                        });
                        grads.insert(key(layer.dw), (layer.dw, true));
                    }
                    if on_path(&depends, x) && !stopped(x) {
                        let (dx, accumulate) = self.grad_of(&mut grads, x, n);
                        self.program.push(Op::Matmul {
                            a: dz,
                            b: layer.w,
                            bias: None,
                            c: dx,
                            shape: MatmulShape {
                                m: rows,
                                n: layer.inputs,
                                k: layer.outputs,
                                trans_a: false,
                                trans_b: true,
                            },
                            act: Activation::Identity,
                            accumulate,
                        });
                    }
                }
                Record::CopyCols { src, shape, .. } => {
                    if on_path(&depends, src) && !stopped(src) {
                        let (d_src, accumulate) = self.grad_of(&mut grads, src, n);
                        let covers_src = shape.cols == shape.src.stride && shape.rows * shape.cols == src.len;
                        if !accumulate && !covers_src {
                            self.program.push(Op::Fill { out: d_src, value: 0.0 });
                        }
                        let back = CopyCols {
                            rows: shape.rows,
                            cols: shape.cols,
                            src: shape.dst,
                            dst: shape.src,
                            accumulate: accumulate || !covers_src,
                        };
                        self.program.push(Op::CopyCols { src: dy, dst: d_src, shape: back });
                    }
                }
                Record::MseLoss { .. } | Record::SumAll { .. } => {
                    panic!("a loss feeds a later op: backward from the last loss only")
                }
            }
        }
    }

    /// The gradient tensor of `t` (allocated on first use) and whether an op already wrote it.
    fn grad_of(&mut self, grads: &mut HashMap<(usize, usize), (T, bool)>, t: T, n: usize) -> (T, bool) {
        let entry = match grads.get(&(t.offset, t.len)) {
            Some(&g) => g,
            None => (self.tensor(&format!("d{n}"), t.len), false),
        };
        grads.insert((t.offset, t.len), (entry.0, true));
        entry
    }
}
