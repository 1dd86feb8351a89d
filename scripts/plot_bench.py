"""Throughput-vs-batch plot (SVG, no plotting library needed) from a JSON file:

{"title": "...", "x_label": "batch", "y_label": "graphs/s", "x": [1, 32, 256, 1024],
 "series": {"fast": [...], "burn": [...]}, "lines": {"roofline": 16800}}

python scripts/plot_bench.py docs/bench-encoder.json docs/bench-encoder.svg
"""

from __future__ import annotations

import json
import math
import sys

W, H, L, R, T, B = 640, 400, 80, 150, 40, 50
COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e"]


def main(src: str, dst: str) -> None:
    d = json.load(open(src))
    xs = d["x"]
    ys = [v for s in d["series"].values() for v in s] + list(d.get("lines", {}).values())
    ymax = max(ys) * 1.1
    lx0, lx1 = math.log2(min(xs)), math.log2(max(xs))

    def px(x: float) -> float:
        return L + (math.log2(x) - lx0) / max(lx1 - lx0, 1e-9) * (W - L - R)

    def py(y: float) -> float:
        return H - B - y / ymax * (H - T - B)

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="12">']
    out.append(f'<rect width="{W}" height="{H}" fill="white"/>')
    out.append(f'<text x="{W / 2}" y="22" text-anchor="middle" font-size="14">{d.get("title", "")}</text>')
    out.append(
        f'<line x1="{L}" y1="{H - B}" x2="{W - R}" y2="{H - B}" stroke="black"/><line x1="{L}" y1="{T}" x2="{L}" y2="{H - B}" stroke="black"/>'
    )
    for x in xs:
        out.append(f'<text x="{px(x)}" y="{H - B + 16}" text-anchor="middle">{x}</text>')
    for i in range(6):
        y = ymax * i / 5
        out.append(f'<text x="{L - 6}" y="{py(y) + 4}" text-anchor="end">{y:,.0f}</text>')
        out.append(f'<line x1="{L}" y1="{py(y)}" x2="{W - R}" y2="{py(y)}" stroke="#ddd"/>')
    out.append(f'<text x="{(L + W - R) / 2}" y="{H - 12}" text-anchor="middle">{d.get("x_label", "")} (log scale)</text>')
    out.append(
        f'<text x="18" y="{(T + H - B) / 2}" transform="rotate(-90 18 {(T + H - B) / 2})" text-anchor="middle">{d.get("y_label", "")}</text>'
    )
    for k, (name, value) in enumerate(d.get("lines", {}).items()):
        out.append(f'<line x1="{L}" y1="{py(value)}" x2="{W - R}" y2="{py(value)}" stroke="#888" stroke-dasharray="5,4"/>')
        out.append(f'<text x="{W - R + 6}" y="{py(value) + 4 + 14 * k}" fill="#555">{name}</text>')
    for i, (name, vals) in enumerate(d["series"].items()):
        c = COLORS[i % len(COLORS)]
        pts = " ".join(f"{px(x)},{py(y)}" for x, y in zip(xs, vals, strict=True))
        out.append(f'<polyline points="{pts}" fill="none" stroke="{c}" stroke-width="2"/>')
        out.extend(f'<circle cx="{px(x)}" cy="{py(y)}" r="3" fill="{c}"/>' for x, y in zip(xs, vals, strict=True))
        out.append(f'<text x="{W - R + 6}" y="{T + 40 + 16 * i}" fill="{c}">{name}</text>')
    out.append("</svg>")
    open(dst, "w").write("\n".join(out))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
