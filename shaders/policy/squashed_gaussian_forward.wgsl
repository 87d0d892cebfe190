// SAC's tanh-squashed Gaussian policy head, one invocation per row:
//   head = [mu | log_std] as [rows, 2 cols];  l = clamp(log_std, lo, hi)
//   eps = N(0, 1) from the counter-based RNG (0 when params.sample == 0: the mean action)
//   u = mu + exp(l) eps;  action = tanh(u)
//   logp[row] = sum_j -0.5 eps^2 - l - 0.5 ln(2 pi) - ln(1 - tanh(u)^2)
// with ln(1 - tanh(u)^2) = 2 (ln 2 - |u| - softplus(-2 |u|)), exact where
// 1 - action^2 rounds to 0 in f32. u is clamped to +-20 before tanh only
// (tanh(20) is 1 in f32), so no backend's tanh overflows. eps is kept for
// the backward pass.
#include "common/rng.wgsl"
#include "common/index.wgsl"

struct Params { rows: u32, cols: u32, lo: f32, hi: f32, seed: u32, stream: u32, counter_slot: u32, sample: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> counters: array<u32>;
@group(0) @binding(2) var<storage, read> head: array<f32>;
@group(0) @binding(3) var<storage, read_write> action: array<f32>;
@group(0) @binding(4) var<storage, read_write> eps: array<f32>;
@group(0) @binding(5) var<storage, read_write> logp: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let row = linear_index(gid, groups);
    if (row >= params.rows) { return; }
    let counter = counters[params.counter_slot];
    var total = 0.0;
    for (var j = 0u; j < params.cols; j++) {
        let i = row * params.cols + j;
        let mu = head[row * 2u * params.cols + j];
        let l = clamp(head[row * 2u * params.cols + params.cols + j], params.lo, params.hi);
        var e = 0.0;
        if (params.sample != 0u) { e = rng_normal(params.seed, params.stream, counter, i); }
        let u = mu + exp(l) * e;
        let a = tanh(clamp(u, -20.0, 20.0));
        eps[i] = e;
        action[i] = a;
        let au = abs(u);
        let log_one_minus_a2 = 2.0 * (0.6931471805599453 - au - log(1.0 + exp(-2.0 * au)));
        total += -0.5 * e * e - l - 0.9189385332046727 - log_one_minus_a2;
    }
    logp[row] = total;
}
