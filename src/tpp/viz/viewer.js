// The episode viewer of `tpp view` (tpp.viz.viewer): moves the replay data of the episode picked in
// the table into the Bokeh data sources of the two map panels, the strips and the readouts, at the
// step of the slider. Bokeh draws. Replay data arrives through `tppViewer.receive(id, data)`, from
// the page itself or from `FILE_files/ID.js`, loaded by a <script> element when first needed (which
// works from file://).
window.tppViewer = (function () {
  "use strict";
  const store = {}; // id -> data (episodes and maps)
  const waiting = {}; // id -> callbacks waiting for that data
  const sides = { a: null, b: null }; // the episode shown in each panel: {id, data, map, info}
  let manifest = { files: "", episodes: {}, layers: [], notes: [], hint: "" };
  let doc = null;
  let timer = null;
  let shownRow = -1;
  let shownGroup = null;
  const TREE_POINTS = 8; // points drawn along each ego-tree segment

  function setup(value) {
    manifest = value;
  }

  function receive(id, data) {
    store[id] = data;
    const callbacks = waiting[id] || [];
    delete waiting[id];
    callbacks.forEach((callback) => callback(data));
  }

  function fetchData(id, done) {
    if (id in store) {
      done(store[id]);
      return;
    }
    if (waiting[id]) {
      waiting[id].push(done);
      return;
    }
    waiting[id] = [done];
    const tag = document.createElement("script");
    tag.src = manifest.files + "/" + id + ".js";
    tag.onerror = () => {
      delete waiting[id];
      say(`Could not load ${tag.src}: keep the folder ${manifest.files}/ next to the page.`, true);
    };
    document.head.appendChild(tag);
  }

  function model(name) {
    return doc.get_model_by_name(name);
  }

  function escape(text) {
    return String(text).replace(/&/g, "&amp;").replace(/</g, "&lt;").replace(/>/g, "&gt;");
  }

  function say(html, isWarning) {
    model("status").text = isWarning ? `<div class="tpp-warning">${html}</div>` : html;
  }

  function init(document_) {
    doc = document_;
    const notes = manifest.notes || [];
    model("notes").text = notes.map((n) => `<div class="tpp-warning">${escape(n)}</div>`).join("");
    const table = model("table_source");
    const first = table.data.ep.findIndex((id) => id !== "");
    if (first >= 0) {
      table.selected.indices = [first];
    }
  }

  function pick(indices) {
    if (!indices.length || indices[0] === shownRow) {
      return;
    }
    const row = indices[0];
    const table = model("table_source").data;
    const id = table.ep[row];
    if (!id) {
      const command = manifest.hint.replace("{key}", table.key[row]);
      say(
        `<b>${escape(table.key[row])}</b> was not replayed` +
          (table.note[row] ? ` (${escape(table.note[row])})` : "") +
          (command ? `; to see it: <code>${escape(command)}</code>` : "."),
        true,
      );
      return;
    }
    shownRow = row;
    const info = manifest.episodes[id];
    const partners = Object.keys(manifest.episodes).filter(
      (other) => other !== id && manifest.episodes[other].group === info.group,
    );
    const compare = model("compare");
    compare.options = [["none", "none"]].concat(
      partners.map((other) => [other, manifest.episodes[other].planner]),
    );
    show("a", id);
    const partner = partners.length ? partners[0] : "none";
    if (compare.value === partner) {
      show("b", partner);
    } else {
      compare.value = partner; // its callback shows it
    }
  }

  function compare(id) {
    show("b", id);
  }

  function show(side, id) {
    if (!id || id === "none") {
      sides[side] = null;
      clear(side);
      afterLoad(side);
      return;
    }
    say(`Loading ${escape(manifest.episodes[id].key)} ...`);
    const info = manifest.episodes[id];
    fetchData(id, (data) =>
      fetchData(info.map, (map) => {
        sides[side] = { id, data, map, info };
        drawStatic(side);
        afterLoad(side);
      }),
    );
  }

  function afterLoad(side) {
    const shown = ["a", "b"].filter((s) => sides[s]);
    const slider = model("cursor");
    const steps = Math.max(1, ...shown.map((s) => sides[s].data.steps - 1));
    slider.setv({ end: steps, value: Math.min(slider.value, steps), disabled: !shown.length });
    if (side === "a" && sides.a && sides.a.info.group !== shownGroup) {
      shownGroup = sides.a.info.group; // a new scene starts at its start; a partner keeps the time
      slider.value = 0;
      fit();
    }
    const lines = shown.map((s) => {
      const info = sides[s].info;
      const more = info.mismatch.length > 6 ? `; and ${info.mismatch.length - 6} more` : "";
      const mismatch = info.mismatch.length
        ? ` <span class="tpp-warning">the replay differs from the stored record: ${escape(
            info.mismatch.slice(0, 6).join("; ") + more,
          )}</span>`
        : "";
      return `<b>${s.toUpperCase()}</b>: ${escape(info.key)}${mismatch}`;
    });
    say(lines.join("<br>"));
    seek();
  }

  function set(name, data) {
    model(name).data = data;
  }

  function clear(side) {
    const empty = { xs: [], ys: [] };
    for (const layer of ["drivable", "crosswalks", "lanes", "route", "tree", "policy", "taken"]) {
      set(`${side}_${layer}_src`, empty);
    }
    set(`${side}_scenarios_src`, { xs: [], ys: [], p: [], alpha: [] });
    set(`${side}_plan_src`, { x: [], y: [] });
    set(`${side}_trail_src`, { x: [], y: [] });
    set(`${side}_agents_src`, { x: [], y: [], length: [], width: [], yaw: [] });
    set(`${side}_ego_src`, { x: [], y: [], length: [], width: [], yaw: [], color: [] });
    set(`${side}_speed_src`, { t: [], v: [] });
    set(`${side}_clearance_src`, { t: [], v: [] });
    model(`${side}_map`).title.text = side === "b" ? "B: none (pick another planner above)" : " ";
  }

  function drawStatic(side) {
    const { data, map, info } = sides[side];
    set(`${side}_drivable_src`, map.drivable);
    set(`${side}_lanes_src`, map.lanes);
    set(`${side}_crosswalks_src`, map.crosswalks || { xs: [], ys: [] });
    set(`${side}_route_src`, data.route || { xs: [], ys: [] });
    const time = data.ego.v.map((_, i) => +(i * data.dt).toFixed(2));
    set(`${side}_speed_src`, { t: time, v: data.ego.v });
    set(`${side}_clearance_src`, { t: time, v: data.metrics.clearance });
    model(`${side}_map`).title.text = `${side.toUpperCase()}: ${info.planner}`;
    stripRanges();
  }

  function stripRanges() {
    const shown = ["a", "b"].filter((s) => sides[s]);
    if (!shown.length) {
      return;
    }
    const end = Math.max(...shown.map((s) => (sides[s].data.steps - 1) * sides[s].data.dt));
    for (const [name, values] of [
      ["speed", (d) => d.ego.v],
      ["clearance", (d) => d.metrics.clearance],
    ]) {
      const all = shown.flatMap((s) => values(sides[s].data)).filter(Number.isFinite);
      const low = Math.min(0, ...all);
      const high = Math.max(1, ...all);
      model(`${name}_x`).setv({ start: 0, end: Math.max(end, 0.1) });
      model(`${name}_y`).setv({ start: low, end: high + 0.05 * (high - low) });
    }
  }

  function planAt(plans, step) {
    let low = 0;
    let high = plans.length - 1;
    let found = -1;
    while (low <= high) {
      const middle = (low + high) >> 1;
      if (plans[middle].step <= step) {
        found = middle;
        low = middle + 1;
      } else {
        high = middle - 1;
      }
    }
    return found >= 0 ? plans[found] : null;
  }

  function drawStep(side, cursor) {
    const shown = sides[side];
    if (!shown) {
      return null;
    }
    const data = shown.data;
    const step = Math.min(cursor, data.steps - 1);
    const ego = data.ego;
    const m = data.metrics;
    const color = m.collision[step] ? "black" : m.offroad[step] ? "orange" : "red";
    set(`${side}_ego_src`, {
      x: [ego.x[step]], y: [ego.y[step]], yaw: [ego.yaw[step]],
      length: [ego.extent[0]], width: [ego.extent[1]], color: [color],
    });
    set(`${side}_trail_src`, { x: ego.x.slice(0, step + 1), y: ego.y.slice(0, step + 1) });
    const agents = { x: [], y: [], yaw: [], length: [], width: [] };
    const at = (track) => (track.length === 1 ? track[0] : track[step]); // one value: standing
    data.agents.x.forEach((xs, i) => {
      const x = at(xs);
      if (Number.isFinite(x)) {
        agents.x.push(x);
        agents.y.push(at(data.agents.y[i]));
        agents.yaw.push(at(data.agents.yaw[i]));
        agents.length.push(data.agents.extent[i][0]);
        agents.width.push(data.agents.extent[i][1]);
      }
    });
    set(`${side}_agents_src`, agents);
    const plan = planAt(data.plans, step);
    const none = { xs: [], ys: [] };
    if (plan) {
      const lines = treeLines(plan);
      set(`${side}_tree_src`, columns(lines.flat()));
      set(`${side}_policy_src`, columns(plan.policy.flatMap((nodes, k) => nodes.map((n) => lines[k][n]))));
      set(`${side}_taken_src`, columns(plan.taken.slice(1).map((n, k) => lines[k + 1][n])));
      set(`${side}_scenarios_src`, scenarioColumns(plan));
      set(`${side}_plan_src`, plan.plan);
    } else {
      set(`${side}_tree_src`, none);
      set(`${side}_policy_src`, none);
      set(`${side}_taken_src`, none);
      set(`${side}_scenarios_src`, { xs: [], ys: [], p: [], alpha: [] });
      set(`${side}_plan_src`, { x: [], y: [] });
    }
    return { data, step, plan };
  }

  function columns(lines) {
    return { xs: lines.map((line) => line[0]), ys: lines.map((line) => line[1]) };
  }

  // Each ego-tree node's segment, per stage, as [xs, ys]: the cubic in time between its parent's
  // end and its own ([x, y, vx, vy], relative to the plan's origin), or the points it came with.
  function treeLines(plan) {
    if (plan.lines) {
      return plan.lines;
    }
    const [ox, oy] = plan.origin;
    let starts = [plan.tree.root];
    plan.lines = plan.tree.stages.map((stage) => {
      const given = {};
      stage.lines.nodes.forEach((node, i) => {
        given[node] = [stage.lines.xs[i].map((x) => x + ox), stage.lines.ys[i].map((y) => y + oy)];
      });
      const duration = stage.duration;
      const parents = starts;
      starts = stage.end;
      return stage.end.map((end, node) => {
        if (given[node]) {
          return given[node];
        }
        const start = parents[stage.parent[node]];
        const xs = [];
        const ys = [];
        for (let i = 0; i < TREE_POINTS; i++) {
          const s = i / (TREE_POINTS - 1);
          const h00 = 2 * s ** 3 - 3 * s ** 2 + 1; // Hermite basis: p0, v0 T, p1, v1 T
          const h10 = s ** 3 - 2 * s ** 2 + s;
          const h01 = -2 * s ** 3 + 3 * s ** 2;
          const h11 = s ** 3 - s ** 2;
          const at = (d) =>
            h00 * start[d] + h10 * duration * start[d + 2] + h01 * end[d] + h11 * duration * end[d + 2];
          xs.push(ox + at(0));
          ys.push(oy + at(1));
        }
        return [xs, ys];
      });
    });
    return plan.lines;
  }

  function scenarioColumns(plan) {
    const [ox, oy] = plan.origin;
    const scenarios = plan.scenarios;
    return {
      xs: scenarios.xs.map((line) => line.map((x) => x + ox)),
      ys: scenarios.ys.map((line) => line.map((y) => y + oy)),
      p: scenarios.p,
      alpha: scenarios.alpha,
    };
  }

  function seek(value) {
    if (!doc) {
      return;
    }
    const slider = model("cursor");
    const cursor = value === undefined ? slider.value : value;
    const drawn = { a: drawStep("a", cursor), b: drawStep("b", cursor) };
    const dt = sides.a ? sides.a.data.dt : sides.b ? sides.b.data.dt : 0.1;
    slider.title = `step (t = ${(cursor * dt).toFixed(1)} s)`;
    for (const name of ["speed", "clearance"]) {
      model(`${name}_cursor`).location = cursor * dt;
    }
    if (model("follow").active.length) {
      follow(drawn);
    }
    readout(drawn);
    costs(drawn);
  }

  function fit() {
    const x = model("x_range");
    const y = model("y_range");
    const panel = model("a_map");
    const ratio = (panel.inner_height || 380) / (panel.inner_width || 560);
    const half = 35; // [m]
    const ego = sides.a.data.ego;
    x.setv({ start: ego.x[0] - half, end: ego.x[0] + half });
    y.setv({ start: ego.y[0] - half * ratio, end: ego.y[0] + half * ratio });
  }

  function follow(drawn) {
    const shown = ["a", "b"].filter((s) => drawn[s]);
    if (!shown.length) {
      return;
    }
    // the middle of each ego and its most likely plan, averaged over the panels
    const middle = (d, axis) => {
      const here = d.data.ego[axis][d.step];
      const plan = d.plan ? d.plan.plan[axis] : [];
      return plan.length ? (Math.min(here, ...plan) + Math.max(here, ...plan)) / 2 : here;
    };
    const cx = shown.reduce((sum, s) => sum + middle(drawn[s], "x"), 0) / shown.length;
    const cy = shown.reduce((sum, s) => sum + middle(drawn[s], "y"), 0) / shown.length;
    const x = model("x_range");
    const y = model("y_range");
    const hx = (x.end - x.start) / 2;
    const hy = (y.end - y.start) / 2;
    x.setv({ start: cx - hx, end: cx + hx });
    y.setv({ start: cy - hy, end: cy + hy });
  }

  function fixed(value, digits) {
    return Number.isFinite(value) ? value.toFixed(digits) : "–";
  }

  function readout(drawn) {
    const shown = ["a", "b"].filter((s) => drawn[s]);
    if (!shown.length) {
      model("readout").text = "";
      return;
    }
    const rows = [
      ["time [s]", (d) => fixed(d.step * d.data.dt, 1)],
      ["speed [m/s]", (d) => fixed(d.data.ego.v[d.step], 2)],
      ["acceleration [m/s²]", (d) => fixed(d.data.ego.a[d.step], 2)],
      ["progress [m]", (d) => fixed(d.data.metrics.progress[d.step], 1)],
      ["gap to nearest [m]", (d) => fixed(d.data.metrics.clearance[d.step], 2)],
      ["in collision", (d) => (d.data.metrics.collision[d.step] ? "<b>yes</b>" : "no")],
      ["off-road", (d) => (d.data.metrics.offroad[d.step] ? "<b>yes</b>" : "no")],
      ["plan from t [s]", (d) => (d.plan ? fixed(d.plan.step * d.data.dt, 1) : "–")],
      ["plan value", (d) => (d.plan ? fixed(d.plan.value, 2) : "–")],
      ["planning time [ms]", (d) => (d.plan ? fixed(d.plan.ms, 1) : "–")],
      ["scenario leaves (p)", (d) => (d.plan ? d.plan.leaves.slice(0, 6).map((p) => p.toFixed(2)).join(" ") : "–")],
    ];
    const head = shown.map((s) => `<th>${s.toUpperCase()}: ${escape(sides[s].info.planner)}</th>`).join("");
    const body = rows
      .map(([label, value]) => `<tr><td>${label}</td>${shown.map((s) => `<td>${value(drawn[s])}</td>`).join("")}</tr>`)
      .join("");
    model("readout").text = `<table class="tpp-table"><tr><th>at the cursor</th>${head}</tr>${body}</table>`;
  }

  function costs(drawn) {
    const shown = ["a", "b"].filter((s) => drawn[s] && drawn[s].plan);
    if (!shown.length) {
      model("costs").text = "";
      return;
    }
    const names = [];
    shown.forEach((s) =>
      Object.keys(drawn[s].plan.cost).forEach((n) => names.includes(n) || names.push(n)),
    );
    const zero = names.filter((n) => shown.every((s) => !drawn[s].plan.cost[n]));
    const largest = Math.max(1e-9, ...shown.flatMap((s) => Object.values(drawn[s].plan.cost).map(Math.abs)));
    const cell = (s, name) => {
      const value = drawn[s].plan.cost[name];
      if (value === undefined) {
        return "<td>–</td>";
      }
      const width = Math.round((100 * Math.abs(value)) / largest);
      return `<td><span class="tpp-bar tpp-bar-${s}" style="width:${width}px"></span>${value.toFixed(2)}</td>`;
    };
    const head = shown.map((s) => `<th>${s.toUpperCase()}: ${escape(sides[s].info.planner)}</th>`).join("");
    const body = names
      .filter((n) => !zero.includes(n))
      .map((n) => `<tr><td>${escape(n)}</td>${shown.map((s) => cell(s, n)).join("")}</tr>`)
      .join("");
    const zeros = zero.length
      ? `<tr><td colspan="3" class="tpp-note">at 0: ${escape(zero.join(", "))}</td></tr>`
      : "";
    const total = shown
      .map((s) => `<td><b>${Object.values(drawn[s].plan.cost).reduce((a, b) => a + b, 0).toFixed(2)}</b></td>`)
      .join("");
    model("costs").text =
      `<table class="tpp-table"><tr><th>cost terms of the plan in force</th>${head}</tr>${body}` +
      `<tr><td><b>sum</b></td>${total}</tr>${zeros}</table>`;
  }

  function nudge(delta) {
    const slider = model("cursor");
    slider.value = Math.max(slider.start, Math.min(slider.end, slider.value + delta));
  }

  function play(isOn) {
    if (timer !== null) {
      clearInterval(timer);
      timer = null;
    }
    if (!isOn) {
      return;
    }
    const slider = model("cursor");
    if (slider.value >= slider.end) {
      slider.value = 0;
    }
    const dt = sides.a ? sides.a.data.dt : 0.1;
    timer = setInterval(() => {
      if (slider.value >= slider.end) {
        model("play").active = false;
      } else {
        slider.value = slider.value + 1;
      }
    }, 1000 * dt);
  }

  function layers(active) {
    manifest.layers.forEach((layer, index) => {
      for (const side of ["a", "b"]) {
        model(`${side}_${layer}`).visible = active.includes(index);
      }
    });
  }

  return { setup, receive, init, pick, compare, seek, nudge, play, layers, sides };
})();
