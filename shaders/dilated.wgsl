// Kernel `dilated`: grow occupied cells by one cell in every direction (26-neighbourhood),
// mirroring `Occupancy::dilated`. Written as a gather (a cell is set when any neighbour within
// the box is set), which equals the CPU's scatter and lets one invocation own one output word
// (lib `occupancy`).
// #include math
// #include occupancy

@group(0) @binding(0) var<uniform> p: OccParams;
@group(0) @binding(1) var<storage, read> src: array<u32>;
@group(0) @binding(2) var<storage, read_write> dst: array<u32>;

fn bit_at(i: u32, j: u32, k: u32) -> bool {
    let c = (k * p.cells + j) * p.cells + i;
    return ((src[c >> 5u] >> (c & 31u)) & 1u) == 1u;
}

fn cell_set(i: u32, j: u32, k: u32) -> bool {
    let r = p.cells;
    var found = false;
    for (var dk = max(k, 1u) - 1u; dk < min(k + 2u, r) && !found; dk++) {
        for (var dj = max(j, 1u) - 1u; dj < min(j + 2u, r) && !found; dj++) {
            for (var di = max(i, 1u) - 1u; di < min(i + 2u, r) && !found; di++) {
                found = bit_at(di, dj, dk);
            }
        }
    }
    return found;
}

@compute @workgroup_size(64)
fn dilated(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let word = flat_index(gid, nwg, 64u);
    if word >= p.n_words {
        return;
    }
    dst[word] = occupancy_word(word);
}
