// Inverted dropout: out[i] = x[i] * keep_i / (1 - rate), keep_i = uniform(i) >= rate,
// with the counter-based RNG keyed on (seed, stream, counters[slot], i). The
// backward pass is the same kernel applied to the output gradient with the
// same key, so the mask is recomputed, never stored.
#include "common/rng.wgsl"
#include "common/index.wgsl"

struct Params { len: u32, rate: f32, seed: u32, stream: u32, counter_slot: u32, _p0: u32, _p1: u32, _p2: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> counters: array<u32>;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.len) { return; }
    let u = rng_uniform(params.seed, params.stream, counters[params.counter_slot], i);
    out[i] = select(0.0, x[i] / (1.0 - params.rate), u >= params.rate);
}
