#version 330
uniform mat3 u_R;
uniform vec3 u_t;
uniform mat4 u_proj;
in vec3 in_position;
in vec3 in_normal;
in vec2 in_uv;
out vec3 v_normal;
out vec2 v_uv;
out float v_z;
void main() {
    vec3 p = u_R * in_position + u_t;
    v_normal = in_normal;
    v_uv = in_uv;
    v_z = p.z;
    gl_Position = u_proj * vec4(p, 1.0);
}
