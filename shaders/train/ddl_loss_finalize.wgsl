//#import shared/ddl_loss_params
// DDL-MVS training loss (SPEC 7), stage 2 of 3: one invocation turns the five
// sums of ddl_loss_partials (after reduce_rows) into the terms buffer
// [total, L_d, L_s, L_e, L_b, N, L_surf, 0]:
// L_d = S1 / N, L_s = w_smooth S2 / N, L_e = w_edge S3 / (B H W),
// L_b = w_bimodal S4 / N, L_surf = w_surfaces S5 / N,
// total = w_depth L_d + L_s + L_e + L_b + L_surf.
// The masked terms are 0 where N = 0.

//#bindings read sums; read_write terms

//#entry i < 1u
    let count = sums[i];
    let inv = select(0.0, 1.0 / count, count > 0.0);
    let depth = sums[i + 1u] * inv;
    let smoothness = w_smooth * sums[i + 2u] * inv;
    let edge = w_edge * (sums[i + 3u] / npx);
    let bimodal = w_bimodal * sums[i + 4u] * inv;
    let surfaces = w_surfaces * sums[i + 5u] * inv;
    let total = w_depth * depth + smoothness + edge + bimodal + surfaces;
    if (live) {
        terms[0] = total;
        terms[1] = depth;
        terms[2] = smoothness;
        terms[3] = edge;
        terms[4] = bimodal;
        terms[5] = count;
        terms[6] = surfaces;
        terms[7] = 0.0;
    }
}
