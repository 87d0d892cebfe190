// Log-density of actions under a diagonal Gaussian with a state-independent
// log-std (PPO's and A2C's policy), one invocation per row:
//   logp[row] = sum_j -0.5 ((action - mu) / sigma_j)^2 - log_std_j - 0.5 ln(2 pi)
// mu and action are [rows, cols], log_std is [cols].
#include "common/index.wgsl"

struct Params { rows: u32, cols: u32, _p0: u32, _p1: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> mu: array<f32>;
@group(0) @binding(2) var<storage, read> log_std: array<f32>;
@group(0) @binding(3) var<storage, read> action: array<f32>;
@group(0) @binding(4) var<storage, read_write> logp: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let row = linear_index(gid, groups);
    if (row >= params.rows) { return; }
    var total = 0.0;
    for (var j = 0u; j < params.cols; j++) {
        let i = row * params.cols + j;
        let z = (action[i] - mu[i]) * exp(-log_std[j]);
        total += -0.5 * z * z - log_std[j] - 0.9189385332046727;
    }
    logp[row] = total;
}
