#version 330
// The baselines' vertex shader: `mesh` (vertex colours) and, with TEXTURED defined, `texmesh` (uv).
uniform mat3 u_R;
uniform vec3 u_t;
uniform mat4 u_proj;
in vec3 in_position;
in vec3 in_normal;
#ifdef TEXTURED
in vec2 in_uv;
out vec2 v_uv;
#else
in vec3 in_color;
out vec3 v_color;
#endif
out vec3 v_world;
out vec3 v_normal;
out float v_z;
void main() {
    vec3 p = u_R * in_position + u_t;
    v_world = in_position;
    v_normal = in_normal;
#ifdef TEXTURED
    v_uv = in_uv;
#else
    v_color = in_color;
#endif
    v_z = p.z;
    gl_Position = u_proj * vec4(p, 1.0);
}
