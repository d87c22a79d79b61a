"""``make demo``: run the seed's studies at a modest size and write a markdown report."""

from __future__ import annotations

import os
import time

from .simulation import format_summary, run_simulation


def run_demo(out: str, size: str = "small") -> str:
    """Run every study into ``out`` and write ``out/report.md``; returns the report's path."""
    os.makedirs(out, exist_ok=True)
    sections: list[str] = ["# jaxfusion demo report", ""]
    sections.append(f"Generated {time.strftime('%Y-%m-%d %H:%M:%S')}, size `{size}`.\n")

    sections.append("## Simulation (SIM1–SIM3)\n")
    for name in ("SIM1", "SIM2", "SIM3"):
        d = os.path.join(out, "simulate", name)
        _, summary, files = run_simulation(name, seed=0, out=d)
        print(format_summary(summary), flush=True)
        sections.append("```\n" + format_summary(summary) + "\n```\n")
        sections.append(f"![{name} path](simulate/{name}/path.png)\n")

    path = os.path.join(out, "report.md")
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(sections))
    return path
