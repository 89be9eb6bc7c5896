// The proxy's surface at this fragment, drawn in one pass over the proxy (the web viewer, after a depth
// pass); proxy_gbuffer.glsl is the two-pass twin impostor/gl.py draws with.
in vec3 v_world;
in float v_z;
struct ProxySurface { vec3 point; float z; vec3 normal; };  // world point, camera z, face normal facing the viewer

ProxySurface proxy_surface() {
    vec3 n = cross(dFdx(v_world), dFdy(v_world));  // the proxy face's plane (derivatives in uniform flow)
    return ProxySurface(v_world, v_z, n * sign(dot(n, u_camera_center - v_world)));
}
