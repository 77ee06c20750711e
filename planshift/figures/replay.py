"""An executed task as one self-contained HTML page that replays it (paper Figs 12–14, animated).

:func:`replay_html` turns a rollout (:func:`planshift.planning.controller.rollout`, what
``planshift run`` and the service's rollout resource return) into a page that animates the arm,
the objects on their rails, the hand's path coloured by mode, the plan's via points and the target,
with play/pause, a step slider and the current mode.  Everything — data, drawing code, styles — is
inline: no CDN, no network, so the page works offline and can be mailed or archived.

The page draws in world coordinates (one SVG group flipped to y-up), so what is drawn can be read
back: the hand circle ``#hand`` has ``cx``/``cy`` equal to the hand's world position at the shown
step, each object ``#obj-K`` carries ``data-q``, and ``#state`` repeats the drawn step, hand
position and mode as data attributes (tests read them in a real headless browser).  ``?step=K`` in
the URL opens the page at step K (through the slider, as a person would); ``?play=1`` starts playing.
"""
from __future__ import annotations

import html
import json
import math

import numpy as np

from planshift.figures.common import _labels, _object_centre, _object_of_column

_MODE_COLOURS = ["#1f77b4", "#ff7f0e", "#d62728", "#9467bd", "#8c564b"]  # matplotlib's tab: as in the PNGs


def _mode_text(model, groups) -> str:
    if not groups:
        return "nothing moves"
    names = []
    for g in groups:
        found = _object_of_column(model, model.groups[g][0]) if g < len(model.groups) else None
        names.append("hand" if found is None else found[1].name)
    return " + ".join(names) + (" moves" if len(names) == 1 else " move")


def _forward(scene, theta) -> np.ndarray:
    pts = [np.asarray(scene.arm.base, float)]
    ang = 0.0
    for link, t in zip(scene.arm.links, theta):
        ang += float(t)
        pts.append(pts[-1] + link * np.array([math.cos(ang), math.sin(ang)]))
    return np.array(pts)


def replay_data(model, result: dict, title: str = "") -> dict:
    """The JSON the page embeds: scene geometry, every step's drawn state, via points, target.

    Parameters
    ----------
    model : the :class:`planshift.learning.model.Model` the rollout used.
    result : a rollout result with its ``trajectory`` (and, from this version on,
        ``joint_trajectory`` and ``mode_trajectory``; without them the arm is solved from the
        hand position and the modes are classified from the observations).
    title : shown above the replay.
    """
    from planshift.figures.common import _arm_posture

    scene = model.scene
    labels = _labels(model)
    hx, hy = labels.index("hand.x"), labels.index("hand.y")
    traj = np.asarray(result.get("trajectory") or [], float)
    if traj.ndim != 2 or not len(traj):
        from planshift.errors import InvalidInputError

        raise InvalidInputError("the rollout has no trajectory to replay")
    joints = result.get("joint_trajectory")
    modes = result.get("mode_trajectory")
    if modes is None or len(modes) != len(traj):
        modes = [None] + [(lambda m: None if m is None else model.mode_groups(m))(model.classify(a, b))
                          for a, b in zip(traj[:-1], traj[1:])]
    objects = []
    for col, lab in enumerate(labels):
        found = _object_of_column(model, col)
        if found is None:
            continue
        k, obj = found
        shape = obj.shape.model_dump()
        objects.append({"id": k, "name": obj.name, "col": col, "shape": shape,
                        "origin": list(map(float, obj.rail.origin)), "direction": list(map(float, obj.rail.direction)),
                        "limits": list(map(float, obj.rail.limits))})
    steps = []
    th_prev = None
    for t, y in enumerate(traj):
        if joints is not None and t < len(joints):
            th = np.asarray(joints[t], float)
        else:  # older results: the true inverse kinematics of the hand position
            th = _arm_posture(model, y[[hx, hy]], seed_theta=th_prev)
            th = th if th is not None else (th_prev if th_prev is not None else np.zeros(scene.arm.n_joints))
        th_prev = th
        m = modes[t]
        steps.append({"hand": [float(y[hx]), float(y[hy])], "q": [float(y[o["col"]]) for o in objects],
                      "arm": _forward(scene, th).round(6).tolist(),
                      "mode": _mode_text(model, m) if m is not None else None,
                      "n_moving": len(m) if m else 0})
    vias = []
    for n, v in enumerate((result.get("plan") or {}).get("via_points") or [], start=1):
        p = np.asarray(v["point"], float)
        pusher = (v.get("boundary") or [None])[0]
        cols = model.groups[pusher] if pusher is not None and pusher < len(model.groups) else []
        if len(p) == 2 and {labels[c] for c in cols} == {"hand.x", "hand.y"}:
            order = [labels[c] for c in cols]
            vias.append({"label": f"via {n}", "x": float(p[order.index("hand.x")]), "y": float(p[order.index("hand.y")])})
        elif len(p) == 1 and cols and _object_of_column(model, cols[0]) is not None:
            obj = _object_of_column(model, cols[0])[1]
            c = _object_centre(obj, float(p[0]))
            vias.append({"label": f"via {n} ({obj.name} at {float(p[0]):.3f})", "x": float(c[0]), "y": float(c[1])})
    target = {str(k): float(v) for k, v in ((result.get("plan") or {}).get("target") or result.get("target") or {}).items()}
    tmarks = []
    if {str(hx), str(hy)} <= set(target):
        tmarks.append({"x": target[str(hx)], "y": target[str(hy)], "label": "target"})
    for o in objects:
        if str(o["col"]) in target:
            obj = model.scene.objects[o["id"]]
            c = _object_centre(obj, target[str(o["col"])])
            tmarks.append({"x": float(c[0]), "y": float(c[1]), "label": f"target: {o['name']} at {target[str(o['col'])]:g}",
                           "object": o["id"], "q": target[str(o["col"])]})
    pts = [np.asarray(s["arm"]) for s in steps] + [np.array([[v["x"], v["y"]]]) for v in vias + tmarks]
    for o in objects:
        for q in o["limits"]:
            pts.append(np.array([np.asarray(o["origin"]) + q * np.asarray(o["direction"])]))
    allp = np.vstack(pts)
    pad = 0.25
    box = [float(allp[:, 0].min() - pad), float(allp[:, 1].min() - pad),
           float(allp[:, 0].max() + pad), float(allp[:, 1].max() + pad)]
    return {"title": title, "box": box, "hand_radius": float(scene.arm.hand_radius),
            "base": list(map(float, scene.arm.base)), "objects": objects, "steps": steps, "vias": vias,
            "targets": tmarks, "colours": _MODE_COLOURS,
            "result": {"success": bool(result.get("success")), "final_error": result.get("final_error"),
                       "steps": result.get("steps"), "replans": result.get("replans"), "reason": result.get("reason")}}


def replay_html(model, result: dict, title: str = "") -> str:
    """One self-contained HTML page animating a rollout (see the module docstring).

    Returns
    -------
    str : the page (UTF-8 text, no external resources).

    Raises
    ------
    InvalidInputError : the result has no trajectory.
    """
    data = replay_data(model, result, title)
    payload = json.dumps(data, allow_nan=False, separators=(",", ":")).replace("</", "<\\/")
    return _PAGE.replace("__TITLE__", html.escape(title or "planshift replay")).replace("__DATA__", payload)


_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>__TITLE__</title>
<style>
 body { font: 14px/1.4 system-ui, sans-serif; margin: 1em auto; max-width: 1000px; color: #222; }
 h1 { font-size: 1.1em; margin: 0 0 .4em; }
 #controls { display: flex; gap: .8em; align-items: center; margin: .4em 0; }
 #step { flex: 1; }
 #scene { width: 100%; height: auto; border: 1px solid #ccc; background: #fff; }
 #legend span { display: inline-block; margin-right: 1.2em; }
 .sw { display: inline-block; width: 1.6em; height: .35em; vertical-align: middle; margin-right: .3em; }
 #mode { font-weight: 600; }
</style></head>
<body>
<h1>__TITLE__</h1>
<div id="summary"></div>
<div id="controls">
 <button id="play" type="button">Play</button>
 <input id="step" type="range" min="0" max="0" value="0" aria-label="step">
 <span id="stepText"></span>
 <label>speed <select id="speed"><option value="60">slow</option><option value="25" selected>normal</option>
  <option value="8">fast</option></select></label>
</div>
<div>mode: <span id="mode">-</span></div>
<svg id="scene" xmlns="http://www.w3.org/2000/svg"></svg>
<div id="legend"></div>
<div id="state" hidden></div>
<script id="replay-data" type="application/json">__DATA__</script>
<script>
"use strict";
(function () {
  const D = JSON.parse(document.getElementById("replay-data").textContent);
  const NS = "http://www.w3.org/2000/svg";
  const svg = document.getElementById("scene");
  const [x0, y0, x1, y1] = D.box;
  svg.setAttribute("viewBox", [x0, -y1, x1 - x0, y1 - y0].join(" "));
  const world = el("g", {transform: "scale(1,-1)"}, svg);   // world coordinates, y up
  const labels = el("g", {}, svg);                            // text, upright
  const lw = (x1 - x0) / 400;
  function el(tag, attrs, parent) {
    const e = document.createElementNS(NS, tag);
    for (const k in attrs) e.setAttribute(k, attrs[k]);
    if (parent) parent.appendChild(e);
    return e;
  }
  function text(x, y, s, colour) {
    const t = el("text", {x: x, y: -y, "font-size": 5.5 * lw, fill: colour || "#444"}, labels);
    t.textContent = s;
    return t;
  }
  // rails
  for (const o of D.objects) {
    const a = [o.origin[0] + o.limits[0] * o.direction[0], o.origin[1] + o.limits[0] * o.direction[1]];
    const b = [o.origin[0] + o.limits[1] * o.direction[0], o.origin[1] + o.limits[1] * o.direction[1]];
    el("line", {x1: a[0], y1: a[1], x2: b[0], y2: b[1], stroke: "#bbb", "stroke-width": lw}, world);
  }
  function objectShape(o, q, attrs) {
    const c = [o.origin[0] + q * o.direction[0], o.origin[1] + q * o.direction[1]];
    let e;
    if (o.shape.kind === "box") {
      const ang = Math.atan2(o.direction[1], o.direction[0]) * 180 / Math.PI;
      e = el("rect", Object.assign({x: -o.shape.width / 2, y: -o.shape.height / 2, width: o.shape.width,
        height: o.shape.height, transform: "translate(" + c[0] + "," + c[1] + ") rotate(" + ang + ")"}, attrs), world);
    } else {
      e = el("circle", Object.assign({cx: c[0], cy: c[1], r: o.shape.radius}, attrs), world);
    }
    return e;
  }
  // where the objects started (faint), the targets, the via points
  const s0 = D.steps[0];
  D.objects.forEach((o, k) => objectShape(o, s0.q[k], {fill: "none", stroke: "#999", "stroke-dasharray": 4 * lw,
    "stroke-width": lw}));
  for (const t of D.targets) {
    if (t.object !== undefined) {
      const o = D.objects.find(p => p.id === t.object);
      objectShape(o, t.q, {fill: "none", stroke: "#000", "stroke-dasharray": 6 * lw, "stroke-width": 1.5 * lw});
    }
    const r = 0.035;
    el("path", {d: "M" + (t.x - r) + "," + (t.y - r) + "L" + (t.x + r) + "," + (t.y + r) + "M" + (t.x - r) + "," +
      (t.y + r) + "L" + (t.x + r) + "," + (t.y - r), stroke: "#000", "stroke-width": 3 * lw, class: "target"}, world);
    text(t.x + 0.04, t.y + 0.05, t.label, "#000");
  }
  for (const v of D.vias) {
    const r = 0.04;
    el("path", {d: "M" + (v.x - r) + "," + v.y + "L" + (v.x + r) + "," + v.y + "M" + v.x + "," + (v.y - r) + "L" +
      v.x + "," + (v.y + r), stroke: "#9467bd", "stroke-width": 3 * lw, class: "via"}, world);
    text(v.x + 0.03, v.y - 0.07, v.label, "#9467bd");
  }
  // the hand's path, one segment per step, coloured by the mode of that step
  const segs = [];
  for (let t = 1; t < D.steps.length; t++) {
    const a = D.steps[t - 1].hand, b = D.steps[t].hand, n = D.steps[t].n_moving;
    segs.push(el("line", {x1: a[0], y1: a[1], x2: b[0], y2: b[1], "stroke-width": 2.5 * lw,
      stroke: n ? D.colours[(n - 1) % D.colours.length] : "#aaa", "stroke-linecap": "round", visibility: "hidden"}, world));
  }
  // moving parts: the objects, the arm, the hand
  const objs = D.objects.map((o, k) => {
    const g = el("g", {id: "obj-" + o.id}, world);
    const fill = o.shape.kind === "box" ? "#d9c7a3" : "#a9c6de";
    return {o: o, g: g, shape: null, fill: fill};
  });
  const arm = el("polyline", {fill: "none", stroke: "#555", "stroke-width": 5 * lw, "stroke-linecap": "round",
    "stroke-linejoin": "round", id: "arm"}, world);
  el("rect", {x: D.base[0] - 0.03, y: D.base[1] - 0.03, width: 0.06, height: 0.06, fill: "#333"}, world);
  const hand = el("circle", {id: "hand", r: D.hand_radius, fill: "#2ca02c", stroke: "#000", "stroke-width": lw}, world);
  // legend and summary
  const legend = document.getElementById("legend");
  const seen = {};
  for (const s of D.steps) if (s.mode && !(s.n_moving in seen)) seen[s.n_moving] = s.mode;
  for (const n of Object.keys(seen).sort()) {
    const sp = document.createElement("span");
    sp.innerHTML = '<i class="sw" style="background:' + D.colours[(n - 1) % D.colours.length] + '"></i>';
    sp.appendChild(document.createTextNode(seen[n]));
    legend.appendChild(sp);
  }
  const leg2 = document.createElement("span");
  leg2.textContent = "+ via points of the plan, x targets, dashed: objects at the start";
  legend.appendChild(leg2);
  const R = D.result;
  document.getElementById("summary").textContent = (R.success ? "success" : "failure") +
    (R.final_error !== null && R.final_error !== undefined ? ", final error " + Number(R.final_error).toFixed(4) : "") +
    ", " + R.steps + " steps, " + R.replans + " re-plans" + (R.reason && !R.success ? " (" + R.reason + ")" : "");

  const slider = document.getElementById("step");
  const stepText = document.getElementById("stepText");
  const modeEl = document.getElementById("mode");
  const state = document.getElementById("state");
  slider.max = D.steps.length - 1;
  function draw(t) {
    const s = D.steps[t];
    arm.setAttribute("points", s.arm.map(p => p[0] + "," + p[1]).join(" "));
    hand.setAttribute("cx", s.hand[0]);
    hand.setAttribute("cy", s.hand[1]);
    objs.forEach((p, k) => {
      if (p.shape) p.shape.remove();
      p.shape = objectShape(p.o, s.q[k], {fill: p.fill, stroke: "#333", "stroke-width": lw});
      p.g.appendChild(p.shape);
      p.g.setAttribute("data-q", s.q[k]);
    });
    segs.forEach((e, k) => e.setAttribute("visibility", k < t ? "visible" : "hidden"));
    let m = null;
    for (let k = t; k >= 0 && m === null; k--) m = D.steps[k].mode;   // the last mode that moved anything
    modeEl.textContent = m === null ? "-" : m;
    stepText.textContent = "step " + t + " / " + (D.steps.length - 1);
    // what was drawn, read back from the drawing itself
    state.dataset.step = String(t);
    state.dataset.handX = hand.getAttribute("cx");
    state.dataset.handY = hand.getAttribute("cy");
    state.dataset.objects = JSON.stringify(objs.map(p => Number(p.g.getAttribute("data-q"))));
    state.dataset.mode = modeEl.textContent;
  }
  slider.addEventListener("input", () => draw(Number(slider.value)));
  let timer = null;
  const play = document.getElementById("play");
  function stop() { clearInterval(timer); timer = null; play.textContent = "Play"; }
  play.addEventListener("click", () => {
    if (timer) { stop(); return; }
    if (Number(slider.value) >= D.steps.length - 1) slider.value = 0;
    play.textContent = "Pause";
    timer = setInterval(() => {
      const t = Number(slider.value) + 1;
      if (t > D.steps.length - 1) { stop(); return; }
      slider.value = t;
      slider.dispatchEvent(new Event("input"));
    }, Number(document.getElementById("speed").value));
  });
  const q = new URLSearchParams(location.search);
  draw(0);
  if (q.has("step")) {
    slider.value = Math.max(0, Math.min(D.steps.length - 1, parseInt(q.get("step"), 10) || 0));
    slider.dispatchEvent(new Event("input"));
  }
  if (q.get("play") === "1") play.click();
})();
</script>
</body></html>
"""
