// Up to four independent column copies (elementwise/copy_cols each) in one
// dispatch (see `nn::fusion`): invocation i belongs to the copy whose range
// of the flattened rows * cols holds it. Each copy's source and destination
// are bindings of their own; a dispatch of fewer copies binds its first
// copy's tensors in the unused slots.
// `shape` is elementwise/copy_cols's Params (first: a uniform's nested struct starts on 16 bytes).
struct Shape { rows: u32, cols: u32, src_stride: u32, src_offset: u32, dst_stride: u32, dst_offset: u32, accumulate: u32, _p0: u32 }
struct Copy { shape: Shape, first: u32, _p0: u32, _p1: u32, _p2: u32 }
struct Params { count: u32, total: u32, _p0: u32, _p1: u32, copies: array<Copy, 4> }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> src0: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst0: array<f32>;
@group(0) @binding(3) var<storage, read> src1: array<f32>;
@group(0) @binding(4) var<storage, read_write> dst1: array<f32>;
@group(0) @binding(5) var<storage, read> src2: array<f32>;
@group(0) @binding(6) var<storage, read_write> dst2: array<f32>;
@group(0) @binding(7) var<storage, read> src3: array<f32>;
@group(0) @binding(8) var<storage, read_write> dst3: array<f32>;

#include "common/index.wgsl"
#include "common/copy_cols_slot.wgsl" K=0
#include "common/copy_cols_slot.wgsl" K=1
#include "common/copy_cols_slot.wgsl" K=2
#include "common/copy_cols_slot.wgsl" K=3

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
    switch k {
        case 0u: { copy_0(sh, r, c); }
        case 1u: { copy_1(sh, r, c); }
        case 2u: { copy_2(sh, r, c); }
        default: { copy_3(sh, r, c); }
    }
}
