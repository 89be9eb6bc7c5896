#version 330
uniform mat3 u_R;     // virtual camera cam_from_world
uniform vec3 u_t;
uniform mat4 u_proj;  // capture.geometry.gl_projection
in vec3 in_position;
out vec3 v_world;
out float v_z;
void main() {
    vec3 p = u_R * in_position + u_t;
    v_world = in_position;
    v_z = p.z;
    gl_Position = u_proj * vec4(p, 1.0);
}
