// Reading the grid's values as one array: channel `ch` of vertex `v`, from the paged bindings
// `values_a` and `values_b` the including kernel declares (read or read_write). Needs `paged`.

fn value(v: u32, ch: u32) -> f32 {
    let row = value_row(v);
    if row.in_b {
        return values_b[row.base + ch];
    }
    return values_a[row.base + ch];
}
