// Shared helpers of the UFG Studio pages: the API token (kept in this browser's localStorage), authorised fetch,
// and the force-closure indicator text (the same wording as the 3-D viewer).
"use strict";

const ufg = {
  tokenKey: "ufg_token",
  token() { return localStorage.getItem(this.tokenKey) || ""; },
  setToken(t) { if (t) localStorage.setItem(this.tokenKey, t.trim()); else localStorage.removeItem(this.tokenKey); },

  async api(path, options = {}) {
    const headers = Object.assign({}, options.headers || {});
    const token = this.token();
    if (token) headers["Authorization"] = "Bearer " + token;
    if (options.body && typeof options.body !== "string") {
      headers["Content-Type"] = "application/json";
      options = Object.assign({}, options, { body: JSON.stringify(options.body) });
    }
    const res = await fetch(path, Object.assign({}, options, { headers }));
    const text = await res.text();
    let data = null;
    try { data = text ? JSON.parse(text) : null; } catch (e) { data = { detail: text }; }
    if (!res.ok) {
      const err = (data && (data.error || data.detail)) || {};
      const message = typeof err === "string" ? err : (err.message || err.reason || JSON.stringify(err));
      const e = new Error(`${res.status}: ${message}`);
      e.status = res.status;
      throw e;
    }
    return data;
  },

  contacts(n) { return n === 1 ? "1 contact" : `${n} contacts`; },

  // A form's choices kept in this browser (localStorage under `key`, a {select id: value} object): each select in
  // `ids` gets its saved value back if it still offers it, and saves every change the user makes. Call it once
  // the selects hold their options.
  rememberChoices(key, ids) {
    const read = () => { try { return JSON.parse(localStorage.getItem(key) || "{}") || {}; } catch (e) { return {}; } };
    const saved = read();
    for (const id of ids) {
      const select = this.el(id);
      if (id in saved && [...select.options].some(o => o.value === saved[id])) select.value = saved[id];
      select.addEventListener("change", () => {
        const now = read();
        now[id] = select.value;
        localStorage.setItem(key, JSON.stringify(now));
      });
    }
  },

  // The 3-D viewer's URL from GET /api/health: this page's own host name at the viewer's port (what works on this
  // machine, across a LAN and from a docker host alike), or the configured UFG_VIEWER_PUBLIC_URL as it is.
  viewerUrl(health) {
    if (!health) return "";
    if (health.viewer_public || !health.viewer_port) return health.viewer_url || "";
    return `${location.protocol}//${location.hostname}:${health.viewer_port}`;
  },

  // "FORCE CLOSURE · ε 0.042 · 4 contacts" / "NO FORCE CLOSURE · 1 contact"
  indicatorText(forceClosure, epsilon, nContacts) {
    if (forceClosure === null || forceClosure === undefined) return "NO FRAME YET";
    if (forceClosure) return `FORCE CLOSURE · ε ${Number(epsilon).toFixed(3)} · ${this.contacts(nContacts)}`;
    return `NO FORCE CLOSURE · ${this.contacts(nContacts)}`;
  },

  // the stream reply's {part: [fingers]} as the viewer writes it: "on trigger: index · on handle: middle, ring"
  functionalText(functional) {
    return Object.entries(functional || {}).map(([part, fingers]) => `on ${part}: ${fingers.join(", ")}`).join(" · ");
  },

  el(id) { return document.getElementById(id); },

  escape(s) {
    return String(s).replace(/[&<>"']/g, c => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
  },

  // Fill the header's sign-in area: shows the user, or a token box.
  async signInBox(onChange) {
    const box = this.el("signin");
    const render = async () => {
      let me = null;
      if (this.token()) {
        try { me = await this.api("/api/me"); } catch (e) { me = null; }
      }
      if (me) {
        box.innerHTML = `<span id="signed-in-as">Signed in as <b>${this.escape(me.name)}</b> (${this.escape(me.role)})</span>
          <button class="secondary" id="viewer-code" title="a one-time code to sign the 3-D viewer in without typing your token there">Viewer sign-in code</button>
          <span id="viewer-code-result"></span>
          <button class="secondary" id="signout">Sign out</button>`;
        this.el("signout").onclick = () => { this.setToken(""); render(); };
        this.el("viewer-code").onclick = () => this.showViewerCode();
      } else {
        box.innerHTML = `<input id="token" type="password" placeholder="API token" size="28" autocomplete="off">
          <button id="signin-button">Sign in</button> <span id="signin-error" class="error"></span>`;
        this.el("signin-button").onclick = async () => {
          this.setToken(this.el("token").value);
          try { await this.api("/api/me"); render(); }
          catch (e) { this.setToken(""); this.el("signin-error").textContent = e.message; }
        };
      }
      if (onChange) onChange(me);
    };
    await render();
  },

  // A one-time sign-in code for the 3-D viewer (POST /api/me/viewer-code): viser's text boxes show what is typed,
  // so the viewer takes this short-lived code instead of the token.
  async showViewerCode() {
    const out = this.el("viewer-code-result");
    try {
      const r = await this.api("/api/me/viewer-code", { method: "POST" });
      const minutes = Math.round(r.expires_in_s / 60);
      out.innerHTML = `<code id="viewer-code-value" title="type it in the 3-D viewer's sign-in box">${this.escape(r.code)}</code> <span class="muted">${minutes} min, once</span>`;
    } catch (e) { out.textContent = e.message; }
  },
};
window.ufg = ufg;
