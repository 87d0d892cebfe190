// dZ = dY * act'(Z) written from the activation's *output* Y (all four
// activations here have derivatives expressible in Y):
//   ReLU y > 0; tanh 1 - y^2; sigmoid y (1 - y); identity 1.
#include "common/index.wgsl"

struct Params { len: u32, act: u32, _p0: u32, _p1: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> y: array<f32>;
@group(0) @binding(2) var<storage, read> dy: array<f32>;
@group(0) @binding(3) var<storage, read_write> dz: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.len) { return; }
    let out = y[i];
    var d = 1.0;
    switch params.act {
        case 1u: { d = select(0.0, 1.0, out > 0.0); }
        case 2u: { d = 1.0 - out * out; }
        case 3u: { d = out * (1.0 - out); }
        default: {}
    }
    dz[i] = dy[i] * d;
}
