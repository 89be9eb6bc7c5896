// The textured-mesh baseline: the photos' colours baked into one texture (impostor/texmesh.py), read
// bilinearly with clamped edges and no mipmaps, as cpu.render_texmesh reads it.
uniform sampler2D u_texture;
in vec3 v_normal;
in vec2 v_uv;
in float v_z;
void main() {
    out_color = vec4(texture(u_texture, v_uv).rgb, 1.0);
    out_z = v_z;
    out_source = -1.0;
    out_w0 = vec4(1.0, 0.0, 0.0, 0.0);
    out_w1 = vec4(0.0);
    out_normal = vec4(v_normal, 0.0);
}
