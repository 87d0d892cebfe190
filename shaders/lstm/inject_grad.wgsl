// The backward of select_last at step t, one invocation per (row b, unit k):
//   v = (t == last(lengths[b])) ? d_out[b, k] : 0
//   dh[b, k] = v, or dh[b, k] += v with accumulate
// so the output's gradient enters each row at its own last step (see
// common/lstm_lengths.wgsl for last_step).
#include "common/index.wgsl"
#include "common/lstm_lengths.wgsl"

@group(0) @binding(1) var<storage, read> d_out: array<f32>;
@group(0) @binding(2) var<storage, read> lengths: array<u32>;
@group(0) @binding(3) var<storage, read_write> dh: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let idx = linear_index(gid, groups);
    if (idx >= params.batch * params.hidden) { return; }
    let b = idx / params.hidden;
    var v = 0.0;
    if (last_step(lengths[b]) == params.t) { v = d_out[idx]; }
    if (params.accumulate != 0u) { dh[idx] = dh[idx] + v; } else { dh[idx] = v; }
}
