#if defined VERTEX_SHADER
in vec3 in_position;
uniform int u_columns;
uniform int u_rows;
out vec3 v_world;
void main() {  // vertex i -> texel (i % columns, i / columns)
    v_world = in_position;
    vec2 texel = vec2(gl_VertexID % u_columns, gl_VertexID / u_columns) + 0.5;
    gl_Position = vec4(texel / vec2(u_columns, u_rows) * 2.0 - 1.0, 0.0, 1.0);
}
#else
in vec3 v_world;
out vec4 out_color;
void main() { out_color = vec4(albedo(v_world), 1.0); }
#endif
