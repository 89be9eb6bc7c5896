// The source mesh with vertex colors and the capture's Lambert shading (the baseline).
uniform vec3 u_camera_center;
uniform vec3 u_light_dir;
uniform float u_ambient;
uniform bool u_lit;
in vec3 v_world;
in vec3 v_normal;
in vec3 v_color;
in float v_z;
void main() {
    vec3 c = v_color;
    if (u_lit) {
        vec3 n = normalize(v_normal);
        if (dot(n, u_camera_center - v_world) < 0.0) n = -n;
        c *= u_ambient + (1.0 - u_ambient) * max(dot(n, u_light_dir), 0.0);
    }
    out_color = vec4(c, 1.0);
    out_z = v_z;
    out_source = -1.0;
    out_w0 = vec4(1.0, 0.0, 0.0, 0.0);
    out_w1 = vec4(0.0);
    out_normal = vec4(v_normal, 0.0);
}
