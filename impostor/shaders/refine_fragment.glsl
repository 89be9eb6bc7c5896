// Beyond the thesis (fig. 4.14): from each entry into the conservative shell, march the view ray
// against the reference depth maps; the first point that every reference sees as inside is the
// surface. Relief and silhouettes then come from the references, not from the proxy.
uniform sampler2D u_exit_z;      // nearest back face of the shell (camera z), 0 = none
uniform float u_min_span;        // world length of the shortest march
uniform int u_steps;
uniform int u_bisections;
uniform float u_surface_eps;
uniform float u_visibility_eps;
uniform vec2 u_near_far;
in vec3 v_world;
in float v_z;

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
    float fixed_span = u_min_span / length(dir);
    float exit_z = texelFetch(u_exit_z, ivec2(gl_FragCoord.xy), 0).r;
    float span = (exit_z > t0) ? max(fixed_span, exit_z - t0) : fixed_span;
    float dt = span / float(u_steps);
    float lo = t0, found = -1.0;
    for (int s = 0; s <= u_steps; ++s) {
        float t = t0 + float(s) * dt;
        if (occupied(C + t * dir)) { found = t; break; }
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
    float w[MAX_CANDIDATES];
    ulr_weights(X, w);
    vec3 color = vec3(0.0);
    float total = 0.0;
    for (int i = 0; i < u_count; ++i) {
        vec3 q = ref_project(i, X);
        Taps t = ref_taps(q.xy);
        float d = ref_depth(i, t);
        if (!(d > 0.0 && abs(q.z - d) < u_visibility_eps)) w[i] = 0.0;
        color += w[i] * ref_color(i, t);
        total += w[i];
    }
    if (total == 0.0) { write_empty(); return; }
    for (int i = 0; i < u_count; ++i) w[i] /= total;
    write_result(color / total, found, w);
}
