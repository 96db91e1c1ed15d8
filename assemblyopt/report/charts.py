"""Charts (matplotlib, headless): rendered to PNG bytes, written atomically by callers."""

from __future__ import annotations

import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from assemblyopt.precedence import PrecedenceGraph


def _png(fig: plt.Figure) -> bytes:
    """Render and close a figure."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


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
    return _png(fig)


def fixture_layout_png(result, title: str = "") -> bytes:
    """Top view of the fixture board: each part's rectangle and its footprint outline."""
    from matplotlib.patches import Rectangle

    W, H = result.board_mm
    fig, ax = plt.subplots(figsize=(2 + W / 60, 1.5 + H / 60), dpi=110)
    ax.add_patch(Rectangle((0, 0), W, H, fill=False, lw=1.5, color="0.2"))
    for p, pl in result.placements.items():
        x, y, w, h = pl.rect_mm
        ax.add_patch(Rectangle((x, y), w, h, alpha=0.25, color="#4C72B0"))
        ax.text(
            x + w / 2,
            y + h / 2,
            f"{p}\n{pl.depth_m * 1e3:.0f} mm",
            ha="center",
            va="center",
            fontsize=7,
        )
        tcp = (pl.T_world_tcp[:3, 3] - result.T_world_board[:3, 3]) * 1000
        ax.plot([tcp[0]], [tcp[1]], "x", color="#DD8452")
    ax.set_xlim(-10, W + 10)
    ax.set_ylim(-10, H + 10)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title(title or "pickup fixture (top view; x: grasp centre)", fontsize=9)
    return _png(fig)


KIND_COLOURS = {
    "transit": "#4C72B0",
    "transfer": "#DD8452",
    "insert": "#C44E52",
    "push": "#DA8BC3",
    "retract": "#8172B2",
    "regrasp": "#55A868",
    "gripper": "#937860",
}


def gantt_png(trajectories: list[dict], title: str = "") -> bytes:
    """Both arms' activities over time: one row per arm, one bar per trajectory, coloured
    by kind (plan.json ``trajectories``)."""
    roles = ["assemble", "hold"]
    end = max((t["t"][-1] for t in trajectories), default=1.0)
    fig, ax = plt.subplots(figsize=(11, 2.6), dpi=110)
    for tr in trajectories:
        y = roles.index(tr["arm"]) if tr["arm"] in roles else len(roles)
        t0, t1 = tr["t"][0], tr["t"][-1]
        ax.barh(y, max(t1 - t0, end * 1e-3), left=t0, height=0.6, color=KIND_COLOURS[tr["kind"]])
        if tr["kind"] == "insert" and tr["part"] is not None:
            ax.text((t0 + t1) / 2, y + 0.42, tr["part"], ha="center", fontsize=7, color="0.2")
    ax.set_yticks(range(len(roles)), [f"{r} arm" for r in roles])
    ax.set_ylim(-0.6, len(roles) - 0.2)
    ax.invert_yaxis()
    ax.set_xlim(0, end)
    ax.set_xlabel("time (s)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in KIND_COLOURS.values()]
    ax.legend(
        handles,
        list(KIND_COLOURS),
        ncol=6,
        fontsize=7,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.35),
        frameon=False,
    )
    if title:
        ax.set_title(title, fontsize=10)
    return _png(fig)


def stage_timing_png(stats: dict, title: str = "") -> bytes:
    """Wall seconds per pipeline stage (stats.json, in the order they ran), reused stages
    hatched."""
    names = list(stats["stages"])
    secs = [stats["stages"][n].get("seconds", 0.0) or 0.0 for n in names]
    fig, ax = plt.subplots(figsize=(6.5, 0.5 + 0.38 * len(names)), dpi=110)
    for y, (n, s) in enumerate(zip(names, secs, strict=True)):
        st = stats["stages"][n]
        colour = "#55A868" if st.get("success") else "#C44E52"
        ax.barh(y, s, color=colour, hatch="//" if st.get("reused") else None, edgecolor="white")
        ax.text(s, y, f" {s:.1f} s", va="center", fontsize=8)
    ax.set_yticks(range(len(names)), names)
    ax.invert_yaxis()
    ax.set_xlabel("wall time (s)")
    ax.set_xlim(0, max([*secs, 1.0]) * 1.2)
    ax.set_title(
        title or f"stages, total {stats.get('total_seconds', sum(secs)):.1f} s", fontsize=10
    )
    return _png(fig)


#: the order in which a sweep cell's work happens (plan stages, then the other commands)
_CELL_ORDER = ("precedence", "grasps", "sequence", "fixture", "motion", "validate", "viewer")


def sweep_seconds_png(summary: dict) -> bytes:
    """Wall seconds per cell of a sweep, stacked by plan stage (the last orientation tried;
    "plan, before" is the time of earlier orientations and re-plans), simulation and
    training."""
    keys = [c["key"] for c in summary["cells"]]
    seconds = {}
    for key, sec in summary["seconds"].items():
        stages = sum(v for k, v in sec.items() if k.startswith("plan."))
        seconds[key] = {**sec, "plan, before": max(0.0, sec.get("plan", 0.0) - stages)}
    found = {k for sec in seconds.values() for k in sec if k != "plan"}
    order = ["plan, before"] + [f"plan.{n}" for n in _CELL_ORDER] + ["simulate", "train"]
    parts = [k for k in order if k in found] + sorted(found - set(order))
    fig, ax = plt.subplots(figsize=(8.5, 0.8 + 0.32 * len(keys)), dpi=110)
    colours = plt.get_cmap("tab10")
    labelled: set[str] = set()
    for y, key in enumerate(keys):
        sec = seconds.get(key, {})
        left = 0.0
        for i, part in enumerate(parts):
            s = float(sec.get(part, 0.0))
            label = None if part in labelled or part not in sec else part
            labelled.update([label] if label else [])
            ax.barh(y, s, left=left, color=colours(i % 10), label=label)
            left += s
        ax.text(left, y, f" {left:.0f} s", va="center", fontsize=7)
    ax.set_yticks(range(len(keys)), keys, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("wall time (s)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title("sweep: time per cell and stage", fontsize=10)
    return _png(fig)


def sweep_success_png(summary: dict) -> bytes:
    """Per assembly: the share of its cells with a valid plan, and the mean simulated
    whole-plan success where the sweep simulated."""
    names: list[str] = []
    for c in summary["cells"]:
        if c["assembly"] not in names:
            names.append(c["assembly"])
    valid, sim = [], []
    for n in names:
        cells = [c for c in summary["cells"] if c["assembly"] == n]
        valid.append(sum(c.get("plan", {}).get("valid", False) for c in cells) / len(cells))
        rates = [c["simulate"]["plan_success_rate"] for c in cells if c.get("simulate")]
        sim.append(sum(rates) / len(rates) if rates else 0.0)
    fig, ax = plt.subplots(figsize=(1.5 + 0.9 * len(names), 3.2), dpi=110)
    x = range(len(names))
    simulated = any(c.get("simulate") for c in summary["cells"])
    width = 0.4 if simulated else 0.6
    ax.bar(
        [i - (0.2 if simulated else 0) for i in x],
        valid,
        width=width,
        color="#55A868",
        label="valid plans",
    )
    if simulated:
        ax.bar(
            [i + 0.2 for i in x],
            sim,
            width=0.4,
            color="#4C72B0",
            label="simulated whole-plan success",
        )
    ax.set_xticks(list(x), names, rotation=20, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("share")
    ax.legend(fontsize=7)
    ax.set_title("sweep: success per assembly", fontsize=10)
    return _png(fig)
