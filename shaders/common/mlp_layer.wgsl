// Layer {{L}} of linear/mlp_forward for one row: reads the row's input from
// `cur`, writes its output to `nxt` and to c{{L}} (included once per layer
// slot, as each layer's tensors are bindings w{{L}}, bias{{L}}, c{{L}}).
@group(0) @binding({{B0}}) var<storage, read> w{{L}}: array<f32>;
@group(0) @binding({{B1}}) var<storage, read> bias{{L}}: array<f32>;
@group(0) @binding({{B2}}) var<storage, read_write> c{{L}}: array<f32>;

fn mlp_layer_{{L}}(layer: Layer, row: u32, lane: u32) {
    let transposed = (layer.flags & 1u) != 0u;
    for (var j = lane; j < layer.n; j += WG) {
        var acc = 0.0;
        if (transposed) {
            for (var q = 0u; q < layer.k; q++) {
                acc += cur[q] * w{{L}}[j * layer.k + q];
            }
        } else {
            for (var q = 0u; q < layer.k; q++) {
                acc += cur[q] * w{{L}}[q * layer.n + j];
            }
        }
        if (layer.has_bias != 0u) { acc += bias{{L}}[j]; }
        let value = activate(acc, layer.act);
        nxt[j] = value;
        c{{L}}[row * layer.n + j] = value;
    }
}
