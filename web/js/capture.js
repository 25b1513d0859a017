// Webcam capture: getUserMedia -> MediaPipe Hands (npm @mediapipe/hands, served by the studio at /node_modules/...)
// -> 21 world landmarks (metres, MediaPipe order) -> the session's WebSocket stream -> force closure shown back.
"use strict";

const MP_BASE = "/node_modules/@mediapipe/hands/";
const BONES = [[0,1],[1,2],[2,3],[3,4],[0,5],[5,6],[6,7],[7,8],[5,9],[9,10],[10,11],[11,12],[9,13],[13,14],[14,15],[15,16],[13,17],[0,17],[17,18],[18,19],[19,20]];

// State a test (or a curious user in the console) can read.
const cap = window.ufgCapture = {
  detections: 0, framesProcessed: 0, framesSent: 0, replies: 0, errors: [], lastReply: null, hello: null,
  firstFrameMs: null, streaming: false, reconnects: 0, closed: null, captures: [],
};
let hands = null, ws = null, running = false, seq = 0, busy = false, t0 = 0, retryTimer = null, attempt = 0;
const latencies = [];

function setStatus(id, text, ok) {
  ufg.el(id + "-status").textContent = text;
  const dot = ufg.el(id === "connection" ? "ws-dot" : id + "-dot");
  if (dot) dot.className = "status-dot" + (ok === true ? " on" : ok === false ? " off" : "");
}

// The lift test's verdict as the viewer words it (server/viewer/studio.py _lift_text, why=True: a failed one with
// its stored reason, what went beyond its limit and from when).
function liftText(g) {
  if (g.lift_passed === null || g.lift_passed === undefined) return "lift test: not run";
  const detail = [];
  if (g.lift_translation_m != null) detail.push(`slip ${(1000 * g.lift_translation_m).toFixed(1)} mm`);
  if (g.lift_rotation_deg != null) detail.push(`rotation ${Number(g.lift_rotation_deg).toFixed(1)}°`);
  const reason = !g.lift_passed && g.meta && g.meta.lift_reason ? `: ${g.meta.lift_reason}` : "";
  return `lift test ${g.lift_passed ? "PASSED" : "FAILED"}` + (detail.length ? ` (${detail.join(", ")})` : "") + reason;
}

// Capture from this page (button or key C): the session's current grasp becomes a pending grasp with its lift test,
// as the viewer's Capture does, so the annotator need not switch windows with a hand in front of the camera.
async function captureGrasp() {
  const sessionId = ufg.el("session").value;
  const out = ufg.el("capture-result"), button = ufg.el("capture");
  if (!sessionId) { out.className = "error"; out.textContent = "no live session to capture from"; return; }
  if (button.dataset.busy) return;
  button.dataset.busy = "1"; button.disabled = true;
  out.className = "muted"; out.textContent = "capturing… running the lift test";
  try {
    // ?wait=true: the reply once the lift verdict (run in a lift worker, off the streams) is stored
    const g = await ufg.api(`/api/sessions/${sessionId}/captures?wait=true`, { method: "POST", body: {} });
    cap.captures.push(g.id);
    const fc = ufg.indicatorText(g.force_closure, g.epsilon, (g.contact_bodies || []).length);
    out.className = ""; out.textContent = `captured grasp #${g.id} (pending) · ${fc} · ${liftText(g)}`;
  } catch (e) {
    out.className = "error"; out.textContent = "capture failed: " + e.message;
  } finally {
    delete button.dataset.busy; button.disabled = !ufg.el("session").value;
  }
}

async function loadSessions() {
  const select = ufg.el("session");
  const wanted = new URLSearchParams(location.search).get("session");
  let items = [];
  try { items = (await ufg.api("/api/sessions")).items; } catch (e) { items = []; }
  select.innerHTML = items.map(s => `<option value="${s.id}" data-handedness="${s.handedness}">#${s.id} ${ufg.escape(s.hand)} + ${ufg.escape(s.object)}</option>`).join("")
    || `<option value="">no live session: start one on the dashboard</option>`;
  if (wanted) select.value = wanted;
  ufg.el("capture").disabled = !select.value;
  const opt = select.selectedOptions[0];
  if (opt && opt.dataset.handedness) ufg.el("handedness").value = opt.dataset.handedness;
}

function drawResults(results) {
  const canvas = ufg.el("overlay");
  const ctx = canvas.getContext("2d");
  ctx.save();
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  ctx.drawImage(results.image, 0, 0, canvas.width, canvas.height);
  for (const lm of results.multiHandLandmarks || []) {
    ctx.strokeStyle = "#e040c0"; ctx.lineWidth = 3;
    for (const [a, b] of BONES) {
      ctx.beginPath();
      ctx.moveTo(lm[a].x * canvas.width, lm[a].y * canvas.height);
      ctx.lineTo(lm[b].x * canvas.width, lm[b].y * canvas.height);
      ctx.stroke();
    }
    ctx.fillStyle = "#ffd21e";
    for (const p of lm) { ctx.beginPath(); ctx.arc(p.x * canvas.width, p.y * canvas.height, 4, 0, 2 * Math.PI); ctx.fill(); }
  }
  ctx.restore();
}

// MediaPipe's world landmarks are metres but centred on the hand, so they carry the hand's shape and orientation
// and no position. The position comes from the image: the palm's pixel position and its apparent size against its
// metric size give depth by the pinhole model (focal length ~ image width, a ~53 degree webcam). The keypoints sent
// are the world landmarks moved to that estimated camera-frame position (x right, y down, z away; metres).
const PALM = [0, 5, 9, 13, 17];
const SIZE_BONES = [[0, 5], [0, 17], [5, 17], [0, 9]];
function cameraKeypoints(world, image, width, height) {
  const f = width;  // focal length in pixels
  let metric = 0, pixels = 0;
  for (const [a, b] of SIZE_BONES) {
    metric += Math.hypot(world[a].x - world[b].x, world[a].y - world[b].y, world[a].z - world[b].z);
    pixels += Math.hypot((image[a].x - image[b].x) * width, (image[a].y - image[b].y) * height);
  }
  const centre = i => PALM.reduce((s, k) => s + i[k], 0) / PALM.length;
  const wc = { x: centre(world.map(p => p.x)), y: centre(world.map(p => p.y)), z: centre(world.map(p => p.z)) };
  const u = centre(image.map(p => p.x)) * width - width / 2, v = centre(image.map(p => p.y)) * height - height / 2;
  const Z = pixels > 1 ? f * metric / pixels : 0.5;
  const T = [u * Z / f, v * Z / f, Z];
  return world.map(p => [p.x - wc.x + T[0], p.y - wc.y + T[1], p.z - wc.z + T[2]]);
}

function onResults(results) {
  cap.framesProcessed += 1;
  if (cap.firstFrameMs === null) cap.firstFrameMs = performance.now() - t0;
  setStatus("model", "running", true);
  drawResults(results);
  const world = (results.multiHandWorldLandmarks || [])[0];
  const image = (results.multiHandLandmarks || [])[0];
  if (!world || !image) return;
  cap.detections += 1;
  if (ws && ws.readyState === WebSocket.OPEN) {
    seq += 1;
    const w = results.image.width || 640, h = results.image.height || 360;
    ws.send(JSON.stringify({
      seq, t: performance.now() / 1000, frame: "camera", handedness: ufg.el("handedness").value,
      keypoints: cameraKeypoints(world, image, w, h),
    }));
    cap.framesSent += 1;
  }
}

function onReply(msg) {
  if (msg.hello) { cap.hello = msg.hello; return; }
  if (msg.verdict) { cap.verdicts = (cap.verdicts || 0) + 1; return; }  // a capture's lift verdict, not a frame
  if (msg.proposals) { cap.proposals = msg.proposals; if (cap.onProposals) cap.onProposals(msg.proposals); return; }  // progress of proposals asked with this session
  cap.replies += 1;
  cap.lastReply = msg;
  if (msg.error) {
    cap.errors.push(msg.error);
    ufg.el("frame-error").textContent = `frame ${msg.seq}: ${msg.error.reason || msg.error.code}`;
    return;
  }
  ufg.el("frame-error").textContent = "";
  const n = (msg.contacts || []).length;
  const ind = ufg.el("indicator");
  ind.textContent = ufg.indicatorText(msg.force_closure, msg.epsilon, n);
  ind.className = "indicator " + (msg.force_closure ? "fc" : "nofc");
  ufg.el("functional").textContent = ufg.functionalText(msg.functional);
  latencies.push(msg.latency_ms); if (latencies.length > 100) latencies.shift();
  const sorted = [...latencies].sort((a, b) => a - b);
  const p50 = sorted[Math.floor(sorted.length / 2)] || 0;
  ufg.el("stats").textContent = `${cap.replies} frames processed · server latency p50 ${p50.toFixed(2)} ms · dropped ${msg.dropped}`;
}

// Close codes after which connecting again cannot help, with what the page says: server/stream_codes.py's FINAL
// (the server's and the Python clients' list; tests/test_stream_protocol.py keeps the two equal). Any other close
// (a network drop, 1006; a restarting proxy, 1012) reconnects with backoff; 4409 (another connection still streams
// it) too: after a drop the server frees the stale connection within its ping timeout (~40 s).
const FINAL_CLOSES = {
  1000: "stopped",
  1001: "the session was closed",
  4401: "the token was not accepted: sign in again",
  4403: "this session belongs to another annotator",
  4404: "the session is not live any more (closed, or the server restarted): start a new one on the dashboard",
};
const RETRY_S = [1, 2, 4, 8, 10];

function connect(sessionId) {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const url = `${proto}//${location.host}/api/sessions/${sessionId}/stream?token=${encodeURIComponent(ufg.token())}`;
  const sock = ws = new WebSocket(url);
  if (!attempt) setStatus("connection", "connecting…");
  sock.onopen = () => {
    attempt = 0;
    cap.streaming = true; cap.closed = null;
    setStatus("connection", `streaming to session #${sessionId}`, true);
  };
  sock.onmessage = ev => { try { onReply(JSON.parse(ev.data)); } catch (e) { cap.errors.push({ code: "client", reason: String(e) }); } };
  sock.onclose = ev => {
    if (sock !== ws) return;  // an old socket of this page (Stop, then Start)
    cap.streaming = false;
    const why = `${ev.code}${ev.reason ? ": " + ev.reason : ""}`;
    if (!running || ev.code in FINAL_CLOSES) {
      cap.closed = ev.code;
      setStatus("connection", `closed (${why})${ev.code in FINAL_CLOSES ? " · " + FINAL_CLOSES[ev.code] : ""}`, false);
      return;
    }
    const wait = RETRY_S[Math.min(attempt, RETRY_S.length - 1)];
    attempt += 1;
    setStatus("connection", `connection lost (${why}): reconnecting in ${wait} s (attempt ${attempt})`, false);
    retryTimer = setTimeout(() => {
      retryTimer = null;
      if (!running) return;
      cap.reconnects += 1;
      connect(sessionId);
    }, wait * 1000);
  };
  sock.onerror = () => { if (!attempt) setStatus("connection", "error", false); };
}

async function frameLoop(video) {
  if (!running) return;
  if (!busy && video.readyState >= 2) {
    busy = true;
    try { await hands.send({ image: video }); }
    catch (e) { cap.errors.push({ code: "mediapipe", reason: String(e) }); setStatus("model", "failed: " + e, false); }
    busy = false;
  }
  if ("requestVideoFrameCallback" in video) video.requestVideoFrameCallback(() => frameLoop(video));
  else requestAnimationFrame(() => frameLoop(video));
}

async function start() {
  const sessionId = ufg.el("session").value;
  if (!ufg.token()) { ufg.el("frame-error").textContent = "sign in first"; return; }
  if (!sessionId) { ufg.el("frame-error").textContent = "no live session: start one on the dashboard or in the viewer"; return; }
  ufg.el("start").disabled = true; ufg.el("stop").disabled = false;
  const video = ufg.el("video");
  try {
    const stream = await navigator.mediaDevices.getUserMedia({ video: { width: 640, height: 360 }, audio: false });
    video.srcObject = stream;
    await video.play();
    setStatus("camera", `${video.videoWidth}×${video.videoHeight}`, true);
  } catch (e) {
    setStatus("camera", "not available: " + e.message, false);
    ufg.el("start").disabled = false; ufg.el("stop").disabled = true;
    return;
  }
  if (!hands) {
    setStatus("model", "loading the hand model…");
    hands = new Hands({ locateFile: f => MP_BASE + f });
    hands.setOptions({ maxNumHands: 1, modelComplexity: 1, minDetectionConfidence: 0.5, minTrackingConfidence: 0.5 });
    hands.onResults(onResults);
  }
  connect(sessionId);
  running = true; t0 = performance.now();
  frameLoop(video);
}

function stop() {
  running = false;
  if (retryTimer) { clearTimeout(retryTimer); retryTimer = null; }
  attempt = 0;
  if (ws) ws.close(1000, "stopped");
  const video = ufg.el("video");
  if (video.srcObject) { video.srcObject.getTracks().forEach(t => t.stop()); video.srcObject = null; }
  setStatus("camera", "off");
  ufg.el("start").disabled = false; ufg.el("stop").disabled = true;
}

ufg.el("start").onclick = start;
ufg.el("stop").onclick = stop;
ufg.el("capture").onclick = captureGrasp;
document.addEventListener("keydown", ev => {
  const typing = ["INPUT", "SELECT", "TEXTAREA"].includes(ev.target.tagName);
  const plain = !ev.ctrlKey && !ev.metaKey && !ev.altKey && !ev.repeat;  // a held key captures once
  if ((ev.key === "c" || ev.key === "C") && !typing && plain) captureGrasp();
});
ufg.el("session").onchange = () => {
  ufg.el("capture").disabled = !ufg.el("session").value;
  const opt = ufg.el("session").selectedOptions[0];
  if (opt && opt.dataset.handedness) ufg.el("handedness").value = opt.dataset.handedness;
};
ufg.api("/api/health").then(h => {
  const viewer = ufg.viewerUrl(h);
  if (viewer) { ufg.el("viewer-link").href = viewer; ufg.el("viewer-link-2").href = viewer; }
}).catch(() => {});
ufg.signInBox(me => {
  if (!me) return;
  loadSessions();
  if (window.ufgOneScreen) window.ufgOneScreen.signedIn(me);  // the one-screen page (studio.js) builds on this one
});
