// loss/kl_normal and loss/reparam_forward over the same mu and log-sigma in
// one dispatch (see `nn::fusion`), each computing exactly what its own
// kernel does:
//   KL(N(mu, sigma) || N(0, I)) summed over the latent, averaged over the
//   batch, with log-sigma clipped to [lo, hi] (kl_normal.wgsl), and its
//   gradients dmu, dlog_sigma;
//   z = mu + exp(clamp(log_sigma, lo, hi)) * clamp(normal(key, i), -clip, clip),
//   with the noise stored in eps (reparam_forward.wgsl).
// One workgroup, as kl_normal's sum is one workgroup's reduction; every
// tensor has its own binding.
#include "common/rng.wgsl"
#include "common/kl_element.wgsl"

struct Params {
    rows: u32, cols: u32, lo: f32, hi: f32,
    weight: f32, noise_clip: f32, seed: u32, stream: u32,
    counter_slot: u32, _p0: u32, _p1: u32, _p2: u32,
}
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> counters: array<u32>;
@group(0) @binding(2) var<storage, read> mu: array<f32>;
@group(0) @binding(3) var<storage, read> log_sigma: array<f32>;
@group(0) @binding(4) var<storage, read_write> dmu: array<f32>;
@group(0) @binding(5) var<storage, read_write> dlog_sigma: array<f32>;
@group(0) @binding(6) var<storage, read_write> loss: array<f32>;
@group(0) @binding(7) var<storage, read_write> z: array<f32>;
@group(0) @binding(8) var<storage, read_write> eps: array<f32>;

var<workgroup> partial: array<f32, {{WG}}>;

@compute @workgroup_size({{WG}})
fn main(@builtin(local_invocation_index) lid: u32) {
    let len = params.rows * params.cols;
    let scale = params.weight / f32(params.rows);
    let counter = counters[params.counter_slot];
    var acc = 0.0;
    for (var i = lid; i < len; i += {{WG}}u) {
        let m = mu[i];
        let raw = log_sigma[i];
        let kl = kl_element(m, raw, params.lo, params.hi, scale);
        acc += kl.term;
        dmu[i] = kl.dmu;
        dlog_sigma[i] = kl.dlog_sigma;
        let e = clamp(rng_normal(params.seed, params.stream, counter, i), -params.noise_clip, params.noise_clip);
        eps[i] = e;
        z[i] = m + exp(clamp(raw, params.lo, params.hi)) * e;
    }
    partial[lid] = acc;
    workgroupBarrier();
    for (var stride = {{WG}}u / 2u; stride > 0u; stride /= 2u) {
        if (lid < stride) { partial[lid] += partial[lid + stride]; }
        workgroupBarrier();
    }
    if (lid == 0u) { loss[0] = scale * partial[0]; }
}
