// A scripted driver for the station page (?autopilot=1): key presses from a simple law over
// what the page shows, dispatched as keyboard events like a person's. It holds the throttle
// (the dead-man pedal) and steers with the arrow keys towards a target steering axis:
//  - lad: the look-ahead driver's law on the delayed car drawn, adapted to the delay as a
//    person would: the point (k2 + lead·τ)·V ahead along its direction of motion (the orange
//    arrow; τ the round trip on the HUD), its offset ΔY from the centre line,
//    δ = −gain·k1·ΔY, axis = −δ / δ_max (lead = 1.5, gain = 0.6: with the model's law,
//    lead = 0 and gain = 1, the station's extra ~50 ms put the car off the road in C);
//  - SRPT: D onto the centre line: D's offset ΔY_D moves the axis by ΔY_D over D's lateral
//    reach per unit of axis (½·L²·κ_max), counted from the axis that placed the D shown.
// ?autopilot=1&band=0.03&lead=1.5&gain=0.6: the dead band on the axis, the lad law's lead
// and gain, &dgain=1 the share of D's offset an SRPT correction removes; &reaction=0.2&rate=10:
// a person's reaction time (the law sees the page as it
// was that many seconds ago) and how often they correct, Hz (default: none, 60 Hz).
// window.srpt.autopilot: its state.
"use strict";
(() => {
  const S = window.srpt;
  const params = new URLSearchParams(location.search);
  const band = parseFloat(params.get("band") || "0.03");
  const lead = parseFloat(params.get("lead") || "1.5");
  const gain = parseFloat(params.get("gain") || "0.6");
  const dgain = parseFloat(params.get("dgain") || "1");
  const reactionMs = 1e3 * parseFloat(params.get("reaction") || "0");
  const periodMs = 1e3 / parseFloat(params.get("rate") || "60");
  const A = (S.autopilot = { steps: 0, target: 0, dy: 0, held: new Set() });
  const seen = []; // [time, view, axis then] as shown, for the reaction time
  let lastView = null, nextMs = 0;
  const send = (code, down) =>
    dispatchEvent(new KeyboardEvent(down ? "keydown" : "keyup", { code, key: code, bubbles: true }));
  function hold(code, on) {
    if (on && !A.held.has(code)) { A.held.add(code); send(code, true); }
    else if (!on && A.held.has(code)) { A.held.delete(code); send(code, false); }
  }
  let pts = null, hint = 0;
  function centre() { // the centre line drawn, one polyline
    if (!pts) { // the regions' polylines share their end points: keep one of each
      pts = [];
      for (const r of S.hello.track.regions) {
        for (const q of r.points) {
          const last = pts[pts.length - 1];
          if (!last || last[0] !== q[0] || last[1] !== q[1]) pts.push(q);
        }
      }
    }
    return pts;
  }
  function offset(x, y) { // signed distance from the centre line, + left; local search
    const p = centre();
    let best = Infinity, bi = hint;
    const lo = Math.max(0, hint - 60), hi = Math.min(p.length - 2, hint + 120);
    const scan = (a, b) => {
      for (let i = a; i <= b; i++) {
        const d = (p[i][0] - x) ** 2 + (p[i][1] - y) ** 2;
        if (d < best) { best = d; bi = i; }
      }
    };
    scan(lo, hi);
    if (best > 25) { best = Infinity; scan(0, p.length - 2); } // lost: search it all
    hint = bi;
    const i = Math.min(bi, p.length - 2);
    const [ax, ay] = p[i], [bx, by] = p[i + 1];
    const tx = bx - ax, ty = by - ay, n = Math.hypot(tx, ty) || 1;
    return (tx * (y - ay) - ty * (x - ax)) / n;
  }
  function step() {
    const h = S.hello, now = performance.now();
    if (!h) return;
    hold("ArrowUp", true); // on the pedal before the start, as a person would be
    if (S.view !== lastView) { lastView = S.view; seen.push([now, S.view]); }
    while (seen.length > 1 && seen[1][0] <= now - reactionMs) seen.shift();
    const v = seen.length && seen[0][0] <= now - reactionMs ? seen[0][1] : null;
    if (!v || !v.car) return;
    if (now >= nextMs) { nextMs = now + periodMs; decide(v, h); }
    const a = S.kbSteer; // between decisions: keys held until the axis is at the target
    hold("ArrowRight", A.target > a + band);
    hold("ArrowLeft", A.target < a - band);
  }
  function decide(v, h) {
    A.steps += 1;
    const law = h.law;
    let target;
    if (h.mode === "lad") {
      // looking further ahead by the round trip shown: the delay's lead
      const L = (law.k2_s + lead * v.tau_s) * Math.max(v.car.speed, 0);
      const c = v.car.course; // the direction of motion drawn (the orange arrow)
      A.dy = offset(v.car.x + L * Math.cos(c), v.car.y + L * Math.sin(c));
      const steer = Math.max(-law.steer_max_rad, Math.min(law.steer_max_rad, -gain * law.k1_radpm * A.dy));
      target = -steer / law.steer_max_rad;
    } else {
      if (!v.d || !v.path) return;
      const [px, py] = v.path[0];
      const L = Math.hypot(v.d.x - px, v.d.y - py);
      const reach = Math.max(0.5 * L * L * law.curvature_max_1pm, 0.5);
      A.dy = offset(v.d.x, v.d.y);
      const used = S.sentSteer.has(v.d_input_seq) ? S.sentSteer.get(v.d_input_seq) : S.kbSteer;
      target = used + dgain * A.dy / reach;
    }
    A.target = Math.max(-1, Math.min(1, target));
  }
  setInterval(step, 16);
})();
