// Shield thrust HMI: live values from /api/stream (SSE, ~20 Hz), history from
// /api/history, the alarm and event list from /api/events (fetched when the stream's
// events_rev moves), plots drawn on <canvas> with the safe-state periods shaded, login to
// /api/login (session cookie), operator commands to /api/command.
// Every time shown is the machine's (hmi-bridge's clock and time zone), never this
// computer's. No external libraries; everything is served by hmi-bridge.
'use strict';

const KEEP_S = 600;            // longest plot window [s]
const $ = (id) => document.getElementById(id);

let windowS = 60;
let vmaxMps = null;
let lastSamples = -1;
let lastEventAt = 0;           // performance.now() of the last SSE event [ms]
let lastStatus = null;
let dirty = true;
let startedAt = 0;             // performance.now() when the page started [ms]
// The product's clock: the bridge's wall clock of the newest status and when it arrived.
let clockMs = null;            // t_unix_ms of the newest status
let clockAt = 0;               // performance.now() when it arrived [ms]
let utcOffsetS = 0;            // the machine's offset from UTC [s]
let faultAction = null;
// The alarm and event list.
const EVENTS_SHOWN = 200;
let eventsRev = null;          // rev of the list shown
let wantRev = null;            // rev the stream reports
let eventsBusy = false;
let safePeriods = [];          // [{from_t_hmi_s, to_t_hmi_s|null, reason}] on the plots' axis

// Plot buffers (SI units, bridge time axis t_hmi_s).
const buf = { t: [], x1: [], x1d: [], x2: [], x2d: [], fu: [], pmax: [], br: [], lat: [] };

function pushPoint(t, x1, x1d, x2, x2d, fu, pmax, br, latNs) {
  const n = buf.t.length;
  t = num(t);
  if (!isFinite(t) || (n > 0 && t <= buf.t[n - 1])) return;
  // JSON null (a non-finite value on the bridge) must be a gap in the plot, never a 0.
  x1 = num(x1); x1d = num(x1d); x2 = num(x2); x2d = num(x2d);
  fu = num(fu); pmax = num(pmax); br = num(br); latNs = num(latNs);
  buf.t.push(t); buf.x1.push(x1); buf.x1d.push(x1d); buf.x2.push(x2); buf.x2d.push(x2d);
  buf.fu.push(fu); buf.pmax.push(pmax); buf.br.push(br); buf.lat.push(latNs);
  // Trim in batches: cheap amortised, keeps a little more than the longest window.
  if (buf.t.length > 64 && buf.t[63] < t - KEEP_S - 5) {
    let k = 0;
    while (k < buf.t.length && buf.t[k] < t - KEEP_S) k++;
    for (const key of Object.keys(buf)) buf[key].splice(0, k);
  }
  dirty = true;
}

function num(v) { return (typeof v === 'number' && isFinite(v)) ? v : NaN; }
// A value in display units: `scale` converts from SI (a null or non-finite value shows '–',
// never 0), and a value that rounds to zero is shown without a minus sign.
function fmt(v, digits, scale) {
  v = num(v) * (scale === undefined ? 1 : scale);
  if (!isFinite(v)) return '–';
  const s = v.toFixed(digits);
  return /^-0(\.0*)?$/.test(s) ? s.slice(1) : s;
}
function fmtInt(v) {
  return (typeof v === 'number' && isFinite(v)) ? v.toLocaleString('en-US') : '–';
}
// True when the text changed.
function setText(id, text) {
  const el = $(id);
  if (el && el.textContent !== text) { el.textContent = text; return true; }
  return false;
}
function setFlag(id, on) {
  const el = $(id);
  el.classList.toggle('yes', on === true);
  el.classList.toggle('no', on === false);
  el.title = on === true ? 'obtained' : on === false ? 'not obtained' : 'unknown';
}

// The product's time now [ms since the Unix epoch]: the bridge's stamp plus what elapsed
// since it arrived (null before the first status).
function productNowMs() {
  return clockMs == null ? null : clockMs + (performance.now() - clockAt);
}
// HH:MM:SS of a product time in the machine's time zone.
function machineTime(ms) {
  if (ms == null || !isFinite(ms)) return '--:--:--';
  return new Date(ms + utcOffsetS * 1000).toISOString().slice(11, 19);
}

// Scale an element's font down (from maxPx to minPx) until its text fits its fixed box:
// a long text is never cut off and never moves anything else.
function fitText(el, maxPx, minPx) {
  let px = maxPx;
  el.style.fontSize = px + 'px';
  const over = () => el.scrollHeight > el.clientHeight + 1 || el.scrollWidth > el.clientWidth + 1;
  while (px > minPx && over()) { px -= 1; el.style.fontSize = px + 'px'; }
  el.dataset.fits = over() ? 'no' : 'yes';
}
const FITS = [['safe-reason', 23, 11], ['limited-reason', 23, 11], ['cmd-result', 16, 10], ['whoami', 15, 10]];
function refit(id) {
  for (const [fid, maxPx, minPx] of FITS) if (fid === id) fitText($(id), maxPx, minPx);
}
function refitAll() { for (const [id] of FITS) refit(id); }
// Shows exactly one of the alarm line's three elements (a hidden text measures nothing:
// the one that appears is fitted again).
let alarmShown = null;
function alarmLine(which) {
  $('safe-banner').classList.toggle('hidden', which !== 'safe');
  $('limited-banner').classList.toggle('hidden', which !== 'limited');
  $('alarm-ok').classList.toggle('hidden', which !== 'ok');
  if (which !== alarmShown) {
    alarmShown = which;
    if (which === 'safe') refit('safe-reason');
    if (which === 'limited') refit('limited-reason');
  }
}
function setSafeBanner(cls, title, reason) {
  $('safe-banner').className = 'banner ' + cls;
  setText('banner-title', title);
  if (setText('safe-reason', reason)) refit('safe-reason');
}

// ---------- live status ----------

function applyStatus(s) {
  lastStatus = s;
  vmaxMps = s.velocity_max_mps;
  if (typeof s.t_unix_ms === 'number') { clockMs = s.t_unix_ms; clockAt = performance.now(); }
  if (typeof s.utc_offset_s === 'number') utcOffsetS = s.utc_offset_s;
  setText('clock', machineTime(productNowMs()));
  if (s.fault_action !== faultAction) {
    faultAction = s.fault_action;
    setText('fault-action', faultAction === 'hold' ? 'holds the thrust of the last second'
      : faultAction === 'ramp' ? 'ramps the thrust to safety.ramp_target_n'
      : 'holds or ramps the thrust');
  }
  setText('stop-rate', fmt(s.stop_rate_n_per_s, 1, 1e-6));
  setText('vmax', fmt(vmaxMps, 3, 1000));
  setText('vmax2', fmt(vmaxMps, 3, 1000));
  setText('writes', s.writes_enabled ? '' : (s.writes_note || 'Operator commands are disabled on this bridge.'));
  if (typeof s.events_rev === 'number' && s.events_rev !== wantRev) { wantRev = s.events_rev; pumpEvents(); }

  const conn = $('connection');
  conn.textContent = s.connected ? 'CONTROLLER CONNECTED' : 'NO DATA';
  conn.className = 'badge ' + (s.connected ? 'on' : 'off');
  setText('data-age', s.data_age_s == null ? 'never' : fmtAge(s.data_age_s));

  const t = s.telemetry;
  // Values that are no longer live are greyed out, so nobody reads them as current.
  document.body.classList.toggle('stale', !s.connected);
  if (!s.connected) {
    setSafeBanner('nodata', 'NO DATA', s.data_age_s == null
      ? 'no telemetry received from the controller yet'
      : 'last telemetry ' + fmtAge(s.data_age_s) + ' ago');
    alarmLine('safe');
  } else if (t && t.safe) {
    // Every active fault, the primary reason first (a PLC's alarm list).
    const faults = t.active_faults && t.active_faults.length ? t.active_faults : [t.safe_reason_name];
    setSafeBanner('', 'SAFE STATE', faults.join(' + ') + ' (mode: ' + t.mode_name + ')');
    alarmLine('safe');
  } else if (t && t.thrust_limited) {
    // Advancing at the limit the ground allows: reported, not a fault.
    let changed = setText('v_limit', fmt(t.v_limit_mps, 3, 1000));
    changed = setText('v_set_limited', fmt(t.v_set_mps, 3, 1000)) || changed;
    changed = setText('p_max_limited', fmt(t.p_max_n, 3, 1e-6)) || changed;
    alarmLine('limited');
    if (changed) refit('limited-reason');
  } else {
    alarmLine('ok');
  }
  if (!t) return;

  setText('x1', fmt(t.x1_m, 4));
  setText('x1d', fmt(t.x1d_m, 4));
  setText('e1', fmt(t.tracking_error_m, 3, 1000));
  setText('x2', fmt(t.x2_mps, 3, 1000));
  setText('x2d', fmt(t.x2d_mps, 3, 1000));
  setText('f_u', fmt(t.f_u_n, 3, 1e-6));
  setText('f_u_law', fmt(t.f_u_law_n, 3, 1e-6));
  setText('p_max', fmt(t.p_max_n, 3, 1e-6));
  // The earth-pressure estimate and what the ground allows (not a fault).
  setText('f_hat', fmt(t.f_hat_n, 3, 1e-6));
  // Only what the controller reports: thrust-limited or not (what the ground allows is
  // in the banner while it is).
  setText('limited', t.thrust_limited ? 'THRUST-LIMITED' : 'not thrust-limited');
  $('limited').classList.toggle('on', !!t.thrust_limited);
  // Far outside the barrier (a latched escape) the ratio grows large: fewer decimals.
  const br = Math.abs(num(t.barrier_ratio));
  setText('barrier', fmt(t.barrier_ratio, br >= 1000 ? 0 : br >= 100 ? 1 : br >= 10 ? 2 : 3));
  $('barrier').style.color = num(t.barrier_ratio) >= 0.8 ? 'var(--bad)' : '';
  setText('setpoint', fmt(t.v_set_mps, 3, 1000));
  setText('mode', t.mode_name);
  setText('mode-big', t.mode_name);
  setText('law', t.law_name);
  setText('safe', t.safe ? 'YES' : 'no');
  $('safe').style.color = t.safe ? 'var(--bad)' : 'var(--ok)';
  setText('reason', t.safe_reason_name);
  // Out of the safe state the controller still reports the reason of the last one.
  setText('reason-sep', !t.safe && t.safe_reason !== 0 ? ' · last: ' : ' · ');
  $('reason').classList.toggle('dim', !t.safe);
  setFlag('rt-fifo', t.rt.fifo);
  setFlag('rt-mlock', t.rt.mlock);
  setFlag('rt-affinity', t.rt.affinity);
  setFlag('rt-dma', t.rt.dma_latency);
  setFlag('rt-slack', t.rt.timerslack);
  setText('cycles', fmtInt(t.cycles));
  setText('overruns', fmtInt(t.overruns));
  setText('skipped', fmtInt(t.skipped_cycles));
  setText('rejected', fmtInt(t.rejected_measurements));
  setText('entries', fmtInt(t.safe_state_entries));
  setText('lat-p99', fmt(t.wake_latency_p99_ns, 1, 1e-3));
  setText('lat-max', fmt(t.wake_latency_max_ns, 1, 1e-3));
  setText('meas-age', fmt(t.measurement_age_ns, 3, 1e-6));
  setText('t-s', fmt(t.t_s, 3));
  setText('seq', fmtInt(t.seq));

  if (s.samples_received !== lastSamples) {
    lastSamples = s.samples_received;
    pushPoint(t.rx_t_hmi_s, t.x1_m, t.x1d_m, t.x2_mps, t.x2d_mps, t.f_u_n, t.p_max_n,
      t.barrier_ratio, t.wake_latency_ns);
  }
}

function fmtAge(s) {
  if (s < 10) return s.toFixed(2) + ' s';
  if (s < 120) return s.toFixed(0) + ' s';
  return (s / 60).toFixed(1) + ' min';
}

function connectStream() {
  const es = new EventSource('/api/stream');
  es.onmessage = (ev) => {
    lastEventAt = performance.now();
    try { applyStatus(JSON.parse(ev.data)); } catch (e) { console.error(e); }
  };
  // EventSource reconnects by itself; the watchdog below shows the outage.
}

function watchdog() {
  const now = performance.now();
  // Before the first event the page says "connecting"; only then does silence count.
  const quiet = lastEventAt === 0 ? now - startedAt > 3000 : now - lastEventAt > 1500;
  if (quiet) {
    document.body.classList.add('stale');
    const conn = $('connection');
    conn.textContent = 'HMI LINK LOST';
    conn.className = 'badge off';
    setSafeBanner('nodata', 'NO DATA', 'no connection to hmi-bridge');
    alarmLine('safe');
  }
  setText('clock', machineTime(productNowMs()));
  dirty = true; // keep the time axis moving
}

async function loadHistory() {
  try {
    const r = await fetch('/api/history?seconds=' + KEEP_S, { cache: 'no-store' });
    if (!r.ok) return;
    const h = await r.json();
    for (let i = 0; i < h.count; i++) {
      pushPoint(h.t_hmi_s[i], h.x1_m[i], h.x1d_m[i], h.x2_mps[i], h.x2d_mps[i], h.f_u_n[i],
        h.p_max_n[i], h.barrier_ratio[i], h.wake_latency_ns[i]);
    }
  } catch (e) { console.error('history', e); }
}

// ---------- plots ----------

function nowT() {
  // Bridge time of "now": the last status time plus what elapsed since it arrived.
  if (!lastStatus) return 0;
  return lastStatus.hmi_time_s + (performance.now() - lastEventAt) / 1000;
}

function lowerBound(a, x) {
  let lo = 0, hi = a.length;
  while (lo < hi) { const m = (lo + hi) >> 1; if (a[m] < x) lo = m + 1; else hi = m; }
  return lo;
}

function niceStep(range, n) {
  const raw = range / n;
  const p = Math.pow(10, Math.floor(Math.log10(raw)));
  const f = raw / p;
  return (f < 1.5 ? 1 : f < 3 ? 2 : f < 7 ? 5 : 10) * p;
}

// Time-axis steps an operator reads at a glance: seconds, then whole minutes.
const TIME_STEPS_S = [1, 2, 5, 10, 15, 30, 60, 120, 300, 600];
function niceTimeStep(range, n) {
  const raw = range / n;
  for (const s of TIME_STEPS_S) if (s >= raw) return s;
  return TIME_STEPS_S[TIME_STEPS_S.length - 1];
}
function timeLabel(ago, step) {
  if (ago === 0) return 'now';
  return step >= 60 ? '−' + (ago / 60) + ' min' : '−' + ago + ' s';
}

function tickLabel(v, step) {
  const d = Math.max(0, -Math.floor(Math.log10(step) + 1e-9));
  return fmt(v, Math.min(d, 6));
}

const PLOT_FONT_PX = 14;
// Samples further apart than this [s] are a gap in the data (the bridge reports "no data"
// after 0.5 s without telemetry): the plots leave it open instead of bridging it.
const GAP_S = 0.5;

// First pass: y range, ticks and the labels of one plot (so all plots can share the width
// of the widest label and their time axes line up).
// opts: { lines: [{ys, scale, color, dash, width}], band: {ys, scale} | null,
//         hline: value | null, ymin0: bool, yminSpan: number }
function layoutPlot(g, opts, t0) {
  const i0 = Math.max(0, lowerBound(buf.t, t0) - 1);
  const i1 = buf.t.length;
  let lo = Infinity, hi = -Infinity;
  const consider = (v) => { if (isFinite(v)) { if (v < lo) lo = v; if (v > hi) hi = v; } };
  for (const L of opts.lines) for (let i = i0; i < i1; i++) consider(L.ys[i] * L.scale);
  if (opts.band) { consider(0); for (let i = i0; i < i1; i++) consider(opts.band.ys[i] * opts.band.scale); }
  if (opts.hline != null) consider(opts.hline);
  if (opts.ymin0) consider(0);
  const empty = !isFinite(lo);
  if (empty) { lo = 0; hi = opts.hline != null ? opts.hline : 1; }
  const span = Math.max(hi - lo, opts.yminSpan || Math.abs(hi) * 1e-3 || 1e-9);
  const mid = (hi + lo) / 2;
  lo = mid - span * 0.55; hi = mid + span * 0.55;
  // Non-negative data start at 0, with a little room below so that a trace at 0 (a
  // barrier ratio of 0, no latency) is drawn above the frame, not under it.
  if (opts.ymin0 && lo < 0 && (mid - span / 2) >= 0) lo = -0.03 * hi;
  const step = niceStep(hi - lo, 4);
  const ticks = [];
  for (let k = Math.ceil(lo / step - 1e-9); k * step <= hi + step * 1e-9; k++) {
    const v = Math.abs(k * step) < step * 1e-6 ? 0 : k * step;
    ticks.push({ v, label: tickLabel(v, step) });
  }
  let labelW = 0;
  for (const t of ticks) labelW = Math.max(labelW, g.measureText(t.label).width);
  return { i0, i1, lo, hi, ticks, labelW, empty };
}

function drawPlot(canvas, g, opts, L, t0, t1, padL) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.width, h = canvas.height;
  const font = PLOT_FONT_PX * dpr;
  const padR = 8 * dpr, padT = 8 * dpr, padB = font * 1.6;
  const pw = w - padL - padR, ph = h - padT - padB;
  const { i0, i1, lo, hi } = L;
  const X = (t) => padL + (t - t0) / (t1 - t0) * pw;
  const Y = (v) => padT + (hi - v) / (hi - lo) * ph;

  // grid + labels
  g.strokeStyle = '#30363d'; g.fillStyle = '#9da7b3'; g.lineWidth = dpr;
  g.textAlign = 'right'; g.textBaseline = 'middle';
  for (const tk of L.ticks) {
    const y = Math.round(Y(tk.v)) + 0.5;
    g.beginPath(); g.moveTo(padL, y); g.lineTo(padL + pw, y); g.stroke();
    g.fillText(tk.label, padL - 6 * dpr, y);
  }
  const xs = niceTimeStep(t1 - t0, 6);
  g.textAlign = 'center'; g.textBaseline = 'top';
  let freeRight = Infinity; // labels are placed from "now" leftwards; none may overlap
  for (let k = 0; k * xs <= (t1 - t0) + 1e-9; k++) {
    const x = Math.round(X(t1 - k * xs)) + 0.5;
    g.beginPath(); g.moveTo(x, padT); g.lineTo(x, padT + ph); g.stroke();
    const label = timeLabel(k * xs, xs);
    // Labels at the ends stay inside the plot instead of being cut off.
    const half = g.measureText(label).width / 2;
    const lx = Math.min(Math.max(x, padL + half), padL + pw - half);
    if (lx + half > freeRight - 8 * dpr) continue;
    g.fillText(label, lx, padT + ph + 3 * dpr);
    freeRight = lx - half;
  }
  g.strokeStyle = '#484f58';
  g.strokeRect(padL + 0.5, padT + 0.5, pw - 1, ph - 1);

  g.save();
  g.beginPath(); g.rect(padL, padT, pw, ph); g.clip();
  // Safe-state periods (from /api/events, on the same bridge time axis), under the data.
  g.fillStyle = SAFE_FILL;
  for (const p of safePeriods) {
    const a = num(p.from_t_hmi_s), b = p.to_t_hmi_s == null ? t1 : num(p.to_t_hmi_s);
    if (!isFinite(a) || !isFinite(b) || b < t0 || a > t1) continue;
    const xa = Math.max(padL, X(a)), xb = Math.min(padL + pw, X(b));
    g.fillRect(xa, padT, Math.max(xb - xa, 2 * dpr), ph);
  }
  if (opts.band) {
    // Admissible thrust band (0, P_max] as a shaded area following P_max.
    g.fillStyle = 'rgba(63,185,80,0.15)';
    g.beginPath();
    let started = false, lastX = 0;
    const close = () => { if (started) { g.lineTo(lastX, Y(0)); g.closePath(); started = false; } };
    for (let i = i0; i < i1; i++) {
      const v = opts.band.ys[i] * opts.band.scale;
      if (!isFinite(v) || (i > i0 && buf.t[i] - buf.t[i - 1] > GAP_S)) close();
      if (!isFinite(v)) continue;
      const x = X(buf.t[i]);
      if (!started) { g.moveTo(x, Y(0)); started = true; }
      g.lineTo(x, Y(v));
      lastX = x;
    }
    close();
    g.fill();
  }
  if (opts.hline != null) {
    g.strokeStyle = '#f85149'; g.lineWidth = 2 * dpr; g.setLineDash([8 * dpr, 6 * dpr]);
    g.beginPath(); g.moveTo(padL, Y(opts.hline)); g.lineTo(padL + pw, Y(opts.hline)); g.stroke();
    g.setLineDash([]);
  }
  for (const line of opts.lines) drawLine(g, line, i0, i1, X, Y, dpr);
  g.restore();
  if (L.empty) {
    g.fillStyle = '#9da7b3'; g.textAlign = 'center'; g.textBaseline = 'middle';
    g.fillText('no data in this window', padL + pw / 2, padT + ph / 2);
  }
}

// One polyline, reduced to min/max per pixel column so 10 min of data stays cheap and
// spikes stay visible.
function drawLine(g, L, i0, i1, X, Y, dpr) {
  g.strokeStyle = L.color; g.lineWidth = (L.width || 2) * dpr;
  g.setLineDash(L.dash ? L.dash.map((d) => d * dpr) : []);
  g.beginPath();
  let col = NaN, mn = 0, mx = 0, first = true, pen = false;
  const flush = () => {
    if (isNaN(col)) return;
    if (!pen) { g.moveTo(col, Y(mn)); pen = true; } else g.lineTo(col, Y(mn));
    if (mx !== mn) g.lineTo(col, Y(mx));
  };
  for (let i = i0; i < i1; i++) {
    const v = L.ys[i] * L.scale;
    // No line across a gap in the data (no telemetry) or a missing value.
    const gap = i > i0 && buf.t[i] - buf.t[i - 1] > GAP_S;
    if (gap) { flush(); col = NaN; pen = false; }
    if (!isFinite(v)) { flush(); col = NaN; pen = false; continue; }
    const c = Math.round(X(buf.t[i]));
    if (c !== col) { flush(); col = c; mn = v; mx = v; first = false; }
    else { if (v < mn) mn = v; if (v > mx) mx = v; }
  }
  if (!first) flush();
  g.stroke();
  g.setLineDash([]);
}

const C1 = '#4fc3f7', C2 = '#ffb74d', CB = 'rgba(63,185,80,0.9)';
const SAFE_FILL = 'rgba(248,81,73,0.22)';
const plots = [
  // The measurement first, its reference dashed on top: both stay visible when they agree.
  ['plot-x1', { lines: [{ ys: buf.x1, scale: 1, color: C1, width: 2.5 }, { ys: buf.x1d, scale: 1, color: C2, dash: [6, 6], width: 1.5 }], yminSpan: 1e-4 }],
  ['plot-x2', { lines: [{ ys: buf.x2, scale: 1000, color: C1, width: 2.5 }, { ys: buf.x2d, scale: 1000, color: C2, dash: [6, 6], width: 1.5 }], yminSpan: 0.01 }],
  ['plot-fu', { lines: [{ ys: buf.pmax, scale: 1e-6, color: CB, width: 1, dash: [4, 4] }, { ys: buf.fu, scale: 1e-6, color: C1 }], band: { ys: buf.pmax, scale: 1e-6 }, ymin0: true, yminSpan: 0.1 }],
  ['plot-barrier', { lines: [{ ys: buf.br, scale: 1, color: C1 }], hline: 1.0, ymin0: true, yminSpan: 0.2 }],
  ['plot-latency', { lines: [{ ys: buf.lat, scale: 1e-3, color: C1 }], ymin0: true, yminSpan: 10 }],
];

function frame() {
  if (dirty) {
    dirty = false;
    const t1 = nowT();
    const t0 = t1 - windowS;
    const dpr = window.devicePixelRatio || 1;
    const work = [];
    let padL = 0;
    for (const [id, opts] of plots) {
      const canvas = $(id);
      const w = Math.max(50, Math.round(canvas.clientWidth * dpr));
      const h = Math.max(50, Math.round(canvas.clientHeight * dpr));
      if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
      const g = canvas.getContext('2d');
      g.clearRect(0, 0, w, h);
      g.font = Math.round(PLOT_FONT_PX * dpr) + 'px ui-monospace, "DejaVu Sans Mono", monospace';
      const L = layoutPlot(g, opts, t0);
      padL = Math.max(padL, L.labelW);
      work.push([canvas, g, opts, L]);
    }
    // One left margin for all plots (at least 5 digits wide) so their time axes line up.
    padL = Math.ceil(Math.max(padL, 5 * 8.5 * dpr) + 10 * dpr);
    for (const [canvas, g, opts, L] of work) drawPlot(canvas, g, opts, L, t0, t1, padL);
  }
  requestAnimationFrame(frame);
}

// ---------- operator commands ----------

// The result of the last command, stamped with the machine's time: the bridge's `time`
// of the answer, else (no answer) the product clock.
function showResult(cls, text, status, time) {
  const el = $('cmd-result');
  el.className = 'result ' + cls;
  const stamp = time || machineTime(productNowMs());
  el.textContent = status === 'sending' ? text : text + ' · ' + stamp;
  el.title = el.textContent;
  el.dataset.status = String(status === 'sending' ? 0 : status);
  refit('cmd-result');
}

// ---------- alarms and events ----------

// Fetches /api/events while the list shown is older than the stream says (one request at a
// time, at most four a second).
async function pumpEvents(force) {
  if (eventsBusy || (!force && wantRev === eventsRev)) return;
  eventsBusy = true;
  try {
    const r = await fetch('/api/events?limit=' + EVENTS_SHOWN, { cache: 'no-store' });
    if (r.ok) {
      const j = await r.json();
      eventsRev = j.rev;
      renderEvents(j);
    }
  } catch (e) { /* the stream's watchdog shows the outage */ }
  await new Promise((res) => setTimeout(res, 250));
  eventsBusy = false;
  if (wantRev != null && wantRev !== eventsRev) pumpEvents();
}

function el(tag, cls, text) {
  const e = document.createElement(tag);
  if (cls) e.className = cls;
  if (text != null) e.textContent = text;
  return e;
}

function renderEvents(j) {
  safePeriods = Array.isArray(j.safe_periods) ? j.safe_periods : [];
  dirty = true;
  const af = $('active-faults');
  const items = [];
  for (const f of j.active_faults || []) {
    const li = el('li', 'fault');
    li.dataset.code = String(f.code);
    li.appendChild(el('span', 'fault-name' + (f.clears === 'resume' ? ' resume' : ''), (f.primary ? '▶ ' : '') + f.name));
    const meta = el('span', 'meta');
    meta.append(' · since ', el('b', null, f.since.time));
    if (f.acknowledged) meta.append(' · acknowledged ', el('b', null, f.acknowledged.time), ', clears after good samples');
    else meta.append(' · ' + ({ acknowledge: 'waits for acknowledge', resume: 'waits for resume',
      by_itself: 'clears with good data', stop: 'until restart' }[f.clears] || f.clears));
    li.appendChild(meta);
    li.title = f.name + ' active since ' + f.since.date_time + ' (controller time ' + fmt(f.since_t_s, 3) + ' s)';
    items.push(li);
  }
  if (!items.length) items.push(el('li', 'none', 'no active fault'));
  af.replaceChildren(...items);
  const list = $('event-list');
  const rows = [];
  for (const e of j.events || []) {
    const li = el('li', e.kind + (e.result && e.result !== 'accepted' ? ' refused' : ''));
    li.dataset.kind = e.kind;
    li.dataset.testid = 'event';
    li.appendChild(el('time', 'num', e.at.time));
    const body = el('span');
    if (e.user) body.append(el('span', 'who', e.user), ' ');
    body.appendChild(el('span', 'what', e.text));
    li.appendChild(body);
    li.title = e.at.date_time + (e.t_s != null ? ' · controller time ' + fmt(e.t_s, 3) + ' s' : '')
      + (e.response && e.response !== '-' ? ' · ' + e.response : '') + (e.role ? ' · role ' + e.role : '');
    rows.push(li);
  }
  if (!rows.length) rows.push(el('li', 'empty', 'no events since hmi-bridge started'));
  list.replaceChildren(...rows);
  setText('events-note', j.recorded > (j.events || []).length
    ? '(newest ' + (j.events || []).length + ' of ' + j.recorded + ')' : '');
}

// ---------- login (the session is an HttpOnly cookie: this script never sees it) ----------

let me = null; // {user, role, may_command} while logged in

function showSession() {
  $('login-form').hidden = me != null;
  $('session').hidden = me == null;
  setText('whoami', me ? 'Logged in as ' + me.user + ' (' + me.role + ')' : '–');
  if (me) refit('whoami');
}

async function loadSession() {
  try {
    const r = await fetch('/api/session', { credentials: 'same-origin' });
    const j = await r.json();
    me = j.logged_in ? j : null;
  } catch (e) { me = null; }
  showSession();
}

async function login(e) {
  e.preventDefault();
  const username = $('username').value.trim();
  const password = $('password').value;
  $('password').value = '';
  if (!username || !password) {
    showResult('bad', '✘ log in: enter user name and password', 0);
    return;
  }
  try {
    const r = await fetch('/api/login', {
      method: 'POST',
      credentials: 'same-origin',
      headers: { 'Content-Type': 'application/json' },
      body: JSON.stringify({ username, password }),
    });
    let j = {};
    try { j = await r.json(); } catch (err) { /* non-JSON error body */ }
    if (r.status === 200) {
      me = { user: j.user, role: j.role, may_command: j.may_command };
      showResult('ok', '✔ logged in as ' + j.user + ' (' + j.role + ')', r.status, j.time);
    } else {
      me = null;
      showResult('bad', '✘ log in failed (HTTP ' + r.status + '): ' + (j.error || r.statusText), r.status, j.time);
    }
  } catch (err) {
    showResult('bad', '✘ log in: no connection to hmi-bridge', -1);
  }
  showSession();
}

async function logout() {
  let j = {};
  try {
    const r = await fetch('/api/logout', { method: 'POST', credentials: 'same-origin' });
    j = await r.json();
  } catch (e) { /* gone anyway */ }
  me = null;
  showSession();
  showResult('', 'logged out', 0, j.time);
}

async function sendCommand(body, button) {
  const label = body.action.replace('_', ' ');
  if (!me) {
    showResult('bad', '✘ ' + label + ': log in first', 0);
    $('username').focus();
    return;
  }
  showResult('', label + ': sending…', 'sending');
  button.disabled = true;
  try {
    const r = await fetch('/api/command', {
      method: 'POST',
      credentials: 'same-origin',
      headers: { 'Content-Type': 'application/json' },
      body: JSON.stringify(body),
    });
    let j = {};
    try { j = await r.json(); } catch (e) { /* non-JSON error body */ }
    if (r.status === 200 && j.accepted) {
      let text = '✔ ' + label + ' accepted (' + j.code_name + ')';
      if (body.action === 'set_velocity') text += ', applied ' + fmt(j.applied_value_mps, 3, 1000) + ' mm/s';
      showResult('ok', text, r.status, j.time);
    } else if (r.status === 409) {
      showResult('bad', '✘ ' + label + ' refused by the controller: ' + j.code_name, r.status, j.time);
    } else {
      if (r.status === 401) { me = null; showSession(); }
      showResult('bad', '✘ ' + label + ' failed (HTTP ' + r.status + '): ' + (j.error || r.statusText), r.status, j.time);
    }
  } catch (e) {
    showResult('bad', '✘ ' + label + ': no connection to hmi-bridge', -1);
  } finally {
    button.disabled = false;
  }
}

function setup() {
  startedAt = performance.now();
  // The fields sit in a form (password managers expect that); it is never submitted.
  $('operator-form').addEventListener('submit', (e) => e.preventDefault());
  $('login-form').addEventListener('submit', login);
  $('btn-logout').addEventListener('click', logout);
  loadSession();
  $('btn-hold').addEventListener('click', (e) => sendCommand({ action: 'hold' }, e.currentTarget));
  $('btn-resume').addEventListener('click', (e) => sendCommand({ action: 'resume' }, e.currentTarget));
  $('btn-ack').addEventListener('click', (e) => sendCommand({ action: 'acknowledge' }, e.currentTarget));
  const apply = (e) => {
    const mmps = parseFloat($('velocity').value);
    if (!isFinite(mmps)) { showResult('bad', '✘ set velocity: enter a velocity in mm/s', 0); return; }
    if (vmaxMps != null && (mmps < 0 || mmps > vmaxMps * 1000 + 1e-9)) {
      showResult('bad', '✘ set velocity: must be within 0 … ' + fmt(vmaxMps, 3, 1000) + ' mm/s', 0);
      return;
    }
    sendCommand({ action: 'set_velocity', value_mps: mmps / 1000 }, $('btn-apply'));
  };
  $('btn-apply').addEventListener('click', apply);
  $('velocity').addEventListener('keydown', (e) => { if (e.key === 'Enter') apply(e); });
  // The plot-window buttons are the ones that carry a window (data-win), nothing else.
  const wins = document.querySelectorAll('button[data-win]');
  for (const b of wins) {
    b.addEventListener('click', () => {
      const w = Number(b.dataset.win);
      if (!(w > 0)) return;
      windowS = w;
      for (const o of wins) o.classList.toggle('active', o === b);
      dirty = true;
    });
  }
  window.addEventListener('resize', () => { dirty = true; refitAll(); });
  pumpEvents(true);
  setInterval(watchdog, 250);
  loadHistory().finally(connectStream);
  requestAnimationFrame(frame);
}

setup();
