// The render targets every impostor program writes (impostor/gl.py attaches them in this order).
layout(location = 0) out vec4 out_color;
layout(location = 1) out float out_z;
layout(location = 2) out float out_source;
layout(location = 3) out vec4 out_w0;
layout(location = 4) out vec4 out_w1;
layout(location = 5) out vec4 out_normal;
