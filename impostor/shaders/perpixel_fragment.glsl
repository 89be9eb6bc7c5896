// Per-pixel viewpoint interpolation (§4.3): the reference point P_i closest to the proxy point P.
// Options compiled in (impostor.methods.option_defines): SCREEN_SELECTION (compare in the rendered image
// plane, §4.2.4.3, instead of 3D), SLID_SELECTION (beyond the thesis: compare every candidate's point after
// its slides), ITERATIONS (beyond the thesis: slide P to the chosen P_i's depth, look again), BLEND,
// EARLY_OUT (stop looking once a lookup cannot move the result), SKIP_FACING_AWAY (candidates that see
// the proxy face from behind are not looked up).
uniform float u_blend;  // with BLEND, blend the candidates whose surface on this ray lies within this
                        // (world units) of the chosen one's

// A candidate's view of the proxy face (normal n, any length, facing the viewer) is from behind it.
bool facing_away(int i, vec3 P, vec3 n) {
    vec3 a = u_ref_C[i] - P;
    return dot(n, a) < FACING_AWAY_COS * length(n) * length(a);
}

// The candidate whose back-projected point is closest to P; every candidate's point and pixel are
// kept (found[i] false where its depth is invalid or the candidate is skipped) for the blend. With
// EARLY_OUT, no blend and no slid selection, the first candidate within EARLY_OUT_PIXELS of the ideal
// ends the search. z: P's camera z.
int closest(vec3 P, float z, vec3 n, out vec3 points[MAX_CANDIDATES], out vec2 uvs[MAX_CANDIDATES],
            out bool found[MAX_CANDIDATES]) {
    float best_e = 1e30;
    int best = -1;
    float early_out_e = EARLY_OUT_PIXELS * (SCREEN_SELECTION ? 1.0 : z / u_K.x);  // pixels, or world
    for (int i = 0; i < u_count; ++i) found[i] = false;
    for (int i = 0; i < u_count; ++i) {
        if (SKIP_FACING_AWAY && facing_away(i, P, n)) continue;
        vec3 q = ref_project(i, P);
        float d = ref_depth(i, ref_taps(q.xy));
        found[i] = d > 0.0;
        if (!found[i]) continue;
        vec3 Pi = ref_unproject(i, q.xy, d);
        points[i] = Pi;
        uvs[i] = q.xy;
        float e;
        if (SCREEN_SELECTION) {
            e = pixel_distance(Pi);
        } else {
            e = length(Pi - P);
        }
        if (e < best_e) { best_e = e; best = i; }
        // no candidate can do better than this one by more than EARLY_OUT_PIXELS
        if (EARLY_OUT && !BLEND && !SLID_SELECTION && e < early_out_e) return i;
    }
    return best;
}

void main() {
    vec3 points[MAX_CANDIDATES];
    vec2 uvs[MAX_CANDIDATES];
    bool found[MAX_CANDIDATES];
    ProxySurface s = proxy_surface();
    int best = closest(s.point, s.z, s.normal, points, uvs, found);
    if (best < 0) { write_empty(); return; }
    vec3 dir = transpose(u_R) * vec3((gl_FragCoord.xy - u_K.zw) / u_K.xy, 1.0);  // camera z = 1
    if (SLID_SELECTION) {  // every candidate slid onto its surface on this ray; the closest to the pixel
        float best_e = 1e30;
        for (int i = 0; i < u_count; ++i) {
            if (!found[i]) continue;
            slide(i, dir, ITERATIONS, EARLY_OUT, points[i], uvs[i]);
            float e = pixel_distance(points[i]);
            if (e < best_e) { best_e = e; best = i; }
        }
    } else {
        slide(best, dir, ITERATIONS, EARLY_OUT, points[best], uvs[best]);
    }
    vec3 point = points[best];
    vec2 uv = uvs[best];
    float w[MAX_CANDIDATES];
    for (int i = 0; i < u_count; ++i) w[i] = i == best ? 1.0 : 0.0;
    Taps t = ref_taps(uv);  // color and normal once, where the lookups ended
    vec3 color = ref_color(best, t), normal = ref_normal(best, t);
    if (BLEND) {  // every candidate that agrees on the surface, by ULR weight
        float z = virtual_z(point);
        ulr_weights(s.point, w);
        float total = w[best];
        color *= w[best];
        normal *= w[best];
        for (int i = 0; i < u_count; ++i) {
            if (i == best) continue;
            if (!found[i]) { w[i] = 0.0; continue; }
            vec3 Pi = points[i];
            vec2 uvi = uvs[i];
            if (!SLID_SELECTION) slide(i, dir, ITERATIONS, EARLY_OUT, Pi, uvi);
            if (abs(virtual_z(Pi) - z) >= u_blend) { w[i] = 0.0; continue; }
            Taps ti = ref_taps(uvi);
            color += w[i] * ref_color(i, ti);
            normal += w[i] * ref_normal(i, ti);
            total += w[i];
        }
        for (int i = 0; i < u_count; ++i) w[i] /= total;
        color /= total;
        normal /= total;
    }
    write_result(color, normal, virtual_z(point), w);
}
