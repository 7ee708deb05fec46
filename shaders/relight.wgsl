// Relighting pass: an ABTF on a mesh, lit by directional and point lights.
//
// A line-by-line transcription of src/render/shade.rs, of
// lighting::Grid::weights (the one definition of grid interpolation: φ wrap,
// pole plane, clamps, horizon fade) and of lighting::Triangulation::weights_at
// (scattered tables: barycentric weights in the triangle holding the
// projected light, found through a bucket grid; outside the hull the nearest
// hull point); the CPU reference renderer runs the same math and the tests
// hold the two to 1/255 mean, 4/255 max.
//
// The lighting table is one u32 buffer (render::gpu::table_words): word 0 is
// the mode (0 grid, 1 scattered), words 1 and 2 the offsets of the θ and φ
// axes (f32 bits), word 3 the offset of the triangulation
// (lighting::Triangulation::gpu_words: offsets inside it are absolute).
//
// Planes live in a texture array (rgba16float, filterable everywhere) holding
// only the situations the frame can reach; remap[situation] is the layer, or
// MISSING. The pole plane (mean of the first θ ring) is one more layer.

const MISSING: u32 = 0xffffffffu;
// sin(HORIZON_FADE_DEG = 2°): the horizon fade of lighting::horizon_visibility.
const SIN_HORIZON_FADE: f32 = 0.034899496702500969;
const HALF_PI: f32 = 1.5707963267948966;
// Smallest barycentric coordinate still inside a triangle: looser than the
// CPU's 1e-12 for f32 rounding; the bucket grid pads triangle boxes by 1e-5
// so such points are still found.
const INSIDE_TOL: f32 = 1e-5;

struct Frame {
    clip_from_world: mat4x4<f32>,
    exposure: f32,
    n_lights: u32,
    n_theta: u32,
    n_phi: u32,
    // Azimuth offset of the texture: the tangent-frame light turns by it.
    az_cos: f32,
    az_sin: f32,
    pole_layer: u32,
    encode_srgb: u32,
};

struct Light {
    // xyz: direction toward the light (w = 0) or position in mm (w = 1).
    pos: vec4<f32>,
    // x: intensity, y: reference distance² (point lights).
    params: vec4<f32>,
};

@group(0) @binding(0) var<uniform> frame: Frame;
@group(0) @binding(1) var<storage, read> lights: array<Light>;
@group(0) @binding(2) var<storage, read> table: array<u32>;
@group(0) @binding(4) var<storage, read> remap: array<u32>;
@group(0) @binding(5) var planes: texture_2d_array<f32>;
@group(0) @binding(6) var samp: sampler;

struct VertexIn {
    @location(0) position: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) tangent: vec4<f32>,
    @location(3) uv: vec2<f32>,
};

struct VertexOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) tangent: vec4<f32>,
    @location(3) uv: vec2<f32>,
};

@vertex
fn vs_main(v: VertexIn) -> VertexOut {
    var o: VertexOut;
    o.clip = frame.clip_from_world * vec4<f32>(v.position, 1.0);
    o.world = v.position;
    o.normal = v.normal;
    o.tangent = v.tangent;
    o.uv = v.uv;
    return o;
}

fn thetas(i: u32) -> f32 {
    return bitcast<f32>(table[table[1] + i]);
}

fn phis(i: u32) -> f32 {
    return bitcast<f32>(table[table[2] + i]);
}

fn wrap_deg(a: f32) -> f32 {
    var w = a - 360.0 * floor(a / 360.0);
    if (w >= 360.0 || w < 0.0) {
        w = 0.0;
    }
    return w;
}

// Number of grid φ ≤ phi (partition_point).
fn phi_partition(phi: f32) -> u32 {
    var lo = 0u;
    var hi = frame.n_phi;
    loop {
        if (lo >= hi) { break; }
        let mid = (lo + hi) / 2u;
        if (phis(mid) <= phi) { lo = mid + 1u; } else { hi = mid; }
    }
    return lo;
}

fn theta_partition(theta: f32) -> u32 {
    var lo = 0u;
    var hi = frame.n_theta;
    loop {
        if (lo >= hi) { break; }
        let mid = (lo + hi) / 2u;
        if (thetas(mid) <= theta) { lo = mid + 1u; } else { hi = mid; }
    }
    return lo;
}

struct Cell {
    i0: u32,
    i1: u32,
    t: f32,
};

// lighting::phi_cell: the wrapping cell around phi in [0, 360).
fn phi_cell(phi: f32) -> Cell {
    let n = frame.n_phi;
    if (n <= 1u) {
        return Cell(0u, 0u, 0.0);
    }
    let k = phi_partition(phi);
    var j0: u32;
    var j1: u32;
    var start: f32;
    var span: f32;
    if (k == 0u || k == n) {
        let last = phis(n - 1u);
        start = select(last - 360.0, last, phi >= last);
        j0 = n - 1u;
        j1 = 0u;
        span = phis(0) + 360.0 - last;
    } else {
        j0 = k - 1u;
        j1 = k;
        start = phis(k - 1u);
        span = phis(k) - phis(k - 1u);
    }
    if (!(span > 0.0)) {
        return Cell(j0, j0, 0.0);
    }
    return Cell(j0, j1, clamp((phi - start) / span, 0.0, 1.0));
}

struct Weights {
    idx: vec4<u32>,
    w: vec4<f32>,
    pole: f32,
};

// lighting::Grid::weights_dir for a tangent-frame direction.
fn grid_weights(d: vec3<f32>) -> Weights {
    var out: Weights;
    out.idx = vec4<u32>(0u);
    out.w = vec4<f32>(0.0);
    out.pole = 1.0;
    let len = length(d);
    if (!(len > 0.0) || frame.n_theta == 0u || frame.n_phi == 0u) {
        return out;
    }
    let u = d / len;
    let rho = sqrt(u.x * u.x + u.y * u.y);
    var theta = degrees(atan2(rho, u.z));
    var phi = 0.0;
    if (rho > 0.0) {
        phi = wrap_deg(degrees(atan2(u.y, u.x)));
    }
    // θ from atan2 is in [0, 180]: canonical already. Horizon clamp.
    theta = min(theta, 90.0);
    let pc = phi_cell(phi);
    let nt = frame.n_theta;
    var i0 = 0u;
    var i1 = 0u;
    var tt = 0.0;
    var ring = 1.0;
    if (theta < thetas(0)) {
        ring = clamp(theta / thetas(0), 0.0, 1.0);
    } else if (theta >= thetas(nt - 1u)) {
        i0 = nt - 1u;
        i1 = nt - 1u;
    } else {
        let k = theta_partition(theta);
        i0 = max(k, 1u) - 1u;
        i1 = min(k, nt - 1u);
        let span = thetas(i1) - thetas(i0);
        if (span > 0.0) {
            tt = clamp((theta - thetas(i0)) / span, 0.0, 1.0);
        }
    }
    let tp = pc.t;
    out.w = vec4<f32>(
        ring * (1.0 - tt) * (1.0 - tp),
        ring * (1.0 - tt) * tp,
        ring * tt * (1.0 - tp),
        ring * tt * tp,
    );
    // Grid::index(itheta, iphi) = iphi * n_theta + itheta.
    out.idx = vec4<u32>(
        pc.i0 * nt + i0,
        pc.i1 * nt + i0,
        pc.i0 * nt + i1,
        pc.i1 * nt + i1,
    );
    out.pole = 1.0 - ring;
    return out;
}

// lighting::scattered::project: the azimuthal equidistant projection onto
// the unit disk, θ clamped to 90°; undefined directions are the zenith.
fn project(d: vec3<f32>) -> vec2<f32> {
    let len = length(d);
    if (!(len > 0.0)) {
        return vec2<f32>(0.0);
    }
    let u = d / len;
    let rho = sqrt(u.x * u.x + u.y * u.y);
    let r = min(atan2(rho, u.z), HALF_PI) / HALF_PI;
    if (rho > 0.0) {
        return r * vec2<f32>(u.x, u.y) / rho;
    }
    if (u.z > 0.0) {
        return vec2<f32>(0.0);
    }
    return vec2<f32>(1.0, 0.0);
}

struct Tri3 {
    v: vec3<u32>,
    w: vec3<f32>,
};

fn scat_vertex(h: u32, v: u32) -> vec2<f32> {
    let o = table[h + 1u] + 4u * v;
    return vec2<f32>(bitcast<f32>(table[o]), bitcast<f32>(table[o + 1u]));
}

fn cross2(o: vec2<f32>, a: vec2<f32>, b: vec2<f32>) -> f32 {
    return (a.x - o.x) * (b.y - o.y) - (a.y - o.y) * (b.x - o.x);
}

// lighting::Triangulation::weights_at.
fn scattered_weights(p: vec2<f32>) -> Tri3 {
    var out: Tri3;
    out.v = vec3<u32>(0u);
    out.w = vec3<f32>(0.0);
    let h = table[3];
    let nv = table[h];
    if (nv == 0u) {
        return out;
    }
    if (nv == 1u) {
        out.w = vec3<f32>(1.0, 0.0, 0.0);
        return out;
    }
    let nt = table[h + 3u];
    if (nt > 0u) {
        let nb = i32(table[h + 7u]);
        let lo = bitcast<f32>(table[h + 10u]);
        let inv = bitcast<f32>(table[h + 11u]);
        let ix = clamp(i32(floor((p.x - lo) * inv)), 0, nb - 1);
        let iy = clamp(i32(floor((p.y - lo) * inv)), 0, nb - 1);
        let b = table[h + 8u] + u32(iy * nb + ix);
        let s = table[b];
        let e = table[b + 1u];
        for (var k = s; k < e; k = k + 1u) {
            let to = table[h + 4u] + 4u * table[k];
            let tv = vec3<u32>(table[to], table[to + 1u], table[to + 2u]);
            let a = scat_vertex(h, tv.x);
            let bb = scat_vertex(h, tv.y);
            let c = scat_vertex(h, tv.z);
            let area = cross2(a, bb, c);
            let w = vec3<f32>(cross2(p, bb, c), cross2(p, c, a), cross2(p, a, bb)) / area;
            if (min(w.x, min(w.y, w.z)) >= -INSIDE_TOL) {
                let wc = max(w, vec3<f32>(0.0));
                let sum = wc.x + wc.y + wc.z;
                if (sum > 0.0) {
                    out.v = tv;
                    out.w = wc / sum;
                    return out;
                }
            }
        }
    }
    // Outside the hull: the nearest point of the boundary.
    let nh = table[h + 5u];
    var best = 3.4e38;
    for (var k = 0u; k < nh; k = k + 1u) {
        let so = table[h + 6u] + 2u * k;
        let va = table[so];
        let vb = table[so + 1u];
        let a = scat_vertex(h, va);
        let d = scat_vertex(h, vb) - a;
        let len2 = dot(d, d);
        var t = 0.0;
        if (len2 > 0.0) {
            t = clamp(dot(p - a, d) / len2, 0.0, 1.0);
        }
        let q = a + t * d - p;
        let d2 = dot(q, q);
        if (d2 < best) {
            best = d2;
            out.v = vec3<u32>(va, vb, 0u);
            out.w = vec3<f32>(1.0 - t, t, 0.0);
        }
    }
    return out;
}

fn horizon_visibility(d: vec3<f32>) -> f32 {
    let len = length(d);
    if (!(len > 0.0)) {
        return 0.0;
    }
    return clamp(max(d.z / len, 0.0) / SIN_HORIZON_FADE, 0.0, 1.0);
}

fn any_perpendicular(n: vec3<f32>) -> vec3<f32> {
    var a = vec3<f32>(0.0, 1.0, 0.0);
    if (abs(n.x) < 0.9) {
        a = vec3<f32>(1.0, 0.0, 0.0);
    }
    let p = a - n * dot(n, a);
    let l = length(p);
    if (l > 0.0) {
        return p / l;
    }
    return vec3<f32>(1.0, 0.0, 0.0);
}

fn encode_srgb(c: f32) -> f32 {
    let x = clamp(c, 0.0, 1.0);
    if (x <= 0.0031308) {
        return 12.92 * x;
    }
    return 1.055 * pow(x, 1.0 / 2.4) - 0.055;
}

fn sample_layer(layer: u32, uv: vec2<f32>) -> vec3<f32> {
    return textureSampleLevel(planes, samp, uv, layer, 0.0).rgb;
}

@fragment
fn fs_main(f: VertexOut) -> @location(0) vec4<f32> {
    // Tangent frame (shade::tangent_frame).
    var n = vec3<f32>(0.0, 0.0, 1.0);
    let nl = length(f.normal);
    if (nl > 0.0) {
        n = f.normal / nl;
    }
    let t0 = f.tangent.xyz;
    var t = t0 - n * dot(n, t0);
    let tl = length(t);
    if (tl > 1e-20) {
        t = t / tl;
    } else {
        t = any_perpendicular(n);
    }
    let sgn = select(1.0, -1.0, f.tangent.w < 0.0);
    let b = cross(n, t) * sgn;

    var acc = vec3<f32>(0.0);
    for (var i = 0u; i < frame.n_lights; i = i + 1u) {
        let light = lights[i];
        var l: vec3<f32>;
        var intensity = light.params.x;
        if (light.pos.w > 0.5) {
            let v = light.pos.xyz - f.world;
            let d2 = dot(v, v);
            if (!(d2 > 1e-12)) {
                continue;
            }
            l = v / sqrt(d2);
            intensity = intensity * light.params.y / d2;
        } else {
            l = light.pos.xyz;
        }
        if (!(intensity > 0.0)) {
            continue;
        }
        let x = dot(l, t);
        let y = dot(l, b);
        let lt = vec3<f32>(frame.az_cos * x - frame.az_sin * y, frame.az_sin * x + frame.az_cos * y, dot(l, n));
        let scale = horizon_visibility(lt) * intensity;
        if (!(scale > 0.0)) {
            continue;
        }
        var c = vec3<f32>(0.0);
        var present = 0.0;
        var missing = 0.0;
        if (table[0] == 1u) {
            // Scattered: up to three vertices, each shared by its members.
            let sw = scattered_weights(project(lt));
            let h = table[3];
            for (var k = 0u; k < 3u; k = k + 1u) {
                let w = sw.w[k];
                if (w > 0.0) {
                    let vo = table[h + 1u] + 4u * sw.v[k];
                    let ms = table[vo + 2u];
                    let mc = table[vo + 3u];
                    let share = w / f32(max(mc, 1u));
                    for (var m = 0u; m < mc; m = m + 1u) {
                        let layer = remap[table[ms + m]];
                        if (layer == MISSING) {
                            missing = missing + share;
                        } else {
                            c = c + share * sample_layer(layer, f.uv);
                            present = present + share;
                        }
                    }
                }
            }
            if (missing > 0.0 && present > 0.0) {
                c = c / present;
            }
            acc = acc + c * scale;
            continue;
        }
        let gw = grid_weights(lt);
        for (var k = 0u; k < 4u; k = k + 1u) {
            let w = gw.w[k];
            if (w > 0.0) {
                let layer = remap[gw.idx[k]];
                if (layer == MISSING) {
                    missing = missing + w;
                } else {
                    c = c + w * sample_layer(layer, f.uv);
                    present = present + w;
                }
            }
        }
        if (gw.pole > 0.0) {
            if (frame.pole_layer == MISSING) {
                missing = missing + gw.pole;
            } else {
                c = c + gw.pole * sample_layer(frame.pole_layer, f.uv);
                present = present + gw.pole;
            }
        }
        // A situation the upload missed (a rounding error from the needed
        // set's margin): renormalize over the ones present.
        if (missing > 0.0 && present > 0.0) {
            c = c / present;
        }
        acc = acc + c * scale;
    }
    var rgb = max(acc * frame.exposure, vec3<f32>(0.0));
    if (frame.encode_srgb != 0u) {
        rgb = vec3<f32>(encode_srgb(rgb.r), encode_srgb(rgb.g), encode_srgb(rgb.b));
    }
    return vec4<f32>(rgb, 1.0);
}
