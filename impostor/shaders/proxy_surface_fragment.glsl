#version 330
// The proxy's first pass (impostor/gl.py): the surface each pixel sees, for the shading pass to read
// (proxy_gbuffer.glsl). The face normal comes from derivatives here, where the quad is one triangle's.
uniform vec3 u_camera_center;
in vec3 v_world;
in float v_z;
layout(location = 0) out vec4 out_point;   // world point, camera z
layout(location = 1) out vec4 out_normal;  // face normal (any length), facing the viewer
void main() {
    vec3 n = cross(dFdx(v_world), dFdy(v_world));
    out_point = vec4(v_world, v_z);
    out_normal = vec4(n * sign(dot(n, u_camera_center - v_world)), 0.0);
}
