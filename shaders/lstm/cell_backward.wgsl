// Backward through one LSTM time step (see cell_forward), one invocation per
// (row b, unit k). dh is the gradient of h_t (from the layer above and the
// next step), dc_next that of c_t from the next step:
//   dc = dc_next + dh o (1 - tanh(c)^2);  dc_prev = dc f
//   pre-activation gradients: dz_i = dc g i (1 - i), dz_f = dc c_prev f (1 - f),
//   dz_g = dc i (1 - g^2), dz_o = dh tanh(c) o (1 - o)
// written to dgates ([batch, 4 hidden], for this step's matmuls) and to row
// b * steps + t of dgates_all (for the input weights' gradient over all steps).
#include "common/index.wgsl"

struct Params { batch: u32, hidden: u32, steps: u32, t: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> gates: array<f32>;
@group(0) @binding(2) var<storage, read> c_prev: array<f32>;
@group(0) @binding(3) var<storage, read> c: array<f32>;
@group(0) @binding(4) var<storage, read> dh: array<f32>;
@group(0) @binding(5) var<storage, read> dc_next: array<f32>;
@group(0) @binding(6) var<storage, read_write> dgates: array<f32>;
@group(0) @binding(7) var<storage, read_write> dgates_all: array<f32>;
@group(0) @binding(8) var<storage, read_write> dc_prev: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let idx = linear_index(gid, groups);
    let hid = params.hidden;
    if (idx >= params.batch * hid) { return; }
    let b = idx / hid;
    let k = idx % hid;
    let hb = b * 4u * hid;
    let i = gates[hb + k];
    let f = gates[hb + hid + k];
    let g = gates[hb + 2u * hid + k];
    let o = gates[hb + 3u * hid + k];
    let tc = tanh(clamp(c[idx], -20.0, 20.0));
    let dc = dc_next[idx] + dh[idx] * o * (1.0 - tc * tc);
    dc_prev[idx] = dc * f;
    let dzi = dc * g * i * (1.0 - i);
    let dzf = dc * c_prev[idx] * f * (1.0 - f);
    let dzg = dc * i * (1.0 - g * g);
    let dzo = dh[idx] * tc * o * (1.0 - o);
    let ab = (b * params.steps + params.t) * 4u * hid;
    dgates[hb + k] = dzi;
    dgates[hb + hid + k] = dzf;
    dgates[hb + 2u * hid + k] = dzg;
    dgates[hb + 3u * hid + k] = dzo;
    dgates_all[ab + k] = dzi;
    dgates_all[ab + hid + k] = dzf;
    dgates_all[ab + 2u * hid + k] = dzg;
    dgates_all[ab + 3u * hid + k] = dzo;
}
