// The icnn-mpc dashboard: polls GET status and GET history of the service that serves this file
// and draws each room as text and inline SVG. No library and no request to anywhere else.
//
// Query parameters (all optional): poll=MS (status, default 2000), history_poll=MS (history at
// the latest, default 10000; it is also fetched at every new control cycle).
//
// The API token for the override is typed in by the operator and kept in this tab's
// sessionStorage (in memory where storage is refused); the server never sends it.
"use strict";

(() => {
  const TOKEN_KEY = "icnn-mpc-api-token";
  const SVG_NS = "http://www.w3.org/2000/svg"; // the SVG namespace name, never fetched
  const PERIOD_S = 1200; // the 20-minute grid of readings and decisions
  const HORIZON_AHEAD_S = 8 * 3600; // plotted after now: the 7-hour plan and a margin
  const params = new URLSearchParams(window.location.search);
  const POLL_MS = clamp(Number(params.get("poll")) || 2000, 250, 60000);
  const HISTORY_MS = clamp(Number(params.get("history_poll")) || 10000, 500, 600000);
  const SENSOR_UNITS = {
    room_temperature: "°C", neighbor_temperature: "°C", ambient_temperature: "°C",
    solar_irradiance: "W/m²", heat_energy: "kWh", forecast: "",
  };

  const rooms = new Map(); // room name -> {view, history, band, lastCycle, fetchedAt, busy}
  let status = null;
  let memoryToken = null;
  let lastAnswerMs = 0;

  function clamp(x, lo, hi) { return Math.min(hi, Math.max(lo, x)); }
  function $(id) { return document.getElementById(id); }
  function ms(iso) { return iso ? Date.parse(iso) : NaN; }

  // -- elements --------------------------------------------------------------------------------
  function el(tag, attrs, ...children) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (k === "class") node.className = v;
      else if (k === "text") node.textContent = v;
      else node.setAttribute(k, v);
    }
    for (const c of children) node.append(c);
    return node;
  }
  function svgEl(tag, attrs) {
    const node = document.createElementNS(SVG_NS, tag);
    for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, String(v));
    return node;
  }

  // -- time in the site's time zone -------------------------------------------------------------
  let zone = "UTC";
  let formatters = null;
  function setZone(tz) {
    if (formatters && tz === zone) return;
    try {
      new Intl.DateTimeFormat("en-GB", { timeZone: tz });
      zone = tz;
    } catch (e) {
      zone = "UTC"; // a browser that does not know the zone: say so in the clock line
    }
    const base = { timeZone: zone, hourCycle: "h23" };
    formatters = {
      time: new Intl.DateTimeFormat("en-GB", { ...base, hour: "2-digit", minute: "2-digit" }),
      date: new Intl.DateTimeFormat("en-GB", { ...base, day: "2-digit", month: "short" }),
      full: new Intl.DateTimeFormat("en-GB", {
        ...base, year: "numeric", month: "short", day: "2-digit", hour: "2-digit",
        minute: "2-digit", second: "2-digit" }),
      parts: new Intl.DateTimeFormat("en-US", {
        ...base, year: "numeric", month: "numeric", day: "numeric", hour: "numeric",
        minute: "numeric", second: "numeric" }),
    };
  }
  setZone("UTC");
  function fmtTime(t) { return Number.isFinite(t) ? formatters.time.format(t) : "–"; }
  function fmtFull(t) { return Number.isFinite(t) ? formatters.full.format(t) : "–"; }
  /** Milliseconds to add to UTC to get the site's local wall time at instant t (ms). */
  function zoneOffsetMs(t) {
    const p = {};
    for (const part of formatters.parts.formatToParts(t)) p[part.type] = Number(part.value);
    const local = Date.UTC(p.year, p.month - 1, p.day, p.hour % 24, p.minute, p.second);
    return local - Math.floor(t / 1000) * 1000;
  }
  function fmtAge(s) {
    if (s === null || s === undefined || !Number.isFinite(s)) return "never";
    if (s < 90) return `${Math.round(s)} s`;
    if (s < 90 * 60) return `${Math.round(s / 60)} min`;
    return `${(s / 3600).toFixed(1)} h`;
  }
  function fmtNum(x, digits) { return Number.isFinite(x) ? x.toFixed(digits) : "–"; }

  // -- the token ---------------------------------------------------------------------------------
  function getToken() {
    try { return window.sessionStorage.getItem(TOKEN_KEY) || memoryToken; }
    catch (e) { return memoryToken; }
  }
  function setToken(value) {
    memoryToken = value || null;
    try {
      if (value) window.sessionStorage.setItem(TOKEN_KEY, value);
      else window.sessionStorage.removeItem(TOKEN_KEY);
    } catch (e) { /* storage refused: the token stays in memory only */ }
    showTokenState();
  }
  function showTokenState() {
    const has = Boolean(getToken());
    $("token-state").textContent = has ? "token set for this tab" : "";
    $("token-forget").hidden = !has;
    $("token").value = "";
    $("token").placeholder = has ? "(set)" : "needed for the override";
  }

  // -- plotting ------------------------------------------------------------------------------
  const W = 960, M = { left: 52, right: 14, top: 18, bottom: 24 };

  function niceStep(span, target) {
    const raw = span / Math.max(1, target);
    const p = Math.pow(10, Math.floor(Math.log10(raw)));
    for (const m of [1, 2, 2.5, 5, 10]) if (m * p >= raw) return m * p;
    return 10 * p;
  }

  /**
   * Draws one chart into `svg`: time on x (ms), one y axis.
   * series: {kind: "line"|"step"|"area"|"bars"|"points", name, cls, data}
   *   line/step/points: data [[t_ms, y], ...]; step holds y until the next point;
   *   area: [[t_ms, lo, hi], ...] held until the next point; bars: [[t0_ms, t1_ms, y], ...]
   * vlines: [{t, cls, label}]
   */
  function drawChart(svg, { height, x0, x1, series, vlines, yMin, yMax, yUnit, yDigits }) {
    svg.replaceChildren();
    svg.setAttribute("viewBox", `0 0 ${W} ${height}`);
    const ys = [];
    for (const s of series) {
      for (const d of s.data) {
        const t0 = d[0], t1 = s.kind === "bars" ? d[1] : d[0];
        if (t1 < x0 || t0 > x1) continue;
        for (const y of (s.kind === "area" ? [d[1], d[2]] : [d[d.length - 1]]))
          if (Number.isFinite(y)) ys.push(y);
      }
    }
    let lo = Math.min(yMin ?? Infinity, ...ys), hi = Math.max(yMax ?? -Infinity, ...ys);
    if (!Number.isFinite(lo) || !Number.isFinite(hi)) { lo = 0; hi = 1; }
    if (hi - lo < 1e-9) { lo -= 0.5; hi += 0.5; }
    const pad = 0.05 * (hi - lo);
    lo -= pad; hi += pad;
    const iw = W - M.left - M.right, ih = height - M.top - M.bottom;
    const X = (t) => M.left + ((t - x0) / (x1 - x0)) * iw;
    const Y = (y) => M.top + (1 - (y - lo) / (hi - lo)) * ih;
    const clipX = (t) => Math.min(x1, Math.max(x0, t));

    const grid = svgEl("g", { class: "grid" });
    const step = niceStep(hi - lo, Math.max(2, Math.round(ih / 28)));
    for (let y = Math.ceil(lo / step) * step; y <= hi; y += step) {
      grid.append(svgEl("line", { x1: M.left, x2: W - M.right, y1: Y(y), y2: Y(y) }));
      const label = svgEl("text", { x: M.left - 6, y: Y(y) + 4, class: "ylabel" });
      label.textContent = y.toFixed(yDigits ?? (step < 1 ? 1 : 0));
      grid.append(label);
    }
    const unit = svgEl("text", { x: 4, y: 12, class: "unit" });
    unit.textContent = yUnit || "";
    grid.append(unit);
    // time ticks on whole local hours
    const spanH = (x1 - x0) / 3.6e6;
    const tickH = [1, 2, 3, 6, 12, 24].find((h) => spanH / h <= 12) || 24;
    const offset = zoneOffsetMs(x0);
    const tickMs = tickH * 3.6e6;
    for (let t = Math.ceil((x0 + offset) / tickMs) * tickMs - offset; t <= x1; t += tickMs) {
      grid.append(svgEl("line", { x1: X(t), x2: X(t), y1: M.top, y2: height - M.bottom }));
      const label = svgEl("text", { x: X(t), y: height - 6, class: "xlabel" });
      const hm = fmtTime(t);
      label.textContent = hm === "00:00" ? formatters.date.format(t) : hm;
      grid.append(label);
    }
    svg.append(grid);

    for (const s of series) {
      const attrs = { class: `series ${s.cls}`, "data-series": s.name };
      let inside = 0;
      if (s.kind === "bars") {
        const g = svgEl("g", attrs);
        for (const [t0, t1, y] of s.data) {
          if (!Number.isFinite(y) || t1 < x0 || t0 > x1) continue;
          const a = X(clipX(t0)), b = X(clipX(t1)), y0 = Y(Math.max(lo, Math.min(hi, 0)));
          g.append(svgEl("rect", { x: a, width: Math.max(0.5, b - a - 0.5),
            y: Math.min(Y(y), y0), height: Math.abs(Y(y) - y0) }));
          inside += 1;
        }
        g.setAttribute("data-n", inside);
        svg.append(g);
        continue;
      }
      if (s.kind === "points") {
        const g = svgEl("g", attrs);
        for (const [t, y] of s.data) {
          if (!Number.isFinite(y) || t < x0 || t > x1) continue;
          g.append(svgEl("circle", { cx: X(t), cy: Y(y), r: 3 }));
          inside += 1;
        }
        g.setAttribute("data-n", inside);
        svg.append(g);
        continue;
      }
      let d = "";
      const data = s.data.filter((p) => p.slice(1).every(Number.isFinite));
      if (s.kind === "area") {
        const top = [], bottom = [];
        data.forEach(([t, l, h], i) => {
          const next = i + 1 < data.length ? data[i + 1][0] : t;
          if (next < x0 || t > x1) return;
          const a = X(clipX(t)), b = X(clipX(next));
          top.push(`${a},${Y(h)}`, `${b},${Y(h)}`);
          bottom.unshift(`${b},${Y(l)}`, `${a},${Y(l)}`);
          inside += 1;
        });
        if (top.length) d = `M${top.join("L")}L${bottom.join("L")}Z`;
      } else {
        let pen = "M";
        data.forEach(([t, y], i) => {
          const next = i + 1 < data.length ? data[i + 1][0] : t;
          if ((s.kind === "step" ? next : t) < x0 || t > x1) { pen = "M"; return; }
          d += `${pen}${X(clipX(t))},${Y(y)}`;
          pen = "L";
          if (s.kind === "step") d += `L${X(clipX(next))},${Y(y)}`;
          inside += 1;
        });
      }
      const path = svgEl("path", { ...attrs, d, "data-n": inside });
      svg.append(path);
    }
    for (const v of vlines || []) {
      if (!(v.t >= x0 && v.t <= x1)) continue;
      svg.append(svgEl("line", { class: `vline ${v.cls}`, x1: X(v.t), x2: X(v.t), y1: M.top,
        y2: height - M.bottom }));
      // "now" to the right of its line, the plan's start to the left of its own
      const right = v.cls === "now";
      const label = svgEl("text", { class: `vlabel ${v.cls}`, x: X(v.t) + (right ? 3 : -3),
        y: M.top + 10, "text-anchor": right ? "start" : "end" });
      label.textContent = v.label;
      svg.append(label);
    }
  }

  function legend(items) {
    return el("div", { class: "legend" }, ...items.map(([cls, text]) =>
      el("span", { class: "key" }, el("i", { class: `swatch ${cls}` }), text)));
  }

  // -- one room ------------------------------------------------------------------------------
  function buildRoom(name) {
    const v = {};
    v.mode = el("span", { class: "badge mode", "data-field": "mode" });
    v.reason = el("span", { class: "reason", "data-field": "reason" });
    v.degraded = el("span", { class: "degraded", "data-field": "degraded" });
    const fact = (label, field) => {
      v[field] = el("dd", { "data-field": field });
      return el("div", {}, el("dt", { text: label }), v[field]);
    };
    const facts = el("dl", { class: "facts" },
      fact("Valve now", "duty"), fact("Supply", "supply"), fact("Next cycle", "next"),
      fact("Last solve", "solve"), fact("Cooling today", "energy"), fact("Model", "model"),
      fact("Commissioning", "lifecycle"), fact("Pulses", "pulse"));
    v.tempChart = svgEl("svg", { class: "chart temperature", "data-chart": "temperature",
      role: "img", "aria-label": "room temperature and comfort band" });
    v.dutyChart = svgEl("svg", { class: "chart duty", "data-chart": "duty", role: "img",
      "aria-label": "duty cycle" });
    v.heatChart = svgEl("svg", { class: "chart heat", "data-chart": "heat", role: "img",
      "aria-label": "heat per 20-minute period" });
    v.planNote = el("p", { class: "muted plan-note" });
    v.planRows = el("tbody");
    const planTable = el("table", { class: "plan" },
      el("thead", {}, el("tr", {}, ...["Step end", "Predicted °C", "Measured °C", "Error K",
        "Planned kWh/20 min", "Metered kWh/20 min"].map((h) => el("th", { text: h })))),
      v.planRows);
    v.signalRows = el("tbody");
    v.signalCells = new Map();
    const signalTable = el("table", { class: "signals" },
      el("thead", {}, el("tr", {}, ...["Signal", "Value", "Age", "Max age", ""].map(
        (h) => el("th", { text: h })))), v.signalRows);

    v.overrideState = el("p", { class: "override-state", "data-field": "override" });
    v.reasonInput = el("input", { class: "override-reason", type: "text", maxlength: "200",
      value: "operator override", "aria-label": "reason" });
    v.hours = el("select", { class: "override-hours", "aria-label": "how long" },
      ...[["", "until ended"], ["1", "for 1 h"], ["4", "for 4 h"], ["24", "for 24 h"]].map(
        ([value, text]) => el("option", { value, text })));
    v.setButton = el("button", { class: "override-set", type: "button",
      text: "Force thermostat" });
    v.endButton = el("button", { class: "override-end", type: "button", text: "End override" });
    v.overrideMsg = el("span", { class: "override-msg", role: "status" });
    v.setButton.addEventListener("click", () => setOverride(name));
    v.endButton.addEventListener("click", () => endOverride(name));

    v.root = el("section", { class: "room", id: `room-${name}`, "data-room": name },
      el("h2", { text: name }),
      el("div", { class: "state" }, v.mode, v.reason, v.degraded),
      facts,
      el("div", { class: "panel" },
        el("h3", { text: "Room temperature, comfort band and the plan" }), v.tempChart,
        legend([["band", "comfort band"], ["measured", "measured"],
          ["predicted", "predicted by the plan shown"], ["now", "now"]]),
        el("h3", { text: "Duty cycle" }), v.dutyChart,
        legend([["duty", "duty of each 20-minute cycle"], ["current", "last command"]]),
        el("h3", { text: "Heat per 20 minutes (negative: cooling)" }), v.heatChart,
        legend([["metered", "metered"], ["planned", "planned by the plan shown"]]),
        v.planNote, planTable),
      el("div", { class: "side" },
        el("div", { class: "panel" }, el("h3", { text: "Signals" }), signalTable),
        el("div", { class: "panel override" }, el("h3", { text: "Override" }),
          v.overrideState,
          el("div", { class: "override-form" }, v.reasonInput, v.hours, v.setButton,
            v.endButton),
          v.overrideMsg)));
    return v;
  }

  function roomState(name) {
    let r = rooms.get(name);
    if (!r) {
      r = { view: buildRoom(name), history: null, band: null, lastCycle: undefined,
        fetchedAt: 0, busy: false, windowH: null };
      rooms.set(name, r);
      $("rooms").append(r.view.root);
    }
    return r;
  }

  function renderStatus(name, s, nowMs) {
    const r = roomState(name), v = r.view;
    v.mode.textContent = s.mode;
    v.mode.dataset.mode = s.mode;
    v.reason.textContent = s.reason;
    v.degraded.textContent = s.degraded ? `degraded: ${s.degraded}` : "";
    const c = s.last_command;
    v.duty.textContent = c ? `${(100 * c.duty).toFixed(0)} % (${c.mode}, ${c.period_s} s period,`
      + ` seq ${c.seq}, ${fmtTime(ms(c.ts))})${c.queued ? "" : " – not sent"}` : "no command yet";
    v.supply.textContent = s.supply_mode;
    v.next.textContent = fmtTime(ms(s.next_cycle));
    const p = s.plan;
    v.solve.textContent = p ? `${p.solver} ${p.status}, ${(1000 * p.solve_time_s).toFixed(1)} ms`
      + ` (${fmtTime(p.start_s * 1000)})` : "none yet";
    const e = s.energy_today;
    v.energy.textContent = e.periods ? `${e.cooling_kwh.toFixed(2)} kWh`
      + (e.heating_kwh > 0 ? ` (heating ${e.heating_kwh.toFixed(2)} kWh)` : "")
      + ` since ${fmtTime(ms(e.since))}, to ${fmtTime(ms(e.until))}` : "not metered yet";
    v.energy.dataset.kwh = String(e.cooling_kwh);
    v.model.textContent = s.model_loaded ? "loaded" : "none: the thermostat decides";
    const lc = s.lifecycle;
    v.lifecycle.textContent = lc ? `${lc.phase} since ${fmtFull(ms(lc.since))}`
      + (lc.live ? `, live ${lc.live}` : "") + (lc.candidate ? `, in shadow ${lc.candidate}` : "")
      + (lc.training_due ? `, next training ${fmtFull(ms(lc.training_due))}` : "")
      + `; ${lc.pulse}`
      : "off: the models of the settings";
    v.lifecycle.dataset.phase = lc ? lc.phase : "";
    const ps = s.pulse_swing;
    v.pulse.textContent = ps ? ps.text : lc ? lc.pulse : "";
    v.pulse.dataset.within = ps && ps.within !== null ? String(ps.within) : "";

    for (const [sig, x] of Object.entries(s.signals)) {
      let cells = v.signalCells.get(sig);
      if (!cells) {
        cells = { value: el("td"), age: el("td", { class: "age" }), max: el("td", { class: "max" }),
          fresh: el("td") };
        v.signalCells.set(sig, cells);
        v.signalRows.append(el("tr", { "data-signal": sig }, el("td", { text: sig }),
          cells.value, cells.age, cells.max, cells.fresh));
      }
      cells.value.textContent = x.value === null ? "–"
        : `${fmtNum(x.value, sig === "heat_energy" ? 4 : 2)} ${SENSOR_UNITS[sig] ?? ""}`;
      cells.age.textContent = fmtAge(x.age_s);
      cells.age.dataset.ageS = x.age_s === null ? "" : String(x.age_s);
      cells.max.textContent = fmtAge(x.max_age_s) + (x.learned ? (x.interval_s === null
        ? " (learned)" : ` (learned: every ${fmtAge(x.interval_s)})`) : "");
      cells.max.dataset.learned = String(Boolean(x.learned));
      cells.fresh.textContent = x.age_s === null ? "missing" : x.fresh ? "fresh" : "stale";
      cells.fresh.className = x.fresh ? "fresh" : "stale";
    }

    const o = s.override;
    if (o) {
      v.overrideState.textContent = `Thermostat forced by ${o.actor} since ${fmtTime(ms(o.since))}`
        + `, ${o.until ? `until ${fmtFull(ms(o.until))}` : "until ended"}: ${o.reason}`;
    } else {
      v.overrideState.textContent = "No override: the MPC decides whenever it can.";
    }
    v.overrideState.dataset.active = o ? "yes" : "no";
    v.endButton.disabled = !o;
    r.status = s;
    renderCharts(name, nowMs);
  }

  function selectedPlan(r, nowMs) {
    const age = Number($("plan-age").value);
    if (!age) return r.status && r.status.plan ? { plan: r.status.plan, label: "last solve" } : null;
    const limit = nowMs / 1000 - age * 3600;
    const decisions = (r.history && r.history.decisions) || [];
    for (let i = decisions.length - 1; i >= 0; i -= 1) {
      const d = decisions[i];
      if (d.plan && d.plan.start_s <= limit) return { plan: d.plan, label: `solve of ${age} h ago` };
    }
    return null;
  }

  function renderCharts(name, nowMs) {
    const r = rooms.get(name), v = r.view;
    const windowH = Number($("window").value);
    const x0 = nowMs - windowH * 3.6e6, x1 = nowMs + HORIZON_AHEAD_S * 1000;
    const readings = (r.history && r.history.readings) || [];
    const decisions = (r.history && r.history.decisions) || [];
    const measuredAt = new Map(readings.map((x) => [ms(x.ts), x]));
    const measured = readings.map((x) => [ms(x.ts), x.room_temperature ?? NaN]);
    const live = r.status && r.status.signals.room_temperature;
    if (live && live.value !== null && live.age_s !== null)
      measured.push([nowMs - 1000 * live.age_s, live.value]);
    const band = r.band ? r.band.time_s.map((t, i) => [t * 1000, r.band.lower_c[i],
      r.band.upper_c[i]]) : [];
    const chosen = selectedPlan(r, nowMs);
    const plan = chosen && chosen.plan;
    const vlines = [{ t: nowMs, cls: "now", label: "now" }];
    let predicted = [], planned = [];
    if (plan) {
      const start = plan.start_s * 1000;
      const atStart = measuredAt.get(start);
      if (atStart && Number.isFinite(atStart.room_temperature))
        predicted.push([start, atStart.room_temperature]);
      plan.step_end_s.forEach((t, i) => predicted.push([t * 1000, plan.room_temperature_c[i]]));
      let prev = start;
      plan.step_end_s.forEach((t, i) => { planned.push([prev, plan.u_kwh[i]]); prev = t * 1000; });
      planned.push([prev, plan.u_kwh[plan.u_kwh.length - 1]]);
      vlines.push({ t: start, cls: "solve", label: chosen.label });
    }
    drawChart(v.tempChart, { height: 240, x0, x1, yUnit: "°C", yDigits: 1, vlines, series: [
      { kind: "area", name: "band", cls: "band", data: band },
      { kind: "line", name: "measured", cls: "measured", data: measured },
      { kind: "line", name: "predicted", cls: "predicted", data: predicted },
      { kind: "points", name: "predicted-points", cls: "predicted", data: predicted.slice(
        predicted.length - (plan ? plan.step_end_s.length : 0)) },
    ] });
    const duty = decisions.map((d) => [ms(d.ts), d.duty]);
    const c = r.status && r.status.last_command;
    if (duty.length) duty.push([nowMs, duty[duty.length - 1][1]]);
    drawChart(v.dutyChart, { height: 130, x0, x1, yMin: 0, yMax: 1, yUnit: "duty", yDigits: 1,
      vlines: [{ t: nowMs, cls: "now", label: "" }], series: [
        { kind: "step", name: "duty", cls: "duty", data: duty },
        { kind: "points", name: "current", cls: "current", data: c ? [[ms(c.ts), c.duty]] : [] },
      ] });
    const metered = readings.map((x) => [ms(x.ts) - PERIOD_S * 1000, ms(x.ts),
      x.heat_energy ?? NaN]);
    drawChart(v.heatChart, { height: 130, x0, x1, yMax: 0, yUnit: "kWh", yDigits: 2,
      vlines: [{ t: nowMs, cls: "now", label: "" }], series: [
        { kind: "bars", name: "metered", cls: "metered", data: metered },
        { kind: "step", name: "planned", cls: "planned", data: planned },
      ] });
    renderPlanTable(v, plan, chosen, measuredAt, nowMs);
  }

  function renderPlanTable(v, plan, chosen, measuredAt, nowMs) {
    v.planRows.replaceChildren();
    if (!plan) {
      v.planNote.textContent = Number($("plan-age").value)
        ? "No solve that old in the history shown." : "No solve yet.";
      return;
    }
    v.planNote.textContent = `The ${chosen.label} (${fmtFull(plan.start_s * 1000)}, `
      + `${plan.solver} ${plan.status}, cost ${fmtNum(plan.cost, 3)}) next to what happened.`;
    let prev = plan.start_s;
    plan.step_end_s.forEach((t, i) => {
      const at = measuredAt.get(t * 1000);
      const done = t * 1000 <= nowMs;
      const meas = done && at ? at.room_temperature ?? NaN : NaN;
      const err = meas - plan.room_temperature_c[i];
      const energy = [];
      for (let k = prev + PERIOD_S; k <= t; k += PERIOD_S) {
        const row = measuredAt.get(k * 1000);
        if (row && Number.isFinite(row.heat_energy)) energy.push(row.heat_energy);
      }
      const whole = energy.length === (t - prev) / PERIOD_S;
      const metered = done && whole ? energy.reduce((a, b) => a + b, 0) / energy.length : NaN;
      v.planRows.append(el("tr", {}, el("td", { text: fmtTime(t * 1000) }),
        el("td", { text: fmtNum(plan.room_temperature_c[i], 2) }),
        el("td", { text: fmtNum(meas, 2) }), el("td", { text: fmtNum(err, 2) }),
        el("td", { text: fmtNum(plan.u_kwh[i], 3) }), el("td", { text: fmtNum(metered, 3) })));
      prev = t;
    });
  }

  // -- the API -------------------------------------------------------------------------------
  async function getJson(url) {
    const r = await fetch(url, { cache: "no-store", headers: { Accept: "application/json" } });
    if (!r.ok) throw new Error(`${url.split("?")[0]}: HTTP ${r.status}`);
    return r.json();
  }

  async function refreshHistory(name, nowMs) {
    const r = rooms.get(name);
    if (r.busy) return;
    r.busy = true;
    try {
      const windowH = Number($("window").value);
      const since = new Date(nowMs - windowH * 3.6e6).toISOString();
      const until = new Date(nowMs).toISOString();
      const ahead = new Date(nowMs + HORIZON_AHEAD_S * 1000).toISOString();
      const q = (o) => new URLSearchParams(o).toString();
      const [history, band] = await Promise.all([
        getJson(`history?${q({ room: name, since, until })}`),
        getJson(`dashboard/band?${q({ room: name, since, until: ahead })}`)]);
      r.history = history;
      r.band = band;
      r.fetchedAt = Date.now();
      r.windowH = windowH;
      renderCharts(name, nowMs);
    } catch (e) {
      r.view.planNote.textContent = `history: ${e.message}`;
    } finally {
      r.busy = false;
    }
  }

  async function pollStatus() {
    try {
      const s = await getJson("status");
      status = s;
      lastAnswerMs = Date.now();
      setZone(s.timezone);
      const nowMs = ms(s.now);
      $("site").textContent = `site ${s.site}`;
      $("clock").textContent = `${fmtFull(nowMs)} (${zone})`;
      $("clock").dataset.now = s.now;
      const conn = $("connection");
      conn.textContent = s.broker_connected ? "live" : "broker disconnected";
      conn.dataset.state = s.broker_connected ? "live" : "broker";
      if (s.reload_error) conn.textContent += ` – model reload: ${s.reload_error}`;
      for (const [name, room] of Object.entries(s.rooms)) {
        renderStatus(name, room, nowMs);
        const r = rooms.get(name);
        const newCycle = room.last_cycle !== r.lastCycle;
        const stale = Date.now() - r.fetchedAt > HISTORY_MS;
        if (newCycle || stale || r.windowH !== Number($("window").value)) {
          r.lastCycle = room.last_cycle;
          refreshHistory(name, nowMs);
        }
      }
    } catch (e) {
      const conn = $("connection");
      const since = lastAnswerMs ? ` since ${new Date(lastAnswerMs).toLocaleTimeString()}` : "";
      conn.textContent = `no answer from the controller${since}: ${e.message}`;
      conn.dataset.state = "down";
    } finally {
      window.setTimeout(pollStatus, POLL_MS);
    }
  }

  function message(name, text, kind) {
    const m = rooms.get(name).view.overrideMsg;
    m.textContent = text;
    m.dataset.kind = kind;
  }

  async function changeOverride(name, method, body) {
    const token = getToken();
    if (!token) {
      message(name, "Enter the API token at the top of the page first.", "error");
      $("token").focus();
      return;
    }
    let r;
    try {
      r = await fetch(`rooms/${encodeURIComponent(name)}/override`, {
        method, cache: "no-store",
        headers: { Authorization: `Bearer ${token}`, "Content-Type": "application/json" },
        body: body === undefined ? undefined : JSON.stringify(body) });
    } catch (e) {
      message(name, `The controller did not answer: ${e.message}`, "error");
      return;
    }
    if (r.status === 401) {
      setToken(null);
      message(name, "The token was refused; enter it again.", "error");
      return;
    }
    if (!r.ok) {
      let detail = `HTTP ${r.status}`;
      try {
        const body = (await r.json()).detail;
        // a 422 lists its problems: "body.until: must be in the future; ..."
        detail = Array.isArray(body)
          ? body.map((e) => `${(e.loc || []).join(".")}: ${e.msg}`).join("; ")
          : body || detail;
      } catch (e) { /* not JSON */ }
      message(name, String(detail), "error");
      return;
    }
    message(name, method === "PUT" ? "Override set: the thermostat decides."
      : "Override ended: the MPC decides from the next cycle.", "ok");
    const answer = await r.json();
    if (status && status.rooms[name]) {
      status.rooms[name].override = answer.override;
      renderStatus(name, status.rooms[name], ms(status.now));
    }
  }

  function setOverride(name) {
    const v = rooms.get(name).view;
    const body = { reason: v.reasonInput.value.trim() || "operator override" };
    const hours = Number(v.hours.value);
    if (hours && status) body.until = new Date(ms(status.now) + hours * 3.6e6).toISOString();
    changeOverride(name, "PUT", body);
  }
  function endOverride(name) { changeOverride(name, "DELETE", undefined); }

  // -- start -----------------------------------------------------------------------------------
  document.addEventListener("DOMContentLoaded", () => {
    $("token-form").addEventListener("submit", (ev) => {
      ev.preventDefault();
      const value = $("token").value.trim();
      if (value) setToken(value);
    });
    $("token-forget").addEventListener("click", () => setToken(null));
    for (const id of ["window", "plan-age"]) {
      $(id).addEventListener("change", () => {
        if (!status) return;
        for (const name of rooms.keys()) {
          renderCharts(name, ms(status.now));
          refreshHistory(name, ms(status.now));
        }
      });
    }
    showTokenState();
    pollStatus();
  });
})();
