// The viewer: two images in, POST /v1/pose, both views' 2D joints drawn on the images and the
// fused 3D joints in a canvas rotated with the mouse; the active bundle, the layout alarm and
// the jobs polled. Plain JavaScript, no build step. State lives in the one `viewer` object
// (exposed on window for the browser test).
"use strict";

const FINGER_COLORS = ["#e6194b", "#f58231", "#3cb44b", "#4363d8", "#911eb4"];  // thumb .. little
const WRIST_COLOR = "#000000";
// Bones: wrist -> MCP -> PIP -> DIP -> tip for each finger (joints 1-4 thumb ... 17-20 little).
const BONES = [];
for (let f = 0; f < 5; f++) {
  const b = 1 + 4 * f;
  BONES.push([0, b, f], [b, b + 1, f], [b + 1, b + 2, f], [b + 2, b + 3, f]);
}
const jointColor = (j) => (j === 0 ? WRIST_COLOR : FINGER_COLORS[Math.floor((j - 1) / 4)]);

const $ = (id) => document.getElementById(id);
const viewer = {
  images: [null, null],    // {blob, bitmap} per view
  result: null,            // the last PoseResponse
  drawn: { view1: [], view2: [], view3d: [] },  // canvas px of the points drawn last
  yaw: 0.6, pitch: -0.3,   // the 3D view's rotation, radians
  setStatus(state, text) { const s = $("status"); s.dataset.state = state; s.textContent = text; },
};
window.viewer = viewer;

function parseBox(text) {
  const t = text.trim();
  if (!t) return null;
  const v = t.split(",").map(Number);
  if (v.length !== 4 || v.some((x) => !Number.isFinite(x))) throw new Error(`box ${JSON.stringify(t)}: four numbers x0,y0,x1,y1`);
  return v;
}

async function setImage(i, blob) {
  viewer.images[i] = { blob, bitmap: await createImageBitmap(blob) };
  viewer.result = null;
  drawView(i);
  draw3d();
}

function drawView(i) {
  const canvas = $(`view${i + 1}`), ctx = canvas.getContext("2d"), img = viewer.images[i];
  const key = `view${i + 1}`;
  viewer.drawn[key] = [];
  if (!img) { ctx.clearRect(0, 0, canvas.width, canvas.height); return; }
  canvas.width = img.bitmap.width; canvas.height = img.bitmap.height;
  ctx.drawImage(img.bitmap, 0, 0);
  const r = viewer.result && viewer.result[key];
  if (!r) return;
  const s = Math.max(1.5, canvas.width / 300);
  const [x0, y0, x1, y1] = r.box;
  ctx.strokeStyle = "#ffd400"; ctx.lineWidth = s / 1.5; ctx.setLineDash([4 * s, 3 * s]);
  ctx.strokeRect(x0, y0, x1 - x0, y1 - y0); ctx.setLineDash([]);
  ctx.lineWidth = s;
  for (const [a, b, f] of BONES) {
    ctx.strokeStyle = FINGER_COLORS[f];
    ctx.beginPath(); ctx.moveTo(...r.uv_px[a]); ctx.lineTo(...r.uv_px[b]); ctx.stroke();
  }
  r.uv_px.forEach(([u, v], j) => {
    ctx.fillStyle = jointColor(j); ctx.strokeStyle = "#ffffff"; ctx.lineWidth = s / 2;
    ctx.beginPath(); ctx.arc(u, v, 1.8 * s, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
    viewer.drawn[key].push([u, v]);
  });
}

// Orthographic view of the (21, 3) mm joints, rotated about their centroid by yaw then pitch;
// camera frame (x right, y down, z away), so y stays down on the screen.
function draw3d() {
  const canvas = $("view3d"), ctx = canvas.getContext("2d");
  ctx.fillStyle = "#111"; ctx.fillRect(0, 0, canvas.width, canvas.height);
  viewer.drawn.view3d = [];
  const joints = viewer.result && viewer.result.fused.view1_mm;
  if (!joints) return;
  const c = [0, 1, 2].map((k) => joints.reduce((s, p) => s + p[k], 0) / joints.length);
  const cy = Math.cos(viewer.yaw), sy = Math.sin(viewer.yaw), cp = Math.cos(viewer.pitch), sp = Math.sin(viewer.pitch);
  const rot = ([x, y, z]) => {
    x -= c[0]; y -= c[1]; z -= c[2];
    const x1 = cy * x + sy * z, z1 = -sy * x + cy * z;          // yaw about y
    return [x1, cp * y - sp * z1, sp * y + cp * z1];           // pitch about x
  };
  const pts = joints.map(rot);
  const extent = Math.max(1, ...pts.map((p) => Math.hypot(p[0], p[1], p[2])));
  const scale = 0.42 * Math.min(canvas.width, canvas.height) / extent;
  const screen = pts.map(([x, y, z]) => [canvas.width / 2 + scale * x, canvas.height / 2 + scale * y, z]);
  // Axes of view 1's camera at the wrist (x red, y green, z blue), 30 mm long.
  const w = rot(joints[0]);
  [[30, 0, 0, "#c33"], [0, 30, 0, "#3c3"], [0, 0, 30, "#36f"]].forEach(([x, y, z, col]) => {
    const e = rot([joints[0][0] + x, joints[0][1] + y, joints[0][2] + z]);
    ctx.strokeStyle = col; ctx.lineWidth = 1;
    ctx.beginPath(); ctx.moveTo(canvas.width / 2 + scale * w[0], canvas.height / 2 + scale * w[1]);
    ctx.lineTo(canvas.width / 2 + scale * e[0], canvas.height / 2 + scale * e[1]); ctx.stroke();
  });
  ctx.lineWidth = 3;
  for (const [a, b, f] of BONES) {
    ctx.strokeStyle = FINGER_COLORS[f];
    ctx.beginPath(); ctx.moveTo(screen[a][0], screen[a][1]); ctx.lineTo(screen[b][0], screen[b][1]); ctx.stroke();
  }
  // Far points first, so the near ones are drawn over them.
  screen.map((p, j) => [p, j]).sort((a, b) => b[0][2] - a[0][2]).forEach(([[x, y], j]) => {
    ctx.fillStyle = j === 0 ? "#ffffff" : jointColor(j);
    ctx.beginPath(); ctx.arc(x, y, 5, 0, 2 * Math.PI); ctx.fill();
  });
  viewer.drawn.view3d = screen.map(([x, y]) => [x, y]);
}

async function pose() {
  if (!viewer.images[0] || !viewer.images[1]) { viewer.setStatus("error", "pick two images first"); return; }
  const form = new FormData();
  form.append("view1", viewer.images[0].blob, "view1");
  form.append("view2", viewer.images[1].blob, "view2");
  try {
    for (const k of ["box1", "box2"]) { const b = parseBox($(k).value); if (b) form.append(k, b.join(",")); }
  } catch (e) { viewer.setStatus("error", e.message); return; }
  form.append("hand", $("hand").value);
  viewer.setStatus("busy", "posing…");
  const t0 = performance.now();
  const r = await fetch("/v1/pose", { method: "POST", body: form });
  const body = await r.json().catch(() => ({}));
  if (!r.ok) {
    const e = body.error || {};
    viewer.setStatus("error", `${r.status} ${e.code || ""}: ${e.message || r.statusText}`);
    return;
  }
  viewer.result = body;
  drawView(0); drawView(1); draw3d();
  const dis = body.disagreement_deg == null ? "–" : body.disagreement_deg.toFixed(1);
  const found = [body.view1, body.view2].map((v, i) => `view ${i + 1} ${v.hand_found ? "hand" : "NO HAND"} (quality ${v.quality.toFixed(1)})`).join(", ");
  $("answer").textContent = `bundle ${body.bundle_id}, layout ${body.layout}, hand ${body.hand}; ${found}; views disagree by ${dis}°; ` +
    `server ${body.timings.total_ms.toFixed(0)} ms (inference ${body.timings.inference_ms.toFixed(0)} ms), round trip ${(performance.now() - t0).toFixed(0)} ms`;
  viewer.setStatus("done", "done");
}

async function loadStb() {
  viewer.setStatus("busy", "loading the STB pair…");
  const answer = await fetch("/static/stb/boxes.json");
  if (!answer.ok) throw new Error("the STB example pair is not in this install (assets/stb); pick two images");
  const boxes = await answer.json();
  const [a, b] = await Promise.all(["BB_left_0.png", "BB_right_0.png"].map(async (n) => {
    const r = await fetch(`/static/stb/${n}`);
    if (!r.ok) throw new Error(`${n}: ${r.status}`);
    return r.blob();
  }));
  $("box1").value = boxes["BB_left_0.png"].join(",");
  $("box2").value = boxes["BB_right_0.png"].join(",");
  $("hand").value = boxes.hand || "right";
  await setImage(0, a); await setImage(1, b);
  viewer.setStatus("ready", "STB pair loaded");
}

// ----- the service's state, polled -----------------------------------------------------
async function refreshBundle() {
  try {
    const b = await (await fetch("/v1/bundles")).json();
    const active = (b.bundles || []).find((x) => x.active);
    $("bundle").textContent = active ? `bundle ${active.bundle_id} (${active.layout}, ${active.precision})` : "no active bundle";
  } catch (e) { $("bundle").textContent = "bundle: service not reachable"; }
}

async function refreshLayout() {
  const el = $("alarm");
  try {
    const l = await (await fetch("/v1/layout")).json();
    const a = l.alarm || {};
    el.className = "chip " + (a.changed ? "alarm" : "ok");
    el.textContent = a.changed ? `layout ${l.name}: CHANGED since ${a.since}` :
      `layout ${l.name}: no change seen (${a.requests} requests${a.reference_ready ? "" : ", reference not yet set"})`;
  } catch (e) { el.className = "chip"; el.textContent = "layout: not reachable"; }
}

async function refreshJobs() {
  const tbody = $("jobs"), token = $("token").value.trim();
  const row = (cells) => `<tr>${cells.map((c) => `<td>${c}</td>`).join("")}</tr>`;
  const esc = (s) => String(s ?? "").replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" })[c]);
  if (!token) { tbody.innerHTML = row(['<span class="muted">enter the admin token to see the jobs (reading jobs needs it: their records and logs name files)</span>', "", "", "", ""]); return; }
  const r = await fetch("/v1/adaptations?limit=20", { headers: { Authorization: `Bearer ${token}` } }).catch(() => null);
  if (!r || !r.ok) {
    const e = r ? ((await r.json().catch(() => ({}))).error || {}) : { message: "service not reachable" };
    tbody.innerHTML = row([`<span class="muted">${esc(e.code || "")} ${esc(e.message || "")}</span>`, "", "", "", ""]);
    return;
  }
  const jobs = (await r.json()).jobs || [];
  tbody.innerHTML = jobs.length ? jobs.map((j) => {
    const p = j.progress || {}, total = p.total || 0, step = p.step || 0;
    return row([esc(j.id), esc(j.layout), esc(j.state),
      `<progress max="${total || 1}" value="${total ? step : 0}"></progress> ${step}/${total || "?"}`,
      esc(j.bundle || "") + (j.activated ? " (active)" : "")]);
  }).join("") : row(['<span class="muted">no jobs</span>', "", "", "", ""]);
}

// ----- wiring ---------------------------------------------------------------------------
function wire() {
  [0, 1].forEach((i) => $(`file${i + 1}`).addEventListener("change", async (ev) => {
    const f = ev.target.files[0];
    if (!f) return;
    $(`box${i + 1}`).value = "";  // a box of the old image means nothing for the new one
    try { await setImage(i, f); viewer.setStatus("ready", `view ${i + 1}: ${f.name}`); }
    catch (e) { viewer.setStatus("error", `${f.name}: not an image this browser can decode`); }
  }));
  $("run").addEventListener("click", () => pose().catch((e) => viewer.setStatus("error", String(e))));
  $("stb").addEventListener("click", () => loadStb().then(pose).catch((e) => viewer.setStatus("error", e.message || String(e))));
  $("token").addEventListener("change", refreshJobs);
  const c3 = $("view3d");
  let drag = null;
  c3.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; c3.style.cursor = "grabbing"; });
  window.addEventListener("mouseup", () => { drag = null; c3.style.cursor = "grab"; });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    viewer.yaw += (e.clientX - drag[0]) * 0.01;
    viewer.pitch = Math.max(-1.5, Math.min(1.5, viewer.pitch - (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY];
    draw3d();
  });
}

wire();
refreshBundle(); refreshLayout(); refreshJobs();
setInterval(() => { refreshBundle(); refreshLayout(); refreshJobs(); }, 3000);
loadStb().then(pose).catch((e) => viewer.setStatus("error", e.message || String(e)));
