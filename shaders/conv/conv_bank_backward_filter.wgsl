// Weight and bias gradients of conv_bank_forward. The gradient reaches each
// filter only at its arg-max position, and only where the pooled output is
// positive (ReLU):  g[b, f] = dy[b, f] * (y[b, f] > 0)
//   dw_f[j] = sum_b g[b, f] * x[b, argmax[b, f] * F + j]   (j < h_f * F)
//   dbias[f] = sum_b g[b, f]
// One invocation per weight (its filter found by binary search in the offset
// table), then one per bias; each sums over the batch in order (deterministic).
#include "common/index.wgsl"

struct Params { batch: u32, time: u32, features: u32, filters: u32, weights: u32, _p0: u32, _p1: u32, _p2: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> y: array<f32>;
@group(0) @binding(3) var<storage, read> dy: array<f32>;
@group(0) @binding(4) var<storage, read> argmax: array<u32>;
@group(0) @binding(5) var<storage, read> table: array<vec2<u32>>;
@group(0) @binding(6) var<storage, read_write> dw: array<f32>;
@group(0) @binding(7) var<storage, read_write> dbias: array<f32>;

fn gated(b: u32, f: u32) -> f32 {
    let i = b * params.filters + f;
    return select(0.0, dy[i], y[i] > 0.0);
}

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let idx = linear_index(gid, groups);
    if (idx < params.weights) {
        // Last filter whose offset is <= idx.
        var lo = 0u;
        var hi = params.filters;
        while (hi - lo > 1u) {
            let mid = (lo + hi) / 2u;
            if (table[mid].y <= idx) { lo = mid; } else { hi = mid; }
        }
        let f = lo;
        let j = idx - table[f].y;
        var acc = 0.0;
        for (var b = 0u; b < params.batch; b++) {
            let g = gated(b, f);
            let t = argmax[b * params.filters + f];
            acc += g * x[(b * params.time + t) * params.features + j];
        }
        dw[idx] = acc;
    } else if (idx < params.weights + params.filters) {
        let f = idx - params.weights;
        var acc = 0.0;
        for (var b = 0u; b < params.batch; b++) {
            acc += gated(b, f);
        }
        dbias[f] = acc;
    }
}
