// The operators' page: live values from /events (Server-Sent Events), the
// platform's motion in uPlot, changes through the JSON API with the session's
// CSRF token. No framework; every live value sits in an element with
// data-field="NAME" (NAME: the status field it shows).
"use strict";

let csrf = null;
let plot = null;

function fields(name) { return document.querySelectorAll('[data-field="' + name + '"]'); }
function set(name, text) { for (const el of fields(name)) { el.textContent = text; } }
function fix(v, d) { return (typeof v === "number" && isFinite(v)) ? v.toFixed(d) : "-"; }

function message(text, ok) {
  const m = document.getElementById("message");
  m.textContent = text;
  m.className = ok ? "ok" : "error";
}

const AXIS_STATES = { 0: "undefined", 1: "idle", 2: "startup", 3: "full calibration", 4: "motor calibration",
  6: "encoder index search", 7: "encoder offset calibration", 8: "closed loop", 9: "lockin spin",
  10: "encoder dir find", 11: "homing", 12: "encoder hall polarity", 13: "encoder hall phase" };

function faultText(f) {
  if (!f) { return "none"; }
  let t = f.name;
  if (f.axis_error !== null && f.axis_error !== undefined) {
    t += " 0x" + f.axis_error.toString(16) + (f.axis_error_names.length ? " (" + f.axis_error_names.join(", ") + ")" : "");
  }
  return t;
}

function showStatus(ev) {
  const link = document.getElementById("link");
  link.textContent = ev.up ? "daemon up" : "daemon down";
  link.className = "badge " + (ev.up ? "up" : "down");
  link.title = ev.error || "";
  const s = ev.status;
  if (!s) { return; }
  const badge = document.getElementById("state-badge");
  badge.textContent = s.state;
  badge.className = "badge " + s.state;
  set("crank_hz", fix(s.crank_hz, 3));
  set("speed_ref_hz", s.speed_ref_rad_s === null ? "-" : fix(s.speed_ref_rad_s / (2 * Math.PI), 3));
  set("crank_speed_rad_s", fix(s.crank_speed_rad_s, 2));
  set("crank_q_deg", fix(s.crank_q_rad * 180 / Math.PI, 1));
  set("peak_acc_g", fix(s.peak_acc_g, 3));
  set("acc_g", fix(s.platform.acc_g, 3));
  set("torque_nm", fix(s.torque_nm, 4));
  set("residual_rad_s", fix(s.residual_rad_s, 4));
  set("ticks", String(s.ticks));
  set("overruns", String(s.overruns));
  set("jitter_p50_us", fix(s.jitter.p50_ns / 1000, 1));
  set("jitter_p99_us", fix(s.jitter.p99_ns / 1000, 1));
  set("jitter_p999_us", fix(s.jitter.p999_ns / 1000, 1));
  set("jitter_max_us", fix(s.jitter.max_ns / 1000, 1));
  set("profile_name", s.profile_name || "(none)");
  set("profile_summary", ev.active_profile ? ev.active_profile.summary : "");
  set("fault", faultText(s.fault));
  set("drive_axis_state", s.drive_axis_state === null ? "-" : (AXIS_STATES[s.drive_axis_state] || String(s.drive_axis_state)));
  set("drive_axis_error", s.drive_axis_error ? "0x" + s.drive_axis_error.toString(16) + " " + s.drive_axis_error_names.join(", ") : "none");
  const hist = document.getElementById("fault-history");
  hist.replaceChildren(...s.fault_history.slice().reverse().map(e => {
    const li = document.createElement("li");
    li.textContent = (e.t_ns / 1e9).toFixed(3) + " s: " + faultText(e.fault);
    return li;
  }));
  showJitter(s.jitter);
}

const LE_US = [10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000, 20000, 50000, 100000, Infinity];

function showJitter(j) {
  const box = document.getElementById("jitter");
  const counts = j.le_counts.map((c, i) => c - (i ? j.le_counts[i - 1] : 0));
  const max = Math.max(1, ...counts);
  box.replaceChildren(...counts.map((c, i) => {
    const bar = document.createElement("div");
    bar.className = "bar";
    // log height so one late tick in a million still shows
    bar.style.height = (c ? 4 + 96 * Math.log1p(c) / Math.log1p(max) : 0) + "%";
    const lo = i ? LE_US[i - 1] : 0;
    bar.title = (i ? lo : 0) + "-" + LE_US[i] + " us: " + c;
    const lab = document.createElement("span");
    lab.textContent = LE_US[i] === Infinity ? ">" : (LE_US[i] >= 1000 ? (LE_US[i] / 1000) + "ms" : LE_US[i]);
    bar.appendChild(lab);
    return bar;
  }));
}

function showPlot(h) {
  if (!h || !window.uPlot) { return; }
  const data = [h.t_s, h.z_mm, h.alpha_deg, h.beta_deg];
  if (!plot) {
    const el = document.getElementById("plot");
    plot = new uPlot({
      width: Math.max(320, el.clientWidth - 8), height: 240,
      scales: { x: { time: false } },
      axes: [{ stroke: "#8b98a5", label: "loop time, s" }, { stroke: "#8b98a5", scale: "mm", label: "z, mm" },
             { side: 1, stroke: "#8b98a5", scale: "deg", label: "alpha, beta, deg", grid: { show: false } }],
      series: [{ label: "t, s" }, { label: "z, mm", stroke: "#3b82c4", scale: "mm" },
               { label: "alpha, deg", stroke: "#2e9d5b", scale: "deg" }, { label: "beta, deg", stroke: "#d19a00", scale: "deg" }],
    }, data, el);
    window.addEventListener("resize", () => plot.setSize({ width: Math.max(320, el.clientWidth - 8), height: 240 }));
  } else {
    plot.setData(data);
  }
}

function connect() {
  const es = new EventSource("/events");
  es.addEventListener("status", e => {
    const ev = JSON.parse(e.data);
    showStatus(ev);
    showPlot(ev.history);
  });
  es.onerror = () => {
    const link = document.getElementById("link");
    link.textContent = "no connection to the HMI";
    link.className = "badge down";
  };
}

async function api(path, body) {
  const headers = { "Content-Type": "application/json" };
  if (csrf) { headers["X-CSRF-Token"] = csrf; }
  const r = await fetch(path, { method: "POST", headers, body: JSON.stringify(body || {}), credentials: "same-origin" });
  let j = {};
  try { j = await r.json(); } catch (e) { j = { ok: false, message: "HTTP " + r.status }; }
  return j;
}

function showSession(user) {
  document.getElementById("who").textContent = user ? "operator: " + user : "viewing (log in to operate)";
  document.getElementById("login-form").hidden = !!user;
  document.getElementById("logout").hidden = !user;
}

async function loadSession() {
  const r = await fetch("/api/session", { credentials: "same-origin" });
  const j = await r.json();
  csrf = j.csrf;
  showSession(j.user);
}

async function loadProfiles() {
  const r = await fetch("/api/profiles");
  const j = await r.json();
  const sel = document.getElementById("profile-select");
  sel.replaceChildren(...j.profiles.map(p => {
    const o = document.createElement("option");
    o.value = p.name;
    o.textContent = p.name + (p.ok ? "" : " (refused)");
    o.title = p.ok ? p.summary : p.message;
    return o;
  }));
}

function bind(id, path) {
  document.getElementById(id).addEventListener("click", async () => {
    const j = await api(path);
    message(j.message, j.ok);
  });
}

document.getElementById("login-form").addEventListener("submit", async e => {
  e.preventDefault();
  const j = await api("/api/login", {
    user: document.getElementById("login-user").value,
    password: document.getElementById("login-password").value,
  });
  document.getElementById("login-password").value = "";
  if (j.ok) { csrf = j.csrf; showSession(j.user); message("logged in as " + j.user, true); }
  else { message(j.message, false); }
});
document.getElementById("logout").addEventListener("click", async () => {
  await api("/api/logout");
  csrf = null;
  showSession(null);
  message("logged out", true);
});
bind("start", "/api/command/start");
bind("stop", "/api/command/stop");
bind("fault-reset", "/api/command/fault-reset");
document.getElementById("profile-apply").addEventListener("click", async () => {
  const name = document.getElementById("profile-select").value;
  const j = await api("/api/profile/apply", { name });
  message(j.message + (j.warning ? "\n" + j.warning : ""), j.ok);
});
document.getElementById("profile-upload").addEventListener("change", async e => {
  const f = e.target.files[0];
  if (!f) { return; }
  const text = await f.text();
  const j = await api("/api/profile/apply", { toml: text, file: f.name });
  message(j.message + (j.warning ? "\n" + j.warning : ""), j.ok);
  e.target.value = "";
});

connect();
loadSession();
loadProfiles();
