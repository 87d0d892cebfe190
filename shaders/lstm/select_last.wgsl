// The hidden state at each row's true last step, one invocation per (row b, unit k):
//   out[b, k] = h_all[last(lengths[b]) * stride + b * hidden + k]
// h_all holds every step's hidden state, step t's [batch, hidden] at t * stride. A row's
// window has lengths[b] valid steps of `window` (zero padding after); last()
// is common/lstm_lengths.wgsl's last_step.
#include "common/index.wgsl"
#include "common/lstm_lengths.wgsl"

@group(0) @binding(1) var<storage, read> h_all: array<f32>;
@group(0) @binding(2) var<storage, read> lengths: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let idx = linear_index(gid, groups);
    let n = params.batch * params.hidden;
    if (idx >= n) { return; }
    let b = idx / params.hidden;
    out[idx] = h_all[last_step(lengths[b]) * params.stride + idx];
}
