// Reference views as texture arrays, and the lookups both backends share (impostor/cpu.py).
// Compiled in (impostor.methods.option_defines): NEED_NORMALS (lighting reads the normal maps), BICUBIC.
uniform sampler2DArray u_ref_color;   // RGBA8; alpha = 1 where the 4x4 texels from (-1, -1) all have depth
uniform sampler2DArray u_ref_depth;   // R32F camera z, 0 = invalid
uniform sampler2DArray u_ref_normal;  // RGB32F world normals (bound only when NEED_NORMALS: lighting needs them)
uniform ivec2 u_ref_size;
uniform int u_count;                  // candidates this frame
uniform int u_layer[MAX_CANDIDATES];  // texture layer = bundle view index
uniform mat3 u_ref_R[MAX_CANDIDATES];
uniform vec3 u_ref_t[MAX_CANDIDATES];
uniform vec4 u_ref_K[MAX_CANDIDATES]; // fx, fy, cx, cy
uniform vec3 u_ref_C[MAX_CANDIDATES]; // centers
uniform float u_frame_w[MAX_CANDIDATES];
uniform vec3 u_camera_center;
uniform mat3 u_R;
uniform vec3 u_t;
uniform vec4 u_K;                     // virtual camera fx, fy, cx, cy
uniform sampler2D u_view_table;       // every bundle view j, row j: R|t rows, (fx, fy, cx, cy), center
uniform int u_view_count;


vec3 ref_project(int i, vec3 X) {  // (u, v, z)
    vec3 x = u_ref_R[i] * X + u_ref_t[i];
    return vec3(u_ref_K[i].x * x.x / x.z + u_ref_K[i].z, u_ref_K[i].y * x.y / x.z + u_ref_K[i].w, x.z);
}

vec3 ref_unproject(int i, vec2 uv, float d) {
    vec3 x = vec3((uv - u_ref_K[i].zw) / u_ref_K[i].xy, 1.0) * d;
    return transpose(u_ref_R[i]) * (x - u_ref_t[i]);
}

struct Taps { ivec2 p0; vec2 f; bool inside; };

Taps ref_taps(vec2 uv) {
    vec2 x = uv - 0.5;
    ivec2 p0 = ivec2(floor(x));
    bool inside = all(greaterThanEqual(p0, ivec2(0))) && all(lessThan(p0 + 1, u_ref_size));
    p0 = clamp(p0, ivec2(0), u_ref_size - 2);
    return Taps(p0, x - vec2(p0), inside);
}

float depth_tap(int i, ivec2 p) { return texelFetch(u_ref_depth, ivec3(p, u_layer[i]), 0).r; }

// Bilinear depth, or -1 unless all four taps are valid (no blending across silhouettes, §4.2.4.2).
float ref_depth(int i, Taps t) {
    float d00 = depth_tap(i, t.p0), d10 = depth_tap(i, t.p0 + ivec2(1, 0));
    float d01 = depth_tap(i, t.p0 + ivec2(0, 1)), d11 = depth_tap(i, t.p0 + ivec2(1, 1));
    if (!t.inside || d00 <= 0.0 || d10 <= 0.0 || d01 <= 0.0 || d11 <= 0.0) return -1.0;
    return mix(mix(d00, d10, t.f.x), mix(d01, d11, t.f.x), t.f.y);
}

// For the inside/outside test: bilinear where valid, else the nearest tap (0 = background).
float ref_occupancy_depth(int i, Taps t) {
    float d = ref_depth(i, t);
    if (d > 0.0) return d;
    return depth_tap(i, t.p0 + ivec2(greaterThanEqual(t.f, vec2(0.5))));
}

vec4 catmull_rom(float t) {  // weights of the taps at -1, 0, 1, 2
    float t2 = t * t, t3 = t2 * t;
    return vec4(-0.5 * t3 + t2 - 0.5 * t, 1.5 * t3 - 2.5 * t2 + 1.0, -1.5 * t3 + 2.0 * t2 + 0.5 * t,
                0.5 * t3 - 0.5 * t2);
}

// Catmull-Rom needs all 4x4 texels around the taps to have depth (no background bleeding):
// precomputed per texel at upload (impostor.methods.cubic_support), one fetch here.
bool cubic_ok(int layer, Taps t) {
    return BICUBIC && texelFetch(u_ref_color, ivec3(t.p0, layer), 0).a > 0.5;
}

vec3 sample_attr(sampler2DArray tex, int layer, Taps t, bool cubic) {
    if (cubic) {
        vec4 wx = catmull_rom(t.f.x), wy = catmull_rom(t.f.y);
        vec3 acc = vec3(0.0);
        for (int j = 0; j < 4; ++j) {
            vec3 row = vec3(0.0);
            for (int i = 0; i < 4; ++i) row += wx[i] * texelFetch(tex, ivec3(t.p0 + ivec2(i - 1, j - 1), layer), 0).xyz;
            acc += wy[j] * row;
        }
        return acc;
    }
    vec3 a00 = texelFetch(tex, ivec3(t.p0, layer), 0).xyz;
    vec3 a10 = texelFetch(tex, ivec3(t.p0 + ivec2(1, 0), layer), 0).xyz;
    vec3 a01 = texelFetch(tex, ivec3(t.p0 + ivec2(0, 1), layer), 0).xyz;
    vec3 a11 = texelFetch(tex, ivec3(t.p0 + ivec2(1, 1), layer), 0).xyz;
    return mix(mix(a00, a10, t.f.x), mix(a01, a11, t.f.x), t.f.y);
}

vec3 layer_color(int layer, Taps t) { return sample_attr(u_ref_color, layer, t, cubic_ok(layer, t)); }

// Normal maps are blended like colors (§2.2.4.2); only fetched when lighting needs them.
vec3 layer_normal(int layer, Taps t) {
    if (!NEED_NORMALS) return vec3(0.0);
    return sample_attr(u_ref_normal, layer, t, cubic_ok(layer, t));
}

vec3 ref_color(int i, Taps t) { return layer_color(u_layer[i], t); }

vec3 ref_normal(int i, Taps t) { return layer_normal(u_layer[i], t); }

float view_angle(int i, vec3 P) {
    vec3 a = u_ref_C[i] - P, b = u_camera_center - P;
    return acos(clamp(dot(a, b) / (length(a) * length(b)), -1.0, 1.0));
}

// Unstructured-Lumigraph weights (1 - a / a_th)_+ / a, a_th = ULR_THRESHOLD max a (methods.ulr_weights).
void ulr_weights(vec3 P, out float w[MAX_CANDIDATES]) {
    float a[MAX_CANDIDATES];
    float amax = 0.0;
    for (int i = 0; i < u_count; ++i) { a[i] = view_angle(i, P); amax = max(amax, a[i]); }
    float th = ULR_THRESHOLD * amax + 1e-9;
    for (int i = 0; i < u_count; ++i) w[i] = max(1.0 - a[i] / th, 0.0) / max(a[i], ANGLE_FLOOR);
}

void write_result(vec3 color, vec3 normal, float z, float w[MAX_CANDIDATES]) {
    int best = 0;
    for (int i = 1; i < u_count; ++i) if (w[i] > w[best]) best = i;
    out_color = vec4(color, 1.0);
    out_z = z;
    out_source = float(u_layer[best]);
    vec4 w0 = vec4(0.0), w1 = vec4(0.0);
    for (int i = 0; i < u_count; ++i) { if (i < 4) w0[i] = w[i]; else w1[i - 4] = w[i]; }
    out_w0 = w0;
    out_w1 = w1;
    out_normal = vec4(normal, 0.0);
}

void write_empty() {
    out_color = vec4(0.0); out_z = 0.0; out_source = -1.0; out_w0 = vec4(0.0); out_w1 = vec4(0.0);
    out_normal = vec4(0.0);
}

float virtual_z(vec3 X) { return dot(vec3(u_R[0][2], u_R[1][2], u_R[2][2]), X) + u_t.z; }

// Distance in the rendered image from X's projection to this pixel.
float pixel_distance(vec3 X) {
    vec3 x = u_R * X + u_t;
    return length(vec2(u_K.x * x.x / x.z + u_K.z, u_K.y * x.y / x.z + u_K.w) - gl_FragCoord.xy);
}

// Slide a point along the view ray `dir` (camera z = 1) to the depth of view i's point, and look again
// in view i, `iterations` times (impostor.cpu.slide); with `early_out`, stop once the next lookup would
// land within EARLY_OUT_PIXELS texels of the last.
void slide(int i, vec3 dir, int iterations, bool early_out, inout vec3 point, inout vec2 uv) {
    for (int k = 0; k < iterations; ++k) {
        vec3 q = ref_project(i, u_camera_center + virtual_z(point) * dir);
        if (early_out && length(q.xy - uv) < EARLY_OUT_PIXELS) break;
        float d = ref_depth(i, ref_taps(q.xy));
        if (d <= 0.0) break;
        point = ref_unproject(i, q.xy, d);
        uv = q.xy;
    }
}

// Any bundle view j from the table (for fallbacks beyond this frame's candidates).
vec3 table_project(int j, vec3 X, out vec3 center) {
    vec4 r0 = texelFetch(u_view_table, ivec2(0, j), 0), r1 = texelFetch(u_view_table, ivec2(1, j), 0);
    vec4 r2 = texelFetch(u_view_table, ivec2(2, j), 0), k = texelFetch(u_view_table, ivec2(3, j), 0);
    center = texelFetch(u_view_table, ivec2(4, j), 0).xyz;
    vec3 x = vec3(dot(r0.xyz, X) + r0.w, dot(r1.xyz, X) + r1.w, dot(r2.xyz, X) + r2.w);
    return vec3(k.x * x.x / x.z + k.z, k.y * x.y / x.z + k.w, x.z);
}

float layer_depth(int layer, Taps t) {
    float d00 = texelFetch(u_ref_depth, ivec3(t.p0, layer), 0).r;
    float d10 = texelFetch(u_ref_depth, ivec3(t.p0 + ivec2(1, 0), layer), 0).r;
    float d01 = texelFetch(u_ref_depth, ivec3(t.p0 + ivec2(0, 1), layer), 0).r;
    float d11 = texelFetch(u_ref_depth, ivec3(t.p0 + ivec2(1, 1), layer), 0).r;
    if (!t.inside || d00 <= 0.0 || d10 <= 0.0 || d01 <= 0.0 || d11 <= 0.0) return -1.0;
    return mix(mix(d00, d10, t.f.x), mix(d01, d11, t.f.x), t.f.y);
}

// The view (of all) that sees X with the smallest angle to the viewer, or -1.
int fallback_view(vec3 X, float eps, out vec3 color, out vec3 normal) {
    int best = -1;
    float best_angle = 1e30;
    color = vec3(0.0);
    normal = vec3(0.0);
    for (int j = 0; j < u_view_count; ++j) {
        vec3 c;
        vec3 q = table_project(j, X, c);
        Taps t = ref_taps(q.xy);
        float d = layer_depth(j, t);
        vec3 a = c - X, b = u_camera_center - X;
        float angle = acos(clamp(dot(a, b) / (length(a) * length(b)), -1.0, 1.0));
        if (d > 0.0 && abs(q.z - d) < eps && angle < best_angle) {
            best_angle = angle; best = j; color = layer_color(j, t); normal = layer_normal(j, t);
        }
    }
    return best;
}
