//! Server-rendered SVG charts: bar chart, line chart, heatmap and the zone map.
//!
//! Each function returns a self-contained `<svg>` element (escaped text, presentation attributes
//! instead of `style=` so that the pages' Content-Security-Policy holds). The SVG has `role="img"`
//! (the zone map with links: `role="group"`) and a `<title>`; every page that shows one also shows
//! the numbers in a table or `<details>`.

use std::fmt::Write;

/// Escape text for XML/HTML content and attribute values.
pub fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

/// A "nice" tick step (1, 2 or 5 times a power of ten) so that about `n` ticks cover `max`.
pub fn nice_step(max: f64, n: usize) -> f64 {
    if !(max.is_finite()) || max <= 0.0 {
        return 1.0;
    }
    let raw = max / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let norm = raw / mag;
    let k = if norm <= 1.0 {
        1.0
    } else if norm <= 2.0 {
        2.0
    } else if norm <= 5.0 {
        5.0
    } else {
        10.0
    };
    k * mag
}

/// The axis maximum and step for data whose largest value is `max`.
fn axis(max: f64, n: usize) -> (f64, f64) {
    let step = nice_step(max, n);
    let top = ((max / step).ceil() * step).max(step);
    (top, step)
}

fn num(v: f64) -> String {
    // Short coordinates: one decimal is plenty for a 720-wide view box.
    let r = (v * 10.0).round() / 10.0;
    if r == r.trunc() {
        format!("{}", r as i64)
    } else {
        format!("{r:.1}")
    }
}

/// Format a tick value without noise (`0.25`, `1.5`, `120`).
pub fn tick_label(v: f64) -> String {
    if v.abs() >= 100.0 || v == v.trunc() {
        format!("{}", v.round() as i64)
    } else if (v * 10.0).round() == v * 10.0 {
        format!("{v:.1}")
    } else {
        format!("{v:.2}")
    }
}

const W: f64 = 720.0;
const H: f64 = 300.0;
const ML: f64 = 64.0;
const MR: f64 = 16.0;
const MT: f64 = 28.0;
const MB: f64 = 44.0;

fn open_svg(o: &mut String, id: &str, title: &str, h: f64) {
    let _ = write!(
        o,
        r#"<svg class="chart" id="{id}" viewBox="0 0 {w} {h}" role="img" aria-labelledby="{id}-title" xmlns="http://www.w3.org/2000/svg" font-family="system-ui, sans-serif" font-size="12"><title id="{id}-title">{t}</title>"#,
        id = esc(id),
        w = num(W),
        h = num(h),
        t = esc(title)
    );
}

/// Horizontal grid lines with y tick labels, and the y axis label.
fn y_axis(o: &mut String, top: f64, step: f64, y_label: &str, fmt: &dyn Fn(f64) -> String) {
    let plot_h = H - MT - MB;
    let mut v = 0.0;
    while v <= top + step * 1e-9 {
        let y = MT + plot_h - v / top * plot_h;
        let _ = write!(
            o,
            r##"<line class="grid" x1="{x1}" x2="{x2}" y1="{y}" y2="{y}" stroke="#d0d5dd" stroke-width="1"/>"##,
            x1 = num(ML),
            x2 = num(W - MR),
            y = num(y)
        );
        let _ = write!(
            o,
            r##"<text class="tick" x="{x}" y="{y}" text-anchor="end" dominant-baseline="middle" fill="#344054">{t}</text>"##,
            x = num(ML - 6.0),
            y = num(y),
            t = esc(&fmt(v))
        );
        v += step;
    }
    let _ = write!(
        o,
        r##"<text class="axis-label" x="{x}" y="{y}" fill="#344054">{t}</text>"##,
        x = num(4.0),
        y = num(MT - 12.0),
        t = esc(y_label)
    );
}

/// One bar of a bar chart. `back` draws a lighter bar behind (e.g. capacity behind sold).
#[derive(Debug, Clone)]
pub struct Bar {
    pub label: String,
    pub value: f64,
    pub back: Option<f64>,
    /// Tooltip text (the SVG `<title>` of the bar).
    pub title: String,
}

pub struct BarChart<'a> {
    pub id: &'a str,
    pub title: &'a str,
    pub y_label: &'a str,
    pub x_label: &'a str,
    pub bars: Vec<Bar>,
    pub y_fmt: &'a dyn Fn(f64) -> String,
    /// Legend entries: (front series, back series if any).
    pub legend: Option<(&'a str, &'a str)>,
}

/// A vertical bar chart: one `<rect class="bar">` per bar (plus `bar-back` rects when set).
pub fn bar_chart(c: &BarChart) -> String {
    let mut o = String::new();
    open_svg(&mut o, c.id, c.title, H);
    let max = c
        .bars
        .iter()
        .map(|b| b.value.max(b.back.unwrap_or(0.0)))
        .fold(0.0, f64::max);
    let (top, step) = axis(max, 5);
    y_axis(&mut o, top, step, c.y_label, c.y_fmt);
    let plot_w = W - ML - MR;
    let plot_h = H - MT - MB;
    let n = c.bars.len().max(1);
    let slot = plot_w / n as f64;
    let bw = (slot * 0.72).max(1.0);
    let label_every = if n > 16 {
        3
    } else if n > 8 {
        2
    } else {
        1
    };
    for (i, b) in c.bars.iter().enumerate() {
        let x = ML + slot * i as f64 + (slot - bw) / 2.0;
        if let Some(back) = b.back {
            let h = (back.max(0.0) / top * plot_h).max(0.0);
            let _ = write!(
                o,
                r##"<rect class="bar-back" x="{x}" y="{y}" width="{w}" height="{h}" fill="#c7d7fe"/>"##,
                x = num(x),
                y = num(MT + plot_h - h),
                w = num(bw),
                h = num(h)
            );
        }
        let h = (b.value.max(0.0) / top * plot_h).max(0.0);
        let _ = write!(
            o,
            r##"<rect class="bar" x="{x}" y="{y}" width="{w}" height="{h}" fill="#3538cd" data-label="{l}" data-value="{v}"><title>{t}</title></rect>"##,
            x = num(x),
            y = num(MT + plot_h - h),
            w = num(bw),
            h = num(h),
            l = esc(&b.label),
            v = b.value,
            t = esc(&b.title)
        );
        if i % label_every == 0 {
            let _ = write!(
                o,
                r##"<text class="tick" x="{x}" y="{y}" text-anchor="middle" fill="#344054">{t}</text>"##,
                x = num(x + bw / 2.0),
                y = num(H - MB + 16.0),
                t = esc(&b.label)
            );
        }
    }
    let _ = write!(
        o,
        r##"<line x1="{x1}" x2="{x2}" y1="{y}" y2="{y}" stroke="#344054" stroke-width="1"/>"##,
        x1 = num(ML),
        x2 = num(W - MR),
        y = num(MT + plot_h)
    );
    let _ = write!(
        o,
        r##"<text class="axis-label" x="{x}" y="{y}" text-anchor="middle" fill="#344054">{t}</text>"##,
        x = num(ML + plot_w / 2.0),
        y = num(H - 6.0),
        t = esc(c.x_label)
    );
    if let Some((front, back)) = c.legend {
        let lx = W - MR - 260.0;
        let _ = write!(
            o,
            r##"<rect x="{x}" y="6" width="12" height="12" fill="#3538cd"/><text x="{tx}" y="16" fill="#344054">{t}</text>"##,
            x = num(lx),
            tx = num(lx + 16.0),
            t = esc(front)
        );
        let _ = write!(
            o,
            r##"<rect x="{x}" y="6" width="12" height="12" fill="#c7d7fe"/><text x="{tx}" y="16" fill="#344054">{t}</text>"##,
            x = num(lx + 120.0),
            tx = num(lx + 136.0),
            t = esc(back)
        );
    }
    o.push_str("</svg>");
    o
}

/// A line of a line chart.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    /// Stroke colour (chosen for contrast on white).
    pub color: &'static str,
    /// Dashes help tell lines apart without colour.
    pub dashed: bool,
    pub points: Vec<(f64, f64)>,
}

pub struct LineChart<'a> {
    pub id: &'a str,
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub series: Vec<Series>,
    pub x_fmt: &'a dyn Fn(f64) -> String,
    pub y_fmt: &'a dyn Fn(f64) -> String,
    /// A marked point (x, y, label), e.g. the chosen price on a demand curve.
    pub marker: Option<(f64, f64, String)>,
    /// Fixed x range; default: the data's range.
    pub x_range: Option<(f64, f64)>,
}

/// A line chart: one `<polyline class="line">` per series, a legend, and an optional marker.
pub fn line_chart(c: &LineChart) -> String {
    let mut o = String::new();
    open_svg(&mut o, c.id, c.title, H);
    let pts = c.series.iter().flat_map(|s| s.points.iter());
    let (mut x0, mut x1, mut ymax) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64);
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        ymax = ymax.max(y);
    }
    if let Some((mx, my, _)) = &c.marker {
        x0 = x0.min(*mx);
        x1 = x1.max(*mx);
        ymax = ymax.max(*my);
    }
    if let Some((a, b)) = c.x_range {
        x0 = a;
        x1 = b;
    }
    if !x0.is_finite() || !x1.is_finite() || x1 <= x0 {
        x0 = 0.0;
        x1 = 1.0;
    }
    let (top, step) = axis(ymax, 5);
    y_axis(&mut o, top, step, c.y_label, c.y_fmt);
    let plot_w = W - ML - MR;
    let plot_h = H - MT - MB;
    let sx = |x: f64| ML + (x - x0) / (x1 - x0) * plot_w;
    let sy = |y: f64| MT + plot_h - y / top * plot_h;
    // x ticks
    let xstep = nice_step(x1 - x0, 6);
    let mut v = (x0 / xstep).ceil() * xstep;
    while v <= x1 + xstep * 1e-9 {
        let _ = write!(
            o,
            r##"<text class="tick" x="{x}" y="{y}" text-anchor="middle" fill="#344054">{t}</text>"##,
            x = num(sx(v)),
            y = num(H - MB + 16.0),
            t = esc(&(c.x_fmt)(v))
        );
        v += xstep;
    }
    let _ = write!(
        o,
        r##"<line x1="{x1}" x2="{x2}" y1="{y}" y2="{y}" stroke="#344054" stroke-width="1"/>"##,
        x1 = num(ML),
        x2 = num(W - MR),
        y = num(MT + plot_h)
    );
    let _ = write!(
        o,
        r##"<text class="axis-label" x="{x}" y="{y}" text-anchor="middle" fill="#344054">{t}</text>"##,
        x = num(ML + plot_w / 2.0),
        y = num(H - 6.0),
        t = esc(c.x_label)
    );
    for (i, s) in c.series.iter().enumerate() {
        let points: Vec<String> = s
            .points
            .iter()
            .map(|&(x, y)| format!("{},{}", num(sx(x)), num(sy(y))))
            .collect();
        let dash = if s.dashed {
            r#" stroke-dasharray="6 4""#
        } else {
            ""
        };
        let _ = write!(
            o,
            r#"<polyline class="line" data-series="{n}" fill="none" stroke="{c}" stroke-width="2.5"{dash} points="{p}"><title>{n}</title></polyline>"#,
            n = esc(&s.name),
            c = s.color,
            p = points.join(" ")
        );
        if s.points.len() <= 32 {
            for &(x, y) in &s.points {
                let _ = write!(
                    o,
                    r#"<circle cx="{x}" cy="{y}" r="3" fill="{c}"><title>{n}: {xv} → {yv}</title></circle>"#,
                    x = num(sx(x)),
                    y = num(sy(y)),
                    c = s.color,
                    n = esc(&s.name),
                    xv = esc(&(c.x_fmt)(x)),
                    yv = esc(&(c.y_fmt)(y))
                );
            }
        }
        // legend
        let ly = 14.0 + 16.0 * i as f64;
        let lx = W - MR - 230.0;
        let _ = write!(
            o,
            r##"<line x1="{a}" x2="{b}" y1="{y}" y2="{y}" stroke="{c}" stroke-width="3"{dash}/><text x="{t}" y="{ty}" fill="#344054">{n}</text>"##,
            a = num(lx),
            b = num(lx + 22.0),
            y = num(ly),
            c = s.color,
            t = num(lx + 28.0),
            ty = num(ly + 4.0),
            n = esc(&s.name)
        );
    }
    if let Some((mx, my, label)) = &c.marker {
        let _ = write!(
            o,
            r##"<g class="marker"><circle cx="{x}" cy="{y}" r="7" fill="none" stroke="#b42318" stroke-width="3"/><text x="{tx}" y="{ty}" fill="#b42318" font-weight="700">{l}</text></g>"##,
            x = num(sx(*mx)),
            y = num(sy(*my)),
            tx = num((sx(*mx) + 10.0).min(W - MR - 150.0)),
            ty = num((sy(*my) - 10.0).max(MT + 10.0)),
            l = esc(label)
        );
    }
    o.push_str("</svg>");
    o
}

/// A colour on a perceptually ordered light-yellow -> dark-blue ramp for t in [0, 1].
pub fn ramp(t: f64) -> String {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    // Stops (approximately viridis reversed, light = low).
    const STOPS: [(f64, f64, f64); 5] = [
        (253.0, 231.0, 37.0),
        (94.0, 201.0, 98.0),
        (33.0, 145.0, 140.0),
        (59.0, 82.0, 139.0),
        (68.0, 1.0, 84.0),
    ];
    let f = t * (STOPS.len() - 1) as f64;
    let i = (f.floor() as usize).min(STOPS.len() - 2);
    let u = f - i as f64;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    let c = |x: f64, y: f64| (x + (y - x) * u).round() as u8;
    format!("#{:02x}{:02x}{:02x}", c(a.0, b.0), c(a.1, b.1), c(a.2, b.2))
}

/// WCAG relative luminance of a `#rrggbb` colour.
pub fn luminance(hex: &str) -> f64 {
    let h = hex.trim_start_matches('#');
    let ch = |i: usize| {
        let v = u8::from_str_radix(h.get(i..i + 2).unwrap_or("00"), 16).unwrap_or(0) as f64 / 255.0;
        if v <= 0.03928 {
            v / 12.92
        } else {
            ((v + 0.055) / 1.055).powf(2.4)
        }
    };
    0.2126 * ch(0) + 0.7152 * ch(2) + 0.0722 * ch(4)
}

/// Contrast ratio of two colours.
pub fn contrast(a: &str, b: &str) -> f64 {
    let (la, lb) = (luminance(a), luminance(b));
    (la.max(lb) + 0.05) / (la.min(lb) + 0.05)
}

/// True when white text reads better than black on `ramp(t)`.
pub fn ramp_is_dark(t: f64) -> bool {
    let bg = ramp(t);
    contrast(&bg, "#ffffff") > contrast(&bg, "#000000")
}

pub struct Heatmap<'a> {
    pub id: &'a str,
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub xs: Vec<f64>,
    pub ys: Vec<f64>,
    /// `z[yi][xi]`; non-finite values are drawn grey ("infeasible").
    pub z: Vec<Vec<f64>>,
    /// The chosen cell (xi, yi), outlined.
    pub mark: Option<(usize, usize)>,
    pub x_fmt: &'a dyn Fn(f64) -> String,
    pub y_fmt: &'a dyn Fn(f64) -> String,
    pub z_fmt: &'a dyn Fn(f64) -> String,
}

/// A heatmap: one `<rect class="cell">` per (x, y); the marked cell has class `cell chosen`.
pub fn heatmap(c: &Heatmap) -> String {
    let mut o = String::new();
    let h = 360.0;
    open_svg(&mut o, c.id, c.title, h);
    let (nx, ny) = (c.xs.len().max(1), c.ys.len().max(1));
    let (ml, mt, mr, mb) = (64.0, 16.0, 110.0, 44.0);
    let pw = W - ml - mr;
    let ph = h - mt - mb;
    let cw = pw / nx as f64;
    let ch = ph / ny as f64;
    let vals = c.z.iter().flatten().copied().filter(|v| v.is_finite());
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in vals {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        lo = 0.0;
        hi = 1.0;
    }
    let span = if hi > lo { hi - lo } else { 1.0 };
    for (yi, row) in c.z.iter().enumerate().take(ny) {
        for (xi, &v) in row.iter().enumerate().take(nx) {
            let x = ml + cw * xi as f64;
            // y grows upwards: the first y value at the bottom.
            let y = mt + ph - ch * (yi + 1) as f64;
            let fill = if v.is_finite() {
                ramp((v - lo) / span)
            } else {
                "#98a2b3".to_string()
            };
            let chosen = c.mark == Some((xi, yi));
            let _ = write!(
                o,
                r#"<rect class="cell{cls}" x="{x}" y="{y}" width="{w}" height="{h}" fill="{f}"><title>{xl} {xv}, {yl} {yv}: {zv}</title></rect>"#,
                cls = if chosen { " chosen" } else { "" },
                x = num(x),
                y = num(y),
                w = num(cw + 0.5),
                h = num(ch + 0.5),
                f = fill,
                xl = esc(c.x_label),
                xv = esc(&(c.x_fmt)(c.xs.get(xi).copied().unwrap_or(0.0))),
                yl = esc(c.y_label),
                yv = esc(&(c.y_fmt)(c.ys.get(yi).copied().unwrap_or(0.0))),
                zv = if v.is_finite() {
                    esc(&(c.z_fmt)(v))
                } else {
                    "infeasible".into()
                }
            );
        }
    }
    if let Some((xi, yi)) = c.mark {
        if xi < nx && yi < ny {
            let x = ml + cw * xi as f64;
            let y = mt + ph - ch * (yi + 1) as f64;
            let _ = write!(
                o,
                r##"<rect class="mark" x="{x}" y="{y}" width="{w}" height="{h}" fill="none" stroke="#d92d20" stroke-width="3"/>"##,
                x = num(x + 1.5),
                y = num(y + 1.5),
                w = num((cw - 3.0).max(1.0)),
                h = num((ch - 3.0).max(1.0))
            );
            let _ = write!(
                o,
                r##"<circle class="mark" cx="{x}" cy="{y}" r="4" fill="#ffffff" stroke="#d92d20" stroke-width="2"/>"##,
                x = num(x + cw / 2.0),
                y = num(y + ch / 2.0)
            );
        }
    }
    let xe = if nx > 12 { nx.div_ceil(8) } else { 1 };
    for (i, xv) in c.xs.iter().enumerate() {
        if i % xe == 0 || i == nx - 1 {
            let _ = write!(
                o,
                r##"<text class="tick" x="{x}" y="{y}" text-anchor="middle" fill="#344054">{t}</text>"##,
                x = num(ml + cw * (i as f64 + 0.5)),
                y = num(h - mb + 16.0),
                t = esc(&(c.x_fmt)(*xv))
            );
        }
    }
    let ye = if ny > 12 { ny.div_ceil(8) } else { 1 };
    for (i, yv) in c.ys.iter().enumerate() {
        if i % ye == 0 || i == ny - 1 {
            let _ = write!(
                o,
                r##"<text class="tick" x="{x}" y="{y}" text-anchor="end" dominant-baseline="middle" fill="#344054">{t}</text>"##,
                x = num(ml - 6.0),
                y = num(mt + ph - ch * (i as f64 + 0.5)),
                t = esc(&(c.y_fmt)(*yv))
            );
        }
    }
    let _ = write!(
        o,
        r##"<text class="axis-label" x="{x}" y="{y}" text-anchor="middle" fill="#344054">{t}</text>"##,
        x = num(ml + pw / 2.0),
        y = num(h - 6.0),
        t = esc(c.x_label)
    );
    let _ = write!(
        o,
        r##"<text class="axis-label" x="14" y="{y}" text-anchor="middle" fill="#344054" transform="rotate(-90 14 {y})">{t}</text>"##,
        y = num(mt + ph / 2.0),
        t = esc(c.y_label)
    );
    // colour legend
    let lx = W - mr + 24.0;
    for k in 0..10 {
        let t = 1.0 - k as f64 / 9.0;
        let _ = write!(
            o,
            r#"<rect x="{x}" y="{y}" width="18" height="{h}" fill="{f}"/>"#,
            x = num(lx),
            y = num(mt + ph * k as f64 / 10.0),
            h = num(ph / 10.0 + 0.5),
            f = ramp(t)
        );
    }
    let _ = write!(
        o,
        r##"<text x="{x}" y="{y}" fill="#344054" dominant-baseline="hanging">{t}</text>"##,
        x = num(lx + 24.0),
        y = num(mt),
        t = esc(&(c.z_fmt)(hi))
    );
    let _ = write!(
        o,
        r##"<text x="{x}" y="{y}" fill="#344054">{t}</text>"##,
        x = num(lx + 24.0),
        y = num(mt + ph),
        t = esc(&(c.z_fmt)(lo))
    );
    o.push_str("</svg>");
    o
}

/// One zone on the zone map.
#[derive(Debug, Clone)]
pub struct MapCell {
    pub row: i32,
    pub col: i32,
    pub code: String,
    pub name: String,
    /// Second line, e.g. "$4.50" or "Sold out".
    pub label: String,
    pub fill: String,
    pub dark: bool,
    pub href: Option<String>,
}

/// The city's zones as a grid of squares (by `grid_row` / `grid_col`), each a link when `href` is set.
///
/// A map with links is a `role="group"` named by its title, not `role="img"`: an image's children
/// are presentational, so links inside one would be hidden from assistive technology and could
/// not be reached as links (axe's `nested-interactive`). Each link keeps its own name and focus.
pub fn zone_map(id: &str, title: &str, cells: &[MapCell]) -> String {
    let mut o = String::new();
    let (mut r0, mut r1, mut c0, mut c1) = (i32::MAX, i32::MIN, i32::MAX, i32::MIN);
    for c in cells {
        r0 = r0.min(c.row);
        r1 = r1.max(c.row);
        c0 = c0.min(c.col);
        c1 = c1.max(c.col);
    }
    if cells.is_empty() {
        (r0, r1, c0, c1) = (0, 0, 0, 0);
    }
    let cols = (c1 - c0 + 1) as f64;
    let rows = (r1 - r0 + 1) as f64;
    let size = 120.0;
    let gap = 8.0;
    let w = cols * (size + gap) + gap;
    let h = rows * (size + gap) + gap;
    let _ = write!(
        o,
        r#"<svg class="zone-map" id="{id}" viewBox="0 0 {w} {h}" role="{role}" aria-labelledby="{id}-title" xmlns="http://www.w3.org/2000/svg" font-family="system-ui, sans-serif"><title id="{id}-title">{t}</title>"#,
        id = esc(id),
        role = if cells.iter().any(|c| c.href.is_some()) {
            "group"
        } else {
            "img"
        },
        w = num(w),
        h = num(h),
        t = esc(title)
    );
    for c in cells {
        let x = gap + (c.col - c0) as f64 * (size + gap);
        let y = gap + (c.row - r0) as f64 * (size + gap);
        let text = if c.dark { "#ffffff" } else { "#000000" };
        // The zone's full name and label: the link's name (its `<title>`, which also is the
        // tooltip), else the square's tooltip. Not an `aria-label`: that would hide the visible
        // text from the name (axe: label-content-name-mismatch).
        let tip = format!(
            "<title>{} {}: {}</title>",
            esc(&c.code),
            esc(&c.name),
            esc(&c.label)
        );
        if let Some(href) = &c.href {
            let _ = write!(o, r#"<a class="zone-link" href="{h}">{tip}"#, h = esc(href));
        }
        let _ = write!(
            o,
            r##"<rect class="zone" data-zone="{code}" x="{x}" y="{y}" width="{s}" height="{s}" rx="10" fill="{f}" stroke="#475467" stroke-width="1">{t}</rect>"##,
            code = esc(&c.code),
            x = num(x),
            y = num(y),
            s = num(size),
            f = esc(&c.fill),
            t = if c.href.is_some() { "" } else { tip.as_str() }
        );
        let _ = write!(
            o,
            r#"<text x="{x}" y="{y}" text-anchor="middle" fill="{tc}" font-size="24" font-weight="700">{code}</text>"#,
            x = num(x + size / 2.0),
            y = num(y + 42.0),
            tc = text,
            code = esc(&c.code)
        );
        let name: String = c.name.chars().take(13).collect();
        let _ = write!(
            o,
            r#"<text x="{x}" y="{y}" text-anchor="middle" fill="{tc}" font-size="15">{n}</text>"#,
            x = num(x + size / 2.0),
            y = num(y + 66.0),
            tc = text,
            n = esc(&name)
        );
        let _ = write!(
            o,
            r#"<text x="{x}" y="{y}" text-anchor="middle" fill="{tc}" font-size="20" font-weight="700">{l}</text>"#,
            x = num(x + size / 2.0),
            y = num(y + 98.0),
            tc = text,
            l = esc(&c.label)
        );
        if c.href.is_some() {
            o.push_str("</a>");
        }
    }
    o.push_str("</svg>");
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dollars(v: f64) -> String {
        format!("${v:.2}")
    }

    #[test]
    fn escapes_markup() {
        assert_eq!(
            esc(r#"<a href="x">'&'</a>"#),
            "&lt;a href=&quot;x&quot;&gt;&#39;&amp;&#39;&lt;/a&gt;"
        );
    }

    #[test]
    fn nice_steps() {
        assert_eq!(nice_step(10.0, 5), 2.0);
        assert_eq!(nice_step(7.3, 5), 2.0);
        assert_eq!(nice_step(0.9, 5), 0.2);
        assert_eq!(nice_step(460.0, 5), 100.0);
        assert_eq!(nice_step(0.0, 5), 1.0);
        assert_eq!(axis(460.0, 5), (500.0, 100.0));
    }

    #[test]
    fn bar_chart_draws_one_rect_per_bar() {
        let bars: Vec<Bar> = (0..24)
            .map(|h| Bar {
                label: format!("{h:02}"),
                value: h as f64 * 0.25,
                back: None,
                title: format!("{h:02}:00 <x>"),
            })
            .collect();
        let svg = bar_chart(&BarChart {
            id: "price",
            title: "Price per hour",
            y_label: "USD",
            x_label: "hour",
            bars,
            y_fmt: &dollars,
            legend: None,
        });
        assert!(svg.starts_with("<svg") && svg.ends_with("</svg>"));
        assert_eq!(svg.matches(r#"<rect class="bar" "#).count(), 24);
        assert!(svg.contains("&lt;x&gt;"), "titles are escaped");
        assert!(!svg.contains("style="), "no inline styles (CSP)");
        assert!(!svg.contains("NaN") && !svg.contains("inf"));
        // The tallest bar reaches the top of the axis (5.75 -> axis 6).
        assert!(svg.contains(r#">$6.00</text>"#), "{svg}");
    }

    #[test]
    fn bar_chart_with_back_series_and_empty_data() {
        let bars = vec![Bar {
            label: "08".into(),
            value: 3.0,
            back: Some(10.0),
            title: "3 of 10".into(),
        }];
        let svg = bar_chart(&BarChart {
            id: "s",
            title: "Sold",
            y_label: "passes",
            x_label: "hour",
            bars,
            y_fmt: &tick_label,
            legend: Some(("sold", "capacity")),
        });
        assert_eq!(svg.matches(r#"class="bar-back""#).count(), 1);
        let empty = bar_chart(&BarChart {
            id: "e",
            title: "Empty",
            y_label: "",
            x_label: "",
            bars: vec![],
            y_fmt: &tick_label,
            legend: None,
        });
        assert!(!empty.contains("NaN"));
    }

    #[test]
    fn line_chart_has_series_and_marker() {
        let s = Series {
            name: "share buying".into(),
            color: "#3538cd",
            dashed: false,
            points: (0..=10)
                .map(|i| (i as f64, 1.0 - i as f64 / 10.0))
                .collect(),
        };
        let svg = line_chart(&LineChart {
            id: "d",
            title: "Demand",
            x_label: "price",
            y_label: "share",
            series: vec![s],
            x_fmt: &dollars,
            y_fmt: &tick_label,
            marker: Some((4.0, 0.6, "chosen $4.00".into())),
            x_range: None,
        });
        assert_eq!(svg.matches(r#"<polyline class="line""#).count(), 1);
        assert!(svg.contains(r#"<g class="marker">"#));
        assert!(!svg.contains("NaN"));
    }

    #[test]
    fn heatmap_marks_the_chosen_cell() {
        let xs = vec![0.1, 0.2, 0.3];
        let ys = vec![0.5, 1.0];
        let z = vec![vec![1.0, 2.0, f64::NAN], vec![3.0, 4.0, 5.0]];
        let svg = heatmap(&Heatmap {
            id: "h",
            title: "Benefit",
            x_label: "gamma",
            y_label: "tau",
            xs,
            ys,
            z,
            mark: Some((1, 1)),
            x_fmt: &tick_label,
            y_fmt: &tick_label,
            z_fmt: &tick_label,
        });
        assert_eq!(svg.matches(r#"<rect class="cell"#).count(), 6);
        assert_eq!(svg.matches(r#"class="cell chosen""#).count(), 1);
        assert!(svg.contains("infeasible"));
        assert!(!svg.contains("NaN"));
    }

    #[test]
    fn map_text_has_enough_contrast_on_every_ramp_colour() {
        for i in 0..=100 {
            let t = i as f64 / 100.0;
            let bg = ramp(t);
            let text = if ramp_is_dark(t) {
                "#ffffff"
            } else {
                "#000000"
            };
            assert!(
                contrast(&bg, text) >= 4.5,
                "t={t} bg={bg} text={text} contrast={}",
                contrast(&bg, text)
            );
        }
        assert!((contrast("#ffffff", "#000000") - 21.0).abs() < 1e-9);
    }

    #[test]
    fn ramp_ends() {
        assert_eq!(ramp(0.0), "#fde725");
        assert_eq!(ramp(1.0), "#440154");
        assert_eq!(ramp(f64::NAN), "#fde725");
    }

    #[test]
    fn zone_map_places_cells_on_the_grid() {
        let cells: Vec<MapCell> = (0..4)
            .map(|i| MapCell {
                row: i / 2,
                col: i % 2,
                code: format!("Z{i}"),
                name: "North & co".into(),
                label: "$1.00".into(),
                fill: "#fff".into(),
                dark: false,
                href: Some(format!("/zones/Z{i}")),
            })
            .collect();
        let svg = zone_map("m", "Zones", &cells);
        assert_eq!(svg.matches(r#"<rect class="zone""#).count(), 4);
        assert_eq!(svg.matches("<a class=\"zone-link\"").count(), 4);
        assert!(svg.contains("North &amp; co"));
        assert!(svg.contains(r#"viewBox="0 0 264 264""#), "{svg}");
        // Links inside an image would be presentational (axe: nested-interactive): a named group.
        assert!(
            svg.starts_with("<svg")
                && svg[..svg.find('>').unwrap()]
                    .contains(r#"role="group" aria-labelledby="m-title""#),
            "{svg}"
        );
        assert!(!svg.contains(r#"role="img""#), "{svg}");
        // Each link is named by its title (code, full name, label), which contains its visible text.
        assert!(
            svg.contains(r#"<a class="zone-link" href="/zones/Z1"><title>Z1 North &amp; co: $1.00</title><rect"#),
            "{svg}"
        );
        assert!(!svg.contains("aria-label="), "{svg}");
        // Without links (nothing on sale) the map stays an image.
        let plain: Vec<MapCell> = cells
            .into_iter()
            .map(|c| MapCell { href: None, ..c })
            .collect();
        let svg = zone_map("m", "Zones", &plain);
        assert!(
            svg.contains(r#"role="img" aria-labelledby="m-title""#),
            "{svg}"
        );
        assert_eq!(
            svg.matches("<title>Z").count(),
            4,
            "each square keeps its tooltip"
        );
        assert_eq!(svg.matches("<a ").count(), 0);
    }
}
