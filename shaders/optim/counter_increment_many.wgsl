// Adds one to each of up to 16 GPU-resident step counters in one dispatch:
// the counter increments of a program that no earlier op of it reads,
// hoisted to its start (see `nn::fusion`).
struct Params { count: u32, _p0: u32, _p1: u32, _p2: u32, slots: array<vec4<u32>, 4> }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> counters: array<u32>;

@compute @workgroup_size(1)
fn main() {
    for (var i = 0u; i < params.count; i++) {
        let slot = params.slots[i / 4u][i % 4u];
        counters[slot] = counters[slot] + 1u;
    }
}
