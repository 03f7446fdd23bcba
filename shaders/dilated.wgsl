// Kernel `dilated`: grow occupied cells by one cell in every direction (26-neighbourhood),
// mirroring `Occupancy::dilated`. Written as a gather (a cell is set when any neighbour within
// the box is set), which equals the CPU's scatter and lets one invocation own one output word.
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
@group(0) @binding(1) var<storage, read> src: array<u32>;
@group(0) @binding(2) var<storage, read_write> dst: array<u32>;

fn bit_at(i: u32, j: u32, k: u32) -> bool {
    let c = (k * p.cells + j) * p.cells + i;
    return ((src[c >> 5u] >> (c & 31u)) & 1u) == 1u;
}

@compute @workgroup_size(64)
fn dilated(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let word = flat_index(gid, nwg, 64u);
    if word >= p.n_words {
        return;
    }
    let r = p.cells;
    let n_cells = r * r * r;
    var out = 0u;
    for (var b = 0u; b < 32u; b++) {
        let cell = word * 32u + b;
        if cell >= n_cells {
            break;
        }
        let i = cell % r;
        let j = (cell / r) % r;
        let k = cell / (r * r);
        var found = false;
        for (var dk = max(k, 1u) - 1u; dk < min(k + 2u, r) && !found; dk++) {
            for (var dj = max(j, 1u) - 1u; dj < min(j + 2u, r) && !found; dj++) {
                for (var di = max(i, 1u) - 1u; di < min(i + 2u, r) && !found; di++) {
                    found = bit_at(di, dj, dk);
                }
            }
        }
        if found {
            out |= 1u << b;
        }
    }
    dst[word] = out;
}
