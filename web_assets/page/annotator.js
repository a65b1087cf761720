// The annotation app's part that runs in the page (installed once per page by annotator/app/_page.py).
//
// viser draws the scene; this script only tunes how, through the handles viser exposes on
// window.__viserMutable (its camera controls, scene, renderer). Each part fails alone and leaves
// viser's own behaviour in place.
//
// 1. Zoom towards the pointer (camera-controls' dollyToCursor), not to the orbit centre.
// 2. Keeping up without a GPU: every frame's main-thread cost is measured (the time from the end
//    of the render call until the page runs again); when a full frame costs more than SLOW_MS, the
//    scan's two point clouds are drawn thinned to a point budget (their first points: the server
//    sends them shuffled) while the camera moves, a stroke is painted, a click waits or a mask
//    blinks, and in full once idle; while idle, a frame that would draw what the screen shows
//    already (viser's 1 Hz heartbeat: same objects, poses, buffers, materials, textures, camera and
//    canvas) is skipped, but one every SAFETY_MS is drawn. With a GPU the full frames are cheap:
//    nothing changes.
//    (window.__annPage.forceThin = true thins as on a slow page: the browser tests use it.)
//    The stroke catcher (the invisible sphere that takes ctrl-drags) is left out of every frame
//    (hidden for the draw only, so it still takes the drags): drawn, a screen-filling sphere cost
//    software WebGL more than the whole scan.
// 3. The range image: crisp pixels when zoomed in (nearest filter); in its view the left drag pans.
// 4. "/" puts the cursor in the Find class box; Enter or Escape there gives the keys back. The
//    number keys (with Shift or not) reach the app as their digits on any keyboard layout.
// 5. When the connection to the server is lost, "Connecting..." becomes "Server stopped" with what to do.
(() => {
  const A = (window.__annPage = window.__annPage || {});
  if (A.installed) return;
  A.installed = true;
  const SLOW_MS = 60, TARGET_MS = 40, MIN_POINTS = 3000, IDLE_MS = 350, CLICK_MS = 1500;
  const SAFETY_MS = 4000;
  const S = (A.state = {slow: false, fullMs: null, thinnedMs: null, perPoint: null, budget: null, thinned: 0, full: 0,
                        skipped: 0, digitsMapped: 0, stroke: false, view: "3d", disconnected: false, installed: false, errors: []});
  const now = () => performance.now();
  let lastMove = -1e9, lastPointer = -1e9, lastDrawn = 0, idleTimer = null;
  let camKey = "", drawnNow = 0, thinnedNow = false, hidden = [];
  const fail = (where, e) => { if (S.errors.length < 20) S.errors.push(where + ": " + (e && e.message || e)); };

  const clouds = (M) => {
    const out = [];
    for (const name of ["/scan", "/scan_unlabelled"]) {
      const node = M.nodeRefFromName[name];
      if (node) node.traverse((o) => { if (o.isPoints && o.geometry && o.geometry.attributes.position) out.push(o); });
    }
    return out;
  };
  const transient = (t) => t - lastMove < IDLE_MS || S.stroke || t - lastPointer < CLICK_MS;
  const active = (M, t) => transient(t) || !!M.nodeRefFromName["/mask"];  // a mask preview blinks
  const camSig = (cam) => cam ? cam.position.toArray().concat(cam.quaternion.toArray(), [cam.fov])
    .map((v) => v.toFixed(4)).join(",") : "";

  function beforeRender(M) {
    const t = now();
    const key = camSig(M.camera);
    if (key !== camKey) { camKey = key; lastMove = t; }
    const pts = clouds(M);
    const total = pts.reduce((n, p) => n + p.geometry.attributes.position.count, 0);
    const thin = (S.slow || A.forceThin) && (S.perPoint || A.forceThin) && active(M, t);
    const frac = thin ? Math.min(1, Math.max(MIN_POINTS, TARGET_MS / (S.perPoint || 1)) / Math.max(total, 1)) : 1;
    drawnNow = 0;
    for (const p of pts) {
      const n = p.geometry.attributes.position.count;
      const k = frac >= 1 ? Infinity : Math.ceil(n * frac);
      p.geometry.setDrawRange(0, k);
      drawnNow += Math.min(n, k);
    }
    thinnedNow = frac < 1;
    S.budget = thinnedNow ? drawnNow : null;
    if (thinnedNow && transient(t)) {  // once the camera, pointer or stroke rests, one full frame
      clearTimeout(idleTimer);
      idleTimer = setTimeout(() => M.requestRender(), Math.max(IDLE_MS, CLICK_MS - (t - lastPointer)) + 30);
    }
    crispImage(M);
    hidden = [];
    const catcher = M.nodeRefFromName["/stroke_catcher"];
    if (catcher) catcher.traverse((o) => { if (o.isMesh && o.visible) { o.visible = false; hidden.push(o); } });
  }

  function afterRender() {
    for (const o of hidden) o.visible = true;  // pointer events still hit it
    hidden = [];
    const t0 = now(), drawn = drawnNow, thinned = thinnedNow;
    setTimeout(() => {  // the page runs again: what the frame cost the main thread
      const ms = now() - t0;
      if (thinned) { S.thinned++; S.thinnedMs = S.thinnedMs === null ? ms : 0.8 * S.thinnedMs + 0.2 * ms; return; }
      S.full++;
      S.fullMs = S.fullMs === null ? ms : 0.5 * S.fullMs + 0.5 * ms;
      if (drawn > 0) S.perPoint = S.fullMs / drawn;
      S.slow = S.fullMs > SLOW_MS;
    }, 0);
  }

  function sceneSig(M, gl) {  // what a frame would show: objects, their poses, buffers, materials, textures
    const parts = [camSig(M.camera), gl.domElement.width, gl.domElement.height];
    M.scene.traverse((o) => {
      parts.push(o.id, o.visible ? 1 : 0, o.position.x, o.position.y, o.position.z, o.quaternion.x, o.quaternion.y,
                 o.quaternion.z, o.scale.x, o.scale.y, o.scale.z);
      const g = o.geometry;
      if (g) {
        parts.push(g.id, g.index ? g.index.version : -1);
        for (const k in g.attributes) parts.push(g.attributes[k].version);
      }
      const m = o.material;
      if (m && !Array.isArray(m)) { parts.push(m.id, m.version); if (m.map) parts.push(m.map.id, m.map.version); }
    });
    return parts.join(",");
  }

  function gate(M, gl) {  // on a slow page, skip the frames that would draw what is on screen already
    const render = gl.render.bind(gl);
    let drawnSig = "", drawnFull = false;
    gl.render = (scene, camera) => {
      const t = now();
      const sig = sceneSig(M, gl);
      if (S.slow && sig === drawnSig && drawnFull && !active(M, t) && t - lastDrawn < SAFETY_MS) {
        S.skipped++;  // viser's 1 Hz heartbeat, or a frame nothing visible changed for
        return;
      }
      lastDrawn = t;
      drawnSig = sig;
      render(scene, camera);
      drawnFull = !thinnedNow;
    };
  }

  function crispImage(M) {
    const node = M.nodeRefFromName["/range_image"];
    if (!node) return;
    node.traverse((o) => {
      const map = o.material && o.material.map;
      if (map && map.magFilter !== 1003) { map.magFilter = 1003; map.needsUpdate = true; }  // THREE.NearestFilter
    });
  }

  function viewMode(M) {  // the status element says which view the tab shows
    try {
      const el = document.querySelector("#ann-status");
      const view = el ? JSON.parse(el.getAttribute("data-json") || "{}").view : null;
      if (view && view !== S.view) {
        S.view = view;
        M.cameraControl.mouseButtons.left = view === "image" ? 2 : 1;  // TRUCK (pan) : ROTATE
      }
    } catch (e) { fail("view", e); }
  }

  function findBox() {
    const label = [...document.querySelectorAll("label")].find((l) => l.textContent.trim().startsWith("Find class"));
    for (let up = label, k = 0; up && k < 5; up = up.parentElement, k++) {  // the input beside the label
      const input = up.querySelector && up.querySelector("input[type=text], input:not([type])");
      if (input) return input;
    }
    return null;
  }

  // The number keys by position: the app binds "1" and "shift" + "1", but viser's hotkeys (Mantine)
  // compare the character the keyboard sends, "!" for Shift + 1 on a US layout, "&" for 1 on a
  // French one. The physical key (e.code) is the same on every layout: such a keystroke is sent
  // again with its digit and the same Shift. A key that types "/" (Shift + 7 on a German layout)
  // stays the class search.
  function digitByPosition(e, typing) {
    const digit = /^Digit([0-9])$/.exec(e.code || "");
    if (!digit || e.ctrlKey || e.altKey || e.metaKey || e.key === digit[1] || e.key === "/" || typing) return false;
    e.preventDefault(); e.stopImmediatePropagation();
    (document.activeElement || document.body).dispatchEvent(new KeyboardEvent("keydown",
      {key: digit[1], code: e.code, shiftKey: e.shiftKey, bubbles: true, cancelable: true}));
    S.digitsMapped += 1;
    return true;
  }

  function keys() {
    document.addEventListener("keydown", (e) => {
      const typing = /^(INPUT|TEXTAREA|SELECT)$/.test((document.activeElement || {}).tagName || "");
      if (digitByPosition(e, typing)) return;
      const box = findBox();
      if (!box) return;
      if (e.key === "/" && !typing) { e.preventDefault(); e.stopPropagation(); box.focus(); box.select(); }
      else if (document.activeElement === box && (e.key === "Enter" || e.key === "Escape")) { e.preventDefault(); box.blur(); }
    }, true);
  }

  let banner = null, lostSince = null;
  function connection() {
    const walker = document.createTreeWalker(document.body, NodeFilter.SHOW_TEXT);
    let node, lost = null;
    while ((node = walker.nextNode())) {
      const v = node.nodeValue.trim();
      if (v === "Connecting..." || v === "Inactive" || v === "Server stopped") { lost = node; break; }
    }
    if (lost) {
      lostSince = lostSince === null ? now() : lostSince;
      if (now() - lostSince < 1500) return;  // a blip: viser reconnects by itself
      S.disconnected = true;
      lost.nodeValue = "Server stopped";
      if (!banner) {
        banner = document.createElement("div");
        banner.id = "ann-disconnected";
        banner.style.cssText = "position:fixed;top:0;left:0;right:0;z-index:10000;background:#c62828;color:white;" +
          "padding:0.6em 1em;font:bold 14px sans-serif";
        banner.textContent = "The annotation server stopped (or the connection to it was lost). Every accepted edit " +
          "was saved when it was made. Start the server again (the same 'annotator serve' command); this page " +
          "reconnects by itself, or reload it.";
        document.body.appendChild(banner);
      }
    } else {
      lostSince = null;
      S.disconnected = false;
      if (banner) { banner.remove(); banner = null; }
    }
  }

  function install() {
    const M = window.__viserMutable;
    if (!M || !M.cameraControl || !M.scene || !M.scene.__r3f) { setTimeout(install, 200); return; }
    try { M.cameraControl.dollyToCursor = true; } catch (e) { fail("zoom", e); }
    try {
      const scene = M.scene, before = scene.onBeforeRender, after = scene.onAfterRender;
      scene.onBeforeRender = function (...args) {
        try { beforeRender(M); } catch (e) { fail("before", e); }
        if (before) before.apply(this, args);
      };
      scene.onAfterRender = function (...args) {
        try { afterRender(); } catch (e) { fail("after", e); }
        if (after) after.apply(this, args);
      };
      gate(M, M.scene.__r3f.root.getState().gl);
    } catch (e) { fail("frames", e); }
    const canvas = M.canvas || document.querySelector("canvas");
    const target = canvas ? canvas.parentElement || canvas : document;
    target.addEventListener("pointerdown", (e) => { lastPointer = now(); S.stroke = e.ctrlKey || e.metaKey; }, true);
    window.addEventListener("pointerup", () => { if (S.stroke) { S.stroke = false; lastPointer = now(); } }, true);
    target.addEventListener("wheel", () => { lastMove = now(); }, {capture: true, passive: true});
    keys();
    setInterval(() => { viewMode(M); try { connection(); } catch (e) { fail("connection", e); } }, 500);
    S.installed = true;
  }
  install();
})();
