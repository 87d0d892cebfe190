// What both conv bank forward kernels (conv_bank_forward and
// conv_bank_forward_parallel) share: their parameters and bindings, the
// weight offsets of a filter group, and the pooled output's store.
struct Params { batch: u32, time: u32, features: u32, filters: u32, groups: u32, _p0: u32, _p1: u32, _p2: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
// (height, weight offset of the first filter, index of the first filter, filters in the group)
@group(0) @binding(4) var<storage, read> groups: array<vec4<u32>>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;
@group(0) @binding(6) var<storage, read_write> argmax: array<u32>;

// One work item of both kernels: window `b` and a group of up to 5 filters
// of one height, from the item's index (group-major, windows fastest).
struct GroupItem {
    b: u32, f0: u32, count: u32,
    span: u32,       // weights per filter: height * features
    positions: u32,  // time steps the filters slide over
    x_base: u32,     // the window's first value in x
    w: array<u32, 5>,
}

fn group_item(item: u32) -> GroupItem {
    let group = groups[item / params.batch];
    let b = item % params.batch;
    let height = group.x;
    let span = height * params.features;
    return GroupItem(
        b, group.z, group.w, span, params.time - height + 1u, b * params.time * params.features,
        group_weight_offsets(group, span),
    );
}

// Weight offsets of a group's 5 filters of `span` weights each, the last
// one repeated past the group's count (computed again, not stored).
fn group_weight_offsets(group: vec4<u32>, span: u32) -> array<u32, 5> {
    let last = group.w - 1u;
    return array<u32, 5>(
        group.y,
        group.y + min(1u, last) * span,
        group.y + min(2u, last) * span,
        group.y + min(3u, last) * span,
        group.y + min(4u, last) * span,
    );
}

// y[b, f] = relu(bias[f] + the best pre-activation), argmax[b, f] its first time step.
fn store(b: u32, f: u32, best: f32, best_t: u32) {
    let out = b * params.filters + f;
    y[out] = max(best + bias[f], 0.0);
    argmax[out] = best_t;
}
