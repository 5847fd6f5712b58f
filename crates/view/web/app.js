// Voxcast viewer page. Talks to the server that served it: GET /api/info, POST /api/tf/*, and
// one WebSocket (/ws) carrying render requests out and frames (JSON description + image) back.
"use strict";

const $ = (id) => document.getElementById(id);
const DEFAULT_VIEW = { azimuth: 30, elevation: 20, distance: 2.2, target: [0, 0, 0], fov: 35 };

const state = {
  info: null,
  view: structuredClone(DEFAULT_VIEW),
  tf: null, // { colors: [[k,r,g,b]], sigma: [[k,s]], range? } (the edited channel's)
  range: null,
  // A multichannel dataset's channels and overlays: [{ index, name, labels, visible, tf, range,
  // histogram }]; null for one channel.
  channels: null,
  active: 0, // the channel the TF editor edits
  seq: 0,
  sentAt: 0,
  lastSeqSent: 0,
  lastSeqShown: 0,
  pendingInteractive: false,
  moving: false,
  keys: new Set(),
  frames: 0,
  finals: 0,
  lastMeta: null,
  frameTimes: [],
  ws: null,
};
window.voxcast = state; // for tests and the console

// ---------- connection ----------

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.binaryType = "blob";
  let meta = null;
  ws.onopen = () => {
    $("conn").className = "dot ok";
    requestFrame(false);
  };
  ws.onclose = () => {
    $("conn").className = "dot bad";
    $("stats").textContent = "disconnected from the viewer; reconnecting...";
    setTimeout(connect, 1500);
  };
  ws.onmessage = async (ev) => {
    if (typeof ev.data === "string") {
      const msg = JSON.parse(ev.data);
      if (msg.type === "frame") meta = msg;
      else if (msg.type === "error") $("stats").textContent = `error: ${msg.message}`;
      return;
    }
    if (!meta) return;
    const m = meta;
    meta = null;
    const blob = new Blob([ev.data], { type: m.format === "png" ? "image/png" : "image/jpeg" });
    const bitmap = await createImageBitmap(blob);
    if (m.seq < state.lastSeqShown) return; // an older frame finished decoding late
    draw(bitmap);
    state.lastSeqShown = m.seq;
    state.lastMeta = m;
    state.frames += 1;
    if (m.final) state.finals += 1;
    const now = performance.now();
    if (!m.final) {
      state.frameTimes.push(now);
      while (state.frameTimes.length > 12) state.frameTimes.shift();
    }
    showStats(m);
    document.body.dataset.frames = String(state.frames);
    document.body.dataset.finals = String(state.finals);
    if (state.pendingInteractive) {
      state.pendingInteractive = false;
      requestFrame(true);
    }
  };
  state.ws = ws;
}

function viewportSize() {
  const el = $("viewport");
  const dpr = Math.min(window.devicePixelRatio || 1, 2);
  return [
    Math.max(16, Math.min(4096, Math.round(el.clientWidth * dpr))),
    Math.max(16, Math.min(4096, Math.round(el.clientHeight * dpr))),
  ];
}

function controls() {
  const lodMode = $("lod").value;
  const lod =
    lodMode === "quality"
      ? { mode: "quality", quality: parseFloat($("quality").value) }
      : lodMode === "lossless"
        ? { mode: "lossless" }
        : { mode: "level", level: parseInt($("level").value, 10) || 0 };
  return {
    step: parseFloat($("step").value),
    termination: parseFloat($("termination").value),
    lod,
    renderer: $("renderer").value,
    threads: parseInt($("threads").value, 10) || 0,
    budget_mib: $("budget").value === "" ? null : Math.max(0, parseFloat($("budget").value)),
    preintegration: $("preint").checked,
    level_step: $("levelstep").checked,
    background: [0, 0, 0],
    range: state.channels ? null : state.range, // channels send their own
    ...modeControls(),
  };
}

// Numbers separated by commas; null when the text is empty, undefined when it is malformed.
function numbers(text, n) {
  const t = text.trim();
  if (t === "") return null;
  const v = t.split(",").map((x) => Number(x.trim()));
  return v.length === n && v.every(Number.isFinite) ? v : undefined;
}

// Mode, shading and clipping; a malformed crop box or plane is left out and flagged on the page.
function modeControls() {
  const mode = $("mode").value;
  const crop = numbers($("crop").value, 6);
  const planes = $("planes")
    .value.split(";")
    .filter((p) => p.trim() !== "")
    .map((p) => numbers(p, 4));
  const badPlanes = planes.some((p) => p === undefined) || planes.length > 6;
  $("clip-error").textContent =
    (crop === undefined ? "crop box needs six numbers. " : "") +
    (badPlanes ? "each plane needs four numbers (at most 6 planes)." : "");
  return {
    mode,
    iso: mode === "iso" ? parseFloat($("iso").value) || 0 : null,
    shading: $("shading").checked,
    gradient_opacity: $("shading").checked && $("gradopacity").checked,
    crop: crop ? [crop.slice(0, 3), crop.slice(3)] : null,
    clip_planes: badPlanes ? [] : planes,
  };
}

// Ask for a frame. Interactive requests are paced: while one is unanswered for less than 250 ms
// the next is held back and sent when the frame arrives (the server also keeps only the latest).
function requestFrame(interactive) {
  const ws = state.ws;
  if (!ws || ws.readyState !== WebSocket.OPEN || !state.tf) return;
  const now = performance.now();
  if (interactive && state.lastSeqShown < state.lastSeqSent && now - state.sentAt < 250) {
    state.pendingInteractive = true;
    return;
  }
  const [width, height] = viewportSize();
  state.seq += 1;
  state.lastSeqSent = state.seq;
  state.sentAt = now;
  ws.send(
    JSON.stringify({
      type: "render",
      seq: state.seq,
      interactive,
      width,
      height,
      view: state.view,
      settings: controls(),
      tf: { colors: state.tf.colors, sigma: state.tf.sigma },
      ...(state.channels && {
        channels: state.channels.map((c) => ({
          index: c.index,
          visible: c.visible,
          tf: { colors: c.tf.colors, sigma: c.tf.sigma },
          range: c.range,
        })),
      }),
    }),
  );
}

let settleTimer = 0;
// The view changed: a fast frame now, and the full-quality one once the user stops.
function changed() {
  requestFrame(true);
  clearTimeout(settleTimer);
  settleTimer = setTimeout(() => {
    if (!state.moving && state.keys.size === 0) requestFrame(false);
  }, 150);
}
function settled() {
  clearTimeout(settleTimer);
  state.pendingInteractive = false;
  requestFrame(false);
}

// ---------- drawing ----------

function draw(bitmap) {
  const c = $("image");
  const [w, h] = viewportSize();
  if (c.width !== w || c.height !== h) {
    c.width = w;
    c.height = h;
  }
  const g = c.getContext("2d");
  g.imageSmoothingEnabled = true;
  g.imageSmoothingQuality = "high";
  g.drawImage(bitmap, 0, 0, w, h);
  bitmap.close();
}

function mib(bytes) {
  return bytes >= 1 << 30 ? `${(bytes / (1 << 30)).toFixed(2)} GiB` : `${(bytes / (1 << 20)).toFixed(1)} MiB`;
}

function showStats(m) {
  const s = m.stats;
  const bricks = s.levels.reduce((a, l) => a + l.bricks, 0);
  const bytes = s.levels.reduce((a, l) => a + l.bytes, 0);
  const used = s.levels.filter((l) => l.samples > 0).map((l) => l.level);
  const levels = used.length ? `${Math.min(...used)}-${Math.max(...used)}` : "none";
  let fps = "";
  const t = state.frameTimes;
  if (!m.final && t.length > 2) fps = ` | ${((1000 * (t.length - 1)) / (t[t.length - 1] - t[0])).toFixed(1)} fps`;
  $("stats").textContent =
    `${m.final ? "final" : "moving"} ${m.width}x${m.height} ${m.format.toUpperCase()}` +
    ` | render ${m.render_ms.toFixed(0)} ms + encode ${m.encode_ms.toFixed(0)} ms` +
    ` | levels ${levels} (mean ${s.mean_level.toFixed(2)})` +
    ` | ${bricks} bricks, ${mib(bytes)} touched` +
    (s.budget_limited ? ` of ${mib(s.budget_bytes)} budget (${s.refinements_refused} refused)` : "") +
    ` | est. ${s.estimated_psnr_db == null ? "exact" : s.estimated_psnr_db.toFixed(1) + " dB"}` +
    ` | ${(s.samples / 1e6).toFixed(1)} M samples | ${s.renderer.toLowerCase()} ${s.isa} x${s.threads}` +
    ` | ${(m.bytes / 1024).toFixed(0)} KiB${fps}`;
}

// ---------- camera input ----------

function clampView() {
  const v = state.view;
  v.elevation = Math.max(-89.5, Math.min(89.5, v.elevation));
  v.azimuth = ((v.azimuth % 360) + 360) % 360;
  v.distance = Math.max(0.05, Math.min(50, v.distance));
  v.target = v.target.map((t) => Math.max(-5, Math.min(5, t)));
}

function setupViewport() {
  const el = $("viewport");
  let last = null;
  el.addEventListener("contextmenu", (e) => e.preventDefault());
  el.addEventListener("pointerdown", (e) => {
    el.focus();
    el.setPointerCapture(e.pointerId);
    last = [e.clientX, e.clientY];
    state.moving = true;
  });
  el.addEventListener("pointermove", (e) => {
    if (!last) return;
    const dx = e.clientX - last[0];
    const dy = e.clientY - last[1];
    last = [e.clientX, e.clientY];
    state.view.azimuth -= dx * 0.4;
    state.view.elevation += dy * 0.4;
    clampView();
    changed();
  });
  const up = () => {
    if (!last) return;
    last = null;
    state.moving = false;
    settled();
  };
  el.addEventListener("pointerup", up);
  el.addEventListener("pointercancel", up);
  el.addEventListener(
    "wheel",
    (e) => {
      e.preventDefault();
      state.view.distance *= Math.exp(e.deltaY * 0.001);
      clampView();
      changed();
    },
    { passive: false },
  );
  const moveKeys = new Set(["w", "a", "s", "d", "q", "e", "arrowup", "arrowdown", "arrowleft", "arrowright"]);
  el.addEventListener("keydown", (e) => {
    const k = e.key.toLowerCase();
    if (k === "r") {
      state.view = structuredClone(DEFAULT_VIEW);
      settled();
      return;
    }
    if (!moveKeys.has(k)) return;
    e.preventDefault();
    if (!state.keys.has(k)) {
      state.keys.add(k);
      if (state.keys.size === 1) requestAnimationFrame(keyLoop);
    }
  });
  el.addEventListener("keyup", (e) => {
    const k = e.key.toLowerCase();
    if (state.keys.delete(k) && state.keys.size === 0) settled();
  });
  el.addEventListener("blur", () => {
    if (state.keys.size) {
      state.keys.clear();
      settled();
    }
  });
  let size = viewportSize().join("x");
  new ResizeObserver(() => {
    const now = viewportSize().join("x");
    if (now === size) return; // the first callback, or no change in pixels
    size = now;
    clearTimeout(settleTimer);
    settleTimer = setTimeout(() => requestFrame(false), 200);
  }).observe(el);
}

// WASD / arrows move the target (and with it the eye) in the view's frame, as in the thesis tool.
let lastKeyTime = 0;
function keyLoop(t) {
  if (state.keys.size === 0) {
    lastKeyTime = 0;
    return;
  }
  const dt = lastKeyTime ? Math.min(0.1, (t - lastKeyTime) / 1000) : 1 / 60;
  lastKeyTime = t;
  const v = state.view;
  const az = (v.azimuth * Math.PI) / 180;
  const el = (v.elevation * Math.PI) / 180;
  const fwd = [-Math.cos(el) * Math.cos(az), -Math.cos(el) * Math.sin(az), -Math.sin(el)];
  const right = [Math.sin(az), -Math.cos(az), 0];
  const speed = 0.5 * v.distance * dt;
  const k = state.keys;
  const along = (k.has("w") || k.has("arrowup") ? 1 : 0) - (k.has("s") || k.has("arrowdown") ? 1 : 0);
  const side = (k.has("d") || k.has("arrowright") ? 1 : 0) - (k.has("a") || k.has("arrowleft") ? 1 : 0);
  const vert = (k.has("e") ? 1 : 0) - (k.has("q") ? 1 : 0);
  for (let i = 0; i < 3; i++) {
    v.target[i] += speed * (along * fwd[i] + side * right[i] + (i === 2 ? vert : 0));
  }
  clampView();
  requestFrame(true);
  requestAnimationFrame(keyLoop);
}

// ---------- controls ----------

function setupControls() {
  const outputs = [
    ["step", 2],
    ["termination", 3],
    ["quality", 2],
  ];
  for (const [id, digits] of outputs) {
    const input = $(id);
    const out = $(`${id}-out`);
    input.addEventListener("input", () => {
      out.textContent = parseFloat(input.value).toFixed(digits);
      changed();
    });
    input.addEventListener("change", settled);
  }
  for (const id of ["renderer", "threads", "level", "preint", "levelstep", "budget", "iso", "shading", "gradopacity", "crop", "planes"])
    $(id).addEventListener("change", settled);
  $("mode").addEventListener("change", () => {
    $("iso-row").classList.toggle("hidden", $("mode").value !== "iso");
    settled();
  });
  $("lod").addEventListener("change", () => {
    $("quality-row").classList.toggle("hidden", $("lod").value !== "quality");
    $("level-row").classList.toggle("hidden", $("lod").value !== "level");
    settled();
  });
  $("reset").addEventListener("click", () => {
    state.view = structuredClone(DEFAULT_VIEW);
    settled();
  });
}

function fillInfo(info) {
  $("dataset").textContent = `${info.name} - ${info.dims.join(" x ")} ${info.dtype}`;
  const rows = [
    ["size", `${info.dims.join(" x ")} ${info.dtype}`],
    ["spacing", info.spacing.map((s) => +s.toPrecision(4)).join(" x ")],
    ["bricks", `${info.brick}^3, ${info.levels} levels, ${info.stored_bricks} stored`],
    ["data", mib(info.data_bytes)],
    ["values", `${+info.value_min.toPrecision(6)} .. ${+info.value_max.toPrecision(6)}`],
    ["CPU", `${info.cores} cores, ${info.isa}`],
  ];
  const dl = $("info");
  dl.replaceChildren();
  for (const [k, v] of rows) {
    const dt = document.createElement("dt");
    dt.textContent = k;
    const dd = document.createElement("dd");
    dd.textContent = v;
    dl.append(dt, dd);
  }
  const threads = $("threads");
  for (let n = 1; n <= info.cores; n++) threads.add(new Option(String(n), String(n)));
  const level = $("level");
  for (let l = 0; l < info.levels; l++) level.add(new Option(`${l}${l === 0 ? " (finest)" : ""}`, String(l)));
  const preset = $("preset");
  for (const name of Object.keys(info.presets)) preset.add(new Option(name, name));
  preset.value = info.presets.bone ? "bone" : Object.keys(info.presets)[0];
  preset.addEventListener("change", () => {
    setTf(structuredClone(info.presets[preset.value]));
    settled();
  });
  if (info.channels && info.channels.length > 1) {
    // Each channel starts with its own colour ramp, all shown; the editor edits channel 0.
    state.channels = info.channels.map((c) => ({
      index: c.index,
      name: c.name,
      labels: c.labels,
      visible: true,
      tf: { colors: c.tf.colors, sigma: c.tf.sigma },
      range: null,
      histogram: c.histogram,
      defaultRange: c.default_range,
    }));
    $("channels-section").classList.remove("hidden");
    // The editor edits the first layer with a TF (label layers are coloured by id).
    selectChannel(Math.max(0, state.channels.findIndex((c) => !c.labels)));
  } else {
    setTf(structuredClone(info.presets[preset.value]));
  }
}

// ---------- channels ----------

const hex = (rgb) => `#${rgb.map((v) => Math.round(v * 255).toString(16).padStart(2, "0")).join("")}`;
const rgbOf = (h) => [0, 1, 2].map((j) => parseInt(h.slice(1 + 2 * j, 3 + 2 * j), 16) / 255);

// Make channel `i` the one the transfer-function editor edits.
function selectChannel(i) {
  state.active = i;
  const c = state.channels[i];
  state.tf = c.tf;
  state.range = c.range;
  const max = Math.max(...c.tf.sigma.map((p) => p[1]), 1e-6);
  $("sigma-scale").value = String(+(max * 1.1).toPrecision(3));
  fillChannels();
  drawTf();
}

function fillChannels() {
  const box = $("channels");
  box.replaceChildren();
  state.channels.forEach((c, i) => {
    const row = document.createElement("div");
    row.className = "channel";
    row.dataset.channel = String(c.index);
    const shown = document.createElement("label");
    const vis = document.createElement("input");
    vis.type = "checkbox";
    vis.checked = c.visible;
    vis.className = "visible";
    vis.title = "shown";
    vis.addEventListener("change", () => {
      // At least one channel stays shown.
      if (!vis.checked && !state.channels.some((o) => o !== c && o.visible)) {
        vis.checked = true;
        return;
      }
      c.visible = vis.checked;
      settled();
    });
    shown.append(vis, document.createTextNode(c.name || `${c.index}`));
    if (c.labels) {
      // A label layer: stable colours by id; nothing to edit but whether it shows.
      const note = document.createElement("span");
      note.className = "labels-note";
      note.textContent = "labels";
      row.append(shown, note);
      box.append(row);
      return;
    }
    const edit = document.createElement("input");
    edit.type = "radio";
    edit.name = "edit-channel";
    edit.className = "edit";
    edit.title = "edit its transfer function";
    edit.checked = i === state.active;
    edit.addEventListener("change", () => selectChannel(i));
    const color = document.createElement("input");
    color.type = "color";
    color.className = "color";
    color.title = "colour";
    color.value = hex(c.tf.colors[c.tf.colors.length - 1].slice(1));
    color.addEventListener("input", () => {
      const rgb = rgbOf(color.value);
      for (const p of c.tf.colors) p.splice(1, 3, ...rgb);
      if (i === state.active) drawTf();
      changed();
    });
    color.addEventListener("change", settled);
    const range = document.createElement("input");
    range.type = "text";
    range.className = "range";
    range.spellcheck = false;
    range.placeholder = c.defaultRange.map((v) => +v.toPrecision(6)).join(",");
    range.value = c.range ? c.range.join(",") : "";
    range.title = "values mapped to TF keys 0..1 (lo,hi; empty: default)";
    range.addEventListener("change", () => {
      const v = numbers(range.value, 2);
      const ok = v === null || (v !== undefined && v[0] < v[1]);
      range.classList.toggle("bad", !ok);
      if (!ok) return;
      c.range = v;
      if (i === state.active) state.range = v;
      settled();
    });
    row.append(shown, edit, color, range);
    box.append(row);
  });
}

// ---------- transfer-function editor ----------

const tfEditor = { drag: null, colorIndex: -1 };

function setTf(tf) {
  state.tf = { colors: tf.colors, sigma: tf.sigma };
  state.range = tf.range || null;
  if (state.channels) {
    const c = state.channels[state.active];
    c.tf = state.tf;
    if (tf.range) c.range = tf.range;
    fillChannels();
  }
  const max = Math.max(...tf.sigma.map((p) => p[1]), 1e-6);
  $("sigma-scale").value = String(+(max * 1.1).toPrecision(3));
  drawTf();
}

function sigmaScale() {
  const v = parseFloat($("sigma-scale").value);
  return v > 0 && isFinite(v) ? v : 1;
}

function lerpColor(k) {
  const c = state.tf.colors;
  if (k <= c[0][0]) return c[0].slice(1);
  for (let i = 1; i < c.length; i++) {
    if (k <= c[i][0]) {
      const span = c[i][0] - c[i - 1][0];
      const t = span > 0 ? (k - c[i - 1][0]) / span : 1;
      return [1, 2, 3].map((j) => c[i - 1][j] + (c[i][j] - c[i - 1][j]) * t);
    }
  }
  return c[c.length - 1].slice(1);
}

const css = (rgb) => `rgb(${rgb.map((v) => Math.round(v * 255)).join(",")})`;

function drawTf() {
  const cv = $("tf");
  const g = cv.getContext("2d");
  const W = cv.width;
  const H = cv.height;
  g.clearRect(0, 0, W, H);
  // Histogram (log counts), tinted by the colour map.
  const hist = state.channels
    ? state.channels[state.active].histogram.counts
    : state.info
      ? state.info.histogram.counts
      : [];
  const hmax = Math.log1p(Math.max(1, ...hist));
  for (let i = 0; i < hist.length; i++) {
    const x0 = (i / hist.length) * W;
    const x1 = ((i + 1) / hist.length) * W;
    const h = (Math.log1p(hist[i]) / hmax) * H;
    g.fillStyle = "rgba(140,150,165,0.35)";
    g.fillRect(x0, H - h, Math.max(1, x1 - x0), h);
  }
  // Opacity curve filled with the colour ramp.
  const s = state.tf.sigma;
  const sc = sigmaScale();
  const px = (k) => k * W;
  const py = (v) => H - Math.min(1, v / sc) * (H - 6) - 3;
  const grad = g.createLinearGradient(0, 0, W, 0);
  for (const c of state.tf.colors) grad.addColorStop(Math.max(0, Math.min(1, c[0])), css(c.slice(1)));
  g.beginPath();
  g.moveTo(0, H);
  g.lineTo(0, py(s[0][1]));
  for (const p of s) g.lineTo(px(p[0]), py(p[1]));
  g.lineTo(W, py(s[s.length - 1][1]));
  g.lineTo(W, H);
  g.closePath();
  g.globalAlpha = 0.45;
  g.fillStyle = grad;
  g.fill();
  g.globalAlpha = 1;
  g.strokeStyle = "#e8ecf2";
  g.lineWidth = 1.5;
  g.beginPath();
  g.moveTo(0, py(s[0][1]));
  for (const p of s) g.lineTo(px(p[0]), py(p[1]));
  g.lineTo(W, py(s[s.length - 1][1]));
  g.stroke();
  for (const p of s) {
    g.beginPath();
    g.arc(px(p[0]), py(p[1]), 4, 0, 2 * Math.PI);
    g.fillStyle = "#4fa3ff";
    g.fill();
    g.strokeStyle = "#0b0d10";
    g.stroke();
  }
  // Colour strip with stop markers.
  const cc = $("tfcolors");
  const gc = cc.getContext("2d");
  for (let x = 0; x < cc.width; x++) {
    gc.fillStyle = css(lerpColor(x / (cc.width - 1)));
    gc.fillRect(x, 0, 1, cc.height);
  }
  for (const c of state.tf.colors) {
    const x = c[0] * cc.width;
    gc.beginPath();
    gc.moveTo(x, cc.height - 9);
    gc.lineTo(x - 5, cc.height);
    gc.lineTo(x + 5, cc.height);
    gc.closePath();
    gc.fillStyle = css(c.slice(1));
    gc.fill();
    gc.strokeStyle = "#fff";
    gc.stroke();
  }
}

function canvasPos(cv, e) {
  const r = cv.getBoundingClientRect();
  return [((e.clientX - r.left) / r.width) * cv.width, ((e.clientY - r.top) / r.height) * cv.height];
}

function nearest(points, x, y, toXY, radius) {
  let best = -1;
  let bd = radius * radius;
  points.forEach((p, i) => {
    const [px, py] = toXY(p);
    const d = (px - x) ** 2 + (py - y) ** 2;
    if (d <= bd) {
      bd = d;
      best = i;
    }
  });
  return best;
}

function setupTfEditor() {
  const cv = $("tf");
  const H = () => cv.height;
  const sigmaXY = (p) => [p[0] * cv.width, H() - Math.min(1, p[1] / sigmaScale()) * (H() - 6) - 3];
  const fromXY = (x, y) => [
    Math.max(0, Math.min(1, x / cv.width)),
    Math.max(0, ((H() - 3 - y) / (H() - 6)) * sigmaScale()),
  ];
  const sortSigma = () => state.tf.sigma.sort((a, b) => a[0] - b[0]);
  cv.addEventListener("pointerdown", (e) => {
    const [x, y] = canvasPos(cv, e);
    const i = nearest(state.tf.sigma, x, y, sigmaXY, 8);
    if (i >= 0) {
      tfEditor.drag = state.tf.sigma[i];
      cv.setPointerCapture(e.pointerId);
    }
  });
  cv.addEventListener("pointermove", (e) => {
    if (!tfEditor.drag) return;
    const [x, y] = canvasPos(cv, e);
    const [k, s] = fromXY(x, y);
    tfEditor.drag[0] = k;
    tfEditor.drag[1] = +s.toPrecision(4);
    sortSigma();
    drawTf();
    changed();
  });
  const end = () => {
    if (tfEditor.drag) {
      tfEditor.drag = null;
      settled();
    }
  };
  cv.addEventListener("pointerup", end);
  cv.addEventListener("pointercancel", end);
  cv.addEventListener("dblclick", (e) => {
    const [x, y] = canvasPos(cv, e);
    const i = nearest(state.tf.sigma, x, y, sigmaXY, 8);
    if (i >= 0) {
      if (state.tf.sigma.length > 1) state.tf.sigma.splice(i, 1);
    } else {
      const [k, s] = fromXY(x, y);
      state.tf.sigma.push([k, +s.toPrecision(4)]);
      sortSigma();
    }
    drawTf();
    settled();
  });
  $("sigma-scale").addEventListener("input", drawTf);

  // Colour stops: drag to move, click to recolour, double-click to add or remove.
  const cc = $("tfcolors");
  const picker = $("color-picker");
  let cdrag = null;
  let moved = false;
  const stopAt = (e) => {
    const [x] = canvasPos(cc, e);
    return nearest(state.tf.colors, x, 0, (c) => [c[0] * cc.width, 0], 7);
  };
  cc.addEventListener("pointerdown", (e) => {
    const i = stopAt(e);
    moved = false;
    if (i >= 0) {
      cdrag = state.tf.colors[i];
      cc.setPointerCapture(e.pointerId);
    }
  });
  cc.addEventListener("pointermove", (e) => {
    if (!cdrag) return;
    const [x] = canvasPos(cc, e);
    cdrag[0] = Math.max(0, Math.min(1, x / cc.width));
    moved = true;
    state.tf.colors.sort((a, b) => a[0] - b[0]);
    drawTf();
    changed();
  });
  cc.addEventListener("pointerup", () => {
    const stop = cdrag;
    cdrag = null;
    if (!stop) return;
    if (moved) {
      settled();
      return;
    }
    tfEditor.colorIndex = state.tf.colors.indexOf(stop);
    const hex = stop.slice(1).map((v) => Math.round(v * 255).toString(16).padStart(2, "0")).join("");
    picker.value = `#${hex}`;
    picker.click();
  });
  picker.addEventListener("input", () => {
    const c = state.tf.colors[tfEditor.colorIndex];
    if (!c) return;
    const v = picker.value;
    for (let j = 0; j < 3; j++) c[j + 1] = parseInt(v.slice(1 + 2 * j, 3 + 2 * j), 16) / 255;
    drawTf();
    changed();
  });
  picker.addEventListener("change", settled);
  cc.addEventListener("dblclick", (e) => {
    const i = stopAt(e);
    if (i >= 0) {
      if (state.tf.colors.length > 1) state.tf.colors.splice(i, 1);
    } else {
      const [x] = canvasPos(cc, e);
      const k = Math.max(0, Math.min(1, x / cc.width));
      state.tf.colors.push([k, ...lerpColor(k)]);
      state.tf.colors.sort((a, b) => a[0] - b[0]);
    }
    drawTf();
    settled();
  });

  // Files: parsed and written by the server, which shares the renderer's parsers.
  $("tf-file").addEventListener("change", async (e) => {
    const file = e.target.files[0];
    e.target.value = "";
    if (!file) return;
    if (file.size > 1 << 20) return tfMessage("file is larger than 1 MiB", true);
    const r = await fetch("/api/tf/parse", { method: "POST", body: await file.text() });
    const body = await r.json();
    if (!r.ok) return tfMessage(body.error, true);
    setTf(body);
    tfMessage(`loaded ${file.name}${body.range ? ` (range ${body.range[0]} .. ${body.range[1]})` : ""}`);
    settled();
  });
  const save = async (format, filename) => {
    const pts = { colors: state.tf.colors, sigma: state.tf.sigma, range: state.range || undefined };
    const r = await fetch(`/api/tf/export?format=${format}`, { method: "POST", body: JSON.stringify(pts) });
    if (!r.ok) return tfMessage((await r.json()).error, true);
    const url = URL.createObjectURL(await r.blob());
    const a = document.createElement("a");
    a.href = url;
    a.download = filename;
    a.click();
    setTimeout(() => URL.revokeObjectURL(url), 1000);
    tfMessage(`saved ${filename}`);
  };
  $("save-text").addEventListener("click", () => save("text", "transfer-function.txt"));
  $("save-paraview").addEventListener("click", () => save("paraview", "transfer-function.json"));
}

function tfMessage(text, error = false) {
  const p = $("tf-message");
  p.textContent = text;
  p.classList.toggle("error", error);
}

// ---------- start ----------

async function main() {
  setupViewport();
  setupControls();
  setupTfEditor();
  const r = await fetch("/api/info");
  if (!r.ok) {
    $("dataset").textContent = `cannot load dataset info (${r.status})`;
    return;
  }
  state.info = await r.json();
  fillInfo(state.info);
  connect();
  $("viewport").focus();
}

main();
