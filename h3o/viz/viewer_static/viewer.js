/* h3o occupancy viewer: draws the scene of the JSON in #h3o-scene (h3o.viz.viewer_scene.scene_payload) with
 * three.js (the global THREE of three.min.js). Voxels are grouped by (layer, class, error code, inside
 * mask_camera); each group is one mesh of its voxels' visible faces, so every switch of the panel only flips
 * visibilities. */
(() => {
  "use strict";
  const errors = [];
  window.h3oErrors = errors;
  const message = document.getElementById("message");
  function fail(text) {
    errors.push(String(text));
    message.hidden = false;
    message.textContent = text;
  }
  window.addEventListener("error", (e) => fail(e.message));

  const t0 = performance.now(), timings = { script_start_ms: t0 };
  const S = JSON.parse(document.getElementById("h3o-scene").textContent);
  if (S.format_version !== 1) {
    fail(`this page was written for viewer format ${S.format_version}; this script reads format 1`);
    return;
  }
  const $ = (id) => document.getElementById(id);
  const names = S.classes.names, FREE = S.classes.free_id, K = names.length;
  const [X, Y, Z] = S.grid.shape, vs = S.grid.voxel_size, r0 = S.grid.range_min;

  // ---------------------------------------------------------------- decode the voxels
  function bytes(b64) {
    const s = atob(b64), a = new Uint8Array(s.length);
    for (let i = 0; i < s.length; i++) a[i] = s.charCodeAt(i);
    return a;
  }
  const n = S.voxels.count;
  const indexView = new DataView(bytes(S.voxels.index).buffer);
  const gt = bytes(S.voxels.gt), pred = bytes(S.voxels.pred), code = bytes(S.voxels.error), inside = bytes(S.voxels.mask);

  const groups = new Map();
  function add(layer, cls, c, m, i) {
    const key = `${layer}/${cls}/${c}/${m}`;
    let g = groups.get(key);
    if (!g) groups.set(key, (g = { layer, cls, code: c, inside: m === 1, items: [] }));
    g.items.push(i);
  }
  for (let i = 0; i < n; i++) {
    if (gt[i] !== FREE) add("gt", gt[i], 0, inside[i], i);
    if (pred[i] !== FREE) add("pred", pred[i], 0, inside[i], i);
    // an error voxel is filtered by its GT class, a false occupied one (code 2) by its predicted class
    add("err", code[i] === 2 ? pred[i] : gt[i], code[i], inside[i], i);
  }

  timings.voxels_ms = performance.now() - t0;

  // ---------------------------------------------------------------- renderer, camera, controls
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ antialias: true });
  } catch (e) {
    fail("WebGL is not available in this browser, so the voxels cannot be drawn.");
    return;
  }
  const view = $("view");
  renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
  renderer.setClearColor(0xf4f4f6);
  view.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  const ext = [X * vs, Y * vs, Z * vs];
  const R = Math.max(ext[0], ext[1]) / 2;
  const camera = new THREE.PerspectiveCamera(45, 1, R * 0.005, R * 20);
  camera.up.set(0, 0, 1);
  camera.position.set(-1.95 * R, -1.25 * R, 1.85 * R);
  const controls = new THREE.OrbitControls(camera, renderer.domElement);
  controls.target.set(0.2 * R, 0.05 * R, -0.15 * R);
  controls.update();
  controls.saveState();

  let pending = false, frames = 0;
  function requestRender() {
    if (pending) return;
    pending = true;
    requestAnimationFrame(() => {
      pending = false;
      render();
      frames += 1;
      if (frames === 1) {
        timings.first_frame_ms = performance.now() - t0;
        document.documentElement.dataset.h3oReady = "1";
      }
    });
  }
  controls.addEventListener("change", requestRender);
  const meshes = [];
  function render() {
    const above = camera.position.z > r0[2] + Z * vs;
    for (const m of meshes) m.geometry.setDrawRange(0, above ? m.geometry.userData.upperIndexCount : Infinity);
    renderer.render(scene, camera);
  }
  function resize() {
    const w = Math.max(1, view.clientWidth), h = Math.max(1, view.clientHeight);
    renderer.setSize(w, h, false);
    camera.aspect = w / h;
    camera.updateProjectionMatrix();
    requestRender();
  }
  new ResizeObserver(resize).observe(view);

  // ---------------------------------------------------------------- drawing
  const srgb = (rgb) => new THREE.Color().setRGB(rgb[0] / 255, rgb[1] / 255, rgb[2] / 255, THREE.SRGBColorSpace);
  const classRGB = (c) => (c < K ? S.classes.colours[c] : [128, 128, 128]);
  const className = (c) => (c < K ? names[c] : `no label (${c})`);
  const errorRGB = (c) => S.errors.colours[S.errors.codes.indexOf(c)];

  // The six faces of a voxel: outward normal, brightness (a light-free shading: the top face keeps the
  // exact class colour) and corners of the unit cube, counter-clockwise seen from outside.
  const FACES = [
    { d: [1, 0, 0], shade: 0.8, c: [[1, -1, -1], [1, 1, -1], [1, 1, 1], [1, -1, 1]] },
    { d: [-1, 0, 0], shade: 0.62, c: [[-1, 1, -1], [-1, -1, -1], [-1, -1, 1], [-1, 1, 1]] },
    { d: [0, 1, 0], shade: 0.72, c: [[1, 1, -1], [-1, 1, -1], [-1, 1, 1], [1, 1, 1]] },
    { d: [0, -1, 0], shade: 0.88, c: [[-1, -1, -1], [1, -1, -1], [1, -1, 1], [-1, -1, 1]] },
    { d: [0, 0, 1], shade: 1.0, c: [[-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]] },
    { d: [0, 0, -1], shade: 0.5, c: [[-1, 1, -1], [1, 1, -1], [1, -1, -1], [-1, -1, -1]] },
  ];
  // a box (the ego car) shaded like the voxels; BoxGeometry's faces come in the order of FACES
  function shadedBox(sx, sy, sz) {
    const geom = new THREE.BoxGeometry(sx, sy, sz);
    const col = new Float32Array(geom.attributes.position.count * 3);
    for (let v = 0; v < geom.attributes.position.count; v++) col.fill(FACES[Math.floor(v / 4)].shade, v * 3, v * 3 + 3);
    geom.setAttribute("color", new THREE.BufferAttribute(col, 3));
    return geom;
  }
  const materials = new Map();
  function material(rgb, map = null) {
    const key = rgb.join(",");
    if (!materials.has(key)) materials.set(key, new THREE.MeshBasicMaterial({ color: srgb(rgb), vertexColors: true, map }));
    return materials.get(key);
  }

  // every face carries a thin darker border, so the voxel grid shows on flat areas
  const B = 16, tex = new Uint8Array(B * B * 4).fill(255);
  for (let v = 0; v < B; v++) for (let u = 0; u < B; u++) if (u === 0 || v === 0 || u === B - 1 || v === B - 1) tex.fill(190, (v * B + u) * 4, (v * B + u) * 4 + 3);
  const border = new THREE.DataTexture(tex, B, B);
  border.magFilter = THREE.NearestFilter;
  border.generateMipmaps = true;
  border.minFilter = THREE.LinearMipmapLinearFilter;
  border.needsUpdate = true;

  // One mesh per group holding only the faces that no voxel of the same group covers: a face between two
  // groups stays, so hiding a group never uncovers a hole in another.
  function voxelFaces(items) {
    const lin = Uint32Array.from(items, (i) => indexView.getUint32(i * 4, true));
    const taken = new Set(lin);
    const exposed = [], bottoms = [];
    for (let j = 0; j < lin.length; j++) {
      const l = lin[j], z = l % Z, y = Math.floor(l / Z) % Y, x = Math.floor(l / (Y * Z));
      for (let f = 0; f < 6; f++) {
        const [dx, dy, dz] = FACES[f].d, nx = x + dx, ny = y + dy, nz = z + dz;
        const outside = nx < 0 || ny < 0 || nz < 0 || nx >= X || ny >= Y || nz >= Z;
        if (outside || !taken.has((nx * Y + ny) * Z + nz)) (f === 5 ? bottoms : exposed).push(l, f);
      }
    }
    // the bottom faces last, so a camera above the grid (which sees none of them) draws only the rest
    const upper = exposed.length / 2;
    for (const v of bottoms) exposed.push(v);
    const nf = exposed.length / 2, h = vs / 2;
    const pos = new Float32Array(nf * 12), col = new Float32Array(nf * 12), uv = new Float32Array(nf * 8);
    const index = nf * 4 > 65535 ? new Uint32Array(nf * 6) : new Uint16Array(nf * 6);
    for (let k = 0; k < nf; k++) {
      const l = exposed[2 * k], F = FACES[exposed[2 * k + 1]];
      const z = l % Z, y = Math.floor(l / Z) % Y, x = Math.floor(l / (Y * Z));
      const cx = r0[0] + (x + 0.5) * vs, cy = r0[1] + (y + 0.5) * vs, cz = r0[2] + (z + 0.5) * vs;
      for (let v = 0; v < 4; v++) {
        const o = (k * 4 + v) * 3, c = F.c[v];
        pos[o] = cx + c[0] * h;
        pos[o + 1] = cy + c[1] * h;
        pos[o + 2] = cz + c[2] * h;
        col.fill(F.shade, o, o + 3);
      }
      uv.set([0, 0, 1, 0, 1, 1, 0, 1], k * 8);
      index.set([k * 4, k * 4 + 1, k * 4 + 2, k * 4, k * 4 + 2, k * 4 + 3], k * 6);
    }
    const geom = new THREE.BufferGeometry();
    geom.setAttribute("position", new THREE.BufferAttribute(pos, 3));
    geom.setAttribute("color", new THREE.BufferAttribute(col, 3));
    geom.setAttribute("uv", new THREE.BufferAttribute(uv, 2));
    geom.setIndex(new THREE.BufferAttribute(index, 1));
    geom.computeBoundingSphere();
    geom.userData.upperIndexCount = upper * 6;
    return geom;
  }
  let faceCount = 0;
  for (const g of groups.values()) {
    const geom = voxelFaces(g.items);
    faceCount += geom.index.count / 6;
    g.mesh = new THREE.Mesh(geom, material(g.layer === "err" ? errorRGB(g.code) : classRGB(g.cls), border));
    meshes.push(g.mesh);
    scene.add(g.mesh);
  }

  timings.meshes_ms = performance.now() - t0;

  const [ex0, ex1, ey0, ey1, ez0, ez1] = S.ego_box;
  const ego = new THREE.Mesh(shadedBox(ex1 - ex0, ey1 - ey0, ez1 - ez0), new THREE.MeshBasicMaterial({ color: 0x3a3f47, vertexColors: true }));
  ego.position.set((ex0 + ex1) / 2, (ey0 + ey1) / 2, (ez0 + ez1) / 2);
  scene.add(ego);

  const bounds = new THREE.LineSegments(new THREE.EdgesGeometry(new THREE.BoxGeometry(...ext)), new THREE.LineBasicMaterial({ color: 0x9a9aa5 }));
  bounds.position.set(r0[0] + ext[0] / 2, r0[1] + ext[1] / 2, r0[2] + ext[2] / 2);
  scene.add(bounds);

  const frustums = new THREE.Group(), images = new THREE.Group();
  const seg = [];
  for (const cam of S.cameras) {
    const [o, tl, tr, br, bl] = cam.corners;
    for (const [a, b] of [[o, tl], [o, tr], [o, br], [o, bl], [tl, tr], [tr, br], [br, bl], [bl, tl]]) seg.push(...a, ...b);
    if (cam.image) {
      const quad = new THREE.BufferGeometry();
      quad.setAttribute("position", new THREE.Float32BufferAttribute([...tl, ...tr, ...br, ...bl], 3));
      quad.setAttribute("uv", new THREE.Float32BufferAttribute([0, 1, 1, 1, 1, 0, 0, 0], 2));
      quad.setIndex([0, 3, 1, 1, 3, 2]);
      const tex = new THREE.TextureLoader().load(cam.image, requestRender, undefined, () => fail(`camera ${cam.name}: the image does not decode`));
      tex.colorSpace = THREE.SRGBColorSpace;
      images.add(new THREE.Mesh(quad, new THREE.MeshBasicMaterial({ map: tex, side: THREE.DoubleSide })));
    }
  }
  if (seg.length) {
    const lines = new THREE.BufferGeometry();
    lines.setAttribute("position", new THREE.Float32BufferAttribute(seg, 3));
    frustums.add(new THREE.LineSegments(lines, new THREE.LineBasicMaterial({ color: 0x20242b })));
  }
  scene.add(frustums, images);

  // ---------------------------------------------------------------- state and panel
  const state = { layer: S.has_gt === false ? "pred" : "gt", maskOnly: S.has_mask, classOn: new Array(256).fill(true), codeOn: { 1: true, 2: true, 3: true, 4: true } };
  const classRows = new Map(), codeRows = new Map();
  const fmt = (v) => v.toLocaleString("en-US");
  const shown = (g) => g.layer === state.layer && (g.inside || !state.maskOnly);

  function update() {
    for (const g of groups.values()) {
      g.mesh.visible = shown(g) && state.classOn[g.cls] && (g.layer !== "err" || state.codeOn[g.code]);
    }
    const perClass = new Map(), perCode = new Map();
    for (const g of groups.values()) {
      if (!shown(g)) continue;
      if (g.layer !== "err" || state.codeOn[g.code]) perClass.set(g.cls, (perClass.get(g.cls) || 0) + g.items.length);
      if (g.layer === "err" && state.classOn[g.cls]) perCode.set(g.code, (perCode.get(g.code) || 0) + g.items.length);
    }
    for (const [c, row] of classRows) {
      const k = perClass.get(c) || 0;
      row.count.textContent = fmt(k);
      row.label.classList.toggle("empty", k === 0);
    }
    for (const [c, row] of codeRows) row.count.textContent = fmt(perCode.get(c) || 0);
    $("errors").hidden = state.layer !== "err";
    document.documentElement.dataset.h3oLayer = state.layer;
    requestRender();
  }

  function row(parent, id, rgb, text, tip, onChange) {
    const label = document.createElement("label");
    const box = document.createElement("input");
    box.type = "checkbox";
    box.id = id;
    box.checked = true;
    box.addEventListener("change", () => onChange(box.checked));
    const swatch = document.createElement("span");
    swatch.className = "swatch";
    swatch.style.background = `rgb(${rgb.join(",")})`;
    const count = document.createElement("span");
    count.className = "count";
    label.append(box, swatch, document.createTextNode(text), count);
    if (tip) label.title = tip;
    parent.appendChild(label);
    return { label, box, count };
  }

  const present = new Set([...groups.values()].map((g) => g.cls));
  const classIds = [...new Set([...names.keys(), ...present])].filter((c) => c !== FREE).sort((a, b) => a - b);
  for (const c of classIds) {
    const iou = S.per_class_iou[c];
    const tip = iou === null || iou === undefined ? "in neither grid" : `IoU of this sample ${iou.toFixed(1)}`;
    classRows.set(c, row($("class-legend"), `class-${c}`, classRGB(c), className(c), tip, (on) => { state.classOn[c] = on; update(); }));
  }
  for (const c of [2, 3, 4, 1]) {
    codeRows.set(c, row($("error-legend"), `err-${c}`, errorRGB(c), S.errors.names[S.errors.codes.indexOf(c)], "", (on) => { state.codeOn[c] = on; update(); }));
  }
  function setAllClasses(on) {
    for (const [c, r] of classRows) { state.classOn[c] = on; r.box.checked = on; }
    update();
  }
  $("classes-all").addEventListener("click", () => setAllClasses(true));
  $("classes-none").addEventListener("click", () => setAllClasses(false));

  function setLayer(layer) {
    state.layer = layer;
    $(`layer-${layer}`).checked = true;
    update();
  }
  for (const l of ["gt", "pred", "err"]) $(`layer-${l}`).addEventListener("change", () => setLayer(l));
  function setMask(on) {
    state.maskOnly = on && S.has_mask;
    $("mask-camera").checked = state.maskOnly;
    update();
  }
  $("mask-camera").addEventListener("change", (e) => setMask(e.target.checked));
  $("mask-row").hidden = !S.has_mask;
  const toggle = (id, obj) => $(id).addEventListener("change", (e) => { obj.visible = e.target.checked; requestRender(); });
  toggle("show-ego", ego);
  toggle("show-cameras", frustums);
  toggle("show-images", images);
  toggle("show-bounds", bounds);
  $("show-cameras").parentElement.hidden = S.cameras.length === 0;
  $("images-row").hidden = images.children.length === 0;
  function resetView() {
    controls.reset();
    requestRender();
  }
  $("reset-view").addEventListener("click", resetView);
  window.addEventListener("keydown", (e) => {
    if (e.ctrlKey || e.metaKey || e.altKey) return;
    const key = e.key.toLowerCase();
    if (key === "1" && S.has_gt !== false) setLayer("gt");
    else if (key === "2") setLayer("pred");
    else if (key === "3" && S.has_gt !== false) setLayer("err");
    else if (key === "m") setMask(!state.maskOnly);
    else if (key === "r") resetView();
  });

  $("title").textContent = S.token;
  const where = S.has_mask ? "inside mask_camera" : "whole grid";
  const miou = S.miou === null ? "n/a" : S.miou.toFixed(1);
  $("summary").textContent = `mIoU of this sample (${where}): ${miou} · ${fmt(n)} voxels occupied in GT or prediction · grid ${X}×${Y}×${Z} at ${vs} m`;
  if (S.has_gt === false) {  // a prediction without ground truth: its layer only
    for (const l of ["gt", "err"]) $(`layer-${l}`).parentElement.hidden = true;
    $(`layer-${state.layer}`).checked = true;
    $("summary").textContent = `prediction without ground truth · ${fmt(n)} voxels occupied · grid ${X}×${Y}×${Z} at ${vs} m`;
  }
  $("source").textContent = S.source;
  update();

  window.h3oViewer = { THREE, renderer, scene, camera, controls, state, groups, timings, faces: () => faceCount, setLayer, setMask, setAllClasses, resetView,
    frames: () => frames, render };
})();
