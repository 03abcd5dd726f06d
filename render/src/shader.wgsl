// Instanced unit meshes with Lambert lighting from a headlight and a fixed
// overhead light, plus ambient, evaluated per vertex (Gouraud): on a software
// rasteriser the per-pixel work is most of the frame, and at 128x128 pixels
// per-pixel lighting would look the same. Colours are used as given (no sRGB
// conversion), as MuJoCo's own renderer does.

struct Uniforms {
    clip_from_world: mat4x4<f32>,
    to_headlight: vec4<f32>,
    to_sun: vec4<f32>,
    // ambient, headlight diffuse, overhead diffuse, unused
    light_weights: vec4<f32>,
};

@group(0) @binding(0) var<uniform> uniforms: Uniforms;

struct VertexInput {
    @location(0) position: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) world_row0: vec4<f32>,
    @location(3) world_row1: vec4<f32>,
    @location(4) world_row2: vec4<f32>,
    @location(5) normal_row0: vec4<f32>,
    @location(6) normal_row1: vec4<f32>,
    @location(7) normal_row2: vec4<f32>,
    @location(8) rgba: vec4<f32>,
};

struct VertexOutput {
    @builtin(position) clip_position: vec4<f32>,
    @location(0) rgb: vec3<f32>,
};

@vertex
fn vs_main(input: VertexInput) -> VertexOutput {
    let local = vec4<f32>(input.position, 1.0);
    let world = vec3<f32>(
        dot(input.world_row0, local),
        dot(input.world_row1, local),
        dot(input.world_row2, local),
    );
    let normal = vec3<f32>(
        dot(input.normal_row0.xyz, input.normal),
        dot(input.normal_row1.xyz, input.normal),
        dot(input.normal_row2.xyz, input.normal),
    );
    let n = normalize(normal);
    let w = uniforms.light_weights;
    let light = w.x
        + w.y * max(dot(n, uniforms.to_headlight.xyz), 0.0)
        + w.z * max(dot(n, uniforms.to_sun.xyz), 0.0);
    var output: VertexOutput;
    output.clip_position = uniforms.clip_from_world * vec4<f32>(world, 1.0);
    output.rgb = min(input.rgba.rgb * light, vec3<f32>(1.0));
    return output;
}

@fragment
fn fs_main(input: VertexOutput) -> @location(0) vec4<f32> {
    return vec4<f32>(input.rgb, 1.0);
}
