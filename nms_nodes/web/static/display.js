// The subject's display: one full-window canvas redrawn in a requestAnimationFrame loop at
// the display's refresh rate, fed by the display node over the 'display' channel.
//
// Views (chosen by the server's hello): pilot (artificial horizon, SPEC A4), error_bar (SRE
// error bar and force gauge, SPEC A5), limb (virtual limb task, SPEC B4), blank (waiting).
// Each frame draws the newest sample received; between samples it repeats.
//
// Frame timing, as PsychoPy does: while a run is running every frame is recorded (see
// docs/displays.md and nms_nodes/web/frames.py for the fields) and sent in batches every
// 250 ms. The frame period T that latency and dropped frames are counted in is fixed for
// the run when it starts: the configured refresh (hello's refresh_hz), else the median of
// the last MEASURE_FRAMES intervals the page drew before the run (PsychoPy's
// getActualFrameRate: once, over many frames, not while the run loads the machine). The presentation time of a frame is estimated as the next vsync after its rAF
// callback, ts + T: what the callback draws is composited and scanned out at that vsync at
// the earliest (if the callback itself ends after it, the first vsync after its end).
'use strict';

(function () {
  const params = new URLSearchParams(location.search);
  const DEBUG = params.get('debug') === '1';
  const CHANNEL = params.get('channel') || 'display';

  const SKY = '#3a8fd9';
  const GROUND = '#8b5a2b';
  const MAGENTA = '#ff00ff';
  const YELLOW = '#ffdd00';
  const GREEN = '#22dd22';
  const RED = '#e0312f';
  const BAR_GREEN = '#2ecc40';
  const GREY = '#808080';
  const DARK = '#202020';
  const DEG = Math.PI / 180;
  const ROLL_TICKS = [0, 10, -10, 20, -20, 30, -30, 45, -45, 60, -60];
  const PHASES = {
    run_in: 'Run-in: push to the marker, keep the bar still',
    test: 'Hold the force on the marker, keep the bar still',
    run_out: 'Run-out: hold the force on the marker',
    calibration: 'Calibration',
  };

  const canvas = document.getElementById('screen');
  const ctx = canvas.getContext('2d', {alpha: false});
  const hint = document.getElementById('sound-hint');
  let W = 0;
  let H = 0;
  let dpr = 1;

  // what the tests (and ?debug=1) can see
  const elements = [];
  const nms = {
    view: 'blank', config: {}, refreshHz: null, connected: false, frames: 0,
    lastTick: -1, drawn: {}, elements: elements, running: false, run: null, runFrames: 0,
    sent: 0, sounds: [], audio: 'none', fps: 0, latencyMs: null, periodMs: 1000 / 60,
    offset: 0, rtt: null, geom: {}, session: {state: null, text: null}, period: null,
    pixel: function (x, y) {
      const d = ctx.getImageData(Math.round(x * dpr), Math.round(y * dpr), 1, 1).data;
      return [d[0], d[1], d[2]];
    },
  };
  window.nmsDisplay = nms;

  // ---- samples: the newest one and the stamps of those new since the last frame --------
  let latest = null;
  const STAMPS = 8192;
  const newStamps = new Float64Array(STAMPS);
  let nNew = 0;

  // ---- frame timing ------------------------------------------------------------------------
  const N_INTERVALS = 240;  // MEASURE_FRAMES
  const MIN_MEASURED = 30;   // fewer before a run: 60 Hz assumed, and the run says so
  const intervals = new Float64Array(N_INTERVALS);
  const scratch = new Float64Array(N_INTERVALS);
  let nIntervals = 0;
  let iInterval = 0;
  let prevTs = null;
  let batch = [];
  // the clock offset of the batch being filled: one offset for all rows of a batch (a new
  // estimate takes effect at the next batch), so the page's own times can be recovered
  let batchOffset = 0;
  let batchRtt = null;
  let fpsCount = 0;
  let fpsSince = null;

  function measuredMs() {
    if (nIntervals === 0) return null;
    const s = scratch.subarray(0, nIntervals);
    s.set(intervals.subarray(0, nIntervals));
    s.sort();
    const m = nIntervals >> 1;
    return nIntervals % 2 ? s[m] : (s[m - 1] + s[m]) / 2;
  }

  // the run's frame period: fixed when it starts (nms.period), else what it would be now
  function choosePeriod() {
    if (nms.refreshHz) {
      return {ms: 1000 / nms.refreshHz, source: 'configured', frames: 0};
    }
    const m = measuredMs();
    if (m !== null && nIntervals >= MIN_MEASURED) {
      return {ms: m, source: 'measured before the run', frames: nIntervals};
    }
    return {ms: 1000 / 60, source: 'assumed 60 Hz (too few frames before the run)',
      frames: nIntervals};
  }

  function periodMs() {
    return nms.running && nms.period ? nms.period.ms : choosePeriod().ms;
  }

  function resetRun() {
    batch = [];
    nms.runFrames = 0;
  }

  function flush() {
    if (batch.length === 0) return;
    const p = nms.period;
    const ok = channel.send({
      type: 'frames', run: nms.run, offset_s: batchOffset, rtt_s: batchRtt, frames: batch,
      period: p ? {period_s: p.ms / 1000, refresh_hz: 1000 / p.ms, source: p.source,
        frames: p.frames} : null,
    });
    if (ok) nms.sent += batch.length;
    batch = [];
  }

  function onFrame(ts) {
    requestAnimationFrame(onFrame);
    const interval = prevTs === null ? 0 : ts - prevTs;
    prevTs = ts;
    if (interval > 0 && !nms.running) {  // measured between runs only: fixed within one
      intervals[iInterval] = interval;
      iInterval = (iInterval + 1) % N_INTERVALS;
      if (nIntervals < N_INTERVALS) nIntervals += 1;
    }
    const T = periodMs();
    nms.periodMs = T;
    draw();
    nms.frames += 1;

    // on the server's clock (s); shown at the next vsync, ts + T, unless this callback ran
    // so late that it finished after that vsync: then at the first vsync after it finished
    const late = Math.ceil((performance.now() - ts) / T);
    if (batch.length === 0) {
      batchOffset = channel.offset;
      batchRtt = channel.rtt;
    }
    const tDraw = (performance.timeOrigin + ts) / 1000 - batchOffset;
    const tPresent = tDraw + (late > 1 ? late : 1) * T / 1000;
    let latency = null;
    let latencyOldest = null;
    let nLate = 0;
    if (latest !== null && typeof latest.stamp === 'number') {
      latency = tPresent - latest.stamp;
      latencyOldest = nNew > 1 ? tPresent - newStamps[0] : latency;
      const lateBefore = tPresent - 2 * T / 1000;
      const n = Math.min(nNew, STAMPS);
      for (let i = 0; i < n; i++) {
        if (newStamps[i] < lateBefore) nLate += 1;
      }
      nms.latencyMs = latency * 1000;
    }
    if (nms.running) {
      const dropped = interval > 0 ? Math.max(0, Math.round(interval / T) - 1) : 0;
      batch.push([nms.runFrames, tPresent, tDraw, interval / 1000, dropped, T / 1000,
        latest ? latest.tick : -1, latest ? latest.stamp : null, latency, latencyOldest,
        nNew, nLate]);
      nms.runFrames += 1;
    }
    nNew = 0;

    if (fpsSince === null) fpsSince = ts;
    fpsCount += 1;
    if (ts - fpsSince >= 1000) {
      nms.fps = fpsCount * 1000 / (ts - fpsSince);
      fpsCount = 0;
      fpsSince = ts;
    }
  }

  // ---- messages ----------------------------------------------------------------------------
  function onMessage(msg) {
    switch (msg.type) {
      case 'sample':
        latest = msg;
        if (nNew < STAMPS) newStamps[nNew] = typeof msg.stamp === 'number' ? msg.stamp : NaN;
        nNew += 1;
        if (msg.data && msg.data.sounds) playSounds(msg.data.sounds, msg.tick);
        break;
      case 'hello':
        nms.view = msg.view || 'blank';
        nms.config = msg.config || {};
        nms.refreshHz = msg.refresh_hz || null;
        latest = null;
        nNew = 0;
        break;
      case 'run':
        if (msg.state === 'running') {
          resetRun();
          nms.run = msg.run;
          nms.period = choosePeriod();  // fixed for the run
          nms.running = true;
          nms.session = {state: 'running', text: null};
        } else {
          nms.running = false;
          flush();  // the frames of the run that just ended
          resetRun();
          nms.run = msg.run;
        }
        break;
      case 'session':
        nms.session = {state: msg.state || null, text: msg.text || null};
        break;
      default:
        break;
    }
  }

  const channel = new NmsChannel(CHANNEL, onMessage, (up) => {
    nms.connected = up;
    if (!up) {
      nms.running = false;
      resetRun();
    }
  });
  setInterval(() => {
    flush();
    nms.offset = channel.offset;
    nms.rtt = channel.rtt;
  }, 250);

  // ---- drawing -----------------------------------------------------------------------------
  function resize() {
    dpr = window.devicePixelRatio || 1;
    W = window.innerWidth;
    H = window.innerHeight;
    canvas.width = Math.round(W * dpr);
    canvas.height = Math.round(H * dpr);
    canvas.style.width = W + 'px';
    canvas.style.height = H + 'px';
  }
  window.addEventListener('resize', resize);
  resize();

  function text(s, x, y, size, color, align) {
    ctx.font = size + 'px sans-serif';
    ctx.fillStyle = color;
    ctx.textAlign = align || 'center';
    ctx.textBaseline = 'middle';
    ctx.fillText(s, x, y);
  }

  function draw() {
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    elements.length = 0;
    const ended = ['done', 'aborted'].includes(nms.session.state);
    const view = nms.connected ? nms.view : 'blank';
    const data = latest ? latest.data || {} : null;
    if (view === 'pilot') drawPilot(data);
    else if (view === 'error_bar') drawErrorBar(data);
    else if (view === 'limb') drawLimb(data);
    // a session that has ended keeps saying so when its server goes away
    else drawBlank(nms.connected ? nms.config.message
      : ended ? nms.session.text : 'Connecting…');
    if (nms.connected && !nms.running && nms.session.text) drawCue(nms.session.text);
    nms.lastTick = latest ? latest.tick : -1;
    if (DEBUG) drawDebug();
  }

  function drawBlank(message) {
    ctx.fillStyle = GREY;
    ctx.fillRect(0, 0, W, H);
    elements.push('blank');
    text(message || 'Please wait', W / 2, H / 2, Math.round(Math.min(W, H) / 20), '#e8e8e8');
    elements.push('message');
    nms.shown = message || 'Please wait';
  }

  // the subject's cue between runs (waiting, paused, a run done, ended, stopped): a banner
  // over the view, which stays as it was
  function drawCue(message) {
    const size = Math.round(Math.min(W, H) / 22);
    ctx.fillStyle = 'rgba(0, 0, 0, 0.72)';
    ctx.fillRect(0, H / 2 - 1.6 * size, W, 3.2 * size);
    text(message, W / 2, H / 2, size, '#ffffff');
    elements.push('cue');
    nms.shown = message;
  }

  function waiting(message) {
    // a view before its first sample: its background only
    text(message, W / 2, H / 2, Math.round(Math.min(W, H) / 24), '#e8e8e8');
  }

  function num(x, d) {
    return typeof x === 'number' && isFinite(x) ? x : d;
  }

  // pilot: inside-out artificial horizon; the aircraft symbol is fixed, the world turns
  function drawPilot(data) {
    const cx = W / 2;
    const cy = H / 2;
    const S = Math.min(W, H);
    const phi = data ? num(data.phi, 0) : 0;
    const maxRoll = num(nms.config.max_roll_deg, 90) * DEG;
    const R = Math.hypot(W, H);
    nms.geom = {cx: cx, cy: cy, S: S};
    // canvas angles turn clockwise on screen: rotate(-phi) turns the horizon
    // counter-clockwise when the aircraft rolls right (phi > 0)
    ctx.save();
    ctx.translate(cx, cy);
    ctx.rotate(-phi);
    ctx.fillStyle = SKY;
    ctx.fillRect(-R, -R, 2 * R, R);
    ctx.fillStyle = GROUND;
    ctx.fillRect(-R, 0, 2 * R, R);
    ctx.strokeStyle = '#ffffff';
    ctx.lineWidth = 3;
    ctx.beginPath();
    ctx.moveTo(-R, 0);
    ctx.lineTo(R, 0);
    ctx.stroke();
    // the roll pointer turns with the horizon (a sky pointer): it reads phi on the scale
    const r = 0.38 * S;
    const shown = Math.max(-maxRoll, Math.min(maxRoll, phi));
    ctx.rotate(phi - shown);
    ctx.fillStyle = '#ffffff';
    ctx.beginPath();
    ctx.moveTo(0, -r + 2);
    ctx.lineTo(-0.025 * S, -r + 0.045 * S);
    ctx.lineTo(0.025 * S, -r + 0.045 * S);
    ctx.closePath();
    ctx.fill();
    ctx.restore();
    elements.push('sky', 'ground', 'horizon', 'roll_pointer');

    // the roll scale: fixed to the aircraft, ticks at 0, 10, 20, 30, 45, 60 deg
    ctx.strokeStyle = '#ffffff';
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.arc(cx, cy, r, -Math.PI / 2 - 60 * DEG, -Math.PI / 2 + 60 * DEG);
    ctx.stroke();
    for (const deg of ROLL_TICKS) {
      const a = -Math.PI / 2 + deg * DEG;
      const len = deg === 0 ? 0.05 * S : (deg % 30 === 0 ? 0.04 * S : 0.025 * S);
      ctx.beginPath();
      ctx.moveTo(cx + r * Math.cos(a), cy + r * Math.sin(a));
      ctx.lineTo(cx + (r + len) * Math.cos(a), cy + (r + len) * Math.sin(a));
      ctx.stroke();
    }
    elements.push('roll_scale');

    // the aircraft: a W-shaped wings-level symbol at the centre
    const a = 0.045 * S;
    ctx.lineJoin = 'round';
    ctx.lineCap = 'round';
    for (const [color, width] of [['#000000', 0.022 * S], ['#ffcc00', 0.012 * S]]) {
      ctx.strokeStyle = color;
      ctx.lineWidth = width;
      ctx.beginPath();
      ctx.moveTo(cx - 0.28 * S, cy);
      ctx.lineTo(cx - 2 * a, cy);
      ctx.lineTo(cx - a, cy + a);
      ctx.lineTo(cx, cy);
      ctx.lineTo(cx + a, cy + a);
      ctx.lineTo(cx + 2 * a, cy);
      ctx.lineTo(cx + 0.28 * S, cy);
      ctx.stroke();
    }
    elements.push('aircraft');

    if (data) {
      const e = num(data.e, 0) / DEG;
      text('error ' + (e >= 0 ? '+' : '−') + Math.abs(e).toFixed(1) + '°', cx, H - 0.06 * S,
        Math.round(S / 28), '#ffffff');
      elements.push('error_text');
    } else {
      waiting('');
    }
    nms.drawn = {phi: phi, e: data ? num(data.e, 0) : null};
  }

  // error_bar: the SRE change as a bar from a centre zero line; the moment on a gauge
  function drawErrorBar(data) {
    ctx.fillStyle = DARK;
    ctx.fillRect(0, 0, W, H);
    const cx = W / 2;
    const zeroY = 0.42 * H;
    const half = 0.3 * H;
    const bw = Math.max(20, 0.08 * W);
    const full = num(nms.config.full_scale_nm, 20);
    const gy = 0.86 * H;
    const gw = 0.7 * W;
    nms.geom = {cx: cx, zeroY: zeroY, half: half, bw: bw, gy: gy, gw: gw};

    // the frame, the +-0.5 limits and the zero line
    ctx.strokeStyle = '#606060';
    ctx.lineWidth = 2;
    ctx.strokeRect(cx - bw / 2, zeroY - half, bw, 2 * half);
    ctx.strokeStyle = '#909090';
    ctx.lineWidth = 1;
    for (const f of [0.5, -0.5]) {
      ctx.beginPath();
      ctx.moveTo(cx - bw / 2 - 10, zeroY - f * half);
      ctx.lineTo(cx + bw / 2 + 10, zeroY - f * half);
      ctx.stroke();
    }
    const score = data ? num(data.score, 0) : 0;
    const clipped = Math.abs(score) > 1;
    const s = Math.max(-1, Math.min(1, score));
    ctx.fillStyle = Math.abs(s) > 0.5 ? RED : BAR_GREEN;
    ctx.fillRect(cx - bw / 2 + 3, Math.min(zeroY, zeroY - s * half), bw - 6,
      Math.abs(s * half));
    elements.push('bar');
    if (clipped) {
      // a triangle beyond the end of the range: off the scale
      const y = zeroY - Math.sign(s) * half;
      const d = Math.sign(s) * 0.04 * H;
      ctx.fillStyle = RED;
      ctx.beginPath();
      ctx.moveTo(cx - bw / 2, y);
      ctx.lineTo(cx + bw / 2, y);
      ctx.lineTo(cx, y - d);
      ctx.closePath();
      ctx.fill();
      elements.push('bar_clipped');
    }
    ctx.strokeStyle = '#ffffff';
    ctx.lineWidth = 3;
    ctx.beginPath();
    ctx.moveTo(cx - bw, zeroY);
    ctx.lineTo(cx + bw, zeroY);
    ctx.stroke();
    elements.push('zero_line');

    // the force gauge: target moment as a marker, measured moment as a needle
    ctx.strokeStyle = '#c0c0c0';
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.moveTo(cx - gw / 2, gy);
    ctx.lineTo(cx + gw / 2, gy);
    for (let k = -4; k <= 4; k++) {
      const x = cx + k / 4 * gw / 2;
      ctx.moveTo(x, gy - (k === 0 ? 14 : 8));
      ctx.lineTo(x, gy + (k === 0 ? 14 : 8));
    }
    ctx.stroke();
    elements.push('gauge');
    const gx = (m) => cx + Math.max(-1, Math.min(1, m / full)) * gw / 2;
    if (data && typeof data.target_moment === 'number') {
      const x = gx(data.target_moment);
      ctx.fillStyle = YELLOW;
      ctx.fillRect(x - 9, gy - 26, 18, 52);
      elements.push('target_marker');
    }
    if (data && typeof data.moment === 'number') {
      const x = gx(data.moment);
      ctx.strokeStyle = '#ffffff';
      ctx.lineWidth = 4;
      ctx.beginPath();
      ctx.moveTo(x, gy - 34);
      ctx.lineTo(x, gy + 34);
      ctx.stroke();
      elements.push('needle');
    }
    const S = Math.min(W, H);
    if (data) {
      const caption = PHASES[data.phase] || String(data.phase || '');
      text(caption, cx, 0.06 * H, Math.round(S / 26), '#ffffff');
      elements.push('phase');
    } else {
      waiting('');
    }
    nms.drawn = {score: score, clipped: clipped, moment: data ? data.moment : null,
      target_moment: data ? data.target_moment : null, phase: data ? data.phase : null};
  }

  // limb: a segment turning about the axis, 0 along the magenta line, positive up
  function drawLimb(data) {
    ctx.fillStyle = DARK;
    ctx.fillRect(0, 0, W, H);
    const S = Math.min(W, H);
    const ax = 0.5 * W;
    const ay = 0.64 * H;
    const L = 0.45 * S;
    nms.geom = {ax: ax, ay: ay, L: L};
    const at = (a, r) => [ax + r * Math.cos(a), ay - r * Math.sin(a)];

    ctx.strokeStyle = MAGENTA;
    ctx.lineWidth = 3;
    ctx.beginPath();
    ctx.moveTo(0, ay);
    ctx.lineTo(W, ay);
    ctx.stroke();
    elements.push('reference_line');
    if (!data) {
      waiting('');
      nms.drawn = {};
      return;
    }
    const tol = num(data.tolerance, 4 * DEG);
    const rad = Math.max(3, tol * L);  // tolerance as an arc length at the tip radius
    for (const [name, angle, color] of [['start', data.start, YELLOW],
      ['target', data.target, data.green ? GREEN : YELLOW]]) {
      if (typeof angle !== 'number') continue;
      const [x, y] = at(angle, L);
      ctx.fillStyle = color;
      ctx.beginPath();
      ctx.arc(x, y, rad, 0, 2 * Math.PI);
      ctx.fill();
      elements.push(name === 'start' ? 'start_circle' :
        (data.green ? 'target_circle_green' : 'target_circle'));
    }
    const theta = num(data.theta, 0);
    const [tx, ty] = at(theta, L);
    ctx.strokeStyle = '#ffffff';
    ctx.lineWidth = Math.max(4, 0.012 * S);
    ctx.lineCap = 'round';
    ctx.beginPath();
    ctx.moveTo(ax, ay);
    ctx.lineTo(tx, ty);
    ctx.stroke();
    ctx.fillStyle = '#ffffff';
    ctx.beginPath();
    ctx.arc(ax, ay, 0.02 * S, 0, 2 * Math.PI);
    ctx.fill();
    elements.push('limb');

    const size = Math.round(S / 26);
    if (typeof data.movement_time === 'number') {
      text('Time ' + data.movement_time.toFixed(2) + ' s', W / 2, 0.84 * H, size, '#ffffff');
      elements.push('movement_time');
    }
    if (typeof data.best_time === 'number') {
      text('Best ' + data.best_time.toFixed(2) + ' s', W / 2, 0.91 * H, size,
        data.new_best ? YELLOW : '#c0c0c0');
      elements.push('best_time');
    }
    if (data.new_best) {
      text('New best!', W / 2, 0.08 * H, Math.round(S / 16), YELLOW);
      elements.push('new_best');
    } else if (data.message) {
      text(String(data.message), W / 2, 0.08 * H, size, '#ffffff');
      elements.push('message');
    }
    nms.drawn = {theta: theta, green: !!data.green, target: data.target, start: data.start,
      tolerance: tol, phase: data.phase};
  }

  function drawDebug() {
    const lat = nms.latencyMs === null ? '–' : nms.latencyMs.toFixed(1);
    const s = nms.fps.toFixed(1) + ' fps  ' + lat + ' ms  T ' + nms.periodMs.toFixed(2) +
      ' ms  rtt ' + (nms.rtt === null ? '–' : (1000 * nms.rtt).toFixed(1)) + ' ms';
    ctx.fillStyle = 'rgba(0, 0, 0, 0.6)';
    ctx.fillRect(0, H - 22, 360, 22);
    text(s, 6, H - 11, 13, '#00ff00', 'left');
    elements.push('debug');
  }

  // ---- sound: generated with WebAudio ------------------------------------------------------
  let audio = null;
  let applauseBuffer = null;
  try {
    audio = new (window.AudioContext || window.webkitAudioContext)();
  } catch (e) {
    audio = null;
  }

  function audioState() {
    nms.audio = audio ? audio.state : 'none';
    if (hint) hint.hidden = !audio || audio.state === 'running';
  }
  if (audio) {
    audio.onstatechange = audioState;
    const resume = () => {
      audio.resume().then(audioState);
    };
    window.addEventListener('pointerdown', resume);
    window.addEventListener('keydown', resume);
    audio.resume().then(audioState, audioState);
  }
  audioState();

  function envelope(t0, peak, attack, decay) {
    const g = audio.createGain();
    g.gain.setValueAtTime(0.0001, t0);
    g.gain.exponentialRampToValueAtTime(peak, t0 + attack);
    g.gain.exponentialRampToValueAtTime(0.0001, t0 + attack + decay);
    g.connect(audio.destination);
    return g;
  }

  function ding(t0) {
    const o = audio.createOscillator();
    o.type = 'sine';
    o.frequency.value = 1000;
    o.connect(envelope(t0, 0.5, 0.005, 0.6));
    o.start(t0);
    o.stop(t0 + 0.65);
  }

  function buzz(t0) {
    const o = audio.createOscillator();
    o.type = 'square';
    o.frequency.value = 150;
    const g = audio.createGain();
    g.gain.setValueAtTime(0, t0);
    g.gain.linearRampToValueAtTime(0.2, t0 + 0.01);
    g.gain.setValueAtTime(0.2, t0 + 0.39);
    g.gain.linearRampToValueAtTime(0, t0 + 0.4);
    g.connect(audio.destination);
    o.connect(g);
    o.start(t0);
    o.stop(t0 + 0.41);
  }

  function applause(t0) {
    // claps: short decaying noise bursts at random times over 1.5 s, band-passed
    if (applauseBuffer === null) {
      const rate = audio.sampleRate;
      const n = Math.round(1.5 * rate);
      applauseBuffer = audio.createBuffer(1, n, rate);
      const x = applauseBuffer.getChannelData(0);
      for (let c = 0; c < 90; c++) {
        const start = Math.floor(Math.random() * (n - 0.03 * rate));
        const len = Math.floor((0.008 + 0.012 * Math.random()) * rate);
        const amp = 0.3 + 0.5 * Math.random();
        for (let i = 0; i < len; i++) {
          x[start + i] += amp * (2 * Math.random() - 1) * Math.exp(-5 * i / len);
        }
      }
      for (let i = 0; i < n; i++) {
        const fade = Math.min(1, i / (0.1 * rate), (n - i) / (0.4 * rate));
        x[i] = Math.max(-1, Math.min(1, x[i] * fade));
      }
    }
    const src = audio.createBufferSource();
    src.buffer = applauseBuffer;
    const bp = audio.createBiquadFilter();
    bp.type = 'bandpass';
    bp.frequency.value = 2000;
    bp.Q.value = 0.7;
    const g = audio.createGain();
    g.gain.value = 0.8;
    src.connect(bp);
    bp.connect(g);
    g.connect(audio.destination);
    src.start(t0);
  }

  const SOUNDS = [[1, 'ding', ding], [2, 'buzz', buzz], [4, 'applause', applause]];

  function playSounds(flags, tick) {
    for (const [bit, name, play] of SOUNDS) {
      if (!(flags & bit)) continue;
      let played = false;
      if (audio && audio.state === 'running') {
        play(audio.currentTime);
        played = true;
      }
      // the onset at the speaker: now plus the output latency the browser reports
      const lag = audio ? (audio.outputLatency || 0) + (audio.baseLatency || 0) : 0;
      const t = channel.toServer(nmsPageNow()) + lag;
      nms.sounds.push({name: name, tick: tick, played: played});
      if (nms.sounds.length > 100) nms.sounds.shift();
      if (played) channel.send({type: 'sound', name: name, tick: tick, t_server: t});
    }
  }

  requestAnimationFrame(onFrame);
})();
