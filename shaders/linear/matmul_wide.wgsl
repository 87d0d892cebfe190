// linear/matmul (see matmul.wgsl for the contract), dense-forward layout only
// (neither operand transposed; k and n multiples of 4), with an 8 x 8 register
// tile per invocation for large outputs. On a CPU adapter (lavapipe) every
// storage load whose address differs between invocations costs one memory
// access per SIMD lane, so the loads per FMA decide the speed: per 4 steps of
// k this kernel reads 8 vec4s of A and 8 of B for 256 FMAs, a quarter load per
// FMA, against a half for the 4 x 4 tile of matmul_vec4 (about 1.5x faster at
// 1024^3 on llvmpipe). Small outputs keep the 4 x 4 kernel: a 64 x 200 output
// is only 200 invocations here, too few to fill the workgroups.
// The 16 accumulators are plain variables, not an array: lavapipe keeps
// indexed arrays in per-lane scratch memory, which made that version 3x slower.
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> a: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

#include "common/matmul_epilogue.wgsl"

// The (clamped) columns of the 4-column strip starting at col0.
fn strip_cols(col0: u32) -> vec4<u32> {
    return min(vec4<u32>(col0) + vec4<u32>(0u, 1u, 2u, 3u), vec4<u32>(params.n - 1u));
}

@compute @workgroup_size({{TILE_X}}, {{TILE_Y}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * 8u;
    let col0 = gid.x * 8u;
    let last_row = params.m - 1u;
    let k4 = params.k / 4u;
    let n4 = params.n / 4u;
    // Loads past the edges are clamped to the last row / column (no branches
    // in the loop); store_tile skips their stores.
    let a_row0 = min(row0, last_row) * k4;
    let a_row1 = min(row0 + 1u, last_row) * k4;
    let a_row2 = min(row0 + 2u, last_row) * k4;
    let a_row3 = min(row0 + 3u, last_row) * k4;
    let a_row4 = min(row0 + 4u, last_row) * k4;
    let a_row5 = min(row0 + 5u, last_row) * k4;
    let a_row6 = min(row0 + 6u, last_row) * k4;
    let a_row7 = min(row0 + 7u, last_row) * k4;
    let b_col0 = min(col0 / 4u, n4 - 1u);
    let b_col1 = min(col0 / 4u + 1u, n4 - 1u);
    // acc<row>_<strip>: rows row0 + row, columns col0 + 4 * strip .. + 3.
    var acc0_0 = vec4<f32>(0.0); var acc0_1 = vec4<f32>(0.0);
    var acc1_0 = vec4<f32>(0.0); var acc1_1 = vec4<f32>(0.0);
    var acc2_0 = vec4<f32>(0.0); var acc2_1 = vec4<f32>(0.0);
    var acc3_0 = vec4<f32>(0.0); var acc3_1 = vec4<f32>(0.0);
    var acc4_0 = vec4<f32>(0.0); var acc4_1 = vec4<f32>(0.0);
    var acc5_0 = vec4<f32>(0.0); var acc5_1 = vec4<f32>(0.0);
    var acc6_0 = vec4<f32>(0.0); var acc6_1 = vec4<f32>(0.0);
    var acc7_0 = vec4<f32>(0.0); var acc7_1 = vec4<f32>(0.0);
    for (var q = 0u; q < k4; q++) {
        // Rows 4q .. 4q + 3 of B, both strips.
        let b0_0 = b[4u * q * n4 + b_col0]; let b0_1 = b[4u * q * n4 + b_col1];
        let b1_0 = b[(4u * q + 1u) * n4 + b_col0]; let b1_1 = b[(4u * q + 1u) * n4 + b_col1];
        let b2_0 = b[(4u * q + 2u) * n4 + b_col0]; let b2_1 = b[(4u * q + 2u) * n4 + b_col1];
        let b3_0 = b[(4u * q + 3u) * n4 + b_col0]; let b3_1 = b[(4u * q + 3u) * n4 + b_col1];
        let a0 = a[a_row0 + q];
        acc0_0 += a0.x * b0_0 + a0.y * b1_0 + a0.z * b2_0 + a0.w * b3_0;
        acc0_1 += a0.x * b0_1 + a0.y * b1_1 + a0.z * b2_1 + a0.w * b3_1;
        let a1 = a[a_row1 + q];
        acc1_0 += a1.x * b0_0 + a1.y * b1_0 + a1.z * b2_0 + a1.w * b3_0;
        acc1_1 += a1.x * b0_1 + a1.y * b1_1 + a1.z * b2_1 + a1.w * b3_1;
        let a2 = a[a_row2 + q];
        acc2_0 += a2.x * b0_0 + a2.y * b1_0 + a2.z * b2_0 + a2.w * b3_0;
        acc2_1 += a2.x * b0_1 + a2.y * b1_1 + a2.z * b2_1 + a2.w * b3_1;
        let a3 = a[a_row3 + q];
        acc3_0 += a3.x * b0_0 + a3.y * b1_0 + a3.z * b2_0 + a3.w * b3_0;
        acc3_1 += a3.x * b0_1 + a3.y * b1_1 + a3.z * b2_1 + a3.w * b3_1;
        let a4 = a[a_row4 + q];
        acc4_0 += a4.x * b0_0 + a4.y * b1_0 + a4.z * b2_0 + a4.w * b3_0;
        acc4_1 += a4.x * b0_1 + a4.y * b1_1 + a4.z * b2_1 + a4.w * b3_1;
        let a5 = a[a_row5 + q];
        acc5_0 += a5.x * b0_0 + a5.y * b1_0 + a5.z * b2_0 + a5.w * b3_0;
        acc5_1 += a5.x * b0_1 + a5.y * b1_1 + a5.z * b2_1 + a5.w * b3_1;
        let a6 = a[a_row6 + q];
        acc6_0 += a6.x * b0_0 + a6.y * b1_0 + a6.z * b2_0 + a6.w * b3_0;
        acc6_1 += a6.x * b0_1 + a6.y * b1_1 + a6.z * b2_1 + a6.w * b3_1;
        let a7 = a[a_row7 + q];
        acc7_0 += a7.x * b0_0 + a7.y * b1_0 + a7.z * b2_0 + a7.w * b3_0;
        acc7_1 += a7.x * b0_1 + a7.y * b1_1 + a7.z * b2_1 + a7.w * b3_1;
    }
    store_tile(row0, col0, strip_cols(col0), array<vec4<f32>, 4>(acc0_0, acc1_0, acc2_0, acc3_0));
    store_tile(row0, col0 + 4u, strip_cols(col0 + 4u), array<vec4<f32>, 4>(acc0_1, acc1_1, acc2_1, acc3_1));
    store_tile(row0 + 4u, col0, strip_cols(col0), array<vec4<f32>, 4>(acc4_0, acc5_0, acc6_0, acc7_0));
    store_tile(row0 + 4u, col0 + 4u, strip_cols(col0 + 4u), array<vec4<f32>, 4>(acc4_1, acc5_1, acc6_1, acc7_1));
}
