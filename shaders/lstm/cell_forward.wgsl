// One time step t of an LSTM layer over a batch, one invocation per (row b, unit k):
//   z = pre_x[b, t] + hw[b]   (pre_x = x W_x + bias for every step, rows b * steps + t;
//                              hw = h_{t-1} W_h), gates in the order i, f, g, o
//   i = sigmoid(z_i), f = sigmoid(z_f + forget_bias), g = tanh(z_g), o = sigmoid(z_o)
//   c = f c_prev + i g;  h = o tanh(c)
// The four activations are kept for the backward pass.
#include "common/index.wgsl"

struct Params { batch: u32, hidden: u32, steps: u32, t: u32, forget_bias: f32, _p0: u32, _p1: u32, _p2: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> pre_x: array<f32>;
@group(0) @binding(2) var<storage, read> hw: array<f32>;
@group(0) @binding(3) var<storage, read> c_prev: array<f32>;
@group(0) @binding(4) var<storage, read_write> gates: array<f32>;
@group(0) @binding(5) var<storage, read_write> c: array<f32>;
@group(0) @binding(6) var<storage, read_write> h: array<f32>;

fn sigmoid(x: f32) -> f32 { return 1.0 / (1.0 + exp(-x)); }

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let idx = linear_index(gid, groups);
    let hid = params.hidden;
    if (idx >= params.batch * hid) { return; }
    let b = idx / hid;
    let k = idx % hid;
    let xb = (b * params.steps + params.t) * 4u * hid;
    let hb = b * 4u * hid;
    let i = sigmoid(pre_x[xb + k] + hw[hb + k]);
    let f = sigmoid(pre_x[xb + hid + k] + hw[hb + hid + k] + params.forget_bias);
    let g = tanh(clamp(pre_x[xb + 2u * hid + k] + hw[hb + 2u * hid + k], -20.0, 20.0));
    let o = sigmoid(pre_x[xb + 3u * hid + k] + hw[hb + 3u * hid + k]);
    let cell = f * c_prev[idx] + i * g;
    gates[hb + k] = i;
    gates[hb + hid + k] = f;
    gates[hb + 2u * hid + k] = g;
    gates[hb + 3u * hid + k] = o;
    c[idx] = cell;
    h[idx] = o * tanh(clamp(cell, -20.0, 20.0));
}
