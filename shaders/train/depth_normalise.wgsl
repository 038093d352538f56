// Training front end: the stage-1 depth normalised linearly per batch item,
// dn = (d - dmin) / R with (dmin, R) = range[2b], range[2b + 1] (SPEC 4).

struct P {
    n: u32,
    per_item: u32,
}

//#bindings uniform p: P; read range, depth; read_write dn

//#entry i < n
    let b = i / per_item;
    let v = (depth[i] - range[2u * b]) / range[2u * b + 1u];
    if (live) {
        dn[i] = v;
    }
}
