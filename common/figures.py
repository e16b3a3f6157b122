"""The evaluation's figures, each written atomically as PNG: trajectories, embedding similarity
across scenes, t-SNE of the embeddings, the distillation effect with its interval, and the effect
look by look.

Every figure says what it shows: titles name the quantity, colour bars carry their scale (chosen
from the data, the range printed), legends sit outside the axes.
"""
from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from common.geometry import ARENA_HALF, make_layout
from common.io import atomic_write_bytes


def save_figure(fig, path: Path) -> None:
    import matplotlib.pyplot as plt
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())


def plot_trajectories(episodes: list[tuple[str, dict, dict]], path: Path) -> None:
    """episodes: (title, episode options, {policy: (path (N, 2), event)}), one panel each."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon
    fig, axes = plt.subplots(1, len(episodes), figsize=(5 * len(episodes), 5), squeeze=False)
    for ax, (title, options, paths) in zip(axes[0], episodes):
        layout = make_layout(options["layout_seed"], options["density"], options["goal_mode"])
        for cx, cy, r, _ in layout.cylinders:
            ax.add_patch(Circle((cx, cy), r, color="0.45"))
        for cx, cy, hx, hy, yaw, _ in layout.boxes:
            c, s = math.cos(yaw), math.sin(yaw)
            corners = [(cx + c * x - s * y, cy + s * x + c * y) for x, y in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]
            ax.add_patch(Polygon(corners, color="0.45"))
        goal = layout.goal
        if goal.mode == "circle":
            ax.add_patch(Circle(goal.center, goal.radius, fill=False, ls="--", color="orange"))
        ax.plot(*goal.position(0.0), "*", color="orange", ms=16, label="goal (t = 0)")
        ax.plot(*layout.start[:2], "ko", ms=8, label="start")
        for name, (xy, event) in paths.items():
            ax.plot(xy[:, 0], xy[:, 1], lw=2, label=f"{name} ({event})")
        ax.set(xlim=(-ARENA_HALF, ARENA_HALF), ylim=(-ARENA_HALF, ARENA_HALF), aspect="equal", title=title)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.08), ncol=2)
    save_figure(fig, path)


def plot_similarity(similarity: dict, path: Path) -> None:
    """One scene x scene matrix of mean cosine similarity per policy; one colour scale for all,
    spanning the data (a fixed 0-1 scale hides differences of a few hundredths)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    matrices = {n: np.array(s["matrix"]) for n, s in similarity.items()}
    low = min(float(m.min()) for m in matrices.values())
    high = max(float(m.max()) for m in matrices.values())
    cols = min(4, len(matrices))
    rows = math.ceil(len(matrices) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.5 * rows), squeeze=False)
    for ax in axes.flat[len(matrices):]:
        ax.axis("off")
    for ax, (name, s) in zip(axes.flat, similarity.items()):
        im = ax.imshow(matrices[name], vmin=low, vmax=max(high, low + 1e-3), cmap="viridis")
        ax.set_xticks(range(len(s["scenes"])), s["scenes"], rotation=60, fontsize=6)
        ax.set_yticks(range(len(s["scenes"])), s["scenes"], fontsize=6)
        ax.set_title(f"{name}\nmu = {s['mean_across_scenes']:.3f}", fontsize=8)
    fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8, label="mean cosine similarity, same pose")
    fig.suptitle(f"Embedding similarity of the same poses across scenes (scale {low:.2f} to {high:.2f})", fontsize=9)
    save_figure(fig, path)


def plot_tsne(embeddings: dict, scenes: list[str], seed: int, path: Path) -> None:
    """t-SNE of each policy's embeddings (S, P, z), coloured by scene, in a grid of square panels.
    Scenes alternate between two markers (o, x), so that scenes whose points coincide exactly (a depth
    policy sees the same depth in every scene) stay visible."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE
    cols = min(4, len(embeddings))
    rows = math.ceil(len(embeddings) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 3.4 * rows), squeeze=False)
    for ax in axes.flat[len(embeddings):]:
        ax.axis("off")
    colours = plt.get_cmap("tab20")(np.linspace(0, 1, max(len(scenes), 2)))
    for ax, (name, emb) in zip(axes.flat, embeddings.items()):
        s, p, z = emb.shape
        flat = emb.reshape(-1, z)
        if np.allclose(flat, flat[:1]):  # e.g. a blind policy: every embedding is the same point
            ax.text(0.5, 0.5, "all embeddings identical\n(the policy ignores its images)", ha="center", va="center",
                    fontsize=7, transform=ax.transAxes)
        else:
            points = TSNE(2, perplexity=min(30.0, (s * p - 1) / 3), init="pca", random_state=seed).fit_transform(flat)
            for k, scene in enumerate(scenes):
                ax.scatter(*points[k * p:(k + 1) * p].T, s=8, color=colours[k], label=scene,
                           marker="o" if k % 2 == 0 else "x", alpha=0.7)
        ax.set_title(name, fontsize=8)
        ax.set_xticks([]), ax.set_yticks([])
    handles, labels = axes.flat[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, fontsize=6, markerscale=1.5, loc="center left", bbox_to_anchor=(1.0, 0.5),
                   title="scene", title_fontsize=7)
    fig.suptitle("t-SNE of embeddings at the same poses, coloured by scene", fontsize=9)
    save_figure(fig, path)


def plot_effect(effects: dict, path: Path) -> None:
    """effects: {label: distillation_effect entry (effect_pts, ci95, seeds, layouts)} -> a forest
    plot of the success-rate difference with its 95% interval, zero marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    labels = list(effects)
    fig, ax = plt.subplots(figsize=(6.5, 0.6 * len(labels) + 1.2))
    for y, label in enumerate(labels):
        e = effects[label]
        ax.plot(e["ci95"], [y, y], color="C0", lw=3)
        ax.plot([e["effect_pts"]], [y], "o", color="C3", ms=7)
    ax.axvline(0.0, color="k", lw=1, ls="--")
    unit = lambda e: (f"{e['looks']} looks x {e['layouts_per_look']} layouts" if e.get("unit") == "look"  # noqa: E731
                      else f"{e['layouts']} layouts")
    ax.set_yticks(range(len(labels)), [f"{k}\n({unit(effects[k])} x {effects[k]['seeds']} seeds)"
                                       for k in labels], fontsize=7)
    ax.set_xlabel("success rate, distilled minus imitation-only (points), 95% interval")
    ax.invert_yaxis()
    save_figure(fig, path)


def plot_look_effects(held_out: dict, named: dict, path: Path) -> None:
    """held_out: distillation_effect's 'held_out' (per_look, effect_pts, ci95); named: {scene: effect}.
    One point per held-out look, its effect pooled over seeds and layouts, sorted; the pooled effect
    and its 95% look-level interval as a line and a band; the named test scenes to the right."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    looks = sorted(held_out["per_look"], key=lambda r: r["effect_pts"])
    fig, ax = plt.subplots(figsize=(max(6.0, 0.12 * len(looks) + 2.5), 4.2))
    x = np.arange(len(looks))
    ax.axhspan(*held_out["ci95"], color="C0", alpha=0.15, label=f"95% interval (looks resampled) "
               f"[{held_out['ci95'][0]:+.1f}, {held_out['ci95'][1]:+.1f}]")
    ax.axhline(held_out["effect_pts"], color="C0", lw=1.5, label=f"pooled effect {held_out['effect_pts']:+.1f} pts")
    ax.axhline(0.0, color="k", lw=1, ls="--")
    ax.plot(x, [r["effect_pts"] for r in looks], "o", color="C3", ms=4, label="one held-out look (seeds x layouts)")
    named_x = [len(looks) + 2 + 3 * j for j in range(len(named))]  # to the right of the sorted looks
    for j, (xj, e) in enumerate(zip(named_x, named.values())):
        ax.errorbar([xj], [e["effect_pts"]], yerr=[[e["effect_pts"] - e["ci95"][0]], [e["ci95"][1] - e["effect_pts"]]],
                    fmt="D", color="C2", ms=6, capsize=3, label="named test scene, 95% interval" if j == 0 else None)
    ticks = x[::max(1, len(looks) // 12)]  # about a dozen look labels
    ax.set_xticks(list(ticks) + named_x, [looks[i]["scene"].replace("proc-", "") for i in ticks] + list(named),
                  rotation=60, fontsize=7)
    ax.set_xlabel(f"held-out look (sorted by effect; {held_out['seeds']} seeds x {held_out['layouts_per_look']} layouts each)")
    ax.set_ylabel("success rate, distilled minus imitation only (points)")
    ax.set_title("The distillation effect look by look")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    save_figure(fig, path)
