// The proxy's surface at this pixel, from the first pass (proxy_surface_fragment.glsl); the shading pass
// runs once per covered pixel (impostor/gl.py). proxy_forward.glsl is the one-pass twin (the web viewer).
uniform sampler2D u_proxy_point;
uniform sampler2D u_proxy_normal;
struct ProxySurface { vec3 point; float z; vec3 normal; };  // world point, camera z, face normal facing the viewer

ProxySurface proxy_surface() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    vec4 x = texelFetch(u_proxy_point, p, 0);
    return ProxySurface(x.xyz, x.w, texelFetch(u_proxy_normal, p, 0).xyz);
}
