#version 330
// One triangle over the whole target, on the far plane: with the depth test GREATER against the proxy's
// depth, only the pixels the proxy covers run the shading pass, each once.
void main() {
    vec2 p = vec2(gl_VertexID & 1, gl_VertexID >> 1) * 4.0 - 1.0;
    gl_Position = vec4(p, 1.0, 1.0);
}
