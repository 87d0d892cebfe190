// Adds one to a GPU-resident step counter (Adam's t, RNG counters). Recorded
// into each step so the host never writes per-step scalars.
struct Params { slot: u32, _p0: u32, _p1: u32, _p2: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> counters: array<u32>;

@compute @workgroup_size(1)
fn main() {
    counters[params.slot] = counters[params.slot] + 1u;
}
