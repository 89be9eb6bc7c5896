// Per-pixel viewpoint interpolation (§4.3): the reference point P_i closest to the proxy point P.
uniform bool u_screen_selection;  // compare in the rendered image plane (§4.2.4.3) instead of 3D
in vec3 v_world;
in float v_z;
void main() {
    vec3 P = v_world;
    float best_e = 1e30;
    int best = -1;
    vec3 best_color = vec3(0.0), best_normal = vec3(0.0), best_point = vec3(0.0);
    for (int i = 0; i < u_count; ++i) {
        vec3 q = ref_project(i, P);
        Taps t = ref_taps(q.xy);
        float d = ref_depth(i, t);
        if (d <= 0.0) continue;
        vec3 Pi = ref_unproject(i, q.xy, d);
        float e;
        if (u_screen_selection) {
            vec3 x = u_R * Pi + u_t;
            e = length(vec2(u_K.x * x.x / x.z + u_K.z, u_K.y * x.y / x.z + u_K.w) - gl_FragCoord.xy);
        } else {
            e = length(Pi - P);
        }
        if (e < best_e) { best_e = e; best = i; best_color = ref_color(i, t);
                           best_normal = ref_normal(i, t); best_point = Pi; }
    }
    if (best < 0) { write_empty(); return; }
    float w[MAX_CANDIDATES];
    for (int i = 0; i < u_count; ++i) w[i] = i == best ? 1.0 : 0.0;
    write_result(best_color, best_normal, virtual_z(best_point), w);
}
