// Up to four independent column copies (elementwise/copy_cols each) in one
// dispatch (see `nn::fusion`): invocation i belongs to the copy whose range
// of the flattened rows * cols holds it. Tensors are offsets into one bound
// range of the arena.
// `shape` is elementwise/copy_cols's Params (first: a uniform's nested struct starts on 16 bytes).
struct Shape { rows: u32, cols: u32, src_stride: u32, src_offset: u32, dst_stride: u32, dst_offset: u32, accumulate: u32, _p0: u32 }
struct Copy { shape: Shape, src: u32, dst: u32, first: u32, _p0: u32 }
struct Params { count: u32, total: u32, _p0: u32, _p1: u32, copies: array<Copy, 4> }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> data: array<f32>;

#include "common/index.wgsl"

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.total) { return; }
    var k = 0u;
    for (var j = 1u; j < params.count; j++) {
        if (i >= params.copies[j].first) { k = j; }
    }
    let cp = params.copies[k];
    let sh = cp.shape;
    let e = i - cp.first;
    let r = e / sh.cols;
    let c = e % sh.cols;
    let d = cp.dst + r * sh.dst_stride + sh.dst_offset + c;
    var value = data[cp.src + r * sh.src_stride + sh.src_offset + c];
    if (sh.accumulate != 0u) { value += data[d]; }
    data[d] = value;
}
