// The experimenter's view (served at /experimenter, channel /ws/experimenter): the run's
// progress, the nodes' health, strip charts of chosen signals and the session's buttons.
// Server -> page: snapshot (~4 Hz), plot (~20 Hz), ack. Page -> server: command. The state
// is validated by the server's model (nms_nodes.web.experimenter): the page only follows
// its 'buttons'. No network beyond this page's server, no libraries: it works offline.
(function () {
  'use strict';

  const CHANNEL = 'experimenter';
  const REASON = "from the experimenter's view";
  const RECONNECT_MS = 1000;
  const STALE_MS = 2000;          // snapshots come at ~4 Hz: this much silence is a fault
  const CONFIRM_MS = 5000;        // abort's confirmation window
  const DRAW_MS = 50;             // redraw the charts at most at 20 Hz
  const COLORS = ['#1565c0', '#c62828', '#2e7d32', '#6a1b9a', '#ef6c00', '#00838f'];

  // for tests and for a look from the console
  const view = {
    snapshot: null, connected: false, pointsDrawn: 0, pointsReceived: 0, plotMessages: 0,
    acks: [], sent: [], lastMessageAt: null,
  };
  window.nmsExperimenter = view;

  const $ = (id) => document.getElementById(id);
  let ws = null;
  let windowS = 10;

  // ------------------------------------------------------------------ socket
  function connect() {
    const proto = location.protocol === 'https:' ? 'wss:' : 'ws:';
    const sock = new WebSocket(`${proto}//${location.host}/ws/${CHANNEL}`);
    ws = sock;
    sock.onopen = () => {
      view.connected = true;
      view.lastMessageAt = performance.now();
      $('disconnected').hidden = true;
      document.body.classList.remove('offline');
    };
    sock.onmessage = (ev) => {
      let msg;
      try { msg = JSON.parse(ev.data); } catch (e) { return; }
      view.lastMessageAt = performance.now();
      if (msg.type === 'snapshot') onSnapshot(msg);
      else if (msg.type === 'plot') onPlot(msg);
      else if (msg.type === 'ack') onAck(msg);
    };
    sock.onclose = () => {
      if (ws === sock) ws = null;
      view.connected = false;
      $('disconnected').hidden = false;
      document.body.classList.add('offline');
      $('stale').hidden = true;
      setTimeout(connect, RECONNECT_MS);
    };
    sock.onerror = () => sock.close();
  }

  function send(cmd) {
    const msg = {type: 'command', cmd: cmd, reason: REASON};
    if (!ws || ws.readyState !== WebSocket.OPEN) {
      showAck({cmd: cmd, ok: false, message: `${cmd} NOT sent: not connected to the ` +
               'experiment' + (cmd === 'estop' ? ' (use nms estop in a terminal)' : '')});
      return false;
    }
    ws.send(JSON.stringify(msg));
    view.sent.push(cmd);
    return true;
  }

  // the socket may stay open while the server stops sending (a hung process)
  setInterval(() => {
    const banner = $('stale');
    if (!view.connected || view.lastMessageAt === null) { banner.hidden = true; return; }
    const quiet = performance.now() - view.lastMessageAt;
    banner.hidden = quiet < STALE_MS;
    if (!banner.hidden) {
      banner.textContent = `No update from the experiment for ${(quiet / 1000).toFixed(0)} s ` +
        '(what this page shows may be out of date)';
    }
  }, 250);

  // ------------------------------------------------------------------ snapshot
  function onSnapshot(s) {
    view.snapshot = s;
    windowS = s.window_s || windowS;
    $('experiment').textContent = s.experiment;
    $('subject').textContent = s.person ? 'person' : 'model subject';
    const st = $('state');
    st.textContent = s.state;
    st.className = `tag state ${s.state}`;
    $('progress-label').textContent = s.progress.label;
    const bar = $('bar');
    const f = s.progress.fraction;
    bar.classList.toggle('unknown', f === null || f === undefined);
    $('bar-fill').style.width = f === null || f === undefined ? '' :
      `${(100 * Math.min(1, Math.max(0, f))).toFixed(1)}%`;
    $('condition').textContent = s.condition + (s.phase ? ` (${s.phase})` : '');
    $('message').textContent = s.message || '';
    renderNodes(s.nodes);
    renderButtons(s.buttons);
    syncCharts(s.signals);
  }

  function fmtRate(r) {
    if (r === null || r === undefined) return '\u2014';
    return `${r >= 100 ? r.toFixed(0) : r.toFixed(1)} Hz`;
  }

  // one tbody per node (its row and, in an error, the reason under it across the table),
  // kept and updated in place: a text in them stays selectable at 4 Hz
  const rowsByNode = new Map();
  function nodeRows(name) {
    let tb = rowsByNode.get(name);
    if (!tb) {
      tb = document.createElement('tbody');
      tb.dataset.node = name;
      const tr = tb.insertRow();
      tr.className = 'node';
      for (const cls of ['', '', 'state', 'num', 'num', 'num']) {
        const td = tr.insertCell();
        if (cls) td.className = cls;
      }
      const dot = document.createElement('span');
      dot.className = 'dot';
      tr.cells[0].appendChild(dot);
      tr.cells[1].textContent = name;
      const why = tb.insertRow();
      why.className = 'reason';
      why.hidden = true;
      const td = why.insertCell();
      td.colSpan = 6;
      rowsByNode.set(name, tb);
    }
    return tb;
  }

  function renderNodes(nodes) {
    const table = $('nodes');
    const names = new Set(nodes.map((n) => n.name));
    for (const [name, tb] of rowsByNode) {
      if (!names.has(name)) { tb.remove(); rowsByNode.delete(name); }
    }
    nodes.forEach((n, i) => {
      const tb = nodeRows(n.name);
      tb.dataset.state = n.state === null ? '' : n.state;
      tb.dataset.healthy = n.healthy ? '1' : '0';
      const [tr, why] = tb.rows;
      const dot = tr.cells[0].firstChild;
      dot.className = n.healthy ? 'dot healthy' : 'dot';
      dot.title = n.healthy ? 'healthy' : (n.age_s === null ? 'not seen' : 'not healthy');
      const text = [n.state === null ? 'not seen' : n.state, fmtRate(n.rate_hz),
                    n.tick === null ? '\u2014' : String(n.tick),
                    n.age_s === null ? '\u2014' : `${n.age_s.toFixed(1)} s ago`];
      text.forEach((t, k) => {
        const td = tr.cells[k + 2];
        if (td.textContent !== t) td.textContent = t;
      });
      const reason = n.reason || '';
      if (why.cells[0].textContent !== reason) why.cells[0].textContent = reason;
      why.hidden = !reason;
      // the snapshot's order, moving a node only when it is out of place
      if (table.tBodies[i] !== tb) table.insertBefore(tb, table.tBodies[i] || null);
    });
  }

  // ------------------------------------------------------------------ buttons
  let abortTimer = null;
  function renderButtons(buttons) {
    for (const cmd of ['start', 'pause', 'resume', 'abort']) {
      $(`btn-${cmd}`).disabled = !buttons[cmd];
    }
    if (!buttons.abort) cancelConfirm();
    $('btn-estop').disabled = false;  // always
  }

  function cancelConfirm() {
    if (abortTimer !== null) clearTimeout(abortTimer);
    abortTimer = null;
    const b = $('btn-abort');
    b.classList.remove('confirm');
    b.textContent = 'Abort';
  }

  function estop() { send('estop'); }

  for (const cmd of ['start', 'pause', 'resume']) {
    $(`btn-${cmd}`).addEventListener('click', () => send(cmd));
  }
  $('btn-abort').addEventListener('click', () => {
    const b = $('btn-abort');
    if (abortTimer === null) {  // the first click arms it, the second within 5 s sends
      b.classList.add('confirm');
      b.textContent = 'confirm abort';
      abortTimer = setTimeout(cancelConfirm, CONFIRM_MS);
      return;
    }
    cancelConfirm();
    send('abort');
  });
  $('btn-estop').addEventListener('click', estop);
  // Escape, not Space: a space bar is pressed by accident (and scrolls pages)
  document.addEventListener('keydown', (ev) => {
    if (ev.key === 'Escape' && !ev.repeat) {
      ev.preventDefault();
      estop();
    }
  });

  function onAck(a) {
    view.acks.push(a);
    showAck(a);
  }

  function showAck(a) {
    const el = $('ack');
    el.textContent = a.message;
    el.className = a.ok ? 'ack ok' : 'ack refused';
  }

  // ------------------------------------------------------------------ strip charts
  // One canvas per signal: the last window_s of run time, scrolling with the newest point,
  // the y range fitted to the points in view. A point of a value null is a gap; a point
  // earlier than the newest starts a new run (the chart clears).
  class StripChart {
    constructor(name, unit, color) {
      this.name = name;
      this.unit = unit;
      this.color = color;
      this.t = [];
      this.v = [];
      this.undrawn = 0;
      this.dirty = true;
      this.el = document.createElement('div');
      this.el.className = 'chart';
      this.el.dataset.signal = name;
      const legend = document.createElement('div');
      legend.className = 'legend';
      this.label = document.createElement('span');
      this.value = document.createElement('span');
      this.value.className = 'value';
      const sw = document.createElement('span');
      sw.className = 'swatch';
      sw.style.background = color;
      this.label.append(sw, document.createTextNode(''));
      legend.append(this.label, this.value);
      this.canvas = document.createElement('canvas');
      this.el.append(legend, this.canvas);
      this.setUnit(unit);
    }

    setUnit(unit) {
      this.unit = unit;
      this.label.lastChild.textContent = `${this.name} [${unit || '?'}]`;
    }

    add(points) {
      for (const [t, v] of points) {
        if (this.t.length && t < this.t[this.t.length - 1]) {  // a new run
          this.t = [];
          this.v = [];
        }
        this.t.push(t);
        this.v.push(v);
      }
      this.undrawn += points.length;
      // keep one point before the window, so that the line enters from the left edge
      const t0 = this.t[this.t.length - 1] - windowS;
      let drop = 0;
      while (drop + 1 < this.t.length && this.t[drop + 1] < t0) drop++;
      if (drop) {
        this.t.splice(0, drop);
        this.v.splice(0, drop);
      }
      this.dirty = true;
    }

    draw() {
      const c = this.canvas;
      const dpr = window.devicePixelRatio || 1;
      const w = Math.max(1, Math.round(c.clientWidth * dpr));
      const h = Math.max(1, Math.round(c.clientHeight * dpr));
      if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
      const g = c.getContext('2d');
      g.setTransform(dpr, 0, 0, dpr, 0, 0);
      const W = w / dpr, H = h / dpr;
      const left = 58, right = 8, top = 6, bottom = 18;
      g.clearRect(0, 0, W, H);
      g.font = '11px system-ui, sans-serif';
      g.fillStyle = '#666';
      const n = this.t.length;
      // scrolling with the newest point; until the window is full, filling from the left
      let tStart = n ? this.t[n - 1] - windowS : 0;
      if (n && this.t[0] > tStart) tStart = this.t[0];
      const tEnd = tStart + windowS;
      let lo = Infinity, hi = -Infinity;
      for (let i = 0; i < n; i++) {
        const v = this.v[i];
        if (v === null || this.t[i] < tStart) continue;
        if (v < lo) lo = v;
        if (v > hi) hi = v;
      }
      if (!isFinite(lo)) { lo = -1; hi = 1; }
      if (hi - lo < 1e-12) {
        const d = Math.max(Math.abs(hi) * 0.1, 1e-6);
        lo -= d; hi += d;
      }
      const pad = 0.08 * (hi - lo);
      lo -= pad; hi += pad;
      const px = (t) => left + (t - tStart) / windowS * (W - left - right);
      const py = (v) => top + (hi - v) / (hi - lo) * (H - top - bottom);
      // grid and labels: three y lines, a line per second of run time (or fewer)
      g.strokeStyle = '#e6e8ec';
      g.lineWidth = 1;
      g.textAlign = 'right';
      g.textBaseline = 'middle';
      for (const v of [lo + pad, (lo + hi) / 2, hi - pad]) {
        const y = Math.round(py(v)) + 0.5;
        g.beginPath(); g.moveTo(left, y); g.lineTo(W - right, y); g.stroke();
        g.fillText(fmtValue(v, hi - lo), left - 4, y);
      }
      const step = niceStep(windowS / 6);
      g.textAlign = 'center';
      g.textBaseline = 'top';
      for (let t = Math.ceil(tStart / step) * step; t <= tEnd + 1e-9; t += step) {
        const x = Math.round(px(t)) + 0.5;
        g.beginPath(); g.moveTo(x, top); g.lineTo(x, H - bottom); g.stroke();
        g.fillText(`${+t.toFixed(3)} s`, x, H - bottom + 3);
      }
      // the signal
      g.save();
      g.beginPath();
      g.rect(left, top, W - left - right, H - top - bottom);
      g.clip();
      g.strokeStyle = this.color;
      g.lineWidth = 1.5;
      g.beginPath();
      let pen = false;
      for (let i = 0; i < n; i++) {
        const v = this.v[i];
        if (v === null) { pen = false; continue; }
        const x = px(this.t[i]), y = py(v);
        if (pen) g.lineTo(x, y); else g.moveTo(x, y);
        pen = true;
      }
      g.stroke();
      g.restore();
      const last = n ? this.v[n - 1] : null;
      this.value.textContent = last === null ? '\u2014' :
        `${fmtValue(last, hi - lo)} ${this.unit}`;
      view.pointsDrawn += this.undrawn;
      this.undrawn = 0;
      this.dirty = false;
    }
  }

  function niceStep(x) {
    const e = Math.pow(10, Math.floor(Math.log10(x)));
    for (const m of [1, 2, 5, 10]) if (m * e >= x) return m * e;
    return 10 * e;
  }

  function fmtValue(v, span) {
    const digits = Math.max(0, Math.min(6, 2 - Math.floor(Math.log10(span || 1))));
    return Math.abs(v) >= 1e5 || (v !== 0 && Math.abs(v) < 1e-4 && span < 1e-3) ?
      v.toExponential(2) : v.toFixed(digits);
  }

  const charts = new Map();
  function chart(name, unit) {
    let c = charts.get(name);
    if (!c) {
      c = new StripChart(name, unit, COLORS[charts.size % COLORS.length]);
      charts.set(name, c);
      $('charts').appendChild(c.el);
    } else if (unit !== undefined && unit !== c.unit) {
      c.setUnit(unit);
    }
    return c;
  }

  function syncCharts(signals) {
    const names = new Set(signals.map((s) => s.name));
    for (const [name, c] of charts) {
      if (!names.has(name)) { c.el.remove(); charts.delete(name); }
    }
    for (const s of signals) chart(s.name, s.unit);
    // the order of the snapshot's list
    for (const s of signals) $('charts').appendChild(charts.get(s.name).el);
  }

  function onPlot(msg) {
    view.plotMessages += 1;
    for (const [name, points] of Object.entries(msg.series)) {
      chart(name, undefined).add(points);
      view.pointsReceived += points.length;
    }
  }

  setInterval(() => {
    for (const c of charts.values()) if (c.dirty) c.draw();
  }, DRAW_MS);
  window.addEventListener('resize', () => { for (const c of charts.values()) c.dirty = true; });

  connect();
})();
