// C[M, N] = act(op(A)[M, K] * op(B)[K, N] + bias[N]) (+ C if accumulate), row-major.
// op() is a transpose fixed at compile time (TRANS_A / TRANS_B placeholders):
//   dense forward      Y  = X W         (A = X [B, in],  B = W [in, out])
//   input gradient     dX = dZ W^T      (TRANS_B)
//   weight gradient    dW = X^T dZ      (TRANS_A)
// Register-blocked: each invocation computes a 4 x 4 tile of C held in
// registers, so every loaded value is used four times. Loads past the edge are
// clamped to the last row/column (no branches in the inner loop) and the
// matching stores are skipped.
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

#include "common/matmul_epilogue.wgsl"

const TRANS_A: bool = {{TRANS_A}};
const TRANS_B: bool = {{TRANS_B}};

fn load_a(row: u32, kk: u32) -> f32 {
    if (TRANS_A) { return a[kk * params.m + row]; }
    return a[row * params.k + kk];
}

fn load_b(kk: u32, col: u32) -> f32 {
    if (TRANS_B) { return b[col * params.k + kk]; }
    return b[kk * params.n + col];
}

@compute @workgroup_size({{TILE_X}}, {{TILE_Y}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * 4u;
    let col0 = gid.x * 4u;
    if (row0 >= params.m || col0 >= params.n) { return; }
    let last_row = params.m - 1u;
    let last_col = params.n - 1u;
    let r = vec4<u32>(min(row0, last_row), min(row0 + 1u, last_row), min(row0 + 2u, last_row), min(row0 + 3u, last_row));
    let cc = vec4<u32>(min(col0, last_col), min(col0 + 1u, last_col), min(col0 + 2u, last_col), min(col0 + 3u, last_col));

    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var kk = 0u; kk < params.k; kk++) {
        let bv = vec4<f32>(load_b(kk, cc.x), load_b(kk, cc.y), load_b(kk, cc.z), load_b(kk, cc.w));
        acc0 += load_a(r.x, kk) * bv;
        acc1 += load_a(r.y, kk) * bv;
        acc2 += load_a(r.z, kk) * bv;
        acc3 += load_a(r.w, kk) * bv;
    }

    store_tile(row0, col0, cc, array<vec4<f32>, 4>(acc0, acc1, acc2, acc3));
}
