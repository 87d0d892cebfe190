// conv_bank_forward (same inputs, outputs and result) shaped for a GPU:
//   y[b, f] = max_t relu(bias[f] + <w_f, x[b, t..t+h_f, :]>),  t in [0, T - h_f]
//   argmax[b, f] = the first t attaining the maximum.
// One workgroup per (window b, group of up to 5 filters of one height). A
// position's 5 dot products of span = h * F weights are split into parts of
// at most CHUNK weights (at most WG parts), one invocation per (position,
// part): per weight index one window load feeds 5 FMAs, so an invocation
// does at most 5 * CHUNK = 960 of them per round. Positions go in rounds of
// WG / parts (one round on the paper's bank); after each, the first part's
// invocation adds its position's parts in order and keeps the best so far.
// The window is staged in workgroup memory when it fits (T * F <= STAGE
// floats), else read from the storage buffer. The max-pool is a workgroup
// reduction that keeps the first maximum: (value, t) pairs combine to the
// larger value, and on a tie to the smaller t. Every position adds its parts
// in the same order, so equal windows give equal sums.
#include "common/conv_forward_groups.wgsl"

const WG: u32 = 256u;
const FILTERS: u32 = 5u;
const STAGE: u32 = 2048u;
// Weights per filter in one invocation's part of a position's dot products.
const CHUNK: u32 = 192u;
// Positions past the window: lose every tie to a real one.
const NO_POSITION: u32 = 0xffffffffu;

var<workgroup> window: array<f32, STAGE>;
var<workgroup> partial: array<f32, 1280>;    // FILTERS * WG: each invocation's part, filter-major
var<workgroup> best_value: array<f32, 1280>; // FILTERS * WG
var<workgroup> best_at: array<u32, 1280>;

// Whether (value, at) replaces (best, best_at) as the first maximum.
fn better(value: f32, at: u32, best: f32, best_at: u32) -> bool {
    return value > best || (value == best && at < best_at);
}

@compute @workgroup_size(256)
fn main(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) num_groups: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let item = wid.x + wid.y * num_groups.x;
    if (item >= params.batch * params.groups) { return; }
    let it = group_item(item);
    let b = it.b; let f0 = it.f0; let count = it.count; let span = it.span; let positions = it.positions;
    let fs = params.features;
    let x_base = it.x_base;
    let w0 = it.w[0]; let w1 = it.w[1]; let w2 = it.w[2]; let w3 = it.w[3]; let w4 = it.w[4];

    let staged = params.time * fs <= STAGE;
    if (staged) {
        for (var i = lid; i < params.time * fs; i += WG) {
            window[i] = x[x_base + i];
        }
    }
    workgroupBarrier();

    let parts = clamp((span + CHUNK - 1u) / CHUNK, 1u, WG);
    let len = (span + parts - 1u) / parts;
    let per_round = WG / parts;
    let rounds = (positions + per_round - 1u) / per_round;
    let part = lid % parts;
    let slot = lid / parts;
    var best = array<f32, 5>(-3.4028235e38, -3.4028235e38, -3.4028235e38, -3.4028235e38, -3.4028235e38);
    var at = array<u32, 5>(NO_POSITION, NO_POSITION, NO_POSITION, NO_POSITION, NO_POSITION);
    for (var round = 0u; round < rounds; round++) {
        let t = round * per_round + slot;
        let mine = slot < per_round && t < positions;
        var z0 = 0.0; var z1 = 0.0; var z2 = 0.0; var z3 = 0.0; var z4 = 0.0;
        if (mine) {
            let j0 = part * len;
            let j1 = min(span, j0 + len);
            let start = t * fs;
            for (var j = j0; j < j1; j++) {
                var xv: f32;
                if (staged) { xv = window[start + j]; } else { xv = x[x_base + start + j]; }
                z0 += w[w0 + j] * xv;
                z1 += w[w1 + j] * xv;
                z2 += w[w2 + j] * xv;
                z3 += w[w3 + j] * xv;
                z4 += w[w4 + j] * xv;
            }
        }
        partial[lid] = z0;
        partial[WG + lid] = z1;
        partial[2u * WG + lid] = z2;
        partial[3u * WG + lid] = z3;
        partial[4u * WG + lid] = z4;
        workgroupBarrier();
        if (mine && part == 0u) {
            for (var f = 0u; f < FILTERS; f++) {
                var z = 0.0;
                for (var c = 0u; c < parts; c++) {
                    z += partial[f * WG + lid + c];
                }
                if (z > best[f]) { best[f] = z; at[f] = t; }
            }
        }
        workgroupBarrier();
    }
    for (var f = 0u; f < FILTERS; f++) {
        best_value[f * WG + lid] = best[f];
        best_at[f * WG + lid] = at[f];
    }
    workgroupBarrier();
    for (var stride = WG / 2u; stride > 0u; stride /= 2u) {
        if (lid < stride) {
            for (var f = 0u; f < FILTERS; f++) {
                let mine = f * WG + lid;
                let other = mine + stride;
                if (better(best_value[other], best_at[other], best_value[mine], best_at[mine])) {
                    best_value[mine] = best_value[other];
                    best_at[mine] = best_at[other];
                }
            }
        }
        workgroupBarrier();
    }
    if (lid < count) {
        store(b, f0 + lid, best_value[lid * WG], best_at[lid * WG]);
    }
}
