//! Kernel microbenchmarks: each case is one kernel at a paper shape (or one
//! large shape), runnable on a wgpu device and as its CPU twin, so that both
//! are timed side by side in one run. Used by `vdfp-gpu bench kernels` and by
//! the criterion bench in `benches/kernels.rs`.

use std::time::{Duration, Instant};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::error::Result;
use crate::gpu::{DType, DispatchList, Gpu, GpuTensor};
use crate::kernels::conv::{self, ConvBank, ConvBankGpu, ConvForwardKernel};
use crate::kernels::dense::{self, Activation, MatmulShape};
use crate::kernels::elementwise;
use crate::kernels::optim::{self, AdamConfig};

/// Builds a case's GPU program (one dispatch) over freshly allocated buffers.
pub type GpuBuilder = Box<dyn Fn(&Gpu) -> Result<DispatchList>>;

/// A kernel to time: work per call and how to build it on each executor.
pub struct Case {
    pub kernel: &'static str,
    pub shape: String,
    /// Floating-point operations per call (compute-bound kernels).
    pub flops: Option<f64>,
    /// Bytes read and written per call (memory-bound kernels).
    pub bytes: Option<f64>,
    /// Builds the GPU program (one dispatch) over freshly allocated buffers.
    pub gpu: GpuBuilder,
    /// Builds the CPU twin call over freshly allocated buffers.
    pub cpu: Box<dyn Fn() -> Box<dyn FnMut()>>,
}

fn random(n: usize, seed: u64) -> Vec<f32> {
    let mut r = StdRng::seed_from_u64(seed);
    (0..n).map(|_| r.random_range(-1.0..1.0)).collect()
}

fn upload(gpu: &Gpu, n: usize, seed: u64) -> Result<GpuTensor> {
    gpu.ctx.tensor_from("bench", &random(n, seed))
}

fn matmul_case(
    m: usize,
    n: usize,
    k: usize,
    trans_a: bool,
    trans_b: bool,
    act: Activation,
    label: &'static str,
) -> Case {
    let shape = MatmulShape { m, n, k, trans_a, trans_b };
    let bias = !trans_a && !trans_b;
    Case {
        kernel: label,
        shape: format!("{m}x{k}x{n}"),
        flops: Some(shape.flops()),
        bytes: None,
        gpu: Box::new(move |g| {
            let (a, b, c) = (upload(g, m * k, 1)?, upload(g, k * n, 2)?, g.ctx.tensor("c", m * n, DType::F32)?);
            let bv = upload(g, n, 3)?;
            let mut p = DispatchList::new();
            p.push(dense::matmul(g, &a, &b, bias.then_some(&bv), &c, shape, act, false)?);
            Ok(p)
        }),
        cpu: Box::new(move || {
            let (a, b, bv) = (random(m * k, 1), random(k * n, 2), random(n, 3));
            let mut c = vec![0.0; m * n];
            Box::new(move || {
                dense::cpu::matmul(&a, &b, bias.then_some(&bv[..]), &mut c, shape, act, false).expect("shape")
            })
        }),
    }
}

/// Which pass of the convolution bank a case times.
#[derive(Clone, Copy, PartialEq, Eq)]
enum ConvPass {
    Forward(ConvForwardKernel),
    Filter,
    Input,
}

fn conv_case(batch: usize, pass: ConvPass) -> Case {
    let bank = ConvBank::paper(24);
    // Backward passes touch each weight once per window (a multiply-add each).
    let flops =
        if matches!(pass, ConvPass::Forward(_)) { bank.flops(batch) } else { 2.0 * (batch * bank.weights()) as f64 };
    let nf = bank.filters();
    let b2 = bank.clone();
    Case {
        kernel: match pass {
            ConvPass::Forward(ConvForwardKernel::PerWindow) => "conv_bank_forward",
            ConvPass::Forward(ConvForwardKernel::Parallel) => "conv_bank_forward_parallel",
            ConvPass::Filter => "conv_bank_backward_filter",
            ConvPass::Input => "conv_bank_backward_input",
        },
        shape: format!("B{batch} T{} F{} filters {nf}", bank.time, bank.features),
        flops: Some(flops),
        bytes: None,
        gpu: Box::new(move |g| {
            let forward_kernel = match pass {
                ConvPass::Forward(kernel) => kernel,
                _ => ConvForwardKernel::for_adapter(g.ctx.adapter.is_cpu_adapter()),
            };
            let gb = ConvBankGpu::new(g, bank.clone())?.with_forward_kernel(forward_kernel);
            let x = upload(g, batch * bank.time * bank.features, 1)?;
            let w = upload(g, bank.weights(), 2)?;
            let bias = upload(g, nf, 3)?;
            let y = g.ctx.tensor("y", batch * nf, DType::F32)?;
            let am = g.ctx.tensor("argmax", batch * nf, DType::U32)?;
            let mut p = DispatchList::new();
            p.push(gb.forward(g, &x, &w, &bias, &y, &am, batch)?);
            if matches!(pass, ConvPass::Forward(_)) {
                return Ok(p);
            }
            g.run(&p)?; // y and argmax for the backward pass
            let mut p = DispatchList::new();
            let dy = upload(g, batch * nf, 4)?;
            if pass == ConvPass::Filter {
                let (dw, db) = (g.ctx.tensor("dw", bank.weights(), DType::F32)?, g.ctx.tensor("db", nf, DType::F32)?);
                p.push(gb.backward_filter(g, &x, &y, &dy, &am, &dw, &db, batch)?);
            } else {
                let dx = g.ctx.tensor("dx", x.len, DType::F32)?;
                p.push(gb.backward_input(g, &w, &y, &dy, &am, &dx, batch)?);
            }
            Ok(p)
        }),
        cpu: Box::new(move || {
            let bank = b2.clone();
            let x = random(batch * bank.time * bank.features, 1);
            let w = random(bank.weights(), 2);
            let bias = random(nf, 3);
            let (mut y, mut am) = (vec![0.0; batch * nf], vec![0u32; batch * nf]);
            conv::cpu::conv_bank_forward(&bank, &x, &w, &bias, &mut y, &mut am, batch).expect("shape");
            let dy = random(batch * nf, 4);
            let (mut dw, mut db, mut dx) = (vec![0.0; bank.weights()], vec![0.0; nf], vec![0.0; x.len()]);
            Box::new(move || match pass {
                ConvPass::Forward(_) => {
                    conv::cpu::conv_bank_forward(&bank, &x, &w, &bias, &mut y, &mut am, batch).expect("shape")
                }
                ConvPass::Filter => {
                    conv::cpu::conv_bank_backward_filter(&bank, &x, &y, &dy, &am, &mut dw, &mut db, batch)
                        .expect("shape")
                }
                ConvPass::Input => {
                    conv::cpu::conv_bank_backward_input(&bank, &w, &y, &dy, &am, &mut dx, batch).expect("shape")
                }
            })
        }),
    }
}

fn adam_case(n: usize) -> Case {
    let cfg = AdamConfig::with_lr(1e-3);
    Case {
        kernel: "adam",
        shape: format!("{n} params"),
        flops: None,
        bytes: Some(7.0 * 4.0 * n as f64), // read p, g, m, v; write p, m, v
        gpu: Box::new(move |g| {
            let c = g.ctx.tensor_from_u32("counters", &[1])?;
            let (gr, p, m, v) = (
                upload(g, n, 1)?,
                upload(g, n, 2)?,
                g.ctx.tensor("m", n, DType::F32)?,
                g.ctx.tensor("v", n, DType::F32)?,
            );
            let mut prog = DispatchList::new();
            prog.push(optim::adam(g, &c, 0, &gr, &p, &m, &v, cfg)?);
            Ok(prog)
        }),
        cpu: Box::new(move || {
            let gr = random(n, 1);
            let (mut p, mut m, mut v) = (random(n, 2), vec![0.0; n], vec![0.0; n]);
            Box::new(move || optim::cpu::adam(1, &gr, &mut p, &mut m, &mut v, cfg))
        }),
    }
}

fn highway_case(n: usize) -> Case {
    Case {
        kernel: "highway_forward",
        shape: format!("{n} values"),
        flops: None,
        bytes: Some(3.0 * 4.0 * n as f64),
        gpu: Box::new(move |g| {
            let (h, x, y) = (upload(g, n, 1)?, upload(g, n, 2)?, g.ctx.tensor("y", n, DType::F32)?);
            let mut p = DispatchList::new();
            p.push(elementwise::highway_forward(g, &h, &x, &y)?);
            Ok(p)
        }),
        cpu: Box::new(move || {
            let (h, x) = (random(n, 1), random(n, 2));
            let mut y = vec![0.0; n];
            Box::new(move || elementwise::cpu::highway_forward(&h, &x, &mut y))
        }),
    }
}

/// The benchmark cases: the paper's shapes, and one large shape per family
/// unless `quick`.
pub fn cases(quick: bool) -> Vec<Case> {
    use Activation::*;
    let mut out = vec![
        matmul_case(64, 100, 200, false, false, Relu, "dense_forward"),
        matmul_case(64, 400, 18, false, false, Sigmoid, "dense_forward"),
        matmul_case(64, 200, 400, false, false, Relu, "dense_forward"),
        matmul_case(200, 100, 64, true, false, Identity, "dense_backward_weight"),
        matmul_case(64, 200, 100, false, true, Identity, "dense_backward_input"),
        matmul_case(4096, 24, 96, false, false, Relu, "dense_forward (aggregation, L=256)"),
        conv_case(64, ConvPass::Forward(ConvForwardKernel::PerWindow)),
        conv_case(64, ConvPass::Forward(ConvForwardKernel::Parallel)),
        conv_case(64, ConvPass::Filter),
        conv_case(64, ConvPass::Input),
        adam_case(100_000),
        highway_case(64 * 75),
    ];
    if !quick {
        out.push(matmul_case(1024, 1024, 1024, false, false, Identity, "dense_forward"));
        out.push(conv_case(512, ConvPass::Forward(ConvForwardKernel::PerWindow)));
        out.push(conv_case(512, ConvPass::Forward(ConvForwardKernel::Parallel)));
        out.push(adam_case(4_000_000));
    }
    out
}

/// One measured row.
#[derive(Debug, Clone)]
pub struct Measurement {
    pub kernel: &'static str,
    pub shape: String,
    pub executor: String,
    pub seconds: f64,
    pub gflops: Option<f64>,
    pub gbytes: Option<f64>,
}

/// Median seconds per call of `f`, over enough calls to fill `budget`.
pub fn time_median(mut f: impl FnMut(), budget: Duration) -> f64 {
    f(); // warm-up: pipeline compilation, caches, page faults
    let start = Instant::now();
    f();
    let once = start.elapsed().as_secs_f64().max(1e-7);
    let reps = ((budget.as_secs_f64() / once) as usize).clamp(3, 200);
    let mut samples: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    samples.sort_by(|a, b| a.total_cmp(b));
    samples[samples.len() / 2]
}

/// How many copies of the dispatch go into one submit, so the submit-and-wait
/// cost does not swamp a small kernel's time.
const GPU_REPEAT: usize = 10;

fn measurement(case: &Case, executor: String, seconds: f64) -> Measurement {
    Measurement {
        kernel: case.kernel,
        shape: case.shape.clone(),
        executor,
        seconds,
        gflops: case.flops.map(|f| f / seconds / 1e9),
        gbytes: case.bytes.map(|b| b / seconds / 1e9),
    }
}

/// Times a case on a wgpu device (per-dispatch time, `GPU_REPEAT` dispatches per submit).
pub fn measure_gpu(gpu: &Gpu, case: &Case, budget: Duration) -> Result<Measurement> {
    let mut program = DispatchList::new();
    for _ in 0..GPU_REPEAT {
        let one = (case.gpu)(gpu)?;
        program.extend(one.dispatches);
    }
    let mut failure = None;
    let seconds = time_median(
        || {
            if let Err(e) = gpu.run(&program) {
                failure.get_or_insert(e);
            }
        },
        budget,
    ) / GPU_REPEAT as f64;
    if let Some(e) = failure {
        return Err(e);
    }
    Ok(measurement(case, gpu.ctx.adapter.label(), seconds))
}

/// Times a case's CPU twin.
pub fn measure_cpu(case: &Case, budget: Duration) -> Measurement {
    let mut f = (case.cpu)();
    let seconds = time_median(&mut f, budget);
    measurement(case, format!("native CPU twin ({} threads)", rayon::current_num_threads()), seconds)
}

/// Formats measurements as a Markdown table; rows of the same case are
/// compared with the first executor's row (a ratio measured in one run).
pub fn markdown(rows: &[Measurement]) -> String {
    let mut s = String::from(
        "| kernel | shape | executor | time (us) | GFLOP/s | GB/s | speed vs first row |\n|---|---|---|---:|---:|---:|---:|\n",
    );
    let mut base: Option<(&str, String, f64)> = None;
    for r in rows {
        let same = base.as_ref().is_some_and(|(k, sh, _)| *k == r.kernel && *sh == r.shape);
        if !same {
            base = Some((r.kernel, r.shape.clone(), r.seconds));
        }
        let ratio = base.as_ref().map_or(1.0, |(_, _, t)| t / r.seconds);
        let fmt = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
        s.push_str(&format!(
            "| {} | {} | {} | {:.1} | {} | {} | {:.2}x |\n",
            r.kernel,
            r.shape,
            r.executor,
            r.seconds * 1e6,
            fmt(r.gflops),
            fmt(r.gbytes),
            ratio
        ));
    }
    s
}
