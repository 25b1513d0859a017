// Dashboard: counts by status / hand / category, live sessions, recent grasps, new session, exports, the seed dataset.
"use strict";

const STATUSES = ["pending", "accepted", "rejected", "imported"];
const dash = { hands: [], objects: [], me: null };
const CHOICES_KEY = "ufg_dashboard_choices";

function fillCounts(tableId, rows) {
  const body = ufg.el(tableId).querySelector("tbody");
  body.innerHTML = rows.map(([name, n]) =>
    `<tr data-key="${ufg.escape(name)}"><td>${ufg.escape(name)}</td><td class="num">${n}</td></tr>`).join("");
}

function options(select, values, any) {
  const all = any ? [["", any], ...values.map(v => [v, v])] : values.map(v => [v, v]);
  select.innerHTML = all.map(([v, text]) => `<option value="${ufg.escape(v)}">${ufg.escape(text)}</option>`).join("");
}

// Every page of the object library (a generated library holds hundreds; the API pages them).
async function allObjects() {
  const items = [];
  let offset = 0;
  while (offset !== null) {
    const page = await ufg.api(`/api/objects?offset=${offset}`);
    items.push(...page.items);
    offset = page.next_offset;
  }
  return { items };
}

async function loadCatalogue() {
  const [hands, objects] = await Promise.all([ufg.api("/api/hands"), allObjects()]);
  dash.hands = hands.items.filter(h => !h.error).map(h => h.name);
  dash.objects = objects.items.filter(o => !o.error);
  const handChoices = [];
  for (const h of dash.hands) { handChoices.push(h); if (!h.endsWith("_left") && !dash.hands.includes(h + "_left")) handChoices.push(h + "_left"); }
  options(ufg.el("new-hand"), handChoices);
  options(ufg.el("export-hand"), dash.hands);
  options(ufg.el("export-category"), [...new Set(dash.objects.map(o => o.category))].sort(), "any");
  options(ufg.el("new-object"), dash.objects.map(o => o.name));
  // the last choices of both forms come back after a reload (the Part list once it follows the category)
  ufg.rememberChoices(CHOICES_KEY, ["new-hand", "new-object", "new-calibration", "export-hand", "export-status",
    "export-category", "export-lift"]);
  exportParts();
  ufg.rememberChoices(CHOICES_KEY, ["export-part"]);
}

// The Part list offers the functional parts of the objects of the chosen category (of every object for "any").
function exportParts() {
  const cat = ufg.el("export-category").value;
  const objs = dash.objects.filter(o => !cat || o.category === cat);
  const select = ufg.el("export-part"), was = select.value;
  options(select, [...new Set(objs.flatMap(o => o.part_names || []))].sort(), "any");
  if ([...select.options].some(o => o.value === was)) select.value = was;
}

// Every count from one request (GET /api/grasps/stats: one grouped query); the known hands and categories are
// listed with their zeros, and any other name the grasps carry (a hand removed since) too.
async function loadCounts() {
  const stats = await ufg.api("/api/grasps/stats");
  const named = (known, counts) => [...new Set([...known, ...Object.keys(counts)])].sort().map(k => [k, counts[k] || 0]);
  fillCounts("by-status", STATUSES.map(s => [s, stats.by_status[s] || 0]));
  fillCounts("by-hand", named(dash.hands, stats.by_hand));
  fillLiftShares(stats.lift_by_hand || {});
  fillCounts("by-category", named(dash.objects.map(o => o.category), stats.by_category));
  fillAnnotators(stats.by_annotator, stats.lift_by_annotator || {});
  fillSources(stats.by_source || {});
  fillModels(stats.by_model || {});
  // accepted grasps a re-run lift test (ufg sim relift --apply) found failing: the viewer's review queue for them
  const failed = stats.accepted_lift_failed || 0, line = ufg.el("lift-failed");
  line.hidden = !failed;
  line.textContent = failed ? `${failed} accepted grasp${failed === 1 ? "" : "s"} failed the lift test when judged ` +
    "again: in the viewer, Review queue \"accepted, lift failed\"" : "";
}

// The share of lift-tested grasps that held ({passed, failed, not_run} from GET /api/grasps/stats), "—" if none was
// tested: a hand (its calibration) or an annotator (their grip) whose captures keep failing stands out.
function heldShare(c) {
  const tested = c ? c.passed + c.failed : 0;
  return tested ? `${Math.round(100 * c.passed / tested)} %` : "—";
}

function fillLiftShares(liftByHand) {
  ufg.el("by-hand").querySelectorAll("tr[data-key]").forEach(row => {
    const cell = document.createElement("td");
    cell.className = "share";
    cell.title = "grasps whose lift test passed, of those tested";
    const share = heldShare(liftByHand[row.dataset.key]);
    cell.textContent = share === "—" ? share : `${share} held`;
    row.appendChild(cell);
  });
}

function fillAnnotators(byAnnotator, liftByAnnotator) {
  const body = ufg.el("by-annotator").querySelector("tbody");
  body.innerHTML = Object.entries(byAnnotator).map(([name, n]) => {
    const reviewed = n.accepted + n.rejected;
    const share = reviewed ? `${Math.round(100 * n.accepted / reviewed)} %` : "—";
    return `<tr data-key="${ufg.escape(name)}"><td>${ufg.escape(name)}</td><td class="num">${n.pending}</td>
      <td class="num">${n.accepted}</td><td class="num">${n.rejected}</td><td class="num">${share}</td>
      <td class="num">${heldShare(liftByAnnotator[name])}</td></tr>`;
  }).join("") || `<tr><td colspan="6" class="muted">no grasp captured yet</td></tr>`;
}

// The acceptance rate per source (human captures, generated, model proposals, imported): are the model's proposals
// worth a reviewer's time?
function fillSources(bySource) {
  const body = ufg.el("by-source").querySelector("tbody");
  body.innerHTML = Object.entries(bySource).map(([name, n]) => {
    const reviewed = n.accepted + n.rejected;
    const share = reviewed ? `${Math.round(100 * n.accepted / reviewed)} %` : "—";
    return `<tr data-key="${ufg.escape(name)}"><td>${ufg.escape(name)}</td><td class="num">${n.pending}</td>
      <td class="num">${n.accepted}</td><td class="num">${n.rejected}</td><td class="num">${share}</td></tr>`;
  }).join("") || `<tr><td colspan="5" class="muted">no grasp yet</td></tr>`;
}

// Each synthesis model's proposals: how many reviewers accepted, and how long a proposal waited for its decision.
function duration(s) {
  if (s === null || s === undefined) return "—";
  return s < 60 ? `${Math.round(s)} s` : s < 3600 ? `${Math.round(s / 60)} min` : `${(s / 3600).toFixed(1)} h`;
}

function fillModels(byModel) {
  const body = ufg.el("by-model").querySelector("tbody");
  body.innerHTML = Object.entries(byModel).map(([name, n]) => {
    const reviewed = n.accepted + n.rejected;
    const share = reviewed ? `${Math.round(100 * n.accepted / reviewed)} %` : "—";
    return `<tr data-key="${ufg.escape(name)}"><td>${ufg.escape(name)}</td><td class="num">${n.pending}</td>
      <td class="num">${n.accepted}</td><td class="num">${n.rejected}</td><td class="num">${share}</td>
      <td class="num">${duration(n.median_decision_s)}</td></tr>`;
  }).join("") || `<tr><td colspan="6" class="muted">no model proposal yet</td></tr>`;
}

function activity(s) {
  if (s.streaming) return "streaming";
  const idle = s.idle_s || 0;
  return idle < 60 ? `idle ${Math.round(idle)} s` : idle < 3600 ? `idle ${Math.round(idle / 60)} min`
    : `idle ${(idle / 3600).toFixed(1)} h`;
}

async function loadSessions() {
  const data = await ufg.api("/api/sessions");
  const body = ufg.el("sessions").querySelector("tbody");
  body.innerHTML = data.items.map(s => {
    const lf = s.last_frame ? ufg.indicatorText(s.last_frame.force_closure, s.last_frame.epsilon, s.last_frame.n_contacts) : "—";
    return `<tr><td>${s.id}</td><td>${ufg.escape(s.owner)}</td><td>${ufg.escape(s.hand)}</td><td>${ufg.escape(s.object)}</td>
      <td class="num">${s.frames_processed}</td><td>${ufg.escape(lf)}</td><td>${activity(s)}</td>
      <td><a href="/capture.html?session=${s.id}">webcam</a></td></tr>`;
  }).join("") || `<tr><td colspan="8" class="muted">no live session</td></tr>`;
}

async function loadRecent() {
  const data = await ufg.api("/api/grasps?limit=15");
  const body = ufg.el("recent").querySelector("tbody");
  body.innerHTML = data.items.map(g => `<tr><td>${g.id}</td><td>${ufg.escape(g.hand)}</td><td>${ufg.escape(g.object)}</td>
      <td>${g.status}</td><td>${g.force_closure ? "ε " + Number(g.epsilon).toFixed(3) : "no"}</td>
      <td>${g.lift_passed === null ? "—" : (g.lift_passed ? "passed" : "failed")}</td>
      <td>${ufg.escape(g.annotator || "")}</td><td>${ufg.escape((g.created_at || "").slice(0, 19))}</td></tr>`).join("")
    || `<tr><td colspan="8" class="muted">no grasp yet</td></tr>`;
}

// The seed dataset (GET /api/dataset/stats, reviewers and admins): stacked bars of grasps per category and hand
// (an inline SVG, no library), each template's pass rate and the disturbance test per hand.
const BAR_COLOURS = ["#4e79a7", "#f28e2b", "#59a14f", "#e15759", "#76b7b2", "#edc948", "#b07aa1"];

function datasetPlot(byCategoryHand) {
  const keys = Object.keys(byCategoryHand);
  const cats = [...new Set(keys.map(k => k.split("/")[0]))].sort();
  const hands = [...new Set(keys.map(k => k.split("/")[1]))].sort();
  if (!cats.length) return `<p class="muted">no grasp yet</p>`;
  const total = c => hands.reduce((n, h) => n + (byCategoryHand[`${c}/${h}`] || 0), 0);
  const top = Math.max(1, ...cats.map(total));
  const w = 56, h = 160, left = 40, width = left + cats.length * w + 110;
  let bars = "";
  cats.forEach((c, i) => {
    let y = h;
    hands.forEach((hand, j) => {
      const n = byCategoryHand[`${c}/${hand}`] || 0;
      const bh = h * n / top;
      y -= bh;
      if (n) bars += `<rect x="${left + i * w + 6}" y="${y.toFixed(1)}" width="${w - 12}" height="${bh.toFixed(1)}"
        fill="${BAR_COLOURS[j % BAR_COLOURS.length]}" data-key="${ufg.escape(c)}/${ufg.escape(hand)}"><title>${ufg.escape(c)}, ${ufg.escape(hand)}: ${n}</title></rect>`;
    });
    bars += `<text x="${left + i * w + w / 2}" y="${h + 14}" text-anchor="middle" font-size="10">${ufg.escape(c.replace("_", " "))}</text>
      <text x="${left + i * w + w / 2}" y="${(y - 3).toFixed(1)}" text-anchor="middle" font-size="10">${total(c)}</text>`;
  });
  const legend = hands.map((hand, j) => `<rect x="${width - 100}" y="${10 + j * 16}" width="10" height="10"
    fill="${BAR_COLOURS[j % BAR_COLOURS.length]}"/><text x="${width - 85}" y="${19 + j * 16}" font-size="11">${ufg.escape(hand)}</text>`).join("");
  return `<svg id="dataset-bars" role="img" aria-label="grasps per category and hand" width="${width}" height="${h + 22}"
    viewBox="0 0 ${width} ${h + 22}"><text x="2" y="10" font-size="10">${top}</text>
    <line x1="${left}" y1="${h}" x2="${left + cats.length * w}" y2="${h}" stroke="currentColor"/>${bars}${legend}</svg>`;
}

async function loadDataset() {
  if (!dash.me || !["admin", "reviewer"].includes(dash.me.role)) return;
  const stats = await ufg.api("/api/dataset/stats");
  ufg.el("dataset-card").hidden = false;
  ufg.el("dataset-plot").innerHTML = datasetPlot(stats.by.category_hand || {});
  ufg.el("dataset-templates").querySelector("tbody").innerHTML = Object.entries(stats.pass_rate_per_template)
    .map(([name, r]) => `<tr data-key="${ufg.escape(name)}"><td>${ufg.escape(name)}</td><td class="num">${r.tried}</td>
      <td class="num">${r.validated}</td><td class="num">${r.rate === null ? "—" : `${(100 * r.rate).toFixed(1)} %`}</td></tr>`)
    .join("") || `<tr><td colspan="4" class="muted">no generator run yet (ufg dataset generate)</td></tr>`;
  ufg.el("dataset-disturbance").querySelector("tbody").innerHTML = Object.entries(stats.disturbance_by_hand)
    .map(([hand, d]) => `<tr data-key="${ufg.escape(hand)}"><td>${ufg.escape(hand)}</td><td class="num">${d.passed}</td>
      <td class="num">${d.failed}</td><td class="num">${d.not_run}</td></tr>`).join("");
  const src = Object.entries(stats.by.source || {}).map(([k, n]) => `${k} ${n}`).join(", ");
  const hit = stats.functional_hit_rate === null ? "—" : `${Math.round(100 * stats.functional_hit_rate)} %`;
  ufg.el("dataset-summary").textContent = `${stats.grasps} grasps (${src || "none"}); a contact on a functional part: ${hit}`;
}

async function loadExports() {
  if (!dash.me || !["admin", "reviewer"].includes(dash.me.role)) return;
  const data = await ufg.api("/api/exports");
  const body = ufg.el("exports").querySelector("tbody");
  body.innerHTML = data.items.slice(0, 10).map(j => `<tr><td>${j.id}</td><td>${j.status}</td>
      <td class="num">${j.rows_done ?? ""}/${j.rows_total ?? ""}</td><td>${ufg.escape(JSON.stringify(j.params))}</td>
      <td>${j.status === "done" ? `<button class="secondary download" data-id="${j.id}">download</button>` : ufg.escape(j.error || "")}</td></tr>`).join("");
  body.querySelectorAll("button.download").forEach(b => b.onclick = () => download(b.dataset.id));
}

async function download(id) {
  const res = await fetch(`/api/exports/${id}/download`, { headers: { Authorization: "Bearer " + ufg.token() } });
  if (!res.ok) { ufg.el("export-result").textContent = `download failed: ${res.status}`; return; }
  const blob = await res.blob();
  const a = document.createElement("a");
  a.href = URL.createObjectURL(blob);
  const cd = res.headers.get("content-disposition") || "";
  a.download = (cd.match(/filename="?([^";]+)"?/) || [null, `export-${id}.zip`])[1];
  a.click();
}

async function startExport(format) {
  const status = ufg.el("export-status").value;
  const statuses = status === "all" ? ["accepted", "pending", "imported"] : [status];
  try {
    const body = { hand: ufg.el("export-hand").value, format, statuses };
    if (ufg.el("export-category").value) body.category = ufg.el("export-category").value;
    if (ufg.el("export-part").value) body.part = ufg.el("export-part").value;
    if (ufg.el("export-lift").value === "passed") body.lift_passed = true;
    const job = await ufg.api("/api/exports", { method: "POST", body });
    ufg.el("export-result").textContent = `export #${job.id} ${job.status}`;
    setTimeout(loadExports, 1000);
  } catch (e) { ufg.el("export-result").textContent = e.message; }
}

async function startSession() {
  const hand = ufg.el("new-hand").value;
  const cal = ufg.el("new-calibration").value;
  try {
    const s = await ufg.api("/api/sessions", { method: "POST", body: {
      hand, object: ufg.el("new-object").value, calibration: cal,
      handedness: hand.endsWith("_left") ? "left" : "right", mode: "webcam" } });
    ufg.el("new-session-result").innerHTML = `session #${s.id} started: <a href="/capture.html?session=${s.id}">open the webcam page</a>`;
    loadSessions();
  } catch (e) { ufg.el("new-session-result").textContent = e.message; }
}

function showLiftCriteria(c) {
  // health.lift_test (UFG_LIFT_*): the lift test every capture runs, so annotators and reviewers know the bar
  if (!c) return;
  const cm = m => `${+(m * 100).toFixed(1)} cm`;
  ufg.el("lift-criteria").textContent = `Lift test: the palm rises ${cm(c.height_m)} in ${c.lift_duration_s} s and ` +
    `holds ${c.hold_duration_s} s; a grasp passes when the object moved less than ${cm(c.max_translation_m)} and ` +
    `turned less than ${c.max_rotation_deg}° relative to the palm.`;
}

function showBackups(b) {
  // health.backups (server/studio/backup_schedule.py): off, or the schedule with the last backup and whether it worked
  const el = ufg.el("backup-status");
  if (!b || !b.enabled) {
    el.textContent = "Backups: off. Set UFG_BACKUP_DIR for one a day, or run `ufg db backup DEST`.";
    el.className = "muted";
    return;
  }
  const last = b.last ? new Date(b.last).toLocaleString() : "none yet";
  const failed = b.last_ok === false;
  el.textContent = `Backups: every ${b.every_h} h, the newest ${b.keep} kept; last ${last}` +
    (failed ? ". The last attempt FAILED: see the server log." : ".") + (b.running ? " A backup is running." : "");
  el.className = failed ? "error" : "muted";
  ufg.el("backup-now").hidden = !(dash.me && dash.me.role === "admin");
}

async function backUpNow() {
  try {
    await ufg.api("/api/backups", { method: "POST" });
    ufg.el("backup-result").textContent = "backup started";
    setTimeout(refresh, 2000);
  } catch (e) { ufg.el("backup-result").textContent = e.message; }
}

async function refresh() {
  ufg.el("dashboard-error").textContent = "";
  try {
    const health = await ufg.api("/api/health");
    const viewer = ufg.viewerUrl(health);
    if (viewer) ufg.el("viewer-link").href = viewer;
    if (!dash.me) { ufg.el("dashboard-error").textContent = "Sign in with your API token to see the studio."; return; }
    showBackups(health.backups);
    showLiftCriteria(health.lift_test);
    if (!dash.hands.length) await loadCatalogue();
    await Promise.all([loadCounts(), loadSessions(), loadRecent(), loadExports(), loadDataset()]);
    document.body.dataset.loaded = "1";
  } catch (e) { ufg.el("dashboard-error").textContent = e.message; }
}

document.querySelectorAll("button.export").forEach(b => b.onclick = () => startExport(b.dataset.format));
ufg.el("export-category").onchange = exportParts;
ufg.el("new-session").onclick = startSession;
ufg.el("backup-now").onclick = backUpNow;
ufg.signInBox(me => { dash.me = me; refresh(); });
setInterval(() => { if (dash.me) refresh(); }, 10000);
