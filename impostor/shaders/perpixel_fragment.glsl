// Per-pixel viewpoint interpolation (§4.3): the reference point P_i closest to the proxy point P.
uniform bool u_screen_selection;  // compare in the rendered image plane (§4.2.4.3) instead of 3D
uniform int u_iterations;         // beyond the thesis: slide P to the chosen P_i's depth, look again
in vec3 v_world;
in float v_z;

int closest(vec3 P, out vec3 point, out vec2 uv) {
    float best_e = 1e30;
    int best = -1;
    for (int i = 0; i < u_count; ++i) {
        vec3 q = ref_project(i, P);
        float d = ref_depth(i, ref_taps(q.xy));
        if (d <= 0.0) continue;
        vec3 Pi = ref_unproject(i, q.xy, d);
        float e;
        if (u_screen_selection) {
            vec3 x = u_R * Pi + u_t;
            e = length(vec2(u_K.x * x.x / x.z + u_K.z, u_K.y * x.y / x.z + u_K.w) - gl_FragCoord.xy);
        } else {
            e = length(Pi - P);
        }
        if (e < best_e) { best_e = e; best = i; point = Pi; uv = q.xy; }
    }
    return best;
}

void main() {
    vec3 point;
    vec2 uv;
    int best = closest(v_world, point, uv);
    if (best < 0) { write_empty(); return; }
    vec3 dir = transpose(u_R) * vec3((gl_FragCoord.xy - u_K.zw) / u_K.xy, 1.0);  // camera z = 1
    for (int k = 0; k < u_iterations; ++k) {  // slide P to the chosen point's depth, look again in that view
        vec3 q = ref_project(best, u_camera_center + virtual_z(point) * dir);
        float d = ref_depth(best, ref_taps(q.xy));
        if (d <= 0.0) break;
        point = ref_unproject(best, q.xy, d);
        uv = q.xy;
    }
    Taps t = ref_taps(uv);  // color and normal once, where the lookups ended
    float w[MAX_CANDIDATES];
    for (int i = 0; i < u_count; ++i) w[i] = i == best ? 1.0 : 0.0;
    write_result(ref_color(best, t), ref_normal(best, t), virtual_z(point), w);
}
