// Kernel `refresh_occupancy`: the occupancy bitfield of the grid field before dilation, mirroring
// the `Field::Grid` arm of `trainer::refresh_occupancy`: a cell is occupied when any of its 8
// corner vertices has σ = DENSITY_SCALE · softplus(raw) above σ_min, raw being channel 0 of the
// vertex's `channels` values (exact for trilinear interpolation of a monotone activation). One
// invocation per 32-bit word of the bitfield (lib `occupancy`). `dilated` runs next.
// #include math
// #include paged
// #include values
// #include occupancy

@group(0) @binding(0) var<uniform> p: OccParams;
@group(0) @binding(1) var<storage, read> values_a: array<f32>;
@group(0) @binding(2) var<storage, read> values_b: array<f32>;
@group(0) @binding(3) var<storage, read_write> bits: array<u32>;

fn hot(v: u32) -> bool {
    return softplus(value(v, 0u)) * DENSITY_SCALE > p.sigma_min;
}

fn cell_set(i: u32, j: u32, k: u32) -> bool {
    let r = p.res;
    for (var corner = 0u; corner < 8u; corner++) {
        let v = (i + (corner & 1u)) + r * ((j + ((corner >> 1u) & 1u)) + r * (k + (corner >> 2u)));
        if hot(v) {
            return true;
        }
    }
    return false;
}

@compute @workgroup_size(64)
fn refresh_occupancy(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let word = flat_index(gid, nwg, 64u);
    if word >= p.n_words {
        return;
    }
    bits[word] = occupancy_word(word);
}
