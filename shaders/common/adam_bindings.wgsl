// Set {{K}}'s tensors of optim/adam_many, bindings B0 to B3.
@group(0) @binding({{B0}}) var<storage, read_write> p{{K}}: array<f32>;
@group(0) @binding({{B1}}) var<storage, read> g{{K}}: array<f32>;
@group(0) @binding({{B2}}) var<storage, read_write> m{{K}}: array<f32>;
@group(0) @binding({{B3}}) var<storage, read_write> v{{K}}: array<f32>;
