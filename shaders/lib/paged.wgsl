// Where a vertex's floats live in a per-vertex array split over two storage bindings (session.rs
// `Paged`): a large grid exceeds one binding's size cap, so vertices [0, p.page_vertices) are in
// the kernel's `NAME_a` binding and the rest in `NAME_b`, each binding holding its own vertices
// from index 0. WGSL cannot pass a storage binding to a function, so this only locates the vertex;
// the kernel reads or writes `NAME_a` or `NAME_b` as `in_b` says. Every per-vertex array shares
// `p.page_vertices`, so one location serves the values, gradient and Adam moments alike (at their
// own strides). The including kernel's uniform `p` carries `page_vertices` and `channels`.

struct Paged {
    // The vertex is in the second binding.
    in_b: bool,
    // Index of the vertex's first float within its binding.
    base: u32,
}

fn paged(v: u32, stride: u32) -> Paged {
    if v < p.page_vertices {
        return Paged(false, stride * v);
    }
    return Paged(true, stride * (v - p.page_vertices));
}

// Values and Adam moments: `p.channels` floats per vertex (`DenseGrid::values`' layout).
fn value_row(v: u32) -> Paged {
    return paged(v, p.channels);
}

// Gradient: `p.channels + 1` floats per vertex (`layout::grad_stride`), ∂L/∂(raw value) of each
// channel then the touched flag at `base + p.channels`.
fn grad_row(v: u32) -> Paged {
    return paged(v, p.channels + 1u);
}
