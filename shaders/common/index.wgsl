// Large 1-D problems are dispatched as a 2-D grid of workgroups (a single
// dimension is limited to 65535 workgroups); this turns the grid back into
// one linear index. WG is the workgroup size filled in by src/gpu/shader.rs.
fn linear_index(gid: vec3<u32>, groups: vec3<u32>) -> u32 {
    return gid.x + gid.y * groups.x * {{WG}}u;
}
