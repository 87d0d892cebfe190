// optim/adam over up to four parameter sets in one dispatch (see
// `nn::fusion`): invocation i updates the set whose range of the flattened
// parameters holds it, with that set's settings and step counter. Each set's
// parameters, gradient and moments are bindings of their own; a dispatch of
// fewer sets binds its first set's tensors in the unused slots.
#include "common/index.wgsl"

struct Set {
    len: u32, counter_slot: u32, first: u32, _p0: u32,
    lr: f32, beta1: f32, beta2: f32, eps: f32,
    log_beta1: f32, log_beta2: f32, _p1: f32, _p2: f32,
}
struct Params { count: u32, total: u32, _p0: u32, _p1: u32, sets: array<Set, 4> }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> counters: array<u32>;
#include "common/adam_bindings.wgsl" K=0 B0=2 B1=3 B2=4 B3=5
#include "common/adam_bindings.wgsl" K=1 B0=6 B1=7 B2=8 B3=9
#include "common/adam_bindings.wgsl" K=2 B0=10 B1=11 B2=12 B3=13
#include "common/adam_bindings.wgsl" K=3 B0=14 B1=15 B2=16 B3=17

#include "common/adam_bias.wgsl"
#include "common/adam_set.wgsl" K=0
#include "common/adam_set.wgsl" K=1
#include "common/adam_set.wgsl" K=2
#include "common/adam_set.wgsl" K=3

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.total) { return; }
    var k = 0u;
    for (var j = 1u; j < params.count; j++) {
        if (i >= params.sets[j].first) { k = j; }
    }
    let s = params.sets[k];
    let e = i - s.first;
    let t = f32(max(counters[s.counter_slot], 1u));
    switch k {
        case 0u: { adam_set_0(s, e, t); }
        case 1u: { adam_set_1(s, e, t); }
        case 2u: { adam_set_2(s, e, t); }
        default: { adam_set_3(s, e, t); }
    }
}
