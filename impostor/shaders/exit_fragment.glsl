#version 330
in vec3 v_world;
in float v_z;
out float out_z;
void main() { out_z = v_z; }
