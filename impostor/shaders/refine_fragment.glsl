// Beyond the thesis (fig. 4.14): from each entry into the conservative shell, march the view ray
// against the reference depth maps; the first point that every reference sees as inside is the
// surface. Relief and silhouettes then come from the references, not from the proxy.
uniform sampler3D u_field;       // signed distance to the proxy, R32F, texel (x, y, z)
uniform vec3 u_field_origin;
uniform float u_field_spacing;
uniform float u_offset;          // the shell's offset above the proxy
uniform float u_inner;           // the band's depth below the proxy
uniform float u_step;            // world step of the march
uniform int u_steps_per_band;    // march steps per band thickness
uniform int u_bisections;
uniform float u_surface_eps;
uniform float u_visibility_eps;
uniform int u_slides;            // refine.slides
uniform float u_agreement;       // refine.agreement (pixels; 0 = ULR weights alone)
uniform vec2 u_near_far;
in vec3 v_world;
in float v_z;

float field_distance(vec3 X) {
    vec3 g = (X - u_field_origin) / u_field_spacing;
    ivec3 size = textureSize(u_field, 0);
    ivec3 i0 = ivec3(floor(g));
    if (any(lessThan(i0, ivec3(0))) || any(greaterThanEqual(i0 + 1, size))) return 1e30;
    vec3 f = g - vec3(i0);
    float c000 = texelFetch(u_field, i0, 0).r, c100 = texelFetch(u_field, i0 + ivec3(1, 0, 0), 0).r;
    float c010 = texelFetch(u_field, i0 + ivec3(0, 1, 0), 0).r, c110 = texelFetch(u_field, i0 + ivec3(1, 1, 0), 0).r;
    float c001 = texelFetch(u_field, i0 + ivec3(0, 0, 1), 0).r, c101 = texelFetch(u_field, i0 + ivec3(1, 0, 1), 0).r;
    float c011 = texelFetch(u_field, i0 + ivec3(0, 1, 1), 0).r, c111 = texelFetch(u_field, i0 + ivec3(1, 1, 1), 0).r;
    return mix(mix(mix(c000, c100, f.x), mix(c010, c110, f.x), f.y),
               mix(mix(c001, c101, f.x), mix(c011, c111, f.x), f.y), f.z);
}

bool in_band(vec3 X) {
    float d = field_distance(X);
    return d >= -u_inner && d <= u_offset + u_field_spacing;
}

bool occupied(vec3 X) {
    for (int i = 0; i < u_count; ++i) {
        vec3 q = ref_project(i, X);
        Taps t = ref_taps(q.xy);
        float d = ref_occupancy_depth(i, t);
        if (t.inside && (d <= 0.0 || q.z < d - u_surface_eps)) return false;
    }
    return true;
}

void main() {
    vec3 dir = transpose(u_R) * vec3((gl_FragCoord.xy - u_K.zw) / u_K.xy, 1.0);  // camera z = 1
    vec3 C = u_camera_center;
    float t0 = v_z;
    float dt = u_step / length(dir);
    float lo = t0, found = -1.0;
    for (int s = 0; s <= u_steps_per_band * MAX_BAND_CROSSINGS; ++s) {  // while in the band that holds the surface
        float t = t0 + float(s) * dt;
        vec3 X = C + t * dir;
        if (!in_band(X)) break;
        if (occupied(X)) { found = t; break; }
        lo = t;
    }
    if (found < 0.0) discard;
    if (found > t0) {
        float a = lo, b = found;
        for (int k = 0; k < u_bisections; ++k) {
            float m = 0.5 * (a + b);
            if (occupied(C + m * dir)) b = m; else a = m;
        }
        found = b;
    }
    float n = u_near_far.x, f = u_near_far.y;
    gl_FragDepth = 0.5 * ((f + n) / (f - n) - 2.0 * f * n / ((f - n) * found)) + 0.5;
    vec3 X = C + found * dir;
    float z = virtual_z(X);
    float w[MAX_CANDIDATES];
    ulr_weights(X, w);
    vec3 color = vec3(0.0), normal = vec3(0.0);
    float total = 0.0, best_e = 1e30;
    float e[MAX_CANDIDATES];
    vec2 uvs[MAX_CANDIDATES];
    for (int i = 0; i < u_count; ++i) {  // each candidate that sees X, looked up where the ray meets its depth
        vec3 q = ref_project(i, X);
        float d = ref_depth(i, ref_taps(q.xy));
        vec3 P = ref_unproject(i, q.xy, d);
        vec2 uv = q.xy;
        bool seen = d > 0.0 && abs(q.z - d) < u_visibility_eps;
        if (seen) slide(i, dir, u_slides, false, P, uv);  // in full, no early out (RefineOptions.slides)
        if (!(seen && abs(virtual_z(P) - z) < u_visibility_eps)) { w[i] = 0.0; continue; }
        uvs[i] = uv;
        e[i] = pixel_distance(P);
        best_e = min(best_e, e[i]);
    }
    for (int i = 0; i < u_count; ++i) {  // weighted by how well each one's surface agrees with the ray
        if (w[i] == 0.0) continue;
        if (u_agreement > 0.0) {
            float r = (e[i] - best_e) / u_agreement;
            w[i] *= exp(-r * r);
        }
        Taps t = ref_taps(uvs[i]);
        color += w[i] * ref_color(i, t);
        normal += w[i] * ref_normal(i, t);
        total += w[i];
    }
    if (total == 0.0) {  // no candidate sees this surface (a disocclusion): any view that does
        int j = fallback_view(X, u_visibility_eps, color, normal);
        if (j < 0) discard;  // space no reference could carve, not surface: let farther layers show
        for (int i = 0; i < u_count; ++i) w[i] = 0.0;
        write_result(color, normal, found, w);
        out_source = float(j);
        return;
    }
    for (int i = 0; i < u_count; ++i) w[i] /= total;
    write_result(color / total, normal / total, found, w);
}
