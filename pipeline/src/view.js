// Draws one intersection's snapshot (from /events or /state.json) on a canvas: the
// lanelet map's lines when there is one, each agent's observed track, its K predicted
// futures and where it is now. Shared by the intersection's page and the overview.
const kiganColours = { car: '#ffb347', truck: '#ff6961', bus: '#f49ac2', motorcycle: '#77dd77',
  bicycle: '#aec6cf', tricycle: '#cfcfc4', pedestrian: '#fdfd96', unknown: '#ffffff' };
const kiganPhaseColours = { 'NS green': '#2e7d32', 'EW green': '#2e7d32', 'NS yellow': '#b59f00',
  'EW yellow': '#b59f00', 'all red': '#b71c1c' };
// How each kind of map line is stroked: [style, width, dashed].
const kiganMapStyles = { curbstone: ['#6d6d6d', 2, false], stop_line: ['#e0e0e0', 2.5, false],
  zebra_marking: ['#9a9a9a', 1.5, true], line_thin: ['#4a4a4a', 1, false],
  virtual: ['#2f2f2f', 0.8, true] };

function kiganDraw(canvas, s, map) {
  const ctx = canvas.getContext('2d');
  let [x0, y0, x1, y1] = s.extent;
  if (map && map.extent) {
    const m = map.extent;
    [x0, y0, x1, y1] = [Math.min(x0, m[0]), Math.min(y0, m[1]), Math.max(x1, m[2]), Math.max(y1, m[3])];
  }
  const pad = 12;
  const scale = Math.min((canvas.width - 2 * pad) / Math.max(x1 - x0, 1),
                         (canvas.height - 2 * pad) / Math.max(y1 - y0, 1));
  // World y grows north; the canvas's grows down.
  const px = (p) => [pad + (p[0] - x0) * scale, canvas.height - pad - (p[1] - y0) * scale];
  const line = (pts, style, width, dashed) => {
    if (pts.length < 2) return;
    ctx.strokeStyle = style; ctx.lineWidth = width; ctx.setLineDash(dashed ? [4, 4] : []);
    ctx.beginPath();
    pts.forEach((p, i) => { const [x, y] = px(p); if (i) ctx.lineTo(x, y); else ctx.moveTo(x, y); });
    ctx.stroke();
  };
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (map) {
    for (const l of map.lines) {
      const [style, width, dashed] = kiganMapStyles[l.kind] || ['#3a3a3a', 1, false];
      line(l.points, style, width, dashed);
    }
  }
  ctx.setLineDash([]);
  for (const a of s.agents) {
    line(Array.from(a.trail), '#888', 1.5, false);
    for (const f of a.futures) line(f, 'rgba(74,163,255,0.45)', 1, false);
  }
  for (const a of s.agents) {
    const [x, y] = px(a.trail[a.trail.length - 1]);
    ctx.fillStyle = kiganColours[a.class] || '#fff';
    ctx.beginPath(); ctx.arc(x, y, 3.5, 0, 2 * Math.PI); ctx.fill();
  }
}

// The map served at `base` (an origin, '' for this page's), or null without one.
async function kiganMap(base) {
  try {
    const m = await (await fetch(base + '/map.json')).json();
    return m.lines.length ? m : null;
  } catch (e) {
    return null;
  }
}
