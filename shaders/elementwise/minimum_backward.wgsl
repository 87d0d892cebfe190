// Gradient of out = min(a, b): the smaller input takes dout (a on ties, as
// elementwise/minimum picks), the other gets 0.
#include "common/index.wgsl"

struct Params { len: u32, _p0: u32, _p1: u32, _p2: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> dout: array<f32>;
@group(0) @binding(4) var<storage, read_write> da: array<f32>;
@group(0) @binding(5) var<storage, read_write> db: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.len) { return; }
    if (a[i] <= b[i]) {
        da[i] = dout[i];
        db[i] = 0.0;
    } else {
        da[i] = 0.0;
        db[i] = dout[i];
    }
}
