// Procedural solid albedo: multi-scale colour blotches, dark speckles and fine grain,
// evaluated at the world position so any mesh (no UVs needed) gets SIFT-rich texture.
// Integer hashing keeps it deterministic on every GL implementation.
uniform float u_texture_scale;
uniform uint u_texture_seed;

uvec3 pcg3d(uvec3 v) {
    v = v * 1664525u + 1013904223u;
    v.x += v.y * v.z; v.y += v.z * v.x; v.z += v.x * v.y;
    v ^= v >> 16u;
    v.x += v.y * v.z; v.y += v.z * v.x; v.z += v.x * v.y;
    return v;
}

float hash01(ivec3 p, uint seed) {
    return float(pcg3d(uvec3(p) + uvec3(seed, seed * 7u, seed * 13u)).x >> 8) / 16777216.0;
}

vec3 hash3(ivec3 p, uint seed) {
    return vec3(pcg3d(uvec3(p) + uvec3(seed, seed * 7u, seed * 13u)) >> 8) / 16777216.0;
}

float value_noise(vec3 p, uint seed) {
    vec3 fl = floor(p);
    ivec3 i = ivec3(fl);
    vec3 f = p - fl;
    vec3 w = f * f * f * (f * (f * 6.0 - 15.0) + 10.0);
    float x00 = mix(hash01(i, seed), hash01(i + ivec3(1, 0, 0), seed), w.x);
    float x10 = mix(hash01(i + ivec3(0, 1, 0), seed), hash01(i + ivec3(1, 1, 0), seed), w.x);
    float x01 = mix(hash01(i + ivec3(0, 0, 1), seed), hash01(i + ivec3(1, 0, 1), seed), w.x);
    float x11 = mix(hash01(i + ivec3(0, 1, 1), seed), hash01(i + ivec3(1, 1, 1), seed), w.x);
    return mix(mix(x00, x10, w.y), mix(x01, x11, w.y), w.z);
}

float fbm(vec3 p, uint seed, int octaves) {
    float total = 0.0, amp = 1.0, norm = 0.0;
    for (int o = 0; o < octaves; ++o) {
        total += amp * value_noise(p, seed + uint(o) * 101u);
        norm += amp;
        p *= 2.03;
        amp *= 0.5;
    }
    return total / norm;
}

float cell_distance(vec3 p, uint seed) {  // Worley F1
    ivec3 i = ivec3(floor(p));
    float best = 10.0;
    for (int dz = -1; dz <= 1; ++dz)
    for (int dy = -1; dy <= 1; ++dy)
    for (int dx = -1; dx <= 1; ++dx) {
        ivec3 c = i + ivec3(dx, dy, dz);
        best = min(best, length(vec3(c) + hash3(c, seed) - p));
    }
    return best;
}

vec3 albedo(vec3 world) {
    vec3 q = world * u_texture_scale;
    uint s = u_texture_seed;
    float a = fbm(q * 1.5, s, 4);
    float b = fbm(q * 6.0 + 3.1, s + 1u, 3);
    vec3 col = 0.55 + 0.4 * cos(6.2831853 * (vec3(1.7 * a + 0.3 * b) + vec3(0.0, 0.33, 0.67)));
    col *= mix(0.15, 1.0, smoothstep(0.2, 0.32, cell_distance(q * 6.0, s + 2u)));  // large dark spots
    float dots = 1.0 - smoothstep(0.18, 0.28, cell_distance(q * 22.0, s + 4u));     // small dots,
    col *= 1.0 + dots * (hash01(ivec3(floor(q * 22.0)), s + 5u) > 0.5 ? 0.8 : -0.7);  // light or dark
    col *= 0.8 + 0.4 * value_noise(q * 30.0, s + 3u);  // fine grain, kept below ~4 px at 512^2 (band-limited like optics)
    return clamp(col, 0.03, 0.97);
}
