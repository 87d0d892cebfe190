// Fills `out` with counter-based random numbers (kind 0: uniform [0,1), 1: normal),
// the counter read from the GPU-resident counters buffer so a recorded step
// draws fresh numbers each time it is replayed.
#include "common/rng.wgsl"
#include "common/index.wgsl"

struct Params { len: u32, kind: u32, seed: u32, stream: u32, counter_slot: u32, _p0: u32, _p1: u32, _p2: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> counters: array<u32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.len) { return; }
    let counter = counters[params.counter_slot];
    if (params.kind == 0u) {
        out[i] = rng_uniform(params.seed, params.stream, counter, i);
    } else {
        out[i] = rng_normal(params.seed, params.stream, counter, i);
    }
}
