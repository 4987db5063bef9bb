// p2v report viewer: every 3D view of a page drawn by one three.js renderer (one WebGL
// context, scissored into each view's <div>), views of a group sharing one camera so that they
// turn together. Page data: <script type="application/json" id="p2v-data">, arrays zlib-
// compressed and base64-encoded (inflated with the browser's DecompressionStream, no request).
// window.p2vStatus tells a test (or a curious user) what happened: ready, frames, views, error.
(function () {
  'use strict';
  const status = (window.p2vStatus = { ready: false, frames: 0, views: 0, error: null });
  window.addEventListener('error', (e) => { status.error = String(e.message || e); });
  window.addEventListener('unhandledrejection', (e) => { status.error = String(e.reason); });

  function bytes(b64) {
    const bin = atob(b64);
    const out = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
    return out;
  }

  async function inflate(b64, Type) {
    const stream = new Blob([bytes(b64)]).stream().pipeThrough(new DecompressionStream('deflate'));
    return new Type(await new Response(stream).arrayBuffer());
  }

  function dequantize(q, lo, hi) {
    const out = new Float32Array(q.length);
    for (let i = 0; i < q.length; i++) {
      const k = i % 3;
      out[i] = lo[k] + (q[i] / 65535) * (hi[k] - lo[k]);
    }
    return out;
  }

  // Exposed faces of the voxels with p >= threshold: [normal, four corners] per direction.
  const FACES = [
    [[1, 0, 0], [[1, 0, 0], [1, 1, 0], [1, 1, 1], [1, 0, 1]]],
    [[-1, 0, 0], [[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0]]],
    [[0, 1, 0], [[0, 1, 0], [0, 1, 1], [1, 1, 1], [1, 1, 0]]],
    [[0, -1, 0], [[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]]],
    [[0, 0, 1], [[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]]],
    [[0, 0, -1], [[0, 0, 0], [0, 1, 0], [1, 1, 0], [1, 0, 0]]],
  ];

  function voxelGeometry(vol, r, threshold, levels, t, s) {
    const q = Math.max(1, Math.round(threshold * levels));  // stored floor(p * levels): p >= k / levels <=> stored >= k
    const occ = (x, y, z) => x >= 0 && y >= 0 && z >= 0 && x < r && y < r && z < r && vol[(x * r + y) * r + z] >= q;
    let faces = 0;
    const cells = [];
    for (let x = 0; x < r; x++)
      for (let y = 0; y < r; y++)
        for (let z = 0; z < r; z++) {
          if (!occ(x, y, z)) continue;
          let mask = 0;
          for (let f = 0; f < 6; f++) {
            const n = FACES[f][0];
            if (!occ(x + n[0], y + n[1], z + n[2])) { mask |= 1 << f; faces++; }
          }
          if (mask) cells.push(x, y, z, mask);
        }
    const pos = new Float32Array(faces * 18), nor = new Float32Array(faces * 18);
    const h = s / r;
    let k = 0;
    for (let c = 0; c < cells.length; c += 4) {
      const [x, y, z, mask] = cells.slice(c, c + 4);
      for (let f = 0; f < 6; f++) {
        if (!(mask & (1 << f))) continue;
        const [n, corners] = FACES[f];
        for (const i of [0, 1, 2, 0, 2, 3]) {
          const p = corners[i];
          pos[k] = t[0] + (x + p[0]) * h; pos[k + 1] = t[1] + (y + p[1]) * h; pos[k + 2] = t[2] + (z + p[2]) * h;
          nor[k] = n[0]; nor[k + 1] = n[1]; nor[k + 2] = n[2];
          k += 3;
        }
      }
    }
    const g = new THREE.BufferGeometry();
    g.setAttribute('position', new THREE.BufferAttribute(pos, 3));
    g.setAttribute('normal', new THREE.BufferAttribute(nor, 3));
    return g;
  }

  async function buildLayer(layer) {
    const color = new THREE.Color(layer.color || '#6f9fd8');
    if (layer.type === 'voxels') {
      const vol = await inflate(layer.data, Uint8Array);
      const mat = new THREE.MeshLambertMaterial({ color, side: THREE.DoubleSide });
      const mesh = new THREE.Mesh(new THREE.BufferGeometry(), mat);
      mesh.userData.rebuild = (thr) => {
        mesh.geometry.dispose();
        mesh.geometry = voxelGeometry(vol, layer.r, thr, layer.levels || 255, layer.translate, layer.scale);
      };
      return mesh;
    }
    if (layer.type === 'mesh') {
      const g = new THREE.BufferGeometry();
      g.setAttribute('position', new THREE.BufferAttribute(dequantize(await inflate(layer.v, Uint16Array), layer.lo, layer.hi), 3));
      g.setIndex(new THREE.BufferAttribute(await inflate(layer.f, layer.index32 ? Uint32Array : Uint16Array), 1));
      g.computeVertexNormals();
      return new THREE.Mesh(g, new THREE.MeshStandardMaterial({ color, roughness: 0.75, metalness: 0.0, side: THREE.DoubleSide }));
    }
    if (layer.type === 'points') {
      const g = new THREE.BufferGeometry();
      g.setAttribute('position', new THREE.BufferAttribute(dequantize(await inflate(layer.v, Uint16Array), layer.lo, layer.hi), 3));
      return new THREE.Points(g, new THREE.PointsMaterial({ color, size: layer.size || 2, sizeAttenuation: false }));
    }
    if (layer.type === 'lines') {
      const g = new THREE.BufferGeometry();
      g.setAttribute('position', new THREE.BufferAttribute(await inflate(layer.v, Float32Array), 3));
      return new THREE.LineSegments(g, new THREE.LineBasicMaterial({ color }));
    }
    throw new Error('unknown layer type ' + layer.type);
  }

  function cameraPose(fit, fov) {
    const d = (fit.radius / Math.sin(((fov / 2) * Math.PI) / 180)) * 1.05;
    const az = ((fit.azimuth ?? 30) * Math.PI) / 180, el = ((fit.elevation ?? 25) * Math.PI) / 180;
    const c = new THREE.Vector3(...fit.center);
    return [c.clone().add(new THREE.Vector3(Math.cos(el) * Math.cos(az), Math.sin(el), Math.cos(el) * Math.sin(az)).multiplyScalar(d)), c, d];
  }

  let renderer = null;
  const views = [], groups = [], voxelMeshes = [];
  let pending = false, threshold = 0.3;

  function requestRender() {
    if (!pending) { pending = true; requestAnimationFrame(renderAll); }
  }

  function renderAll() {
    pending = false;
    const W = document.documentElement.clientWidth, H = document.documentElement.clientHeight;
    const size = renderer.getSize(new THREE.Vector2());
    if (size.x !== W || size.y !== H) renderer.setSize(W, H, true);
    renderer.setScissorTest(false);
    renderer.setClearColor(0xffffff, 0);  // a scene's background stays set as clear colour after its render
    renderer.clear();
    renderer.setScissorTest(true);
    let drawn = 0;
    for (const v of views) {
      const r = v.el.getBoundingClientRect();
      if (r.bottom < 0 || r.top > H || r.right < 0 || r.left > W || r.width < 2 || r.height < 2) continue;
      renderer.setViewport(r.left, H - r.bottom, r.width, r.height);
      renderer.setScissor(r.left, H - r.bottom, r.width, r.height);
      const cam = v.group.camera;
      cam.aspect = r.width / r.height;
      cam.updateProjectionMatrix();
      v.light.position.copy(cam.position).add(cam.up.clone().multiplyScalar(0.3 * cam.position.distanceTo(v.group.target)));
      v.light.target.position.copy(v.group.target);
      renderer.render(v.scene, cam);
      drawn++;
    }
    status.frames++;
    status.views = drawn;
  }

  function fitGroup(group, fit) {
    const [pos, c, d] = cameraPose(fit, group.camera.fov);
    group.camera.position.copy(pos);
    group.camera.near = d / 200;
    group.camera.far = d * 20;
    group.target.copy(c);
    for (const ctl of group.controls) { ctl.target.copy(c); ctl.update(); }
    requestRender();
  }

  function setThreshold(thr) {
    threshold = thr;
    for (const m of voxelMeshes) m.userData.rebuild(thr);
    const label = document.getElementById('threshold-value');
    if (label) label.textContent = thr.toFixed(2);
    requestRender();
  }

  async function main() {
    const data = JSON.parse(document.getElementById('p2v-data').textContent);
    threshold = data.threshold ?? 0.3;
    const canvas = document.getElementById('gl');
    renderer = new THREE.WebGLRenderer({ canvas, antialias: true, alpha: true });  // throws without WebGL: the page says so
    renderer.setPixelRatio(window.devicePixelRatio || 1);
    renderer.setClearColor(0xffffff, 0);
    for (const gd of data.groups) {
      const group = { camera: new THREE.PerspectiveCamera(35, 1, 0.01, 100), target: new THREE.Vector3(), controls: [], fits: gd.fits };
      groups.push(group);
      for (const vd of gd.views) {
        const el = document.getElementById(vd.el);
        const scene = new THREE.Scene();
        scene.background = new THREE.Color(vd.background || '#f3f4f6');
        scene.add(new THREE.HemisphereLight(0xffffff, 0x8a8f99, 0.55));
        const light = new THREE.DirectionalLight(0xffffff, 0.7);
        scene.add(light, light.target);
        for (const ld of vd.layers) {
          const obj = await buildLayer(ld);
          obj.userData.tag = ld.tag || '';
          if (ld.type === 'voxels') voxelMeshes.push(obj);
          scene.add(obj);
        }
        const ctl = new THREE.OrbitControls(group.camera, el);
        ctl.addEventListener('change', () => {
          for (const other of group.controls) if (other !== ctl) other.target.copy(ctl.target);
          group.target.copy(ctl.target);
          requestRender();
        });
        group.controls.push(ctl);
        views.push({ el, scene, light, group });
      }
      fitGroup(group, gd.fits[gd.fits.initial || 'object']);
    }
    setThreshold(threshold);
    const slider = document.getElementById('threshold');
    if (slider) slider.addEventListener('input', () => setThreshold(parseFloat(slider.value)));
    for (const box of document.querySelectorAll('input[data-tag]')) {
      const apply = () => {
        for (const v of views) v.scene.traverse((o) => { if (o.userData.tag === box.dataset.tag) o.visible = box.checked; });
        requestRender();
      };
      box.addEventListener('change', apply);
      apply();
    }
    for (const btn of document.querySelectorAll('button[data-fit]')) {
      btn.addEventListener('click', () => { for (const g of groups) if (g.fits[btn.dataset.fit]) fitGroup(g, g.fits[btn.dataset.fit]); });
    }
    window.addEventListener('resize', requestRender);
    window.addEventListener('scroll', requestRender, { passive: true });
    renderAll();
    status.ready = true;
  }

  main().catch((e) => {
    status.error = String((e && e.stack) || e);
    status.ready = true;
    const note = document.getElementById('viewer-error');
    if (note) { note.textContent = 'The 3D view could not start in this browser: ' + String((e && e.message) || e); note.style.display = 'block'; }
  });
})();
