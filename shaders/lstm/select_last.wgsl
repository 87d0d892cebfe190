// The hidden state at each row's true last step, one invocation per (row b, unit k):
//   out[b, k] = h_all[last(lengths[b]) * stride + b * hidden + k]
// h_all holds every step's hidden state, step t's [batch, hidden] at t * stride. A row's
// window has lengths[b] valid steps of `window` (zero padding after); the
// sequence covers the window in `steps` equal parts, so its last valid step
// is ceil(lengths[b] * steps / window) - 1, at least 0.
#include "common/index.wgsl"

struct Params { batch: u32, hidden: u32, steps: u32, window: u32, t: u32, accumulate: u32, stride: u32, _p0: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> h_all: array<f32>;
@group(0) @binding(2) var<storage, read> lengths: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

fn last_step(len: u32) -> u32 {
    let covered = (len * params.steps + params.window - 1u) / params.window;
    return clamp(covered, 1u, params.steps) - 1u;
}

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let idx = linear_index(gid, groups);
    let n = params.batch * params.hidden;
    if (idx >= n) { return; }
    let b = idx / params.hidden;
    out[idx] = h_all[last_step(lengths[b]) * params.stride + idx];
}
