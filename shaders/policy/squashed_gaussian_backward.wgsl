// Gradient of a loss L(action, logp) of the squashed Gaussian head (see the
// forward kernel) w.r.t. head = [mu | log_std], one invocation per element:
//   g_u   = daction (1 - a^2) + dlogp[row] 2 a      (d/du of -ln(1 - tanh(u)^2) is 2 tanh(u))
//   dmu   = g_u
//   dlstd = (g_u exp(l) eps - dlogp[row]) where log_std is inside [lo, hi], else 0
struct Params { rows: u32, cols: u32, lo: f32, hi: f32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> head: array<f32>;
@group(0) @binding(2) var<storage, read> eps: array<f32>;
@group(0) @binding(3) var<storage, read> action: array<f32>;
@group(0) @binding(4) var<storage, read> daction: array<f32>;
@group(0) @binding(5) var<storage, read> dlogp: array<f32>;
@group(0) @binding(6) var<storage, read_write> dhead: array<f32>;
#include "common/index.wgsl"

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.rows * params.cols) { return; }
    let row = i / params.cols;
    let j = i % params.cols;
    let a = action[i];
    let one_minus = 1.0 - a * a;
    let gl = dlogp[row];
    let gu = daction[i] * one_minus + gl * 2.0 * a;
    let raw_l = head[row * 2u * params.cols + params.cols + j];
    var dl = 0.0;
    if (raw_l >= params.lo && raw_l <= params.hi) { dl = gu * exp(raw_l) * eps[i] - gl; }
    dhead[row * 2u * params.cols + j] = gu;
    dhead[row * 2u * params.cols + params.cols + j] = dl;
}
