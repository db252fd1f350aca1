// steinswarm view: the page of `steinswarm view` / `steinswarm swarm --view`. Plain JavaScript, no libraries.
// It speaks the bridge protocol's JSON form (rosbridge v2 ops) to the view server over one websocket:
// subscribes to fleet/state (poses, goals, modes, plans), fleet/particles (belief particles, mm) and
// fleet/status (per-robot status), calls scene, goal, stop, resume (and replay in a replay).
// Automation contract (docs/view.md): window.steinswarmView.robots() / toScreen(x, y) / select(id).
"use strict";

(() => {
  const PALETTE = [
    "#2f6fde", "#e4572e", "#29a36a", "#9b51e0", "#f2a900", "#17a2b8", "#d63384", "#6c757d",
    "#8c564b", "#1b9e77", "#e7298a", "#66a61e", "#a6761d", "#386cb0", "#f0027f", "#bf5b17",
  ];
  const FRESH_S = 1.0; // summary age: fresh below, stale below STALE_S, absent beyond or none
  const STALE_S = 3.0;
  const HISTORY_S = 60;

  const $ = (id) => document.getElementById(id);
  const canvas = $("map");
  const ctx = canvas.getContext("2d");

  const view = {
    scene: { bounds: null, obstacles: [], robots: [] },
    robots: new Map(), // id string -> robot state as shown
    order: [], // id strings in the fleet's order
    particles: new Map(), // id string -> Int32 mm arrays, nested [M][T+1][2]
    status: new Map(), // id string -> status row
    selected: null,
    cam: { cx: 0, cy: 0, scale: 100, fitted: false }, // world centre (m) and px per m
    frames: 0,
    frameTimes: [],
    drawMs: 0, // moving average of one map redraw
    replay: null,
  };

  // ---------------------------------------------------------------- connection

  let ws = null;
  let nextId = 1;
  let backoff = 500;
  let token = null;
  const pending = new Map(); // request id -> {resolve, reject}

  function setLink(text, cls) {
    const el = $("link");
    el.textContent = text;
    el.className = "pill " + cls;
  }

  function send(frame) {
    if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(frame));
  }

  function call(service, args) {
    return new Promise((resolve, reject) => {
      if (!ws || ws.readyState !== WebSocket.OPEN) {
        reject(new Error("not connected to the view server"));
        return;
      }
      const id = "call:" + service + ":" + nextId++;
      pending.set(id, { resolve, reject });
      send({ op: "call_service", service, args: args || {}, id });
      setTimeout(() => {
        if (pending.delete(id)) reject(new Error(service + ": no answer from the view server within 8 s"));
      }, 8000);
    });
  }

  function subscribeParticles(on) {
    if (on) send({ op: "subscribe", topic: "fleet/particles", queue_length: 1 });
    else {
      send({ op: "unsubscribe", topic: "fleet/particles" });
      view.particles.clear();
    }
  }

  function connect() {
    setLink("connecting", "warn");
    const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/";
    ws = new WebSocket(url);
    ws.onopen = () => {
      backoff = 500;
      setLink("live", "ok");
      send({ op: "set_level", level: "warning" });
      if (token) send({ op: "auth", token, id: "auth" });
      call("scene").then(onScene, (e) => message(e.message, "error"));
      send({ op: "subscribe", topic: "fleet/state", queue_length: 1 });
      send({ op: "subscribe", topic: "fleet/status", queue_length: 1 });
      if ($("show-particles").checked) subscribeParticles(true);
    };
    ws.onmessage = (ev) => {
      let frame;
      try {
        frame = JSON.parse(ev.data);
      } catch (e) {
        message("unreadable frame from the view server: " + e.message, "error");
        return;
      }
      onFrame(frame);
    };
    ws.onclose = (ev) => {
      for (const [, p] of pending) p.reject(new Error("connection to the view server lost"));
      pending.clear();
      for (const r of view.robots.values()) {
        r.connected = false; // as far as this page can tell
        r.mode = "disconnected";
      }
      updateCards();
      if (ev.code === 4001) {
        token = null;
        message("the view server refused the token (wrong token); enter it again", "error");
      }
      setLink("view server unreachable, retrying", "bad");
      setTimeout(connect, backoff);
      backoff = Math.min(5000, backoff * 2);
    };
  }

  function onFrame(f) {
    if (f.op === "publish") {
      if (f.topic === "fleet/state") onState(f.msg);
      else if (f.topic === "fleet/status") onStatus(f.msg);
      else if (f.topic === "fleet/particles") onParticles(f.msg);
    } else if (f.op === "service_response") {
      const p = pending.get(f.id);
      if (!p) return;
      pending.delete(f.id);
      if (f.result) p.resolve(f.values);
      else p.reject(new Error((f.values && f.values.error) || "failed"));
    } else if (f.op === "status") {
      const p = f.id !== undefined ? pending.get(f.id) : undefined;
      if (p && f.level === "error") {
        pending.delete(f.id);
        p.reject(new Error(f.msg));
      } else if (f.level !== "info" && !(f.id && String(f.id).startsWith("call:"))) {
        message(f.msg, f.level === "error" ? "error" : "");
      }
    }
  }

  // ---------------------------------------------------------------- incoming state

  function onScene(scene) {
    view.scene = scene;
    $("token-form").hidden = !scene.auth_required;
    if (scene.replay) {
      view.replay = scene.replay;
      $("replay").hidden = false;
      $("replay-t").max = String(scene.replay.duration);
      for (const b of document.querySelectorAll("[data-action]")) b.disabled = true;
      $("hint").textContent = "replay of a finished run · drag to pan · wheel to zoom";
    }
    if (!view.cam.fitted) fit();
  }

  function onState(msg) {
    const seen = new Set();
    const order = [];
    for (const r of msg.robots) {
      const key = String(r.id);
      seen.add(key);
      order.push(key);
      const old = view.robots.get(key);
      const shown = old || {};
      Object.assign(shown, r);
      view.robots.set(key, shown);
    }
    for (const key of view.robots.keys()) if (!seen.has(key)) view.robots.delete(key);
    if (order.join() !== view.order.join()) {
      view.order = order;
      buildCards();
    }
    if (view.replay) updateReplay(msg.t);
    if (!view.cam.fitted) fit();
    for (const [key, c] of cards) setText(c.f.dist, fmt(liveDistance(key), 2, " m"));
  }

  // distance to goal from the pose on the map (15 Hz), the status's (1 Hz) until a pose is known
  function liveDistance(key) {
    const r = view.robots.get(key);
    if (r && r.goal && r.x !== null && r.x !== undefined) return Math.hypot(r.x - r.goal[0], r.y - r.goal[1]);
    const s = view.status.get(key);
    return s ? s.distance_to_goal : null;
  }

  function onStatus(msg) {
    for (const s of msg.robots) view.status.set(String(s.id), s);
    updateCards();
  }

  function onParticles(msg) {
    if (!$("show-particles").checked) return;
    view.particles.clear();
    for (const r of msg.robots) view.particles.set(String(r.id), r.mm);
  }

  // ---------------------------------------------------------------- map

  function colour(key) {
    const i = view.order.indexOf(key);
    return PALETTE[(i < 0 ? 0 : i) % PALETTE.length];
  }

  function resize() {
    const dpr = window.devicePixelRatio || 1;
    const rect = canvas.getBoundingClientRect();
    const w = Math.max(1, Math.round(rect.width * dpr));
    const h = Math.max(1, Math.round(rect.height * dpr));
    if (canvas.width !== w || canvas.height !== h) {
      canvas.width = w;
      canvas.height = h;
    }
  }

  function worldBox() {
    const b = view.scene.bounds;
    if (b) return b;
    let xs = [], ys = [];
    for (const r of view.robots.values()) {
      if (r.x !== null && r.x !== undefined) { xs.push(r.x); ys.push(r.y); }
      if (r.goal) { xs.push(r.goal[0]); ys.push(r.goal[1]); }
    }
    if (!xs.length) return [-1.5, 1.5, -1.5, 1.5];
    return [Math.min(...xs) - 0.5, Math.max(...xs) + 0.5, Math.min(...ys) - 0.5, Math.max(...ys) + 0.5];
  }

  function fit() {
    const rect = canvas.getBoundingClientRect();
    if (rect.width < 10) return;
    const [x0, x1, y0, y1] = worldBox();
    view.cam.cx = (x0 + x1) / 2;
    view.cam.cy = (y0 + y1) / 2;
    view.cam.scale = 0.9 * Math.min(rect.width / (x1 - x0), rect.height / (y1 - y0));
    view.cam.fitted = view.scene.bounds !== null || view.robots.size > 0;
  }

  // world (m) -> CSS pixels relative to the canvas' top-left corner
  function toCanvas(x, y) {
    const rect = canvas.getBoundingClientRect();
    return [rect.width / 2 + (x - view.cam.cx) * view.cam.scale, rect.height / 2 - (y - view.cam.cy) * view.cam.scale];
  }

  function toWorld(px, py) {
    const rect = canvas.getBoundingClientRect();
    return [view.cam.cx + (px - rect.width / 2) / view.cam.scale, view.cam.cy - (py - rect.height / 2) / view.cam.scale];
  }

  function draw() {
    resize();
    const dpr = window.devicePixelRatio || 1;
    const rect = canvas.getBoundingClientRect();
    const s = view.cam.scale;
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    // world transform: metres, y up
    ctx.setTransform(dpr * s, 0, 0, -dpr * s, dpr * (rect.width / 2 - view.cam.cx * s), dpr * (rect.height / 2 + view.cam.cy * s));
    const px = 1 / s; // one CSS pixel in metres

    drawGrid(rect, px);
    const b = view.scene.bounds;
    if (b) {
      ctx.lineWidth = 2 * px;
      ctx.strokeStyle = "#3b4350";
      ctx.strokeRect(b[0], b[2], b[1] - b[0], b[3] - b[2]);
    }
    ctx.fillStyle = "#c9ced8";
    ctx.strokeStyle = "#8f97a5";
    ctx.lineWidth = px;
    for (const o of view.scene.obstacles) {
      ctx.beginPath();
      if (o.shape === "circle") ctx.arc(o.center[0], o.center[1], o.radius, 0, 2 * Math.PI);
      else ctx.rect(o.center[0] - o.size[0] / 2, o.center[1] - o.size[1] / 2, o.size[0], o.size[1]);
      ctx.fill();
      ctx.stroke();
    }
    if ($("show-particles").checked) drawParticles(px);
    if ($("show-links").checked) drawLinks(px);
    for (const key of view.order) drawRobot(key, view.robots.get(key), px);

    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    for (const key of view.order) {
      const r = view.robots.get(key);
      if (!r || r.x === null || r.x === undefined) continue;
      const [cx, cy] = toCanvas(r.x, r.y);
      ctx.font = "600 12px system-ui, sans-serif";
      ctx.fillStyle = r.connected ? "#1d2430" : "#d23c3c";
      ctx.fillText(String(r.id), cx + r.radius * s + 4, cy - r.radius * s - 2);
    }
  }

  function drawGrid(rect, px) {
    const [x0, y1] = toWorld(0, 0);
    const [x1, y0] = toWorld(rect.width, rect.height);
    let step = 1;
    while (step * view.cam.scale < 40) step *= 2;
    while (step * view.cam.scale > 200) step /= 2;
    ctx.lineWidth = px;
    ctx.beginPath();
    for (let x = Math.floor(x0 / step) * step; x <= x1; x += step) { ctx.moveTo(x, y0); ctx.lineTo(x, y1); }
    for (let y = Math.floor(y0 / step) * step; y <= y1; y += step) { ctx.moveTo(x0, y); ctx.lineTo(x1, y); }
    ctx.strokeStyle = "#e8ebf0";
    ctx.stroke();
    ctx.beginPath();
    ctx.moveTo(x0, 0); ctx.lineTo(x1, 0); ctx.moveTo(0, y0); ctx.lineTo(0, y1);
    ctx.strokeStyle = "#d3d8e0";
    ctx.stroke();
    // scale label
    ctx.save();
    ctx.setTransform(window.devicePixelRatio || 1, 0, 0, window.devicePixelRatio || 1, 0, 0);
    ctx.fillStyle = "#6b7380";
    ctx.font = "11px system-ui, sans-serif";
    ctx.fillText("grid " + (step >= 1 ? step + " m" : step * 100 + " cm"), rect.width - 80, 18);
    ctx.restore();
  }

  function drawParticles(px) {
    ctx.lineWidth = px;
    ctx.globalAlpha = 0.16;
    for (const [key, mm] of view.particles) {
      const r = view.robots.get(key);
      if (!r) continue;
      ctx.strokeStyle = colour(key);
      ctx.beginPath();
      for (const traj of mm) {
        ctx.moveTo(traj[0][0] / 1000, traj[0][1] / 1000);
        for (let t = 1; t < traj.length; t++) ctx.lineTo(traj[t][0] / 1000, traj[t][1] / 1000);
      }
      ctx.stroke();
    }
    ctx.globalAlpha = 1;
  }

  function linkAge(st, nb) {
    const row = st && st.neighbours ? st.neighbours.find((n) => String(n.id) === nb) : null;
    return row ? row.summary_age_s : null;
  }

  function drawLinks(px) {
    const done = new Set();
    for (const [key, st] of view.status) {
      if (!st.neighbours) continue;
      const a = view.robots.get(key);
      if (!a || a.x === null) continue;
      for (const n of st.neighbours) {
        const other = String(n.id);
        const pair = [key, other].sort().join("|");
        if (done.has(pair)) continue;
        done.add(pair);
        const b = view.robots.get(other);
        if (!b || b.x === null) continue;
        const ages = [n.summary_age_s, linkAge(view.status.get(other), key)];
        const worst = ages.some((v) => v === null || v === undefined) ? Infinity : Math.max(...ages);
        ctx.setLineDash(worst > STALE_S ? [6 * px, 5 * px] : []);
        ctx.strokeStyle = worst <= FRESH_S ? "#2e9d5b" : worst <= STALE_S ? "#d08a12" : "#d23c3c";
        ctx.globalAlpha = worst <= FRESH_S ? 0.55 : 0.8;
        ctx.lineWidth = 1.5 * px;
        ctx.beginPath();
        ctx.moveTo(a.x, a.y);
        ctx.lineTo(b.x, b.y);
        ctx.stroke();
      }
    }
    ctx.setLineDash([]);
    ctx.globalAlpha = 1;
  }

  function drawRobot(key, r, px) {
    if (!r) return;
    const c = colour(key);
    if (r.goal) {
      const [gx, gy] = r.goal;
      ctx.strokeStyle = c;
      ctx.lineWidth = 2 * px;
      const d = 7 * px;
      ctx.beginPath();
      ctx.moveTo(gx - d, gy - d); ctx.lineTo(gx + d, gy + d);
      ctx.moveTo(gx - d, gy + d); ctx.lineTo(gx + d, gy - d);
      ctx.stroke();
      ctx.beginPath();
      ctx.arc(gx, gy, r.radius, 0, 2 * Math.PI);
      ctx.setLineDash([4 * px, 4 * px]);
      ctx.lineWidth = px;
      ctx.stroke();
      ctx.setLineDash([]);
    }
    if (r.plan && r.plan.length > 1) {
      ctx.strokeStyle = c;
      ctx.lineWidth = 2.5 * px;
      ctx.beginPath();
      ctx.moveTo(r.plan[0][0], r.plan[0][1]);
      for (let i = 1; i < r.plan.length; i++) ctx.lineTo(r.plan[i][0], r.plan[i][1]);
      ctx.stroke();
    }
    if (r.x === null || r.x === undefined) return;
    ctx.beginPath();
    ctx.arc(r.x, r.y, r.radius, 0, 2 * Math.PI);
    ctx.fillStyle = r.connected ? c : "#b8bec8";
    ctx.globalAlpha = r.connected ? 0.9 : 0.6;
    ctx.fill();
    ctx.globalAlpha = 1;
    ctx.lineWidth = (view.selected === key ? 3 : 1.5) * px;
    ctx.strokeStyle = view.selected === key ? "#1d2430" : "#ffffff";
    ctx.stroke();
    ctx.beginPath();
    ctx.moveTo(r.x, r.y);
    ctx.lineTo(r.x + r.radius * Math.cos(r.theta), r.y + r.radius * Math.sin(r.theta));
    ctx.strokeStyle = "#ffffff";
    ctx.lineWidth = 2.5 * px;
    ctx.stroke();
    if (!r.connected) {
      ctx.strokeStyle = "#d23c3c";
      ctx.lineWidth = 2 * px;
      const d = r.radius * 0.6;
      ctx.beginPath();
      ctx.moveTo(r.x - d, r.y - d); ctx.lineTo(r.x + d, r.y + d);
      ctx.moveTo(r.x - d, r.y + d); ctx.lineTo(r.x + d, r.y - d);
      ctx.stroke();
    }
  }

  function frame(t) {
    view.frames++;
    view.frameTimes.push(t);
    while (view.frameTimes.length && view.frameTimes[0] < t - 1000) view.frameTimes.shift();
    const t0 = performance.now();
    draw();
    view.drawMs = 0.95 * view.drawMs + 0.05 * (performance.now() - t0);
    requestAnimationFrame(frame);
  }

  // ---------------------------------------------------------------- input: select, goal, pan, zoom

  function robotAt(px, py) {
    let best = null;
    for (const key of view.order) {
      const r = view.robots.get(key);
      if (!r || r.x === null || r.x === undefined) continue;
      const [cx, cy] = toCanvas(r.x, r.y);
      const d = Math.hypot(px - cx, py - cy);
      if (d <= Math.max(8, r.radius * view.cam.scale) && (!best || d < best[1])) best = [key, d];
    }
    return best ? best[0] : null;
  }

  let drag = null;
  canvas.addEventListener("mousedown", (e) => {
    drag = { x: e.clientX, y: e.clientY, cx: view.cam.cx, cy: view.cam.cy, moved: false };
  });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    if (Math.hypot(dx, dy) > 4) drag.moved = true;
    if (drag.moved) {
      view.cam.cx = drag.cx - dx / view.cam.scale;
      view.cam.cy = drag.cy + dy / view.cam.scale;
    }
  });
  window.addEventListener("mouseup", (e) => {
    if (!drag) return;
    const moved = drag.moved;
    drag = null;
    if (moved || e.target !== canvas) return;
    const rect = canvas.getBoundingClientRect();
    const px = e.clientX - rect.left, py = e.clientY - rect.top;
    const hit = robotAt(px, py);
    if (hit !== null) {
      select(hit);
      return;
    }
    if (view.selected === null) {
      message("select a robot first (click it or its card), then click where it should go", "");
      return;
    }
    if (view.replay) return;
    const [x, y] = toWorld(px, py);
    sendGoal(view.selected, x, y);
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    const rect = canvas.getBoundingClientRect();
    const [wx, wy] = toWorld(e.clientX - rect.left, e.clientY - rect.top);
    const k = Math.exp(-e.deltaY * 0.0015);
    view.cam.scale = Math.min(5000, Math.max(5, view.cam.scale * k));
    const [nx, ny] = toWorld(e.clientX - rect.left, e.clientY - rect.top);
    view.cam.cx += wx - nx;
    view.cam.cy += wy - ny;
  }, { passive: false });
  $("fit").addEventListener("click", fit);

  function robotArg(key) {
    const r = view.robots.get(key);
    return r ? r.id : key;
  }

  function sendGoal(key, x, y) {
    const id = robotArg(key);
    call("goal", { robot: id, x: Math.round(x * 1000) / 1000, y: Math.round(y * 1000) / 1000 }).then(
      (v) => message(`robot ${id}: goal (${v.goal[0].toFixed(2)}, ${v.goal[1].toFixed(2)})`, "ok"),
      (e) => message(e.message, "error"),
    );
  }

  function command(action, robot) {
    const arg = robot === "all" ? "all" : robotArg(robot);
    call(action, { robot: arg }).then(
      (v) => message(`${action} ${arg === "all" ? "all robots" : "robot " + arg}: ` +
        Object.entries(v.modes).map(([k, m]) => `${k} ${m}`).join(", "), "ok"),
      (e) => message(`${action}: ${e.message}`, "error"),
    );
  }

  document.addEventListener("click", (e) => {
    const b = e.target.closest("[data-action]");
    if (!b) return;
    e.stopPropagation();
    command(b.dataset.action, b.dataset.robot);
  });

  $("token-form").addEventListener("submit", (e) => {
    e.preventDefault();
    token = $("token").value || null;
    if (token) send({ op: "auth", token, id: "auth" });
    message(token ? "token sent" : "token cleared", "");
  });

  $("show-particles").addEventListener("change", (e) => subscribeParticles(e.target.checked));

  function select(key) {
    key = key === null ? null : String(key);
    view.selected = key !== null && view.robots.has(key) ? key : null;
    for (const card of document.querySelectorAll(".card")) {
      card.classList.toggle("selected", card.dataset.key === view.selected);
    }
    return view.selected !== null;
  }

  // ---------------------------------------------------------------- side panel

  const cards = new Map(); // key -> {el, fields...}

  function buildCards() {
    const box = $("robots");
    box.textContent = "";
    cards.clear();
    for (const key of view.order) {
      const el = document.createElement("div");
      el.className = "card";
      el.dataset.key = key;
      el.style.setProperty("--c", colour(key));
      el.innerHTML = `
        <div class="top"><span class="name"></span><span class="mode pill"></span>
          <span class="buttons"><button type="button" class="stop" data-action="stop">stop</button>
          <button type="button" class="resume" data-action="resume">resume</button></span></div>
        <dl>
          <dt>to goal</dt><dd data-f="dist"></dd>
          <dt>step</dt><dd data-f="step"></dd>
          <dt>missed</dt><dd data-f="missed"></dd>
          <dt title="summary age and clock offset of each neighbour">neighbours</dt><dd data-f="nbs"></dd>
          <dt>link</dt><dd data-f="link"></dd>
          <dt>stop reason</dt><dd data-f="stop"></dd>
        </dl>
        <div class="plots"><div><span>distance to goal, 60 s</span><canvas data-p="dist"></canvas></div>
          <div><span>step time, 60 s</span><canvas data-p="step"></canvas></div></div>
        <div class="err"></div>`;
      const r = view.robots.get(key);
      el.querySelector(".name").textContent = "robot " + (r ? r.id : key);
      for (const b of el.querySelectorAll("[data-action]")) {
        b.dataset.robot = String(r ? r.id : key);
        if (view.replay) b.disabled = true;
      }
      el.addEventListener("click", (e) => {
        if (!e.target.closest("[data-action]")) select(key);
      });
      const f = {};
      for (const dd of el.querySelectorAll("[data-f]")) f[dd.dataset.f] = dd;
      cards.set(key, { el, f, mode: el.querySelector(".mode"), err: el.querySelector(".err"),
        plots: [...el.querySelectorAll("canvas")] });
      box.appendChild(el);
    }
    select(view.selected);
    updateCards();
  }

  function fmt(v, digits, unit) {
    return v === null || v === undefined ? "–" : v.toFixed(digits) + (unit || "");
  }

  function modeClass(mode) {
    if (mode === "replay") return "";
    if (mode === "running" || mode === "arrived" || mode === "making way") return "ok";
    if (mode === "stopped" || mode === "initializing" || mode === "no goal" || mode === "waiting") return "warn";
    return "bad";
  }

  function setText(el, text) {
    if (el.textContent !== text) el.textContent = text;
  }

  function updateCards() {
    for (const [key, c] of cards) {
      const r = view.robots.get(key);
      const s = view.status.get(key) || {};
      const mode = r ? r.mode : "unknown";
      setText(c.mode, mode);
      c.mode.className = "mode pill " + modeClass(mode);
      const blocked = s.goal_blocked_by || [];  // held robots that may stand on its goal
      setText(c.f.dist, fmt(liveDistance(key), 2, " m") + (blocked.length ? " · blocked by " + blocked.join(", ") : ""));
      const loop = s.loop || {};
      setText(c.f.step, loop.step_ms_median === undefined ? "–"
        : `median ${fmt(loop.step_ms_median, 1)} · p95 ${fmt(loop.step_ms_p95, 1)} ms`);
      setText(c.f.missed, loop.missed_deadlines === undefined ? "–" : String(loop.missed_deadlines));
      const nbs = (s.neighbours || []).map((n) =>
        `${n.id}: ${n.summary_age_s === null ? "none" : fmt(n.summary_age_s, 1, " s")}` +
        ` ${(n.clock_offset_s || 0) >= 0 ? "+" : "−"}${fmt(Math.abs((n.clock_offset_s || 0) * 1000), 1, " ms")}`);
      setText(c.f.nbs, nbs.length ? nbs.join(" · ") : "–");
      const link = s.connected ? "connected" : (s.link_error ? "down: " + s.link_error : "connecting");
      setText(c.f.link, `${link}${s.reconnects ? ", " + s.reconnects + " reconnects" : ""}`);
      setText(c.f.stop, s.stop_reason || "–");
      setText(c.err, s.last_error || "");
      sparkline(c.plots[0], s.history || [], 1, colour(key));
      sparkline(c.plots[1], s.history || [], 2, "#6b7380");
    }
  }

  function sparkline(cv, hist, col, stroke) {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.round(cv.clientWidth * dpr), h = Math.round(cv.clientHeight * dpr);
    if (!w || !h) return;
    if (cv.width !== w || cv.height !== h) { cv.width = w; cv.height = h; }
    const g = cv.getContext("2d");
    g.clearRect(0, 0, w, h);
    const pts = hist.filter((p) => p[col] !== null && p[col] !== undefined); // [age s, distance m, step ms]
    if (pts.length < 2) return;
    const vmax = Math.max(...pts.map((p) => p[col])) || 1;
    g.beginPath();
    pts.forEach((p, i) => {
      const x = w * (1 - p[0] / HISTORY_S);
      const y = h - 2 * dpr - (h - 4 * dpr) * (p[col] / vmax);
      if (i === 0) g.moveTo(x, y); else g.lineTo(x, y);
    });
    g.strokeStyle = stroke;
    g.lineWidth = 1.5 * dpr;
    g.stroke();
    g.fillStyle = "#6b7380";
    g.font = `${10 * dpr}px system-ui, sans-serif`;
    g.fillText(vmax.toFixed(vmax < 10 ? 2 : 0), 3 * dpr, 10 * dpr);
  }

  function message(text, cls) {
    const box = $("messages");
    const el = document.createElement("div");
    el.className = "msg " + (cls || "");
    const t = document.createElement("time");
    t.textContent = new Date().toLocaleTimeString();
    el.appendChild(t);
    el.appendChild(document.createTextNode(text));
    box.prepend(el);
    while (box.children.length > 30) box.lastChild.remove();
  }

  // ---------------------------------------------------------------- replay

  let scrubbing = false;
  function updateReplay(t) {
    if (!scrubbing) $("replay-t").value = String(t);
    setText($("replay-label"), `${t.toFixed(1)} / ${view.replay.duration.toFixed(1)} s`);
  }
  $("replay-play").addEventListener("click", () => {
    const playing = $("replay-play").textContent === "pause";
    call("replay", { action: playing ? "pause" : "play" }).then(
      (st) => { view.replay = st; $("replay-play").textContent = st.playing ? "pause" : "play"; },
      (e) => message(e.message, "error"),
    );
  });
  $("replay-t").addEventListener("input", () => { scrubbing = true; });
  $("replay-t").addEventListener("change", (e) => {
    scrubbing = false;
    call("replay", { action: "seek", t: Number(e.target.value) }).catch((err) => message(err.message, "error"));
  });

  // ---------------------------------------------------------------- automation contract

  window.steinswarmView = {
    robots() {
      return view.order.map((key) => {
        const r = view.robots.get(key);
        return { id: r.id, x: r.x, y: r.y, theta: r.theta, goal: r.goal, mode: r.mode, connected: r.connected };
      });
    },
    toScreen(x, y) {
      const rect = canvas.getBoundingClientRect();
      const [px, py] = toCanvas(x, y);
      return { x: rect.left + px, y: rect.top + py };
    },
    select(id) {
      return select(id === null ? null : String(id));
    },
    stats() {
      return { fps: view.frameTimes.length, frames: view.frames, draw_ms: view.drawMs };
    },
  };

  window.addEventListener("resize", () => { if (!view.cam.fitted) fit(); });
  connect();
  requestAnimationFrame(frame);
})();
