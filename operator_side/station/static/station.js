// srpt station page: draws the operator's (delayed) view and sends the person's input.
// Plain JavaScript and a 2D canvas; no build step. State for scripts and tests: window.srpt.
"use strict";
(() => {
  const params = new URLSearchParams(location.search);
  const token = params.get("token") || "";
  const S = (window.srpt = {
    hello: null, view: null, viewRxMs: 0, connected: false, ws: null, reconnects: 0,
    keys: new Set(), kbSteer: 0, keyEpochMs: 0, seq: 0,
    input: { steer: 0, throttle: 0, brake: 0, active: false, source: "none" },
    sentSteer: new Map(), // input seq -> steering axis sent (for the scripted driver)
    fps: 0, frames: 0, linkRttMs: null, lastFrameMs: 0, gamepadId: "",
  });
  const canvas = document.getElementById("view");
  const ctx = canvas.getContext("2d");
  const clamp = (v, lo, hi) => Math.min(Math.max(v, lo), hi);

  // --- the link: a websocket that comes back by itself after a blip -------------------
  let backoffMs = 250;
  function connect() {
    const proto = location.protocol === "https:" ? "wss" : "ws";
    const q = token ? `?token=${encodeURIComponent(token)}` : "";
    const ws = new WebSocket(`${proto}://${location.host}/ws${q}`);
    S.ws = ws;
    ws.onopen = () => { S.connected = true; backoffMs = 250; };
    ws.onmessage = (ev) => {
      const m = JSON.parse(ev.data);
      if (m.type === "view") { S.view = m; S.viewRxMs = performance.now(); }
      else if (m.type === "hello") { S.hello = m; }
      else if (m.type === "pong") { S.linkRttMs = performance.now() - m.t; }
    };
    ws.onclose = () => {
      S.connected = false; S.ws = null; S.reconnects += 1;
      setTimeout(connect, backoffMs);
      backoffMs = Math.min(backoffMs * 2, 2000);
    };
  }
  connect();
  setInterval(() => {
    if (S.ws && S.ws.readyState === 1) S.ws.send(JSON.stringify({ type: "ping", t: performance.now() }));
  }, 1000);

  // --- input: keyboard (arrows / WASD) and the Gamepad API -----------------------------
  const KEYS = { ArrowLeft: "left", KeyA: "left", ArrowRight: "right", KeyD: "right",
                 ArrowUp: "up", KeyW: "up", ArrowDown: "down", KeyS: "down", Space: "centre" };
  const epochMs = (e) => performance.timeOrigin + (e ? e.timeStamp : performance.now());
  addEventListener("keydown", (e) => {
    const k = KEYS[e.code];
    if (!k) return;
    e.preventDefault();
    if (!S.keys.has(k)) { S.keys.add(k); S.keyEpochMs = epochMs(e); sendInput(); }
  });
  addEventListener("keyup", (e) => {
    const k = KEYS[e.code];
    if (!k) return;
    e.preventDefault();
    if (S.keys.delete(k)) { S.keyEpochMs = epochMs(e); sendInput(); }
  });
  addEventListener("blur", () => S.keys.clear()); // a key released in another window
  document.addEventListener("visibilitychange", () => sendInput());

  let gpLast = null;
  function gamepadInput() {
    const map = S.hello && S.hello.gamepad;
    if (!map || !navigator.getGamepads) return null;
    const gp = Array.from(navigator.getGamepads()).find((g) => g && g.connected);
    if (!gp) return null;
    S.gamepadId = gp.id;
    const dz = map.deadzone;
    const pedal = (p) => {
      let v = 0;
      if (p.kind === "button") v = gp.buttons[p.index] ? gp.buttons[p.index].value : 0;
      else if (gp.axes[p.index] !== undefined) {
        v = (p.invert ? 1 - gp.axes[p.index] : 1 + gp.axes[p.index]) / 2;
      }
      v = clamp(v, 0, 1);
      return v < dz ? 0 : v;
    };
    let steer = gp.axes[map.steer_axis] || 0;
    if (map.steer_invert) steer = -steer;
    if (Math.abs(steer) < dz) steer = 0;
    const g = { steer: clamp(steer, -1, 1), throttle: pedal(map.throttle),
                brake: pedal(map.brake), source: "gamepad" };
    g.active = g.steer !== 0 || g.throttle > 0 || g.brake > 0 ||
      gp.buttons.some((b) => b.pressed);
    const sig = `${g.steer.toFixed(2)},${g.throttle.toFixed(2)},${g.brake.toFixed(2)}`;
    if (sig !== gpLast) { gpLast = sig; S.keyEpochMs = epochMs(null); }
    return g;
  }

  function sampleInput(dtS) {
    const kb = (S.hello && S.hello.keyboard) || { steer_rate_per_s: 1, centre_rate_per_s: 0 };
    const left = S.keys.has("left"), right = S.keys.has("right");
    let a = S.kbSteer;
    if (S.keys.has("centre")) a = 0;
    else if (left && !right) a -= kb.steer_rate_per_s * dtS;
    else if (right && !left) a += kb.steer_rate_per_s * dtS;
    else if (kb.centre_rate_per_s > 0) {
      const c = kb.centre_rate_per_s * dtS;
      a = Math.abs(a) <= c ? 0 : a - Math.sign(a) * c;
    }
    S.kbSteer = clamp(a, -1, 1);
    const held = S.keys.size > 0;
    let inp = { steer: S.kbSteer, throttle: S.keys.has("up") ? 1 : 0,
                brake: S.keys.has("down") ? 1 : 0, active: held,
                source: held ? "keyboard" : "none" };
    const g = gamepadInput();
    if (g && g.active) inp = g; // a gamepad in use wins over the keyboard
    S.input = inp;
  }

  function sendInput() {
    if (!S.ws || S.ws.readyState !== 1 || !S.hello) return;
    const i = S.input;
    const msg = { type: "input", seq: S.seq, steer: i.steer, throttle: i.throttle,
                  brake: i.brake, active: i.active || S.keys.size > 0,
                  visible: document.visibilityState === "visible", source: i.source,
                  page_t_ms: performance.now(), key_epoch_ms: S.keyEpochMs, fps: S.fps };
    S.sentSteer.set(S.seq, i.steer);
    S.sentSteer.delete(S.seq - 600);
    S.seq += 1;
    S.ws.send(JSON.stringify(msg));
  }

  // --- drawing ---------------------------------------------------------------------------
  function resize() {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.round(innerWidth * dpr), h = Math.round(innerHeight * dpr);
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  }
  const muColour = (mu) => {
    const w = clamp((1 - mu) / 0.7, 0, 1); // dry grey to icy blue
    return `rgb(${Math.round(85 + w * 25)},${Math.round(85 + w * 95)},${Math.round(90 + w * 165)})`;
  };
  const CAR_L = 4.4, CAR_W = 1.8;
  S.carScreen = () => [canvas.width / 2, canvas.height * 0.66]; // where the car is drawn

  function poly(points) {
    ctx.beginPath();
    points.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
  }
  function carShape(p, fill, stroke, dash) {
    ctx.save();
    ctx.translate(p.x, p.y);
    ctx.rotate(p.yaw);
    ctx.setLineDash(dash || []);
    if (fill) { ctx.fillStyle = fill; ctx.fillRect(-CAR_L / 2, -CAR_W / 2, CAR_L, CAR_W); }
    if (stroke) {
      ctx.strokeStyle = stroke; ctx.lineWidth = 0.12;
      ctx.strokeRect(-CAR_L / 2, -CAR_W / 2, CAR_L, CAR_W);
    }
    ctx.fillStyle = "#222"; // windscreen: which way is front
    ctx.fillRect(CAR_L * 0.12, -CAR_W * 0.4, CAR_L * 0.16, CAR_W * 0.8);
    ctx.restore();
  }
  function arrow(x, y, dx, dy, colour) {
    const n = Math.hypot(dx, dy);
    if (n < 1e-6) return;
    const ux = dx / n, uy = dy / n, hx = x + dx, hy = y + dy;
    ctx.strokeStyle = colour; ctx.fillStyle = colour; ctx.lineWidth = 0.18;
    ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(hx, hy); ctx.stroke();
    ctx.beginPath(); ctx.moveTo(hx, hy);
    ctx.lineTo(hx - 0.8 * ux - 0.45 * uy, hy - 0.8 * uy + 0.45 * ux);
    ctx.lineTo(hx - 0.8 * ux + 0.45 * uy, hy - 0.8 * uy - 0.45 * ux);
    ctx.closePath(); ctx.fill();
  }

  function drawWorld(W, H) {
    const v = S.view, h = S.hello, tr = h.track;
    const scale = H / 42; // px per metre: about 28 m ahead of the car, 14 m behind
    const [sx, sy] = S.carScreen();
    const cam = v && v.car ? v.car : { x: tr.regions[0].points[0][0], y: tr.regions[0].points[0][1], yaw: 0 };
    ctx.setTransform(scale, 0, 0, -scale, sx, sy); // metres, y up, car heading up
    ctx.rotate(Math.PI / 2 - cam.yaw);
    ctx.translate(-cam.x, -cam.y);
    ctx.lineJoin = "round";
    for (const r of tr.regions) { // the surface band, coloured by μ
      ctx.strokeStyle = muColour(r.mu); ctx.lineWidth = 3.6; ctx.setLineDash([]);
      poly(r.points); ctx.stroke();
    }
    if (tr.edges) {
      ctx.strokeStyle = "#f4f4f4"; ctx.lineWidth = 0.15;
      poly(tr.edges.left); ctx.stroke(); poly(tr.edges.right); ctx.stroke();
    }
    ctx.strokeStyle = "rgba(255,255,255,0.85)"; ctx.lineWidth = 0.12; ctx.setLineDash([1.5, 1.5]);
    for (const r of tr.regions) { poly(r.points); ctx.stroke(); }
    ctx.setLineDash([]);
    ctx.fillStyle = "#ff8c00";
    for (const [x, y] of tr.cones) { ctx.beginPath(); ctx.arc(x, y, 0.35, 0, 2 * Math.PI); ctx.fill(); }
    for (const [x, y, wx, wy] of tr.wind) arrow(x - 0.1 * wx, y - 0.1 * wy, 0.2 * wx, 0.2 * wy, "#52d6f4");
    if (!v || !v.car) return;
    if (v.in_flight) { // reference poses on their way up
      ctx.fillStyle = "#e040fb";
      for (const [x, y] of v.in_flight) { ctx.beginPath(); ctx.arc(x, y, 0.22, 0, 2 * Math.PI); ctx.fill(); }
    }
    if (v.pred) carShape(v.pred, null, "#7dff7d", [0.5, 0.35]); // the car now, predicted
    if (v.path) {
      ctx.strokeStyle = "#ffd600"; ctx.lineWidth = 0.15; ctx.setLineDash([0.6, 0.4]);
      poly(v.path); ctx.stroke(); ctx.setLineDash([]);
    }
    if (v.d) { // D, the look-ahead point the person steers
      ctx.strokeStyle = "#ffd600"; ctx.lineWidth = 0.2;
      ctx.beginPath(); ctx.arc(v.d.x, v.d.y, 0.6, 0, 2 * Math.PI); ctx.stroke();
      arrow(v.d.x, v.d.y, 1.6 * Math.cos(v.d.yaw), 1.6 * Math.sin(v.d.yaw), "#ffd600");
    }
    carShape(v.car, v.safe_stop ? "#ff3b30" : "#e8eef7", "#10151c"); // as last received
    const c = v.car.course, len = 0.9 * Math.max(v.car.speed, 0); // where it is going: 0.9 s
    arrow(v.car.x, v.car.y, len * Math.cos(c), len * Math.sin(c), "#ff9f0a");
  }

  function bar(x, y, w, value, lo, colour) { // value in [lo, 1]
    ctx.fillStyle = "rgba(255,255,255,0.15)"; ctx.fillRect(x, y, w, 8);
    ctx.fillStyle = colour;
    if (lo < 0) { const c = x + w / 2; ctx.fillRect(Math.min(c, c + value * w / 2), y, Math.abs(value) * w / 2, 8); }
    else ctx.fillRect(x, y, clamp(value, 0, 1) * w, 8);
  }
  function banner(text, colour, H, W) {
    ctx.font = `bold ${Math.round(H / 22)}px sans-serif`;
    const tw = ctx.measureText(text).width;
    ctx.fillStyle = colour; ctx.fillRect((W - tw) / 2 - 16, H * 0.1, tw + 32, H / 14);
    ctx.fillStyle = "#fff"; ctx.textBaseline = "middle";
    ctx.fillText(text, (W - tw) / 2, H * 0.1 + H / 28);
  }

  function drawHud(W, H) {
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    const v = S.view, h = S.hello;
    const f = Math.max(12, Math.round(H / 48));
    ctx.font = `${f}px monospace`; ctx.textBaseline = "top";
    const lines = [];
    const kmh = (mps) => (mps * 3.6).toFixed(1);
    lines.push(`srpt station · ${h ? h.mode : "…"} · ${h ? h.run_id : ""}`);
    if (v && v.car && h) {
      lines.push(`t ${v.t_s.toFixed(1)} s   speed ${kmh(v.car.speed)} / ${kmh(h.v_ref_mps)} km/h`);
      lines.push(`round trip τ ${(1e3 * v.tau_s).toFixed(0)} ms   state age ${(1e3 * v.state_age_s).toFixed(0)} ms`);
    } else if (h && h.origin_unix_ms > Date.now()) {
      lines.push(`run starts in ${((h.origin_unix_ms - Date.now()) / 1e3).toFixed(1)} s`);
    } else lines.push("waiting for the vehicle…");
    const dot = (on) => (on ? "●" : "○");
    const peers = v ? Object.entries(v.peers).map(([k, on]) => `${k} ${dot(on)}`).join("  ") : "";
    const rtt = S.linkRttMs === null ? "–" : S.linkRttMs.toFixed(1);
    lines.push(`link: station ${dot(S.connected)} ${rtt} ms   ${peers}`);
    const i = S.input;
    lines.push(`input: ${i.source}${S.gamepadId ? " (" + S.gamepadId.slice(0, 24) + ")" : ""}`);
    lines.push(""); // bars go here
    lines.push(v && v.engaged ? "DRIVING (hold ↑/W)" : "dead-man: hold ↑ / W (or throttle) to drive");
    const pad = 10, lh = f * 1.35;
    const boxW = Math.max(f * 34, ...lines.map((t) => ctx.measureText(t).width + 2 * pad));
    ctx.fillStyle = "rgba(10,14,20,0.72)";
    ctx.fillRect(pad, pad, boxW, lines.length * lh + pad);
    ctx.fillStyle = "#e8eef7";
    lines.forEach((t, k) => ctx.fillText(t, 2 * pad, 1.5 * pad + k * lh));
    const by = 1.5 * pad + 5 * lh + f * 0.3, bw = boxW / 2 - 3 * pad;
    bar(2 * pad, by, bw, i.steer, -1, "#ffd600");
    bar(3 * pad + bw + pad, by, bw / 2, i.throttle, 0, "#4cd964");
    bar(4 * pad + 1.5 * bw + pad, by, bw / 2, i.brake, 0, "#ff3b30");
    ctx.font = `${f}px monospace`; ctx.fillStyle = "#cfd8e3";
    ctx.fillText(`${S.fps.toFixed(0)} fps`, W - f * 6, H - f * 1.6);
    if (!S.connected) banner("RECONNECTING to the station…", "rgba(255,149,0,0.9)", H, W);
    else if (v && v.safe_stop) banner("SAFE STOP — the vehicle is stopping", "rgba(255,59,48,0.9)", H, W);
    else if (v && v.car && !v.engaged) banner("not sending — hold ↑ / W to drive", "rgba(90,90,90,0.9)", H, W);
  }

  let fpsT0 = 0, fpsN = 0;
  function frame(tMs) {
    requestAnimationFrame(frame); // first: a drawing error must not stop the input
    const dtS = S.lastFrameMs ? clamp((tMs - S.lastFrameMs) / 1e3, 0, 0.1) : 0;
    S.lastFrameMs = tMs;
    fpsN += 1;
    if (tMs - fpsT0 >= 1000) { S.fps = (1000 * fpsN) / (tMs - fpsT0); fpsT0 = tMs; fpsN = 0; }
    S.frames += 1;
    sampleInput(dtS);
    sendInput(); // at the page's frame rate
    resize();
    const W = canvas.width, H = canvas.height;
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.fillStyle = "#1d2b1d"; ctx.fillRect(0, 0, W, H);
    try {
      if (S.hello) drawWorld(W, H);
      drawHud(W, H);
    } catch (err) {
      S.drawError = String(err);
    }
  }
  requestAnimationFrame(frame);

  if (params.get("autopilot")) { // a scripted driver for tests and demos
    const s = document.createElement("script");
    s.src = "static/autopilot.js";
    document.head.appendChild(s);
  }
})();
