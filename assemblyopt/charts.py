"""Charts (matplotlib, headless): rendered to PNG bytes, written atomically by callers."""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from assemblyopt.precedence import PrecedenceGraph


def precedence_graph_png(graph: PrecedenceGraph, title: str = "") -> bytes:
    """The precedence graph by tiers: columns in assembly order (last tier removed = first
    assembled, left), arrows u -> v meaning u is assembled before v."""
    tiers = list(reversed(graph.tiers))
    pos: dict[str, tuple[float, float]] = {}
    for x, tier in enumerate(tiers):
        for k, part in enumerate(tier):
            pos[part] = (float(x), (len(tier) - 1) / 2.0 - k)
    height = max(len(t) for t in tiers)
    fig, ax = plt.subplots(figsize=(2.2 + 1.8 * len(tiers), 1.5 + 0.9 * height), dpi=110)
    for u, v in graph.edges:
        (x0, y0), (x1, y1) = pos[u], pos[v]
        ax.annotate(
            "",
            xy=(x1, y1),
            xytext=(x0, y0),
            arrowprops={
                "arrowstyle": "-|>",
                "color": "0.35",
                "shrinkA": 14,
                "shrinkB": 14,
                "lw": 1.2,
            },
        )
    for part, (x, y) in pos.items():
        path = graph.paths[part]
        colour = "#4C72B0" if path.method == "straight" else "#DD8452"
        ax.scatter([x], [y], s=900, color=colour, zorder=3, edgecolors="white", linewidths=1.5)
        ax.text(x, y, part, ha="center", va="center", color="white", fontsize=8, zorder=4)
    for x, _ in enumerate(tiers):
        ax.text(
            x,
            height / 2.0 + 0.3,
            f"tier {len(tiers) - 1 - x}",
            ha="center",
            fontsize=8,
            color="0.3",
        )
    ax.set_xlim(-0.7, len(tiers) - 0.3)
    ax.set_ylim(-height / 2.0 - 0.3, height / 2.0 + 0.6)
    ax.axis("off")
    ax.set_title(title or "precedence (left: assembled first; orange: compliant path)", fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()
