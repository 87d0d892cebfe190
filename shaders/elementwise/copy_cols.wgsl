// Copies a block of columns between two row-major matrices:
//   dst[r, dst_offset + c] (+)= src[r, src_offset + c],  r < rows, c < cols.
// Concatenation along features is one copy per part; splitting (the backward
// of concatenation) is the same copy the other way, accumulating if asked.
#include "common/index.wgsl"

struct Params { rows: u32, cols: u32, src_stride: u32, src_offset: u32, dst_stride: u32, dst_offset: u32, accumulate: u32, _p0: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.rows * params.cols) { return; }
    let r = i / params.cols;
    let c = i % params.cols;
    let d = r * params.dst_stride + params.dst_offset + c;
    var value = src[r * params.src_stride + params.src_offset + c];
    if (params.accumulate != 0u) { value += dst[d]; }
    dst[d] = value;
}
