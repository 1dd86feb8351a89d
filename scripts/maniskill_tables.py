"""Markdown tables from a scripts/bench_maniskill.py output directory.

python scripts/maniskill_tables.py work/bench-maniskill > tables.md
"""

from __future__ import annotations

import json
import pathlib
import sys


def fmt(x: float | None, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def rho_table(out: pathlib.Path) -> list[str]:
    rows = ["| task | variant | ρ | ρ with detection noise | val succ/fail |", "|---|---|---:|---:|---:|"]
    for f in sorted(out.glob("rho-*.json")):
        r = json.loads(f.read_text())
        for name in ("ours", "robot", "graphirl"):
            v = r["variants"].get(name)
            if v is None:
                continue
            label = {"ours": "ours", "robot": "ours, robot included", "graphirl": "GraphIRL-style"}[name]
            rows.append(f"| {f.stem[4:]} | {label} | {fmt(v['rho'])} | {fmt(v['rho_noise'])} | {r['val_successes']}/{r['val_failures']} |")
    return rows


def sac_table(out: pathlib.Path) -> list[str]:
    rows = [
        "| task | reward | env steps | success (mean ± std over 3 seeds) | ever succeeded | S1 | env return | wall | env steps/s |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for d in sorted((out / "sac").glob("*")):
        s, e = d / "summary.json", d / "eval.json"
        if not (d.is_dir() and s.exists() and e.exists()):
            continue
        s, e = json.loads(s.read_text()), json.loads(e.read_text())
        s1 = e["stages"].get("S1", {}).get("mean")
        rows.append(
            f"| {s['env']} | {s['reward']} | {s['env_steps']} | {e['success']['mean']:.2f} ± {e['success']['std']:.2f} | "
            f"{e['success_once']['mean']:.2f} | {fmt(s1, 2)} | {e['env_return']['mean']:.2f} | {s['wall_s']:.0f} s | {s['env_steps_per_s']:.0f} |"
        )
    return rows


def long_table(out: pathlib.Path) -> list[str]:
    rows = []
    for f in sorted((out / "sac").glob("*-chain-eval.json")):
        e = json.loads(f.read_text())
        stages = " | ".join(f"{k}: {v['mean']:.2f}" for k, v in e["stages"].items())
        rows.append(f"- {e['env']}, {len(e['policies'])} subpolicies chained: {stages}; repositions {len(e['repositions'])}")
    return rows


def main() -> int:
    out = pathlib.Path(sys.argv[1])
    lines = [
        "## ρ (lower is better)",
        "",
        *rho_table(out),
        "",
        "## SAC at a fixed budget",
        "",
        *sac_table(out),
        "",
        "## Long horizon",
        "",
        *long_table(out),
    ]
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
