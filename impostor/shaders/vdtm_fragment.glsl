// VDTM (§2.2): projective texturing of the proxy into the candidate views, no parametrization.
// Compiled in (impostor.methods.option_defines): ULR, per-pixel angle weights instead of the frame's
// barycentric ones.
uniform float u_visibility_eps;
void main() {
    ProxySurface s = proxy_surface();
    vec3 P = s.point;
    float base[MAX_CANDIDATES], w[MAX_CANDIDATES];
    bool valid[MAX_CANDIDATES];
    vec3 c[MAX_CANDIDATES], nrm[MAX_CANDIDATES];
    if (ULR) ulr_weights(P, base);
    else for (int i = 0; i < u_count; ++i) base[i] = u_frame_w[i];
    float total = 0.0;
    for (int i = 0; i < u_count; ++i) {
        vec3 q = ref_project(i, P);
        Taps t = ref_taps(q.xy);
        float d = ref_depth(i, t);
        valid[i] = d > 0.0;
        c[i] = ref_color(i, t);
        nrm[i] = ref_normal(i, t);
        w[i] = (valid[i] && q.z <= d + u_visibility_eps) ? base[i] : 0.0;
        total += w[i];
    }
    if (total == 0.0) {  // every candidate fails visibility: the proxy is far off, drop the test
        for (int i = 0; i < u_count; ++i) { w[i] = valid[i] ? base[i] : 0.0; total += w[i]; }
    }
    if (total == 0.0) { write_empty(); return; }
    vec3 color = vec3(0.0), normal = vec3(0.0);
    for (int i = 0; i < u_count; ++i) { w[i] /= total; color += w[i] * c[i]; normal += w[i] * nrm[i]; }
    write_result(color, normal, s.z, w);
}
