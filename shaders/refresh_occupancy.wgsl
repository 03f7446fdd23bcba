// Kernel `refresh_occupancy`: the occupancy bitfield of the grid field before dilation, mirroring
// the `Field::Grid` arm of `trainer::refresh_occupancy`: a cell is occupied when any of its 8
// corner vertices has σ = DENSITY_SCALE · softplus(raw) above σ_min, raw being channel 0 of the
// vertex's `channels` values (exact for trilinear interpolation of a monotone activation). One
// invocation per 32-bit word of the bitfield, so each word is written whole and no atomics are
// needed. `dilated` runs next.
// #include math

struct OccParams {
    res: u32,
    page_vertices: u32,
    cells: u32,
    n_words: u32,
    sigma_min: f32,
    channels: u32,
    pad1: f32,
    pad2: f32,
}

@group(0) @binding(0) var<uniform> p: OccParams;
@group(0) @binding(1) var<storage, read> values_a: array<f32>;
@group(0) @binding(2) var<storage, read> values_b: array<f32>;
@group(0) @binding(3) var<storage, read_write> bits: array<u32>;

fn hot(v: u32) -> bool {
    var raw: f32;
    if v < p.page_vertices {
        raw = values_a[p.channels * v];
    } else {
        raw = values_b[p.channels * (v - p.page_vertices)];
    }
    return softplus(raw) * DENSITY_SCALE > p.sigma_min;
}

@compute @workgroup_size(64)
fn refresh_occupancy(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let word = flat_index(gid, nwg, 64u);
    if word >= p.n_words {
        return;
    }
    let c = p.cells;
    let r = p.res;
    let n_cells = c * c * c;
    var out = 0u;
    for (var b = 0u; b < 32u; b++) {
        let cell = word * 32u + b;
        if cell >= n_cells {
            break;
        }
        let i = cell % c;
        let j = (cell / c) % c;
        let k = cell / (c * c);
        var found = false;
        for (var corner = 0u; corner < 8u; corner++) {
            let v = (i + (corner & 1u)) + r * ((j + ((corner >> 1u) & 1u)) + r * (k + (corner >> 2u)));
            if hot(v) {
                found = true;
                break;
            }
        }
        if found {
            out |= 1u << b;
        }
    }
    bits[word] = out;
}
