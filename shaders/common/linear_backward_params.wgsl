// The parameters of linear/linear_backward and linear/linear_backward_vec4,
// and their flag test. Uses the including kernel's `params` binding.
struct Params {
    rows: u32, inputs: u32, outputs: u32,
    act: u32,          // 0 identity, 1 ReLU, 2 tanh, 3 sigmoid (derivative from the output y)
    flags: u32,        // bit 0 dw, 1 dw +=, 2 db, 3 db +=, 4 dx, 5 dx +=, 6 write dz
    dw_groups: u32, dx_groups: u32,
    dw_tiles_x: u32, dx_tiles_x: u32,
    db_scale: f32,
    _p0: u32, _p1: u32,
}

fn has(bit: u32) -> bool {
    return (params.flags & (1u << bit)) != 0u;
}
