// Gradients of L(logp) for the Gaussian log-density (see gaussian_log_prob),
// one invocation per element; the log-std gradient is left per row, for
// reduce/sum_rows to total over the batch:
//   z = (action - mu) / sigma_j
//   dmu[i]      = dlogp[row] z / sigma_j
//   dlog_std[i] = dlogp[row] (z^2 - 1)
#include "common/index.wgsl"

struct Params { rows: u32, cols: u32, _p0: u32, _p1: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> mu: array<f32>;
@group(0) @binding(2) var<storage, read> log_std: array<f32>;
@group(0) @binding(3) var<storage, read> action: array<f32>;
@group(0) @binding(4) var<storage, read> dlogp: array<f32>;
@group(0) @binding(5) var<storage, read_write> dmu: array<f32>;
@group(0) @binding(6) var<storage, read_write> dlog_std_rows: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.rows * params.cols) { return; }
    let row = i / params.cols;
    let j = i % params.cols;
    let inv_sigma = exp(-log_std[j]);
    let z = (action[i] - mu[i]) * inv_sigma;
    dmu[i] = dlogp[row] * z * inv_sigma;
    dlog_std_rows[i] = dlogp[row] * (z * z - 1.0);
}
