// depth-watch serve: the page.  One WebSocket to the server; every frame from it is a JSON
// array of messages (hello, telemetry, event, alive, auth, command_reply, status_reply, error).
// Charts are uPlot (vendored); they are redrawn in the next animation frame after new records.
// Commands are sent only after the server has accepted this page's operator token.
"use strict";
(function () {
  const MAX_POINTS = 600;          // per vehicle: 60 s at 10 Hz
  const STALE_S = 2.0;             // alive, but no telemetry for this long: "stale"
  const EVENTS_SHOWN = 30;
  const LATENCY_KEPT = 20000;

  const vehicles = new Map();
  const stats = { frames: 0, telemetry: 0, latency_ms: [], replies: [], errors: [] };
  let ws = null, authed = false, readOnlyReason = null, mode = "live", alpha1 = 1e-4;
  let token = null, nextId = 1;

  const $ = (sel, el) => (el || document).querySelector(sel);
  const fmt = (x, d) => (typeof x === "number" && isFinite(x)) ? x.toFixed(d) : "-";

  // --- one vehicle's card and charts -----------------------------------------------------
  // A y range at least minSpan wide around the data: uPlot's own ranging splits a nearly flat
  // series (a depth held to a micrometre) into an absurd number of ticks.
  function spanAtLeast(minSpan) {
    return (u, lo, hi) => {
      if (lo === null || hi === null || !isFinite(lo) || !isFinite(hi)) return [0, minSpan];
      const mid = (lo + hi) / 2, half = Math.max((hi - lo) * 0.55, minSpan / 2);
      return [mid - half, mid + half];
    };
  }

  function chartOpts(title, width, series, axes, scales) {
    return { title, width, height: 190, legend: { show: true }, cursor: { drag: { x: false, y: false } },
             scales: Object.assign({ x: { time: false } }, scales || {}), series, axes };
  }

  class Vehicle {
    constructor(name) {
      this.name = name;
      this.alive = null;
      this.last = null;
      this.rxAt = null;              // performance.now() of the last telemetry
      this.pending = [];             // records since the last draw (for the latency figure)
      this.lost = 0;
      this.el = document.createElement("section");
      this.el.className = "vehicle";
      this.el.id = "veh-" + name;
      this.el.dataset.vehicle = name;
      this.el.dataset.state = "stale";
      this.el.dataset.failsafe = "";
      this.el.dataset.points = "0";
      this.el.innerHTML =
        '<h2><span class="name"></span><span class="state">-</span><span class="failsafe">failsafe: none</span></h2>' +
        '<div class="numbers">-</div><div class="charts"></div>' +
        '<div class="controls"><input type="number" class="sp-input" step="0.1" min="0" aria-label="setpoint [m]">' +
        '<button class="cmd-setpoint" disabled>Set depth</button><button class="cmd-hold" disabled>Hold</button>' +
        '<button class="cmd-resume" disabled>Resume</button><button class="status-btn">Status</button>' +
        '<span class="cmd-reply"></span></div>' +
        '<details class="status"><summary>status</summary><pre>(press Status)</pre></details>' +
        '<ol class="events" reversed></ol>';
      $(".name", this.el).textContent = name;
      $(".cmd-setpoint", this.el).onclick = () => {
        const z = parseFloat($(".sp-input", this.el).value);
        sendCommand(this, "setpoint", { depth_m: z });
      };
      $(".cmd-hold", this.el).onclick = () => sendCommand(this, "hold", {});
      $(".cmd-resume", this.el).onclick = () => sendCommand(this, "resume", {});
      $(".status-btn", this.el).onclick = () => send({ type: "status", id: nextId++, vehicle: this.name });
      const fleet = $("#fleet");
      const after = [...fleet.querySelectorAll(".vehicle")].find(e => e.dataset.vehicle > name);
      fleet.insertBefore(this.el, after || null);
      $("#empty").hidden = true;
      this.makeCharts();
      this.reset();
      this.setButtons();
    }

    makeCharts() {
      const box = $(".charts", this.el);
      const widthOf = () => Math.max(280, Math.floor((box.clientWidth || 900) / 3) - 8);
      const w = widthOf();
      this.cDepth = new uPlot(chartOpts("depth and setpoint [m, down]", w,
        [{ label: "t [s]" }, { label: "depth", stroke: "#1f5fbf", width: 2 },
         { label: "setpoint", stroke: "#d8342c", dash: [6, 4] }],
        [{ label: "mission time [s]" }, { label: "m (down)" }], { y: { dir: -1, range: spanAtLeast(1.0) } }), [[], [], []], box);
      this.cTank = new uPlot(chartOpts("tank water change [g] (estimate)", w,
        [{ label: "t [s]" }, { label: "tank", stroke: "#2a9d8f", width: 2 }],
        [{ label: "mission time [s]" }, { label: "g" }], { y: { range: spanAtLeast(1.0) } }), [[], []], box);
      this.cAct = new uPlot(chartOpts("thruster PWM [%] and ballast command", w,
        [{ label: "t [s]" }, { label: "PWM %", stroke: "#6a4c93", scale: "pwm", paths: uPlot.paths.stepped({ align: 1 }) },
         { label: "ballast", stroke: "#e76f51", scale: "ballast", paths: uPlot.paths.stepped({ align: 1 }) }],
        [{ label: "mission time [s]" }, { scale: "pwm", label: "%" },
         { scale: "ballast", side: 1, grid: { show: false }, label: "-1 eject, +1 inject" }],
        { pwm: { range: [-100, 100] }, ballast: { range: [-1.2, 1.2] } }), [[], [], []], box);
      let lastW = w;
      new ResizeObserver(() => {          // three charts to a row, whatever the window (or a scroll bar) does
        const nw = widthOf();
        if (nw === lastW) return;
        lastW = nw;
        for (const c of [this.cDepth, this.cTank, this.cAct]) c.setSize({ width: nw, height: c.height });
      }).observe(box);
    }

    reset() {
      this.d = { t: [], depth: [], sp: [], tank: [], pwm: [], ballast: [] };
      this.lastT = null;
      this.lastBallast = 0;
      this.dirty = true;
    }

    add(rec) {
      const d = this.d;
      const t = rec.t_s;
      if (typeof t !== "number") return;
      let tank = d.tank.length ? d.tank[d.tank.length - 1] : 0;
      if (this.lastT !== null && t > this.lastT) tank += this.lastBallast * alpha1 * (t - this.lastT) * 1000;
      this.lastT = t;
      this.lastBallast = typeof rec.ballast_cmd === "number" ? rec.ballast_cmd : 0;
      d.t.push(t); d.depth.push(rec.depth_m); d.sp.push(rec.setpoint_m); d.tank.push(tank);
      d.pwm.push(rec.pwm_cmd); d.ballast.push(rec.ballast_cmd);
      if (d.t.length > MAX_POINTS) for (const k in d) d[k].splice(0, d[k].length - MAX_POINTS);
      this.last = rec;
      this.dirty = true;
    }

    telemetry(msg) {
      if (msg.new_run) this.reset();
      if (this.alive === null || this.alive === false) this.setAlive(true, false);
      this.add(msg.record);
      this.lost = msg.lost;
      this.rxAt = performance.now();
      stats.telemetry++;
      if (mode === "live") this.pending.push(msg.record.wall_time_s);
    }

    setAlive(alive, announce) {
      this.alive = alive;
      if (announce) this.event({ severity: alive ? "info" : "warning", event: "liveliness",
                                 text: alive ? "ALIVE (liveliness token)" : "GONE (liveliness ended)" });
      this.updateState();
    }

    updateState() {
      const age = this.rxAt === null ? Infinity : (performance.now() - this.rxAt) / 1000;
      const st = this.alive === false ? "gone" : (age > STALE_S ? "stale" : "alive");
      if (this.el.dataset.state !== st) {
        this.el.dataset.state = st;
        $(".state", this.el).textContent = { gone: "GONE", stale: "stale", alive: "ALIVE" }[st];
        this.setButtons();
      }
    }

    event(ev) {
      const li = document.createElement("li");
      li.className = ev.severity || "info";
      const t = typeof ev.t_s === "number" ? "t " + ev.t_s.toFixed(1) + " s  " : "";
      li.textContent = t + (ev.severity || "").toUpperCase() + " " + (ev.event || "?") + ": " + (ev.text || "");
      const ol = $(".events", this.el);
      ol.insertBefore(li, ol.firstChild);
      while (ol.children.length > EVENTS_SHOWN) ol.removeChild(ol.lastChild);
    }

    setButtons() {
      const can = authed && this.alive !== false;
      for (const b of this.el.querySelectorAll(".cmd-setpoint, .cmd-hold, .cmd-resume")) b.disabled = !can;
    }

    draw(nowWall) {
      if (!this.dirty) return;
      const d = this.d;
      this.cDepth.setData([d.t, d.depth, d.sp]);
      this.cTank.setData([d.t, d.tank]);
      this.cAct.setData([d.t, d.pwm, d.ballast]);
      this.dirty = false;
      for (const w of this.pending) {
        if (typeof w === "number" && stats.latency_ms.length < LATENCY_KEPT) stats.latency_ms.push((nowWall - w) * 1000);
      }
      this.pending = [];
      const r = this.last || {};
      const fs = r.failsafe || "";
      this.el.dataset.failsafe = fs;
      this.el.dataset.points = String(d.t.length);
      this.el.dataset.lastT = String(r.t_s);
      this.el.dataset.setpoint = String(r.setpoint_m);
      $(".failsafe", this.el).textContent = "failsafe: " + (fs || "none");
      $(".numbers", this.el).textContent =
        "t " + fmt(r.t_s, 1) + " s   depth " + fmt(r.depth_m, 2) + " m   setpoint " + fmt(r.setpoint_m, 2) +
        " m   error " + fmt(r.error_m, 2) + " m   PWM " + fmt(r.pwm_cmd, 0) + " %   ballast " + fmt(r.ballast_cmd, 0) +
        "   " + (r.in_control ? "in control" : "NOT in control") + "   " + (r.autopilot || "") +
        "   lost " + this.lost;
    }
  }

  function vehicle(name) {
    let v = vehicles.get(name);
    if (!v) { v = new Vehicle(name); vehicles.set(name, v); }
    return v;
  }

  // --- the connection ----------------------------------------------------------------------
  function send(doc) {
    if (ws && ws.readyState === WebSocket.OPEN) { ws.send(JSON.stringify(doc)); return true; }
    return false;
  }

  function sendCommand(v, command, args) {
    const reply = $(".cmd-reply", v.el);
    if (!authed) {                  // never sent: the server would refuse it anyway
      reply.dataset.accepted = "false";
      reply.textContent = "read-only: authenticate with the operator token first";
      return;
    }
    if (command === "setpoint" && !isFinite(args.depth_m)) {
      reply.dataset.accepted = "false";
      reply.textContent = "enter a depth in metres";
      return;
    }
    reply.dataset.accepted = "";
    reply.textContent = command + ": sent, waiting for the vehicle...";
    send(Object.assign({ type: "command", id: nextId++, vehicle: v.name, command }, args));
  }

  function setAuthed(ok, text) {
    authed = ok;
    const s = $("#auth-state");
    s.dataset.authed = String(ok);
    s.textContent = text;
    for (const v of vehicles.values()) v.setButtons();
  }

  function onMessage(m) {
    switch (m.type) {
      case "hello":
        mode = m.mode; alpha1 = m.alpha1_kg_s; readOnlyReason = m.read_only_reason;
        $("#source").textContent = m.source + (m.replay_done ? " (ended)" : "");
        $("#operate").disabled = !m.operate_possible;
        setAuthed(false, readOnlyReason ? "read-only: " + readOnlyReason : "read-only");
        for (const s of m.vehicles) {
          const v = vehicle(s.vehicle);
          v.reset();
          for (const r of s.history) v.add(r);
          for (const e of s.events) v.event(e);
          v.lost = s.lost;
          if (s.history.length) v.rxAt = performance.now();
          v.setAlive(s.alive !== false, false);
        }
        if (token && m.operate_possible) send({ type: "auth", id: nextId++, token });
        break;
      case "telemetry": vehicle(m.vehicle).telemetry(m); break;
      case "event": vehicle(m.vehicle).event(m.record); break;
      case "alive": vehicle(m.vehicle).setAlive(m.alive, true); break;
      case "auth":
        if (!m.ok) token = null;
        setAuthed(m.ok, m.ok ? "operator" : "refused: " + m.reason);
        break;
      case "command_reply": {
        stats.replies.push(m);
        const v = vehicles.get(m.vehicle);
        if (v) {
          const el = $(".cmd-reply", v.el);
          el.dataset.accepted = String(!!m.accepted);
          el.textContent = m.command + ": " + (m.accepted ? "accepted" : "REFUSED") + " (" + m.reason + ")" +
            (typeof m.setpoint_m === "number" ? "; setpoint in force " + m.setpoint_m.toFixed(2) + " m" : "");
        }
        break;
      }
      case "status_reply": {
        const v = vehicles.get(m.vehicle);
        if (v) {
          const det = $(".status", v.el);
          $("pre", det).textContent = JSON.stringify(m.ok.length ? m.ok : m.errors, null, 2);
          det.open = true;
        }
        break;
      }
      case "replay_end": $("#source").textContent += " (ended)"; break;
      case "error": stats.errors.push(m); break;
    }
  }

  function connect() {
    const c = $("#conn");
    ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws");
    ws.onopen = () => { c.dataset.state = "open"; c.textContent = "connected"; };
    ws.onmessage = (ev) => {
      let batch;
      try { batch = JSON.parse(ev.data); } catch (e) { return; }
      for (const m of (Array.isArray(batch) ? batch : [batch])) onMessage(m);
    };
    ws.onclose = () => {
      c.dataset.state = "closed"; c.textContent = "disconnected: retrying";
      setAuthed(false, "read-only");
      setTimeout(connect, 1000);
    };
  }

  $("#auth").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const t = $("#token").value;
    $("#token").value = "";
    if (!t) return;
    token = t;                       // kept in memory only, to authenticate again after a reconnect
    send({ type: "auth", id: nextId++, token: t });
  });

  let lastStateCheck = 0;
  function frame(ts) {
    stats.frames++;
    const now = Date.now() / 1000;
    for (const v of vehicles.values()) v.draw(now);
    if (ts - lastStateCheck > 250) {
      lastStateCheck = ts;
      for (const v of vehicles.values()) v.updateState();
    }
    requestAnimationFrame(frame);
  }

  window.shore = { stats, vehicles, isAuthed: () => authed, send };
  connect();
  requestAnimationFrame(frame);
})();
