"""GLSL sources of the renderer (``models.landmarks.renderer``): the head's shader, its shadowed variant
(a second program, so looks without shadows keep their bytes), the eyelashes' and the depth-only pass's.

``VERT`` puts a camera-space vertex through the data engine's pinhole (see the renderer's docstring);
``FRAG`` shades: Lambert + Blinn-Phong key light, a diffuse fill light, ambient, a UV detail map.
"""
VERT = """
#version 330
uniform float fx;
uniform float fy;
uniform float near;
uniform float far;
in vec3 in_pos;
in vec3 in_nrm;
in vec3 in_col;
in float in_spec;
in vec3 in_tex;
out vec3 v_pos;
out vec3 v_nrm;
out vec3 v_col;
out float v_spec;
out vec3 v_tex;
void main() {
    v_pos = in_pos; v_nrm = in_nrm; v_col = in_col; v_spec = in_spec; v_tex = in_tex;
    float w = -in_pos.z;
    float zc = (far + near) / (far - near) * w - 2.0 * far * near / (far - near);
    gl_Position = vec4(fx * in_pos.x, fy * in_pos.y, zc, w);
}
"""

FRAG_IN = """in vec3 v_pos;
in vec3 v_nrm;
in vec3 v_col;
in float v_spec;
in vec3 v_tex;
out vec4 f_color;
"""
FRAG = """
#version 330
uniform vec3 light_dir;
uniform vec3 light_col;
uniform vec3 ambient;
uniform float shininess;
uniform vec3 inside_col;
uniform vec3 fill_dir;
uniform vec3 fill_col;
uniform sampler2D detail;
""" + FRAG_IN + """void main() {
    vec3 n = normalize(v_nrm);
    vec3 view = normalize(-v_pos);
    if (dot(n, view) < 0.0) n = -n;
    if (!gl_FrontFacing) { f_color = vec4(inside_col * (ambient + light_col * 0.3), 1.0); return; }
    float diff = max(dot(n, light_dir), 0.0);
    vec3 h = normalize(light_dir + view);
    float spec = pow(max(dot(n, h), 0.0), shininess) * v_spec;
    vec3 col = v_col * mix(vec3(1.0), 2.0 * texture(detail, v_tex.xy).rgb, v_tex.z);
    f_color = vec4(col * (ambient + light_col * diff + fill_col * max(dot(n, fill_dir), 0.0)) + light_col * spec, 1.0);
}
"""


FRAG_SHADOW = (FRAG.replace("in vec3 v_tex;", "in vec3 v_tex;\nin vec3 v_lpos;\nin float v_ao;", 1)
                .replace("uniform sampler2D detail;", """uniform sampler2D detail;
uniform sampler2D shadow_map;
uniform float shadow_strength;
uniform float shadow_radius;
uniform float shadow_bias;
uniform float occlusion;""")
                .replace("    float diff = max(dot(n, light_dir), 0.0);", """    float diff = max(dot(n, light_dir), 0.0);
    float texel = 1.0 / float(textureSize(shadow_map, 0).x);
    float bias = shadow_bias * (1.0 + 3.0 * (1.0 - diff));
    float lit = 0.0;
    for (int i = -2; i <= 2; i++) for (int j = -2; j <= 2; j++) {
        vec2 at = v_lpos.xy + vec2(i, j) * 0.5 * shadow_radius * texel;
        lit += (v_lpos.z - bias <= texture(shadow_map, at).r) ? 1.0 : 0.0;
    }
    float key = 1.0 - shadow_strength * (1.0 - lit / 25.0);
    float env = mix(1.0, v_ao, occlusion);""")
                .replace("col * (ambient + light_col * diff + fill_col * max(dot(n, fill_dir), 0.0)) + light_col * spec",
                         "col * (env * ambient + key * light_col * diff + env * fill_col * max(dot(n, fill_dir), 0.0))"
                         " + key * light_col * spec"))
VERT_SHADOW = (VERT.replace("in vec3 in_tex;", "in vec3 in_tex;\nin vec3 in_lpos;\nin float in_ao;")
                .replace("out vec3 v_tex;", "out vec3 v_tex;\nout vec3 v_lpos;\nout float v_ao;")
                .replace("v_tex = in_tex;", "v_tex = in_tex; v_lpos = in_lpos; v_ao = in_ao;"))
# eyelashes: lit like the skin (no specular), semi-transparent; the opacity rides in the texture-weight slot
FRAG_LASH = """
#version 330
uniform vec3 light_dir;
uniform vec3 light_col;
uniform vec3 ambient;
""" + FRAG_IN + """void main() {
    vec3 n = normalize(v_nrm);
    if (dot(n, normalize(-v_pos)) < 0.0) n = -n;
    f_color = vec4(v_col * (ambient + light_col * max(dot(n, light_dir), 0.0)), v_tex.z);
}
"""
VERT_DEPTH = """
#version 330
in vec3 in_lpos;
void main() { gl_Position = vec4(in_lpos * 2.0 - 1.0, 1.0); }
"""
FRAG_DEPTH = """
#version 330
void main() { }
"""
