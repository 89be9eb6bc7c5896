#version 330
uniform mat3 u_R;      // cam_from_world rotation
uniform vec3 u_t;      // cam_from_world translation
uniform mat4 u_proj;   // capture.geometry.gl_projection
in vec3 in_position;
in vec3 in_normal;
out vec3 v_world;
out vec3 v_normal;
out float v_z;
void main() {
    vec3 p_cam = u_R * in_position + u_t;
    v_world = in_position;
    v_normal = in_normal;
    v_z = p_cam.z;  // camera-space z, interpolated perspective-correctly: exact on each triangle
    gl_Position = u_proj * vec4(p_cam, 1.0);
}
