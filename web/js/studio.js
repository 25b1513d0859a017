// The annotator's one screen (web/studio.html): start a session here, stream the webcam into it (capture.js, the
// webcam page's script, runs on this page's elements), watch it in the embedded 3-D viewer, capture, propose grasps
// from the active model, and accept or reject the session's captures and the proposals (reviewers accept).
"use strict";

const one = window.ufgOneScreen = { proposals: [], judged: [], firstShownMs: null, captures: [], decided: [], me: null,
  streamed: [] };

// POST /api/proposals with the streamed session: its stream says how far the judging is (capture.js hands the
// {"proposals": ...} messages on), so the count moves without waiting for the next poll
function onStreamedProposals(p) {
  one.streamed.push(p);
  if (p.status === "judging") ufg.el("proposal-result").textContent = `judging the proposals in MuJoCo: ${p.judged} / ${p.of}…`;
}

function verdictText(g) {
  const fc = ufg.indicatorText(g.force_closure, g.epsilon, g.contacts !== undefined ? g.contacts : (g.contact_bodies || []).length);
  const lift = g.lift_passed === null || g.lift_passed === undefined ? "lift not run" : g.lift_passed ? "held" : "dropped";
  return `${fc} · ${lift}`;
}

function decisionButtons(id) {
  return `<button class="secondary" data-decide="accept" data-id="${id}">Accept</button>
    <button class="secondary" data-decide="reject" data-id="${id}">Reject</button>`;
}

async function decide(id, decision) {
  const out = ufg.el("decision-result");
  try {
    const g = await ufg.api(`/api/grasps/${id}`);
    const r = await ufg.api(`/api/grasps/${id}/${decision}`, { method: "POST", body: { version: g.version, note: ufg.el("decision-note").value } });
    one.decided.push([id, r.status]);
    out.className = ""; out.textContent = `grasp #${id} ${r.status}`;
    ufg.el("decision-note").value = "";
  } catch (e) {
    out.className = "error"; out.textContent = `grasp #${id}: ${e.message}`;
  }
  await Promise.all([refreshProposals(), refreshCaptures()]);
}

document.addEventListener("click", ev => {
  const b = ev.target.closest("button[data-decide]");
  if (b) decide(Number(b.dataset.id), b.dataset.decide);
});

async function refreshProposals() {
  const body = ufg.el("proposals").querySelector("tbody");
  const rows = [];
  for (const p of one.proposals) {
    let status = "?";
    try { status = (await ufg.api(`/api/grasps/${p.grasp_id}`)).status; } catch (e) { status = "gone"; }
    rows.push(`<tr data-key="${p.grasp_id}"><td>${p.rank + 1}</td><td>#${p.grasp_id}</td><td>${ufg.escape(verdictText(p))}</td>
      <td class="status">${ufg.escape(status)}</td><td>${status === "pending" ? decisionButtons(p.grasp_id) : ""}</td></tr>`);
  }
  body.innerHTML = rows.join("") || `<tr><td colspan="5" class="muted">no proposal yet</td></tr>`;
}

async function refreshCaptures() {
  const sid = ufg.el("session").value, body = ufg.el("captures").querySelector("tbody");
  if (!sid) { body.innerHTML = `<tr><td colspan="4" class="muted">no session</td></tr>`; return; }
  let items = [];
  try { items = (await ufg.api(`/api/sessions/${sid}/captures`)).items; } catch (e) { items = []; }
  one.captures = items.map(g => g.id);
  body.innerHTML = items.map(g => `<tr data-key="${g.id}"><td>#${g.id}</td><td>${ufg.escape(verdictText(g))}</td>
    <td class="status">${ufg.escape(g.status)}</td><td>${g.status === "pending" ? decisionButtons(g.id) : ""}</td></tr>`).join("")
    || `<tr><td colspan="4" class="muted">no capture yet</td></tr>`;
}

async function startSession() {
  const out = ufg.el("one-session-result");
  try {
    const s = await ufg.api("/api/sessions", { method: "POST", body: {
      hand: ufg.el("one-hand").value, object: ufg.el("one-object").value, handedness: ufg.el("handedness").value } });
    await loadSessions();  // capture.js: the session list, this one in it
    ufg.el("session").value = String(s.id);
    ufg.el("session").onchange();
    out.className = ""; out.textContent = `session #${s.id} started: Start camera`;
    refreshCaptures();
  } catch (e) { out.className = "error"; out.textContent = e.message; }
}

function showJudged() {
  // the proposals judged so far, each shown as soon as its verdict is in (stored and ranked when all are judged)
  const body = ufg.el("proposals").querySelector("tbody");
  body.innerHTML = one.judged.map((p, k) => `<tr data-index="${p.index}" class="judged"><td>${k + 1}</td><td class="muted">judged</td>
    <td>${ufg.escape(verdictText(p))}</td><td class="status">judging the rest…</td><td></td></tr>`).join("");
}

async function propose() {
  const out = ufg.el("proposal-result"), button = ufg.el("propose");
  if (button.disabled) return;
  button.disabled = true;
  out.className = "muted"; out.textContent = "proposing… each grasp is judged in MuJoCo";
  one.judged = []; one.proposals = []; one.firstShownMs = null;
  const t0 = performance.now();
  try {
    // checked at once, judged in the background: each judged proposal is listed as soon as its verdict is in
    const body = { hand: ufg.el("one-hand").value, object: ufg.el("one-object").value,
      n: Number(ufg.el("proposal-n").value), background: true };
    const cap = window.ufgCapture;
    cap.onProposals = onStreamedProposals;
    if (cap.streaming && ufg.el("session").value) body.session = Number(ufg.el("session").value);
    one.streamed = [];
    let job;
    try { job = await ufg.api("/api/proposals", { method: "POST", body }); } catch (e) {
      if (!body.session || e.status !== 403) throw e;
      delete body.session;  // another annotator's session (an admin streaming it): progress by polling only
      job = await ufg.api("/api/proposals", { method: "POST", body });
    }
    for (;;) {
      if (job.items.length) {
        one.judged.push(...job.items);
        if (one.firstShownMs === null) one.firstShownMs = performance.now() - t0;
        showJudged();
      }
      if (job.status !== "running") break;
      if (!one.streamed.length) out.textContent = `judging the proposals in MuJoCo: ${job.judged} / ${job.n}…`;
      await new Promise(resolve => setTimeout(resolve, 100));
      job = await ufg.api(`/api/proposals/jobs/${job.id}?since=${one.judged.length}`);
    }
    if (job.status !== "done") throw new Error(`${job.error.status}: ${job.error.message}`);
    const r = job.reply;
    one.proposals = r.items;
    out.className = ""; out.textContent = `${r.n} proposals from ${r.model} (seed ${r.seed}): ${r.held} held · judged in ${r.judge_s.toFixed(1)} s`;
    await refreshProposals();
  } catch (e) { out.className = "error"; out.textContent = e.message; }
  finally { button.disabled = false; }
}

one.refreshModels = async () => {
  // Propose only where the server has torch and a model (GET /api/models), as the viewer's panel
  let models = { torch: false, items: [] };
  try { models = await ufg.api("/api/models"); } catch (e) { /* an old server: no models */ }
  ufg.el("proposals-card").hidden = !(models.torch && models.items.length);
};

one.signedIn = async me => {
  one.me = me;
  const [hands, objects] = await Promise.all([ufg.api("/api/hands"), ufg.api("/api/objects")]);
  ufg.el("one-hand").innerHTML = hands.items.map(h => `<option>${ufg.escape(h.name)}</option>`).join("");
  ufg.el("one-object").innerHTML = objects.items.map(o => `<option>${ufg.escape(o.name)}</option>`).join("");
  ufg.rememberChoices("ufg_one_screen", ["one-hand", "one-object"]);
  await one.refreshModels();
  refreshCaptures();
  await embedViewer();
  document.body.dataset.loaded = "1";
};

ufg.el("one-start-session").onclick = startSession;
ufg.el("propose").onclick = propose;
document.addEventListener("keydown", ev => {
  const typing = ["INPUT", "SELECT", "TEXTAREA"].includes(ev.target.tagName);
  if ((ev.key === "p" || ev.key === "P") && !typing && !ev.ctrlKey && !ev.metaKey && !ev.altKey && !ev.repeat) propose();
});
async function embedViewer() {
  // the embedded 3-D viewer signs in as this page's user: a one-time code (POST /api/me/viewer-code) in the path of
  // its websocket (viser's ?websocket= parameter), never a token typed or shown; without a code, its sign-in box
  const frame = ufg.el("viewer-frame");
  let viewer = "";
  try { viewer = ufg.viewerUrl(await ufg.api("/api/health")).replace(/\/$/, ""); } catch (e) { return; }
  if (!viewer) return;
  let src = viewer;
  try {
    const r = await ufg.api("/api/me/viewer-code", { method: "POST" });
    const ws = `${viewer.replace(/^http/, "ws")}/signin/${encodeURIComponent(r.code)}`;
    src = `${viewer}/?websocket=${encodeURIComponent(ws)}`;
  } catch (e) { /* signed out: the viewer's own sign-in box */ }
  frame.dataset.viewer = viewer;
  frame.src = src;
}
setInterval(() => { if (ufg.token()) refreshCaptures(); }, 3000);
