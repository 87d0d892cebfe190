// conv_bank_forward (same inputs, outputs and result) shaped for a GPU:
//   y[b, f] = max_t relu(bias[f] + <w_f, x[b, t..t+h_f, :]>),  t in [0, T - h_f]
//   argmax[b, f] = the first t attaining the maximum.
// One workgroup per (window b, group of up to 5 filters of one height), one
// invocation per time step t (and t + WG, ... past WG positions), each
// computing the 5 filters' dot products at t: per weight index, one window
// load feeds 5 FMAs. The window is staged in workgroup memory when it fits
// (T * F <= STAGE floats), else read from the storage buffer. The max-pool
// is a workgroup reduction that keeps the first maximum: (value, t) pairs
// combine to the larger value, and on a tie to the smaller t.
// The most work one invocation does is 5 * h * F FMAs per position it owns,
// against 5 * (T - h + 1) * h * F in conv_bank_forward.wgsl.
#include "common/conv_forward_groups.wgsl"

const WG: u32 = 64u;
const FILTERS: u32 = 5u;
const STAGE: u32 = 2048u;
// Positions past the window: lose every tie to a real one.
const NO_POSITION: u32 = 0xffffffffu;

var<workgroup> window: array<f32, STAGE>;
var<workgroup> best_value: array<f32, 320>; // FILTERS * WG
var<workgroup> best_at: array<u32, 320>;

// Whether (value, at) replaces (best, best_at) as the first maximum.
fn better(value: f32, at: u32, best: f32, best_at: u32) -> bool {
    return value > best || (value == best && at < best_at);
}

@compute @workgroup_size(64)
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

    var best = array<f32, 5>(-3.4028235e38, -3.4028235e38, -3.4028235e38, -3.4028235e38, -3.4028235e38);
    var at = array<u32, 5>(NO_POSITION, NO_POSITION, NO_POSITION, NO_POSITION, NO_POSITION);
    for (var t = lid; t < positions; t += WG) {
        var z0 = 0.0; var z1 = 0.0; var z2 = 0.0; var z3 = 0.0; var z4 = 0.0;
        let start = t * fs;
        if (staged) {
            for (var j = 0u; j < span; j++) {
                let xv = window[start + j];
                z0 += w[w0 + j] * xv;
                z1 += w[w1 + j] * xv;
                z2 += w[w2 + j] * xv;
                z3 += w[w3 + j] * xv;
                z4 += w[w4 + j] * xv;
            }
        } else {
            for (var j = 0u; j < span; j++) {
                let xv = x[x_base + start + j];
                z0 += w[w0 + j] * xv;
                z1 += w[w1 + j] * xv;
                z2 += w[w2 + j] * xv;
                z3 += w[w3 + j] * xv;
                z4 += w[w4 + j] * xv;
            }
        }
        let z = array<f32, 5>(z0, z1, z2, z3, z4);
        for (var f = 0u; f < FILTERS; f++) {
            if (z[f] > best[f]) { best[f] = z[f]; at[f] = t; }
        }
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
