// KL(N(mu, sigma) || N(0, I)) summed over the latent, averaged over the batch,
// with log-sigma clipped to [lo, hi] first (gradient zero outside, as TF's
// clip_by_value):   l = clip(log_sigma), sigma^2 = exp(2 l)
//   loss[0] = weight / rows * sum 0.5 (mu^2 + sigma^2 - 1 - 2 l)
//   dmu = weight * mu / rows,   dlog_sigma = weight * (sigma^2 - 1) / rows * [lo <= log_sigma <= hi]
#include "common/kl_element.wgsl"

struct Params { rows: u32, cols: u32, lo: f32, hi: f32, weight: f32, _p0: u32, _p1: u32, _p2: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> mu: array<f32>;
@group(0) @binding(2) var<storage, read> log_sigma: array<f32>;
@group(0) @binding(3) var<storage, read_write> dmu: array<f32>;
@group(0) @binding(4) var<storage, read_write> dlog_sigma: array<f32>;
@group(0) @binding(5) var<storage, read_write> loss: array<f32>;

var<workgroup> partial: array<f32, {{WG}}>;

@compute @workgroup_size({{WG}})
fn main(@builtin(local_invocation_index) lid: u32) {
    let len = params.rows * params.cols;
    let scale = params.weight / f32(params.rows);
    var acc = 0.0;
    for (var i = lid; i < len; i += {{WG}}u) {
        let kl = kl_element(mu[i], log_sigma[i], params.lo, params.hi, scale);
        acc += kl.term;
        dmu[i] = kl.dmu;
        dlog_sigma[i] = kl.dlog_sigma;
    }
    partial[lid] = acc;
    workgroupBarrier();
    for (var stride = {{WG}}u / 2u; stride > 0u; stride /= 2u) {
        if (lid < stride) { partial[lid] += partial[lid + stride]; }
        workgroupBarrier();
    }
    if (lid == 0u) { loss[0] = scale * partial[0]; }
}
