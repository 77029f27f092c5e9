// synxray C-arm simulator page: controls -> one JSON request per change over a WebSocket,
// binary frames (header + PNG/JPEG) back.  The server renders only the newest request.
"use strict";

(() => {
  const NUMERIC = ["primary", "secondary", "inplane", "sid", "sdd", "pitch", "size", "level", "width", "depth", "kvp",
    "mas", "seed"];
  const NEEDLE = ["entry0", "entry1", "entry2", "dir0", "dir1", "dir2"];
  const form = document.getElementById("controls");
  const img = document.getElementById("view");
  const $ = (id) => document.getElementById(id);
  const fields = (name) => Array.from(form.querySelectorAll(`[name="${name}"]`));

  const sim = {
    ws: null, hello: null, nextId: 1, sent: new Map(), last: null, frames: 0, errors: 0,
    lastError: null, errorAfter: -1, shown: [], frameTimes: [], orbiting: false, url: null,
  };
  window.synxraySim = sim;  // for tests and the console: sim.sendRaw(text), sim.last, sim.frames

  function setField(name, value) {
    for (const el of fields(name)) {
      if (el.type === "checkbox") el.checked = Boolean(value);
      else el.value = String(value);
    }
  }

  function num(name) {
    const el = form.querySelector(`input[type=number][name="${name}"]`);
    return el.value === "" ? NaN : Number(el.value);  // NaN goes out as null: the server names it
  }

  function message() {
    const m = { type: "render", id: sim.nextId++ };
    for (const k of NUMERIC) if (k !== "depth") m[k] = num(k);
    m.projection = form.elements.projection.value;
    m.model = form.elements.model.value;
    m.splat = form.elements.splat.value;
    m.format = form.elements.format.value;
    m.invert = form.elements.invert.checked;
    m.noise = form.elements.noise.checked;
    m.needle = form.elements.needle.checked ? {
      entry: [num("entry0"), num("entry1"), num("entry2")],
      direction: [num("dir0"), num("dir1"), num("dir2")],
      depth: num("depth"),
    } : null;
    return m;
  }

  function send(m) {
    if (!sim.ws || sim.ws.readyState !== WebSocket.OPEN) return null;
    sim.sent.set(m.id, performance.now());
    if (sim.sent.size > 256) sim.sent.delete(sim.sent.keys().next().value);
    sim.ws.send(JSON.stringify(m));
    return m.id;
  }

  sim.request = (extra) => send(Object.assign(message(), extra || {}));
  sim.sendRaw = (text) => { sim.ws.send(text); };

  function showError(text, id) {
    sim.errors += 1;
    sim.lastError = text;
    sim.errorId = id;
    sim.errorAfter = sim.nextId - 1;  // cleared by the frame of a request sent after this error
    $("error").textContent = text;
    $("error").hidden = false;
  }

  function poseText(h) {
    const g = h.geometry;
    const [H, W] = g.detector_shape;
    let t = `LAO/RAO ${g.primary.toFixed(1)}\u00b0  cranial/caudal ${g.secondary.toFixed(1)}\u00b0  ` +
      `in-plane ${g.inplane.toFixed(1)}\u00b0\n${g.projection}  SID ${g.sid} mm  SDD ${g.sdd} mm  ` +
      `${H}x${W} px of ${g.pixel_pitch[0]} mm\nmodel ${h.model} ` +
      `(${h.model === "physics" ? `${h.kvp} kVp, ${h.mas} mAs${h.noise ? `, noise seed ${h.seed}` : ""}` : h.splat})` +
      `  window ${h.level}/${h.width}` +
      `${h.invert ? "  inverted" : ""}  ${h.format}`;
    if (h.needle) t += `\nneedle hub ${h.needle.hub.map((v) => v.toFixed(1)).join(", ")} ` +
      `tip ${h.needle.tip.map((v) => v.toFixed(1)).join(", ")} mm`;
    return t;
  }

  function download(blob, name) {
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob);
    a.download = name;
    document.body.appendChild(a);
    a.click();
    setTimeout(() => { URL.revokeObjectURL(a.href); a.remove(); }, 1000);
  }

  async function onFrame(buf, arrived) {
    const dv = new DataView(buf);
    const magic = String.fromCharCode(...new Uint8Array(buf, 0, 4));
    if (magic !== "SXF1") { showError("server sent a message that is not a frame", null); return; }
    const n = dv.getUint32(4, true);
    const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 8, n)));
    const bytes = new Uint8Array(buf, 8 + n);
    const blob = new Blob([bytes], { type: header.format === "png" ? "image/png" : "image/jpeg" });
    const url = URL.createObjectURL(blob);
    const probe = new Image();
    probe.src = url;
    try { await probe.decode(); } catch (e) { showError("frame image did not decode", header.id); return; }
    img.src = url;
    if (sim.url) URL.revokeObjectURL(sim.url);
    sim.url = url;
    const now = performance.now();
    sim.frames += 1;
    sim.last = { header, bytes, blob };
    sim.shown.push(now);
    sim.frameTimes.push(now);  // every frame's display time, for benchmarks
    if (sim.frameTimes.length > 4096) sim.frameTimes.splice(0, 2048);
    while (sim.shown.length && now - sim.shown[0] > 1000) sim.shown.shift();
    const span = sim.shown.length > 1 ? (now - sim.shown[0]) / 1000 : 0;
    $("fps").textContent = span > 0 ? ((sim.shown.length - 1) / span).toFixed(1) : "0.0";
    $("render-ms").textContent = `${header.render_ms.toFixed(1)} (+${header.encode_ms.toFixed(1)} encode)`;
    sim.lastDecodeMs = now - arrived;  // message in to image decoded
    if (sim.sent.has(header.id)) {
      const lat = now - sim.sent.get(header.id);
      sim.lastLatency = lat;
      sim.lastWireMs = arrived - sim.sent.get(header.id);  // request out to frame in
      $("latency-ms").textContent = lat.toFixed(1);
    }
    $("dropped").textContent = String(header.dropped || 0);
    $("stage").textContent = `${header.stage || "final"} (level ${header.lod || 0}, ${header.geometry.detector_shape.join("x")})`;
    img.dataset.stage = header.stage || "final";
    $("geometry").textContent = poseText(header);
    $("command").textContent = header.command;
    if (header.id > sim.errorAfter) $("error").hidden = true;
    img.dataset.frameId = String(header.id);
    if (header.save && header.stage !== "preview") download(blob, "synxray_view.png");
    if (sim.orbiting && !header.save) {
      let a = num("primary") + 2;
      if (a > 180) a -= 360;
      setField("primary", a);
      sim.request();
    }
  }

  function onHello(h) {
    const first = sim.hello === null;
    sim.hello = h;
    if (first) applyDefaults(h);  // a reconnect keeps the view the user had
    sim.request();
  }

  function applyDefaults(h) {
    const d = h.defaults;
    for (const k of NUMERIC) if (k !== "depth") setField(k, d[k]);
    for (const k of ["projection", "model", "splat", "format"]) setField(k, d[k]);
    setField("invert", d.invert);
    setField("noise", d.noise);
    for (const el of fields("size")) el.max = h.max_size;
    // needle default: from the middle of the first row face, straight along axis 1, to the centre
    const [b0, b1, b2] = h.box_mm;
    NEEDLE.forEach((k, i) => setField(k, [b0 / 2, 0, b2 / 2, 0, 1, 0][i]));
    setField("depth", Math.round(b1 / 2));
    $("volume-info").textContent = `CT ${h.input}: ${h.shape.join(" x ")} voxels of ` +
      `${h.spacing.map((s) => s.toFixed(3)).join(" x ")} mm; backend ${h.backend}` +
      `${h.device ? " " + h.device : ""}. CT frame: mm from voxel [0, 0, 0] along axes 0, 1, 2.`;
  }

  function connect() {
    const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
    ws.binaryType = "arraybuffer";
    sim.ws = ws;
    ws.onopen = () => { $("status").textContent = "connected"; };
    ws.onmessage = (ev) => {
      if (typeof ev.data !== "string") { onFrame(ev.data, performance.now()); return; }
      const m = JSON.parse(ev.data);
      if (m.type === "hello") onHello(m);
      else if (m.type === "error") showError(m.message, m.id);
    };
    ws.onclose = (ev) => {
      $("status").textContent = "disconnected";
      if (ev.code === 1009) showError("message too large: the server closed the connection; reconnecting", null);
      setTimeout(connect, 500);
    };
  }

  // a slider and its number field move together; every change asks for a frame
  form.addEventListener("input", (ev) => {
    const el = ev.target;
    if (!el.name) return;
    if (el.type === "range" || el.type === "number") {
      for (const other of fields(el.name)) if (other !== el) other.value = el.value;
    }
    sim.request();
  });
  form.addEventListener("change", (ev) => { if (ev.target.tagName === "SELECT") sim.request(); });

  document.addEventListener("keydown", (ev) => {
    const t = ev.target;
    if (t.tagName === "SELECT" || (t.tagName === "INPUT" && t.type !== "range" && t.type !== "checkbox")) return;
    const step = ev.shiftKey ? 10 : 1;
    const moves = { ArrowLeft: ["primary", -step], ArrowRight: ["primary", step],
                    ArrowUp: ["secondary", step], ArrowDown: ["secondary", -step] };
    const mv = moves[ev.key];
    if (!mv) return;
    ev.preventDefault();
    const [name, delta] = mv;
    const lim = name === "primary" ? 180 : 90;
    setField(name, Math.max(-lim, Math.min(lim, num(name) + delta)));
    sim.request();
  });

  $("save-png").addEventListener("click", () => {
    const last = sim.last;
    // a PNG frame is saved as it came; a JPEG view is rendered again losslessly first
    if (last && last.header.format === "png" && last.header.stage !== "preview") download(last.blob, "synxray_view.png");
    else if (last) sim.request({ format: "png", save: true });
  });
  $("save-geometry").addEventListener("click", () => {
    if (!sim.last) return;
    const text = JSON.stringify(sim.last.header.geometry, null, 2) + "\n";
    download(new Blob([text], { type: "application/json" }), "geometry.json");
  });
  $("orbit").addEventListener("click", () => {
    sim.orbiting = !sim.orbiting;
    $("orbit").setAttribute("aria-pressed", String(sim.orbiting));
    if (sim.orbiting) { sim.request(); sim.request(); }  // two in flight: render overlaps transfer
  });
  $("reset").addEventListener("click", () => { if (sim.hello) { applyDefaults(sim.hello); sim.request(); } });

  connect();
})();
