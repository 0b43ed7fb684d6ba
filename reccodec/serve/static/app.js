// The peer's page: polls the peer's JSON API once a second and draws the map from above.
// Everything shown comes from /status, /map, /robots and /query; names are set as text only.
(function () {
  "use strict";

  var KEY = "reccodec-token";
  var POLL_MS = 1000;
  var MAX_ROWS = 20000; // map rows kept in the page; older ones are thinned beyond that
  var PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2", "#bcbd22"];

  // The token arrives once in the address (/?token=…); it is kept for this tab and sent as a
  // header, and the address bar loses it.
  var token = null;
  (function takeToken() {
    var url = new URL(window.location.href);
    var given = url.searchParams.get("token");
    if (given !== null) {
      token = given;
      url.searchParams.delete("token");
      history.replaceState(null, "", url.pathname + url.search + url.hash);
    }
    try {
      if (given !== null) sessionStorage.setItem(KEY, given);
      else token = sessionStorage.getItem(KEY);
      sessionStorage.removeItem("reccodec-retried");
    } catch (e) { /* no storage: the token lives in this page only */ }
  })();

  function $(id) { return document.getElementById(id); }

  function el(tag, text, cls) {
    var e = document.createElement(tag);
    if (text !== undefined && text !== null) e.textContent = String(text);
    if (cls) e.className = cls;
    return e;
  }

  async function api(path) {
    var headers = {};
    if (token) headers.Authorization = "Bearer " + token;
    var r = await fetch(path, { headers: headers, cache: "no-store", credentials: "omit" });
    var body = {};
    try { body = await r.json(); } catch (e) { /* not JSON */ }
    if (!r.ok) {
      var err = new Error(body.error || ("HTTP " + r.status));
      err.status = r.status;
      throw err;
    }
    return body;
  }

  // ------------------------------------------------------------------ state
  var rows = [];        // /map rows in record order: {record, index, sender, x, y, timestamp, codec}
  var next = 0;         // the next /map?since=
  var refetch = false;  // a header-only frame gained its payload: read the map again
  var lastFrames = -1, lastRecords = -1;
  var status = null, robots = [], recent = [], serverNow = 0;
  var colours = {}, nColours = 0;
  var selected = null;  // {index, results}
  var view = null;      // the map's last projection, for clicks
  var pendingSearch = null;

  function colourOf(name) {
    if (name === null || name === undefined) return "#8a949c";
    if (!(name in colours)) colours[name] = PALETTE[nColours++ % PALETTE.length];
    return colours[name];
  }

  function plural(n, one, many) { return n + " " + (n === 1 ? one : many); }

  function fmtBytes(b) {
    var units = ["B", "kB", "MB", "GB", "TB"], i = 0;
    while (b >= 1000 && i < units.length - 1) { b /= 1000; i++; }
    return (i ? b.toFixed(b < 10 ? 1 : 0) : b) + " " + units[i];
  }

  function ago(t) {
    var s = Math.max(0, serverNow - t);
    if (s < 60) return Math.round(s) + " s ago";
    if (s < 3600) return Math.round(s / 60) + " min ago";
    if (s < 86400) return (s / 3600).toFixed(1) + " h ago";
    return (s / 86400).toFixed(1) + " d ago";
  }

  function clock(t) {
    var d = new Date(t * 1000);
    return [d.getHours(), d.getMinutes(), d.getSeconds()].map(function (v) { return String(v).padStart(2, "0"); }).join(":");
  }

  // ------------------------------------------------------------------ polling
  async function poll() {
    try {
      if (refetch) { rows = []; next = 0; refetch = false; }
      var got = await Promise.all([api("/status"), api("/map?since=" + next), api("/robots")]);
      var st = got[0], m = got[1], rb = got[2];
      if (m.since === next) {
        rows = rows.concat(m.rows);
        next = m.next;
        if (rows.length > MAX_ROWS) rows = rows.filter(function (r, i) { return i % 2 === 0 || i === rows.length - 1; });
      }
      // the same records but more whole frames: a header-only record gained its payload
      if (lastRecords === m.total && lastFrames >= 0 && m.frames !== lastFrames) refetch = true;
      lastRecords = m.total; lastFrames = m.frames;
      status = st; robots = rb.robots; recent = rb.recent; serverNow = rb.now;
      render();
      live(true, "live · " + clock(serverNow));
      if (pendingSearch !== null) { search(pendingSearch); pendingSearch = null; }
    } catch (e) {
      live(false, e.status === 401 ? "token refused: open this page as /?token=…" : "offline: " + e.message);
    }
    setTimeout(poll, POLL_MS);
  }

  function live(ok, text) {
    var e = $("live");
    e.className = ok ? "ok" : "bad";
    e.textContent = text;
  }

  // ------------------------------------------------------------------ rendering
  function render() {
    $("frames").textContent = status.frames + " frames";
    $("headers-only").textContent = status.headers_only + " header-only";
    $("searchable").textContent = status.searchable + " searchable";
    $("robots-count").textContent = plural(robots.length, "robot", "robots");
    $("bytes").textContent = fmtBytes(status.bytes);
    $("model").textContent = status.model ? status.model.id : "no model yet";
    robots.forEach(function (r) { colourOf(r.name); });
    renderRobots();
    renderRecent();
    draw();
  }

  function renderRobots() {
    var tb = $("robots").tBodies[0];
    tb.replaceChildren();
    if (!robots.length) {
      var tr = el("tr"), td = el("td", "no uploads since the peer started", "empty");
      td.colSpan = 5;
      tr.appendChild(td);
      tb.appendChild(tr);
      return;
    }
    robots.slice().sort(function (a, b) { return b.last_contact - a.last_contact; }).forEach(function (r) {
      var tr = el("tr");
      var sw = el("span", null, "swatch");
      sw.style.background = colourOf(r.name);
      var td0 = el("td");
      td0.appendChild(sw);
      tr.appendChild(td0);
      var name = el("td", r.name);
      name.title = (r.address || "") + " · " + r.uploads + " uploads, " + r.duplicates + " duplicates, " +
        r.refused + " refused, " + fmtBytes(r.bytes);
      tr.appendChild(name);
      tr.appendChild(el("td", r.frames, "num"));
      tr.appendChild(el("td", r.headers_only, "num"));
      tr.appendChild(el("td", ago(r.last_contact), "num"));
      tb.appendChild(tr);
    });
  }

  function renderRecent() {
    var ol = $("recent");
    ol.replaceChildren();
    if (!recent.length) { ol.appendChild(el("li", "nothing yet", "empty")); return; }
    recent.slice(0, 12).forEach(function (u) {
      var li = el("li");
      li.appendChild(el("span", clock(u.time), "when"));
      var who = el("span", u.sender, "who");
      who.style.color = colourOf(u.sender);
      li.appendChild(who);
      var what;
      if (u.outcome === "frame") what = "frame " + u.index;
      else if (u.outcome === "header") what = "header only " + u.hash.slice(0, 8);
      else if (u.outcome === "duplicate") what = u.index !== null ? "duplicate of frame " + u.index : "duplicate header";
      else what = "refused" + (u.status ? " (" + u.status + ")" : "");
      li.appendChild(el("span", what, u.outcome === "refused" ? "refused" : ""));
      ol.appendChild(li);
    });
  }

  function niceStep(raw) {
    var p = Math.pow(10, Math.floor(Math.log10(raw))), f = raw / p;
    return (f < 1.5 ? 1 : f < 3.5 ? 2 : f < 7.5 ? 5 : 10) * p;
  }

  function draw() {
    var c = $("map"), dpr = window.devicePixelRatio || 1;
    var w = c.clientWidth, h = c.clientHeight;
    if (c.width !== Math.round(w * dpr) || c.height !== Math.round(h * dpr)) {
      c.width = Math.round(w * dpr);
      c.height = Math.round(h * dpr);
    }
    var g = c.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.fillStyle = "#fbfbf8";
    g.fillRect(0, 0, w, h);
    var pts = rows.filter(function (r) { return r.x !== null && r.y !== null; });
    var unposed = rows.length - pts.length;
    $("map-note").textContent = plural(rows.length, "frame", "frames") + " drawn" +
      (unposed ? ", " + unposed + " without a pose" : "") + " · click a frame to search";
    if (!pts.length) {
      g.fillStyle = "#8a949c";
      g.font = "15px system-ui, sans-serif";
      g.textAlign = "center";
      g.fillText(rows.length ? "no frame carries a pose" : "no frames yet", w / 2, h / 2);
      c.dataset.drawnPoints = "0";
      boxOf(c);
      view = null;
      return;
    }
    var minx = Infinity, maxx = -Infinity, miny = Infinity, maxy = -Infinity;
    pts.forEach(function (r) {
      if (r.x < minx) minx = r.x; if (r.x > maxx) maxx = r.x;
      if (r.y < miny) miny = r.y; if (r.y > maxy) maxy = r.y;
    });
    var pad = 36, cx = (minx + maxx) / 2, cy = (miny + maxy) / 2;
    var scale = Math.min((w - 2 * pad) / Math.max(maxx - minx, 10), (h - 2 * pad) / Math.max(maxy - miny, 10));
    function sx(x) { return w / 2 + (x - cx) * scale; }
    function sy(y) { return h / 2 - (y - cy) * scale; }
    view = { sx: sx, sy: sy, pts: pts };

    // grid, every "nice" number of metres about 80 px apart
    var step = niceStep(80 / scale);
    g.strokeStyle = "#e6e8e3";
    g.lineWidth = 1;
    g.fillStyle = "#9aa3ab";
    g.font = "11px system-ui, sans-serif";
    g.textAlign = "left";
    var x0 = cx - w / 2 / scale, x1 = cx + w / 2 / scale, y0 = cy - h / 2 / scale, y1 = cy + h / 2 / scale;
    for (var gx = Math.ceil(x0 / step) * step; gx <= x1; gx += step) {
      g.beginPath(); g.moveTo(Math.round(sx(gx)) + 0.5, 0); g.lineTo(Math.round(sx(gx)) + 0.5, h); g.stroke();
      g.fillText(+gx.toFixed(6) + " m", sx(gx) + 3, h - 5);
    }
    for (var gy = Math.ceil(y0 / step) * step; gy <= y1; gy += step) {
      g.beginPath(); g.moveTo(0, Math.round(sy(gy)) + 0.5); g.lineTo(w, Math.round(sy(gy)) + 0.5); g.stroke();
      g.fillText(+gy.toFixed(6) + " m", 4, sy(gy) - 3);
    }

    // trajectories, one per robot, in upload order
    var byRobot = {}, order = [];
    pts.forEach(function (r) {
      var k = r.sender === null ? "" : r.sender;
      if (!(k in byRobot)) { byRobot[k] = []; order.push(k); }
      byRobot[k].push(r);
    });
    order.forEach(function (k) {
      var list = byRobot[k], col = colourOf(k === "" ? null : k);
      g.strokeStyle = col;
      g.lineWidth = 2;
      g.lineJoin = "round";
      g.beginPath();
      list.forEach(function (r, i) { if (i) g.lineTo(sx(r.x), sy(r.y)); else g.moveTo(sx(r.x), sy(r.y)); });
      g.stroke();
      list.forEach(function (r) {
        g.beginPath();
        g.arc(sx(r.x), sy(r.y), 3.5, 0, 2 * Math.PI);
        if (r.index === null) { g.fillStyle = "#fbfbf8"; g.fill(); g.strokeStyle = col; g.lineWidth = 1.5; g.stroke(); }
        else { g.fillStyle = col; g.fill(); }
      });
      var last = list[list.length - 1];  // where the robot is now
      g.beginPath();
      g.arc(sx(last.x), sy(last.y), 7, 0, 2 * Math.PI);
      g.fillStyle = col; g.fill();
      g.strokeStyle = "#fff"; g.lineWidth = 2; g.stroke();
      g.fillStyle = "#1d232a";
      g.font = "12px system-ui, sans-serif";
      var label = k === "" ? "before the peer started" : k, lx = sx(last.x);
      var right = lx + 10 + g.measureText(label).width > w - 4;  // no room on the right: label on the left
      g.textAlign = right ? "right" : "left";
      g.fillText(label, right ? lx - 10 : lx + 10, Math.max(12, sy(last.y) - 8));
      g.textAlign = "left";
    });

    // the searched frame and its matches
    if (selected) {
      var q = pts.find(function (r) { return r.index === selected.index; });
      if (q) {
        selected.results.forEach(function (m) {
          if (!m.pose) return;
          var mx = sx(m.pose[3]), my = sy(m.pose[7]);
          g.setLineDash([5, 4]);
          g.strokeStyle = "#e07b00"; g.lineWidth = 1.5;
          g.beginPath(); g.moveTo(sx(q.x), sy(q.y)); g.lineTo(mx, my); g.stroke();
          g.setLineDash([]);
          g.beginPath(); g.arc(mx, my, 6, 0, 2 * Math.PI); g.strokeStyle = "#e07b00"; g.lineWidth = 2; g.stroke();
          g.fillStyle = "#a85a00";
          g.fillText("#" + m.rank, mx + 8, my + 4);
        });
        g.beginPath(); g.arc(sx(q.x), sy(q.y), 10, 0, 2 * Math.PI);
        g.strokeStyle = "#1d232a"; g.lineWidth = 2.5; g.stroke();
      }
    }

    // scale bar
    var bar = niceStep(120 / scale);
    g.fillStyle = "#1d232a"; g.fillRect(w - 20 - bar * scale, h - 18, bar * scale, 3);
    g.textAlign = "right";
    g.fillText(+bar.toFixed(6) + " m", w - 20, h - 24);
    g.textAlign = "left";
    c.dataset.drawnPoints = String(pts.length);
    boxOf(c);
  }

  // where the canvas lies on the page (CSS pixels: left, top, width, height), for screenshots
  function boxOf(c) {
    var r = c.getBoundingClientRect();
    c.dataset.box = [r.left + window.scrollX, r.top + window.scrollY, r.width, r.height].map(Math.round).join(",");
  }

  // ------------------------------------------------------------------ search
  function senderOfIndex(i) {
    for (var k = rows.length - 1; k >= 0; k--) if (rows[k].index === i) return rows[k].sender;
    return undefined;
  }

  async function search(i) {
    var k = parseInt($("search-k").value, 10) || 5;
    $("search-frame").value = i;
    $("search-note").textContent = "searching…";
    var tb = $("matches").tBodies[0];
    try {
      var q = await api("/query?frame=" + i + "&k=" + k);
      selected = { index: i, results: q.results };
      $("search-note").textContent = plural(q.results.length, "match", "matches") + " of frame " + i + " among " +
        q.database.frames + " searchable (" + q.search_ms.toFixed(1) + " ms)";
    } catch (e) {
      selected = { index: i, results: [] };
      $("search-note").textContent = e.message;
    }
    tb.replaceChildren();
    selected.results.forEach(function (m) {
      var tr = el("tr");
      var who = senderOfIndex(m.index);
      tr.appendChild(el("td", m.rank, "num"));
      tr.appendChild(el("td", m.index === null ? "header" : m.index, "num"));
      tr.appendChild(el("td", who === undefined || who === null ? "–" : who));
      tr.appendChild(el("td", m.name || "–"));
      tr.appendChild(el("td", m.score.toFixed(3), "num"));
      tr.appendChild(el("td", m.distance_m === null ? "–" : m.distance_m.toFixed(1) + " m", "num"));
      tr.appendChild(el("td", m.yaw_deg.toFixed(0) + "°", "num"));
      if (m.index !== null) tr.addEventListener("click", function () { search(m.index); });
      tb.appendChild(tr);
    });
    if (status) draw();
  }

  $("search-form").addEventListener("submit", function (ev) {
    ev.preventDefault();
    var i = parseInt($("search-frame").value, 10);
    if (i >= 0) search(i);
  });

  $("map").addEventListener("click", function (ev) {
    if (!view) return;
    var rect = ev.target.getBoundingClientRect(), px = ev.clientX - rect.left, py = ev.clientY - rect.top;
    var best = null, bestD = 12 * 12;
    view.pts.forEach(function (r) {
      if (r.index === null) return;
      var dx = view.sx(r.x) - px, dy = view.sy(r.y) - py, d = dx * dx + dy * dy;
      if (d < bestD) { bestD = d; best = r; }
    });
    if (best) search(best.index);
  });

  window.addEventListener("resize", function () { if (status) draw(); });

  // A search can be asked for in the address too (/#frame=12): it runs once the map is in.
  var asked = /frame=(\d+)/.exec(window.location.hash);
  pendingSearch = asked ? parseInt(asked[1], 10) : null;
  poll();
})();
