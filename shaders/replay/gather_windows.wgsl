// A batch of trajectory windows gathered from the device-resident replay:
// the store is a ring of `ring` steps of `features` values ([s, a] per step);
// window b starts at ring position starts[b] and has lengths[b] valid steps
// (zero past its episode's end). One invocation per window value:
//   windows[b, j, f]  = j < lengths[b] ? steps[(starts[b] + j) % ring, f] : 0
//   conditions[b, f]  = windows[b, 0, f]       (the window's first (s, a))
//   states[b, f]      = windows[b, 0, f], f < obs
#include "common/index.wgsl"

struct Params { batch: u32, window: u32, features: u32, obs: u32, ring: u32, _p0: u32, _p1: u32, _p2: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> steps: array<f32>;
@group(0) @binding(2) var<storage, read> starts: array<u32>;
@group(0) @binding(3) var<storage, read> lengths: array<u32>;
@group(0) @binding(4) var<storage, read_write> windows: array<f32>;
@group(0) @binding(5) var<storage, read_write> conditions: array<f32>;
@group(0) @binding(6) var<storage, read_write> states: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    let per_window = params.window * params.features;
    if (i >= params.batch * per_window) { return; }
    let b = i / per_window;
    let r = i % per_window;
    let j = r / params.features;
    let f = r % params.features;
    var value = 0.0;
    if (j < lengths[b]) {
        value = steps[((starts[b] + j) % params.ring) * params.features + f];
    }
    windows[i] = value;
    if (j == 0u) {
        conditions[b * params.features + f] = value;
        if (f < params.obs) { states[b * params.obs + f] = value; }
    }
}
