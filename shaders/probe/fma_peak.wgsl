// FMA throughput probe (src/gpu/peak.rs): every invocation runs NACC
// independent chains `acc = fma(acc, m, c)` of type VT (f32 or vec4<f32>,
// generated), ITERS times (a baked trip count), and writes the sum of its
// chains so that nothing is eliminated. m, c and the start values come from
// a uniform and the invocation index: the compiler cannot fold the chains.
// With 0 < m < 1 every chain contracts towards c / (1 - m): values stay
// finite for any trip count.

struct Params {
    m: f32,
    c: f32,
    step: f32,
    n: u32,
}

//#bindings uniform params: Params; read_write dst

{{TYPE}}

//#entry
    let m0 = params.m;
    let c0 = params.c;
    let step = params.step;
    let n = params.n;
    let live = linear_id(gid, nwg) < n;
    let id = clamped_id(gid, nwg, n);
    let m = VT(m0);
    let c = VT(c0);
    let x = f32(id) * step;
{{INIT}}
    for (var i = 0u; i < ITERS; i = i + 1u) {
{{BODY}}
    }
    let s = {{SUM}};
    if (live) {
        dst[id] = s;
    }
}
