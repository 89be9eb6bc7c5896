// Background behind the object, one fragment per pixel of a pinhole camera: the procedural
// albedo (albedo.glsl, another seed) on a sphere around the object in the world frame ("room"),
// with a table top the object rests on ("table": a disc of the plane z = u_table_z, its pattern
// finer and warmer than the walls'), or on a plane fixed in the camera frame ("turntable"). Unlit:
// it is scenery, not ground truth.
#if defined VERTEX_SHADER
void main() {  // one triangle covering the viewport
    vec2 corner = vec2(gl_VertexID == 1 ? 3.0 : -1.0, gl_VertexID == 2 ? 3.0 : -1.0);
    gl_Position = vec4(corner, 0.0, 1.0);
}
#else
uniform vec4 u_intrinsics;    // fx, fy, cx, cy
uniform mat3 u_world_from_cam;
uniform vec3 u_camera_center; // relative to the room center
uniform float u_extent;       // room: sphere radius; turntable: backdrop distance
uniform bool u_room;
uniform bool u_table;
uniform float u_table_z;      // the table top's height, relative to the room center
uniform float u_table_radius;
out vec4 out_color;

const vec3 TABLE_TINT = vec3(1.0, 0.8, 0.6);
const float TABLE_PATTERN_SCALE = 3.0;
const vec3 TABLE_PATTERN_SHIFT = vec3(17.0, 5.0, 11.0);  // another part of the noise than the walls

// The backdrop leans back (its top is farther): a fronto-parallel plane can coincide with a
// lattice plane of the noise, where the texture shows its grid.
const vec3 BACKDROP_NORMAL = vec3(0.0, 0.33, 0.944);  // unit, camera frame (y down)

vec3 room_point(vec3 ray_cam) {  // where the ray leaves the sphere (the camera is inside it)
    vec3 d = normalize(u_world_from_cam * ray_cam);
    float b = dot(u_camera_center, d);
    float c = dot(u_camera_center, u_camera_center) - u_extent * u_extent;
    return u_camera_center + (-b + sqrt(b * b - c)) * d;
}

void main() {
    // gl_FragCoord is the pixel center in the corner convention; row 0 is the image's top row
    vec3 ray_cam = vec3((gl_FragCoord.xy - u_intrinsics.zw) / u_intrinsics.xy, 1.0);
    if (u_table) {
        vec3 d = u_world_from_cam * ray_cam;
        float t = (u_table_z - u_camera_center.z) / d.z;  // the camera is above the table top
        vec3 p = u_camera_center + t * d;
        if (d.z < 0.0 && length(p.xy) < u_table_radius) {
            out_color = vec4(TABLE_TINT * albedo(TABLE_PATTERN_SCALE * p + TABLE_PATTERN_SHIFT), 1.0);
            return;
        }
    }
    vec3 p = u_room ? room_point(ray_cam) : ray_cam * (u_extent / dot(BACKDROP_NORMAL, ray_cam));
    out_color = vec4(albedo(p), 1.0);
}
#endif
