//! Programs on a wgpu adapter. The graph's f32 arena is one storage buffer
//! (and its u32 arena, and the step counters, one each); every tensor is a
//! view into it at its 256-byte-aligned offset. Each [`Program`] is compiled
//! once, on first use, into the kernels' dispatches with their bind groups
//! (see `gpu::program`), then replayed: one encoder, one compute pass, one
//! submit per run.

use std::collections::HashMap;
use std::sync::Arc;

use super::executor::Executor;
use super::graph::{Graph, Op, Program, T, U};
use crate::error::Result;
use crate::gpu::{self, DType, Gpu, GpuContext, GpuTensor};
use crate::kernels::conv::{ConvBank, ConvBankGpu};
use crate::kernels::{dense, elementwise, loss, lstm, optim, policy, reduce, replay, rng};

pub struct GpuExecutor {
    gpu: Gpu,
    arena: GpuTensor,
    indices: GpuTensor,
    counters: GpuTensor,
    /// Compiled programs by [`Program::id`].
    compiled: HashMap<u64, gpu::DispatchList>,
    banks: Vec<(Arc<ConvBank>, ConvBankGpu)>,
}

impl GpuExecutor {
    pub fn new(ctx: Arc<GpuContext>, graph: &Graph) -> Result<Self> {
        let gpu = Gpu::for_arena(ctx);
        let arena = gpu.ctx.tensor("graph arena", graph.f32_len().max(1), DType::F32)?;
        let indices = gpu.ctx.tensor("graph indices", graph.u32_len().max(1), DType::U32)?;
        let counters = gpu.ctx.tensor("step counters", (graph.counters() as usize).max(1), DType::U32)?;
        Ok(GpuExecutor { gpu, arena, indices, counters, compiled: HashMap::new(), banks: Vec::new() })
    }

    fn view(&self, t: T) -> GpuTensor {
        GpuTensor {
            buffer: self.arena.buffer.clone(),
            offset: self.arena.offset + t.offset as u64 * 4,
            len: t.len,
            dtype: DType::F32,
        }
    }

    fn view_u32(&self, u: U) -> GpuTensor {
        GpuTensor {
            buffer: self.indices.buffer.clone(),
            offset: self.indices.offset + u.offset as u64 * 4,
            len: u.len,
            dtype: DType::U32,
        }
    }

    fn bank(&mut self, bank: &Arc<ConvBank>) -> Result<usize> {
        if let Some(i) = self.banks.iter().position(|(b, _)| Arc::ptr_eq(b, bank) || **b == **bank) {
            return Ok(i);
        }
        self.banks.push((bank.clone(), ConvBankGpu::new(&self.gpu, (**bank).clone())?));
        Ok(self.banks.len() - 1)
    }

    fn compile(&mut self, program: &Program) -> Result<gpu::DispatchList> {
        let mut out = gpu::DispatchList::new();
        for op in &program.ops {
            let g = &self.gpu;
            let v = |t: T| self.view(t);
            let c = &self.counters;
            let dispatch = match op {
                Op::Matmul { a, b, bias, c: dst, shape, act, accumulate } => {
                    let bias = bias.map(v);
                    dense::matmul(g, &v(*a), &v(*b), bias.as_ref(), &v(*dst), *shape, *act, *accumulate)?
                }
                Op::ActivationBackward { y, dy, dz, act } => {
                    dense::activation_backward(g, &v(*y), &v(*dy), &v(*dz), *act)?
                }
                Op::SumRows { x, out: o, rows, cols, scale, accumulate } => {
                    reduce::sum_rows(g, &v(*x), &v(*o), *rows, *cols, *scale, *accumulate)?
                }
                Op::SumAll { x, out: o, scale } => reduce::sum_all(g, &v(*x), &v(*o), *scale, false)?,
                Op::Fill { out: o, value } => reduce::fill(g, &v(*o), *value)?,
                Op::ConvForward { bank, x, w, bias, y, argmax, batch } => {
                    let (x, w, bias, y, am) = (v(*x), v(*w), v(*bias), v(*y), self.view_u32(*argmax));
                    let i = self.bank(bank)?;
                    self.banks[i].1.forward(&self.gpu, &x, &w, &bias, &y, &am, *batch)?
                }
                Op::ConvBackwardFilter { bank, x, y, dy, argmax, dw, dbias, batch } => {
                    let (x, y, dy, am, dw, db) = (v(*x), v(*y), v(*dy), self.view_u32(*argmax), v(*dw), v(*dbias));
                    let i = self.bank(bank)?;
                    self.banks[i].1.backward_filter(&self.gpu, &x, &y, &dy, &am, &dw, &db, *batch)?
                }
                Op::ConvBackwardInput { bank, w, y, dy, argmax, dx, batch } => {
                    let (w, y, dy, am, dx) = (v(*w), v(*y), v(*dy), self.view_u32(*argmax), v(*dx));
                    let i = self.bank(bank)?;
                    self.banks[i].1.backward_input(&self.gpu, &w, &y, &dy, &am, &dx, *batch)?
                }
                Op::HighwayForward { h, x, y } => elementwise::highway_forward(g, &v(*h), &v(*x), &v(*y))?,
                Op::HighwayBackward { h, x, dy, dh, dx } => {
                    elementwise::highway_backward(g, &v(*h), &v(*x), &v(*dy), &v(*dh), &v(*dx))?
                }
                Op::PairwiseForward { a, b, out: o } => elementwise::pairwise_forward(g, &v(*a), &v(*b), &v(*o))?,
                Op::PairwiseBackward { a, b, dout, da, db } => {
                    elementwise::pairwise_backward(g, &v(*a), &v(*b), &v(*dout), &v(*da), &v(*db))?
                }
                Op::CopyCols { src, dst, shape } => elementwise::copy_cols(g, &v(*src), &v(*dst), *shape)?,
                Op::Dropout { x, out: o, rate, key } => elementwise::dropout(g, c, &v(*x), &v(*o), *rate, *key)?,
                Op::MseLoss { pred, target, grad, loss: l, weight } => {
                    loss::mse_loss(g, &v(*pred), &v(*target), &v(*grad), &v(*l), *weight)?
                }
                Op::KlNormal { mu, log_sigma, dmu, dlog_sigma, loss: l, rows, clip, weight } => loss::kl_normal(
                    g,
                    &v(*mu),
                    &v(*log_sigma),
                    &v(*dmu),
                    &v(*dlog_sigma),
                    &v(*l),
                    *rows,
                    *clip,
                    *weight,
                )?,
                Op::ReparamForward { mu, log_sigma, z, eps, noise_clip, clip, key } => {
                    loss::reparam_forward(g, c, &v(*mu), &v(*log_sigma), &v(*z), &v(*eps), *noise_clip, *clip, *key)?
                }
                Op::ReparamBackward { log_sigma, eps, dz, dmu, dlog_sigma, clip, accumulate } => {
                    loss::reparam_backward(
                        g,
                        &v(*log_sigma),
                        &v(*eps),
                        &v(*dz),
                        &v(*dmu),
                        &v(*dlog_sigma),
                        *clip,
                        *accumulate,
                    )?
                }
                Op::RngFill { out: o, key, dist } => rng::rng_fill(g, c, &v(*o), *key, *dist)?,
                Op::Adam { counter_slot, grad, param, m, v: vv, cfg } => {
                    optim::adam(g, c, *counter_slot, &v(*grad), &v(*param), &v(*m), &v(*vv), *cfg)?
                }
                Op::CounterIncrement { slot } => optim::counter_increment(g, c, *slot)?,
                Op::Polyak { source, target, tau } => optim::polyak(g, &v(*source), &v(*target), *tau)?,
                Op::TdTarget { reward, done, q_next, y, gamma } => {
                    loss::td_target(g, &v(*reward), &v(*done), &v(*q_next), &v(*y), *gamma)?
                }
                Op::Minimum { a, b, out: o } => elementwise::minimum(g, &v(*a), &v(*b), &v(*o))?,
                Op::AddClamp { a, b, out: o, lo, hi } => elementwise::add_clamp(g, &v(*a), &v(*b), &v(*o), *lo, *hi)?,
                Op::MinimumBackward { a, b, dout, da, db } => {
                    elementwise::minimum_backward(g, &v(*a), &v(*b), &v(*dout), &v(*da), &v(*db))?
                }
                Op::GatherWindows { steps, starts, lengths, windows, conditions, states, shape } => {
                    replay::gather_windows(
                        g,
                        &v(*steps),
                        &self.view_u32(*starts),
                        &self.view_u32(*lengths),
                        &v(*windows),
                        &v(*conditions),
                        &v(*states),
                        *shape,
                    )?
                }
                Op::LstmCellForward { pre_x, hw, c_prev, gates, c: cell, h, step, forget_bias } => lstm::cell_forward(
                    g,
                    &v(*pre_x),
                    &v(*hw),
                    &v(*c_prev),
                    &v(*gates),
                    &v(*cell),
                    &v(*h),
                    *step,
                    *forget_bias,
                )?,
                Op::LstmCellBackward { gates, c_prev, c: cell, dh, dc_next, dgates, dgates_all, dc_prev, step } => {
                    lstm::cell_backward(
                        g,
                        &v(*gates),
                        &v(*c_prev),
                        &v(*cell),
                        &v(*dh),
                        &v(*dc_next),
                        &v(*dgates),
                        &v(*dgates_all),
                        &v(*dc_prev),
                        *step,
                    )?
                }
                Op::LstmSelectLast { h_all, lengths, out: o, shape } => {
                    lstm::select_last(g, &v(*h_all), &self.view_u32(*lengths), &v(*o), *shape)?
                }
                Op::LstmInjectGrad { d_out, lengths, dh, shape, t, accumulate } => {
                    lstm::inject_grad(g, &v(*d_out), &self.view_u32(*lengths), &v(*dh), *shape, *t, *accumulate)?
                }
                Op::AddExpScaled { a, b, log_s, out: o, k } => {
                    elementwise::add_exp_scaled(g, &v(*a), &v(*b), &v(*log_s), &v(*o), *k)?
                }
                Op::SquashedGaussianForward { head, action, eps, logp, rows, clip, sample, key } => {
                    policy::squashed_gaussian_forward(
                        g,
                        c,
                        &v(*head),
                        &v(*action),
                        &v(*eps),
                        &v(*logp),
                        *rows,
                        *clip,
                        *sample,
                        *key,
                    )?
                }
                Op::SquashedGaussianBackward { head, eps, action, daction, dlogp, dhead, rows, clip } => {
                    policy::squashed_gaussian_backward(
                        g,
                        &v(*head),
                        &v(*eps),
                        &v(*action),
                        &v(*daction),
                        &v(*dlogp),
                        &v(*dhead),
                        *rows,
                        *clip,
                    )?
                }
                Op::GaussianLogProb { mu, log_std, action, logp, rows } => {
                    policy::gaussian_log_prob(g, &v(*mu), &v(*log_std), &v(*action), &v(*logp), *rows)?
                }
                Op::GaussianLogProbBackward { mu, log_std, action, dlogp, dmu, dlog_std_rows, rows } => {
                    policy::gaussian_log_prob_backward(
                        g,
                        &v(*mu),
                        &v(*log_std),
                        &v(*action),
                        &v(*dlogp),
                        &v(*dmu),
                        &v(*dlog_std_rows),
                        *rows,
                    )?
                }
                Op::ClippedSurrogate { logp, logp_old, advantage, dlogp, loss: l, clipped, clip } => {
                    policy::clipped_surrogate(
                        g,
                        &v(*logp),
                        &v(*logp_old),
                        &v(*advantage),
                        &v(*dlogp),
                        &v(*l),
                        &v(*clipped),
                        *clip,
                    )?
                }
                Op::EntropyTemperature { log_alpha, logp, dlog_alpha, loss: l, target_entropy } => {
                    policy::entropy_temperature(g, &v(*log_alpha), &v(*logp), &v(*dlog_alpha), &v(*l), *target_entropy)?
                }
            };
            out.push(dispatch);
        }
        Ok(out)
    }
}

impl Executor for GpuExecutor {
    fn describe(&self) -> String {
        format!("wgpu adapter {}", self.gpu.ctx.adapter.label())
    }

    fn adapter(&self) -> Option<String> {
        Some(self.gpu.ctx.adapter.label())
    }

    fn upload(&mut self, t: T, values: &[f32]) -> Result<()> {
        self.gpu.ctx.write(&self.view(t), values)
    }

    fn download(&mut self, t: T) -> Result<Vec<f32>> {
        self.gpu.ctx.read(&self.view(t))
    }

    fn upload_u32(&mut self, u: U, values: &[u32]) -> Result<()> {
        self.gpu.ctx.write_u32(&self.view_u32(u), values)
    }

    fn run(&mut self, program: &Program) -> Result<()> {
        if !self.compiled.contains_key(&program.id()) {
            let compiled = self.compile(program)?;
            self.compiled.insert(program.id(), compiled);
        }
        self.gpu.submit(&self.compiled[&program.id()])
    }

    fn counters(&mut self) -> Result<Vec<u32>> {
        self.gpu.ctx.read_u32(&self.counters)
    }

    fn set_counters(&mut self, counters: &[u32]) -> Result<()> {
        if counters.is_empty() {
            return Ok(());
        }
        self.gpu.ctx.write_u32(&self.counters, counters)
    }
}
