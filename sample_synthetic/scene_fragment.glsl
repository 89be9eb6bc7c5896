uniform vec3 u_camera_center;
uniform vec3 u_light_dir;  // world, unit, towards the light
uniform float u_ambient;
uniform bool u_lit;
in vec3 v_world;
in vec3 v_normal;
in float v_z;
layout(location = 0) out vec4 out_color;
layout(location = 1) out float out_z;
layout(location = 2) out vec4 out_normal;
void main() {
    vec3 n = normalize(v_normal);
    if (dot(n, u_camera_center - v_world) < 0.0) n = -n;  // two-sided: normals face the viewer
    float shade = u_lit ? u_ambient + (1.0 - u_ambient) * max(dot(n, u_light_dir), 0.0) : 1.0;
    out_color = vec4(albedo(v_world) * shade, 1.0);
    out_z = v_z;
    out_normal = vec4(n, 1.0);
}
