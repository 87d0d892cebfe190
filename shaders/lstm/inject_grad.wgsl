// The backward of select_last at step t, one invocation per (row b, unit k):
//   v = (t == last(lengths[b])) ? d_out[b, k] : 0
//   dh[b, k] = v, or dh[b, k] += v with accumulate
// so the output's gradient enters each row at its own last step (see
// select_last for last()).
#include "common/index.wgsl"

struct Params { batch: u32, hidden: u32, steps: u32, window: u32, t: u32, accumulate: u32, stride: u32, _p0: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> d_out: array<f32>;
@group(0) @binding(2) var<storage, read> lengths: array<u32>;
@group(0) @binding(3) var<storage, read_write> dh: array<f32>;

fn last_step(len: u32) -> u32 {
    let covered = (len * params.steps + params.window - 1u) / params.window;
    return clamp(covered, 1u, params.steps) - 1u;
}

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let idx = linear_index(gid, groups);
    if (idx >= params.batch * params.hidden) { return; }
    let b = idx / params.hidden;
    var v = 0.0;
    if (last_step(lengths[b]) == params.t) { v = d_out[idx]; }
    if (params.accumulate != 0u) { dh[idx] = dh[idx] + v; } else { dh[idx] = v; }
}
