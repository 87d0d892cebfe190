// linear/matmul (see matmul.wgsl for the contract) for shapes whose
// contiguous dimensions are multiples of 4: A and B are read as vec4s, a
// quarter of the storage loads of the scalar kernel (on lavapipe each load
// costs about as much as the arithmetic it feeds). Same 4 x 4 register tile.
//   NN (dense forward, k and n multiples of 4): per 4 steps of k, 4 rows of A
//       and 4 rows of B as vec4s, 64 FMAs for 8 loads;
//   TN (weight gradient, m and n multiples of 4): per step of k, 4 rows of A
//       (contiguous in A^T) and 4 columns of B as two vec4s;
//   NT (input gradient, k a multiple of 4): per 4 steps of k, 4 rows of A and
//       4 columns of B^T as vec4s.
// The host picks this kernel only for those shapes (`matmul_vec4_fits`).
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> a: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

#include "common/matmul_epilogue.wgsl"

const TRANS_A: bool = {{TRANS_A}};
const TRANS_B: bool = {{TRANS_B}};

@compute @workgroup_size({{TILE_X}}, {{TILE_Y}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * 4u;
    let col0 = gid.x * 4u;
    if (row0 >= params.m || col0 >= params.n) { return; }
    let last_row = params.m - 1u;
    let last_col = params.n - 1u;
    let r = vec4<u32>(min(row0, last_row), min(row0 + 1u, last_row), min(row0 + 2u, last_row), min(row0 + 3u, last_row));
    let cc = vec4<u32>(min(col0, last_col), min(col0 + 1u, last_col), min(col0 + 2u, last_col), min(col0 + 3u, last_col));
    let k4 = params.k / 4u;
    let n4 = params.n / 4u;
    let m4 = params.m / 4u;

    var acc = array<vec4<f32>, 4>(vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0));
    if (!TRANS_A && !TRANS_B) {
        for (var q = 0u; q < k4; q++) {
            let b0 = b[(4u * q) * n4 + col0 / 4u];
            let b1 = b[(4u * q + 1u) * n4 + col0 / 4u];
            let b2 = b[(4u * q + 2u) * n4 + col0 / 4u];
            let b3 = b[(4u * q + 3u) * n4 + col0 / 4u];
            for (var i = 0u; i < 4u; i++) {
                let av = a[r[i] * k4 + q];
                acc[i] += av.x * b0 + av.y * b1 + av.z * b2 + av.w * b3;
            }
        }
    } else if (TRANS_A && !TRANS_B) {
        for (var kk = 0u; kk < params.k; kk++) {
            let av = a[kk * m4 + row0 / 4u];
            let bv = b[kk * n4 + col0 / 4u];
            acc[0] += av.x * bv;
            acc[1] += av.y * bv;
            acc[2] += av.z * bv;
            acc[3] += av.w * bv;
        }
    } else {
        for (var q = 0u; q < k4; q++) {
            let bc = array<vec4<f32>, 4>(b[cc.x * k4 + q], b[cc.y * k4 + q], b[cc.z * k4 + q], b[cc.w * k4 + q]);
            for (var i = 0u; i < 4u; i++) {
                let av = a[r[i] * k4 + q];
                acc[i] += vec4<f32>(dot(av, bc[0]), dot(av, bc[1]), dot(av, bc[2]), dot(av, bc[3]));
            }
        }
    }

    store_tile(row0, col0, cc, acc);
}
