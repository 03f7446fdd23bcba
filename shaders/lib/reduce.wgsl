// The sum over a 64-invocation workgroup by a tree in workgroup memory, so a kernel adds its
// totals to the statistics buffer with one atomic per workgroup instead of one per invocation.
// Three components, as the widest caller (`grid_train_chunk`) sums three totals; a kernel with
// fewer leaves the others zero. Every invocation of the workgroup calls it once, from uniform
// control flow (it holds barriers), passing its `local_invocation_index`; each gets the sum back.

var<workgroup> partial: array<vec3<f32>, 64>;

fn workgroup_sum(lid: u32, x: vec3<f32>) -> vec3<f32> {
    partial[lid] = x;
    workgroupBarrier();
    for (var stride = 32u; stride > 0u; stride >>= 1u) {
        if lid < stride {
            partial[lid] += partial[lid + stride];
        }
        workgroupBarrier();
    }
    return partial[0];
}
