// Copy {{K}} of elementwise/copy_cols_many: element (r, c) of its shape, from
// binding src{{K}} to binding dst{{K}} (included once per copy).
fn copy_{{K}}(sh: Shape, r: u32, c: u32) {
    let d = r * sh.dst_stride + sh.dst_offset + c;
    var value = src{{K}}[r * sh.src_stride + sh.src_offset + c];
    if (sh.accumulate != 0u) { value += dst{{K}}[d]; }
    dst{{K}}[d] = value;
}
