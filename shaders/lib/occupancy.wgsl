// The occupancy bitfield as `refresh_occupancy` and `dilated` build it: the uniform they share
// (host: `OccUniform`) and the loop over the cells of one 32-bit word. Cell (i, j, k) of the
// `cells`³ lattice has the flat index (k · cells + j) · cells + i and sits at bit index % 32 of
// word index / 32 (`Occupancy`'s order); one invocation per word writes the word whole, so no
// atomics are needed. The including kernel defines `cell_set(i, j, k)`, the rule that sets a cell.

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

// Bits past the last cell stay clear.
fn occupancy_word(word: u32) -> u32 {
    let c = p.cells;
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
        if cell_set(i, j, k) {
            out |= 1u << b;
        }
    }
    return out;
}
