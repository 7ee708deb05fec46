// abtf-inspect report: WebGL2 relighting viewer (embedded by src/report/html.rs).
//
// Relights the golden mean and the sample (warped into the golden frame,
// divided by its gain) from the light the operator drags, and shows their
// difference. The interpolation weights are a line-by-line transcription of
// `lighting::Grid::weights` and `lighting::horizon_visibility` (Rust, f64;
// JavaScript numbers are f64 too, so both agree to rounding): φ wraps, the
// pole plane (mean of ring 0) fills the cap above the first ring, θ clamps to
// the last ring and to the horizon. The browser test compares the weights
// this file computes with the Rust ones (`#selftest`).
//
// Scattered (dome, .lp) tables: `lighting::Triangulation::weights_at`
// transcribed too, over the triangulation viewer.rs embeds (meta.scattered):
// the azimuthal equidistant projection of the light, barycentric weights of
// the first triangle holding it (INSIDE_TOL as in Rust), else the nearest
// point of the hull boundary; a vertex's weight is split equally among the
// situations it stands for (merged near-duplicates).
//
// Data: window.ABTF_VIEWER_DATA from viewer-data.js (a script, because
// file:// pages may not fetch). Planes are 8-bit sqrt codes with one scale
// per plane, value = (q / 255)^2 * scale, four channel-planes per RGBA8 texel,
// layers of a TEXTURE_2D_ARRAY (see src/report/viewer.rs).
(function () {
  'use strict';

  var GAP = 4; // pixels between panels (html.rs VIEWER_GAP_PX)

  // ---------------------------------------------------------------------
  // Interpolation weights (lighting.rs)
  // ---------------------------------------------------------------------

  // f64::rem_euclid
  function remEuclid(a, b) {
    var r = a % b;
    return r < 0 ? r + Math.abs(b) : r;
  }

  // lighting::wrap_deg
  function wrapDeg(a) {
    var w = remEuclid(a, 360.0);
    return w >= 360.0 ? 0.0 : w;
  }

  // slice::partition_point(|&p| p <= x) on an ascending array
  function countLe(arr, x) {
    var lo = 0, hi = arr.length;
    while (lo < hi) {
      var mid = (lo + hi) >>> 1;
      if (arr[mid] <= x) lo = mid + 1; else hi = mid;
    }
    return lo;
  }

  function clamp(v, a, b) { return v < a ? a : (v > b ? b : v); }

  // lighting::phi_cell
  function phiCell(phis, phi) {
    var n = phis.length;
    if (n <= 1) return [0, 0, 0.0];
    var k = countLe(phis, phi);
    var j0, j1, start, span;
    if (k === 0 || k === n) {
      var last = phis[n - 1];
      start = phi >= last ? last : last - 360.0;
      j0 = n - 1; j1 = 0; span = phis[0] + 360.0 - last;
    } else {
      j0 = k - 1; j1 = k; start = phis[k - 1]; span = phis[k] - phis[k - 1];
    }
    if (isNaN(span) || span <= 0.0 || !isFinite(span)) return [j0, j0, 0.0];
    return [j0, j1, clamp((phi - start) / span, 0.0, 1.0)];
  }

  // lighting::canonical_angles
  function canonicalAngles(thetaDeg, phiDeg) {
    var theta = remEuclid(thetaDeg, 360.0);
    var phi = phiDeg;
    if (theta > 180.0) { theta = 360.0 - theta; phi += 180.0; }
    return [theta, wrapDeg(phi)];
  }

  // lighting::Grid::weights: {idx: [4], w: [4], pole}
  function gridWeights(thetas, phis, thetaDeg, phiDeg) {
    var nT = thetas.length, nP = phis.length;
    var POLE = { idx: [0, 0, 0, 0], w: [0.0, 0.0, 0.0, 0.0], pole: 1.0 };
    if (!isFinite(thetaDeg) || !isFinite(phiDeg) || nT === 0 || nP === 0) return POLE;
    var ca = canonicalAngles(thetaDeg, phiDeg);
    var theta = Math.min(ca[0], 90.0), phi = ca[1];
    var pc = phiCell(phis, phi), j0 = pc[0], j1 = pc[1], tp = pc[2];
    var th = thetas, i0, i1, tt, ring;
    if (theta < th[0]) {
      i0 = 0; i1 = 0; tt = 0.0; ring = clamp(theta / th[0], 0.0, 1.0);
    } else if (theta >= th[nT - 1]) {
      i0 = nT - 1; i1 = nT - 1; tt = 0.0; ring = 1.0;
    } else {
      var k = countLe(th, theta);
      i0 = Math.max(k - 1, 0);
      i1 = Math.min(k, nT - 1);
      var span = th[i1] - th[i0];
      tt = span > 0.0 ? clamp((theta - th[i0]) / span, 0.0, 1.0) : 0.0;
      ring = 1.0;
    }
    var w = [
      ring * (1.0 - tt) * (1.0 - tp),
      ring * (1.0 - tt) * tp,
      ring * tt * (1.0 - tp),
      ring * tt * tp
    ];
    var index = function (it, ip) { return ip * nT + it; };
    var idx = [index(i0, j0), index(i0, j1), index(i1, j0), index(i1, j1)];
    for (var q = 0; q < 4; q++) {
      if (w[q] <= 0.0) { w[q] = 0.0; idx[q] = 0; }
    }
    return { idx: idx, w: w, pole: 1.0 - ring };
  }

  // lighting::horizon_visibility of the direction (θ, φ)
  function horizonVisibility(thetaDeg, fadeDeg) {
    var z = Math.max(Math.cos(thetaDeg * Math.PI / 180.0), 0.0);
    return clamp(z / Math.sin(fadeDeg * Math.PI / 180.0), 0.0, 1.0);
  }

  // lighting::dir_from_angles
  function dirFromAngles(thetaDeg, phiDeg) {
    var t = thetaDeg * (Math.PI / 180.0), p = phiDeg * (Math.PI / 180.0);
    var st = Math.sin(t);
    return [st * Math.cos(p), st * Math.sin(p), Math.cos(t)];
  }

  // lighting::scattered::project: the unit disk, θ clamped to 90°.
  function project(d) {
    var len = Math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
    if (!isFinite(len) || len <= 0.0) return null;
    var x = d[0] / len, y = d[1] / len, z = d[2] / len;
    var rho = Math.sqrt(x * x + y * y);
    var r = Math.min(Math.atan2(rho, z), Math.PI / 2) / (Math.PI / 2);
    if (rho > 0.0) return [r * x / rho, r * y / rho];
    return z > 0.0 ? [0.0, 0.0] : [1.0, 0.0];
  }

  var INSIDE_TOL = 1e-12; // lighting::scattered::INSIDE_TOL

  function cross2(o, a, b) {
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
  }

  // lighting::scattered::Triangulation::weights_at, expanded to situations
  // (ScatteredWeights::expand): {idx: [...], w: [...]}, one entry per
  // situation with a positive weight, in vertex order.
  function scatteredWeightsAt(S, p) {
    var V = S.verts, nv = V.length;
    if (!(isFinite(p[0]) && isFinite(p[1]))) p = [0.0, 0.0];
    var vert, vw;
    if (nv === 0) return { idx: [], w: [] };
    if (nv === 1) {
      vert = [0]; vw = [1.0];
    } else {
      var found = false;
      for (var t = 0; t < S.tris.length && !found; t++) {
        var tri = S.tris[t], a = V[tri[0]], b = V[tri[1]], c = V[tri[2]];
        var area = cross2(a, b, c);
        var w = [cross2(p, b, c) / area, cross2(p, c, a) / area, cross2(p, a, b) / area];
        if (w[0] >= -INSIDE_TOL && w[1] >= -INSIDE_TOL && w[2] >= -INSIDE_TOL) {
          w = w.map(function (x) { return Math.max(x, 0.0); });
          var sum = w[0] + w[1] + w[2];
          if (sum > 0.0 && isFinite(sum)) {
            vert = tri.slice(); vw = w.map(function (x) { return x / sum; });
            found = true;
          }
        }
      }
      if (!found) {
        var best = Infinity, bk = -1, bt = 0.0;
        for (var k = 0; k < S.hull.length; k++) {
          var A = V[S.hull[k][0]], B = V[S.hull[k][1]];
          var dx = B[0] - A[0], dy = B[1] - A[1], len2 = dx * dx + dy * dy;
          var tt = len2 > 0.0 ? clamp(((p[0] - A[0]) * dx + (p[1] - A[1]) * dy) / len2, 0.0, 1.0) : 0.0;
          var qx = A[0] + tt * dx - p[0], qy = A[1] + tt * dy - p[1];
          var d2 = qx * qx + qy * qy;
          if (d2 < best) { best = d2; bk = k; bt = tt; }
        }
        if (bk >= 0) { vert = S.hull[bk].slice(); vw = [1.0 - bt, bt]; } else { vert = [0]; vw = [1.0]; }
      }
    }
    var idx = [], out = [];
    for (var q = 0; q < vert.length; q++) {
      if (!(vw[q] > 0.0)) continue;
      var m = S.members[vert[q]], share = vw[q] / Math.max(m.length, 1);
      for (var j = 0; j < m.length; j++) { idx.push(m[j]); out.push(share); }
    }
    return { idx: idx, w: out };
  }

  // lighting::scattered::Triangulation::weights (θ, φ in degrees)
  function scatteredWeights(S, thetaDeg, phiDeg) {
    if (!isFinite(thetaDeg) || !isFinite(phiDeg)) return scatteredWeightsAt(S, [0.0, 0.0]);
    return scatteredWeightsAt(S, project(dirFromAngles(thetaDeg, phiDeg)) || [0.0, 0.0]);
  }

  window.abtfGridWeights = gridWeights;
  window.abtfScatteredWeights = scatteredWeights;

  // ---------------------------------------------------------------------
  // Page wiring
  // ---------------------------------------------------------------------

  // Layout probe (#layout): where the first screen's parts sit, for the
  // browser test (the defects table must start on the first screen).
  if (location.hash.indexOf('layout') >= 0) {
    window.addEventListener('load', function () {
      var el = document.getElementById('layout');
      var t = document.querySelector('table.defects') || document.getElementById('defects');
      if (!el) return;
      el.textContent = JSON.stringify({
        width: window.innerWidth,
        height: window.innerHeight,
        defects_top: t ? t.getBoundingClientRect().top + window.scrollY : null
      });
      el.hidden = false;
    });
  }

  var D = window.ABTF_VIEWER_DATA;
  var status = document.getElementById('viewer-status');
  var selftestEl = document.getElementById('selftest');
  var selftest = location.hash.indexOf('selftest') >= 0;

  function setStatus(text) { if (status) status.textContent = text; }

  function b64bytes(s) {
    var bin = atob(s);
    var out = new Uint8Array(bin.length);
    for (var i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
    return out;
  }

  function writeSelftest(obj) {
    if (!selftestEl) return;
    obj.errors = (window.__reportErrors || []).slice();
    selftestEl.textContent = JSON.stringify(obj);
    selftestEl.hidden = false;
    document.title = 'selftest:' + (obj.ok ? 'ok' : 'failed');
  }

  if (!D || !document.getElementById('gl')) {
    if (selftest) writeSelftest({ ok: false, viewer: false, reason: 'no viewer data' });
    return;
  }

  var M = D.meta;
  var W = M.width, H = M.height, CH = M.channels;
  var thetas = M.thetas_deg, phis = M.phis_deg;
  // A scattered table (dome, .lp): the triangulation, else null (a grid).
  var SC = M.scattered || null;
  var NTERMS = 8; // weight slots of the shader (a grid uses 4 + the pole plane)
  var canvas = document.getElementById('gl');
  var gl = canvas.getContext('webgl2', { preserveDrawingBuffer: true, antialias: false });
  if (!gl) {
    setStatus('WebGL2 is not available in this browser: the relighting viewer cannot run.');
    if (selftest) writeSelftest({ ok: false, webgl2: false, reason: 'no webgl2' });
    return;
  }

  var goldenBytes = b64bytes(D.golden);
  var sampleBytes = b64bytes(D.sample);
  var maskBytes = b64bytes(D.mask);

  var VS = '#version 300 es\n' +
    'in vec2 aPos; void main() { gl_Position = vec4(aPos, 0.0, 1.0); }\n';
  var FS = '#version 300 es\n' +
    'precision highp float; precision highp int; precision highp sampler2DArray;\n' +
    'uniform highp sampler2DArray uGolden; uniform highp sampler2DArray uSample;\n' +
    'uniform highp sampler2D uMask;\n' +
    'uniform int uIdx[8]; uniform float uWt[8]; uniform float uScaleG[8];\n' +
    'uniform int uIdxS[8]; uniform float uWtS[8]; uniform float uScaleS[8];\n' +
    'uniform int uW; uniform int uH; uniform int uCh; uniform int uTiles; uniform int uGap;\n' +
    'uniform float uExposure; uniform float uVis; uniform float uDiffRange;\n' +
    'out vec4 outColor;\n' +
    'float fetchQ(highp sampler2DArray t, int cp, ivec2 p) {\n' +
    '  int g = cp / 4; int comp = cp - 4 * g; int layer = g / uTiles; int tx = g - layer * uTiles;\n' +
    '  vec4 v = texelFetch(t, ivec3(tx * uW + p.x, p.y, layer), 0);\n' +
    '  float q = comp == 0 ? v.r : (comp == 1 ? v.g : (comp == 2 ? v.b : v.a));\n' +
    '  return q * q;\n' +
    '}\n' +
    'vec4 relight(bool golden, ivec2 p) {\n' +
    '  vec4 acc = vec4(0.0);\n' +
    '  for (int k = 0; k < 8; k++) {\n' +
    '    float w = golden ? uWt[k] : uWtS[k];\n' +
    '    if (w <= 0.0) continue;\n' +
    '    float s = golden ? uScaleG[k] : uScaleS[k];\n' +
    '    int plane = golden ? uIdx[k] : uIdxS[k];\n' +
    '    for (int c = 0; c < 4; c++) {\n' +
    '      if (c >= uCh) break;\n' +
    '      int cp = plane * uCh + c;\n' +
    '      float v = golden ? fetchQ(uGolden, cp, p) : fetchQ(uSample, cp, p);\n' +
    '      acc[c] += w * s * v;\n' +
    '    }\n' +
    '  }\n' +
    '  return acc * uVis;\n' +
    '}\n' +
    'vec3 toRgb(vec4 v) {\n' +
    '  if (uCh == 1) return vec3(v.x);\n' +
    '  if (uCh == 2) return vec3(v.x, v.y, 0.5 * (v.x + v.y));\n' +
    '  return v.rgb;\n' +
    '}\n' +
    'float lum(vec4 v) {\n' +
    '  if (uCh == 1) return v.x;\n' +
    '  if (uCh == 2) return 0.5 * (v.x + v.y);\n' +
    '  return (v.x + v.y + v.z) / 3.0;\n' +
    '}\n' +
    'vec3 srgb(vec3 c) {\n' +
    '  c = clamp(c, 0.0, 1.0);\n' +
    '  return mix(c * 12.92, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(vec3(0.0031308), c));\n' +
    '}\n' +
    'vec3 diverging(float t) {\n' +
    '  t = clamp(t, -1.0, 1.0);\n' +
    '  vec3 neg = vec3(0.02, 0.19, 0.38); vec3 pos = vec3(0.40, 0.0, 0.05);\n' +
    '  return t < 0.0 ? mix(vec3(1.0), neg, -t) : mix(vec3(1.0), pos, t);\n' +
    '}\n' +
    'void main() {\n' +
    '  int fx = int(gl_FragCoord.x); int py = uH - 1 - int(gl_FragCoord.y);\n' +
    '  int panel = fx / (uW + uGap); int px = fx - panel * (uW + uGap);\n' +
    '  if (px >= uW || panel > 2) { outColor = vec4(0.93, 0.93, 0.93, 1.0); return; }\n' +
    '  ivec2 p = ivec2(px, py);\n' +
    '  bool valid = texelFetch(uMask, p, 0).r > 0.5;\n' +
    '  if (panel == 0) { outColor = vec4(srgb(toRgb(relight(true, p)) * uExposure), 1.0); return; }\n' +
    '  if (!valid) {\n' +
    '    float chk = float(((px / 4) + (py / 4)) % 2);\n' +
    '    outColor = vec4(vec3(0.25 + 0.1 * chk), 1.0); return;\n' +
    '  }\n' +
    '  vec4 s = relight(false, p);\n' +
    '  if (panel == 1) { outColor = vec4(srgb(toRgb(s) * uExposure), 1.0); return; }\n' +
    '  vec4 g = relight(true, p);\n' +
    '  outColor = vec4(diverging((lum(s) - lum(g)) * uExposure / uDiffRange), 1.0);\n' +
    '}\n';

  function compile(type, src) {
    var s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) {
      throw new Error('shader: ' + gl.getShaderInfoLog(s));
    }
    return s;
  }

  var prog = gl.createProgram();
  gl.attachShader(prog, compile(gl.VERTEX_SHADER, VS));
  gl.attachShader(prog, compile(gl.FRAGMENT_SHADER, FS));
  gl.linkProgram(prog);
  if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) {
    throw new Error('program: ' + gl.getProgramInfoLog(prog));
  }
  gl.useProgram(prog);

  var buf = gl.createBuffer();
  gl.bindBuffer(gl.ARRAY_BUFFER, buf);
  gl.bufferData(gl.ARRAY_BUFFER, new Float32Array([-1, -1, 3, -1, -1, 3]), gl.STATIC_DRAW);
  var aPos = gl.getAttribLocation(prog, 'aPos');
  gl.enableVertexAttribArray(aPos);
  gl.vertexAttribPointer(aPos, 2, gl.FLOAT, false, 0, 0);

  function arrayTexture(unit, bytes) {
    var t = gl.createTexture();
    gl.activeTexture(gl.TEXTURE0 + unit);
    gl.bindTexture(gl.TEXTURE_2D_ARRAY, t);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texImage3D(gl.TEXTURE_2D_ARRAY, 0, gl.RGBA8, M.tex_width, H, M.layers, 0,
      gl.RGBA, gl.UNSIGNED_BYTE, bytes);
    return t;
  }
  var maxLayers = gl.getParameter(gl.MAX_ARRAY_TEXTURE_LAYERS);
  var maxSize = gl.getParameter(gl.MAX_TEXTURE_SIZE);
  if (M.layers > maxLayers || M.tex_width > maxSize) {
    setStatus('This browser\'s WebGL2 limits (' + maxLayers + ' layers, ' + maxSize +
      ' px) are below what the report needs.');
    if (selftest) writeSelftest({ ok: false, webgl2: true, reason: 'limits' });
    return;
  }
  arrayTexture(0, goldenBytes);
  arrayTexture(1, sampleBytes);
  var maskTex = gl.createTexture();
  gl.activeTexture(gl.TEXTURE2);
  gl.bindTexture(gl.TEXTURE_2D, maskTex);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  gl.texImage2D(gl.TEXTURE_2D, 0, gl.R8, W, H, 0, gl.RED, gl.UNSIGNED_BYTE, maskBytes);

  function U(name) { return gl.getUniformLocation(prog, name); }
  gl.uniform1i(U('uGolden'), 0);
  gl.uniform1i(U('uSample'), 1);
  gl.uniform1i(U('uMask'), 2);
  gl.uniform1i(U('uW'), W);
  gl.uniform1i(U('uH'), H);
  gl.uniform1i(U('uCh'), CH);
  gl.uniform1i(U('uTiles'), M.tiles);
  gl.uniform1i(U('uGap'), GAP);
  var uIdx = U('uIdx'), uWt = U('uWt'), uScaleG = U('uScaleG');
  var uIdxS = U('uIdxS'), uWtS = U('uWtS'), uScaleS = U('uScaleS');
  var uExposure = U('uExposure'), uVis = U('uVis'), uDiffRange = U('uDiffRange');

  var state = { theta: 30.0, phi: 0.0, ev: 0.0, drange: 0.25 };

  // The planes and weights of the light, NTERMS slots: for a grid four
  // situations and the pole plane (plane index M.pole_plane); for a
  // scattered table the situations of up to three vertices. Unused slots
  // weigh 0. (More than NTERMS situations only when merged near-duplicates
  // crowd one light: the largest weights are kept and renormalized.)
  function lightTerms(theta, phi) {
    var gw, idx, w;
    if (SC) {
      var sw = scatteredWeights(SC, theta, phi);
      idx = sw.idx.slice(); w = sw.w.slice();
      if (idx.length > NTERMS) {
        var order = idx.map(function (_, k) { return k; }).sort(function (a, b) { return w[b] - w[a]; }).slice(0, NTERMS);
        var kept = order.map(function (k) { return w[k]; }), tot = kept.reduce(function (a, b) { return a + b; }, 0);
        idx = order.map(function (k) { return idx[k]; }); w = kept.map(function (x) { return x / tot; });
      }
      gw = { idx: idx.slice(), w: w.slice(), pole: 0.0 };
    } else {
      gw = gridWeights(thetas, phis, theta, phi);
      idx = gw.idx.concat([M.pole_plane]);
      w = gw.w.concat([gw.pole]);
    }
    while (idx.length < NTERMS) { idx.push(0); w.push(0.0); }
    return { gw: gw, idx: idx, w: w };
  }

  function exposureOf(terms) {
    var white = 0.0;
    for (var k = 0; k < terms.w.length; k++) white += terms.w[k] * M.white[terms.idx[k]];
    return Math.pow(2.0, state.ev) / (white > 0.0 ? white : 1.0);
  }

  function draw() {
    var t = lightTerms(state.theta, state.phi);
    // The sample as compare judged it: at its own azimuth φ + offset
    // (offset = −azimuth compensation; 0 when compare did not compensate).
    var ts = lightTerms(state.theta, state.phi + (M.sample_phi_offset_deg || 0.0));
    gl.uniform1iv(uIdx, new Int32Array(t.idx));
    gl.uniform1fv(uWt, new Float32Array(t.w));
    gl.uniform1fv(uScaleG, new Float32Array(t.idx.map(function (i) { return M.scale_golden[i]; })));
    gl.uniform1iv(uIdxS, new Int32Array(ts.idx));
    gl.uniform1fv(uWtS, new Float32Array(ts.w));
    gl.uniform1fv(uScaleS, new Float32Array(ts.idx.map(function (i) { return M.scale_sample[i]; })));
    gl.uniform1f(uExposure, exposureOf(t));
    gl.uniform1f(uVis, horizonVisibility(state.theta, M.horizon_fade_deg));
    gl.uniform1f(uDiffRange, state.drange);
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    return t;
  }

  // ---------------------------------------------------------------------
  // Controls: the dome (azimuthal equidistant: centre zenith, rim horizon,
  // +x = φ 0°, up = φ 90°, as the tangent frame's +v points up), sliders.
  // ---------------------------------------------------------------------

  var dome = document.getElementById('dome');
  var dctx = dome ? dome.getContext('2d') : null;
  var el = function (id) { return document.getElementById(id); };

  function domeXY(theta, phi) {
    var R = dome.width / 2 - 10, r = R * theta / 90.0, a = phi * Math.PI / 180.0;
    return [dome.width / 2 + r * Math.cos(a), dome.height / 2 - r * Math.sin(a)];
  }

  function drawDome(terms) {
    if (!dctx) return;
    var cw = dome.width, chh = dome.height, R = cw / 2 - 10;
    dctx.clearRect(0, 0, cw, chh);
    dctx.fillStyle = '#1d2330';
    dctx.beginPath(); dctx.arc(cw / 2, chh / 2, R, 0, 2 * Math.PI); dctx.fill();
    dctx.strokeStyle = '#3a4458';
    for (var ring = 30; ring < 90; ring += 30) {
      dctx.beginPath(); dctx.arc(cw / 2, chh / 2, R * ring / 90, 0, 2 * Math.PI); dctx.stroke();
    }
    var weightOf = {};
    for (var k = 0; k < terms.gw.w.length; k++) if (terms.gw.w[k] > 0) weightOf[terms.gw.idx[k]] = (weightOf[terms.gw.idx[k]] || 0) + terms.gw.w[k];
    var dot = function (i, theta, phi) {
      var xy = domeXY(theta, phi), wv = weightOf[i] || 0;
      dctx.fillStyle = wv > 0 ? 'rgba(255,200,60,' + (0.35 + 0.65 * wv) + ')' : '#7a869e';
      dctx.beginPath(); dctx.arc(xy[0], xy[1], wv > 0 ? 2 + 3 * wv : (SC ? 2.2 : 1.2), 0, 2 * Math.PI); dctx.fill();
    };
    if (SC) {
      // The triangulation's edges, faintly, then the situations.
      dctx.strokeStyle = '#2c3546';
      var R0 = R, cx = cw / 2, cy = chh / 2;
      SC.tris.forEach(function (t) {
        dctx.beginPath();
        for (var q = 0; q <= 3; q++) {
          var v = SC.verts[t[q % 3]], x = cx + R0 * v[0], y = cy - R0 * v[1];
          if (q === 0) dctx.moveTo(x, y); else dctx.lineTo(x, y);
        }
        dctx.stroke();
      });
      SC.dirs_deg.forEach(function (d, i) { dot(i, d[0], d[1]); });
    } else {
      for (var ip = 0; ip < phis.length; ip++) {
        for (var it = 0; it < thetas.length; it++) dot(ip * thetas.length + it, thetas[it], phis[ip]);
      }
    }
    var p = domeXY(state.theta, state.phi);
    dctx.strokeStyle = '#00e5ff'; dctx.lineWidth = 2;
    dctx.beginPath(); dctx.arc(p[0], p[1], 6, 0, 2 * Math.PI); dctx.stroke();
    dctx.lineWidth = 1;
    dctx.fillStyle = '#9aa5b8'; dctx.font = '10px sans-serif';
    dctx.fillText('φ 0°', cw - 28, chh / 2 - 4); dctx.fillText('90°', cw / 2 + 3, 10);
  }

  function describe(terms) {
    var lines = [];
    for (var k = 0; k < terms.gw.w.length; k++) {
      if (terms.gw.w[k] <= 0) continue;
      var i = terms.gw.idx[k], th, ph;
      if (SC) {
        th = SC.dirs_deg[i][0]; ph = SC.dirs_deg[i][1];
      } else {
        th = thetas[i % thetas.length]; ph = phis[Math.floor(i / thetas.length)];
      }
      lines.push('situation ' + i + ': θ ' + th.toFixed(2) + '° φ ' + ph.toFixed(1) + '°: ' + terms.gw.w[k].toFixed(3));
    }
    if (terms.gw.pole > 0) lines.push('pole plane (mean of ring 0): ' + terms.gw.pole.toFixed(3));
    return lines.join('\n');
  }

  function update() {
    var t = draw();
    drawDome(t);
    if (el('theta')) el('theta').value = state.theta;
    if (el('phi')) el('phi').value = state.phi;
    if (el('theta-out')) el('theta-out').textContent = state.theta.toFixed(2);
    if (el('phi-out')) el('phi-out').textContent = state.phi.toFixed(1);
    if (el('ev-out')) el('ev-out').textContent = (state.ev >= 0 ? '+' : '') + state.ev.toFixed(2);
    if (el('drange-out')) el('drange-out').textContent = state.drange.toFixed(2);
    if (el('weights')) el('weights').textContent = describe(t);
  }

  function setLight(theta, phi) {
    state.theta = clamp(theta, 0.0, 90.0);
    state.phi = wrapDeg(phi);
    update();
  }

  if (dome) {
    var dragging = false;
    var fromEvent = function (e) {
      var r = dome.getBoundingClientRect();
      var x = (e.clientX - r.left) * dome.width / r.width - dome.width / 2;
      var y = dome.height / 2 - (e.clientY - r.top) * dome.height / r.height;
      var R = dome.width / 2 - 10;
      var rho = Math.min(Math.sqrt(x * x + y * y) / R, 1.0);
      var phi = rho > 0 ? Math.atan2(y, x) * 180.0 / Math.PI : state.phi;
      setLight(rho * 90.0, phi);
    };
    dome.addEventListener('pointerdown', function (e) { dragging = true; dome.setPointerCapture(e.pointerId); fromEvent(e); });
    dome.addEventListener('pointermove', function (e) { if (dragging) fromEvent(e); });
    dome.addEventListener('pointerup', function () { dragging = false; });
  }
  var bind = function (id, key) {
    var input = el(id);
    if (!input) return;
    input.addEventListener('input', function () {
      state[key] = parseFloat(input.value);
      if (key === 'theta' || key === 'phi') setLight(state.theta, state.phi); else update();
    });
  };
  bind('theta', 'theta'); bind('phi', 'phi'); bind('ev', 'ev'); bind('drange', 'drange');
  var buttons = document.querySelectorAll('button.light');
  for (var b = 0; b < buttons.length; b++) {
    buttons[b].addEventListener('click', function (e) {
      var t = parseFloat(e.currentTarget.getAttribute('data-theta'));
      var p = parseFloat(e.currentTarget.getAttribute('data-phi'));
      setLight(t, p);
      var v = document.getElementById('viewer');
      if (v && v.scrollIntoView) v.scrollIntoView({ behavior: 'smooth' });
    });
  }

  var first = document.querySelector('.jump button.light');
  if (first) {
    setLight(parseFloat(first.getAttribute('data-theta')), parseFloat(first.getAttribute('data-phi')));
  } else {
    setLight(30.0, 0.0);
  }
  setStatus('Viewer ready: ' + M.situations + (SC ? ' situations (scattered, triangulated), ' : ' situations, ') + W + ' × ' + H +
    ' px per panel. Sample panel: warped into the golden frame and divided by its gain; checkered: outside the sample.');

  // ---------------------------------------------------------------------
  // Self-test (#selftest): weights for fixed directions, and pixels read
  // back for two lights, written into #selftest for the browser test.
  // ---------------------------------------------------------------------

  function cpuGolden(terms, x, y) {
    // What the shader computes for the golden panel at pixel (x, y).
    var vis = horizonVisibility(state.theta, M.horizon_fade_deg);
    var acc = [0, 0, 0, 0];
    for (var k = 0; k < terms.w.length; k++) {
      var w = terms.w[k];
      if (w <= 0) continue;
      for (var c = 0; c < CH; c++) {
        var cp = terms.idx[k] * CH + c, g = Math.floor(cp / 4), comp = cp - 4 * g;
        var layer = Math.floor(g / M.tiles), tx = g - layer * M.tiles;
        var q = goldenBytes[((layer * H + y) * M.tex_width + tx * W + x) * 4 + comp] / 255;
        acc[c] += w * M.scale_golden[terms.idx[k]] * q * q;
      }
    }
    var e = exposureOf(terms);
    var v = CH === 1 ? [acc[0], acc[0], acc[0]] : (CH === 2 ? [acc[0], acc[1], 0.5 * (acc[0] + acc[1])] : [acc[0], acc[1], acc[2]]);
    return v.map(function (c) {
      c = clamp(c * vis * e, 0, 1);
      var s = c < 0.0031308 ? c * 12.92 : 1.055 * Math.pow(c, 1 / 2.4) - 0.055;
      return Math.round(s * 255);
    });
  }

  function runSelftest() {
    var out = { ok: false, webgl2: true, width: canvas.width, height: canvas.height };
    if (SC) return runSelftestScattered(out);
    var T = thetas, P = phis, nT = T.length, nP = P.length;
    var ths = [-30, -0.0, 0, 1e-9, T[0] / 2, T[0], nT > 1 ? (T[0] + T[1]) / 2 : T[0] + 1,
      T[nT - 1], T[nT - 1] + 1, 89.99, 90, 95, 135, 180, 181, 270, 400, -400];
    var phs = [-45, 0, P[0], nP > 1 ? (P[0] + P[1]) / 2 : P[0] + 10, P[nP - 1],
      (P[nP - 1] + P[0] + 360) / 2, 359.9999, 360, 725.5];
    var cases = [];
    ths.forEach(function (t) { phs.forEach(function (p) { cases.push([t, p]); }); });
    var seed = 12345;
    var rnd = function () { seed = (seed * 1103515245 + 12345) % 2147483648; return seed / 2147483648; };
    for (var r = 0; r < 200; r++) cases.push([-10 + 110 * rnd(), -20 + 400 * rnd()]);
    out.weights = cases.map(function (c) {
      var g = gridWeights(T, P, c[0], c[1]);
      return [c[0], c[1]].concat(g.idx, g.w, [g.pole]);
    });
    var lightA = [Math.min(30, T[nT - 1]), P[0]];
    var lightB = [T[nT - 1] > 60 ? 70 : T[nT - 1], P[0] + 180];
    renderChecks(out, lightA, lightB);
  }

  // Scattered tables: weights at every situation, half-way between pairs of
  // them, near the zenith, at and below the horizon, and at random lights,
  // as [θ, φ, situation, weight, situation, weight, ...].
  function runSelftestScattered(out) {
    var dirs = SC.dirs_deg, n = dirs.length, cases = [];
    dirs.forEach(function (d) { cases.push([d[0], d[1]]); cases.push([d[0] + 1e-9, d[1]]); });
    for (var i = 0; i + 1 < n; i++) cases.push([(dirs[i][0] + dirs[i + 1][0]) / 2, (dirs[i][1] + dirs[i + 1][1]) / 2]);
    [0, 1e-9, 0.5, 5, 60, 89.99, 90, 95, 135, 180, -30, 400].forEach(function (t) {
      [-45, 0, 90, 180, 270, 359.9999, 725.5].forEach(function (p) { cases.push([t, p]); });
    });
    var seed = 12345;
    var rnd = function () { seed = (seed * 1103515245 + 12345) % 2147483648; return seed / 2147483648; };
    for (var r = 0; r < 200; r++) cases.push([-10 + 110 * rnd(), -20 + 400 * rnd()]);
    out.scattered = true;
    out.weights_scattered = cases.map(function (c) {
      var sw = scatteredWeights(SC, c[0], c[1]), row = [c[0], c[1]];
      for (var k = 0; k < sw.idx.length; k++) row.push(sw.idx[k], sw.w[k]);
      return row;
    });
    // Lights A and B: the situation nearest θ 30° (or the first), and the
    // one farthest from it on the dome.
    var a = 0, b = 0, bestA = Infinity, bestB = -1;
    dirs.forEach(function (d, i) { var e = Math.abs(d[0] - 30); if (e < bestA) { bestA = e; a = i; } });
    var pa = project(dirFromAngles(dirs[a][0], dirs[a][1]));
    dirs.forEach(function (d, i) {
      var p = project(dirFromAngles(d[0], d[1])), e = Math.hypot(p[0] - pa[0], p[1] - pa[1]);
      if (e > bestB) { bestB = e; b = i; }
    });
    renderChecks(out, [dirs[a][0], dirs[a][1]], [dirs[b][0], dirs[b][1]]);
  }

  // Draws lights A and B, compares the golden panel with the CPU
  // transcription and counts the pixels that changed; writes the result.
  function renderChecks(out, lightA, lightB) {
    var read = function () {
      var px = new Uint8Array(canvas.width * canvas.height * 4);
      gl.readPixels(0, 0, canvas.width, canvas.height, gl.RGBA, gl.UNSIGNED_BYTE, px);
      return px;
    };
    var meanOf = function (px, panel) {
      var sum = 0, n = 0;
      for (var y = 0; y < canvas.height; y++) {
        for (var x = panel * (W + GAP); x < panel * (W + GAP) + W; x++) {
          var i = (y * canvas.width + x) * 4;
          sum += px[i] + px[i + 1] + px[i + 2]; n += 3;
        }
      }
      return sum / n;
    };
    setLight(lightA[0], lightA[1]);
    var a = read();
    var termsA = lightTerms(state.theta, state.phi);
    // Shader against the CPU transcription, golden panel, a few pixels.
    var maxDiff = 0, checked = 0;
    for (var sy = 0; sy < 8; sy++) {
      for (var sx = 0; sx < 8; sx++) {
        var x = Math.floor((sx + 0.5) * W / 8), y = Math.floor((sy + 0.5) * H / 8);
        var want = cpuGolden(termsA, x, y);
        var i = ((H - 1 - y) * canvas.width + x) * 4; // readPixels rows are bottom-up
        for (var c = 0; c < 3; c++) maxDiff = Math.max(maxDiff, Math.abs(a[i + c] - want[c]));
        checked++;
      }
    }
    setLight(lightB[0], lightB[1]);
    var bpx = read();
    var changed = 0;
    for (var k = 0; k < a.length; k += 4) {
      if (Math.abs(a[k] - bpx[k]) + Math.abs(a[k + 1] - bpx[k + 1]) + Math.abs(a[k + 2] - bpx[k + 2]) > 3) changed++;
    }
    out.light_a = lightA; out.light_b = lightB;
    out.changed_px = changed;
    out.total_px = canvas.width * canvas.height;
    out.mean_a = [meanOf(a, 0), meanOf(a, 1), meanOf(a, 2)];
    out.mean_b = [meanOf(bpx, 0), meanOf(bpx, 1), meanOf(bpx, 2)];
    out.cpu_checked_px = checked;
    out.cpu_max_diff = maxDiff;
    out.gl_error = gl.getError();
    out.ok = changed > 0 && out.gl_error === 0 && maxDiff <= 3;
    writeSelftest(out);
    // Errors that arrive later (images decoding) are added once more.
    setTimeout(function () { writeSelftest(out); }, 500);
  }

  if (selftest) runSelftest();
})();
